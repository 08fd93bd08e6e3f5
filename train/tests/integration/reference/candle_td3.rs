//! TD3 on candle: the trainer's learner before `policy::net::batch` replaced it, kept as the
//! independent implementation that `train/tests/integration/train.rs` checks the batched one against and
//! that `benches/td3_update.rs` times beside it. Same initialisation order and the same draws
//! from the generator, so a seed gives both the same networks and the same batches.

#![allow(dead_code)]

use super::candle_nets::{BranchNet, NetError, Role};
use candle_core::backprop::GradStore;
use candle_core::{Device, Result, Tensor, Var};
use policy::net::{Architecture, INPUT_LEN};
use train::td3::{Batch, Losses, Replay, Td3Params};
use world::rng::Rng;

struct CandleBatch {
    obs: Tensor,
    next_obs: Tensor,
    action: Tensor,
    reward: Tensor,
    not_done: Tensor,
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
}

/// The agent: actor, twin critics, their targets and optimisers.
#[derive(Debug)]
pub struct CandleTd3 {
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

impl CandleTd3 {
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
        let mut flat = Batch::default();
        replay.sample_into(p.batch, rng, &mut flat);
        let n = p.batch;
        let b = CandleBatch {
            obs: Tensor::from_vec(flat.obs, (n, INPUT_LEN), &self.dev)?,
            next_obs: Tensor::from_vec(flat.next_obs, (n, INPUT_LEN), &self.dev)?,
            action: Tensor::from_vec(flat.action, (n, 3), &self.dev)?,
            reward: Tensor::from_vec(flat.reward, (n, 1), &self.dev)?,
            not_done: Tensor::from_vec(flat.not_done, (n, 1), &self.dev)?,
        };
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
        if self
            .updates
            .is_multiple_of(u64::from(p.policy_delay.max(1)))
        {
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
}
