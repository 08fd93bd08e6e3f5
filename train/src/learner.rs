//! What the training loop needs of a learner, so that TD3, SAC, PPO and the DQN family train
//! on the same environment, the same episodes and the same validation protocol
//! (`sar train --algo`).
//!
//! The loop owns the environments and the schedule; a learner says how the workers act for the
//! next chunk ([`Behaviour`]), takes each worker's chunk of transitions in order
//! ([`Learner::ingest`]), learns while the next chunk is collected ([`Learner::learn`]) and
//! exports the policy that flies ([`Learner::export`]): a `sar-policy` manifest that the flight
//! binary loads like any other.

use crate::error::TrainError;
use policy::net::batch::{Adam, BatchError, BatchNet};
use policy::net::init::NamedTensor;
use policy::net::manifest::{Manifest, Normalisation};
use policy::net::{Architecture, PolicyGuidance};
use std::path::Path;
use world::rng::Rng;

/// The learners `sar train --algo` offers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Algo {
    /// TD3 (the default; `train::td3`).
    Td3,
    /// Soft actor-critic (`train::sac`).
    Sac,
    /// Proximal policy optimisation (`train::ppo`).
    Ppo,
    /// Double DQN over the discrete action set (`train::dqn`).
    DoubleDqn,
    /// Dueling DQN.
    DuelingDqn,
    /// Dueling double DQN (D3QN).
    D3qn,
    /// Fuzzy rule-base Q(lambda) (`train::fuzzy`), the baseline.
    FuzzyQ,
}

impl Algo {
    /// Every learner, in the order of the comparison table.
    pub const ALL: [Algo; 7] = [
        Algo::Td3,
        Algo::Sac,
        Algo::Ppo,
        Algo::DoubleDqn,
        Algo::DuelingDqn,
        Algo::D3qn,
        Algo::FuzzyQ,
    ];

    /// The name `--algo` takes.
    pub fn name(self) -> &'static str {
        match self {
            Algo::Td3 => "td3",
            Algo::Sac => "sac",
            Algo::Ppo => "ppo",
            Algo::DoubleDqn => "ddqn",
            Algo::DuelingDqn => "dueling",
            Algo::D3qn => "d3qn",
            Algo::FuzzyQ => "fuzzy",
        }
    }

    /// Its name in titles and provenance (the committed policies carry these).
    pub fn label(self) -> &'static str {
        match self {
            Algo::Td3 => "TD3",
            Algo::Sac => "SAC",
            Algo::Ppo => "PPO",
            Algo::DoubleDqn => "DDQN",
            Algo::DuelingDqn => "DUELING",
            Algo::D3qn => "D3QN",
            Algo::FuzzyQ => "FUZZY",
        }
    }

    /// The learner named `s`.
    ///
    /// # Errors
    /// [`TrainError::Config`] naming the choices.
    pub fn parse(s: &str) -> Result<Self, TrainError> {
        Self::ALL
            .into_iter()
            .find(|a| a.name() == s)
            .ok_or_else(|| {
                TrainError::Config(format!(
                    "algo `{s}`: expected one of {}",
                    Self::ALL.map(Algo::name).join(", ")
                ))
            })
    }
}

/// How the workers choose actions during one chunk.
#[derive(Debug, Clone)]
pub enum Behaviour {
    /// Uniformly random actions (the warm-up): continuous in `[-1, 1]`, or a uniformly drawn
    /// entry of a discrete action set.
    Random(Option<Vec<[f32; 3]>>),
    /// The exported actor's action plus Gaussian noise of these standard deviations, clipped
    /// to `[-1, 1]` (TD3, PPO).
    Gaussian {
        /// The policy as it flies.
        policy: PolicyGuidance,
        /// Noise per action entry.
        sigma: [f64; 3],
    },
    /// The exported discrete policy, or with probability `epsilon` a uniformly drawn entry of
    /// `actions` (the DQN family).
    EpsilonGreedy {
        /// The policy as it flies.
        policy: PolicyGuidance,
        /// Probability of a random entry.
        epsilon: f64,
        /// The action set.
        actions: Vec<[f32; 3]>,
    },
    /// A sample `tanh(m + sigma e)` of a stochastic actor whose outputs are the three means
    /// `m` and three log standard deviations (SAC).
    Squashed {
        /// The actor (a `Linear(6)` batch network).
        net: BatchNet,
        /// Log standard deviations are clamped to this range.
        log_std: (f32, f32),
    },
}

