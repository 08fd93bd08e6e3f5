//! The safety layer (REFERENCE.md section 5): the last stage, and the only one that can build a
//! [`SafeSetpoint`], the one type the setpoint output accepts.

use crate::altitude::FloorRegions;
use crate::config::{Limits, SafetyConfig};
use perception::samples::DepthImage;
use policy::apf::sector_angle;
use policy::obs::Observation;
use policy::Action;

/// A setpoint that went through the safety layer: heading-aligned body velocity and yaw rate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafeSetpoint {
    vel_body_frd_m_s: [f32; 3],
    yaw_rate_rad_s: f32,
}

impl SafeSetpoint {
    /// Zero velocity and yaw rate.
    pub const HOVER: Self = Self {
        vel_body_frd_m_s: [0.0; 3],
        yaw_rate_rad_s: 0.0,
    };

    /// Velocity, heading-aligned body frame (forward, right, down), m/s.
    pub fn vel_body_frd_m_s(&self) -> [f32; 3] {
        self.vel_body_frd_m_s
    }

    /// Yaw rate, rad/s, positive clockwise seen from above.
    pub fn yaw_rate_rad_s(&self) -> f32 {
        self.yaw_rate_rad_s
    }
}

/// What the safety layer changed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Interventions {
    /// The emergency override replaced the horizontal command.
    pub emergency: bool,
    /// The vertical speed was clipped.
    pub vz_limited: bool,
    /// A descent was refused over a ledge.
    pub ledge_hold: bool,
    /// Forward speed was reduced near the goal.
    pub slowed: bool,
}

/// Floor-depth spread under the vehicle, metres: the spread of the five altimetry regions'
/// medians ([`FloorRegions::spread_m`]), so depth outliers and walls at the edge of the view
/// are not taken for a ledge.
pub fn floor_spread_m(d: &DepthImage) -> Option<f32> {
    FloorRegions::of(d).map(|r| r.spread_m())
}

/// The safety layer.
#[derive(Debug, Clone)]
pub struct SafetyLayer {
    limits: Limits,
    config: SafetyConfig,
}

impl SafetyLayer {
    /// A safety layer with these limits and settings.
    pub fn new(limits: Limits, config: SafetyConfig) -> Self {
        Self { limits, config }
    }

    /// Scales `action` to the limits and applies every rule; `floor_spread_m` is from the
    /// downward camera.
    pub fn apply(
        &self,
        action: Action,
        obs: &Observation,
        floor_spread_m: Option<f32>,
    ) -> (SafeSetpoint, Interventions) {
        let a = action.clamped();
        let mut iv = Interventions::default();
        let mut fwd = a.vx * self.limits.max_forward_m_s;
        let mut right = 0.0;
        let mut yaw_rate = a.yaw_rate * self.limits.max_yaw_rate_rad_s;
        let mut vz_up = a.vz_up * self.limits.max_vertical_m_s;

        let range = obs.goal_range_m();
        if range < self.config.goal_slowdown_within_m && fwd > 0.0 {
            fwd *= (range / self.config.goal_slowdown_within_m).max(0.25);
            iv.slowed = true;
        }
        let (sector, nearest) = obs.nearest();
        if nearest < self.config.emergency_within_m {
            // Move straight away from the nearest return, lateral component included.
            let th = sector_angle(sector);
            let v = self.config.emergency_speed_m_s;
            fwd = -v * th.cos();
            right = -v * th.sin();
            yaw_rate = 0.0;
            iv.emergency = true;
        }
        if floor_spread_m.is_some_and(|s| s > self.config.ledge_depth_spread_m) && vz_up < 0.0 {
            vz_up = 0.0;
            iv.ledge_hold = true;
        }
        let vmax = self.limits.max_vertical_m_s;
        if vz_up.abs() > vmax {
            vz_up = vz_up.clamp(-vmax, vmax);
            iv.vz_limited = true;
        }
        (
            SafeSetpoint {
                vel_body_frd_m_s: [fwd, right, -vz_up],
                yaw_rate_rad_s: yaw_rate,
            },
            iv,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layer() -> SafetyLayer {
        SafetyLayer::new(
            Limits {
                max_forward_m_s: 1.0,
                max_yaw_rate_rad_s: 1.0,
                max_vertical_m_s: 0.3,
            },
            SafetyConfig {
                emergency_within_m: 0.6,
                emergency_speed_m_s: 0.2,
                goal_slowdown_within_m: 1.5,
                ledge_depth_spread_m: 0.3,
            },
        )
    }

    fn far_goal() -> Observation {
        let mut o = Observation::default();
        o.state[0] = 10.0;
        o
    }

    #[test]
    fn emergency_override_moves_away_from_the_nearest_sector() {
        let mut o = far_goal();
        o.scan_m[18] = 0.5; // right
        let (sp, iv) = layer().apply(
            Action {
                vx: 1.0,
                yaw_rate: 0.5,
                vz_up: 0.0,
            },
            &o,
            None,
        );
        assert!(iv.emergency);
        let v = sp.vel_body_frd_m_s();
        assert!(v[0].abs() < 1e-6 && (v[1] + 0.2).abs() < 1e-6, "{v:?}");
    }

    #[test]
    fn ledge_spread_sees_a_step_but_not_outliers_or_a_wall_at_the_edge() {
        let image = |f: &dyn Fn(usize, usize) -> u16| {
            let mut d = DepthImage {
                width: 32,
                height: 24,
                ..DepthImage::default()
            };
            for r in 0..24 {
                for c in 0..32 {
                    // Every 37th pixel is wild.
                    let wild = (r * 32 + c) % 37 == 0;
                    d.depth_mm[r * 32 + c] = if wild { 300 } else { f(r, c) };
                }
            }
            d
        };
        // A wall across the outer columns, flat floor elsewhere.
        let wall = image(&|_, c| if c >= 29 { 900 } else { 2000 });
        assert!(floor_spread_m(&wall).expect("spread") < 0.05);
        // A platform edge under the middle of the view.
        let ledge = image(&|_, c| if c < 14 { 1000 } else { 2000 });
        assert!((floor_spread_m(&ledge).expect("spread") - 1.0).abs() < 0.01);
    }

    #[test]
    fn vertical_limit_and_ledge() {
        let o = far_goal();
        let (sp, iv) = layer().apply(
            Action {
                vx: 0.0,
                yaw_rate: 0.0,
                vz_up: -1.0,
            },
            &o,
            Some(1.0),
        );
        assert!(iv.ledge_hold);
        assert_eq!(sp.vel_body_frd_m_s()[2], 0.0);
        let (sp, _) = layer().apply(
            Action {
                vx: 0.0,
                yaw_rate: 0.0,
                vz_up: 5.0,
            },
            &o,
            None,
        );
        assert!((sp.vel_body_frd_m_s()[2] + 0.3).abs() < 1e-6);
        let (sp, _) = layer().apply(
            Action {
                vx: f32::NAN,
                yaw_rate: 0.0,
                vz_up: 0.0,
            },
            &o,
            None,
        );
        assert_eq!(sp, SafeSetpoint::HOVER);
    }

    #[test]
    fn slows_near_the_goal() {
        let mut o = far_goal();
        o.state[0] = 0.75;
        let (sp, iv) = layer().apply(
            Action {
                vx: 1.0,
                yaw_rate: 0.0,
                vz_up: 0.0,
            },
            &o,
            None,
        );
        assert!(iv.slowed && (sp.vel_body_frd_m_s()[0] - 0.5).abs() < 1e-6);
    }
}
