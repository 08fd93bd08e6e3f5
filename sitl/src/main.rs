//! `sitl`: runs a stand-in PX4 quadrotor on PX4 SITL's UDP ports until interrupted.

use anyhow::Context;
use clap::Parser;
use sitl::runner::{start, SitlOptions};
use sitl::sim::SimConfig;
use sitl::world::World;
use std::path::PathBuf;

/// Kinematic PX4 stand-in: MAVLink on UDP 14580+i (offboard link) and 18570+i (GCS link).
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    /// PX4 SITL instance: ports shift by this number, system id is instance + 1.
    #[arg(short, long, default_value_t = 0)]
    instance: u8,
    /// Map file (TOML); the bundled SAR arena when omitted.
    #[arg(short, long)]
    map: Option<PathBuf>,
    /// Index of the map's start pose.
    #[arg(long, default_value_t = 0)]
    start: usize,
    /// Simulated seconds per wall-clock second.
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
}

fn main() -> std::process::ExitCode {
    match run(Cli::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("sitl: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    let world = match &cli.map {
        Some(path) => World::from_file(path)?,
        None => World::default_arena(),
    };
    let options = SitlOptions {
        instance: cli.instance,
        sim: SimConfig {
            start_index: cli.start,
            ..SimConfig::default()
        },
        speed: cli.speed,
        ..SitlOptions::default()
    };
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    rt.block_on(async move {
        let handle = start(world, options).await?;
        let p = handle.ports;
        eprintln!(
            "sitl: system {} up; offboard link udp 127.0.0.1:{} -> :{}, GCS link :{} -> :{}; Ctrl-C stops",
            handle.system_id, p.onboard_listen, p.onboard_remote, p.gcs_listen, p.gcs_remote
        );
        tokio::signal::ctrl_c()
            .await
            .context("cannot listen for Ctrl-C")?;
        let truth = handle.truth();
        handle.stop().await?;
        eprintln!(
            "sitl: stopped at t = {:.1} s, {} crash(es)",
            truth.time_s,
            truth.crashes.len()
        );
        Ok(())
    })
}
