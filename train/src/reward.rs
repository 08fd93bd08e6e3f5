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
    fn the_distance_reward_pays_progress() {
        let kind = RewardKind::Distance { per_metre: 2.0 };
        let o = open_obs([5.0, 0.0, -1.5]);
        let a = Action::default();
        assert!((reward(&kind, &o, a, 4.8, None) - 0.4).abs() < 1e-5);
        assert!(reward(&kind, &o, a, 5.2, None) < 0.0);
        assert_eq!(reward(&kind, &o, a, 0.0, None), 1.0, "clipped");
    }
}
