//! Fuzzy rule-base Q(lambda), the fuzzy co-evolution paper's learner (REFERENCE.md section 8),
//! as a baseline: `Q(x, a) = sum_k w_k(x) theta_k(a)` over the rules of `policy::fuzzy`, and
//! the paper's discounted Q(lambda) update (its equation 8): every rule's value of the action
//! taken collects an eligibility trace `sum (gamma lambda)^(t - tau) w_k(x_tau)` and moves by
//! `alpha delta` times it. Traces restart at each episode (and at each chunk of the loop, whose
//! transitions it learns from in order).
//!
//! The paper co-evolves two rule bases (sensor pointing and team motion); one vehicle on a
//! navigation task has only the motion one. Its actions are the DQN family's discrete set.

use crate::dqn::action_set;
use crate::error::TrainError;
use crate::learner::{self, Behaviour, Chunk, ExportInfo, Learner, PhaseLosses};
use policy::fuzzy::{self, RULES};
use policy::net::init::NamedTensor;
use policy::net::manifest::{Manifest, Normalisation};
use policy::net::{denormalise_row, Architecture, INPUT_LEN};
use policy::obs::Observation;
use serde::Deserialize;
use world::rng::Rng;

/// Q(lambda)'s hyper-parameters (the `[fuzzy]` table).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FuzzyParams {
    /// Discount per decision (TD3's).
    pub gamma: f64,
    /// Trace decay.
    pub lambda: f64,
    /// Step size of the rule values.
    pub lr: f64,
    /// Probability of a random action after the warm-up...
    pub epsilon_start: f64,
    /// ...falling linearly to this...
    pub epsilon_end: f64,
    /// ...over this many collected states.
    pub epsilon_states: u64,
}

impl Default for FuzzyParams {
    fn default() -> Self {
        Self {
            gamma: 0.9,
            lambda: 0.8,
            lr: 0.05,
            epsilon_start: 0.5,
            epsilon_end: 0.05,
            epsilon_states: 50_000,
        }
    }
}

impl FuzzyParams {
    /// Checks ranges.
    ///
    /// # Errors
    /// [`TrainError::Config`] naming the field.
    pub fn check(&self) -> Result<(), TrainError> {
        let unit = |v: f64| v.is_finite() && v > 0.0 && v <= 1.0;
        let prob = |v: f64| v.is_finite() && (0.0..=1.0).contains(&v);
        if !(unit(self.gamma) && prob(self.lambda) && unit(self.lr)) {
            return Err(TrainError::Config(
                "fuzzy.gamma/lr in (0, 1], fuzzy.lambda in [0, 1]".into(),
            ));
        }
        if !(prob(self.epsilon_start) && prob(self.epsilon_end)) {
            return Err(TrainError::Config(
                "fuzzy.epsilon_start/epsilon_end: must be in [0, 1]".into(),
            ));
        }
        Ok(())
    }
}

/// One transition as the rule base sees it.
#[derive(Debug, Clone)]
struct Step {
    w: Box<[f32; RULES]>,
    w_next: Box<[f32; RULES]>,
    action: usize,
    reward: f32,
    terminal: bool,
    /// No trace flows over this step (episode end, or a chunk's last step).
    cut: bool,
}

/// The learner.
#[derive(Debug)]
pub struct FuzzyQ {
    theta: Vec<f32>,
    trace: Vec<f32>,
    actions: Vec<[f32; 3]>,
    norm: Normalisation,
    params: FuzzyParams,
    pending: Vec<Step>,
    updates: u64,
    ingested: u64,
    obs: Observation,
}

impl FuzzyQ {
    /// Zero rule values; `norm` is the loop's (its rows are read back into observations).
    pub fn new(params: FuzzyParams, norm: Normalisation) -> Self {
        let actions = action_set();
        let n = RULES * actions.len();
        Self {
            theta: vec![0.0; n],
            trace: vec![0.0; n],
            actions,
            norm,
            params,
            pending: Vec::new(),
            updates: 0,
            ingested: 0,
            obs: Observation::default(),
        }
    }

    fn strengths(&mut self, row: &[f32]) -> Box<[f32; RULES]> {
        denormalise_row(&self.norm, row, &mut self.obs);
        let mut w = Box::new([0.0f32; RULES]);
        fuzzy::strengths(&fuzzy::features(&self.obs), &mut w);
        w
    }

    fn q(&self, w: &[f32; RULES], a: usize) -> f32 {
        let n = self.actions.len();
        w.iter()
            .enumerate()
            .filter(|(_, w)| **w > 0.0)
            .map(|(k, w)| w * self.theta[k * n + a])
            .sum()
    }

    /// The exploration rate now.
    pub fn epsilon(&self) -> f64 {
        let p = &self.params;
        let f = (self.ingested as f64 / p.epsilon_states.max(1) as f64).min(1.0);
        p.epsilon_start + (p.epsilon_end - p.epsilon_start) * f
    }
}

impl Learner for FuzzyQ {
    fn behaviour(&self, info: &ExportInfo) -> Result<Behaviour, TrainError> {
        learner::epsilon_greedy(self.export(info)?, info, self.epsilon(), &self.actions)
    }

