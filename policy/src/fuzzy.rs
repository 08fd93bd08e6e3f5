//! The fuzzy rule base of the fuzzy co-evolution paper (REFERENCE.md section 8), as a baseline
//! learner's policy: `Q(x, a) = sum_k w_k(x) theta_k(a)`, where rule `k` is one combination of
//! fuzzy labels of five potential-field features and `w_k` its product-inference strength.
//!
//! The features follow the paper's potential-field extraction: the goal's bearing and range
//! (the attractive source), and the repulsive potential of the scan's returns, `1/d^2` each
//! (the paper's `V/d^2` with `V = 1`), as the magnitude and direction of their summed force;
//! plus the altitude error. Each feature's labels are triangles that sum to one (shoulders at
//! the ends), so the strengths of all rules sum to one too. The labels are fixed here
//! ([`FEATURES_VERSION`]); only the rule values `theta` are learned (`train::fuzzy`).

use crate::obs::{Observation, SCAN_SECTORS};

/// Version of the features and labels; a manifest records the version it was trained with.
pub const FEATURES_VERSION: u32 = 1;
/// Label centres of each feature: goal bearing (rad, clockwise), goal range (m), obstacle
/// force magnitude (sum of `1/d^2 - 1/R^2`, 1/m^2), obstacle direction (rad, clockwise),
/// altitude error (m, up).
const CENTRES: [&[f32]; 5] = [
    &[-1.571, -0.524, 0.0, 0.524, 1.571],
    &[0.5, 2.0],
    &[0.0, 5.0, 30.0],
    &[-1.571, 0.0, 1.571],
    &[-0.5, 0.0, 0.5],
];
/// Returns beyond this range add no repulsive potential, metres.
pub const REPULSION_RANGE_M: f32 = 2.5;
/// Closest range the potential is evaluated at (keeps `1/d^2` finite), metres.
const MIN_RANGE_M: f32 = 0.2;
/// Rules: one per combination of labels (5 x 2 x 3 x 3 x 3).
pub const RULES: usize = 270;
/// Features per observation.
pub const FEATURES: usize = 5;

/// The five potential-field features of an observation.
pub fn features(obs: &Observation) -> [f32; FEATURES] {
    let sector = std::f32::consts::TAU / SCAN_SECTORS as f32;
    let floor = 1.0 / (REPULSION_RANGE_M * REPULSION_RANGE_M);
    let (mut fx, mut fy) = (0.0f32, 0.0f32);
    for (s, &r) in obs.scan_m.iter().enumerate() {
        if !(r.is_finite() && r < REPULSION_RANGE_M) {
            continue;
        }
        let d = r.max(MIN_RANGE_M);
        let m = 1.0 / (d * d) - floor;
        let (sin, cos) = (s as f32 * sector).sin_cos();
        fx += m * cos;
        fy += m * sin;
    }
    let finite = |v: f32| if v.is_finite() { v } else { 0.0 };
    [
        finite(obs.goal_bearing_rad()),
        finite(obs.goal_range_m()),
        fx.hypot(fy),
        if fx == 0.0 && fy == 0.0 {
            0.0
        } else {
            fy.atan2(fx)
        },
        finite(obs.altitude_error_m()),
    ]
}

/// Memberships of `x` in triangles centred at `c` (a partition of one; shoulders at the ends).
fn memberships(x: f32, c: &[f32], out: &mut [f32]) {
    out[..c.len()].fill(0.0);
    if x <= c[0] {
        out[0] = 1.0;
        return;
    }
    let last = c.len() - 1;
    if x >= c[last] {
        out[last] = 1.0;
        return;
    }
    for i in 0..last {
        if x < c[i + 1] {
            let t = (x - c[i]) / (c[i + 1] - c[i]);
            out[i] = 1.0 - t;
            out[i + 1] = t;
            return;
        }
    }
}

/// Rule strengths for `x` (product inference; they sum to one). Rule index: labels in feature
/// order, the last feature fastest.
pub fn strengths(x: &[f32; FEATURES], out: &mut [f32; RULES]) {
    let mut mu = [[0.0f32; 5]; FEATURES];
    for (j, c) in CENTRES.iter().enumerate() {
        memberships(x[j], c, &mut mu[j]);
    }
    let mut k = 0;
    for a in &mu[0][..CENTRES[0].len()] {
        for b in &mu[1][..CENTRES[1].len()] {
            for c in &mu[2][..CENTRES[2].len()] {
                for d in &mu[3][..CENTRES[3].len()] {
                    for e in &mu[4][..CENTRES[4].len()] {
                        out[k] = a * b * c * d * e;
                        k += 1;
                    }
                }
            }
        }
    }
}

