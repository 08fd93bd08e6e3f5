//! The DQN family of the firefighting paper (REFERENCE.md section 8): Double DQN, Dueling DQN
//! and their combination D3QN, over a discrete set of velocity commands, with prioritised
//! replay (proportional, sum tree), n-step returns and soft target updates.
//!
//! The Q-network is the actor's architecture with a linear head of one output per action
//! (dueling: one value and one advantage per action, `Q = V + A - mean A`). What flies is the
//! greedy policy: the exported manifest lists the action set (`discrete_actions`) and its head
//! gives the Q-values, so the flight binary takes the action of the highest one. A dueling head
//! is folded into that plain head at export (it is linear).

use crate::error::TrainError;
use crate::learner::{self, Algo, Behaviour, Chunk, ExportInfo, Learner, PhaseLosses};
use policy::net::batch::{Adam, BatchNet, Role, Tape};
use policy::net::init::NamedTensor;
use policy::net::manifest::Manifest;
use policy::net::{Architecture, INPUT_LEN};
use serde::Deserialize;
use world::rng::Rng;

/// The DQN family's hyper-parameters (the `[dqn]` table). Defaults are the paper's where it
/// gives them (REFERENCE.md section 8); the exploration schedule is ours.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DqnParams {
    /// Discount per decision.
    pub gamma: f64,
    /// Polyak factor of the target network.
    pub tau: f64,
    /// Adam learning rate.
    pub lr: f64,
    /// Transitions per update.
    pub batch: usize,
    /// Replay capacity, transitions.
    pub buffer: usize,
    /// Steps summed into each return before bootstrapping.
    pub n_step: usize,
    /// Prioritised replay: priority exponent (0: uniform replay).
    pub alpha: f64,
    /// Importance-sampling exponent at the start...
    pub beta: f64,
    /// ...rising by this per update, to 1.
    pub beta_step: f64,
    /// Added to every |TD error| so no transition's priority is zero.
    pub priority_eps: f64,
    /// Probability of a random action after the warm-up...
    pub epsilon_start: f64,
    /// ...falling linearly to this...
    pub epsilon_end: f64,
    /// ...over this many collected states.
    pub epsilon_states: u64,
}

impl Default for DqnParams {
    fn default() -> Self {
        Self {
            gamma: 0.99,
            tau: 0.001,
            lr: 1e-3,
            batch: 64,
            buffer: 5000,
            n_step: 3,
            alpha: 0.63,
            beta: 0.53,
            beta_step: 0.002,
            priority_eps: 1e-5,
            epsilon_start: 0.5,
            epsilon_end: 0.05,
            epsilon_states: 50_000,
        }
    }
}

impl DqnParams {
    /// Checks ranges.
    ///
    /// # Errors
    /// [`TrainError::Config`] naming the field.
    pub fn check(&self) -> Result<(), TrainError> {
        let unit = |v: f64| v.is_finite() && v > 0.0 && v <= 1.0;
        let prob = |v: f64| v.is_finite() && (0.0..=1.0).contains(&v);
        let bad = |f: &str, why: &str| Err(TrainError::Config(format!("dqn.{f}: {why}")));
        if !(unit(self.gamma) && unit(self.tau)) {
            return bad("gamma/tau", "must be in (0, 1]");
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return bad("lr", "must be positive");
        }
        if self.batch == 0 || self.buffer < self.batch || self.buffer > 2_000_000 {
            return bad("batch/buffer", "batch >= 1, batch <= buffer <= 2000000");
        }
        if self.n_step == 0 || self.n_step > 100 {
            return bad("n_step", "must be 1..=100");
        }
        if !(prob(self.alpha) && prob(self.beta) && prob(self.beta_step)) {
            return bad("alpha/beta/beta_step", "must be in [0, 1]");
        }
        if !(self.priority_eps.is_finite() && self.priority_eps > 0.0) {
            return bad("priority_eps", "must be positive");
        }
        if !(prob(self.epsilon_start) && prob(self.epsilon_end)) {
            return bad("epsilon_start/epsilon_end", "must be in [0, 1]");
        }
        Ok(())
    }
}

/// The discrete commands (forward speed, yaw rate, climb, in units of the action scale): 3
/// speeds (hover to full) x 5 yaw rates x 3 climb rates.
pub fn action_set() -> Vec<[f32; 3]> {
    let mut v = Vec::with_capacity(45);
    for vx in [0.0, 0.5, 1.0] {
        for yaw in [-1.0, -0.4, 0.0, 0.4, 1.0] {
            for vz in [-0.6, 0.0, 0.6] {
                v.push([vx, yaw, vz]);
            }
        }
    }
    v
}

