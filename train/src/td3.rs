//! TD3 (Fujimoto et al. 2018; REFERENCE.md section 4): twin critics with clipped double-Q
//! targets, delayed actor updates, target-policy smoothing; Adam; a uniform replay buffer.
//!
//! The networks are `policy::net::batch` networks: flat parameters, batched forward and
//! backward passes over `matrixmultiply`, no allocation after the first update. An earlier
//! version ran on candle; `train/tests/reference/candle_td3.rs` keeps it as the independent
//! implementation that the parity test and the benchmark compare against.
//!
//! Noise comes from the caller's seeded generator, so a seeded run repeats.

use crate::error::{Td3Error, TrainError};
use crate::learner::{
    push_net_moments, restore_net_moments, Behaviour, Chunk, ExportInfo, Learner, PhaseLosses,
};
use policy::net::batch::{Adam, BatchError, BatchNet, Role, Tape, ACTION_LEN};
use policy::net::init::{self, NamedTensor};
use policy::net::manifest::Manifest;
use policy::net::Architecture;
use serde::Deserialize;
use world::rng::Rng;

/// TD3's hyper-parameters (the `[td3]` table of the training config).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Td3Params {
    /// Discount per decision.
    pub gamma: f64,
    /// Polyak factor of the target networks.
    pub tau: f64,
    /// Adam learning rate of the actor.
    pub actor_lr: f64,
    /// Adam learning rate of the critics.
    pub critic_lr: f64,
    /// Transitions per update.
    pub batch: usize,
    /// Replay capacity, transitions.
    pub buffer: usize,
    /// Critic updates per actor (and target) update.
    pub policy_delay: u32,
    /// Target-policy smoothing noise, standard deviation.
    pub target_noise: f64,
    /// Target-policy smoothing noise, clip.
    pub noise_clip: f64,
    /// Exploration noise on the acting policy, standard deviation.
    pub exploration_noise: f64,
}

/// Transitions, kept flat; the oldest are overwritten once full.
#[derive(Debug)]
pub struct Replay {
    cap: usize,
    /// Values per observation row.
    row: usize,
    len: usize,
    next_slot: usize,
    obs: Vec<f32>,
    next_obs: Vec<f32>,
    action: Vec<f32>,
    reward: Vec<f32>,
    not_done: Vec<f32>,
}

/// One transition: normalised observation rows, the action taken, the reward, and whether
/// the episode ended in a terminal state (goal or collision; a timeout is not terminal).
#[derive(Debug, Clone, Copy)]
pub struct Transition<'a> {
    /// Observation row the action was decided on.
    pub obs: &'a [f32],
    /// Action taken, `[vx, yaw_rate, vz_up]`.
    pub action: [f32; 3],
    /// Reward.
    pub reward: f32,
    /// Observation row after the step.
    pub next_obs: &'a [f32],
    /// Goal or collision.
    pub terminal: bool,
}

impl Replay {
    /// An empty buffer for `cap` transitions of observation rows of `row` values (all memory
    /// taken now).
    pub fn new(cap: usize, row: usize) -> Self {
        let cap = cap.max(1);
        Self {
            cap,
            row,
            len: 0,
            next_slot: 0,
            obs: vec![0.0; cap * row],
            next_obs: vec![0.0; cap * row],
            action: vec![0.0; cap * 3],
            reward: vec![0.0; cap],
            not_done: vec![0.0; cap],
        }
    }

    /// Transitions held.
    pub fn len(&self) -> usize {
        self.len
    }

    /// No transitions yet.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Adds a chunk's transitions, in order.
    pub fn push_chunk(&mut self, c: &Chunk) {
        for i in 0..c.len() {
            self.push(&Transition {
                obs: &c.obs[i * self.row..(i + 1) * self.row],
                action: c.action[i],
                reward: c.reward[i],
                next_obs: &c.next[i * self.row..(i + 1) * self.row],
                terminal: c.terminal[i],
            });
        }
    }

    /// Adds one transition.
    pub fn push(&mut self, t: &Transition) {
        let (i, n) = (self.next_slot, self.row);
        self.obs[i * n..(i + 1) * n].copy_from_slice(&t.obs[..n]);
        self.next_obs[i * n..(i + 1) * n].copy_from_slice(&t.next_obs[..n]);
        self.action[i * 3..i * 3 + 3].copy_from_slice(&t.action);
        self.reward[i] = t.reward;
        self.not_done[i] = if t.terminal { 0.0 } else { 1.0 };
        self.next_slot = (i + 1) % self.cap;
        self.len = (self.len + 1).min(self.cap);
    }

