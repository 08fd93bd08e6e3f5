//! `flight`: the onboard process a companion computer runs beside PX4, and its log tools. It
//! links no simulator, no trainer and no plotting crate (`sar` is the desk-side launcher).

use clap::{Parser, Subcommand};
use flight::cli::FlyArgs;
use std::path::PathBuf;
use std::process::ExitCode;

/// Onboard flight stack for PX4: iceoryx2 sensors in, guidance under safety layers, MAVLink out.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Fly the mission against a vehicle that is already running (PX4, or `sar sitl`).
    Run {
        // Boxed: the options dwarf the other commands' (clippy::large_enum_variant).
        #[command(flatten)]
        fly: Box<FlyArgs>,
    },
    /// Check before flying: the link to PX4 (heartbeat, the parameters OFFBOARD needs), every
    /// sensor service (rate, freshness, layout, signals) and the log directory; exits 0 when
    /// nothing would stop a flight.
    Doctor {
        /// Configuration file (TOML); the bundled one when omitted.
        #[arg(short, long)]
        config: Option<PathBuf>,
        /// Vehicle system id; overrides the config (and its default URL).
        #[arg(long)]
        system_id: Option<u8>,
        /// Directory of the MCAP log; overrides the config's `log.dir`.
        #[arg(long)]
        log_dir: Option<PathBuf>,
        /// How long to watch the sensor streams, seconds.
        #[arg(long, default_value_t = 2.0)]
        seconds: f64,
    },
    /// Summarise an MCAP flight log: channels, counts, duration, outcome.
    LogSummary {
        /// The log file.
        file: PathBuf,
    },
    /// Run a logged flight again through the estimator, guidance and safety layer (no SITL,
    /// no MAVLink). With the logged settings every setpoint must come out bit for bit (exit 2
    /// if not); with another policy or config, a new log holds both, and the differences are
    /// printed.
    Replay {
        /// The log file.
        file: PathBuf,
        /// Fly this policy manifest instead of the logged guidance.
        #[arg(long, value_name = "MANIFEST", conflicts_with = "guidance")]
        policy: Option<PathBuf>,
        /// Fly this guidance instead of the logged one.
        #[arg(long, value_parser = ["apf", "trained"])]
        guidance: Option<String>,
        /// Decide with this configuration file instead of the logged settings.
        #[arg(short, long)]
        config: Option<PathBuf>,
        /// Write the replayed flight as a new log in this directory (the default with another
        /// policy or config: `replay/` beside the log).
        #[arg(long)]
        out_dir: Option<PathBuf>,
    },
}

fn run(cli: Cli) -> anyhow::Result<bool> {
    match cli.command {
        Cmd::Run { fly } => {
            let (config, world) = flight::cli::load(&fly)?;
            let summary = flight::cli::fly(config, world, fly.team_server)?;
            flight::cli::report(
                &summary,
                "",
                serde_json::Map::new(),
                fly.summary_json.as_deref(),
            )
        }
        Cmd::Doctor {
            config,
            system_id,
            log_dir,
            seconds,
        } => {
            anyhow::ensure!(
                seconds.is_finite() && (0.2..=60.0).contains(&seconds),
                "--seconds must be in [0.2, 60]"
            );
            let fly = FlyArgs {
                config,
                system_id,
                log_dir,
                ..FlyArgs::default()
            };
            // A config that does not load, or a policy that does not, is the first finding.
            let (config, _) = flight::cli::load(&fly)?;
            flight::onboard::guidance_of(&config)?;
            println!(
                "flight doctor: system {}, link {}, log directory {}",
                config.system_id,
                config.mavlink_url,
                config.log_dir.display()
            );
            let options = flight::doctor::DoctorOptions {
                sensor_watch: std::time::Duration::from_secs_f64(seconds),
                ..Default::default()
            };
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()?;
            let report = rt.block_on(flight::doctor::run(&config, options));
            print!("{}", report.render());
            Ok(report.worst() != flight::doctor::Verdict::Fail)
        }
        Cmd::Replay {
            file,
            policy,
            guidance,
            config,
            out_dir,
        } => {
            let config = config
                .map(|p| flight::config::Config::from_file(&p))
                .transpose()?;
            let apf_range = config.as_ref().map_or(
                flight::config::Config::bundled()?.apf_repulse_within_m,
                |c| c.apf_repulse_within_m,
            );
            let guidance = match (guidance.as_deref(), policy) {
                (_, Some(manifest)) => Some(flight::config::GuidanceKind::Policy { manifest }),
                (Some("apf"), None) => Some(flight::config::GuidanceKind::Apf {
                    repulse_within_m: apf_range,
                }),
                (Some(_), None) => Some(flight::config::GuidanceKind::Trained),
                (None, None) => None,
            };
            let counterfactual = guidance.is_some() || config.is_some();
            let report = flight::replay::replay(
                &file,
                &flight::replay::ReplayOptions {
                    guidance,
                    config,
                    out_dir,
                },
            )?;
            print!("{}", report.render());
            Ok(counterfactual || report.exact())
        }
        Cmd::LogSummary { file } => {
            let s = flight::summary::summarize(&file)?;
            print!("{}", s.render());
            Ok(true)
        }
    }
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::from(2),
        Err(e) => {
            eprintln!("flight: {e:#}");
            ExitCode::FAILURE
        }
    }
}
