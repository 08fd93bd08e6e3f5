//! Training of the graph-attention allocator (`team::gat` over `policy::gat`): imitation of
//! the classical planner (`team::heuristic::plan_from`) with DAgger, on generated layouts.
//!
//! Why imitation and not the SAR paper's TD3 with `r = dC - lambda_d dD - lambda_c C`: the
//! allocator's choice is discrete (one of `M + 1`), and on makespan the planner already gives a
//! near-optimal continuation from any state (equal to the exact solver on the sizes the exact
//! solver takes, `docs/team.md`), so every decision can be labelled with the planner's first
//! move. DAgger (Ross et al., 2011) labels the states the learner itself reaches: round `k`
//! flies the planner with probability `0.5^k` and the network otherwise, and the network is
//! trained on every labelled state so far. Then (`pg_rounds`) REINFORCE on the makespan
//! itself: several sampled runs per layout, each run's makespan against their mean as the
//! advantage, from the imitation's best network; a round is kept only if it scores better.
//!
//! - Training layouts: `team::layout::generate` with seeds from `2^40 + seed * 2^20`, 4-30
//!   tasks, 2-4 vehicles. Selection: 24 layouts with seeds from 3,000,000 (5-30 tasks), scored
//!   by the mean makespan above the planner's. `team scale` uses seeds 1-5, which neither
//!   draws.
//! - Output: `curve.csv` (round, states, loss, selection gap), `curve.png`/`.svg`, `last/` and
//!   `best/` (manifest and safetensors; `best` is the round with the least selection gap).

use policy::gat::{cross_entropy, GatArch, GatManifest, GatNet, GatTape, GraphInput, Mode};
use policy::net::batch::Adam;
use policy::net::manifest::Provenance;
use std::path::{Path, PathBuf};
use std::time::Instant;
use team::alloc::{self, Allocator, Decision, FleetVehicle};
use team::gat::{Gat, FEATURES, FEATURE_VERSION, PAIR_FEATURES};
use team_link::graph::{GraphConfig, WaypointGraph};
use world::rng::Rng;

/// What a training run does.
#[derive(Debug, Clone, PartialEq)]
pub struct GatTrainConfig {
    /// Seed of the layouts, the initial weights and the mixing draws.
    pub seed: u64,
    /// DAgger rounds (round 0 flies the planner only).
    pub rounds: usize,
    /// Training layouts, each flown once per round.
    pub layouts: usize,
    /// Passes over all labelled states per round.
    pub epochs: usize,
    /// Graphs per gradient step.
    pub batch: usize,
    /// Adam learning rate.
    pub lr: f64,
    /// Least and most tasks of a training layout.
    pub tasks: (usize, usize),
    /// Least and most vehicles of a training layout.
    pub vehicles: (usize, usize),
    /// Selection layouts.
    pub selection: usize,
    /// Worker threads for the rollouts and the selection.
    pub threads: usize,
    /// Learning-rate factor per round (1 keeps it constant).
    pub lr_decay: f64,
    /// Width of each attention head.
    pub head_dim: usize,
    /// Hidden width of the pair MLP.
    pub pair_hidden: usize,
    /// Policy-gradient rounds after imitation (0: imitation only).
    pub pg_rounds: usize,
    /// Sampled runs per layout and policy-gradient round.
    pub pg_samples: usize,
    /// Adam learning rate of the policy-gradient rounds.
    pub pg_lr: f64,
}

impl Default for GatTrainConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            rounds: 10,
            layouts: 300,
            epochs: 3,
            batch: 32,
            lr: 1e-3,
            tasks: (4, 30),
            vehicles: (2, 4),
            selection: 24,
            threads: 2,
            lr_decay: 0.95,
            head_dim: 16,
            pair_hidden: 32,
            pg_rounds: 4,
            pg_samples: 8,
            pg_lr: 3e-5,
        }
    }
}

