//! `team`: the team layer's tools.

use clap::{Parser, Subcommand};

mod cmd;

/// The team layer: waypoint graphs, task allocation.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Compare the allocators (and the exact optimum) on a layout: one vehicle per start pose,
    /// one task per goal; prints a Markdown table.
    Compare(cmd::compare::Args),
    /// The allocators at scale: generated layouts (`team::layout`) of 5-100 tasks and 2-8
    /// vehicles; mean makespan and distance, and decision time, per size; a Markdown table.
    Scale(cmd::scale::Args),
    /// Run the allocation server (MAVLink mission protocol over UDP; messages in docs/team.md)
    /// until every task is done and every vehicle is home.
    Server(cmd::server::Args),
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Cmd::Compare(args) => cmd::compare::run(args),
        Cmd::Scale(args) => cmd::scale::run(args),
        Cmd::Server(args) => cmd::server::run(args),
    }
}
