//! The training loop: several [`TrainEnv`]s collect experience in parallel threads with a
//! frozen copy of the policy (run by the embedded inference, from the weights as exported),
//! while the learner thread learns from what earlier chunks collected. The learner is chosen
//! by `run.algo` (`--algo`: TD3, SAC, PPO, the DQN family; [`crate::learner`]). Chunks are
//! joined in a fixed order, so a seeded run repeats.
//!
//! Episodes: each training arena's goals are a route flown from its first start in map order
//! or in reverse; arenas and directions alternate. One goal is one
//! episode; a reached goal hands over to the next from where the vehicle is, a collision or
//! a timeout restarts the route.

use crate::dqn::{Dqn, DqnParams};
use crate::env::{EnvConfig, TrainEnv};
use crate::error::{io, TrainError};
use crate::fuzzy::{FuzzyParams, FuzzyQ};
use crate::learner::{guidance_from, normalisation, Algo, Behaviour, Chunk, ExportInfo, Learner};
use crate::ppo::{Ppo, PpoParams};
use crate::reward::{Outcome, RewardKind};
use crate::sac::{Sac, SacParams};
use crate::td3::{Td3, Td3Learner, Td3Params};
use crate::validate::{self, Score};
use flight::config::Config;
use policy::apf::ApfParams;
use policy::net::batch::Tape;
use policy::net::manifest::{Manifest, Normalisation};
use policy::net::{init, Architecture, InputLayout};
use policy::{Action, Guidance};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::time::Instant;
use world::rng::Rng;
use world::World;

/// The training configuration file (`train/config/train.toml`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// The run.
    pub run: RunConfig,
    /// Episodes.
    pub env: EnvSection,
    /// TD3.
    pub td3: Td3Params,
    /// SAC (defaults when absent).
    #[serde(default)]
    pub sac: SacParams,
    /// PPO (defaults when absent).
    #[serde(default)]
    pub ppo: PpoParams,
    /// The DQN family (defaults when absent).
    #[serde(default)]
    pub dqn: DqnParams,
    /// Fuzzy rule-base Q(lambda) (defaults when absent).
    #[serde(default)]
    pub fuzzy: FuzzyParams,
    /// The set that chooses the checkpoint (absent: the validation arena does, and is then
    /// not a test arena).
    #[serde(default)]
    pub selection: Option<SelectionSection>,
}

/// First seed of the generated test arenas (`sar validate --generated 20` by default): they are
/// only reported, so training and selection must never draw them.
pub const TEST_SEED: u64 = 1_000_000;
/// Seeds reserved for test arenas, from [`TEST_SEED`].
pub const TEST_SEEDS: u64 = 1000;
/// Generated training arenas have seeds at or above this, far from the test and selection
/// seeds.
pub const TRAIN_SEED_FLOOR: u64 = 1 << 40;

/// The `[selection]` table: generated arenas from seeds that neither training nor the test set
/// uses, on which the validation protocol picks the checkpoint.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SelectionSection {
    /// Arenas, seeds `seed..seed + generated`.
    pub generated: u32,
    /// First seed.
    pub seed: u64,
    /// Protocol runs on each arena.
    pub runs: u32,
}

/// The `[run]` table.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// The learner (`td3`, `sac`, `ppo`, `ddqn`, `dueling`, `d3qn`, `fuzzy`; [`Algo`]).
    #[serde(default = "default_algo")]
    pub algo: String,
    /// Seed of everything random (networks, noise, sampling, sensors).
    pub seed: u64,
    /// States (decisions) to collect in all.
    pub states: u64,
    /// Environments stepped in parallel.
    pub envs: usize,
    /// Decisions each environment collects between learner phases.
    pub chunk: usize,
    /// Uniformly random actions for this many states before the actor acts.
    pub warmup_states: u64,
    /// TD3 updates per collected state.
    pub updates_per_state: f64,
    /// Run the validation protocol every this many states (and at the end).
    pub validate_every: u64,
    /// Validation runs (the protocol's 20; 0 skips validation, checkpoints are still written).
    pub validation_runs: u32,
    /// "apf" (APF-referenced) or "distance".
    pub reward: String,
    /// Reward per metre of progress of the distance reward.
    pub distance_per_metre: f32,
    /// Network variant (`policy::net::init::variant`).
    pub arch: String,
    /// Feed the previous command (the last three state entries) to the networks; when false
    /// the normalisation scales them to zero.
    pub use_previous_action: bool,
    /// Training arena maps, relative to the configuration file.
    pub arenas: Vec<PathBuf>,
    /// The validation arena, relative to the configuration file; training never sees it. With
    /// a `[selection]` table it is part of the test set, reported by `sar validate` only.
    pub validation_arena: PathBuf,
    /// Every second route flies a freshly generated arena (`world::arena`, seeds from
    /// [`TRAIN_SEED_FLOOR`] up), the others the `arenas` maps (all routes when there are none).
    #[serde(default)]
    pub generated_arenas: bool,
    /// Each route draws its vehicle (`env::Variation::draw`: lags, acceleration limits,
    /// tracking error, sensor noise) and its start heading.
    #[serde(default)]
    pub randomise: bool,
    /// With `randomise`, also a speed limit and a loop latency (`env::Variation::with_latency`).
    #[serde(default)]
    pub randomise_latency: bool,
    /// Moving obstacles in every training route (`train::movers`: team-mate-sized boxes
    /// flying about the arena at 0.2-0.6 m/s); 0 for none. Validation flies without them.
    #[serde(default)]
    pub moving_obstacles: usize,
    /// Longest hover of a moving obstacle at each point it reaches, seconds (0: they never
    /// stop). Team-mates hover (at a task, waiting for a leg, waiting for each other); a
    /// policy that only ever met obstacles that move on learns to wait for them.
    #[serde(default)]
    pub mover_pause_s: f64,
}

