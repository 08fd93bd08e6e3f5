//! Command-line options of the stand-in, shared by the `sitl` binary and `flight sitl`.

use crate::runner::{start, SitlOptions};
use crate::sensors::SensorConfig;
use crate::sim::SimConfig;
use crate::world::World;
use anyhow::Context;
use std::path::PathBuf;

/// Options of a stand-in vehicle run.
#[derive(Debug, Clone, clap::Args)]
pub struct SitlArgs {
    /// PX4 SITL instance: ports shift by this number, system id is instance + 1.
    #[arg(short, long, default_value_t = 0)]
    pub instance: u8,
    /// Map file (TOML); the bundled SAR arena when omitted.
    #[arg(short, long)]
    pub map: Option<PathBuf>,
    /// Index of the map's start pose.
    #[arg(long, default_value_t = 0)]
    pub start: usize,
    /// Simulated seconds per wall-clock second.
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    /// Do not publish simulated sensors over iceoryx2.
    #[arg(long)]
    pub no_sensors: bool,
    /// Seed of the sensor noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Fault injection: the sensor publishers die at this simulated time, seconds.
    #[arg(long, value_name = "SECONDS")]
    pub kill_sensors_at: Option<f64>,
    /// Vehicles in the world: instance i + k and start pose `start` + k for vehicle k, each
    /// with its own ports, system id and sensor services; each sees the others.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u8).range(1..=8))]
    pub vehicles: u8,
    /// Write ground truth (position, surface height below, SLAM z error) to this CSV file,
    /// stamped on the sensors' clock (the first vehicle's).
    #[arg(long, value_name = "CSV")]
    pub truth_log: Option<PathBuf>,
}

/// Runs the stand-in until Ctrl-C (SIGINT) or SIGTERM.
///
/// # Errors
/// A bad map, a taken port, or a failed sensor transport.
pub fn run(args: SitlArgs) -> anyhow::Result<()> {
    let world = match &args.map {
        Some(path) => World::from_file(path)?,
        None => World::default_arena(),
    };
    let n = usize::from(args.vehicles);
    if args.start + n > world.starts.len() {
        anyhow::bail!(
            "{} vehicle(s) from start pose {} need {} start poses; map `{}` has {}",
            n,
            args.start,
            args.start + n,
            world.name,
            world.starts.len()
        );
    }
    let positions = (n > 1).then(|| crate::runner::TeamPositions::new(n));
    let options: Vec<SitlOptions> = (0..n)
        .map(|k| SitlOptions {
            instance: args.instance.saturating_add(k as u8),
            sim: SimConfig {
                start_index: args.start + k,
                ..SimConfig::default()
            },
            speed: args.speed,
            sensors: (!args.no_sensors).then(|| SensorConfig {
                seed: args.seed + k as u64,
                ..SensorConfig::default()
            }),
            kill_sensors_at_s: args.kill_sensors_at,
            team: positions.clone().map(|p| (p, k)),
            ..SitlOptions::default()
        })
        .collect();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    rt.block_on(async move {
        // Handlers go in before the first packet leaves: a peer that hears us may signal at once.
        use tokio::signal::unix::{signal, SignalKind};
        let mut int = signal(SignalKind::interrupt()).context("cannot listen for Ctrl-C")?;
        let mut term = signal(SignalKind::terminate()).context("cannot listen for SIGTERM")?;
        let mut csv = args
            .truth_log
            .as_deref()
            .map(crate::truth_log::TruthCsv::create)
            .transpose()?;
        let mut handles = Vec::with_capacity(options.len());
        for o in options {
            let handle = start(world.clone(), o).await?;
            let p = handle.ports;
            eprintln!(
                "sitl: system {} up; offboard link udp 127.0.0.1:{} -> :{}, GCS link :{} -> :{}; Ctrl-C stops",
                handle.system_id, p.onboard_listen, p.onboard_remote, p.gcs_listen, p.gcs_remote
            );
            handles.push(handle);
        }
        let Some(handle) = handles.first() else {
            anyhow::bail!("no vehicle to run");
        };
        let mut updates = handle.watch();
        loop {
            tokio::select! {
                _ = int.recv() => break,
                _ = term.recv() => break,
                r = updates.changed(), if csv.is_some() => {
                    if r.is_err() {
                        break;
                    }
                    let t = updates.borrow_and_update().clone();
                    if let Some(c) = &mut csv {
                        c.write(&t)?;
                    }
                }
            }
        }
        if let Some(c) = csv {
            c.finish()?;
        }
        for handle in handles {
            let truth = handle.truth();
            let id = handle.system_id;
            handle.stop().await?;
            eprintln!(
                "sitl: system {id} stopped at t = {:.1} s, {} crash(es){}",
                truth.time_s,
                truth.crashes.len(),
                truth
                    .min_teammate_distance_m
                    .map(|d| format!(", closest team-mate {d:.2} m"))
                    .unwrap_or_default()
            );
        }
        Ok(())
    })
}