/// One worker's transitions of one chunk, in the order they happened.
#[derive(Debug, Default)]
pub struct Chunk {
    /// Normalised observation rows, `[n][INPUT_LEN]`.
    pub obs: Vec<f32>,
    /// Rows after each step.
    pub next: Vec<f32>,
    /// Actions flown, in `[-1, 1]`.
    pub action: Vec<[f32; 3]>,
    /// The behaviour's sample before clipping (PPO's log-probabilities are of it).
    pub raw: Vec<[f32; 3]>,
    /// The behaviour's mean action (the policy's output without noise).
    pub mean: Vec<[f32; 3]>,
    /// The Gaussian behaviour's standard deviations during this chunk.
    pub sigma: [f64; 3],
    /// Rewards.
    pub reward: Vec<f32>,
    /// Goal or collision after the step (no bootstrap).
    pub terminal: Vec<bool>,
    /// The episode ended after the step (terminal, or a timeout).
    pub ended: Vec<bool>,
    /// Episodes that ended in this chunk: return and outcome.
    pub episodes: Vec<(f32, crate::reward::Outcome)>,
}

impl Chunk {
    /// Transitions held.
    pub fn len(&self) -> usize {
        self.reward.len()
    }

    /// None held.
    pub fn is_empty(&self) -> bool {
        self.reward.is_empty()
    }

    pub(crate) fn clear(&mut self) {
        self.obs.clear();
        self.next.clear();
        self.action.clear();
        self.raw.clear();
        self.mean.clear();
        self.reward.clear();
        self.terminal.clear();
        self.ended.clear();
        self.episodes.clear();
    }
}

/// Mean losses of one learning phase.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhaseLosses {
    /// The value side (critics, Q-network, value network).
    pub critic: f32,
    /// The policy side (`NaN` where there is none, as for the DQN family).
    pub actor: f32,
}

/// A learner the training loop can drive.
pub trait Learner {
    /// How the workers act in the next chunk (after the warm-up).
    ///
    /// # Errors
    /// The exported policy does not load (a bug, reported rather than flown).
    fn behaviour(&self, export: &ExportInfo) -> Result<Behaviour, TrainError>;

    /// The warm-up's random behaviour, or `None` when this learner takes no warm-up
    /// (on-policy learners must learn from their own actions).
    fn warmup(&self) -> Option<Behaviour>;

    /// The policy as it flies: a manifest and its safetensors bytes.
    ///
    /// # Errors
    /// A serialisation error.
    fn export(&self, export: &ExportInfo) -> Result<(Manifest, Vec<u8>), TrainError>;

    /// Takes one worker's chunk, in order.
    fn ingest(&mut self, chunk: &Chunk);

    /// Transitions it could learn from now.
    fn held(&self) -> usize;

    /// The fewest transitions it learns from.
    fn min_batch(&self) -> usize;

    /// Learns for `budget` updates (off-policy learners) or over what it ingested since the
    /// last phase (PPO, which ignores `budget`). `None` when it did nothing.
    fn learn(&mut self, budget: u64, rng: &mut Rng) -> Option<PhaseLosses>;

    /// Gradient updates done.
    fn updates(&self) -> u64;

    /// Every tensor of its state (networks, optimiser moments): a checkpoint.
    fn state(&self) -> Vec<NamedTensor>;

    /// Restores [`Learner::state`]'s output.
    ///
    /// # Errors
    /// [`TrainError::Checkpoint`]-like errors for missing or mis-sized tensors.
    fn restore(
        &mut self,
        updates: u64,
        get: &dyn Fn(&str) -> Option<Vec<f32>>,
    ) -> Result<(), TrainError>;
}

/// What every export needs besides the weights.
#[derive(Debug, Clone)]
pub struct ExportInfo {
    /// The actor's architecture as the manifest gives it.
    pub arch: Architecture,
    /// Input normalisation.
    pub norm: Normalisation,
    /// Decisions per second.
    pub decision_hz: f64,
    /// Provenance's `trained_by`.
    pub trained_by: String,
}

impl ExportInfo {
    /// A manifest and bytes for `tensors`, with `discrete` as its action set.
    ///
    /// # Errors
    /// A serialisation error.
    pub fn pack(
        &self,
        tensors: &[NamedTensor],
        discrete: Option<Vec<[f32; 3]>>,
    ) -> Result<(Manifest, Vec<u8>), TrainError> {
        let bytes = policy::net::init::to_safetensors(tensors).map_err(TrainError::Export)?;
        let mut m = policy::net::init::manifest_for(
            self.arch.clone(),
            "actor.safetensors",
            &self.trained_by,
        );
        m.normalisation = self.norm.clone();
        m.decision_hz = Some(self.decision_hz as f32);
        m.discrete_actions = discrete;
        Ok((m, bytes))
    }

