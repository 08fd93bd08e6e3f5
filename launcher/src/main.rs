//! `sar`: the stack on one machine. With no command it is the main job: it flies the default
//! mission with the onboard process in this process and the bundled SITL as a second one.
//! Training, validation and the SITL on its own live here too; the onboard binary is `flight`.

use anyhow::Context;
use clap::{Parser, Subcommand};
use flight::cli::FlyArgs;
use flight::config::Config;
use flight::onboard::FlightSummary;
use launcher::altitude_eval::AltitudeReport;
use launcher::launch::SitlProcess;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// The flight stack on one machine: the default mission against the bundled SITL, the SITL,
/// training and validation of the policy, post-flight reports.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Option<Cmd>,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Fly the default mission against the bundled SITL (started as a second process).
    Mission {
        #[command(flatten)]
        fly: FlyArgs,
        /// PX4 SITL instance (ports and system id shift with it).
        #[arg(short, long, default_value_t = 0)]
        instance: u8,
        /// Fault injection: the SITL's sensor publishers die at this simulated time, seconds.
        #[arg(long, value_name = "SECONDS")]
        kill_sensors_at: Option<f64>,
        /// Fly an autopilot that is already running (PX4 SIH: `scripts/px4_sih.sh`) instead
        /// of the bundled vehicle. The SITL child then only renders the sensors from the
        /// autopilot's ground truth on this link (`udpin:127.0.0.1:19410` for PX4 instance 0)
        /// and force-disarms it on contact; the flight process flies the autopilot on its
        /// offboard link (UDP 14540 + instance).
        #[arg(long, value_name = "URL")]
        follow: Option<String>,
    },
    /// Run the bundled SITL (stand-in vehicle and sensors) until interrupted.
    Sitl {
        #[command(flatten)]
        args: sitl::cli::SitlArgs,
    },
    /// Train the guidance policy (TD3 by default) against the lockstep SITL (progress bar, CSV,
    /// and the learning curve as PNG and SVG, checkpoints, the best validated policy in
    /// OUT/best).
    Train {
        /// Training configuration (TOML).
        #[arg(long, default_value = "train/config/train.toml")]
        config: PathBuf,
        /// Output directory [default: runs/ALGO_REWARD, e.g. runs/td3_apf].
        #[arg(long)]
        out: Option<PathBuf>,
        /// Override the config's learner: td3, sac, ppo, ddqn, dueling, d3qn or fuzzy.
        #[arg(long, value_parser = ["td3", "sac", "ppo", "ddqn", "dueling", "d3qn", "fuzzy"])]
        algo: Option<String>,
        /// Continue from OUT/checkpoint.*.
        #[arg(long)]
        resume: bool,
        /// Override the config's reward: `apf` or `distance`.
        #[arg(long, value_parser = ["apf", "distance"])]
        reward: Option<String>,
        /// Override the config's seed.
        #[arg(long)]
        seed: Option<u64>,
        /// Override the config's state budget.
        #[arg(long)]
        states: Option<u64>,
    },
    /// Train the graph-attention task allocator (DAgger imitation of the classical planner on
    /// generated layouts; progress bar, curve.csv and its plot, OUT/best and OUT/last).
    TrainGat {
        /// Output directory.
        #[arg(long, default_value = "runs/gat")]
        out: PathBuf,
        /// Seed of the layouts and the initial weights.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// DAgger rounds.
        #[arg(long, default_value_t = 10)]
        rounds: usize,
        /// Training layouts (each flown once a round).
        #[arg(long, default_value_t = 300)]
        layouts: usize,
        /// Passes over the labelled states per round.
        #[arg(long, default_value_t = 3)]
        epochs: usize,
        /// Most vehicles of a training layout (the least is 2).
        #[arg(long, default_value_t = 4)]
        max_vehicles: usize,
        /// Width of each attention head (5 heads).
        #[arg(long, default_value_t = 16)]
        head_dim: usize,
        /// Hidden width of the pair MLP that scores each (vehicle, task) pair.
        #[arg(long, default_value_t = 32)]
        pair_hidden: usize,
        /// Policy-gradient rounds on the makespan after the imitation rounds.
        #[arg(long, default_value_t = 4)]
        pg_rounds: usize,
        /// Sampled runs per layout in a policy-gradient round.
        #[arg(long, default_value_t = 8)]
        pg_samples: usize,
        /// Learning rate of the policy-gradient rounds.
        #[arg(long, default_value_t = 3e-5)]
        pg_lr: f64,
        /// Selection layouts (seeds 3000000..).
        #[arg(long, default_value_t = 24)]
        selection: usize,
    },
    /// Draw training runs' validation scores against states in one figure (OUT.png and
    /// OUT.svg): the learners of `sar train --algo` side by side.
    CompareRuns {
        /// Output path without extension.
        #[arg(long)]
        out: PathBuf,
        /// The figure's title.
        #[arg(long, default_value = "Validation during training")]
        title: String,
        /// Run directories (each with the `validation.csv` that `sar train` writes), as
        /// `NAME=DIR` to name the line (else the directory's name).
        #[arg(required = true)]
        runs: Vec<String>,
    },
    /// Search for arenas, goals and vehicles where the guidance and the safety layer collide
    /// (`train::falsify`, docs/safety.md); each collision is written as a map file.
    Falsify {
        /// Training configuration (episode settings).
        #[arg(long, default_value = "train/config/train.toml")]
        config: PathBuf,
        /// `apf`, `trained` (the bundled actor), or a policy manifest path.
        #[arg(long, default_value = "trained")]
        guidance: String,
        /// Episodes to fly (a quarter random, the rest by the cross-entropy method).
        #[arg(long, default_value_t = 2000, value_parser = clap::value_parser!(u32).range(1..=1_000_000))]
        budget: u32,
        /// Seed of the search.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Fly without the 3D safety filter (then it must find crashes, or it is not
        /// searching).
        #[arg(long)]
        no_filter: bool,
        /// Where the maps of the collisions go.
        #[arg(long, default_value = "runs/falsify")]
        out: PathBuf,
        /// Fly only this map (one the search wrote: its vehicle is in its header) and say
        /// what happened, instead of searching.
        #[arg(long)]
        map: Option<PathBuf>,
        /// Also write the report as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Score a guidance on the validation protocol (runs x the validation arena's goals).
    Validate {
        /// Training configuration (its validation arena, episode settings and run count).
        #[arg(long, default_value = "train/config/train.toml")]
        config: PathBuf,
        /// `apf`, `trained` (the bundled actor), or a policy manifest path.
        #[arg(long, default_value = "apf")]
        guidance: String,
        /// Override the number of runs.
        #[arg(long)]
        runs: Option<u32>,
        /// Another arena (a map whose goals are the route) instead of the validation arena.
        #[arg(long, conflicts_with = "generated")]
        arena: Option<PathBuf>,
        /// Score on N generated arenas (`world::arena`, seeds SEED..SEED+N) instead.
        #[arg(long, value_name = "N", value_parser = clap::value_parser!(u32).range(1..=1000))]
        generated: Option<u32>,
        /// First seed of the generated arenas.
        #[arg(long, default_value_t = 1_000_000, requires = "generated")]
        seed: u64,
        /// Also write each generated arena as a map file into this directory.
        #[arg(long, value_name = "DIR", requires = "generated")]
        save_arenas: Option<PathBuf>,
        /// Generated arenas with overhangs: beams and tables too, under a ceiling
        /// (`world::arena::ArenaConfig::with_overhangs`; eight goals each).
        #[arg(long, requires = "generated")]
        overhangs: bool,
        /// Decide at this rate instead of the config's (the flight loop decides at 50 Hz);
        /// the time allowed per goal stays the same.
        #[arg(long)]
        decision_hz: Option<f64>,
        /// Moving obstacles in every run (team-mate-sized boxes flying about the arena at
        /// 0.2-0.6 m/s, `train::movers`); the protocol's arenas are static (0).
        #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u8).range(0..=8))]
        moving_obstacles: u8,
        /// Fly without the 3D safety filter (the planar rules only): the baseline that shows
        /// what the filter prevents. Never how a vehicle flies.
        #[arg(long)]
        no_filter: bool,
        /// Also write the score as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// One guidance copied to every vehicle of a team (the swarm paper's test), in lockstep:
    /// generated task layouts (`team::layout`, one task per vehicle), the team layer's
    /// dispatcher, each vehicle seeing the others as moving obstacles; a vehicle fails
    /// mid-mission in every second episode. Prints priority-task and all-tasks success.
    TeamCopy {
        /// Training configuration (episode settings).
        #[arg(long, default_value = "train/config/train.toml")]
        config: PathBuf,
        /// `apf`, `trained` (the bundled actor), or a policy manifest path.
        #[arg(long, default_value = "apf")]
        guidance: String,
        /// Episodes (layouts SEED..SEED+N).
        #[arg(long, default_value_t = 50, value_parser = clap::value_parser!(u64).range(1..=10000))]
        episodes: u64,
        /// First layout seed (neither training nor checkpoint selection draws team layouts).
        #[arg(long, default_value_t = 5_000_000)]
        seed: u64,
        /// Vehicles (and tasks) per layout.
        #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u8).range(2..=8))]
        vehicles: u8,
        /// The dispatcher's separation, metres, as `team server` uses it (a way home that would
        /// pass this close to another vehicle's active leg waits; legs to tasks never do); 0
        /// lets every way home go at once too (the swarm paper's test: only the guidance keeps
        /// them apart).
        #[arg(long, default_value_t = 1.0)]
        separation_m: f64,
        /// Also write every episode and the totals as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Also draw plan views (PNG and SVG) into this directory: the first two episodes and
        /// every one with a crash or a missed priority task.
        #[arg(long, value_name = "DIR")]
        plots: Option<PathBuf>,
        /// Also write each episode's layout as a map file into this directory (to fly it with
        /// `sar sitl --vehicles N` and the flight processes: `scripts/team_mission.sh`).
        #[arg(long, value_name = "DIR")]
        save_layouts: Option<PathBuf>,
    },
    /// Compare a flight log's altitude with a SITL truth log (`sitl --truth-log`).
    AltitudeReport {
        /// The MCAP flight log.
        #[arg(long)]
        log: PathBuf,
        /// The truth CSV.
        #[arg(long)]
        truth: PathBuf,
        /// Also write the plot here, as PNG and SVG (PLOT's extension, if any, is replaced:
        /// `--plot a.svg` writes `a.png` and `a.svg`).
        #[arg(long)]
        plot: Option<PathBuf>,
        /// Also write the figures as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
}

/// The paths of a plot's two files, PNG and SVG.
type PlotPaths = (PathBuf, PathBuf);

/// Evaluates the altitude of a flight against the truth; the plot (PNG and SVG) goes beside
/// the log.
fn evaluate_altitude(log: &Path, truth: &Path) -> Option<(AltitudeReport, Option<PlotPaths>)> {
    match launcher::altitude_eval::evaluate(log, truth) {
        Ok(r) => {
            let plot = r
                .plot()
                .and_then(|f| f.write(&log.with_extension("altitude")));
            let plot = plot
                .map_err(|e| eprintln!("sar: no altitude plot: {e}"))
                .ok();
            Some((r, plot))
        }
        Err(e) => {
            eprintln!("sar: no altitude evaluation: {e}");
            None
        }
    }
}

/// Draws the plan view of a flight (the map, the goals, the estimated track) beside its log,
/// PNG and SVG.
fn plan_view(world: &world::World, summary: &FlightSummary) -> Option<PlotPaths> {
    let title = format!("{} flight, {}", world.name, summary.guidance);
    plots::plan_view(world, &summary.loop_stats.track_ned_m, &title)
        .and_then(|f| f.write(&summary.log_path.with_extension("")))
        .map_err(|e| eprintln!("sar: no plan view: {e}"))
        .ok()
}

fn run(cli: Cli) -> anyhow::Result<bool> {
    let cmd = cli.command.unwrap_or(Cmd::Mission {
        fly: FlyArgs::default(),
        instance: 0,
        kill_sensors_at: None,
        follow: None,
    });
    match cmd {
        Cmd::Mission {
            fly: args,
            instance,
            kill_sensors_at,
            follow,
        } => {
            let (mut config, world) = flight::cli::load(&args)?;
            flight::onboard::guidance_of(&config)?;
            config.system_id = instance.saturating_add(1);
            config.mavlink_url = format!("udpin:127.0.0.1:{}", 14540 + u16::from(instance));
            let mut sitl_args = vec!["--instance".to_string(), instance.to_string()];
            if let Some(m) = &config.mission.map {
                sitl_args.push("--map".into());
                sitl_args.push(m.display().to_string());
            }
            if let Some(t) = kill_sensors_at {
                sitl_args.push("--kill-sensors-at".into());
                sitl_args.push(t.to_string());
            }
            if let Some(url) = &follow {
                sitl_args.push("--follow".into());
                sitl_args.push(url.clone());
            }
            // The SITL's ground truth, for the altitude evaluation; renamed after the log.
            std::fs::create_dir_all(&config.log_dir)
                .with_context(|| format!("log directory {}", config.log_dir.display()))?;
            let truth_tmp = config
                .log_dir
                .join(format!("truth-{}.csv", std::process::id()));
            sitl_args.push("--truth-log".into());
            sitl_args.push(truth_tmp.display().to_string());
            let sitl = SitlProcess::spawn(&sitl_args).context("starting the SITL process")?;
            eprintln!("sar: SITL started as process {}", sitl.id());
            let summary = flight::cli::fly(config, world.clone(), args.team_server);
            // Stopping the SITL closes its truth log.
            drop(sitl);
            let mut summary = summary?;
            // The flight process draws nothing; the plan view is drawn here, on the desk.
            let plan = plan_view(&world, &summary);
            summary.plot_path = plan.as_ref().map(|(_, svg)| svg.clone());
            let truth = summary.log_path.with_extension("truth.csv");
            let altitude = match std::fs::rename(&truth_tmp, &truth) {
                Ok(()) => {
                    // An autopilot other than ours does not say "Crash" on MAVLink: the
                    // SITL's contact count is the truth.
                    if let Some(last) = sitl::truth_log::read(&truth)
                        .ok()
                        .and_then(|r| r.last().copied())
                    {
                        summary.collisions = summary.collisions.max(u64::from(last.crashes));
                    }
                    evaluate_altitude(&summary.log_path, &truth)
                }
                Err(e) => {
                    eprintln!("sar: no truth log from the SITL: {e}");
                    None
                }
            };
            let mut text = String::new();
            let mut json = serde_json::Map::new();
            if let Some((png, _)) = &plan {
                text.push_str(&format!("plot (PNG):     {}\n", png.display()));
            }
            json.insert(
                "plot_png_path".into(),
                plan.as_ref().map(|(p, _)| p.display().to_string()).into(),
            );
            if let Some((a, plot)) = &altitude {
                text.push_str(&a.render());
                if let Some((png, svg)) = plot {
                    text.push_str(&format!(
                        "altitude plot:  {} and {}\n",
                        png.display(),
                        svg.display()
                    ));
                }
                json.insert("altitude".into(), a.to_json());
                json.insert(
                    "altitude_plot_path".into(),
                    plot.as_ref().map(|(_, p)| p.display().to_string()).into(),
                );
                json.insert(
                    "altitude_plot_png_path".into(),
                    plot.as_ref().map(|(p, _)| p.display().to_string()).into(),
                );
            }
            flight::cli::report(&summary, &text, json, args.summary_json.as_deref())
        }
        Cmd::AltitudeReport {
            log,
            truth,
            plot,
            json,
        } => {
            let r = launcher::altitude_eval::evaluate(&log, &truth)?;
            print!("{}", r.render());
            if let Some(p) = plot {
                let (png, svg) = r.plot()?.write(&p.with_extension(""))?;
                println!("plot: {} and {}", png.display(), svg.display());
            }
            if let Some(p) = json {
                std::fs::write(&p, r.to_json().to_string())
                    .with_context(|| format!("writing {}", p.display()))?;
            }
            Ok(true)
        }
        Cmd::Train {
            config,
            out,
            algo,
            resume,
            reward,
            seed,
            states,
        } => {
            let mut tc = train::trainer::TrainConfig::from_file(&config)?;
            if let Some(r) = reward {
                tc.run.reward = r;
            }
            if let Some(s) = seed {
                tc.run.seed = s;
            }
            if let Some(s) = states {
                tc.run.states = s;
            }
            if let Some(a) = algo {
                tc.run.algo = a;
            }
            tc.check()?;
            let out = out.unwrap_or_else(|| {
                PathBuf::from(format!("runs/{}_{}", tc.run.algo, tc.run.reward))
            });
            let flight_config = Config::bundled()?;
            let opts = train::trainer::RunOptions {
                out: out.clone(),
                resume,
                progress: true,
                max_states: None,
                threads: 2,
            };
            let r = train::trainer::train(&tc, &flight_config, &opts)?;
            println!(
                "trained {} states ({} episodes, {} updates) in {:.0} s; last losses critic {:.4} actor {:.4}",
                r.states, r.episodes, r.updates, r.wall_s, r.last_losses.0, r.last_losses.1
            );
            if r.failed_starts > 0 {
                println!(
                    "{} drawn vehicles crashed or were refused before their route and were drawn again",
                    r.failed_starts
                );
            }
            for (s, v) in &r.validations {
                println!("validation at {s:>7} states: {v}");
            }
            match r.best {
                Some((s, v)) => println!(
                    "best: {v} at {s} states -> {}",
                    out.join("best/manifest.json").display()
                ),
                None => println!("no validation ran"),
            }
            println!(
                "learning curve: {} and {}",
                out.join("learning_curve.png").display(),
                out.join("learning_curve.svg").display()
            );
            Ok(true)
        }
        Cmd::TrainGat {
            out,
            seed,
            rounds,
            layouts,
            epochs,
            max_vehicles,
            head_dim,
            pair_hidden,
            pg_rounds,
            pg_samples,
            pg_lr,
            selection,
        } => {
            let cfg = train::gat::GatTrainConfig {
                seed,
                rounds,
                layouts,
                epochs,
                vehicles: (2, max_vehicles),
                head_dim,
                pair_hidden,
                pg_rounds,
                pg_samples,
                pg_lr,
                selection,
                ..Default::default()
            };
            let r = train::gat::train(&cfg, &out, true)?;
            println!(
                "trained on {} labelled decisions in {:.0} s; best round {} ({:+.2} % makespan against the planner on the selection layouts) in {}",
                r.states,
                r.wall_s,
                r.best_round,
                r.best_gap_percent,
                out.join("best").display()
            );
            Ok(true)
        }
        Cmd::CompareRuns { out, title, runs } => {
            let mut lines = Vec::new();
            for r in &runs {
                let (name, dir) = match r.split_once('=') {
                    Some((n, d)) => (n.to_string(), PathBuf::from(d)),
                    None => {
                        let d = PathBuf::from(r);
                        let n = d
                            .file_name()
                            .map_or_else(|| r.clone(), |f| f.to_string_lossy().into_owned());
                        (n, d)
                    }
                };
                let path = dir.join("validation.csv");
                let text = std::fs::read_to_string(&path)
                    .with_context(|| format!("reading {}", path.display()))?;
                lines.push((name, validation_points(&text)));
            }
            let series: Vec<plots::Series> = lines
                .iter()
                .enumerate()
                .map(|(i, (name, points))| plots::Series {
                    name,
                    colour: PALETTE[i % PALETTE.len()],
                    points,
                })
                .collect();
            let fig = plots::time_series(
                &title,
                "training states (simulator steps)",
                "goals reached / attempts",
                &series,
                &[],
            )?;
            let (png, svg) = fig.write(&out)?;
            println!("{} and {}", png.display(), svg.display());
            Ok(true)
        }
        Cmd::Falsify {
            config,
            guidance,
            no_filter,
            map: Some(map),
            ..
        } => falsify_one(&config, &guidance, !no_filter, &map),
        Cmd::Falsify {
            config,
            guidance,
            budget,
            seed,
            no_filter,
            out,
            json,
            map: None,
        } => falsify(
            &config,
            &guidance,
            (budget, seed, !no_filter),
            &out,
            json.as_deref(),
        ),
        Cmd::Validate {
            config,
            guidance,
            runs,
            arena,
            generated,
            seed,
            save_arenas,
            overhangs,
            decision_hz,
            moving_obstacles,
            no_filter,
            json,
        } => {
            let arena_config = if overhangs {
                world::arena::ArenaConfig::with_overhangs()
            } else {
                world::arena::ArenaConfig::default()
            };
            let tc = train::trainer::TrainConfig::from_file(&config)?;
            let arenas = match generated {
                Some(n) => {
                    let arenas: Vec<world::World> = (0..u64::from(n))
                        .map(|k| world::arena::generate(seed.wrapping_add(k), &arena_config))
                        .collect();
                    if let Some(dir) = &save_arenas {
                        std::fs::create_dir_all(dir)
                            .with_context(|| format!("creating {}", dir.display()))?;
                        for w in &arenas {
                            let p = dir.join(format!("{}.toml", w.name));
                            std::fs::write(&p, w.to_toml())
                                .with_context(|| format!("writing {}", p.display()))?;
                        }
                    }
                    arenas
                }
                None => vec![train::trainer::load_map(
                    arena.as_deref().unwrap_or(&tc.run.validation_arena),
                )?],
            };
            validate(
                &tc,
                &guidance,
                (runs, decision_hz, !no_filter),
                usize::from(moving_obstacles),
                &arenas,
                json.as_deref(),
            )
        }
        Cmd::TeamCopy {
            config,
            guidance,
            episodes,
            seed,
            vehicles,
            separation_m,
            json,
            plots,
            save_layouts,
        } => team_copy(
            &config,
            &guidance,
            (episodes, seed, vehicles, separation_m),
            json.as_deref(),
            (plots.as_deref(), save_layouts.as_deref()),
        ),
        Cmd::Sitl { args } => sitl::cli::run(args).map(|()| true),
    }
}

/// `sar falsify --map FILE`: flies one map and says what happened; fails on a collision.
fn falsify_one(config: &Path, guidance: &str, filter: bool, map: &Path) -> anyhow::Result<bool> {
    let (env, params) = falsify_env(config, filter)?;
    let text =
        std::fs::read_to_string(map).with_context(|| format!("reading {}", map.display()))?;
    let flown = match learned_guidance(guidance)? {
        None => {
            train::falsify::fly_map_file(&text, env, 1, &mut policy::apf::ApfGuidance { params })
        }
        Some(mut g) => train::falsify::fly_map_file(&text, env, 1, &mut g),
    }
    .with_context(|| format!("flying {}", map.display()))?;
    println!(
        "{}: {} of 4 goals, smallest clearance {:.3} m, {}",
        map.display(),
        flown.goals,
        flown.min_clearance_m,
        match &flown.crash {
            Some((what, at)) => format!("collided with {what} at {at:.2?}"),
            None => "no collision".into(),
        }
    );
    Ok(!flown.collided)
}

/// The environment `sar falsify` flies in, and the APF parameters.
fn falsify_env(
    config: &Path,
    filter: bool,
) -> anyhow::Result<(train::env::EnvConfig, policy::apf::ApfParams)> {
    let tc = train::trainer::TrainConfig::from_file(config)?;
    let mut flight_config = Config::bundled()?;
    flight_config.safety.filter.enabled = filter;
    let env = train::env::EnvConfig {
        reward: train::reward::RewardKind::Distance { per_metre: 0.0 },
        moving_obstacles: 0,
        ..tc.env_config(&flight_config)
    };
    Ok((env, train::trainer::apf_params(&flight_config)))
}

/// `sar falsify`: the search, its report, the maps of the collisions it found.
fn falsify(
    config: &Path,
    guidance: &str,
    (budget, seed, filter): (u32, u64, bool),
    out: &Path,
    json: Option<&Path>,
) -> anyhow::Result<bool> {
    let (env, params) = falsify_env(config, filter)?;
    let policy = learned_guidance(guidance)?;
    let report = match &policy {
        None => train::falsify::search(
            env,
            budget,
            seed,
            2,
            || policy::apf::ApfGuidance { params },
            true,
        )?,
        Some(g) => train::falsify::search(env, budget, seed, 2, || g.clone(), true)?,
    };
    let filter_word = if filter { "on" } else { "off" };
    println!(
        "falsify {guidance}, filter {filter_word}: {} episodes ({} not flyable), {} collisions, smallest clearance {:.3} m",
        report.episodes,
        report.skipped,
        report.found.len(),
        report.min_clearance_m
    );
    for (f, n, c, m) in &report.by_feature {
        println!(
            "  {:<17} {n:>5} episodes, {c:>4} collisions, smallest clearance {m:.3} m",
            f.name()
        );
    }
    if !report.found.is_empty() {
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        for f in &report.found {
            let p = out.join(format!("{}.toml", f.world.name));
            let text = format!(
                "# guidance {guidance}, filter {filter_word}\n{}",
                f.map_file()
            );
            std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))?;
        }
        println!("maps of the collisions: {}", out.display());
    }
    if let Some(path) = json {
        let v = serde_json::json!({
            "guidance": guidance,
            "filter": filter,
            "episodes": report.episodes,
            "collisions": report.found.len(),
            "min_clearance_m": report.min_clearance_m,
            "by_feature": report.by_feature.iter().map(|(f, n, c, m)| serde_json::json!({
                "feature": f.name(), "episodes": n, "collisions": c, "min_clearance_m": m,
            })).collect::<Vec<_>>(),
            "found": report.found.iter().map(|f| f.world.name.clone()).collect::<Vec<_>>(),
        });
        std::fs::write(path, serde_json::to_string_pretty(&v)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(true)
}

/// The learned guidance `guidance` names (`trained` or a manifest path); `None` for `apf`.
fn learned_guidance(guidance: &str) -> anyhow::Result<Option<policy::net::PolicyGuidance>> {
    if guidance == "apf" {
        return Ok(None);
    }
    let loaded = if guidance == "trained" {
        policy::net::bundled().context("the bundled trained policy")?
    } else {
        policy::net::load(Path::new(guidance))
            .with_context(|| format!("policy manifest {guidance}"))?
    };
    Ok(Some(
        policy::net::PolicyGuidance::new(loaded)
            .with_context(|| format!("policy manifest {guidance}"))?,
    ))
}

/// `sar team-copy`: flies the episodes, prints the totals, writes the JSON.
fn team_copy(
    config: &Path,
    guidance: &str,
    (episodes, seed, vehicles, separation_m): (u64, u64, u8, f64),
    json: Option<&Path>,
    (plots, save_layouts): (Option<&Path>, Option<&Path>),
) -> anyhow::Result<bool> {
    let tc = train::trainer::TrainConfig::from_file(config)?;
    let flight_config = Config::bundled()?;
    let env = train::env::EnvConfig {
        reward: train::reward::RewardKind::Distance { per_metre: 0.0 },
        ..tc.env_config(&flight_config)
    };
    anyhow::ensure!(
        separation_m.is_finite() && (0.0..=10.0).contains(&separation_m),
        "--separation-m must be in [0, 10]"
    );
    let cfg = train::team_copy::TeamCopyConfig {
        vehicles: usize::from(vehicles),
        separation_m,
        ..Default::default()
    };
    if let Some(dir) = save_layouts {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        for k in 0..episodes {
            let w = train::team_copy::layout(seed + k, usize::from(vehicles))?;
            let p = dir.join(format!("layout_{}.toml", seed + k));
            std::fs::write(&p, w.to_toml()).with_context(|| format!("writing {}", p.display()))?;
        }
    }
    let policy = learned_guidance(guidance)?;
    let params = train::trainer::apf_params(&flight_config);
    let all = match &policy {
        None => train::team_copy::evaluate(
            seed,
            episodes,
            env,
            cfg,
            2,
            || policy::apf::ApfGuidance { params },
            true,
        )?,
        Some(g) => train::team_copy::evaluate(seed, episodes, env, cfg, 2, || g.clone(), true)?,
    };
    let score = train::team_copy::TeamScore::of(&all);
    println!(
        "{guidance}, {vehicles} vehicles, layouts {seed}..{}: {score}",
        seed + episodes
    );
    for e in all
        .iter()
        .filter(|e| !e.priority_reached || e.collisions > 0)
    {
        println!(
            "  layout {}: {}/{} tasks, priority {}, crashes (vehicle, s, nearest team-mate m) {:?}, failure {:?}",
            e.seed, e.tasks_reached, vehicles, e.priority_reached, e.crashes, e.failed
        );
    }
    if let Some(dir) = plots {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        for e in all
            .iter()
            .filter(|e| e.seed < seed + 2 || e.collisions > 0 || !e.priority_reached)
        {
            let world = train::team_copy::layout(e.seed, usize::from(vehicles))?;
            let names: Vec<String> = (0..e.tracks.len())
                .map(|v| format!("vehicle {v}"))
                .collect();
            let tracks: Vec<(&str, &[[f32; 3]])> = names
                .iter()
                .zip(&e.tracks)
                .map(|(n, t)| (n.as_str(), t.as_slice()))
                .collect();
            let title = format!(
                "{guidance}, layout {}: {}/{vehicles} tasks, {} crashed{}",
                e.seed,
                e.tasks_reached,
                e.collisions,
                e.failed
                    .map(|(v, t)| format!(", vehicle {v} failed at {t:.1} s"))
                    .unwrap_or_default()
            );
            let fig = plots::plan_view_tracks(&world, &tracks, &title)?;
            let (png, _) = fig.write(&dir.join(format!("team_{}", e.seed)))?;
            println!("  {}", png.display());
        }
    }
    if let Some(p) = json {
        let eps: Vec<serde_json::Value> = all
            .iter()
            .map(|e| {
                serde_json::json!({
                    "seed": e.seed, "failed": e.failed.map(|(v, t)| serde_json::json!({"vehicle": v, "at_s": t})),
                    "priority_reached": e.priority_reached, "all_reached": e.all_reached,
                    "tasks_reached": e.tasks_reached, "collisions": e.collisions,
                    "retasked": e.retasked, "time_s": e.time_s,
                    "crashes": e.crashes.iter().map(|c| serde_json::json!({"vehicle": c.0, "at_s": c.1, "nearest_mate_m": c.2})).collect::<Vec<_>>(),
                    "tracks_ned_m": e.tracks,
                })
            })
            .collect();
        let v = serde_json::json!({
            "guidance": guidance, "vehicles": vehicles, "first_seed": seed, "separation_m": separation_m,
            "episodes": score.episodes, "with_failure": score.with_failure,
            "priority_reached": score.priority_reached, "all_reached": score.all_reached,
            "priority_reached_with_failure": score.priority_reached_with_failure,
            "all_reached_with_failure": score.all_reached_with_failure,
            "collisions": score.collisions, "mean_all_time_s": score.mean_all_time_s,
            "per_episode": eps,
        });
        std::fs::write(p, v.to_string()).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(true)
}

/// Scores `guidance` on the protocol over `arenas`; prints each arena's score, the failures
/// by goal, and for generated arenas the failures by feature; writes the JSON.
fn validate(
    tc: &train::trainer::TrainConfig,
    guidance: &str,
    (runs, decision_hz, filter): (Option<u32>, Option<f64>, bool),
    moving_obstacles: usize,
    arenas: &[world::World],
    json: Option<&Path>,
) -> anyhow::Result<bool> {
    let mut flight_config = Config::bundled()?;
    flight_config.safety.filter.enabled = filter;
    let mut env = train::env::EnvConfig {
        reward: train::reward::RewardKind::Distance { per_metre: 0.0 },
        // The command line's, not the training config's: scores compare on the same arenas,
        // among the same movers (ones that never stop).
        moving_obstacles,
        mover_pause_s: 0.0,
        ..tc.env_config(&flight_config)
    };
    if let Some(hz) = decision_hz {
        anyhow::ensure!(
            hz.is_finite() && (1.0..=100.0).contains(&hz),
            "--decision-hz must be in [1, 100]"
        );
        env.max_steps = (f64::from(env.max_steps) * hz / env.decision_hz).round() as u32;
        env.decision_hz = hz;
    }
    let runs = runs.unwrap_or(tc.run.validation_runs);
    let policy = learned_guidance(guidance)?;
    let params = train::trainer::apf_params(&flight_config);
    let mut per_arena = Vec::with_capacity(arenas.len());
    let mut total = train::validate::Score::default();
    let mut by_feature: std::collections::BTreeMap<String, u32> = Default::default();
    let mut clearance_by_feature: std::collections::BTreeMap<String, f32> = Default::default();
    for w in arenas {
        let score = match &policy {
            None => {
                train::validate::protocol(w, env, runs, 2, || policy::apf::ApfGuidance { params })?
            }
            Some(g) => train::validate::protocol(w, env, runs, 2, || g.clone())?,
        };
        println!("{guidance} on {} ({runs} runs): {score}", w.name);
        let mut by_goal: std::collections::BTreeMap<(String, String), Vec<u64>> =
            Default::default();
        for (run, goal, outcome) in &score.failures {
            by_goal
                .entry((goal.clone(), format!("{outcome:?}")))
                .or_default()
                .push(*run);
            if let Some(f) = world::arena::Feature::of_goal(goal) {
                *by_feature.entry(f.name().to_string()).or_default() += 1;
            }
        }
        for ((goal, outcome), seeds) in by_goal {
            println!("  {outcome:<9} at {goal:<20} runs {seeds:?}");
        }
        for (goal, c) in &score.clearance_by_goal_m {
            if let Some(f) = world::arena::Feature::of_goal(goal) {
                let e = clearance_by_feature
                    .entry(f.name().to_string())
                    .or_insert(f32::INFINITY);
                *e = e.min(*c);
            }
        }
        let finite = |v: f32| v.is_finite().then_some(v);
        per_arena.push(serde_json::json!({
            "arena": w.name, "attempts": score.attempts, "goals": score.goals,
            "collisions": score.collisions, "timeouts": score.timeouts,
            "mean_goal_time_s": score.mean_goal_time_s,
            "min_clearance_m": finite(score.min_clearance_m),
            "clearance_by_goal_m": score.clearance_by_goal_m.iter()
                .map(|(g, c)| (g.clone(), serde_json::json!(finite(*c))))
                .collect::<serde_json::Map<_, _>>(),
        }));
        total.merge(&score);
    }
    if arenas.len() > 1 {
        println!(
            "{guidance} on {} arenas ({runs} runs each): {total}",
            arenas.len()
        );
        if !by_feature.is_empty() {
            println!("  failures by feature: {by_feature:?}");
        }
        if !clearance_by_feature.is_empty() {
            let c: Vec<String> = clearance_by_feature
                .iter()
                .map(|(f, c)| format!("{f} {c:.2} m"))
                .collect();
            println!("  min clearance by feature: {}", c.join(", "));
        }
    }
    if let Some(p) = json {
        let names: Vec<&str> = arenas.iter().map(|w| w.name.as_str()).collect();
        let v = serde_json::json!({
            "guidance": guidance, "arena": names.join(","), "runs": runs,
            "attempts": total.attempts, "goals": total.goals,
            "collisions": total.collisions, "timeouts": total.timeouts,
            "mean_goal_time_s": total.mean_goal_time_s,
            "min_clearance_m": total.min_clearance_m.is_finite().then_some(total.min_clearance_m),
            "arenas": per_arena, "failures_by_feature": by_feature,
            "min_clearance_by_feature_m": clearance_by_feature,
        });
        std::fs::write(p, v.to_string()).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(true)
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::from(2),
        Err(e) => {
            eprintln!("sar: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Line colours of `sar compare-runs`, told apart in print and on screen.
const PALETTE: [[u8; 3]; 8] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [23, 190, 207],
];

/// (states, goals / attempts) of each row of a `validation.csv`; rows that do not parse are
/// skipped.
fn validation_points(csv: &str) -> Vec<(f64, f64)> {
    csv.lines()
        .skip(1)
        .filter_map(|l| {
            let mut c = l.split(',').map(|x| x.trim().parse::<f64>());
            let states = c.next()?.ok()?;
            let goals = c.next()?.ok()?;
            let attempts = c.next()?.ok()?;
            (attempts > 0.0).then(|| (states, goals / attempts))
        })
        .collect()
}

#[cfg(test)]
mod compare_tests {
    use super::validation_points;

    #[test]
    fn validation_rows_become_fractions_and_bad_rows_are_skipped() {
        let csv = "states,goals,attempts,collisions,timeouts,mean_goal_time_s\n10000,72,144,0,72,9.0\nbad,row\n20000,0,0,0,0,0\n30000,144,144,0,0,8\n";
        assert_eq!(validation_points(csv), vec![(10000.0, 0.5), (30000.0, 1.0)]);
    }
}