/// Why training stopped.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum GatTrainError {
    /// The configuration is out of range.
    #[error("config: {0}")]
    Config(String),
    /// A layout could not be generated or has no graph.
    #[error("layout seed {seed}: {reason}")]
    Layout {
        /// Seed.
        seed: u64,
        /// Why.
        reason: String,
    },
    /// A file could not be written.
    #[error("cannot write {path}: {source}")]
    Io {
        /// Path.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The network refused a batch (a bug in the feature builder).
    #[error(transparent)]
    Net(#[from] policy::gat::GatError),
    /// The curve could not be drawn.
    #[error(transparent)]
    Plot(#[from] plots::PlotError),
    /// Weights could not be serialised.
    #[error("weights: {0}")]
    Weights(String),
}

/// What a run did.
#[derive(Debug, Clone, PartialEq)]
pub struct GatReport {
    /// Labelled states at the end.
    pub states: usize,
    /// Round whose network is in `best/`.
    pub best_round: usize,
    /// Its mean makespan above the planner's on the selection layouts, per cent.
    pub best_gap_percent: f64,
    /// Wall-clock time, seconds.
    pub wall_s: f64,
}

/// A labelled decision.
#[derive(Debug, Clone)]
struct Sample {
    input: GraphInput,
    labels: Vec<Option<usize>>,
}

/// A generated layout's graph, starts and tasks.
struct Case {
    g: WaypointGraph,
    starts: Vec<usize>,
    tasks: Vec<usize>,
}

fn case(seed: u64, tasks: usize, vehicles: usize) -> Result<Case, GatTrainError> {
    let err = |reason: String| GatTrainError::Layout { seed, reason };
    let w = team::layout::generate(seed, tasks, vehicles).map_err(|e| err(e.to_string()))?;
    let g = WaypointGraph::from_world(&w, &GraphConfig::default(), 1.5)
        .map_err(|e| err(e.to_string()))?;
    let (starts, tasks) = (g.starts(), g.tasks());
    Ok(Case { g, starts, tasks })
}

/// Flies the planner or the network (by a draw per decision) and records every decision with
/// the planner's labels.
struct Teacher<'a> {
    gat: Gat,
    planner_p: f64,
    rng: Rng,
    samples: &'a mut Vec<Sample>,
}

impl Allocator for Teacher<'_> {
    fn name(&self) -> &'static str {
        "dagger"
    }
    fn assign(
        &mut self,
        g: &WaypointGraph,
        idle: &[(usize, usize)],
        open: &[usize],
        fleet: &[FleetVehicle],
    ) -> Decision {
        let learner = self.gat.assign(g, idle, open, fleet);
        let input = self.gat.last_input().clone();
        let vehicles: Vec<FleetVehicle> = self.gat.last_vehicles().to_vec();
        let nodes: Vec<usize> = vehicles.iter().map(|f| f.node).collect();
        let flown: Vec<f64> = vehicles.iter().map(|f| f.flown_m).collect();
        let routes = team::heuristic::plan_from(g, &nodes, &flown, open);
        let labels: Vec<Option<usize>> = input
            .deciders
            .iter()
            .map(|&r| {
                Some(
                    routes[r]
                        .first()
                        .and_then(|t| open.iter().position(|o| o == t))
                        .unwrap_or(open.len()),
                )
            })
            .collect();
        self.samples.push(Sample { input, labels });
        if self.rng.uniform(0.0, 1.0) < self.planner_p {
            idle.iter()
                .map(|&(v, _)| {
                    let r = vehicles.iter().position(|f| f.vehicle == v);
                    (v, r.and_then(|r| routes[r].first().copied()))
                })
                .collect()
        } else {
            learner
        }
    }
}

/// A decision the sampler made: the input, which choices each decider had, what it took.
struct Step {
    input: GraphInput,
    allowed: Vec<bool>,
    chosen: Vec<usize>,
    advantage: f32,
}

/// Samples each decider's choice from the network's softmax (over the choices still open to
/// it) and records the decisions, for the policy gradient.
struct Sampler {
    gat: Gat,
    rng: Rng,
    steps: Vec<Step>,
}

