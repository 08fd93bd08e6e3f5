//! Soft actor-critic (Haarnoja et al. 2018, with the learned temperature of the second paper):
//! a squashed Gaussian actor `a = tanh(m(s) + sigma(s) e)`, twin soft critics with Polyak
//! targets, and a temperature tuned towards a target entropy. The swarm paper's best learner.
//!
//! The actor is a `policy::net::batch` network with six linear outputs (three means, three log
//! standard deviations); what flies is the deterministic `tanh(m(s))`, exported as an ordinary
//! `sar_actor` by keeping the head's first three rows. Critics, replay and Adam are TD3's.

use crate::error::TrainError;
use crate::learner::{self, Behaviour, Chunk, ExportInfo, Learner, PhaseLosses};
use crate::td3::{fit_critic, Batch, Replay};
use policy::net::batch::{Adam, BatchNet, Role, Tape, ACTION_LEN};
use policy::net::init::NamedTensor;
use policy::net::manifest::Manifest;
use policy::net::Architecture;
use serde::Deserialize;
use world::rng::Rng;

/// SAC's hyper-parameters (the `[sac]` table of the training config).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SacParams {
    /// Discount per decision (TD3's, so the two compare on one return).
    pub gamma: f64,
    /// Polyak factor of the target critics.
    pub tau: f64,
    /// Adam learning rate of the actor.
    pub actor_lr: f64,
    /// Adam learning rate of the critics.
    pub critic_lr: f64,
    /// Adam learning rate of the log temperature.
    pub alpha_lr: f64,
    /// Temperature at the start.
    pub init_alpha: f64,
    /// Target entropy, nats (the usual `-dim(action)`).
    pub target_entropy: f64,
    /// Transitions per update.
    pub batch: usize,
    /// Replay capacity, transitions.
    pub buffer: usize,
}

impl Default for SacParams {
    fn default() -> Self {
        Self {
            gamma: 0.9,
            tau: 0.005,
            actor_lr: 3e-4,
            critic_lr: 3e-4,
            alpha_lr: 3e-4,
            init_alpha: 0.2,
            target_entropy: -3.0,
            batch: 128,
            buffer: 100_000,
        }
    }
}

impl SacParams {
    /// Checks ranges.
    ///
    /// # Errors
    /// [`TrainError::Config`] naming the field.
    pub fn check(&self) -> Result<(), TrainError> {
        let unit = |v: f64| v.is_finite() && v > 0.0 && v <= 1.0;
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !(unit(self.gamma) && unit(self.tau)) {
            return Err(TrainError::Config(
                "sac.gamma/tau: must be in (0, 1]".into(),
            ));
        }
        if !(pos(self.actor_lr)
            && pos(self.critic_lr)
            && pos(self.alpha_lr)
            && pos(self.init_alpha))
        {
            return Err(TrainError::Config(
                "sac.actor_lr/critic_lr/alpha_lr/init_alpha: must be positive".into(),
            ));
        }
        if !self.target_entropy.is_finite() {
            return Err(TrainError::Config(
                "sac.target_entropy: must be finite".into(),
            ));
        }
        if self.batch == 0 || self.buffer < self.batch || self.buffer > 2_000_000 {
            return Err(TrainError::Config(
                "sac.batch/buffer: batch >= 1, batch <= buffer <= 2000000".into(),
            ));
        }
        Ok(())
    }
}

/// Log standard deviations are clamped to this range (sigma from 0.007 to 2.7).
pub const LOG_STD: (f32, f32) = (-5.0, 1.0);
/// Keeps `log(1 - tanh^2)` finite at the bounds.
const SQUASH_EPS: f32 = 1e-6;

/// Per-row sample of the squashed Gaussian.
#[derive(Debug, Clone, Copy, Default)]
struct Sample {
    a: [f32; 3],
    e: [f32; 3],
    sigma: [f32; 3],
    clamped: [bool; 3],
    log_p: f32,
}

/// `tanh(m + sigma e)` and its log-density from a row of the actor's six outputs.
fn sample(out: &[f32], rng: &mut Rng) -> Sample {
    let e = [0; 3].map(|_| rng.gauss(1.0) as f32);
    sample_with(out, e)
}

