//! Proximal policy optimisation (Schulman et al. 2017): the clipped surrogate objective over
//! rollouts, advantages by GAE(lambda), a state-value network, a Gaussian policy whose mean is
//! the tanh actor that flies and whose log standard deviations are learned parameters of their
//! own (independent of the state, as in the paper's continuous-control runs).
//!
//! The training loop learns while the next chunk is collected, so a chunk is collected by the
//! policy of one learning phase before the one it is learned in. Each transition keeps the
//! log-probability under the policy that chose it, and the ratio is taken against that: the
//! clip bounds the step from the behaviour, as PPO's does.

use crate::error::TrainError;
use crate::learner::{self, gauss_log_prob, Behaviour, Chunk, ExportInfo, Learner, PhaseLosses};
use policy::net::batch::{Adam, BatchNet, Role, Tape, ACTION_LEN};
use policy::net::init::NamedTensor;
use policy::net::manifest::Manifest;
use policy::net::{Architecture, INPUT_LEN};
use serde::Deserialize;
use world::rng::Rng;

/// PPO's hyper-parameters (the `[ppo]` table of the training config).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoParams {
    /// Discount per decision.
    pub gamma: f64,
    /// GAE's lambda.
    pub lambda: f64,
    /// Clip range of the probability ratio.
    pub clip: f64,
    /// Transitions per rollout (learned from, then dropped).
    pub rollout: usize,
    /// Passes over each rollout.
    pub epochs: u32,
    /// Transitions per gradient step.
    pub minibatch: usize,
    /// Adam learning rate of the actor and the log standard deviations.
    pub actor_lr: f64,
    /// Adam learning rate of the value network.
    pub value_lr: f64,
    /// Standard deviation of the policy at the start (action units).
    pub init_std: f64,
    /// Weight of the entropy bonus.
    pub entropy_coef: f64,
}

impl Default for PpoParams {
    fn default() -> Self {
        Self {
            gamma: 0.95,
            lambda: 0.95,
            clip: 0.2,
            rollout: 2000,
            epochs: 10,
            minibatch: 64,
            actor_lr: 3e-4,
            value_lr: 1e-3,
            init_std: 0.4,
            entropy_coef: 0.0,
        }
    }
}

impl PpoParams {
    /// Checks ranges.
    ///
    /// # Errors
    /// [`TrainError::Config`] naming the field.
    pub fn check(&self) -> Result<(), TrainError> {
        let unit = |v: f64| v.is_finite() && v > 0.0 && v <= 1.0;
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !(unit(self.gamma) && unit(self.lambda) && unit(self.clip)) {
            return Err(TrainError::Config(
                "ppo.gamma/lambda/clip: must be in (0, 1]".into(),
            ));
        }
        if !(pos(self.actor_lr) && pos(self.value_lr) && pos(self.init_std) && self.init_std <= 2.0)
        {
            return Err(TrainError::Config(
                "ppo.actor_lr/value_lr/init_std: positive, init_std at most 2".into(),
            ));
        }
        if !(self.entropy_coef.is_finite() && self.entropy_coef >= 0.0) {
            return Err(TrainError::Config("ppo.entropy_coef: must be >= 0".into()));
        }
        if self.minibatch == 0
            || self.rollout < self.minibatch
            || self.rollout > 1_000_000
            || self.epochs == 0
            || self.epochs > 100
        {
            return Err(TrainError::Config(
                "ppo.rollout/minibatch/epochs: 1 <= minibatch <= rollout <= 1000000, epochs 1..=100"
                    .into(),
            ));
        }
        Ok(())
    }
}