    /// Flight guidance from an export, through the embedded inference's loader.
    ///
    /// # Errors
    /// [`TrainError::Export`] when the loader refuses it.
    pub fn guidance(&self, m: &Manifest, bytes: &[u8]) -> Result<PolicyGuidance, TrainError> {
        guidance_from(m, bytes)
    }
}

/// The first `rows` rows of a network's head (`head.weight` `[n][in]`, `head.bias` `[n]`): a
/// stochastic actor's means without its log standard deviations.
pub fn keep_head_rows(tensors: &mut [NamedTensor], rows: usize) {
    for (name, shape, data) in tensors.iter_mut() {
        if name == "head.weight" && shape.len() == 2 && shape[0] >= rows {
            let n_in = shape[1];
            data.truncate(rows * n_in);
            shape[0] = rows;
        } else if name == "head.bias" && shape.len() == 1 && shape[0] >= rows {
            data.truncate(rows);
            shape[0] = rows;
        }
    }
}

/// Networks and Adam moments as named tensors: `{prefix}.{tensor}` for each network, and
/// `{opt}.m{i}` / `.v{i}` for each optimiser's moments per tensor.
pub fn save_state(
    nets: &[(&str, &BatchNet)],
    opts: &[(&str, &BatchNet, &Adam)],
) -> Vec<NamedTensor> {
    let mut out = Vec::new();
    for (prefix, net) in nets {
        for (n, shape, data) in net.export() {
            out.push((format!("{prefix}.{n}"), shape, data));
        }
    }
    for (prefix, net, opt) in opts {
        push_net_moments(&mut out, prefix, &mut 0, net, opt);
    }
    out
}

/// Restores the networks of [`save_state`]'s tensors.
///
/// # Errors
/// [`TrainError::Checkpoint`] naming the first missing or mis-sized tensor.
pub fn restore_nets(
    nets: &mut [(&str, &mut BatchNet)],
    get: &dyn Fn(&str) -> Option<Vec<f32>>,
) -> Result<(), TrainError> {
    for (prefix, net) in nets.iter_mut() {
        net.import(&format!("{prefix}."), get)
            .map_err(|e| match e {
                BatchError::Tensor(k) => TrainError::Checkpoint {
                    path: "checkpoint.safetensors".into(),
                    reason: format!("tensor `{k}` is missing or has the wrong shape"),
                },
                other => TrainError::Export(other.to_string()),
            })?;
    }
    Ok(())
}

/// Restores the Adam moments of [`save_state`]'s tensors (each optimiser with the network
/// whose tensor shapes it follows); `t` is their step count.
///
/// # Errors
/// [`TrainError::Net`] naming the first missing or mis-sized tensor.
pub fn restore_moments(
    opts: &mut [(&str, &BatchNet, &mut Adam)],
    t: i32,
    get: &dyn Fn(&str) -> Option<Vec<f32>>,
) -> Result<(), TrainError> {
    for (prefix, net, opt) in opts.iter_mut() {
        restore_net_moments(get, prefix, &mut 0, net, opt)?;
        opt.t = t;
    }
    Ok(())
}

/// Copies the small tensors `keys` name (a temperature, log standard deviations, their
/// moments) out of a checkpoint into their slots.
///
/// # Errors
/// [`TrainError::Checkpoint`] for one that is missing or of another length.
pub fn restore_small(
    get: &dyn Fn(&str) -> Option<Vec<f32>>,
    slots: &mut [(&str, &mut [f32])],
) -> Result<(), TrainError> {
    for (key, slot) in slots.iter_mut() {
        match get(key) {
            Some(v) if v.len() == slot.len() => slot.copy_from_slice(&v),
            _ => {
                return Err(TrainError::Checkpoint {
                    path: "checkpoint.safetensors".into(),
                    reason: format!("tensor `{key}` is missing or has the wrong shape"),
                })
            }
        }
    }
    Ok(())
}

/// The epsilon-greedy behaviour around an exported discrete policy (the DQN family, the rule
/// base).
///
/// # Errors
/// The export does not load.
pub fn epsilon_greedy(
    export: (Manifest, Vec<u8>),
    info: &ExportInfo,
    epsilon: f64,
    actions: &[[f32; 3]],
) -> Result<Behaviour, TrainError> {
    Ok(Behaviour::EpsilonGreedy {
        policy: info.guidance(&export.0, &export.1)?,
        epsilon,
        actions: actions.to_vec(),
    })
}

/// Log-density of `x` under a diagonal Gaussian of mean `m` and log standard deviation `ls`.
pub fn gauss_log_prob(x: &[f32; 3], m: &[f32; 3], ls: &[f32; 3]) -> f32 {
    const HALF_LOG_2PI: f32 = 0.918_938_5;
    (0..3)
        .map(|i| {
            let z = (x[i] - m[i]) / ls[i].exp();
            -0.5 * z * z - ls[i] - HALF_LOG_2PI
        })
        .sum()
}