impl Allocator for Sampler {
    fn name(&self) -> &'static str {
        "sampler"
    }
    fn assign(
        &mut self,
        g: &WaypointGraph,
        idle: &[(usize, usize)],
        open: &[usize],
        fleet: &[FleetVehicle],
    ) -> Decision {
        let Some(logits) = self.gat.scores(g, idle, open, fleet) else {
            return idle.iter().map(|&(v, _)| (v, None)).collect();
        };
        let logits = logits.to_vec();
        let flying = self.gat.last_any_flying();
        let input = self.gat.last_input().clone();
        let nd = input.deciders.len();
        let (mut allowed, mut chosen) = (Vec::new(), Vec::new());
        team::gat::sample(
            &logits,
            nd,
            open.len(),
            !flying,
            &mut self.rng,
            &mut allowed,
            &mut chosen,
        );
        let picks: Vec<Option<usize>> = chosen
            .iter()
            .map(|&c| (c < open.len()).then_some(c))
            .collect();
        let out = self.gat.decision(idle, open, &picks);
        self.steps.push(Step {
            input,
            allowed,
            chosen,
            advantage: 0.0,
        });
        out
    }
}

/// `d(A log p(chosen)) / d logits` of one step, over its allowed choices, scaled by `scale`.
fn pg_gradient(step: &Step, logits: &[f32], scale: f32, out: &mut [f32]) {
    let m = step.input.choices();
    for (d, &a) in step.chosen.iter().enumerate() {
        let ok = &step.allowed[d * m..(d + 1) * m];
        let o = &mut out[d * m..(d + 1) * m];
        team::gat::masked_softmax(&logits[d * m..(d + 1) * m], ok, o);
        for (c, g) in o.iter_mut().enumerate() {
            *g = if ok[c] {
                scale * step.advantage * (f32::from(c == a) - *g)
            } else {
                0.0
            };
        }
    }
}

fn selection_cases(n: usize) -> Result<Vec<(Case, f64)>, GatTrainError> {
    const SIZES: [(usize, usize); 8] = [
        (5, 2),
        (8, 3),
        (10, 2),
        (12, 4),
        (16, 3),
        (20, 2),
        (24, 4),
        (30, 3),
    ];
    (0..n)
        .map(|k| {
            let (t, v) = SIZES[k % SIZES.len()];
            let c = case(3_000_000 + k as u64, t, v)?;
            let plan = team::heuristic::plan(&c.g, &c.starts, &c.tasks).makespan_m;
            Ok((c, plan))
        })
        .collect()
}

/// The planner's first moves of a decision with several deciders, given to the deciders in
/// the way the network finds most likely (least summed `-log p`, Hungarian method). Vehicles
/// waiting side by side at the start are interchangeable, and which of them the planner sent
/// where is arbitrary; scoring the network against that arbitrary choice would teach it noise.
fn matched_labels<'a>(
    batch: &[&GraphInput],
    labels: impl Iterator<Item = &'a Vec<Option<usize>>>,
    logits: &[f32],
) -> Vec<Option<usize>> {
    let mut out = Vec::new();
    let mut o = 0;
    for (g, l) in batch.iter().zip(labels) {
        let m = g.choices();
        let d = g.deciders.len();
        if d < 2 {
            out.extend(l.iter().copied());
        } else {
            let cost: Vec<Vec<f64>> = (0..d)
                .map(|k| {
                    let row = &logits[o + k * m..o + (k + 1) * m];
                    let mx = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                    let lz = row.iter().map(|x| (x - mx).exp()).sum::<f32>().ln() + mx;
                    l.iter()
                        .map(|y| y.map_or(0.0, |y| f64::from(lz - row[y])))
                        .collect()
                })
                .collect();
            let pick = team::alloc::hungarian(&cost);
            out.extend(pick.iter().map(|c| c.and_then(|c| l[c])));
        }
        o += d * m;
    }
    out
}

/// `f` over `items` split into `threads` contiguous parts (part index, part), in parallel; the
/// results in part order, so a run does not depend on thread timing.
fn par_chunks<T: Sync, R: Send>(
    items: &[T],
    threads: usize,
    f: impl Fn(usize, &[T]) -> Vec<R> + Sync,
) -> Vec<R> {
    let chunk = items.len().div_ceil(threads.max(1)).max(1);
    std::thread::scope(|s| {
        let f = &f;
        let handles: Vec<_> = items
            .chunks(chunk)
            .enumerate()
            .map(|(k, part)| s.spawn(move || f(k, part)))
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().unwrap_or_default())
            .collect()
    })
}

