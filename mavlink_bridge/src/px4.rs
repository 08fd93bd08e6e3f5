//! PX4's flight modes and their HEARTBEAT `custom_mode` encoding (`main << 16 | sub << 24`).

/// A PX4 flight mode (main mode, and sub-mode for AUTO).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum Px4Mode {
    /// MANUAL (main 1).
    Manual,
    /// ALTCTL (main 2).
    Altitude,
    /// POSCTL (main 3).
    Position,
    /// AUTO.READY (main 4, sub 1).
    AutoReady,
    /// AUTO.TAKEOFF (main 4, sub 2).
    Takeoff,
    /// AUTO.LOITER, shown as "Hold" (main 4, sub 3).
    Hold,
    /// AUTO.MISSION (main 4, sub 4).
    Mission,
    /// AUTO.RTL (main 4, sub 5).
    ReturnToLaunch,
    /// AUTO.LAND (main 4, sub 6).
    Land,
    /// ACRO (main 5).
    Acro,
    /// OFFBOARD (main 6).
    Offboard,
    /// STABILIZED (main 7).
    Stabilized,
}

impl Px4Mode {
    /// PX4 (main mode, sub-mode).
    pub fn main_sub(self) -> (u8, u8) {
        match self {
            Px4Mode::Manual => (1, 0),
            Px4Mode::Altitude => (2, 0),
            Px4Mode::Position => (3, 0),
            Px4Mode::AutoReady => (4, 1),
            Px4Mode::Takeoff => (4, 2),
            Px4Mode::Hold => (4, 3),
            Px4Mode::Mission => (4, 4),
            Px4Mode::ReturnToLaunch => (4, 5),
            Px4Mode::Land => (4, 6),
            Px4Mode::Acro => (5, 0),
            Px4Mode::Offboard => (6, 0),
            Px4Mode::Stabilized => (7, 0),
        }
    }

    /// The mode for a (main, sub) pair; sub-modes only matter for AUTO.
    pub fn from_main_sub(main: u8, sub: u8) -> Option<Self> {
        Some(match (main, sub) {
            (1, _) => Px4Mode::Manual,
            (2, _) => Px4Mode::Altitude,
            (3, _) => Px4Mode::Position,
            (4, 1) => Px4Mode::AutoReady,
            (4, 2) => Px4Mode::Takeoff,
            (4, 3) => Px4Mode::Hold,
            (4, 4) => Px4Mode::Mission,
            (4, 5) => Px4Mode::ReturnToLaunch,
            (4, 6) => Px4Mode::Land,
            (5, _) => Px4Mode::Acro,
            (6, _) => Px4Mode::Offboard,
            (7, _) => Px4Mode::Stabilized,
            _ => return None,
        })
    }

    /// HEARTBEAT `custom_mode` value.
    pub fn custom_mode(self) -> u32 {
        let (main, sub) = self.main_sub();
        (u32::from(main) << 16) | (u32::from(sub) << 24)
    }

    /// Decodes a HEARTBEAT `custom_mode` value.
    pub fn from_custom_mode(custom_mode: u32) -> Option<Self> {
        Self::from_main_sub((custom_mode >> 16) as u8, (custom_mode >> 24) as u8)
    }

    /// A mode a pilot flies with sticks (or a GCS's virtual ones), not one of the autopilot's
    /// own (hold, land, return, mission, offboard).
    pub fn is_piloted(self) -> bool {
        matches!(
            self,
            Px4Mode::Manual
                | Px4Mode::Altitude
                | Px4Mode::Position
                | Px4Mode::Acro
                | Px4Mode::Stabilized
        )
    }

    /// PX4's name for the mode, as ground stations show it.
    pub fn name(self) -> &'static str {
        match self {
            Px4Mode::Manual => "MANUAL",
            Px4Mode::Altitude => "ALTCTL",
            Px4Mode::Position => "POSCTL",
            Px4Mode::AutoReady => "AUTO.READY",
            Px4Mode::Takeoff => "AUTO.TAKEOFF",
            Px4Mode::Hold => "AUTO.LOITER",
            Px4Mode::Mission => "AUTO.MISSION",
            Px4Mode::ReturnToLaunch => "AUTO.RTL",
            Px4Mode::Land => "AUTO.LAND",
            Px4Mode::Acro => "ACRO",
            Px4Mode::Offboard => "OFFBOARD",
            Px4Mode::Stabilized => "STABILIZED",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn encoding_matches_px4_observations() {
        assert_eq!(Px4Mode::Offboard.custom_mode(), 0x0006_0000);
        assert_eq!(Px4Mode::Hold.custom_mode(), 0x0304_0000);
        assert_eq!(Px4Mode::Land.custom_mode(), 0x0604_0000);
        assert_eq!(Px4Mode::from_custom_mode(0x0304_0000), Some(Px4Mode::Hold));
        assert_eq!(Px4Mode::from_custom_mode(0x0009_0000), None);
    }
}