fn default_algo() -> String {
    "td3".into()
}

/// The `[env]` table.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvSection {
    /// Decisions per simulated second.
    pub decision_hz: f64,
    /// Decisions before a goal attempt times out.
    pub max_steps: u32,
    /// Clearance shaping (`reward::Shaping`): the range inside which a step is penalised,
    /// metres (0: off).
    #[serde(default)]
    pub clearance_m: f32,
    /// Penalty per step at zero clearance, falling linearly to 0 at `clearance_m`.
    #[serde(default)]
    pub clearance_weight: f32,
    /// Penalty of a step on which the safety layer's emergency override fired.
    #[serde(default)]
    pub emergency_penalty: f32,
    /// Reward per metre of progress towards the goal, on top of the base reward (with `apf`:
    /// paid for leaving APF's local minima, not only for agreeing with it).
    #[serde(default)]
    pub progress_per_metre: f32,
}

impl TrainConfig {
    /// Reads and checks a configuration; map paths become relative to the working directory.
    ///
    /// # Errors
    /// [`TrainError::Io`] or [`TrainError::Config`] naming the field.
    pub fn from_file(path: &Path) -> Result<Self, TrainError> {
        let text = std::fs::read_to_string(path).map_err(io(path))?;
        let mut c: TrainConfig =
            toml::from_str(&text).map_err(|e| TrainError::Config(e.to_string()))?;
        let base = path.parent().unwrap_or(Path::new("."));
        for a in &mut c.run.arenas {
            *a = base.join(&*a);
        }
        c.run.validation_arena = base.join(&c.run.validation_arena);
        c.check()?;
        Ok(c)
    }