/// A sample per row of the actor's outputs into `samples`, their actions into `a`.
fn sample_rows(out: &[f32], rng: &mut Rng, samples: &mut Vec<Sample>, a: &mut Vec<f32>) {
    samples.clear();
    a.clear();
    for row in out.chunks_exact(6) {
        let sm = sample(row, rng);
        a.extend_from_slice(&sm.a);
        samples.push(sm);
    }
}

/// [`sample`] for given standard normal draws `e`.
fn sample_with(out: &[f32], e: [f32; 3]) -> Sample {
    let mut s = Sample {
        e,
        ..Sample::default()
    };
    for i in 0..3 {
        let raw = out[3 + i];
        let ls = raw.clamp(LOG_STD.0, LOG_STD.1);
        s.clamped[i] = raw != ls;
        s.sigma[i] = ls.exp();
        s.a[i] = (out[i] + s.sigma[i] * s.e[i]).tanh();
        s.log_p +=
            -0.5 * s.e[i] * s.e[i] - ls - 0.918_938_5 - (1.0 - s.a[i] * s.a[i] + SQUASH_EPS).ln();
    }
    s
}

/// Gradient of one row's actor loss `alpha log pi(a|s) - Q(s, a)` with respect to the actor's
/// six outputs, given the sample and `dQ/da` there (reparameterised: `a = tanh(m + sigma e)`
/// with `e` held), times `scale` (a batch's `1/n`).
fn row_gradient(sm: &Sample, dq_da: [f32; 3], alpha: f32, scale: f32) -> [f32; 6] {
    let mut g = [0.0f32; 6];
    for i in 0..3 {
        let a = sm.a[i];
        let one = 1.0 - a * a;
        // Through tanh; the squash term -log(1 - a^2 + eps) of log pi adds 2a(1-a^2)/(1-a^2+eps).
        let g_u = scale * (alpha * 2.0 * a * one / (one + SQUASH_EPS) - dq_da[i] * one);
        g[i] = g_u;
        // u = m + sigma e, d u / d log sigma = sigma e; the density's -log sigma gives -alpha.
        g[3 + i] = if sm.clamped[i] {
            0.0
        } else {
            g_u * sm.sigma[i] * sm.e[i] - alpha * scale
        };
    }
    g
}

/// The agent: actor, twin critics, their targets, the temperature, the replay buffer.
#[derive(Debug)]
pub struct Sac {
    /// The stochastic actor (six linear outputs).
    pub actor: BatchNet,
    q1: BatchNet,
    q2: BatchNet,
    q1_t: BatchNet,
    q2_t: BatchNet,
    opt_actor: Adam,
    opt_q1: Adam,
    opt_q2: Adam,
    log_alpha: [f32; 1],
    opt_alpha: Adam,
    replay: Replay,
    params: SacParams,
    updates: u64,
    s: Scratch,
}

#[derive(Debug, Default)]
struct Scratch {
    batch: Batch,
    samples: Vec<Sample>,
    a: Vec<f32>,
    target: Vec<f32>,
    q1: Vec<f32>,
    d_q: Vec<f32>,
    d_q2: Vec<f32>,
    d_a: Vec<f32>,
    d_a2: Vec<f32>,
    d_out: Vec<f32>,
    g_actor: Vec<f32>,
    g_q1: Vec<f32>,
    g_q2: Vec<f32>,
    t_actor: Tape,
    t_q1: Tape,
    t_q2: Tape,
    t_q1_t: Tape,
    t_q2_t: Tape,
}