/// A binary sum tree over priorities (leaves padded to a power of two).
#[derive(Debug, Clone)]
pub struct SumTree {
    leaves: usize,
    tree: Vec<f64>,
}

impl SumTree {
    /// All priorities zero, room for `n`.
    pub fn new(n: usize) -> Self {
        let leaves = n.max(1).next_power_of_two();
        Self {
            leaves,
            tree: vec![0.0; 2 * leaves],
        }
    }

    /// Sets leaf `i` to `p`.
    pub fn set(&mut self, i: usize, p: f64) {
        let mut k = self.leaves + i;
        self.tree[k] = p;
        while k > 1 {
            k /= 2;
            self.tree[k] = self.tree[2 * k] + self.tree[2 * k + 1];
        }
    }

    /// Leaf `i`'s priority.
    pub fn get(&self, i: usize) -> f64 {
        self.tree[self.leaves + i]
    }

    /// Sum of every priority.
    pub fn total(&self) -> f64 {
        self.tree[1]
    }

    /// The leaf where the running sum passes `s` (in `[0, total)`).
    pub fn find(&self, mut s: f64) -> usize {
        let mut k = 1;
        while k < self.leaves {
            let left = self.tree[2 * k];
            if s < left || self.tree[2 * k + 1] <= 0.0 {
                k *= 2;
            } else {
                s -= left;
                k = 2 * k + 1;
            }
        }
        k - self.leaves
    }
}

/// n-step transitions with priorities.
#[derive(Debug)]
struct Replay {
    cap: usize,
    len: usize,
    next_slot: usize,
    obs: Vec<f32>,
    next: Vec<f32>,
    action: Vec<usize>,
    ret: Vec<f32>,
    /// `gamma^k` of the bootstrap, 0 after a terminal state.
    discount: Vec<f32>,
    tree: SumTree,
    max_priority: f64,
}

impl Replay {
    fn new(cap: usize) -> Self {
        Self {
            cap,
            len: 0,
            next_slot: 0,
            obs: vec![0.0; cap * INPUT_LEN],
            next: vec![0.0; cap * INPUT_LEN],
            action: vec![0; cap],
            ret: vec![0.0; cap],
            discount: vec![0.0; cap],
            tree: SumTree::new(cap),
            max_priority: 1.0,
        }
    }

    fn push(&mut self, obs: &[f32], action: usize, ret: f32, next: &[f32], discount: f32) {
        let i = self.next_slot;
        self.obs[i * INPUT_LEN..(i + 1) * INPUT_LEN].copy_from_slice(obs);
        self.next[i * INPUT_LEN..(i + 1) * INPUT_LEN].copy_from_slice(next);
        self.action[i] = action;
        self.ret[i] = ret;
        self.discount[i] = discount;
        // New transitions get the highest priority seen, so each is replayed at least once soon.
        self.tree.set(i, self.max_priority);
        self.next_slot = (i + 1) % self.cap;
        self.len = (self.len + 1).min(self.cap);
    }
}

/// The index of the entry of `set` nearest `a` (the flown action is always an entry).
pub(crate) fn index_of(set: &[[f32; 3]], a: &[f32; 3]) -> usize {
    let d = |e: &[f32; 3]| (0..3).map(|i| (e[i] - a[i]).powi(2)).sum::<f32>();
    let mut best = 0;
    for (i, e) in set.iter().enumerate() {
        if d(e) < d(&set[best]) {
            best = i;
        }
    }
    best
}

/// The agent.
#[derive(Debug)]
pub struct Dqn {
    double: bool,
    dueling: bool,
    actions: Vec<[f32; 3]>,
    /// The online Q-network.
    pub q: BatchNet,
    q_t: BatchNet,
    opt: Adam,
    replay: Replay,
    params: DqnParams,
    beta: f64,
    updates: u64,
    ingested: u64,
    s: Scratch,
}

