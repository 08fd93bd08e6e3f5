//! `team compare`: compare the allocators (and the exact optimum) on a layout.

use super::load_gat;
use anyhow::Context;
use std::path::PathBuf;
use team_link::graph::{GraphConfig, WaypointGraph};
use world::World;

/// The command line of `team compare`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Layout (a map file); the bundled arena when omitted.
    #[arg(long)]
    map: Option<PathBuf>,
    /// Flight height of the starts, metres.
    #[arg(long, default_value_t = 1.5)]
    height: f64,
    /// The learned allocator's manifest; the bundled one when omitted.
    #[arg(long, value_name = "MANIFEST")]
    gat: Option<PathBuf>,
}

/// Runs `team compare`.
///
/// # Errors
/// Bad input or a failed step, with its context.
pub fn run(args: Args) -> anyhow::Result<()> {
    let Args { map, height, gat } = args;
    let world = match &map {
        Some(p) => World::from_file(p)?,
        None => World::default_arena(),
    };
    let g = WaypointGraph::from_world(&world, &GraphConfig::default(), height)
        .with_context(|| format!("waypoint graph of `{}`", world.name))?;
    let rows = team::compare::compare(&g, Some(load_gat(gat.as_deref())?));
    println!(
        "{}: {} vehicles, {} tasks\n",
        world.name,
        g.starts().len(),
        g.tasks().len()
    );
    print!("{}", team::compare::markdown(&g, &rows));

    Ok(())
}