/// One transition's clipped-surrogate loss `-min(r A, clip(r, 1 - c, 1 + c) A)`,
/// `r = pi(raw | mean, sigma) / pi_old`, and its gradient with respect to the mean and the log
/// standard deviations, times `scale` (a minibatch's `1/n`).
fn surrogate_row(
    raw: &[f32; 3],
    mean: &[f32; 3],
    log_std: &[f32; 3],
    (log_p_old, adv): (f32, f32),
    clip: f32,
    scale: f32,
) -> (f32, [f32; 3], [f32; 3]) {
    let lp = gauss_log_prob(raw, mean, log_std);
    let ratio = (lp - log_p_old).exp();
    let clipped = ratio.clamp(1.0 - clip, 1.0 + clip);
    let loss = -(ratio * adv).min(clipped * adv);
    let (mut d_mean, mut d_ls) = ([0.0f32; 3], [0.0f32; 3]);
    // The unclipped term is the minimum unless the ratio left the band on the side the
    // advantage pushes it; there the loss is flat.
    let active = !((adv > 0.0 && ratio > 1.0 + clip) || (adv < 0.0 && ratio < 1.0 - clip));
    if active {
        let d_lp = -ratio * adv * scale;
        for j in 0..3 {
            let sig2 = (2.0 * log_std[j]).exp();
            let diff = raw[j] - mean[j];
            d_mean[j] = d_lp * diff / sig2;
            d_ls[j] = d_lp * (diff * diff / sig2 - 1.0);
        }
    }
    (loss, d_mean, d_ls)
}

/// The agent and the rollout it is gathering.
#[derive(Debug)]
pub struct Ppo {
    /// The policy's mean (the actor that flies).
    pub actor: BatchNet,
    value: BatchNet,
    log_std: [f32; 3],
    opt_actor: Adam,
    opt_value: Adam,
    opt_std: Adam,
    params: PpoParams,
    updates: u64,
    // The rollout, in the order of the chunks.
    obs: Vec<f32>,
    next: Vec<f32>,
    raw: Vec<[f32; 3]>,
    log_p_old: Vec<f32>,
    reward: Vec<f32>,
    terminal: Vec<bool>,
    /// No advantage flows back over this step (episode end, or a chunk's last step).
    cut: Vec<bool>,
    s: Scratch,
}

#[derive(Debug, Default)]
struct Scratch {
    v: Vec<f32>,
    v_next: Vec<f32>,
    adv: Vec<f32>,
    ret: Vec<f32>,
    order: Vec<usize>,
    x: Vec<f32>,
    d_out: Vec<f32>,
    d_v: Vec<f32>,
    g_actor: Vec<f32>,
    g_value: Vec<f32>,
    t_actor: Tape,
    t_value: Tape,
}

/// Rows per forward pass when the whole rollout is valued.
const VALUE_BLOCK: usize = 500;

impl Ppo {
    /// Fresh networks of `arch`'s widths (dense-branch actors only).
    ///
    /// # Errors
    /// [`TrainError::Export`] for an architecture without batched passes.
    pub fn new(arch: &Architecture, params: PpoParams, rng: &mut Rng) -> Result<Self, TrainError> {
        let mut uniform = |lo: f64, hi: f64| rng.uniform(lo, hi);
        let actor = BatchNet::new(arch, Role::Actor, &mut uniform)
            .map_err(|e| TrainError::Export(e.to_string()))?;
        let value = BatchNet::new(arch, Role::Linear(1), &mut uniform)
            .map_err(|e| TrainError::Export(e.to_string()))?;
        let s = Scratch {
            g_actor: vec![0.0; actor.params.len()],
            g_value: vec![0.0; value.params.len()],
            ..Scratch::default()
        };
        Ok(Self {
            opt_actor: Adam::new(actor.params.len(), params.actor_lr),
            opt_value: Adam::new(value.params.len(), params.value_lr),
            opt_std: Adam::new(3, params.actor_lr),
            log_std: [params.init_std.ln() as f32; 3],
            actor,
            value,
            params,
            updates: 0,
            obs: Vec::new(),
            next: Vec::new(),
            raw: Vec::new(),
            log_p_old: Vec::new(),
            reward: Vec::new(),
            terminal: Vec::new(),
            cut: Vec::new(),
            s,
        })
    }

    /// The policy's standard deviations now.
    pub fn sigma(&self) -> [f64; 3] {
        self.log_std.map(|l| f64::from(l.exp()))
    }