    /// Checks ranges.
    ///
    /// # Errors
    /// [`TrainError::Config`] naming the field.
    pub fn check(&self) -> Result<(), TrainError> {
        let bad = |f: &str, why: &str| Err(TrainError::Config(format!("{f}: {why}")));
        let r = &self.run;
        let t = &self.td3;
        Algo::parse(&r.algo)?;
        self.sac.check()?;
        self.ppo.check()?;
        self.dqn.check()?;
        self.fuzzy.check()?;
        if r.envs == 0 || r.envs > 64 {
            return bad("run.envs", "must be 1..=64");
        }
        if r.chunk == 0 {
            return bad("run.chunk", "must be at least 1");
        }
        if r.moving_obstacles > 8 {
            return bad("run.moving_obstacles", "must be 0..=8");
        }
        if !(r.mover_pause_s.is_finite() && (0.0..=60.0).contains(&r.mover_pause_s)) {
            return bad("run.mover_pause_s", "must be in [0, 60]");
        }
        if !(r.updates_per_state.is_finite() && (0.0..=16.0).contains(&r.updates_per_state)) {
            return bad("run.updates_per_state", "must be in [0, 16]");
        }
        if r.reward != "apf" && r.reward != "distance" {
            return bad("run.reward", "must be \"apf\" or \"distance\"");
        }
        if !r.distance_per_metre.is_finite() {
            return bad("run.distance_per_metre", "must be finite");
        }
        if init::variant(&r.arch).is_none() {
            return bad("run.arch", "unknown network variant");
        }
        if r.arenas.is_empty() && !r.generated_arenas {
            return bad(
                "run.arenas",
                "needs at least one training arena (or run.generated_arenas)",
            );
        }
        if let Some(sel) = &self.selection {
            if sel.generated == 0 || sel.runs == 0 {
                return bad("selection", "needs at least one arena and one run");
            }
            let end = sel.seed.saturating_add(u64::from(sel.generated));
            if sel.seed < TEST_SEED + TEST_SEEDS && end > TEST_SEED {
                return bad(
                    "selection.seed",
                    "overlaps the test arenas' seeds (1000000..1001000)",
                );
            }
            if end > TRAIN_SEED_FLOOR {
                return bad("selection.seed", "overlaps the training arenas' seeds");
            }
        }
        let e = &self.env;
        if ![
            e.clearance_m,
            e.clearance_weight,
            e.emergency_penalty,
            e.progress_per_metre,
        ]
        .iter()
        .all(|v| v.is_finite() && (0.0..=10.0).contains(v))
        {
            return bad(
                "env.clearance_m/clearance_weight/emergency_penalty/progress_per_metre",
                "must be in [0, 10]",
            );
        }
        if r.arenas.contains(&r.validation_arena) {
            return bad("run.validation_arena", "must not be a training arena");
        }
        if !(self.env.decision_hz.is_finite() && (1.0..=100.0).contains(&self.env.decision_hz)) {
            return bad("env.decision_hz", "must be in [1, 100]");
        }
        if self.env.max_steps == 0 {
            return bad("env.max_steps", "must be at least 1");
        }
        let unit = |v: f64| v.is_finite() && v > 0.0 && v <= 1.0;
        if !(unit(t.gamma) && unit(t.tau)) {
            return bad("td3.gamma/tau", "must be in (0, 1]");
        }
        if !(t.actor_lr.is_finite()
            && t.actor_lr > 0.0
            && t.critic_lr.is_finite()
            && t.critic_lr > 0.0)
        {
            return bad("td3.actor_lr/critic_lr", "must be positive");
        }
        if t.batch == 0 || t.buffer < t.batch {
            return bad("td3.batch/buffer", "batch must be >= 1 and buffer >= batch");
        }
        if t.buffer > 2_000_000 {
            return bad("td3.buffer", "at most 2000000 transitions");
        }
        for (f, v) in [
            ("td3.target_noise", t.target_noise),
            ("td3.noise_clip", t.noise_clip),
            ("td3.exploration_noise", t.exploration_noise),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(f, "must be finite and >= 0");
            }
        }
        Ok(())
    }

    /// The reward this configuration trains on, with the flight configuration's APF.
    pub fn reward_kind(&self, flight: &Config) -> RewardKind {
        if self.run.reward == "distance" {
            RewardKind::Distance {
                per_metre: self.run.distance_per_metre,
            }
        } else {
            RewardKind::ApfReference(apf_params(flight))
        }
    }

    /// The environment settings: episodes from this file, limits, safety layer and altitude
    /// filter from the flight configuration (the ones the flight binary flies with).
    pub fn env_config(&self, flight: &Config) -> EnvConfig {
        EnvConfig {
            decision_hz: self.env.decision_hz,
            max_steps: self.env.max_steps,
            goal_tolerance_m: flight.mission.goal_tolerance_m,
            goal_height_tolerance_m: flight.mission.goal_height_tolerance_m,
            takeoff_height_m: flight.mission.takeoff_height_m,
            reward: self.reward_kind(flight),
            limits: flight.limits,
            safety: flight.safety,
            altitude: flight.altitude,
            shaping: crate::reward::Shaping {
                clearance_m: self.env.clearance_m,
                clearance_weight: self.env.clearance_weight,
                emergency_penalty: self.env.emergency_penalty,
                progress_per_metre: self.env.progress_per_metre,
            },
            moving_obstacles: self.run.moving_obstacles,
            mover_pause_s: self.run.mover_pause_s,
        }
    }
}

/// The APF controller as the flight configuration sets it up.
pub fn apf_params(flight: &Config) -> ApfParams {
    ApfParams {
        repulse_within_m: flight.apf_repulse_within_m,
        ..ApfParams::default()
    }
}

/// Loads a map.
///
/// # Errors
/// [`TrainError::Map`].
pub fn load_map(path: &Path) -> Result<World, TrainError> {
    World::from_file(path).map_err(|source| TrainError::Map {
        path: path.to_path_buf(),
        source,
    })
}

/// The actor as a manifest and safetensors bytes: what gets committed and what flies.
///
/// # Errors
/// A serialisation error.
pub fn export_actor(
    td3: &Td3,
    arch: &Architecture,
    norm: &Normalisation,
    decision_hz: f64,
    trained_by: &str,
) -> Result<(Manifest, Vec<u8>), TrainError> {
    let tensors = td3.actor.export();
    let bytes = init::to_safetensors(&tensors).map_err(TrainError::Export)?;
    let mut m = init::manifest_for(arch.clone(), "actor.safetensors", trained_by);
    m.normalisation = norm.clone();
    m.decision_hz = Some(decision_hz as f32);
    Ok((m, bytes))
}

/// How one episode (one goal attempt) ended.
#[derive(Debug, Clone, Copy)]
struct EpisodeEnd {
    ret: f32,
    outcome: Outcome,
}