#[derive(Debug, Default)]
struct Scratch {
    idx: Vec<usize>,
    weight: Vec<f32>,
    obs: Vec<f32>,
    next: Vec<f32>,
    q_next_online: Vec<f32>,
    q_next_target: Vec<f32>,
    q: Vec<f32>,
    qa: Vec<f32>,
    qb: Vec<f32>,
    target: Vec<f32>,
    d_out: Vec<f32>,
    grads: Vec<f32>,
    t_q: Tape,
    t_next: Tape,
    t_target: Tape,
}

impl Dqn {
    /// Fresh networks for `algo` (one of the DQN family) of `arch`'s widths.
    ///
    /// # Errors
    /// [`TrainError::Config`] for a learner outside the family, [`TrainError::Export`] for an
    /// architecture without batched passes.
    pub fn new(
        algo: Algo,
        arch: &Architecture,
        params: DqnParams,
        rng: &mut Rng,
    ) -> Result<Self, TrainError> {
        let (double, dueling) = match algo {
            Algo::DoubleDqn => (true, false),
            Algo::DuelingDqn => (false, true),
            Algo::D3qn => (true, true),
            other => {
                return Err(TrainError::Config(format!(
                    "{} is not of the DQN family",
                    other.name()
                )))
            }
        };
        let actions = action_set();
        let outputs = actions.len() + usize::from(dueling);
        let mut uniform = |lo: f64, hi: f64| rng.uniform(lo, hi);
        let q = BatchNet::new(arch, Role::Linear(outputs), &mut uniform)
            .map_err(|e| TrainError::Export(e.to_string()))?;
        let s = Scratch {
            grads: vec![0.0; q.params.len()],
            ..Scratch::default()
        };
        Ok(Self {
            double,
            dueling,
            actions,
            opt: Adam::new(q.params.len(), params.lr),
            q_t: q.clone(),
            q,
            replay: Replay::new(params.buffer),
            beta: params.beta,
            params,
            updates: 0,
            ingested: 0,
            s,
        })
    }

    /// Q-values of `k` actions from a row of the head's outputs.
    fn q_values(dueling: bool, out: &[f32], q: &mut [f32]) {
        if dueling {
            let k = q.len();
            let mean = out[1..=k].iter().sum::<f32>() / k as f32;
            for (j, qj) in q.iter_mut().enumerate() {
                *qj = out[0] + out[1 + j] - mean;
            }
        } else {
            q.copy_from_slice(&out[..q.len()]);
        }
    }

    /// The exploration rate after `states` collected states.
    pub fn epsilon(&self) -> f64 {
        let p = &self.params;
        let f = (self.ingested as f64 / p.epsilon_states.max(1) as f64).min(1.0);
        p.epsilon_start + (p.epsilon_end - p.epsilon_start) * f
    }

