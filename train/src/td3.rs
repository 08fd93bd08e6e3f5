//! TD3 (Fujimoto et al. 2018; REFERENCE.md section 4): twin critics with clipped double-Q
//! targets, delayed actor updates, target-policy smoothing; Adam; a uniform replay buffer.
//!
//! Noise comes from the caller's seeded generator (not candle's), so a seeded run repeats.

use crate::nets::{BranchNet, NetError, Role};
use candle_core::backprop::GradStore;
use candle_core::{Device, Result, Tensor, Var};
use policy::net::init::NamedTensor;
use policy::net::{Architecture, INPUT_LEN};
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

/// Adam over a list of variables.
#[derive(Debug)]
struct Adam {
    vars: Vec<Var>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    lr: f64,
    t: i32,
}

impl Adam {
    const B1: f64 = 0.9;
    const B2: f64 = 0.999;
    const EPS: f64 = 1e-8;

    fn new(vars: Vec<Var>, lr: f64) -> Result<Self> {
        let m = vars
            .iter()
            .map(|v| v.as_tensor().zeros_like())
            .collect::<Result<Vec<_>>>()?;
        let v = m.clone();
        Ok(Self {
            vars,
            m,
            v,
            lr,
            t: 0,
        })
    }

    fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.t += 1;
        let c1 = 1.0 - Self::B1.powi(self.t);
        let c2 = 1.0 - Self::B2.powi(self.t);
        for ((var, m), v) in self.vars.iter().zip(&mut self.m).zip(&mut self.v) {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            *m = (m.affine(Self::B1, 0.0)? + g.affine(1.0 - Self::B1, 0.0)?)?;
            *v = (v.affine(Self::B2, 0.0)? + g.sqr()?.affine(1.0 - Self::B2, 0.0)?)?;
            let step =
                (m.affine(1.0 / c1, 0.0)? / (v.affine(1.0 / c2, 0.0)?.sqrt()? + Self::EPS)?)?;
            var.set(&(var.as_tensor() - step.affine(self.lr, 0.0)?)?)?;
        }
        Ok(())
    }

    /// Moments as named tensors (checkpoints).
    fn state(&self, prefix: &str) -> Vec<(String, &Tensor)> {
        let mut out = Vec::new();
        for (i, (m, v)) in self.m.iter().zip(&self.v).enumerate() {
            out.push((format!("{prefix}.m{i}"), m));
            out.push((format!("{prefix}.v{i}"), v));
        }
        out
    }

    fn restore(
        &mut self,
        prefix: &str,
        t: i32,
        get: &dyn Fn(&str) -> Option<Vec<f32>>,
    ) -> std::result::Result<(), NetError> {
        for (i, (m, v)) in self.m.iter_mut().zip(&mut self.v).enumerate() {
            for (key, slot) in [
                (format!("{prefix}.m{i}"), &mut *m),
                (format!("{prefix}.v{i}"), v),
            ] {
                let data = get(&key).ok_or_else(|| NetError::Checkpoint(key.clone()))?;
                if data.len() != slot.elem_count() {
                    return Err(NetError::Checkpoint(key));
                }
                *slot = Tensor::from_vec(data, slot.dims(), slot.device())?;
            }
        }
        self.t = t;
        Ok(())
    }
}