    /// Draws `n` transitions uniformly (with replacement) into `out`, consuming one `u64` of
    /// `rng` per transition.
    pub fn sample_into(&self, n: usize, rng: &mut Rng, out: &mut Batch) {
        out.obs.clear();
        out.next_obs.clear();
        out.action.clear();
        out.reward.clear();
        out.not_done.clear();
        for _ in 0..n {
            let i = (rng.next_u64() % self.len.max(1) as u64) as usize;
            let n = self.row;
            out.obs.extend_from_slice(&self.obs[i * n..(i + 1) * n]);
            out.next_obs
                .extend_from_slice(&self.next_obs[i * n..(i + 1) * n]);
            out.action.extend_from_slice(&self.action[i * 3..i * 3 + 3]);
            out.reward.push(self.reward[i]);
            out.not_done.push(self.not_done[i]);
        }
    }
}

/// A sampled batch, row-major.
#[derive(Debug, Default, Clone)]
pub struct Batch {
    /// Observation rows, `[n][row]`.
    pub obs: Vec<f32>,
    /// Next observation rows.
    pub next_obs: Vec<f32>,
    /// Actions, `[n][3]`.
    pub action: Vec<f32>,
    /// Rewards.
    pub reward: Vec<f32>,
    /// 0 after a terminal transition, else 1.
    pub not_done: Vec<f32>,
}

/// Losses of one update (the actor's only on delayed steps).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Losses {
    /// Sum of both critics' mean squared TD errors.
    pub critic: f32,
    /// `-mean Q1(s, pi(s))`, when the actor was updated.
    pub actor: Option<f32>,
}

/// Buffers reused by every update.
#[derive(Debug, Default)]
struct Scratch {
    batch: Batch,
    noise: Vec<f32>,
    next_a: Vec<f32>,
    target: Vec<f32>,
    d_q: Vec<f32>,
    d_a: Vec<f32>,
    g_actor: Vec<f32>,
    g_q1: Vec<f32>,
    g_q2: Vec<f32>,
    t_actor: Tape,
    t_actor_t: Tape,
    t_q1: Tape,
    t_q2: Tape,
    t_q1_t: Tape,
    t_q2_t: Tape,
}

/// The agent: actor, twin critics, their targets and optimisers.
#[derive(Debug)]
pub struct Td3 {
    /// The policy being trained.
    pub actor: BatchNet,
    actor_t: BatchNet,
    q1: BatchNet,
    q2: BatchNet,
    q1_t: BatchNet,
    q2_t: BatchNet,
    opt_actor: Adam,
    opt_q1: Adam,
    opt_q2: Adam,
    params: Td3Params,
    /// Updates done.
    pub updates: u64,
    scratch: Scratch,
}

impl Td3 {
    /// Fresh networks of `arch`'s widths, initialised from `rng` (actor, two critics, then
    /// the targets, which are set to copies).
    ///
    /// # Errors
    /// [`Td3Error::Net`] for an architecture that has no batched passes.
    pub fn new(arch: &Architecture, params: Td3Params, rng: &mut Rng) -> Result<Self, Td3Error> {
        let mut uniform = |lo: f64, hi: f64| rng.uniform(lo, hi);
        let actor = BatchNet::new(arch, Role::Actor, &mut uniform)?;
        // The critics never fly. For an actor with convolutions they are the dense variant:
        // convolution critics would run four of the five networks of an update through the
        // stems (about 15 times the dense cost per update), for a value estimate only.
        let critic_arch = if actor.has_convolutions() {
            init::variant("dense").ok_or(Td3Error::Net(BatchError::Unsupported(
                "no dense variant for the critics",
            )))?
        } else {
            arch.clone()
        };
        let q1 = BatchNet::new(&critic_arch, Role::Critic, &mut uniform)?;
        let q2 = BatchNet::new(&critic_arch, Role::Critic, &mut uniform)?;
        // The targets' own draws are overwritten, but still taken, so a seed gives the same
        // networks as it always did.
        let _ = BatchNet::new(arch, Role::Actor, &mut uniform)?;
        let _ = BatchNet::new(&critic_arch, Role::Critic, &mut uniform)?;
        let _ = BatchNet::new(&critic_arch, Role::Critic, &mut uniform)?;
        let scratch = Scratch {
            g_actor: vec![0.0; actor.params.len()],
            g_q1: vec![0.0; q1.params.len()],
            g_q2: vec![0.0; q2.params.len()],
            ..Scratch::default()
        };
        Ok(Self {
            opt_actor: Adam::new(actor.params.len(), params.actor_lr),
            opt_q1: Adam::new(q1.params.len(), params.critic_lr),
            opt_q2: Adam::new(q2.params.len(), params.critic_lr),
            actor_t: actor.clone(),
            q1_t: q1.clone(),
            q2_t: q2.clone(),
            actor,
            q1,
            q2,
            params,
            updates: 0,
            scratch,
        })
    }