/// Input normalisation of trained policies: depth and scan to [0, 1], the state roughly to
/// unit scale (goal range and height are metres, the bearing radians). Without the previous
/// action its three entries are divided by 1e9, which makes them zero to f32 precision.
pub fn normalisation(use_previous_action: bool) -> Normalisation {
    let p = if use_previous_action { 1.0 } else { 1e9 };
    Normalisation {
        depth_scale: 1.0 / policy::obs::DEPTH_CLIP_M,
        lidar_scale: 1.0 / policy::obs::SCAN_CLIP_M,
        state_mean: vec![3.0, 0.0, 0.0, 1.5, 0.0, 0.0, 0.0],
        state_std: vec![3.0, 1.5, 1.0, 1.0, p, p, p],
    }
}

/// Flight guidance from exported weights, through the embedded inference's loader.
///
/// # Errors
/// [`TrainError::Export`] when the loader refuses them.
pub fn guidance_from(manifest: &Manifest, bytes: &[u8]) -> Result<PolicyGuidance, TrainError> {
    let loaded = policy::net::from_parts(manifest.clone(), bytes, Path::new("(exported)"))
        .map_err(|e| TrainError::Export(e.to_string()))?;
    PolicyGuidance::new(loaded).map_err(|e| TrainError::Export(e.to_string()))
}

/// Adam's moments, one pair of tensors per parameter tensor (`{prefix}.m{i}`, `.v{i}`), `i`
/// counting on across the networks that share an optimiser.
pub(crate) fn push_net_moments(
    out: &mut Vec<NamedTensor>,
    prefix: &str,
    i: &mut usize,
    net: &BatchNet,
    opt: &Adam,
) {
    let mut off = 0;
    for (_, shape) in net.names() {
        let len: usize = shape.iter().product();
        out.push((
            format!("{prefix}.m{i}"),
            shape.to_vec(),
            opt.m[off..off + len].to_vec(),
        ));
        out.push((
            format!("{prefix}.v{i}"),
            shape.to_vec(),
            opt.v[off..off + len].to_vec(),
        ));
        off += len;
        *i += 1;
    }
}

pub(crate) fn restore_net_moments(
    get: &dyn Fn(&str) -> Option<Vec<f32>>,
    prefix: &str,
    i: &mut usize,
    net: &BatchNet,
    opt: &mut Adam,
) -> Result<(), crate::error::Td3Error> {
    let mut off = 0;
    for (_, shape) in net.names() {
        let len: usize = shape.iter().product();
        for (key, slot) in [
            (format!("{prefix}.m{i}"), &mut opt.m),
            (format!("{prefix}.v{i}"), &mut opt.v),
        ] {
            match get(&key) {
                Some(v) if v.len() == len => slot[off..off + len].copy_from_slice(&v),
                _ => return Err(crate::error::Td3Error::Checkpoint(key)),
            }
        }
        off += len;
        *i += 1;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_unknown_is_refused() {
        for a in Algo::ALL {
            assert_eq!(Algo::parse(a.name()).ok(), Some(a));
        }
        let e = Algo::parse("dqn")
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(
            e.contains("td3, sac, ppo, ddqn, dueling, d3qn, fuzzy"),
            "{e}"
        );
    }

    #[test]
    fn gaussian_log_prob_is_the_density() {
        // One dimension's standard normal at 0 is -0.9189; three are three times that.
        let lp = gauss_log_prob(&[0.0; 3], &[0.0; 3], &[0.0; 3]);
        assert!((lp + 3.0 * 0.918_938_5).abs() < 1e-5);
        // sigma = e: the density at the mean drops by log sigma per dimension.
        let lp = gauss_log_prob(&[1.0; 3], &[1.0; 3], &[1.0; 3]);
        assert!((lp + 3.0 * 1.918_938_5).abs() < 1e-5);
    }

    #[test]
    fn head_rows_are_cut() {
        let mut t: Vec<NamedTensor> = vec![
            (
                "head.weight".into(),
                vec![6, 2],
                (0..12).map(|i| i as f32).collect(),
            ),
            ("head.bias".into(), vec![6], vec![1.0; 6]),
            ("fusion.fc0.weight".into(), vec![6, 2], vec![0.0; 12]),
        ];
        keep_head_rows(&mut t, 3);
        assert_eq!(t[0].1, vec![3, 2]);
        assert_eq!(t[0].2, vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_eq!(t[1].1, vec![3]);
        assert_eq!(t[2].1, vec![6, 2]);
    }
}
