//! The PX4 parameters the stand-in implements, with PX4's names and types.

/// A parameter value as MAVLink carries it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ParamValue {
    /// MAV_PARAM_TYPE_REAL32.
    Real(f32),
    /// MAV_PARAM_TYPE_INT32 (sent byte-wise in the float field, as PX4 does).
    Int(i32),
}

/// Why a PARAM_SET was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ParamError {
    /// No parameter of that name.
    #[error("unknown parameter {0}")]
    Unknown(String),
    /// The value is outside the parameter's range.
    #[error("{name}: value {value} outside {min} .. {max}")]
    OutOfRange {
        /// Parameter name.
        name: &'static str,
        /// Value asked for.
        value: f64,
        /// Smallest accepted value.
        min: f64,
        /// Largest accepted value.
        max: f64,
    },
}

/// Action after offboard loss (COM_OBL_RC_ACT), in PX4's numbering.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OffboardLossAction {
    /// 0, 1, 2: position mode (holds position here, as there is no RC).
    Position,
    /// 3: return to launch; this stand-in has no RTL and lands in place instead.
    ReturnToLaunch,
    /// 4: land.
    Land,
    /// 5: hold (AUTO.LOITER).
    Hold,
}

/// The implemented parameters, typed.
#[derive(Debug, Clone, PartialEq)]
pub struct Params {
    /// COM_OF_LOSS_T: offboard setpoint timeout, seconds.
    pub com_of_loss_t_s: f32,
    /// COM_OBL_RC_ACT: action after offboard loss (PX4 numbering 0..5).
    pub com_obl_rc_act: i32,
    /// COM_FAIL_ACT_T: hold delay before the failsafe action, seconds.
    pub com_fail_act_t_s: f32,
    /// MIS_TAKEOFF_ALT: default take-off height, metres.
    pub mis_takeoff_alt_m: f32,
    /// COM_DISARM_LAND: auto-disarm delay after landing, seconds (<= 0 disables).
    pub com_disarm_land_s: f32,
    /// COM_DISARM_PRFLT: auto-disarm delay when armed without take-off, seconds (<= 0 disables).
    pub com_disarm_prflt_s: f32,
    /// MPC_TKO_SPEED: take-off climb speed, m/s.
    pub mpc_tko_speed_m_s: f32,
    /// MPC_LAND_SPEED: landing descent speed, m/s.
    pub mpc_land_speed_m_s: f32,
    /// MPC_XY_VEL_MAX: horizontal speed limit, m/s.
    pub mpc_xy_vel_max_m_s: f32,
    /// MPC_Z_VEL_MAX_UP: climb speed limit, m/s.
    pub mpc_z_vel_max_up_m_s: f32,
    /// MPC_Z_VEL_MAX_DN: descent speed limit, m/s.
    pub mpc_z_vel_max_dn_m_s: f32,
    /// COM_RC_IN_MODE: 4 = no stick input (as the SIH setup here sets it): the piloted modes
    /// are refused. Any other value stands for a pilot's sticks being present (the stand-in
    /// has none: POSCTL then holds position).
    pub com_rc_in_mode: i32,
}

impl Default for Params {
    /// PX4 v1.16 defaults, except COM_OBL_RC_ACT = 4 (land: there is no RC to fall back on)
    /// and indoor speed limits.
    fn default() -> Self {
        Self {
            com_of_loss_t_s: 1.0,
            com_obl_rc_act: 4,
            com_fail_act_t_s: 5.0,
            mis_takeoff_alt_m: 2.5,
            com_disarm_land_s: 2.0,
            com_disarm_prflt_s: 10.0,
            mpc_tko_speed_m_s: 1.5,
            mpc_land_speed_m_s: 0.7,
            mpc_xy_vel_max_m_s: 3.0,
            mpc_z_vel_max_up_m_s: 1.5,
            mpc_z_vel_max_dn_m_s: 1.0,
            com_rc_in_mode: 4,
        }
    }
}

/// Parameter names in index order (PARAM_VALUE.param_index).
pub const PARAM_NAMES: [&str; 12] = [
    "COM_OF_LOSS_T",
    "COM_OBL_RC_ACT",
    "COM_FAIL_ACT_T",
    "MIS_TAKEOFF_ALT",
    "COM_DISARM_LAND",
    "COM_DISARM_PRFLT",
    "MPC_TKO_SPEED",
    "MPC_LAND_SPEED",
    "MPC_XY_VEL_MAX",
    "MPC_Z_VEL_MAX_UP",
    "MPC_Z_VEL_MAX_DN",
    "COM_RC_IN_MODE",
];