    /// One TD3 update from a batch sampled out of `replay`.
    pub fn update(&mut self, replay: &Replay, rng: &mut Rng) -> Losses {
        let p = self.params;
        let n = p.batch;
        let sc = &mut self.scratch;
        replay.sample_into(n, rng, &mut sc.batch);
        // Target: r + gamma * not_done * min(Q1', Q2')(s', clip(pi'(s') + clip(noise), -1, 1)).
        sc.noise.clear();
        sc.noise.extend(
            (0..n * ACTION_LEN)
                .map(|_| rng.gauss(p.target_noise).clamp(-p.noise_clip, p.noise_clip) as f32),
        );
        let b = &sc.batch;
        let a_t = self.actor_t.forward(&b.next_obs, None, &mut sc.t_actor_t);
        sc.next_a.clear();
        sc.next_a.extend(
            a_t.iter()
                .zip(&sc.noise)
                .map(|(a, e)| (a + e).clamp(-1.0, 1.0)),
        );
        let tq1 = self
            .q1_t
            .forward(&b.next_obs, Some(&sc.next_a), &mut sc.t_q1_t);
        let tq2 = self
            .q2_t
            .forward(&b.next_obs, Some(&sc.next_a), &mut sc.t_q2_t);
        let gamma = p.gamma as f32;
        sc.target.clear();
        sc.target
            .extend((0..n).map(|i| b.reward[i] + gamma * b.not_done[i] * tq1[i].min(tq2[i])));
        // Critics: loss = mean (Q1 - y)^2 + mean (Q2 - y)^2.
        let mut critic = 0.0f32;
        for (net, tape, grads, opt) in [
            (&mut self.q1, &mut sc.t_q1, &mut sc.g_q1, &mut self.opt_q1),
            (&mut self.q2, &mut sc.t_q2, &mut sc.g_q2, &mut self.opt_q2),
        ] {
            critic += fit_critic(net, opt, tape, grads, b, &sc.target, &mut sc.d_q);
        }
        self.updates += 1;
        let mut losses = Losses {
            critic,
            actor: None,
        };
        if self
            .updates
            .is_multiple_of(u64::from(p.policy_delay.max(1)))
        {
            // Actor: loss = -mean Q1(s, pi(s)); the gradient flows through Q1 to the action.
            let a = self.actor.forward(&b.obs, None, &mut sc.t_actor);
            sc.next_a.clear();
            sc.next_a.extend_from_slice(a);
            let q = self.q1.forward(&b.obs, Some(&sc.next_a), &mut sc.t_q1);
            losses.actor = Some(-q.iter().sum::<f32>() / n as f32);
            sc.d_q.clear();
            sc.d_q.resize(n, -1.0 / n as f32);
            sc.d_a.resize(n * ACTION_LEN, 0.0);
            self.q1
                .backward(&b.obs, &mut sc.t_q1, &sc.d_q, None, Some(&mut sc.d_a));
            self.actor.backward(
                &b.obs,
                &mut sc.t_actor,
                &sc.d_a,
                Some(&mut sc.g_actor),
                None,
            );
            self.opt_actor.step(&mut self.actor.params, &sc.g_actor);
            let tau = p.tau as f32;
            self.actor_t.soft_update(&self.actor, tau);
            self.q1_t.soft_update(&self.q1, tau);
            self.q2_t.soft_update(&self.q2, tau);
        }
        losses
    }

    /// Every tensor of the agent by name (networks, targets, optimiser moments per tensor): a
    /// checkpoint.
    pub fn state(&self) -> Vec<NamedTensor> {
        let mut out = Vec::new();
        for (prefix, net) in self.nets() {
            for (n, shape, data) in net.export() {
                out.push((format!("{prefix}.{n}"), shape, data));
            }
        }
        let mut i = 0;
        push_net_moments(&mut out, "adam_actor", &mut i, &self.actor, &self.opt_actor);
        let mut i = 0;
        for (net, opt) in [(&self.q1, &self.opt_q1), (&self.q2, &self.opt_q2)] {
            push_net_moments(&mut out, "adam_critic", &mut i, net, opt);
        }
        out
    }