/// One environment and the route it is flying.
struct Worker {
    id: usize,
    worlds: Vec<World>,
    config: EnvConfig,
    env: Option<TrainEnv>,
    route: Vec<[f32; 3]>,
    next_goal: usize,
    routes_started: u64,
    rng: Rng,
    seed: u64,
    ret: f32,
    row: Vec<f32>,
    norm: Normalisation,
    /// How observations become the learner's rows (the actor's input).
    layout: InputLayout,
    generated: bool,
    randomise: bool,
    randomise_latency: bool,
    /// Drawn vehicles that crashed or were refused before their route began.
    failed_starts: u64,
    /// A stochastic actor's passes (SAC's behaviour).
    tape: Tape,
}

impl Worker {
    fn start_route(&mut self) -> Result<(), TrainError> {
        let k = self.routes_started;
        self.routes_started += 1;
        let seed = self.seed ^ ((self.id as u64) << 48) ^ (k << 8);
        let pair = k / 2;
        let world = if self.generated && (self.worlds.is_empty() || pair.is_multiple_of(2)) {
            // A fresh arena for each pair of routes (there and back), from seeds far from the
            // selection and test sets'.
            let pair_seed = self.seed ^ ((self.id as u64) << 48) ^ (pair << 8) ^ 0xA7E4A;
            let s = TRAIN_SEED_FLOOR | (Rng::new(pair_seed).next_u64() >> 24);
            world::arena::generate(s, &world::arena::ArenaConfig::default())
        } else {
            self.worlds[(pair / if self.generated { 2 } else { 1 }) as usize % self.worlds.len()]
                .clone()
        };
        let reverse = k % 2 == 1;
        // The legs a routed mission flies: the roadmap's corners are goals of their own here.
        let route = validate::routed(&world, reverse, self.config.takeoff_height_m);
        let mut env = None;
        if self.randomise {
            // A drawn vehicle can drift into a wall while it takes off (PX4 does too, by up to
            // 0.6 m): draw again, a few times, before falling back to the nominal vehicle.
            for _ in 0..4 {
                let mut w = world.clone();
                if let Some(start) = w.starts.first_mut() {
                    start.yaw_rad = self
                        .rng
                        .uniform(-std::f64::consts::PI, std::f64::consts::PI);
                }
                let mut v = crate::env::Variation::draw(&mut self.rng, seed);
                if self.randomise_latency {
                    v = v.with_latency(&mut self.rng);
                }
                if let Ok(e) = TrainEnv::with_vehicle(w, 0, self.config, &v) {
                    env = Some(e);
                    break;
                }
                self.failed_starts += 1;
            }
        }
        let env = match env {
            Some(e) => e,
            None => TrainEnv::new(world, 0, self.config, seed)?,
        };
        self.env = Some(env);
        self.route = route;
        self.next_goal = 0;
        self.begin_goal();
        Ok(())
    }

    fn begin_goal(&mut self) {
        if let Some(env) = &mut self.env {
            let g = self.route[self.next_goal];
            let obs = env.set_goal(g);
            self.layout.write(&self.norm, obs, &mut self.row);
        }
        self.ret = 0.0;
    }

    /// Collects `n` decisions acting as `behaviour` says.
    fn collect(
        &mut self,
        n: usize,
        mut behaviour: Behaviour,
        buf: &mut Chunk,
    ) -> Result<(), TrainError> {
        buf.clear();
        buf.sigma = match &behaviour {
            Behaviour::Gaussian { sigma, .. } => *sigma,
            _ => [0.0; 3],
        };
        let mut next_row = vec![0.0f32; self.layout.len()];
        for _ in 0..n {
            if self.env.is_none() || self.route.is_empty() {
                self.start_route()?;
            }
            let Some(env) = self.env.as_mut() else {
                continue;
            };
            // (sample before clipping, mean action)
            let (raw, mean) = match &mut behaviour {
                Behaviour::Random(None) => {
                    let a = [0; 3].map(|_| self.rng.uniform(-1.0, 1.0) as f32);
                    (a, a)
                }
                Behaviour::Random(Some(set)) => {
                    let a = set[(self.rng.next_u64() % set.len().max(1) as u64) as usize];
                    (a, a)
                }
                Behaviour::Gaussian { policy, sigma } => {
                    let d = policy.decide(env.observation()).to_array();
                    let mut raw = d;
                    for (x, s) in raw.iter_mut().zip(sigma.iter()) {
                        *x += self.rng.gauss(*s) as f32;
                    }
                    (raw, d)
                }
                Behaviour::EpsilonGreedy {
                    policy,
                    epsilon,
                    actions,
                } => {
                    let d = policy.decide(env.observation()).to_array();
                    let a = if self.rng.uniform(0.0, 1.0) < *epsilon {
                        actions[(self.rng.next_u64() % actions.len().max(1) as u64) as usize]
                    } else {
                        d
                    };
                    (a, d)
                }
                Behaviour::Squashed { net, log_std } => {
                    let out = net.forward(&self.row, None, &mut self.tape);
                    let mut raw = [0.0f32; 3];
                    let mut mean = [0.0f32; 3];
                    for i in 0..3 {
                        let sigma = out[3 + i].clamp(log_std.0, log_std.1).exp();
                        raw[i] = (out[i] + sigma * self.rng.gauss(1.0) as f32).tanh();
                        mean[i] = out[i].tanh();
                    }
                    (raw, mean)
                }
            };
            let action = raw.map(|x| x.clamp(-1.0, 1.0));
            let step = env.step(Action {
                vx: action[0],
                yaw_rate: action[1],
                vz_up: action[2],
            });
            self.layout
                .write(&self.norm, env.observation(), &mut next_row);
            buf.obs.extend_from_slice(&self.row);
            buf.next.extend_from_slice(&next_row);
            buf.action.push(action);
            buf.raw.push(raw);
            buf.mean.push(mean);
            buf.reward.push(step.reward);
            let terminal = matches!(
                step.outcome,
                Some(Outcome::GoalReached | Outcome::Collision)
            );
            buf.terminal.push(terminal);
            buf.ended.push(step.outcome.is_some());
            self.ret += step.reward;
            std::mem::swap(&mut self.row, &mut next_row);
            if let Some(outcome) = step.outcome {
                buf.episodes.push((self.ret, outcome));
                if outcome == Outcome::GoalReached && self.next_goal + 1 < self.route.len() {
                    self.next_goal += 1;
                    self.begin_goal();
                } else {
                    self.env = None;
                }
            }
        }
        Ok(())
    }
}

