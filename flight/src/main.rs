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
