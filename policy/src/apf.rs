//! The artificial-potential-field controller (SAR paper eq. 1-12, REFERENCE.md section 3).
//!
//! Attractive mode (nothing within `repulse_within_m`):
//! `vx = clip(cos(theta), 0, 1)`, `w = clip(3 theta / pi, -1, 1)`, `vz = clip(2 dz, -1, 1)`.
//! Repulsive mode: `vx = -0.5 cos(theta_obs)` and a turn away from the obstacle whose shape the
//! paper leaves open. Ours: `w = -sign(theta_obs) * (1 - |theta_obs| / pi)`, so an obstacle dead
//! ahead gives a full turn and one behind none; an obstacle exactly ahead turns towards the
//! goal's side so the turn does not stall. `vz` stays attractive in both modes.
//!
//! Only returns within `front_half_angle_rad` of the heading count as "an obstacle within
//! range": a wall beside the vehicle does not stop it flying along a corridor (the safety
//! layer's emergency override still pushes it away from anything closer than 0.6 m).

use crate::obs::{Observation, SCAN_SECTORS};
use crate::{Action, Guidance};
use std::f32::consts::PI;

/// Tunables of the APF controller.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ApfParams {
    /// Repulsive mode when the nearest return is closer than this, metres (paper: 1 m).
    pub repulse_within_m: f32,
    /// Only returns within this angle of the heading trigger repulsion, radians.
    pub front_half_angle_rad: f32,
}

impl Default for ApfParams {
    fn default() -> Self {
        Self {
            repulse_within_m: 1.0,
            front_half_angle_rad: PI / 3.0,
        }
    }
}

/// The reference action for an observation (also the reward's reference in training).
pub fn reference_action(obs: &Observation, params: &ApfParams) -> Action {
    let theta = obs.goal_bearing_rad();
    let vz = (2.0 * obs.altitude_error_m()).clamp(-1.0, 1.0);
    let (sector, range) = nearest_ahead(obs, params.front_half_angle_rad);
    if range < params.repulse_within_m {
        let theta_obs = sector_angle(sector);
        let side = if theta_obs.abs() < 1e-3 {
            // Dead ahead: turn to the goal's side.
            if theta >= 0.0 {
                -1.0
            } else {
                1.0
            }
        } else {
            theta_obs.signum()
        };
        Action {
            vx: -0.5 * theta_obs.cos(),
            yaw_rate: -side * (1.0 - theta_obs.abs() / PI),
            vz_up: vz,
        }
    } else {
        Action {
            vx: theta.cos().clamp(0.0, 1.0),
            yaw_rate: (theta * 3.0 / PI).clamp(-1.0, 1.0),
            vz_up: vz,
        }
    }
}

/// The nearest return within `half_angle` of the heading: (sector, range).
fn nearest_ahead(obs: &Observation, half_angle: f32) -> (usize, f32) {
    obs.scan_m
        .iter()
        .copied()
        .enumerate()
        .filter(|(s, _)| sector_angle(*s).abs() <= half_angle)
        .fold(
            (0, f32::INFINITY),
            |a, (i, r)| if r < a.1 { (i, r) } else { a },
        )
}

/// Angle of sector `s` in (-pi, pi], clockwise from the heading.
pub fn sector_angle(s: usize) -> f32 {
    let a = PI * s as f32 / (SCAN_SECTORS as f32 / 2.0);
    if a > PI {
        a - 2.0 * PI
    } else {
        a
    }
}

/// The APF controller as a [`Guidance`].
#[derive(Debug, Clone, Default)]
pub struct ApfGuidance {
    /// Its parameters.
    pub params: ApfParams,
}

impl Guidance for ApfGuidance {
    fn decide(&mut self, obs: &Observation) -> Action {
        reference_action(obs, &self.params)
    }

    fn name(&self) -> &str {
        "apf"
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obs(bearing: f32, dz: f32) -> Observation {
        let mut o = Observation::default();
        o.state[0] = 5.0;
        o.state[1] = bearing;
        o.state[2] = dz;
        o
    }

    #[test]
    fn attractive_mode_matches_the_paper() {
        let p = ApfParams::default();
        let a = reference_action(&obs(0.0, 0.0), &p);
        assert_eq!(
            a,
            Action {
                vx: 1.0,
                yaw_rate: 0.0,
                vz_up: 0.0
            }
        );
        let a = reference_action(&obs(PI / 2.0, 1.0), &p);
        assert!(a.vx.abs() < 1e-6 && (a.yaw_rate - 1.0).abs() < 1e-6 && a.vz_up == 1.0);
        let a = reference_action(&obs(-PI / 6.0, -0.1), &p);
        assert!((a.yaw_rate + 0.5).abs() < 1e-6 && (a.vz_up + 0.2).abs() < 1e-6);
    }

    #[test]
    fn repulsive_mode_backs_off_and_turns_away() {
        let p = ApfParams::default();
        let mut o = obs(0.0, 0.0);
        o.scan_m[6] = 0.5; // 30 degrees right
        let a = reference_action(&o, &p);
        assert!((a.vx + 0.5 * (PI / 6.0).cos()).abs() < 1e-6);
        assert!(
            a.yaw_rate < 0.0,
            "turns left, away from the right-hand obstacle"
        );
        // A wall beside the vehicle does not trigger repulsion.
        let mut side = obs(0.0, 0.0);
        side.scan_m[18] = 0.5;
        assert_eq!(reference_action(&side, &p).vx, 1.0);
        assert!(sector_angle(54) < 0.0 && (sector_angle(36) - PI).abs() < 1e-6);
    }
}