/// The learner `cfg.run.algo` names, fresh.
///
/// # Errors
/// [`TrainError`] for an unknown learner or an architecture without batched passes.
pub fn build_learner(
    cfg: &TrainConfig,
    arch: &Architecture,
    rng: &mut Rng,
) -> Result<Box<dyn Learner>, TrainError> {
    let algo = Algo::parse(&cfg.run.algo)?;
    // Only TD3 and SAC keep rows of any length (the swarm paper's MLP learned with SAC).
    if InputLayout::of(arch) != Some(InputLayout::Branches)
        && !matches!(algo, Algo::Td3 | Algo::Sac)
    {
        return Err(TrainError::Config(format!(
            "run.arch {:?}: an mlp trains with td3 or sac, not {}",
            cfg.run.arch, cfg.run.algo
        )));
    }
    Ok(match algo {
        Algo::Td3 => Box::new(Td3Learner::new(arch, cfg.td3, rng)?),
        Algo::Sac => Box::new(Sac::new(arch, cfg.sac, rng)?),
        Algo::Ppo => Box::new(Ppo::new(arch, cfg.ppo, rng)?),
        a @ (Algo::DoubleDqn | Algo::DuelingDqn | Algo::D3qn) => {
            Box::new(Dqn::new(a, arch, cfg.dqn, rng)?)
        }
        Algo::FuzzyQ => Box::new(FuzzyQ::new(
            cfg.fuzzy,
            normalisation(cfg.run.use_previous_action),
        )),
    })
}

/// What a training run did.
#[derive(Debug, Clone)]
pub struct TrainReport {
    /// States collected (including those before a resume).
    pub states: u64,
    /// Episodes (goal attempts).
    pub episodes: u64,
    /// Gradient updates of the learner.
    pub updates: u64,
    /// Wall-clock seconds of this invocation.
    pub wall_s: f64,
    /// Validation scores: (states, score).
    pub validations: Vec<(u64, Score)>,
    /// The best validation, if any ran.
    pub best: Option<(u64, Score)>,
    /// Last losses (value side, policy side); finite in a healthy run (the policy side is
    /// `NaN` for the DQN family, which has none).
    pub last_losses: (f32, f32),
    /// Transitions the learner holds at the end (its replay buffer; PPO's unfinished rollout).
    pub replay_len: usize,
    /// Drawn vehicles that crashed or were refused before their route began (drawn again).
    pub failed_starts: u64,
}

/// The checkpoint's bookkeeping, beside its tensors.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct CheckpointMeta {
    states: u64,
    episodes: u64,
    updates: u64,
    seed: u64,
    #[serde(default = "default_algo")]
    algo: String,
    reward: String,
    arch: String,
    best: Option<(u64, u32, u32, f64)>,
    wall_s: f64,
}

/// Options of one invocation.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Output directory (curves, plots, checkpoints, the best policy).
    pub out: PathBuf,
    /// Continue from `out/checkpoint.*`.
    pub resume: bool,
    /// Draw the progress bar.
    pub progress: bool,
    /// Stop after this many states even if the config asks for more (the smoke test).
    pub max_states: Option<u64>,
    /// Validation threads.
    pub threads: usize,
}