/// Mean makespan of the network above the planner's, per cent.
fn selection_gap(net: &GatNet, cases: &[(Case, f64)], threads: usize) -> f64 {
    let gaps = par_chunks(cases, threads, |_, part| {
        let mut gat = Gat::from_net(net.clone());
        part.iter()
            .map(|(c, plan)| {
                let m = alloc::run(&c.g, &c.starts, &c.tasks, &mut gat);
                100.0 * (m.makespan_m - plan) / plan.max(1e-9)
            })
            .collect()
    });
    gaps.iter().sum::<f64>() / gaps.len().max(1) as f64
}

fn save(net: &GatNet, dir: &Path, validation: String, seed: u64) -> Result<(), GatTrainError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| GatTrainError::Io { path, source }
    };
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let bytes = policy::net::init::to_safetensors(&net.export()).map_err(GatTrainError::Weights)?;
    let wp = dir.join("gat.safetensors");
    std::fs::write(&wp, bytes).map_err(io(&wp))?;
    let manifest = GatManifest {
        format: policy::gat::GAT_FORMAT.into(),
        version: policy::gat::GAT_VERSION,
        weights: "gat.safetensors".into(),
        architecture: net.arch().clone(),
        feature_version: FEATURE_VERSION,
        provenance: Provenance {
            trained_by: format!(
                "sar train-gat (DAgger imitation of team::heuristic, seed {seed}, {})",
                env!("CARGO_PKG_VERSION")
            ),
            date: crate::trainer::date_now(),
            arenas: vec![format!(
                "team::layout seeds from 2^40 + {seed} * 2^20; selection seeds 3000000.."
            )],
            validation,
        },
    };
    let mp = dir.join("manifest.json");
    let text = serde_json::to_string_pretty(&manifest)
        .map_err(|e| GatTrainError::Weights(e.to_string()))?;
    std::fs::write(&mp, text + "\n").map_err(io(&mp))?;
    Ok(())
}

/// The round with the least selection gap so far.
struct Best {
    round: usize,
    gap: f64,
}

impl Best {
    /// Saves the round's network in `out/last`, and in `out/best` when it is the best so far.
    #[allow(clippy::too_many_arguments)] // one call per kind of round; a struct would only wrap them
    fn record(
        &mut self,
        net: &GatNet,
        round: usize,
        gap: f64,
        kind: &str,
        layouts: usize,
        out: &Path,
        seed: u64,
    ) -> Result<(), GatTrainError> {
        let validation = format!(
            "round {round}{kind}: makespan {gap:+.2} % against team::heuristic on {layouts} selection layouts"
        );
        save(net, &out.join("last"), validation.clone(), seed)?;
        if gap < self.gap {
            self.gap = gap;
            self.round = round;
            save(net, &out.join("best"), validation, seed)?;
        }
        Ok(())
    }
}