    /// One update on a prioritised batch; returns the mean Huber loss.
    pub fn update(&mut self, rng: &mut Rng) -> f32 {
        let p = self.params;
        let n = p.batch;
        let k = self.actions.len();
        let outs = self.q.out_len();
        let r = &mut self.replay;
        let s = &mut self.s;
        // Stratified proportional sampling.
        s.idx.clear();
        s.weight.clear();
        let total = r.tree.total();
        let seg = total / n as f64;
        for j in 0..n {
            let x = (j as f64 + rng.uniform(0.0, 1.0)) * seg;
            let i = r.tree.find(x.min(total * (1.0 - 1e-12))).min(r.len - 1);
            s.idx.push(i);
        }
        let mut w_max = 0.0f64;
        for &i in &s.idx {
            let prob = r.tree.get(i).max(1e-12) / total.max(1e-12);
            let w = (r.len as f64 * prob).powf(-self.beta);
            w_max = w_max.max(w);
            s.weight.push(w as f32);
        }
        for w in &mut s.weight {
            *w /= w_max.max(1e-12) as f32;
        }
        s.obs.clear();
        s.next.clear();
        for &i in &s.idx {
            s.obs
                .extend_from_slice(&r.obs[i * INPUT_LEN..(i + 1) * INPUT_LEN]);
            s.next
                .extend_from_slice(&r.next[i * INPUT_LEN..(i + 1) * INPUT_LEN]);
        }
        // Targets: double picks the action with the online network and values it with the
        // target network; otherwise the target network's own maximum.
        let (mut qa, mut qb) = (std::mem::take(&mut s.qa), std::mem::take(&mut s.qb));
        qa.resize(k, 0.0);
        qb.resize(k, 0.0);
        let tgt = self.q_t.forward(&s.next, None, &mut s.t_target);
        s.q_next_target.clear();
        s.q_next_target.extend_from_slice(tgt);
        if self.double {
            let on = self.q.forward(&s.next, None, &mut s.t_next);
            s.q_next_online.clear();
            s.q_next_online.extend_from_slice(on);
        }
        s.target.clear();
        for row in 0..n {
            Self::q_values(
                self.dueling,
                &s.q_next_target[row * outs..(row + 1) * outs],
                &mut qa,
            );
            let boot = if self.double {
                Self::q_values(
                    self.dueling,
                    &s.q_next_online[row * outs..(row + 1) * outs],
                    &mut qb,
                );
                let best = (0..k).fold(0, |b, j| if qb[j] > qb[b] { j } else { b });
                qa[best]
            } else {
                qa.iter().copied().fold(f32::NEG_INFINITY, f32::max)
            };
            let i = s.idx[row];
            s.target.push(r.ret[i] + r.discount[i] * boot);
        }
        let out = self.q.forward(&s.obs, None, &mut s.t_q);
        s.q.clear();
        s.q.extend_from_slice(out);
        s.d_out.clear();
        s.d_out.resize(n * outs, 0.0);
        let mut loss = 0.0f32;
        let inv = 1.0 / n as f32;
        for row in 0..n {
            Self::q_values(self.dueling, &s.q[row * outs..(row + 1) * outs], &mut qa);
            let i = s.idx[row];
            let a = r.action[i];
            let delta = qa[a] - s.target[row];
            let huber = if delta.abs() <= 1.0 {
                0.5 * delta * delta
            } else {
                delta.abs() - 0.5
            };
            loss += s.weight[row] * huber * inv;
            let g = s.weight[row] * delta.clamp(-1.0, 1.0) * inv;
            let d = &mut s.d_out[row * outs..(row + 1) * outs];
            if self.dueling {
                // Q_a = V + A_a - mean A: dV = g, dA_j = g (j = a) - g / k.
                d[0] = g;
                for j in 0..k {
                    d[1 + j] = -g / k as f32;
                }
                d[1 + a] += g;
            } else {
                d[a] = g;
            }
            let pr = (f64::from(delta.abs()) + p.priority_eps).powf(p.alpha);
            r.max_priority = r.max_priority.max(pr);
            r.tree.set(i, pr);
        }
        s.qa = qa;
        s.qb = qb;
        self.q
            .backward(&s.obs, &mut s.t_q, &s.d_out, Some(&mut s.grads), None);
        self.opt.step(&mut self.q.params, &s.grads);
        self.q_t.soft_update(&self.q, p.tau as f32);
        self.beta = (self.beta + p.beta_step).min(1.0);
        self.updates += 1;
        loss
    }

    /// The Q-network's tensors with a plain head of one Q-value per action (a dueling head
    /// folded: `W_q[j] = W_v + W_a[j] - mean W_a`, the same for the bias).
    fn q_tensors(&self) -> Vec<NamedTensor> {
        let mut t = self.q.export();
        if !self.dueling {
            return t;
        }
        let k = self.actions.len();
        for (name, shape, data) in &mut t {
            if name != "head.weight" && name != "head.bias" {
                continue;
            }
            let n_in = if shape.len() == 2 { shape[1] } else { 1 };
            let v = data[..n_in].to_vec();
            let mut mean = vec![0.0f32; n_in];
            for j in 0..k {
                for c in 0..n_in {
                    mean[c] += data[(1 + j) * n_in + c] / k as f32;
                }
            }
            let mut folded = Vec::with_capacity(k * n_in);
            for j in 0..k {
                for c in 0..n_in {
                    folded.push(v[c] + data[(1 + j) * n_in + c] - mean[c]);
                }
            }
            *data = folded;
            shape[0] = k;
        }
        t
    }
}

impl Learner for Dqn {
    fn behaviour(&self, info: &ExportInfo) -> Result<Behaviour, TrainError> {
        learner::epsilon_greedy(self.export(info)?, info, self.epsilon(), &self.actions)
    }

    fn warmup(&self) -> Option<Behaviour> {
        Some(Behaviour::Random(Some(self.actions.clone())))
    }

    fn export(&self, info: &ExportInfo) -> Result<(Manifest, Vec<u8>), TrainError> {
        info.pack(&self.q_tensors(), Some(self.actions.clone()))
    }

