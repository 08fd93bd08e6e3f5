//! Rewards for training (REFERENCE.md section 3).
//!
//! - APF-referenced: `r = clip(1 - sum_i (a_i - a*_i)^2, -1.5, 1)` with `a*` the APF
//!   controller's action for the same observation ([`policy::apf::reference_action`], whose
//!   repulsive turn is the one documented there); +2 on reaching the goal, -2 on a collision.
//! - Distance: the progress towards the goal, `k * (d_before - d_after)` metres, clipped to
//!   `[-1, 1]`, with the same terminal values; the paper's comparison.

use policy::apf::{reference_action, ApfParams};
use policy::obs::Observation;
use policy::Action;

/// Terminal reward on reaching the goal.
pub const GOAL_REWARD: f32 = 2.0;
/// Terminal reward on a collision.
pub const COLLISION_REWARD: f32 = -2.0;

/// Which reward trains the policy.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RewardKind {
    /// Agreement with the APF controller's action.
    ApfReference(ApfParams),
    /// Progress towards the goal, `per_metre` reward per metre gained.
    Distance {
        /// Reward per metre of progress.
        per_metre: f32,
    },
}

/// How a step ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// Within tolerance of the goal.
    GoalReached,
    /// The vehicle touched something.
    Collision,
    /// The episode ran out of steps.
    Timeout,
}

/// Clearance shaping: the policy is paid to keep its distance, not only stopped by the safety
/// layer (issue 12). Subtracted from the reward of every non-terminal step.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Shaping {
    /// Inside this range of the nearest scan return the penalty grows linearly, metres.
    pub clearance_m: f32,
    /// Penalty at zero range (the scale of the linear term).
    pub clearance_weight: f32,
    /// Penalty of a step on which the safety layer's emergency override fired.
    pub emergency_penalty: f32,
    /// Reward per metre of progress towards the goal, added to the base reward (0: none).
    pub progress_per_metre: f32,
}

impl Shaping {
    /// The penalty for a step that left the nearest return at `nearest_m` (vehicle centre),
    /// with the emergency override fired or not, and brought the goal `progress_m` closer
    /// (a negative penalty pays for progress).
    pub fn penalty(&self, nearest_m: f32, emergency: bool, progress_m: f32) -> f32 {
        let mut p = -self.progress_per_metre * progress_m.clamp(-0.5, 0.5);
        if self.clearance_m > 0.0 && nearest_m.is_finite() && nearest_m < self.clearance_m {
            p += self.clearance_weight * (self.clearance_m - nearest_m) / self.clearance_m;
        }
        if emergency {
            p += self.emergency_penalty;
        }
        p
    }
}

/// The reward of taking `action` in `obs` (the observation the action was decided on), with
/// the goal range before and after the step, and how the step ended.
pub fn reward(
    kind: &RewardKind,
    obs: &Observation,
    action: Action,
    range_after_m: f32,
    outcome: Option<Outcome>,
) -> f32 {
    match outcome {
        Some(Outcome::GoalReached) => return GOAL_REWARD,
        Some(Outcome::Collision) => return COLLISION_REWARD,
        Some(Outcome::Timeout) | None => {}
    }
    match kind {
        RewardKind::ApfReference(params) => {
            let a = action.clamped().to_array();
            let r = reference_action(obs, params).to_array();
            let err: f32 = a.iter().zip(&r).map(|(x, y)| (x - y) * (x - y)).sum();
            (1.0 - err).clamp(-1.5, 1.0)
        }
        RewardKind::Distance { per_metre } => {
            (per_metre * (obs.goal_range_m() - range_after_m)).clamp(-1.0, 1.0)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use policy::obs::{build, EstState, GuidanceRef};

    fn open_obs(goal: [f32; 3]) -> Observation {
        let mut o = Observation::default();
        let est = EstState {
            pos_ned_m: [0.0, 0.0, -1.5],
            ..EstState::default()
        };
        build(
            &est,
            &GuidanceRef { goal_ned_m: goal },
            None,
            None,
            Action::default(),
            &[],
            &mut o,
        );
        o
    }

    #[test]
    fn the_apf_reward_is_highest_for_the_reference_action() {
        let kind = RewardKind::ApfReference(ApfParams::default());
        let o = open_obs([5.0, 0.0, -1.5]);
        let best = reference_action(&o, &ApfParams::default());
        let r_best = reward(&kind, &o, best, 4.9, None);
        assert!((r_best - 1.0).abs() < 1e-6);
        let wrong = Action {
            vx: -1.0,
            yaw_rate: 1.0,
            vz_up: -1.0,
        };
        let r_wrong = reward(&kind, &o, wrong, 5.1, None);
        assert_eq!(r_wrong, -1.5, "clipped");
        assert_eq!(
            reward(&kind, &o, wrong, 0.1, Some(Outcome::GoalReached)),
            2.0
        );
        assert_eq!(reward(&kind, &o, best, 4.0, Some(Outcome::Collision)), -2.0);
    }

    #[test]
    fn shaping_grows_inside_the_clearance_and_on_emergencies() {
        let s = Shaping {
            clearance_m: 0.8,
            clearance_weight: 1.0,
            emergency_penalty: 0.5,
            progress_per_metre: 0.0,
        };
        assert_eq!(s.penalty(2.0, false, 0.1), 0.0);
        assert!((s.penalty(0.4, false, 0.0) - 0.5).abs() < 1e-6);
        assert!((s.penalty(0.4, true, 0.0) - 1.0).abs() < 1e-6);
        assert_eq!(
            s.penalty(f32::INFINITY, false, 0.0),
            0.0,
            "nothing in range"
        );
        assert_eq!(
            Shaping::default().penalty(0.1, true, 0.3),
            0.0,
            "off by default"
        );
        let p = Shaping {
            progress_per_metre: 2.0,
            ..Shaping::default()
        };
        assert!(
            (p.penalty(5.0, false, 0.1) + 0.2).abs() < 1e-6,
            "progress pays"
        );
        assert!(
            (p.penalty(5.0, false, -0.1) - 0.2).abs() < 1e-6,
            "retreat costs"
        );
    }

    #[test]
    fn the_distance_reward_pays_progress() {
        let kind = RewardKind::Distance { per_metre: 2.0 };
        let o = open_obs([5.0, 0.0, -1.5]);
        let a = Action::default();
        assert!((reward(&kind, &o, a, 4.8, None) - 0.4).abs() < 1e-5);
        assert!(reward(&kind, &o, a, 5.2, None) < 0.0);
        assert_eq!(reward(&kind, &o, a, 0.0, None), 1.0, "clipped");
    }
}