    fn value_of(&mut self, rows: &[f32], out: &mut Vec<f32>) {
        out.clear();
        for block in rows.chunks(VALUE_BLOCK * INPUT_LEN) {
            let v = self.value.forward(block, None, &mut self.s.t_value);
            out.extend_from_slice(v);
        }
    }

    /// Learns from the rollout: GAE, then `epochs` passes of minibatches. Returns (value loss,
    /// surrogate loss).
    fn learn_rollout(&mut self, rng: &mut Rng) -> (f32, f32) {
        let p = self.params;
        let n = self.reward.len();
        let (mut v, mut v_next) = (
            std::mem::take(&mut self.s.v),
            std::mem::take(&mut self.s.v_next),
        );
        let obs = std::mem::take(&mut self.obs);
        let next = std::mem::take(&mut self.next);
        self.value_of(&obs, &mut v);
        self.value_of(&next, &mut v_next);
        let (gamma, lam) = (p.gamma as f32, p.lambda as f32);
        let s = &mut self.s;
        s.adv.clear();
        s.adv.resize(n, 0.0);
        let mut run = 0.0f32;
        for t in (0..n).rev() {
            let boot = if self.terminal[t] {
                0.0
            } else {
                gamma * v_next[t]
            };
            let delta = self.reward[t] + boot - v[t];
            if self.cut[t] {
                run = 0.0;
            }
            run = delta + gamma * lam * run;
            s.adv[t] = run;
        }
        s.ret.clear();
        s.ret.extend(s.adv.iter().zip(&v).map(|(a, v)| a + v));
        let mean = s.adv.iter().sum::<f32>() / n as f32;
        let var = s.adv.iter().map(|a| (a - mean) * (a - mean)).sum::<f32>() / n as f32;
        let std = var.sqrt().max(1e-6);
        for a in &mut s.adv {
            *a = (*a - mean) / std;
        }
        s.order.clear();
        s.order.extend(0..n);
        let mb = p.minibatch;
        let (mut vl, mut pl, mut steps) = (0.0f64, 0.0f64, 0u32);
        let clip = p.clip as f32;
        for _ in 0..p.epochs {
            rng.shuffle(&mut s.order);
            for idx in s.order.chunks(mb) {
                let m = idx.len();
                let inv = 1.0 / m as f32;
                s.x.clear();
                for &i in idx {
                    s.x.extend_from_slice(&obs[i * INPUT_LEN..(i + 1) * INPUT_LEN]);
                }
                // Surrogate: -min(r A, clip(r) A), r = pi(raw | s) / pi_old(raw | s).
                let mu = self.actor.forward(&s.x, None, &mut s.t_actor);
                s.d_out.clear();
                s.d_out.resize(m * ACTION_LEN, 0.0);
                let mut g_std = [0.0f32; 3];
                let mut surrogate = 0.0f32;
                for (k, &i) in idx.iter().enumerate() {
                    let mean = [mu[k * 3], mu[k * 3 + 1], mu[k * 3 + 2]];
                    let (loss, d_mean, d_ls) = surrogate_row(
                        &self.raw[i],
                        &mean,
                        &self.log_std,
                        (self.log_p_old[i], s.adv[i]),
                        clip,
                        inv,
                    );
                    surrogate += loss * inv;
                    s.d_out[k * 3..k * 3 + 3].copy_from_slice(&d_mean);
                    for j in 0..3 {
                        g_std[j] += d_ls[j];
                    }
                }
                // Entropy bonus: the Gaussian's entropy is sum log sigma + const.
                for g in &mut g_std {
                    *g -= p.entropy_coef as f32;
                }
                self.actor
                    .backward(&s.x, &mut s.t_actor, &s.d_out, Some(&mut s.g_actor), None);
                self.opt_actor.step(&mut self.actor.params, &s.g_actor);
                self.opt_std.step(&mut self.log_std, &g_std);
                for l in &mut self.log_std {
                    *l = l.clamp(-5.0, 1.0);
                }
                // Value: mean (V(s) - R)^2.
                let vv = self.value.forward(&s.x, None, &mut s.t_value);
                s.d_v.clear();
                let mut sq = 0.0f32;
                for (k, &i) in idx.iter().enumerate() {
                    let e = vv[k] - s.ret[i];
                    sq += e * e * inv;
                    s.d_v.push(2.0 * e * inv);
                }
                self.value
                    .backward(&s.x, &mut s.t_value, &s.d_v, Some(&mut s.g_value), None);
                self.opt_value.step(&mut self.value.params, &s.g_value);
                vl += f64::from(sq);
                pl += f64::from(surrogate);
                steps += 1;
                self.updates += 1;
            }
        }
        // The rollout is spent; keep the buffers' memory for the next.
        self.obs = obs;
        self.next = next;
        self.obs.clear();
        self.next.clear();
        self.raw.clear();
        self.log_p_old.clear();
        self.reward.clear();
        self.terminal.clear();
        self.cut.clear();
        self.s.v = v;
        self.s.v_next = v_next;
        let k = f64::from(steps.max(1));
        ((vl / k) as f32, (pl / k) as f32)
    }
}