    fn ingest(&mut self, c: &Chunk) {
        let gamma = self.params.gamma as f32;
        let n = c.len();
        for t in 0..n {
            // Sum up to n_step rewards, stopping at the episode's end or the chunk's.
            let (mut ret, mut g, mut end) = (0.0f32, 1.0f32, t);
            for (m, k) in (t..n).enumerate() {
                ret += g * c.reward[k];
                g *= gamma;
                end = k;
                if c.ended[k] || m + 1 == self.params.n_step {
                    break;
                }
            }
            let discount = if c.terminal[end] { 0.0 } else { g };
            let a = index_of(&self.actions, &c.action[t]);
            self.replay.push(
                &c.obs[t * INPUT_LEN..(t + 1) * INPUT_LEN],
                a,
                ret,
                &c.next[end * INPUT_LEN..(end + 1) * INPUT_LEN],
                discount,
            );
        }
        self.ingested += n as u64;
    }

    fn held(&self) -> usize {
        self.replay.len
    }

    fn min_batch(&self) -> usize {
        self.params.batch
    }

    fn learn(&mut self, budget: u64, rng: &mut Rng) -> Option<PhaseLosses> {
        if budget == 0 || self.replay.len < self.params.batch {
            return None;
        }
        let mut l = 0.0f64;
        for _ in 0..budget {
            l += f64::from(self.update(rng));
        }
        Some(PhaseLosses {
            critic: (l / budget as f64) as f32,
            actor: f32::NAN,
        })
    }

    fn updates(&self) -> u64 {
        self.updates
    }

    fn state(&self) -> Vec<NamedTensor> {
        learner::save_state(
            &[("q", &self.q), ("q_target", &self.q_t)],
            &[("adam_q", &self.q, &self.opt)],
        )
    }

