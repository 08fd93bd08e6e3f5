//! `sitl`: runs a stand-in PX4 quadrotor on PX4 SITL's UDP ports until interrupted.

use clap::Parser;

/// Kinematic PX4 stand-in: MAVLink on UDP 14580+i (offboard link) and 18570+i (GCS link),
/// simulated sensors on iceoryx2 services `sar/v{i+1}/...`.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    #[command(flatten)]
    args: sitl::cli::SitlArgs,
}

fn main() -> std::process::ExitCode {
    match sitl::cli::run(Cli::parse().args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("sitl: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
