//! `flight`: the onboard flight process, the bundled SITL, and log tools in one binary.

use anyhow::Context;
use clap::{Parser, Subcommand};
use flight::altitude_eval::AltitudeReport;
use flight::config::Config;
use flight::launch::SitlProcess;
use flight::onboard::FlightSummary;
use sitl::world::World;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// Onboard flight stack for PX4: iceoryx2 sensors in, guidance under safety layers, MAVLink out.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Option<Cmd>,
}

#[derive(Debug, Clone, clap::Args)]
struct FlyArgs {
    /// Configuration file (TOML); the bundled one when omitted.
    #[arg(short, long)]
    config: Option<PathBuf>,
    /// Map with the mission's goals; overrides the config's `mission.map`.
    #[arg(short, long)]
    map: Option<PathBuf>,
    /// Directory of the MCAP log; overrides the config's `log.dir`.
    #[arg(long)]
    log_dir: Option<PathBuf>,
    /// Also write the flight summary as JSON to this file.
    #[arg(long)]
    summary_json: Option<PathBuf>,
    /// Vehicle system id (PX4 instance + 1); overrides the config (and its default URL).
    #[arg(long)]
    system_id: Option<u8>,
    /// Guidance: `apf`, `trained` (the bundled trained actor), or `policy` (with --policy, or
    /// the config's `guidance.manifest`).
    #[arg(long, value_parser = ["trained", "apf", "policy"])]
    guidance: Option<String>,
    /// Fly a learned policy from this manifest (implies --guidance policy).
    #[arg(long, value_name = "MANIFEST")]
    policy: Option<PathBuf>,
    /// Team mission: take legs from the allocation server at this address (`team server`)
    /// instead of flying the map's goals.
    #[arg(long, value_name = "ADDR")]
    team_server: Option<std::net::SocketAddr>,
    /// Set the autopilot's estimator origin at connect (`LAT,LON,ALT`, degrees and metres);
    /// overrides the config's `vision.global_origin`. EKF2 on vision alone needs one
    /// (PX4 SIH's home: 47.397742,8.545594,489.4).
    #[arg(long, value_name = "LAT,LON,ALT", value_parser = parse_origin)]
    global_origin: Option<[f64; 3]>,
    /// Who flies the take-off: `autopilot` (AUTO.TAKEOFF) or `offboard` (the loop climbs
    /// holding the start point); overrides the config's `mission.takeoff`.
    #[arg(long, value_parser = ["autopilot", "offboard"])]
    takeoff: Option<String>,
}