    fn warmup(&self) -> Option<Behaviour> {
        Some(Behaviour::Random(Some(self.actions.clone())))
    }

    fn export(&self, info: &ExportInfo) -> Result<(Manifest, Vec<u8>), TrainError> {
        let mut i = info.clone();
        i.arch = Architecture::FuzzyRules {
            features_version: fuzzy::FEATURES_VERSION,
            rules: RULES,
        };
        let t: Vec<NamedTensor> = vec![(
            "theta".into(),
            vec![RULES, self.actions.len()],
            self.theta.clone(),
        )];
        i.pack(&t, Some(self.actions.clone()))
    }

    fn ingest(&mut self, c: &Chunk) {
        for t in 0..c.len() {
            let w = self.strengths(&c.obs[t * INPUT_LEN..(t + 1) * INPUT_LEN]);
            let w_next = self.strengths(&c.next[t * INPUT_LEN..(t + 1) * INPUT_LEN]);
            let action = crate::dqn::index_of(&self.actions, &c.action[t]);
            self.pending.push(Step {
                w,
                w_next,
                action,
                reward: c.reward[t],
                terminal: c.terminal[t],
                cut: c.ended[t] || t + 1 == c.len(),
            });
        }
        self.ingested += c.len() as u64;
    }

    fn held(&self) -> usize {
        self.pending.len()
    }

    fn min_batch(&self) -> usize {
        1
    }

    fn learn(&mut self, _budget: u64, _rng: &mut Rng) -> Option<PhaseLosses> {
        if self.pending.is_empty() {
            return None;
        }
        let p = self.params;
        let (gamma, decay, lr) = (p.gamma as f32, (p.gamma * p.lambda) as f32, p.lr as f32);
        let n = self.actions.len();
        let steps = std::mem::take(&mut self.pending);
        let mut sq = 0.0f64;
        for s in &steps {
            let q = self.q(&s.w, s.action);
            let boot = if s.terminal {
                0.0
            } else {
                (0..n)
                    .map(|a| self.q(&s.w_next, a))
                    .fold(f32::NEG_INFINITY, f32::max)
            };
            let delta = s.reward + gamma * boot - q;
            sq += f64::from(delta * delta);
            for e in &mut self.trace {
                *e *= decay;
            }
            for (k, w) in s.w.iter().enumerate() {
                self.trace[k * n + s.action] += w;
            }
            for (th, e) in self.theta.iter_mut().zip(&self.trace) {
                *th += lr * delta * e;
            }
            if s.cut {
                self.trace.fill(0.0);
            }
            self.updates += 1;
        }
        Some(PhaseLosses {
            critic: (sq / steps.len() as f64) as f32,
            actor: f32::NAN,
        })
    }

    fn updates(&self) -> u64 {
        self.updates
    }

    fn state(&self) -> Vec<NamedTensor> {
        vec![(
            "theta".into(),
            vec![RULES, self.actions.len()],
            self.theta.clone(),
        )]
    }

    fn restore(
        &mut self,
        updates: u64,
        get: &dyn Fn(&str) -> Option<Vec<f32>>,
    ) -> Result<(), TrainError> {
        match get("theta") {
            Some(v) if v.len() == self.theta.len() => self.theta = v,
            _ => {
                return Err(TrainError::Checkpoint {
                    path: "checkpoint.safetensors".into(),
                    reason: "tensor `theta` is missing or has the wrong shape".into(),
                })
            }
        }
        self.updates = updates;
        self.ingested = updates;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two situations (goal to the left, goal to the right); the reward pays turning towards
    /// the goal. The greedy actions must turn the right way after learning.
    #[test]
    fn learns_to_turn_towards_the_goal() {
        let norm = crate::learner::normalisation(true);
        let mut f = FuzzyQ::new(FuzzyParams::default(), norm.clone());
        let actions = action_set();
        let mut rng = Rng::new(4);
        for _ in 0..20 {
            let mut c = Chunk::default();
            for i in 0..200 {
                let mut o = Observation::default();
                o.state[0] = 3.0;
                o.state[1] = if i % 2 == 0 { -1.0 } else { 1.0 };
                let mut row = vec![0.0; INPUT_LEN];
                policy::net::normalise_row(&norm, &o, &mut row);
                let a = actions[(rng.next_u64() % 45) as usize];
                c.obs.extend_from_slice(&row);
                c.next.extend_from_slice(&row);
                c.action.push(a);
                c.reward.push(a[1] * o.state[1].signum());
                c.terminal.push(true);
                c.ended.push(true);
            }
            f.ingest(&c);
            f.learn(0, &mut rng).expect("learned");
        }
        let info = ExportInfo {
            arch: policy::net::init::variant("dense").expect("dense"),
            norm,
            decision_hz: 10.0,
            trained_by: "test".into(),
        };
        let (m, b) = f.export(&info).expect("export");
        let mut g = info.guidance(&m, &b).expect("flies");
        use policy::Guidance;
        let mut o = Observation::default();
        o.state[0] = 3.0;
        o.state[1] = -1.0;
        assert_eq!(g.decide(&o).yaw_rate, -1.0);
        o.state[1] = 1.0;
        assert_eq!(g.decide(&o).yaw_rate, 1.0);
    }
}