/// Trains as `cfg` says; writes `learning_curve.csv`, `validation.csv`, `learning_curve.png`
/// and `.svg`, `checkpoint.safetensors` + `.json` and `best/` (manifest and weights of the
/// best validated actor) into `opts.out`.
///
/// # Errors
/// [`TrainError`] for files, maps, the environment or the networks.
pub fn train(
    cfg: &TrainConfig,
    flight: &Config,
    opts: &RunOptions,
) -> Result<TrainReport, TrainError> {
    let t0 = Instant::now();
    std::fs::create_dir_all(&opts.out).map_err(io(&opts.out))?;
    let arch = init::variant(&cfg.run.arch)
        .ok_or_else(|| TrainError::Config("run.arch: unknown variant".into()))?;
    let layout = InputLayout::of(&arch)
        .ok_or_else(|| TrainError::Config("run.arch: an mlp of no known input".into()))?;
    let worlds = cfg
        .run
        .arenas
        .iter()
        .map(|p| load_map(p))
        .collect::<Result<Vec<_>, _>>()?;
    // What chooses the checkpoint: the selection set when there is one, else the validation
    // arena (which is then not a test arena).
    let (selection_worlds, selection_runs) = match &cfg.selection {
        Some(sel) => (
            (0..u64::from(sel.generated))
                .map(|k| {
                    world::arena::generate(sel.seed + k, &world::arena::ArenaConfig::default())
                })
                .collect::<Vec<_>>(),
            sel.runs,
        ),
        None => (
            vec![load_map(&cfg.run.validation_arena)?],
            cfg.run.validation_runs,
        ),
    };
    let selection_name = match &cfg.selection {
        Some(sel) => format!(
            "the selection set ({} generated arenas, seeds {}..{})",
            sel.generated,
            sel.seed,
            sel.seed + u64::from(sel.generated)
        ),
        None => selection_worlds[0].name.clone(),
    };
    let selection_attempts: u32 = selection_worlds
        .iter()
        .map(|w| w.goals.len() as u32 * selection_runs)
        .sum();
    let env_config = cfg.env_config(flight);
    let norm = normalisation(cfg.run.use_previous_action);
    // Selection flies the protocol's arenas as they are, without moving obstacles.
    let val_config = EnvConfig {
        reward: RewardKind::Distance { per_metre: 0.0 },
        moving_obstacles: 0,
        ..env_config
    };
    let mut rng = Rng::new(cfg.run.seed);
    let algo = Algo::parse(&cfg.run.algo)?;
    let title = format!("{} learning curve", algo.label());
    let mut learner = build_learner(cfg, &arch, &mut rng)?;
    let info = ExportInfo {
        arch: arch.clone(),
        norm: norm.clone(),
        decision_hz: cfg.env.decision_hz,
        trained_by: format!(
            "sar train ({}, {} reward, seed {})",
            algo.label(),
            cfg.run.reward,
            cfg.run.seed
        ),
    };
    let ckpt_t = opts.out.join("checkpoint.safetensors");
    let ckpt_j = opts.out.join("checkpoint.json");
    let (mut states, mut episodes, mut best, mut wall_before) = (0u64, 0u64, None, 0.0);
    if opts.resume {
        let meta: CheckpointMeta = serde_json::from_str(
            &std::fs::read_to_string(&ckpt_j).map_err(io(&ckpt_j))?,
        )
        .map_err(|e| TrainError::Checkpoint {
            path: ckpt_j.clone(),
            reason: e.to_string(),
        })?;
        if meta.reward != cfg.run.reward || meta.arch != cfg.run.arch || meta.algo != cfg.run.algo {
            return Err(TrainError::Checkpoint {
                path: ckpt_j,
                reason: format!(
                    "made with {} / reward {} / arch {}, the config says {} / {} / {}",
                    meta.algo, meta.reward, meta.arch, cfg.run.algo, cfg.run.reward, cfg.run.arch
                ),
            });
        }
        let bytes = std::fs::read(&ckpt_t).map_err(io(&ckpt_t))?;
        let st =
            safetensors::SafeTensors::deserialize(&bytes).map_err(|e| TrainError::Checkpoint {
                path: ckpt_t.clone(),
                reason: e.to_string(),
            })?;
        let get = |name: &str| -> Option<Vec<f32>> {
            let t = st.tensor(name).ok()?;
            (t.dtype() == safetensors::Dtype::F32).then(|| {
                t.data()
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect()
            })
        };
        learner.restore(meta.updates, &get)?;
        states = meta.states;
        episodes = meta.episodes;
        wall_before = meta.wall_s;
        best = meta.best.map(|(s, g, c, t)| {
            (
                s,
                Score {
                    goals: g,
                    collisions: c,
                    mean_goal_time_s: t,
                    ..Score::default()
                },
            )
        });
        // Fresh noise streams after a resume, still determined by the seed and the count.
        rng = Rng::new(cfg.run.seed ^ states.wrapping_mul(0x9E37_79B9));
    }
    let target_states = opts
        .max_states
        .map_or(cfg.run.states, |m| m.min(cfg.run.states));
    let mut workers: Vec<Worker> = (0..cfg.run.envs)
        .map(|id| Worker {
            id,
            worlds: worlds.clone(),
            config: env_config,
            env: None,
            route: Vec::new(),
            next_goal: 0,
            routes_started: (id as u64) + states / 100,
            rng: Rng::new(cfg.run.seed ^ (0xA5A5 + id as u64) ^ states),
            seed: cfg.run.seed ^ states,
            ret: 0.0,
            row: vec![0.0; layout.len()],
            norm: norm.clone(),
            layout,
            generated: cfg.run.generated_arenas,
            randomise: cfg.run.randomise,
            randomise_latency: cfg.run.randomise_latency,
            failed_starts: 0,
            tape: Tape::default(),
        })
        .collect();
    let mut bufs: Vec<Chunk> = (0..cfg.run.envs).map(|_| Chunk::default()).collect();
    let bar = if opts.progress {
        indicatif::ProgressBar::new(target_states)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{elapsed_precise} [{bar:30}] {pos}/{len} states (eta {eta}) {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    bar.set_position(states);
    let curve_path = opts.out.join("learning_curve.csv");
    let val_path = opts.out.join("validation.csv");
    let mut curve = if opts.resume {
        std::fs::read_to_string(&curve_path).unwrap_or_default()
    } else {
        "states,episodes,wall_s,mean_return_50,success_50,collisions_50,critic_loss,actor_loss\n"
            .to_string()
    };
    let mut val_csv = if opts.resume {
        std::fs::read_to_string(&val_path).unwrap_or_default()
    } else {
        "states,goals,attempts,collisions,timeouts,mean_goal_time_s\n".to_string()
    };
    let mut recent: std::collections::VecDeque<EpisodeEnd> = Default::default();
    let mut pending_updates = 0.0f64;
    let mut validations = Vec::new();
    let mut last_losses = (f32::NAN, f32::NAN);
    let mut next_validation =
        (states / cfg.run.validate_every.max(1) + 1) * cfg.run.validate_every.max(1);
    // A learner without a warm-up (PPO) learns from its own actions from the first state.
    let warmup_states = if learner.warmup().is_some() {
        cfg.run.warmup_states
    } else {
        0
    };
    let learn_from = warmup_states.max(learner.min_batch() as u64) as usize;
    while states < target_states {
        let behaviour = match learner.warmup() {
            Some(random) if states < warmup_states && !opts.resume => random,
            _ => learner.behaviour(&info)?,
        };
        let chunk = cfg.run.chunk.min(
            usize::try_from((target_states - states).div_ceil(cfg.run.envs as u64))
                .unwrap_or(usize::MAX),
        );
        let n_updates = if learner.held() >= learn_from {
            let n = pending_updates.floor();
            pending_updates -= n;
            n as u64
        } else {
            pending_updates = 0.0;
            0
        };
        let (results, losses) = std::thread::scope(|s| {
            let handles: Vec<_> = workers
                .iter_mut()
                .zip(bufs.iter_mut())
                .map(|(w, b)| {
                    let be = behaviour.clone();
                    s.spawn(move || w.collect(chunk, be, b))
                })
                .collect();
            let losses = learner.learn(n_updates, &mut rng);
            let results: Vec<Result<(), TrainError>> = handles
                .into_iter()
                .map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
                .collect();
            (results, losses)
        });
        for r in results {
            r?;
        }
        if let Some(l) = losses {
            last_losses = (l.critic, l.actor);
        }
        let mut collected = 0u64;
        for b in &bufs {
            learner.ingest(b);
            collected += b.len() as u64;
            for &(ret, outcome) in &b.episodes {
                recent.push_back(EpisodeEnd { ret, outcome });
                if recent.len() > 50 {
                    recent.pop_front();
                }
                episodes += 1;
            }
        }
        states += collected;
        pending_updates += collected as f64 * cfg.run.updates_per_state;
        let n = recent.len().max(1) as f32;
        let mean_ret = recent.iter().map(|e| e.ret).sum::<f32>() / n;
        let success = recent
            .iter()
            .filter(|e| e.outcome == Outcome::GoalReached)
            .count() as f32
            / n;
        let coll = recent
            .iter()
            .filter(|e| e.outcome == Outcome::Collision)
            .count() as f32
            / n;
        let wall = wall_before + t0.elapsed().as_secs_f64();
        curve.push_str(&format!(
            "{states},{episodes},{wall:.1},{mean_ret:.3},{success:.3},{coll:.3},{:.5},{:.5}\n",
            last_losses.0, last_losses.1
        ));
        bar.set_position(states);
        bar.set_message(format!(
            "ep return {mean_ret:.1} | success {:.0}% | best val {}",
            success * 100.0,
            best.as_ref().map_or("-".to_string(), |(_, s)| format!(
                "{}/{}",
                s.goals, selection_attempts
            ))
        ));
        if states >= next_validation || states >= target_states {
            next_validation += cfg.run.validate_every.max(1);
            let (m, b) = learner.export(&info)?;
            if selection_runs > 0 {
                let g = guidance_from(&m, &b)?;
                let mut score = Score::default();
                for w in &selection_worlds {
                    score.merge(&validate::protocol(
                        w,
                        val_config,
                        selection_runs,
                        opts.threads.max(1),
                        || g.clone(),
                    )?);
                }
                val_csv.push_str(&format!(
                    "{states},{},{},{},{},{:.2}\n",
                    score.goals,
                    score.attempts,
                    score.collisions,
                    score.timeouts,
                    score.mean_goal_time_s
                ));
                bar.suspend(|| eprintln!("validation at {states} states: {score}"));
                validations.push((states, score.clone()));
                // Every validated actor is kept (78 kB each), for selection and inspection.
                let dir = opts.out.join("checkpoints").join(states.to_string());
                std::fs::create_dir_all(&dir).map_err(io(&dir))?;
                let mut mc = m.clone();
                mc.provenance.validation = format!("{score}, after {states} states");
                write_policy(&dir, &mc, &b)?;
                if best.as_ref().is_none_or(|(_, b)| score.better_than(b)) {
                    best = Some((states, score.clone()));
                    let dir = opts.out.join("best");
                    std::fs::create_dir_all(&dir).map_err(io(&dir))?;
                    let mut m = m;
                    m.provenance.arenas = cfg
                        .run
                        .arenas
                        .iter()
                        .map(|p| {
                            p.file_name().map_or_else(
                                || p.display().to_string(),
                                |f| f.to_string_lossy().into_owned(),
                            )
                        })
                        .collect();
                    if cfg.run.generated_arenas {
                        m.provenance
                            .arenas
                            .push("generated arenas (world::arena, seeds >= 2^40)".into());
                    }
                    m.provenance.validation = format!(
                        "{score} on {selection_name} ({selection_runs} runs), after {states} states"
                    );
                    m.provenance.date = date_now();
                    write_policy(&dir, &m, &b)?;
                }
            }
            // Checkpoint with each validation, and write the curves so far.
            let st = learner.state();
            let bytes = init::to_safetensors(&st).map_err(TrainError::Export)?;
            std::fs::write(&ckpt_t, bytes).map_err(io(&ckpt_t))?;
            let meta = CheckpointMeta {
                states,
                episodes,
                updates: learner.updates(),
                seed: cfg.run.seed,
                algo: cfg.run.algo.clone(),
                reward: cfg.run.reward.clone(),
                arch: cfg.run.arch.clone(),
                best: best
                    .as_ref()
                    .map(|(s, b)| (*s, b.goals, b.collisions, b.mean_goal_time_s)),
                wall_s: wall,
            };
            let text = serde_json::to_string_pretty(&meta)
                .map_err(|e| TrainError::Export(e.to_string()))?;
            std::fs::write(&ckpt_j, text).map_err(io(&ckpt_j))?;
            write_outputs(&opts.out, &title, &curve, &val_csv)?;
        }
    }
    write_outputs(&opts.out, &title, &curve, &val_csv)?;
    bar.finish_and_clear();
    Ok(TrainReport {
        states,
        episodes,
        updates: learner.updates(),
        wall_s: t0.elapsed().as_secs_f64(),
        validations,
        best,
        last_losses,
        replay_len: learner.held(),
        failed_starts: workers.iter().map(|w| w.failed_starts).sum(),
    })
}

/// Writes `manifest.json` and the weights it names into `dir`.
fn write_policy(dir: &Path, m: &Manifest, weights: &[u8]) -> Result<(), TrainError> {
    let mp = dir.join("manifest.json");
    let text = serde_json::to_string_pretty(m).map_err(|e| TrainError::Export(e.to_string()))?;
    std::fs::write(&mp, text).map_err(io(&mp))?;
    let wp = dir.join(&m.weights);
    std::fs::write(&wp, weights).map_err(io(&wp))
}

fn write_outputs(out: &Path, title: &str, curve: &str, val: &str) -> Result<(), TrainError> {
    let cp = out.join("learning_curve.csv");
    std::fs::write(&cp, curve).map_err(io(&cp))?;
    let vp = out.join("validation.csv");
    std::fs::write(&vp, val).map_err(io(&vp))?;
    let fig = plots::learning_curve(title, curve, val)?;
    let pp = out.join("learning_curve.png");
    std::fs::write(&pp, &fig.png).map_err(io(&pp))?;
    let sp = out.join("learning_curve.svg");
    std::fs::write(&sp, &fig.svg).map_err(io(&sp))?;
    Ok(())
}

/// Today's date (UTC, ISO 8601) from the system clock.
pub(crate) fn date_now() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let days = (secs / 86_400) as i64;
    // Civil from days (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!("{y:04}-{m:02}-{d:02}")
}