fn parse_origin(s: &str) -> Result<[f64; 3], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>().map_err(|e| format!("`{x}`: {e}")))
        .collect::<Result<_, _>>()?;
    match v.as_slice() {
        &[lat, lon, alt]
            if lat.abs() < 89.0 && lon.abs() <= 180.0 && alt.is_finite() && alt.abs() < 1e4 =>
        {
            Ok([lat, lon, alt])
        }
        _ => Err("expected LAT,LON,ALT in range (degrees, degrees, metres)".into()),
    }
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
    /// Run only the onboard process, against a vehicle already running.
    Run {
        #[command(flatten)]
        fly: FlyArgs,
    },
    /// Run the bundled SITL (stand-in vehicle and sensors) until interrupted.
    Sitl {
        #[command(flatten)]
        args: sitl::cli::SitlArgs,
    },
    /// Summarise an MCAP flight log: channels, counts, duration, outcome.
    LogSummary {
        /// The log file.
        file: PathBuf,
    },
    /// Train the guidance policy with TD3 against the lockstep SITL (progress bar, CSV and PNG
    /// learning curve, checkpoints, the best validated actor in OUT/best).
    Train {
        /// Training configuration (TOML).
        #[arg(long, default_value = "flight/config/train.toml")]
        config: PathBuf,
        /// Output directory.
        #[arg(long, default_value = "runs/td3_apf")]
        out: PathBuf,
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
    /// Score a guidance on the validation protocol (runs x the validation arena's goals).
    Validate {
        /// Training configuration (its validation arena, episode settings and run count).
        #[arg(long, default_value = "flight/config/train.toml")]
        config: PathBuf,
        /// `apf`, `trained` (the bundled actor), or a policy manifest path.
        #[arg(long, default_value = "apf")]
        guidance: String,
        /// Override the number of runs.
        #[arg(long)]
        runs: Option<u32>,
        /// Another arena (a map whose goals are the route) instead of the validation arena.
        #[arg(long)]
        arena: Option<PathBuf>,
        /// Decide at this rate instead of the config's (the flight loop decides at 50 Hz);
        /// the time allowed per goal stays the same.
        #[arg(long)]
        decision_hz: Option<f64>,
        /// Also write the score as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Compare a flight log's altitude with a SITL truth log (`sitl --truth-log`).
    AltitudeReport {
        /// The MCAP flight log.
        #[arg(long)]
        log: PathBuf,
        /// The truth CSV.
        #[arg(long)]
        truth: PathBuf,
        /// Also write the plot (SVG) here.
        #[arg(long)]
        plot: Option<PathBuf>,
        /// Also write the figures as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
}

fn load(fly: &FlyArgs) -> anyhow::Result<(Config, World)> {
    let mut config = match &fly.config {
        Some(p) => Config::from_file(p)?,
        None => Config::bundled()?,
    };
    if let Some(m) = &fly.map {
        config.mission.map = Some(m.clone());
    }
    if let Some(d) = &fly.log_dir {
        config.log_dir = d.clone();
    }
    match (fly.guidance.as_deref(), &fly.policy) {
        (Some("apf"), Some(_)) => anyhow::bail!("--policy conflicts with --guidance apf"),
        (Some("trained"), Some(_)) => anyhow::bail!("--policy conflicts with --guidance trained"),
        (Some("apf"), None) => {
            config.guidance = flight::config::GuidanceKind::Apf {
                repulse_within_m: config.apf_repulse_within_m,
            }
        }
        (Some("trained"), None) => config.guidance = flight::config::GuidanceKind::Trained,
        (_, Some(p)) => {
            config.guidance = flight::config::GuidanceKind::Policy {
                manifest: p.clone(),
            }
        }
        (Some(_), None) => anyhow::ensure!(
            matches!(config.guidance, flight::config::GuidanceKind::Policy { .. }),
            "--guidance policy needs --policy MANIFEST (or guidance.manifest in the config)"
        ),
        (None, None) => {}
    }
    match fly.takeoff.as_deref() {
        Some("offboard") => config.mission.takeoff = flight::config::TakeoffKind::Offboard,
        Some(_) => config.mission.takeoff = flight::config::TakeoffKind::Autopilot,
        None => {}
    }
    if let Some(o) = fly.global_origin {
        config.vision.global_origin = Some(o);
    }
    if let Some(id) = fly.system_id {
        anyhow::ensure!(id > 0, "--system-id: 0 is the broadcast id");
        config.system_id = id;
        config.mavlink_url = format!("udpin:127.0.0.1:{}", 14540 + u16::from(id - 1));
    }
    let world = match &config.mission.map {
        Some(p) => World::from_file(p)?,
        None => World::default_arena(),
    };
    Ok((config, world))
}

fn fly(
    config: Config,
    world: World,
    team_server: Option<std::net::SocketAddr>,
) -> anyhow::Result<FlightSummary> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("async runtime")?;
    rt.block_on(flight::onboard::fly(config, world, 0, team_server))
}

/// Prints the summary (and the altitude figures, when there is a truth to compare with) and
/// writes the JSON; true when the mission succeeded.
fn report(
    summary: &FlightSummary,
    altitude: Option<(AltitudeReport, Option<PathBuf>)>,
    summary_json: Option<&PathBuf>,
) -> anyhow::Result<bool> {
    print!("{}", summary.render());
    let mut json = summary.to_json();
    if let Some((a, plot)) = &altitude {
        print!("{}", a.render());
        if let Some(p) = plot {
            println!("altitude plot:  {}", p.display());
        }
        json["altitude"] = a.to_json();
        json["altitude_plot_path"] = plot.as_ref().map(|p| p.display().to_string()).into();
    }
    println!();
    if let Some(p) = summary_json {
        std::fs::write(p, json.to_string()).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(summary.success())
}

/// Evaluates the altitude of a flight against the truth; the plot goes beside the log.
fn evaluate_altitude(log: &Path, truth: &Path) -> Option<(AltitudeReport, Option<PathBuf>)> {
    match flight::altitude_eval::evaluate(log, truth) {
        Ok(r) => {
            let plot = log.with_extension("altitude.svg");
            let svg = r.svg();
            let plot = std::fs::write(&plot, svg).ok().map(|()| plot);
            Some((r, plot))
        }
        Err(e) => {
            eprintln!("flight: no altitude evaluation: {e}");
            None
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<bool> {
    let cmd = cli.command.unwrap_or(Cmd::Mission {
        fly: FlyArgs {
            config: None,
            map: None,
            log_dir: None,
            summary_json: None,
            system_id: None,
            guidance: None,
            policy: None,
            team_server: None,
            global_origin: None,
            takeoff: None,
        },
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
            let (mut config, world) = load(&args)?;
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
            eprintln!("flight: SITL started as process {}", sitl.id());
            let summary = fly(config, world, args.team_server);
            // Stopping the SITL closes its truth log.
            drop(sitl);
            let mut summary = summary?;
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
                    eprintln!("flight: no truth log from the SITL: {e}");
                    None
                }
            };
            report(&summary, altitude, args.summary_json.as_ref())
        }
        Cmd::Run { fly: args } => {
            let (config, world) = load(&args)?;
            let summary = fly(config, world, args.team_server)?;
            report(&summary, None, args.summary_json.as_ref())
        }
        Cmd::AltitudeReport {
            log,
            truth,
            plot,
            json,
        } => {
            let r = flight::altitude_eval::evaluate(&log, &truth)?;
            print!("{}", r.render());
            if let Some(p) = plot {
                std::fs::write(&p, r.svg()).with_context(|| format!("writing {}", p.display()))?;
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
            resume,
            reward,
            seed,
            states,
        } => {
            let mut tc = flight::train::trainer::TrainConfig::from_file(&config)?;
            if let Some(r) = reward {
                tc.run.reward = r;
            }
            if let Some(s) = seed {
                tc.run.seed = s;
            }
            if let Some(s) = states {
                tc.run.states = s;
            }
            tc.check()?;
            let flight_config = Config::bundled()?;
            let opts = flight::train::trainer::RunOptions {
                out: out.clone(),
                resume,
                progress: true,
                max_states: None,
                threads: 2,
            };
            let r = flight::train::trainer::train(&tc, &flight_config, &opts)?;
            println!(
                "trained {} states ({} episodes, {} updates) in {:.0} s; last losses critic {:.4} actor {:.4}",
                r.states, r.episodes, r.updates, r.wall_s, r.last_losses.0, r.last_losses.1
            );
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
                "learning curve: {}",
                out.join("learning_curve.png").display()
            );
            Ok(true)
        }
        Cmd::Validate {
            config,
            guidance,
            runs,
            arena,
            decision_hz,
            json,
        } => {
            let tc = flight::train::trainer::TrainConfig::from_file(&config)?;
            let flight_config = Config::bundled()?;
            let world = flight::train::trainer::load_map(
                arena.as_deref().unwrap_or(&tc.run.validation_arena),
            )?;
            let mut env = flight::train::env::EnvConfig {
                reward: flight::train::reward::RewardKind::Distance { per_metre: 0.0 },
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
            let score = if guidance == "apf" {
                let params = flight::train::trainer::apf_params(&flight_config);
                flight::train::validate::protocol(&world, env, runs, 2, || {
                    policy::apf::ApfGuidance { params }
                })?
            } else {
                let loaded = if guidance == "trained" {
                    policy::net::bundled().context("the bundled trained policy")?
                } else {
                    policy::net::load(Path::new(&guidance))
                        .with_context(|| format!("policy manifest {guidance}"))?
                };
                let g = policy::net::PolicyGuidance::new(loaded)
                    .with_context(|| format!("policy manifest {guidance}"))?;
                flight::train::validate::protocol(&world, env, runs, 2, || g.clone())?
            };
            println!("{guidance} on {} ({runs} runs): {score}", world.name);
            let mut by_goal: std::collections::BTreeMap<(String, String), Vec<u64>> =
                Default::default();
            for (seed, goal, outcome) in &score.failures {
                by_goal
                    .entry((goal.clone(), format!("{outcome:?}")))
                    .or_default()
                    .push(*seed);
            }
            for ((goal, outcome), seeds) in by_goal {
                println!("  {outcome:<9} at {goal:<20} runs {seeds:?}");
            }
            if let Some(p) = json {
                let v = serde_json::json!({
                    "guidance": guidance, "arena": world.name, "runs": runs,
                    "attempts": score.attempts, "goals": score.goals,
                    "collisions": score.collisions, "timeouts": score.timeouts,
                    "mean_goal_time_s": score.mean_goal_time_s,
                });
                std::fs::write(&p, v.to_string())
                    .with_context(|| format!("writing {}", p.display()))?;
            }
            Ok(true)
        }
        Cmd::Sitl { args } => sitl::cli::run(args).map(|()| true),
        Cmd::LogSummary { file } => {
            let s = flight::summary::summarize(&file)?;
            print!("{}", s.render());
            Ok(true)
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    if matches!(cli.command, Some(Cmd::Train { .. })) {
        // candle's matrix products on small batches run faster on one thread, and the other
        // core steps the environments. Set before any thread starts.
        std::env::set_var("RAYON_NUM_THREADS", "1");
    }
    match run(cli) {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::from(2),
        Err(e) => {
            eprintln!("flight: {e:#}");
            ExitCode::FAILURE
        }
    }
}