impl Sac {
    /// Fresh networks of `arch`'s widths (dense-branch actors only).
    ///
    /// # Errors
    /// [`TrainError::Export`] for an architecture without batched passes.
    pub fn new(arch: &Architecture, params: SacParams, rng: &mut Rng) -> Result<Self, TrainError> {
        let mut uniform = |lo: f64, hi: f64| rng.uniform(lo, hi);
        let mut net = |role| {
            BatchNet::new(arch, role, &mut uniform).map_err(|e| TrainError::Export(e.to_string()))
        };
        let actor = net(Role::Linear(6))?;
        let q1 = net(Role::Critic)?;
        let q2 = net(Role::Critic)?;
        let s = Scratch {
            g_actor: vec![0.0; actor.params.len()],
            g_q1: vec![0.0; q1.params.len()],
            g_q2: vec![0.0; q2.params.len()],
            ..Scratch::default()
        };
        let replay = Replay::new(params.buffer, actor.row_len());
        Ok(Self {
            opt_actor: Adam::new(actor.params.len(), params.actor_lr),
            opt_q1: Adam::new(q1.params.len(), params.critic_lr),
            opt_q2: Adam::new(q2.params.len(), params.critic_lr),
            log_alpha: [params.init_alpha.ln() as f32],
            opt_alpha: Adam::new(1, params.alpha_lr),
            q1_t: q1.clone(),
            q2_t: q2.clone(),
            actor,
            q1,
            q2,
            replay,
            params,
            updates: 0,
            s,
        })
    }

    /// The temperature now.
    pub fn alpha(&self) -> f32 {
        self.log_alpha[0].exp()
    }

    /// One SAC update from a batch drawn out of the replay buffer; returns (critic, actor)
    /// losses.
    pub fn update(&mut self, rng: &mut Rng) -> (f32, f32) {
        let p = self.params;
        let n = p.batch;
        let s = &mut self.s;
        self.replay.sample_into(n, rng, &mut s.batch);
        let b = &s.batch;
        let alpha = self.log_alpha[0].exp();
        let gamma = p.gamma as f32;
        // Target: r + gamma not_done (min Q'(s', a') - alpha log pi(a'|s')), a' ~ pi(s').
        let out = self.actor.forward(&b.next_obs, None, &mut s.t_actor);
        sample_rows(out, rng, &mut s.samples, &mut s.a);
        let tq1 = self.q1_t.forward(&b.next_obs, Some(&s.a), &mut s.t_q1_t);
        let tq2 = self.q2_t.forward(&b.next_obs, Some(&s.a), &mut s.t_q2_t);
        s.target.clear();
        s.target.extend((0..n).map(|i| {
            let soft = tq1[i].min(tq2[i]) - alpha * s.samples[i].log_p;
            b.reward[i] + gamma * b.not_done[i] * soft
        }));
        let mut critic = 0.0f32;
        for (net, tape, grads, opt) in [
            (&mut self.q1, &mut s.t_q1, &mut s.g_q1, &mut self.opt_q1),
            (&mut self.q2, &mut s.t_q2, &mut s.g_q2, &mut self.opt_q2),
        ] {
            critic += fit_critic(net, opt, tape, grads, b, &s.target, &mut s.d_q);
        }
        // Actor: loss = mean (alpha log pi(a|s) - min Q(s, a)), a = tanh(m + sigma e).
        let out = self.actor.forward(&b.obs, None, &mut s.t_actor);
        sample_rows(out, rng, &mut s.samples, &mut s.a);
        let q1 = self.q1.forward(&b.obs, Some(&s.a), &mut s.t_q1);
        s.q1.clear();
        s.q1.extend_from_slice(q1);
        let q1 = &s.q1;
        let q2 = self.q2.forward(&b.obs, Some(&s.a), &mut s.t_q2);
        // The gradient of the minimum goes through whichever critic is lower on each row.
        s.d_q.clear();
        s.d_q2.clear();
        let mut actor_loss = 0.0f32;
        for r in 0..n {
            let first = q1[r] <= q2[r];
            s.d_q.push(if first { 1.0 } else { 0.0 });
            s.d_q2.push(if first { 0.0 } else { 1.0 });
            actor_loss += alpha * s.samples[r].log_p - q1[r].min(q2[r]);
        }
        s.d_a.resize(n * ACTION_LEN, 0.0);
        s.d_a2.resize(n * ACTION_LEN, 0.0);
        self.q1
            .backward(&b.obs, &mut s.t_q1, &s.d_q, None, Some(&mut s.d_a));
        self.q2
            .backward(&b.obs, &mut s.t_q2, &s.d_q2, None, Some(&mut s.d_a2));
        s.d_out.clear();
        s.d_out.resize(n * 6, 0.0);
        let inv_n = 1.0 / n as f32;
        let mut mean_log_p = 0.0f32;
        for r in 0..n {
            let sm = &s.samples[r];
            mean_log_p += sm.log_p * inv_n;
            let dq_da = [0, 1, 2].map(|i| s.d_a[r * 3 + i] + s.d_a2[r * 3 + i]);
            let g = row_gradient(sm, dq_da, alpha, inv_n);
            s.d_out[r * 6..r * 6 + 6].copy_from_slice(&g);
        }
        self.actor
            .backward(&b.obs, &mut s.t_actor, &s.d_out, Some(&mut s.g_actor), None);
        self.opt_actor.step(&mut self.actor.params, &s.g_actor);
        // Temperature: loss = -log alpha (log pi + target entropy).
        let g_alpha = [-(mean_log_p + p.target_entropy as f32)];
        self.opt_alpha.step(&mut self.log_alpha, &g_alpha);
        let tau = p.tau as f32;
        self.q1_t.soft_update(&self.q1, tau);
        self.q2_t.soft_update(&self.q2, tau);
        self.updates += 1;
        (critic, actor_loss * inv_n)
    }
}