impl Learner for Ppo {
    fn behaviour(&self, info: &ExportInfo) -> Result<Behaviour, TrainError> {
        let (m, b) = self.export(info)?;
        Ok(Behaviour::Gaussian {
            policy: info.guidance(&m, &b)?,
            sigma: self.sigma(),
        })
    }

    fn warmup(&self) -> Option<Behaviour> {
        None
    }

    fn export(&self, info: &ExportInfo) -> Result<(Manifest, Vec<u8>), TrainError> {
        info.pack(&self.actor.export(), None)
    }

    fn ingest(&mut self, c: &Chunk) {
        let ls = c.sigma.map(|s| s.max(1e-6).ln() as f32);
        for i in 0..c.len() {
            self.log_p_old
                .push(gauss_log_prob(&c.raw[i], &c.mean[i], &ls));
            self.cut.push(c.ended[i] || i + 1 == c.len());
        }
        self.obs.extend_from_slice(&c.obs);
        self.next.extend_from_slice(&c.next);
        self.raw.extend_from_slice(&c.raw);
        self.reward.extend_from_slice(&c.reward);
        self.terminal.extend_from_slice(&c.terminal);
    }

    fn held(&self) -> usize {
        self.reward.len()
    }

    fn min_batch(&self) -> usize {
        0
    }

    fn learn(&mut self, _budget: u64, rng: &mut Rng) -> Option<PhaseLosses> {
        if self.reward.len() < self.params.rollout {
            return None;
        }
        let (v, p) = self.learn_rollout(rng);
        Some(PhaseLosses {
            critic: v,
            actor: p,
        })
    }

    fn updates(&self) -> u64 {
        self.updates
    }

    fn state(&self) -> Vec<NamedTensor> {
        let mut v = learner::save_state(
            &[("actor", &self.actor), ("value", &self.value)],
            &[
                ("adam_actor", &self.actor, &self.opt_actor),
                ("adam_value", &self.value, &self.opt_value),
            ],
        );
        v.push(("log_std".into(), vec![3], self.log_std.to_vec()));
        v.push(("adam_std.m".into(), vec![3], self.opt_std.m.clone()));
        v.push(("adam_std.v".into(), vec![3], self.opt_std.v.clone()));
        v
    }