/// Transitions, kept flat; the oldest are overwritten once full.
#[derive(Debug)]
pub struct Replay {
    cap: usize,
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
    /// An empty buffer for `cap` transitions (all memory taken now).
    pub fn new(cap: usize) -> Self {
        let cap = cap.max(1);
        Self {
            cap,
            len: 0,
            next_slot: 0,
            obs: vec![0.0; cap * INPUT_LEN],
            next_obs: vec![0.0; cap * INPUT_LEN],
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

    /// Adds one transition.
    pub fn push(&mut self, t: &Transition) {
        let i = self.next_slot;
        self.obs[i * INPUT_LEN..(i + 1) * INPUT_LEN].copy_from_slice(&t.obs[..INPUT_LEN]);
        self.next_obs[i * INPUT_LEN..(i + 1) * INPUT_LEN].copy_from_slice(&t.next_obs[..INPUT_LEN]);
        self.action[i * 3..i * 3 + 3].copy_from_slice(&t.action);
        self.reward[i] = t.reward;
        self.not_done[i] = if t.terminal { 0.0 } else { 1.0 };
        self.next_slot = (i + 1) % self.cap;
        self.len = (self.len + 1).min(self.cap);
    }

    fn sample(&self, n: usize, rng: &mut Rng, dev: &Device) -> Result<Batch> {
        let (mut o, mut no) = (Vec::with_capacity(n * INPUT_LEN), Vec::new());
        no.reserve(n * INPUT_LEN);
        let (mut a, mut r, mut nd) = (Vec::with_capacity(n * 3), Vec::new(), Vec::new());
        for _ in 0..n {
            let i = (rng.next_u64() % self.len.max(1) as u64) as usize;
            o.extend_from_slice(&self.obs[i * INPUT_LEN..(i + 1) * INPUT_LEN]);
            no.extend_from_slice(&self.next_obs[i * INPUT_LEN..(i + 1) * INPUT_LEN]);
            a.extend_from_slice(&self.action[i * 3..i * 3 + 3]);
            r.push(self.reward[i]);
            nd.push(self.not_done[i]);
        }
        Ok(Batch {
            obs: Tensor::from_vec(o, (n, INPUT_LEN), dev)?,
            next_obs: Tensor::from_vec(no, (n, INPUT_LEN), dev)?,
            action: Tensor::from_vec(a, (n, 3), dev)?,
            reward: Tensor::from_vec(r, (n, 1), dev)?,
            not_done: Tensor::from_vec(nd, (n, 1), dev)?,
        })
    }
}

struct Batch {
    obs: Tensor,
    next_obs: Tensor,
    action: Tensor,
    reward: Tensor,
    not_done: Tensor,
}

/// Losses of one update (the actor's only on delayed steps).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Losses {
    /// Sum of both critics' mean squared TD errors.
    pub critic: f32,
    /// `-mean Q1(s, pi(s))`, when the actor was updated.
    pub actor: Option<f32>,
}

/// The agent: actor, twin critics, their targets and optimisers.
#[derive(Debug)]
pub struct Td3 {
    /// The policy being trained.
    pub actor: BranchNet,
    actor_t: BranchNet,
    q1: BranchNet,
    q2: BranchNet,
    q1_t: BranchNet,
    q2_t: BranchNet,
    opt_actor: Adam,
    opt_critic: Adam,
    params: Td3Params,
    /// Updates done.
    pub updates: u64,
    dev: Device,
}

impl Td3 {
    /// Fresh networks of `arch`'s widths, initialised from `rng`.
    ///
    /// # Errors
    /// [`NetError`] for an architecture the trainer cannot train.
    pub fn new(
        arch: &Architecture,
        params: Td3Params,
        rng: &mut Rng,
    ) -> std::result::Result<Self, NetError> {
        let actor = BranchNet::new(arch, Role::Actor, rng)?;
        let q1 = BranchNet::new(arch, Role::Critic, rng)?;
        let q2 = BranchNet::new(arch, Role::Critic, rng)?;
        let actor_t = BranchNet::new(arch, Role::Actor, rng)?;
        let q1_t = BranchNet::new(arch, Role::Critic, rng)?;
        let q2_t = BranchNet::new(arch, Role::Critic, rng)?;
        actor_t.copy_from(&actor)?;
        q1_t.copy_from(&q1)?;
        q2_t.copy_from(&q2)?;
        let opt_actor = Adam::new(actor.vars(), params.actor_lr)?;
        let mut cv = q1.vars();
        cv.extend(q2.vars());
        let opt_critic = Adam::new(cv, params.critic_lr)?;
        Ok(Self {
            actor,
            actor_t,
            q1,
            q2,
            q1_t,
            q2_t,
            opt_actor,
            opt_critic,
            params,
            updates: 0,
            dev: Device::Cpu,
        })
    }