impl Params {
    /// The configured action after offboard loss.
    pub fn offboard_loss_action(&self) -> OffboardLossAction {
        match self.com_obl_rc_act {
            3 => OffboardLossAction::ReturnToLaunch,
            4 => OffboardLossAction::Land,
            5 => OffboardLossAction::Hold,
            _ => OffboardLossAction::Position,
        }
    }

    /// Index of a parameter by name.
    pub fn index_of(name: &str) -> Option<usize> {
        PARAM_NAMES.iter().position(|n| *n == name)
    }

    /// Value of the parameter at `index`.
    pub fn get(&self, index: usize) -> Option<ParamValue> {
        Some(match index {
            0 => ParamValue::Real(self.com_of_loss_t_s),
            1 => ParamValue::Int(self.com_obl_rc_act),
            2 => ParamValue::Real(self.com_fail_act_t_s),
            3 => ParamValue::Real(self.mis_takeoff_alt_m),
            4 => ParamValue::Real(self.com_disarm_land_s),
            5 => ParamValue::Real(self.com_disarm_prflt_s),
            6 => ParamValue::Real(self.mpc_tko_speed_m_s),
            7 => ParamValue::Real(self.mpc_land_speed_m_s),
            8 => ParamValue::Real(self.mpc_xy_vel_max_m_s),
            9 => ParamValue::Real(self.mpc_z_vel_max_up_m_s),
            10 => ParamValue::Real(self.mpc_z_vel_max_dn_m_s),
            11 => ParamValue::Int(self.com_rc_in_mode),
            _ => return None,
        })
    }

    /// Sets a parameter by name; `value` is already decoded to a number.
    ///
    /// # Errors
    /// [`ParamError::Unknown`] for names not in [`PARAM_NAMES`], [`ParamError::OutOfRange`]
    /// for values outside PX4's documented range.
    pub fn set(&mut self, name: &str, value: f64) -> Result<usize, ParamError> {
        let index = Self::index_of(name).ok_or_else(|| ParamError::Unknown(name.to_string()))?;
        let (min, max) = match index {
            0 => (0.0, 60.0),
            1 => (0.0, 5.0),
            2 => (0.0, 25.0),
            3 => (0.5, 50.0),
            4 | 5 => (-1.0, 60.0),
            6 => (0.2, 5.0),
            7 => (0.2, 3.0),
            8 => (0.5, 12.0),
            9 | 10 => (0.3, 5.0),
            11 => (0.0, 4.0),
            _ => unreachable!("index comes from PARAM_NAMES"),
        };
        if !value.is_finite() || value < min || value > max {
            return Err(ParamError::OutOfRange {
                name: PARAM_NAMES[index],
                value,
                min,
                max,
            });
        }
        let v = value as f32;
        match index {
            0 => self.com_of_loss_t_s = v,
            1 => self.com_obl_rc_act = value.round() as i32,
            2 => self.com_fail_act_t_s = v,
            3 => self.mis_takeoff_alt_m = v,
            4 => self.com_disarm_land_s = v,
            5 => self.com_disarm_prflt_s = v,
            6 => self.mpc_tko_speed_m_s = v,
            7 => self.mpc_land_speed_m_s = v,
            8 => self.mpc_xy_vel_max_m_s = v,
            9 => self.mpc_z_vel_max_up_m_s = v,
            10 => self.mpc_z_vel_max_dn_m_s = v,
            _ => self.com_rc_in_mode = value.round() as i32,
        }
        Ok(index)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn set_get_and_range() {
        let mut p = Params::default();
        assert_eq!(p.set("COM_OF_LOSS_T", 0.5), Ok(0));
        assert_eq!(p.get(0), Some(ParamValue::Real(0.5)));
        assert!(matches!(
            p.set("COM_OBL_RC_ACT", 9.0),
            Err(ParamError::OutOfRange { .. })
        ));
        assert!(matches!(p.set("NOPE", 1.0), Err(ParamError::Unknown(_))));
        assert!(p.set("COM_OF_LOSS_T", f64::NAN).is_err());
        for i in 0..PARAM_NAMES.len() {
            assert!(p.get(i).is_some());
        }
    }
}