    fn restore(
        &mut self,
        updates: u64,
        get: &dyn Fn(&str) -> Option<Vec<f32>>,
    ) -> Result<(), TrainError> {
        learner::restore_nets(&mut [("q", &mut self.q), ("q_target", &mut self.q_t)], get)?;
        learner::restore_moments(
            &mut [("adam_q", &self.q, &mut self.opt)],
            i32::try_from(updates).unwrap_or(i32::MAX),
            get,
        )?;
        self.updates = updates;
        self.beta = (self.params.beta + self.params.beta_step * updates as f64).min(1.0);
        // One update per collected state by default: the exploration schedule goes on from
        // about where it was (the replay buffer itself is not checkpointed).
        self.ingested = updates;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use policy::net::init;

    #[test]
    fn sum_tree_samples_in_proportion() {
        let mut t = SumTree::new(5);
        for (i, p) in [1.0, 0.0, 3.0, 0.0, 4.0].iter().enumerate() {
            t.set(i, *p);
        }
        assert_eq!(t.total(), 8.0);
        assert_eq!(t.find(0.5), 0);
        assert_eq!(t.find(1.0), 2);
        assert_eq!(t.find(3.9), 2);
        assert_eq!(t.find(4.0), 4);
        assert_eq!(t.find(7.99), 4);
        t.set(2, 0.5);
        assert_eq!(t.total(), 5.5);
        assert_eq!(t.find(1.2), 2);
    }

    fn chunk(rewards: &[f32], ended: &[bool], terminal: &[bool]) -> Chunk {
        let mut c = Chunk::default();
        for (i, r) in rewards.iter().enumerate() {
            c.obs.extend(std::iter::repeat_n(i as f32, INPUT_LEN));
            c.next
                .extend(std::iter::repeat_n(i as f32 + 1.0, INPUT_LEN));
            c.action.push(action_set()[i % 45]);
            c.reward.push(*r);
            c.ended.push(ended[i]);
            c.terminal.push(terminal[i]);
        }
        c
    }

    #[test]
    fn n_step_returns_stop_at_episode_ends() {
        let arch = init::variant("dense").expect("dense");
        let p = DqnParams {
            gamma: 0.5,
            buffer: 16,
            batch: 2,
            ..DqnParams::default()
        };
        let mut d = Dqn::new(Algo::D3qn, &arch, p, &mut Rng::new(1)).expect("dqn");
        // Steps 0-4; the episode ends (terminal) after step 2; step 4 is the chunk's last.
        let c = chunk(
            &[1.0, 2.0, 4.0, 8.0, 16.0],
            &[false, false, true, false, false],
            &[false, false, true, false, false],
        );
        d.ingest(&c);
        let r = &d.replay;
        // Step 0: 1 + 0.5*2 + 0.25*4, ended at step 2 (terminal): no bootstrap.
        assert_eq!(r.ret[0], 3.0);
        assert_eq!(r.discount[0], 0.0);
        // Step 1: 2 + 0.5*4, terminal.
        assert_eq!(r.ret[1], 4.0);
        assert_eq!(r.discount[1], 0.0);
        // Step 3: 8 + 0.5*16, cut by the chunk: bootstrap from step 4's next with 0.25.
        assert_eq!(r.ret[3], 16.0);
        assert_eq!(r.discount[3], 0.25);
        assert_eq!(r.next[3 * INPUT_LEN], 5.0);
        assert_eq!(r.action[3], 3);
    }

    #[test]
    fn the_folded_dueling_head_gives_the_same_q_values() {
        let arch = init::variant("dense").expect("dense");
        let d = Dqn::new(
            Algo::DuelingDqn,
            &arch,
            DqnParams::default(),
            &mut Rng::new(2),
        )
        .expect("dqn");
        let row: Vec<f32> = (0..INPUT_LEN).map(|i| (i as f32 * 0.37).sin()).collect();
        let mut tape = Tape::default();
        let out = d.q.forward(&row, None, &mut tape).to_vec();
        let mut q = vec![0.0; 45];
        Dqn::q_values(true, &out, &mut q);
        let info = ExportInfo {
            arch,
            norm: crate::learner::normalisation(true),
            decision_hz: 10.0,
            trained_by: "test".into(),
        };
        let (m, b) = d.export(&info).expect("export");
        assert_eq!(m.discrete_actions.as_ref().map(Vec::len), Some(45));
        // The exported head, read back by the flight loader, through a plain batch net.
        let loaded = policy::net::from_parts(m, &b, std::path::Path::new("x")).expect("loads");
        let policy::net::Network::SarActor(net) = loaded.network else {
            panic!("a sar_actor");
        };
        assert_eq!(net.discrete_actions().len(), 45);
        let mut plain = BatchNet::new(&info.arch, Role::Linear(45), &mut |_, _| 0.0).expect("net");
        let st = safetensors::SafeTensors::deserialize(&b).expect("safetensors");
        plain
            .import("", &|n| {
                st.tensor(n).ok().map(|t| {
                    t.data()
                        .chunks_exact(4)
                        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                        .collect()
                })
            })
            .expect("import");
        let folded = plain.forward(&row, None, &mut tape);
        for j in 0..45 {
            assert!(
                (folded[j] - q[j]).abs() < 1e-4,
                "{j}: {} vs {}",
                folded[j],
                q[j]
            );
        }
    }

    #[test]
    fn learns_a_one_state_problem() {
        // Every action ends the episode; action 7 pays 1, the others 0. The greedy action
        // must become 7.
        let arch = init::variant("dense").expect("dense");
        for algo in [Algo::DoubleDqn, Algo::DuelingDqn, Algo::D3qn] {
            let mut rng = Rng::new(9);
            let p = DqnParams {
                buffer: 512,
                batch: 32,
                tau: 0.05,
                ..DqnParams::default()
            };
            let mut d = Dqn::new(algo, &arch, p, &mut rng).expect("dqn");
            let row = vec![0.3f32; INPUT_LEN];
            let mut c = Chunk::default();
            for i in 0..450 {
                c.obs.extend_from_slice(&row);
                c.next.extend_from_slice(&row);
                c.action.push(action_set()[i % 45]);
                c.reward.push(if i % 45 == 7 { 1.0 } else { 0.0 });
                c.ended.push(true);
                c.terminal.push(true);
            }
            d.ingest(&c);
            d.learn(600, &mut rng).expect("learned");
            let info = ExportInfo {
                arch: arch.clone(),
                norm: crate::learner::normalisation(true),
                decision_hz: 10.0,
                trained_by: "test".into(),
            };
            let (m, b) = d.export(&info).expect("export");
            let loaded = policy::net::from_parts(m, &b, std::path::Path::new("x")).expect("loads");
            let policy::net::Network::SarActor(mut net) = loaded.network else {
                panic!("a sar_actor");
            };
            let [dl, l, st] = net.input_lens();
            let a = net.forward(&row[..dl], &row[dl..dl + l], &row[dl + l..dl + l + st]);
            assert_eq!(a, action_set()[7], "{}", algo.name());
        }
    }
}