    /// One TD3 update from a batch sampled out of `replay`.
    ///
    /// # Errors
    /// A candle error.
    pub fn update(&mut self, replay: &Replay, rng: &mut Rng) -> Result<Losses> {
        let p = self.params;
        let b = replay.sample(p.batch, rng, &self.dev)?;
        // Target: r + gamma * not_done * min(Q1', Q2')(s', clip(pi'(s') + clip(noise))).
        let noise: Vec<f32> = (0..p.batch * 3)
            .map(|_| rng.gauss(p.target_noise).clamp(-p.noise_clip, p.noise_clip) as f32)
            .collect();
        let noise = Tensor::from_vec(noise, (p.batch, 3), &self.dev)?;
        let next_a = (self.actor_t.forward(&b.next_obs, None)? + noise)?.clamp(-1f32, 1f32)?;
        let tq1 = self.q1_t.forward(&b.next_obs, Some(&next_a))?;
        let tq2 = self.q2_t.forward(&b.next_obs, Some(&next_a))?;
        let target =
            (b.reward + (tq1.minimum(&tq2)? * b.not_done)?.affine(p.gamma, 0.0)?)?.detach();
        let q1 = self.q1.forward(&b.obs, Some(&b.action))?;
        let q2 = self.q2.forward(&b.obs, Some(&b.action))?;
        let critic_loss =
            ((q1 - &target)?.sqr()?.mean_all()? + (q2 - &target)?.sqr()?.mean_all()?)?;
        let grads = critic_loss.backward()?;
        self.opt_critic.step(&grads)?;
        self.updates += 1;
        let mut losses = Losses {
            critic: critic_loss.to_scalar::<f32>()?,
            actor: None,
        };
        if self.updates % u64::from(p.policy_delay.max(1)) == 0 {
            let a = self.actor.forward(&b.obs, None)?;
            let actor_loss = self.q1.forward(&b.obs, Some(&a))?.mean_all()?.neg()?;
            // The gradient reaches the critic's weights too; only the actor's are applied.
            let grads = actor_loss.backward()?;
            self.opt_actor.step(&grads)?;
            losses.actor = Some(actor_loss.to_scalar::<f32>()?);
            self.actor_t.soft_update(&self.actor, p.tau)?;
            self.q1_t.soft_update(&self.q1, p.tau)?;
            self.q2_t.soft_update(&self.q2, p.tau)?;
        }
        Ok(losses)
    }

    /// Every tensor of the agent by name (networks, targets, optimiser moments): a checkpoint.
    ///
    /// # Errors
    /// A candle error.
    pub fn state(&self) -> Result<Vec<NamedTensor>> {
        let mut out = Vec::new();
        for (prefix, net) in self.nets() {
            for (n, shape, data) in net.export()? {
                out.push((format!("{prefix}.{n}"), shape, data));
            }
        }
        for (n, t) in self
            .opt_actor
            .state("adam_actor")
            .into_iter()
            .chain(self.opt_critic.state("adam_critic"))
        {
            out.push((n, t.dims().to_vec(), t.flatten_all()?.to_vec1::<f32>()?));
        }
        Ok(out)
    }

    /// Restores [`Td3::state`] output (looked up by name) and the update count.
    ///
    /// # Errors
    /// [`NetError::Checkpoint`] for a missing or mis-sized tensor.
    pub fn restore(
        &mut self,
        updates: u64,
        get: &dyn Fn(&str) -> Option<Vec<f32>>,
    ) -> std::result::Result<(), NetError> {
        for (prefix, net) in self.nets() {
            net.import(&format!("{prefix}."), get)?;
        }
        let t = i32::try_from(updates).unwrap_or(i32::MAX);
        let actor_t =
            i32::try_from(updates / u64::from(self.params.policy_delay.max(1))).unwrap_or(i32::MAX);
        self.opt_actor.restore("adam_actor", actor_t, get)?;
        self.opt_critic.restore("adam_critic", t, get)?;
        self.updates = updates;
        Ok(())
    }

    fn nets(&self) -> [(&'static str, &BranchNet); 6] {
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