    /// Restores [`Td3::state`] output (looked up by name) and the update count.
    ///
    /// # Errors
    /// [`Td3Error::Checkpoint`] for a missing or mis-sized tensor.
    pub fn restore(
        &mut self,
        updates: u64,
        get: &dyn Fn(&str) -> Option<Vec<f32>>,
    ) -> Result<(), Td3Error> {
        for (prefix, net) in [
            ("actor", &mut self.actor),
            ("actor_target", &mut self.actor_t),
            ("q1", &mut self.q1),
            ("q2", &mut self.q2),
            ("q1_target", &mut self.q1_t),
            ("q2_target", &mut self.q2_t),
        ] {
            net.import(&format!("{prefix}."), get)
                .map_err(|e| match e {
                    BatchError::Tensor(k) => Td3Error::Checkpoint(k),
                    other => Td3Error::Net(other),
                })?;
        }
        let t = i32::try_from(updates).unwrap_or(i32::MAX);
        let actor_t =
            i32::try_from(updates / u64::from(self.params.policy_delay.max(1))).unwrap_or(i32::MAX);
        let mut i = 0;
        restore_net_moments(get, "adam_actor", &mut i, &self.actor, &mut self.opt_actor)?;
        let mut i = 0;
        restore_net_moments(get, "adam_critic", &mut i, &self.q1, &mut self.opt_q1)?;
        restore_net_moments(get, "adam_critic", &mut i, &self.q2, &mut self.opt_q2)?;
        self.opt_actor.t = actor_t;
        self.opt_q1.t = t;
        self.opt_q2.t = t;
        self.updates = updates;
        Ok(())
    }

    fn nets(&self) -> [(&'static str, &BatchNet); 6] {
        [
            ("actor", &self.actor),
            ("actor_target", &self.actor_t),
            ("q1", &self.q1),
            ("q2", &self.q2),
            ("q1_target", &self.q1_t),
            ("q2_target", &self.q2_t),
        ]
    }
}

/// One Adam step of a critic towards `target` on the batch's (observation, action) pairs:
/// loss `mean (Q - y)^2`, returned. TD3's and SAC's critics both learn this way.
pub(crate) fn fit_critic(
    net: &mut BatchNet,
    opt: &mut Adam,
    tape: &mut Tape,
    grads: &mut [f32],
    b: &Batch,
    target: &[f32],
    d_q: &mut Vec<f32>,
) -> f32 {
    let n = target.len().max(1) as f32;
    let q = net.forward(&b.obs, Some(&b.action), tape);
    d_q.clear();
    let mut sq = 0.0f32;
    for (q, y) in q.iter().zip(target) {
        let e = q - y;
        sq += e * e;
        d_q.push(2.0 * e / n);
    }
    net.backward(&b.obs, tape, d_q, Some(grads), None);
    opt.step(&mut net.params, grads);
    sq / n
}

/// TD3 with its replay buffer, as the training loop drives it.
#[derive(Debug)]
pub struct Td3Learner {
    /// The agent.
    pub td3: Td3,
    replay: Replay,
}

impl Td3Learner {
    /// A fresh agent and an empty buffer.
    ///
    /// # Errors
    /// [`Td3Error::Net`] for an architecture without batched passes.
    pub fn new(arch: &Architecture, params: Td3Params, rng: &mut Rng) -> Result<Self, Td3Error> {
        let td3 = Td3::new(arch, params, rng)?;
        let replay = Replay::new(params.buffer, td3.actor.row_len());
        Ok(Self { td3, replay })
    }
}

impl Learner for Td3Learner {
    fn behaviour(&self, info: &ExportInfo) -> Result<Behaviour, TrainError> {
        let (m, b) = self.export(info)?;
        Ok(Behaviour::Gaussian {
            policy: info.guidance(&m, &b)?,
            sigma: [self.td3.params.exploration_noise; 3],
        })
    }

    fn warmup(&self) -> Option<Behaviour> {
        Some(Behaviour::Random(None))
    }

    fn export(&self, info: &ExportInfo) -> Result<(Manifest, Vec<u8>), TrainError> {
        info.pack(&self.td3.actor.export(), None)
    }

    fn ingest(&mut self, c: &Chunk) {
        self.replay.push_chunk(c);
    }

    fn held(&self) -> usize {
        self.replay.len()
    }

    fn min_batch(&self) -> usize {
        self.td3.params.batch
    }

    fn learn(&mut self, budget: u64, rng: &mut Rng) -> Option<PhaseLosses> {
        if budget == 0 {
            return None;
        }
        let (mut c, mut a, mut na) = (0.0f64, 0.0f64, 0u32);
        for _ in 0..budget {
            let l = self.td3.update(&self.replay, rng);
            c += f64::from(l.critic);
            if let Some(x) = l.actor {
                a += f64::from(x);
                na += 1;
            }
        }
        Some(PhaseLosses {
            critic: (c / budget as f64) as f32,
            actor: if na > 0 {
                (a / f64::from(na)) as f32
            } else {
                f32::NAN
            },
        })
    }

    fn updates(&self) -> u64 {
        self.td3.updates
    }

    fn state(&self) -> Vec<NamedTensor> {
        self.td3.state()
    }

    fn restore(
        &mut self,
        updates: u64,
        get: &dyn Fn(&str) -> Option<Vec<f32>>,
    ) -> Result<(), TrainError> {
        Ok(self.td3.restore(updates, get)?)
    }
}