    fn restore(
        &mut self,
        updates: u64,
        get: &dyn Fn(&str) -> Option<Vec<f32>>,
    ) -> Result<(), TrainError> {
        let t = i32::try_from(updates).unwrap_or(i32::MAX);
        learner::restore_nets(
            &mut [("actor", &mut self.actor), ("value", &mut self.value)],
            get,
        )?;
        learner::restore_moments(
            &mut [
                ("adam_actor", &self.actor, &mut self.opt_actor),
                ("adam_value", &self.value, &mut self.opt_value),
            ],
            t,
            get,
        )?;
        learner::restore_small(
            get,
            &mut [
                ("log_std", &mut self.log_std[..]),
                ("adam_std.m", &mut self.opt_std.m[..]),
                ("adam_std.v", &mut self.opt_std.v[..]),
            ],
        )?;
        self.opt_std.t = t;
        self.updates = updates;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use policy::net::init;

    /// The surrogate's hand-written gradient against central differences, inside the clip
    /// band, outside it on the flat side, and for both signs of the advantage.
    #[test]
    fn the_surrogate_gradient_matches_finite_differences() {
        let raw = [0.3f32, -0.4, 0.9];
        let mean0 = [0.1f32, -0.2, 0.5];
        let ls0 = [-0.9f32, -1.1, -0.7];
        let lp0 = gauss_log_prob(&raw, &mean0, &ls0);
        for (shift, adv) in [
            (0.0f32, 1.3f32),
            (0.0, -0.8),
            (0.05, 2.0),
            (-0.05, -1.0),
            (0.6, 1.0),
            (-0.5, 1.0),
            (0.5, -1.0),
        ] {
            let old = lp0 + shift;
            let (_, dm, dl) = surrogate_row(&raw, &mean0, &ls0, (old, adv), 0.2, 1.0);
            let h = 1e-3f32;
            for j in 0..6 {
                let f = |d: f32| {
                    let (mut m, mut l) = (mean0, ls0);
                    if j < 3 {
                        m[j] += d;
                    } else {
                        l[j - 3] += d;
                    }
                    f64::from(surrogate_row(&raw, &m, &l, (old, adv), 0.2, 1.0).0)
                };
                let numeric = (f(h) - f(-h)) / (2.0 * f64::from(h));
                let analytic = f64::from(if j < 3 { dm[j] } else { dl[j - 3] });
                assert!(
                    (numeric - analytic).abs() < 3e-3 * (1.0 + numeric.abs()),
                    "shift {shift} adv {adv} param {j}: numeric {numeric}, analytic {analytic}"
                );
            }
        }
    }

    /// A one-state bandit: the action's first entry is rewarded for being near 0.5. PPO's mean
    /// must move there from wherever it starts.
    #[test]
    fn moves_the_mean_towards_the_rewarded_action() {
        let arch = init::variant("dense").expect("dense");
        let mut rng = Rng::new(5);
        let mut ppo = Ppo::new(
            &arch,
            PpoParams {
                rollout: 256,
                minibatch: 64,
                epochs: 4,
                actor_lr: 3e-3,
                ..PpoParams::default()
            },
            &mut rng,
        )
        .expect("ppo");
        let row = vec![0.2f32; INPUT_LEN];
        let mut tape = Tape::default();
        let start = ppo.actor.forward(&row, None, &mut tape)[0];
        for _ in 0..15 {
            let mean = ppo.actor.forward(&row, None, &mut tape);
            let mean = [mean[0], mean[1], mean[2]];
            let sigma = ppo.sigma();
            let mut c = Chunk {
                sigma,
                ..Chunk::default()
            };
            for _ in 0..256 {
                let raw = [0, 1, 2].map(|j| mean[j] + rng.gauss(sigma[j]) as f32);
                c.obs.extend_from_slice(&row);
                c.next.extend_from_slice(&row);
                c.raw.push(raw);
                c.mean.push(mean);
                c.action.push(raw.map(|x| x.clamp(-1.0, 1.0)));
                c.reward.push(-(raw[0] - 0.5).powi(2));
                c.terminal.push(true);
                c.ended.push(true);
            }
            ppo.ingest(&c);
            let l = ppo.learn(0, &mut rng).expect("a whole rollout");
            assert!(l.critic.is_finite() && l.actor.is_finite());
        }
        let end = ppo.actor.forward(&row, None, &mut tape)[0];
        assert!(
            (end - 0.5).abs() < 0.15 && (end - 0.5).abs() < (start - 0.5).abs(),
            "mean {start} -> {end}"
        );
    }
}