impl Learner for Sac {
    fn behaviour(&self, _: &ExportInfo) -> Result<Behaviour, TrainError> {
        Ok(Behaviour::Squashed {
            net: self.actor.clone(),
            log_std: LOG_STD,
        })
    }

    fn warmup(&self) -> Option<Behaviour> {
        Some(Behaviour::Random(None))
    }

    fn export(&self, info: &ExportInfo) -> Result<(Manifest, Vec<u8>), TrainError> {
        let mut t = self.actor.export();
        learner::keep_head_rows(&mut t, 3);
        info.pack(&t, None)
    }

    fn ingest(&mut self, c: &Chunk) {
        self.replay.push_chunk(c);
    }

    fn held(&self) -> usize {
        self.replay.len()
    }

    fn min_batch(&self) -> usize {
        self.params.batch
    }

    fn learn(&mut self, budget: u64, rng: &mut Rng) -> Option<PhaseLosses> {
        if budget == 0 || self.replay.len() < self.params.batch {
            return None;
        }
        let (mut c, mut a) = (0.0f64, 0.0f64);
        for _ in 0..budget {
            let (lc, la) = self.update(rng);
            c += f64::from(lc);
            a += f64::from(la);
        }
        Some(PhaseLosses {
            critic: (c / budget as f64) as f32,
            actor: (a / budget as f64) as f32,
        })
    }

    fn updates(&self) -> u64 {
        self.updates
    }

    fn state(&self) -> Vec<NamedTensor> {
        let mut v = learner::save_state(
            &[
                ("actor", &self.actor),
                ("q1", &self.q1),
                ("q2", &self.q2),
                ("q1_target", &self.q1_t),
                ("q2_target", &self.q2_t),
            ],
            &[
                ("adam_actor", &self.actor, &self.opt_actor),
                ("adam_q1", &self.q1, &self.opt_q1),
                ("adam_q2", &self.q2, &self.opt_q2),
            ],
        );
        v.push(("log_alpha".into(), vec![1], self.log_alpha.to_vec()));
        v.push(("adam_alpha.m".into(), vec![1], self.opt_alpha.m.clone()));
        v.push(("adam_alpha.v".into(), vec![1], self.opt_alpha.v.clone()));
        v
    }