/// Trains as `cfg` says into `out`.
///
/// # Errors
/// [`GatTrainError`] for a bad config, a layout that cannot be made, or a file not written.
pub fn train(cfg: &GatTrainConfig, out: &Path, progress: bool) -> Result<GatReport, GatTrainError> {
    let t0 = Instant::now();
    if cfg.rounds == 0 || cfg.layouts == 0 || cfg.batch == 0 || cfg.selection == 0 {
        return Err(GatTrainError::Config(
            "rounds, layouts, batch and selection must be positive".into(),
        ));
    }
    if cfg.tasks.0 < 1
        || cfg.tasks.0 > cfg.tasks.1
        || cfg.vehicles.0 < 1
        || cfg.vehicles.0 > cfg.vehicles.1
        || cfg.vehicles.1 > 8
    {
        return Err(GatTrainError::Config(
            "tasks and vehicles must be ranges lo..=hi with 1 <= lo (at most 8 vehicles)".into(),
        ));
    }
    let threads = cfg.threads.max(1);
    let mut rng = Rng::new(cfg.seed ^ 0x6A7_0A11);
    let mut cases = Vec::with_capacity(cfg.layouts);
    for k in 0..cfg.layouts {
        let t = cfg.tasks.0 + (rng.uniform(0.0, (cfg.tasks.1 - cfg.tasks.0 + 1) as f64)) as usize;
        let v = cfg.vehicles.0
            + (rng.uniform(0.0, (cfg.vehicles.1 - cfg.vehicles.0 + 1) as f64)) as usize;
        let seed = (1u64 << 40) + (cfg.seed << 20) + k as u64;
        cases.push(case(seed, t.min(cfg.tasks.1), v.min(cfg.vehicles.1))?);
    }
    let selection = selection_cases(cfg.selection)?;
    let arch = GatArch {
        head_dim: cfg.head_dim,
        pair_hidden: cfg.pair_hidden,
        pair_features: PAIR_FEATURES,
        ..GatArch::paper(FEATURES)
    };
    let mut net = GatNet::new(arch, cfg.seed).map_err(|e| GatTrainError::Config(e.to_string()))?;
    let mut opt = Adam::new(net.len(), cfg.lr);
    let mut data: Vec<Sample> = Vec::new();
    let mut tape = GatTape::default();
    let mut grads = vec![0.0f32; net.len()];
    let mut dlogits = Vec::new();
    let mut curve = String::from("round,states,loss,selection_gap_percent,wall_s\n");
    let mut best = Best {
        round: 0,
        gap: f64::INFINITY,
    };
    let bar = if progress {
        indicatif::ProgressBar::new(cfg.rounds as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{elapsed_precise} [{bar:30}] round {pos}/{len} (eta {eta}) {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    let (mut losses, mut gaps) = (Vec::new(), Vec::new());
    for round in 0..cfg.rounds {
        // Rollouts: the planner with probability 0.5^round, in parallel over the layouts.
        let planner_p = 0.5f64.powi(round as i32);
        opt.lr = cfg.lr * cfg.lr_decay.powi(round as i32);
        let fresh = par_chunks(&cases, threads, |part, cs| {
            let mut samples = Vec::new();
            let mut teacher = Teacher {
                gat: Gat::from_net(net.clone()),
                planner_p,
                rng: Rng::new(cfg.seed ^ ((round as u64) << 32) ^ part as u64),
                samples: &mut samples,
            };
            for c in cs {
                alloc::run(&c.g, &c.starts, &c.tasks, &mut teacher);
            }
            samples
        });
        data.extend(fresh);
        // Supervised passes over everything labelled so far.
        let mut order: Vec<usize> = (0..data.len()).collect();
        let (mut loss_sum, mut steps) = (0.0f64, 0usize);
        for _ in 0..cfg.epochs {
            rng.shuffle(&mut order);
            for idx in order.chunks(cfg.batch) {
                let batch: Vec<&GraphInput> = idx.iter().map(|&i| &data[i].input).collect();
                net.forward(&batch, Mode::Train, &mut tape)?;
                let choices: Vec<usize> = batch
                    .iter()
                    .flat_map(|g| std::iter::repeat_n(g.choices(), g.deciders.len()))
                    .collect();
                let labels = matched_labels(
                    &batch,
                    idx.iter().map(|&i| &data[i].labels),
                    tape.all_logits(),
                );
                dlogits.clear();
                dlogits.resize(tape.all_logits().len(), 0.0);
                let loss = cross_entropy(tape.all_logits(), &choices, &labels, &mut dlogits);
                grads.fill(0.0);
                net.backward(&batch, Mode::Train, &tape, &dlogits, &mut grads);
                opt.step(&mut net.params, &grads);
                net.update_running(&tape, 0.1);
                loss_sum += f64::from(loss);
                steps += 1;
            }
        }
        let loss = loss_sum / steps.max(1) as f64;
        let gap = selection_gap(&net, &selection, threads);
        let wall = t0.elapsed().as_secs_f64();
        curve.push_str(&format!(
            "{round},{},{loss:.5},{gap:.3},{wall:.1}\n",
            data.len()
        ));
        losses.push((round as f64, loss));
        gaps.push((round as f64, gap));
        best.record(&net, round, gap, "", selection.len(), out, cfg.seed)?;
        bar.set_message(format!(
            "{} states, loss {loss:.3}, selection {gap:+.1} % (best {:+.1} %)",
            data.len(),
            best.gap
        ));
        bar.inc(1);
    }
    // Policy gradient on the makespan itself (REINFORCE with the mean of the layout's samples
    // as the baseline), starting from the imitation's best network.
    if cfg.pg_rounds > 0 {
        if let Ok(b) = team::gat::Gat::load(&out.join("best/manifest.json")) {
            net = b.net().clone();
        }
        bar.set_length((cfg.rounds + cfg.pg_rounds) as u64);
        let mut opt = Adam::new(net.len(), cfg.pg_lr);
        for pg in 0..cfg.pg_rounds {
            let round = cfg.rounds + pg;
            let k = cfg.pg_samples.max(2);
            let steps = par_chunks(&cases, threads, |part, cs| {
                let mut sampler = Sampler {
                    gat: Gat::from_net(net.clone()),
                    rng: Rng::new(cfg.seed ^ ((round as u64) << 32) ^ part as u64 ^ 0x5A),
                    steps: Vec::new(),
                };
                let mut all = Vec::new();
                for c in cs {
                    let mut spans = Vec::with_capacity(k);
                    let mut runs = Vec::with_capacity(k);
                    for _ in 0..k {
                        let m = alloc::run(&c.g, &c.starts, &c.tasks, &mut sampler);
                        spans.push(m.makespan_m);
                        runs.push(std::mem::take(&mut sampler.steps));
                    }
                    let mean = spans.iter().sum::<f64>() / k as f64;
                    for (span, mut run) in spans.into_iter().zip(runs) {
                        let a = ((span - mean) / mean.max(1e-9)) as f32;
                        for st in &mut run {
                            st.advantage = a;
                        }
                        all.extend(run);
                    }
                }
                all
            });
            let mut order: Vec<usize> = (0..steps.len()).collect();
            rng.shuffle(&mut order);
            // Large batches: the advantage is noisy, and Adam moves every weight by about the
            // learning rate per step whatever the gradient's size.
            for idx in order.chunks(cfg.batch * 16) {
                let batch: Vec<&GraphInput> = idx.iter().map(|&i| &steps[i].input).collect();
                net.forward(&batch, Mode::Eval, &mut tape)?;
                dlogits.clear();
                dlogits.resize(tape.all_logits().len(), 0.0);
                let mut o = 0;
                for (k, &i) in idx.iter().enumerate() {
                    let n = tape.logits(k).len();
                    pg_gradient(
                        &steps[i],
                        tape.logits(k),
                        1.0 / idx.len() as f32,
                        &mut dlogits[o..o + n],
                    );
                    o += n;
                }
                grads.fill(0.0);
                net.backward(&batch, Mode::Eval, &tape, &dlogits, &mut grads);
                opt.step(&mut net.params, &grads);
            }
            let gap = selection_gap(&net, &selection, threads);
            let wall = t0.elapsed().as_secs_f64();
            curve.push_str(&format!("{round},{},,{gap:.3},{wall:.1}\n", steps.len()));
            gaps.push((round as f64, gap));
            best.record(
                &net,
                round,
                gap,
                " (policy gradient)",
                selection.len(),
                out,
                cfg.seed,
            )?;
            bar.set_message(format!(
                "policy gradient: {} decisions, selection {gap:+.1} % (best {:+.1} %)",
                steps.len(),
                best.gap
            ));
            bar.inc(1);
        }
    }
    bar.finish();
    let cp = out.join("curve.csv");
    std::fs::write(&cp, &curve).map_err(|source| GatTrainError::Io { path: cp, source })?;
    let fig = plots::time_series(
        "GAT allocator training (DAgger)",
        "round",
        "loss (cross-entropy) / makespan above planner (%)",
        &[
            plots::Series {
                name: "loss",
                colour: [41, 128, 185],
                points: &losses,
            },
            plots::Series {
                name: "selection gap %",
                colour: [192, 57, 43],
                points: &gaps,
            },
        ],
        &[],
    )?;
    fig.write(&out.join("curve"))?;
    Ok(GatReport {
        states: data.len(),
        best_round: best.round,
        best_gap_percent: best.gap,
        wall_s: t0.elapsed().as_secs_f64(),
    })
}