/// A rule base with its values, ready to fly: the action of the highest `Q(x, a)`.
#[derive(Debug, Clone)]
pub struct FuzzyRuleBase {
    /// `theta[k * actions + a]`: rule `k`'s value of action `a`.
    theta: Vec<f32>,
    actions: Vec<[f32; 3]>,
    w: [f32; RULES],
}

impl FuzzyRuleBase {
    /// A rule base over `actions`; `theta` is `[RULES][actions.len()]`.
    ///
    /// # Errors
    /// A description when the sizes disagree or a value is not finite.
    pub fn new(theta: Vec<f32>, actions: Vec<[f32; 3]>) -> Result<Self, String> {
        if actions.is_empty() || theta.len() != RULES * actions.len() {
            return Err(format!(
                "theta must be [{RULES}][{}], got {} values",
                actions.len(),
                theta.len()
            ));
        }
        if theta.iter().any(|v| !v.is_finite()) {
            return Err("theta has a value that is not finite".into());
        }
        Ok(Self {
            theta,
            actions,
            w: [0.0; RULES],
        })
    }

    /// The action set.
    pub fn actions(&self) -> &[[f32; 3]] {
        &self.actions
    }

    /// Rule values, `[RULES][actions]`.
    pub fn theta(&self) -> &[f32] {
        &self.theta
    }

    /// Bytes held.
    pub fn memory_bytes(&self) -> usize {
        self.theta.len() * 4 + self.actions.len() * 12 + RULES * 4
    }

    /// The index of the action of the highest Q-value for `obs` (the first of equals).
    pub fn greedy(&mut self, obs: &Observation) -> usize {
        strengths(&features(obs), &mut self.w);
        let n = self.actions.len();
        let mut best = (0, f32::NEG_INFINITY);
        for a in 0..n {
            let q: f32 = self
                .w
                .iter()
                .enumerate()
                .filter(|(_, w)| **w > 0.0)
                .map(|(k, w)| w * self.theta[k * n + a])
                .sum();
            if q > best.1 {
                best = (a, q);
            }
        }
        best.0
    }

    /// The greedy action for `obs`. Never allocates.
    pub fn decide(&mut self, obs: &Observation) -> [f32; 3] {
        let i = self.greedy(obs);
        self.actions[i]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strengths_are_a_partition_of_one() {
        let mut w = [0.0; RULES];
        for x in [
            [0.0, 1.0, 3.0, 0.5, 0.1],
            [-3.0, 0.1, 100.0, -3.0, -2.0],
            [0.3, 5.0, 0.0, 0.0, 0.0],
        ] {
            strengths(&x, &mut w);
            let s: f32 = w.iter().sum();
            assert!((s - 1.0).abs() < 1e-5, "{x:?}: {s}");
            assert!(w.iter().all(|v| (0.0..=1.0).contains(v)));
        }
    }

    #[test]
    fn features_see_the_goal_and_the_obstacles() {
        let mut o = Observation::default();
        o.state[0] = 3.0;
        o.state[1] = 0.4;
        o.state[2] = -0.2;
        let f = features(&o);
        assert_eq!([f[0], f[1], f[2], f[4]], [0.4, 3.0, 0.0, -0.2]);
        // A wall 1 m away to the right (sectors around 90 degrees clockwise).
        for s in 15..22 {
            o.scan_m[s] = 1.0;
        }
        let f = features(&o);
        assert!(f[2] > 4.0, "force {}", f[2]);
        assert!(
            (f[3] - std::f32::consts::FRAC_PI_2).abs() < 0.1,
            "direction {}",
            f[3]
        );
        // NaN in the state does not poison the features.
        o.state[1] = f32::NAN;
        assert!(features(&o).iter().all(|v| v.is_finite()));
    }

    #[test]
    fn the_rule_of_the_situation_picks_its_action() {
        let actions = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, 1.0, 0.0]];
        let mut theta = vec![0.0; RULES * 3];
        // Every rule prefers hovering, but the one for "goal ahead, far, no obstacle, level"
        // (labels 2, 1, 0, 1, 1) prefers full speed.
        for k in 0..RULES {
            theta[k * 3] = 0.1;
        }
        let k = (((2 * 2 + 1) * 3) * 3 + 1) * 3 + 1;
        theta[k * 3 + 1] = 1.0;
        let mut rb = FuzzyRuleBase::new(theta, actions).expect("rule base");
        let mut o = Observation::default();
        o.state[0] = 4.0;
        assert_eq!(rb.decide(&o), [1.0, 0.0, 0.0]);
        o.state[1] = 1.5;
        assert_eq!(rb.decide(&o), [0.0, 0.0, 0.0]);
        assert!(FuzzyRuleBase::new(vec![0.0; 5], vec![[0.0; 3]]).is_err());
        assert!(FuzzyRuleBase::new(vec![f32::NAN; RULES], vec![[0.0; 3]]).is_err());
    }
}
