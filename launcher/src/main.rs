//! `sar`: the stack on one machine. With no command it is the main job: it flies the default
//! mission with the onboard process in this process and the bundled SITL as a second one.
//! Training, validation and the SITL on its own live here too; the onboard binary is `flight`.

use clap::{Parser, Subcommand};
use std::process::ExitCode;

mod cmd;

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
    Mission(cmd::mission::Args),
    /// Run the bundled SITL (stand-in vehicle and sensors) until interrupted.
    Sitl(sitl::cli::SitlArgs),
    /// Train the guidance policy (TD3 by default) against the lockstep SITL (progress bar, CSV,
    /// and the learning curve as PNG and SVG, checkpoints, the best validated policy in
    /// OUT/best).
    Train(cmd::train::Args),
    /// Train the graph-attention task allocator (DAgger imitation of the classical planner on
    /// generated layouts; progress bar, curve.csv and its plot, OUT/best and OUT/last).
    TrainGat(cmd::train_gat::Args),
    /// Draw training runs' validation scores against states in one figure (OUT.png and
    /// OUT.svg): the learners of `sar train --algo` side by side.
    CompareRuns(cmd::compare_runs::Args),
    /// Search for arenas, goals and vehicles where the guidance and the safety layer collide
    /// (`train::falsify`, docs/safety.md); each collision is written as a map file.
    Falsify(cmd::falsify::Args),
    /// Score a guidance on the validation protocol (runs x the validation arena's goals).
    Validate(cmd::validate::Args),
    /// One guidance copied to every vehicle of a team (the swarm paper's test), in lockstep:
    /// generated task layouts (`team::layout`, one task per vehicle), the team layer's
    /// dispatcher, each vehicle seeing the others as moving obstacles; a vehicle fails
    /// mid-mission in every second episode. Prints priority-task and all-tasks success.
    TeamCopy(cmd::team_copy::Args),
    /// A ground station's view of a fleet: every vehicle's status (`sar/vN/status`, over the
    /// relay from other hosts) printed and served live to Foxglove (docs/hil_bench.md).
    Watch(cmd::watch::Args),
    /// Compare a flight log's altitude with a SITL truth log (`sitl --truth-log`).
    AltitudeReport(cmd::altitude_report::Args),
}

fn main() -> ExitCode {
    let cmd = Cli::parse()
        .command
        .unwrap_or_else(|| Cmd::Mission(cmd::mission::Args::default()));
    let outcome = match cmd {
        Cmd::Mission(args) => cmd::mission::run(args),
        Cmd::Sitl(args) => sitl::cli::run(args).map(|()| true),
        Cmd::Train(args) => cmd::train::run(args),
        Cmd::TrainGat(args) => cmd::train_gat::run(args),
        Cmd::CompareRuns(args) => cmd::compare_runs::run(args),
        Cmd::Falsify(args) => cmd::falsify::run(args),
        Cmd::Validate(args) => cmd::validate::run(args),
        Cmd::TeamCopy(args) => cmd::team_copy::run(args),
        Cmd::AltitudeReport(args) => cmd::altitude_report::run(args),
        Cmd::Watch(args) => cmd::watch::run(args),
    };
    match outcome {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::from(2),
        Err(e) => {
            eprintln!("sar: {e:#}");
            ExitCode::FAILURE
        }
    }
}