    fn restore(
        &mut self,
        updates: u64,
        get: &dyn Fn(&str) -> Option<Vec<f32>>,
    ) -> Result<(), TrainError> {
        let t = i32::try_from(updates).unwrap_or(i32::MAX);
        learner::restore_nets(
            &mut [
                ("actor", &mut self.actor),
                ("q1", &mut self.q1),
                ("q2", &mut self.q2),
                ("q1_target", &mut self.q1_t),
                ("q2_target", &mut self.q2_t),
            ],
            get,
        )?;
        learner::restore_moments(
            &mut [
                ("adam_actor", &self.actor, &mut self.opt_actor),
                ("adam_q1", &self.q1, &mut self.opt_q1),
                ("adam_q2", &self.q2, &mut self.opt_q2),
            ],
            t,
            get,
        )?;
        learner::restore_small(
            get,
            &mut [
                ("log_alpha", &mut self.log_alpha[..]),
                ("adam_alpha.m", &mut self.opt_alpha.m[..]),
                ("adam_alpha.v", &mut self.opt_alpha.v[..]),
            ],
        )?;
        self.opt_alpha.t = t;
        self.updates = updates;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use policy::net::{init, INPUT_LEN};

    #[test]
    fn squashed_log_density_integrates_to_one() {
        // One dimension of the squashed Gaussian, integrated over a in (-1, 1) by the density
        // sample() reports for each a (the other two dimensions fixed): about 1.
        let (m, ls) = (0.3f32, -0.7f32);
        let sigma = ls.exp();
        let mut total = 0.0f64;
        let k = 20_000;
        for j in 1..k {
            let a = -1.0 + 2.0 * j as f64 / k as f64;
            let u = a.atanh() as f32;
            let e = (u - m) / sigma;
            let lp = -0.5 * e * e - ls - 0.918_938_5 - (1.0 - (a * a) as f32 + SQUASH_EPS).ln();
            total += f64::from(lp.exp()) * 2.0 / k as f64;
        }
        assert!((total - 1.0).abs() < 1e-2, "{total}");
    }

    /// The hand-derived gradient of the actor's loss against central differences, with a
    /// quadratic stand-in for the critic.
    #[test]
    fn the_actor_gradient_matches_finite_differences() {
        let c = [0.7f32, -1.3, 0.4];
        let q = |a: &[f32; 3]| (0..3).map(|i| c[i] * a[i] - 0.5 * a[i] * a[i]).sum::<f32>();
        let alpha = 0.3f32;
        let loss = |out: &[f32; 6], e: [f32; 3]| {
            let sm = sample_with(out, e);
            f64::from(alpha * sm.log_p - q(&sm.a))
        };
        let e = [0.4f32, -1.1, 0.8];
        for out in [
            [0.2f32, -0.5, 0.9, -1.0, -0.3, -2.0],
            [-1.5, 0.1, 0.0, 0.5, -4.0, 0.2],
        ] {
            let sm = sample_with(&out, e);
            let dq_da = [0, 1, 2].map(|i| c[i] - sm.a[i]);
            let g = row_gradient(&sm, dq_da, alpha, 1.0);
            for j in 0..6 {
                let h = 1e-3f32;
                let (mut up, mut down) = (out, out);
                up[j] += h;
                down[j] -= h;
                let numeric = (loss(&up, e) - loss(&down, e)) / (2.0 * f64::from(h));
                assert!(
                    (numeric - f64::from(g[j])).abs() < 2e-3 * (1.0 + numeric.abs()),
                    "output {j}: numeric {numeric}, analytic {}",
                    g[j]
                );
            }
        }
    }

    #[test]
    fn learns_and_exports_a_flyable_actor() {
        let arch = init::variant("dense").expect("dense");
        let mut rng = Rng::new(3);
        let mut sac = Sac::new(
            &arch,
            SacParams {
                batch: 8,
                buffer: 64,
                ..SacParams::default()
            },
            &mut rng,
        )
        .expect("sac");
        let mut c = Chunk::default();
        for i in 0..32 {
            let row: Vec<f32> = (0..INPUT_LEN)
                .map(|k| ((i * 7 + k) % 13) as f32 / 13.0)
                .collect();
            c.obs.extend_from_slice(&row);
            c.next.extend_from_slice(&row);
            c.action.push([0.1, -0.2, 0.0]);
            c.reward.push(if i % 2 == 0 { 1.0 } else { -1.0 });
            c.terminal.push(i % 8 == 7);
        }
        sac.ingest(&c);
        let before = sac.alpha();
        let l = sac.learn(20, &mut rng).expect("learned");
        assert!(l.critic.is_finite() && l.actor.is_finite());
        assert_ne!(sac.alpha(), before, "the temperature moves");
        let info = ExportInfo {
            arch,
            norm: crate::learner::normalisation(true),
            decision_hz: 10.0,
            trained_by: "test".into(),
        };
        let (m, b) = sac.export(&info).expect("export");
        assert!(m.discrete_actions.is_none());
        info.guidance(&m, &b).expect("the flight loader takes it");
    }
}
