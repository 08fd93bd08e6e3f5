//! `team`: the team layer's tools.

use anyhow::Context;
use clap::{Parser, Subcommand};
use sitl::world::World;
use std::path::PathBuf;
use team::graph::{GraphConfig, WaypointGraph};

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
    Compare {
        /// Layout (a map file); the bundled arena when omitted.
        #[arg(long)]
        map: Option<PathBuf>,
        /// Flight height of the starts, metres.
        #[arg(long, default_value_t = 1.5)]
        height: f64,
    },
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Cmd::Compare { map, height } => {
            let world = match &map {
                Some(p) => World::from_file(p)?,
                None => World::default_arena(),
            };
            let g = WaypointGraph::from_world(&world, &GraphConfig::default(), height)
                .with_context(|| format!("waypoint graph of `{}`", world.name))?;
            let rows = team::compare::compare(&g);
            println!(
                "{}: {} vehicles, {} tasks\n",
                world.name,
                g.starts().len(),
                g.tasks().len()
            );
            print!("{}", team::compare::markdown(&g, &rows));
        }
    }
    Ok(())
}
