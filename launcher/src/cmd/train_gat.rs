//! `sar train-gat`: train the graph-attention task allocator.

use std::path::PathBuf;

/// The command line of `sar train-gat`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Output directory.
    #[arg(long, default_value = "runs/gat")]
    out: PathBuf,
    /// Seed of the layouts and the initial weights.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// DAgger rounds.
    #[arg(long, default_value_t = 10)]
    rounds: usize,
    /// Training layouts (each flown once a round).
    #[arg(long, default_value_t = 300)]
    layouts: usize,
    /// Passes over the labelled states per round.
    #[arg(long, default_value_t = 3)]
    epochs: usize,
    /// Most vehicles of a training layout (the least is 2).
    #[arg(long, default_value_t = 4)]
    max_vehicles: usize,
    /// Width of each attention head (5 heads).
    #[arg(long, default_value_t = 16)]
    head_dim: usize,
    /// Hidden width of the pair MLP that scores each (vehicle, task) pair.
    #[arg(long, default_value_t = 32)]
    pair_hidden: usize,
    /// Policy-gradient rounds on the makespan after the imitation rounds.
    #[arg(long, default_value_t = 4)]
    pg_rounds: usize,
    /// Sampled runs per layout in a policy-gradient round.
    #[arg(long, default_value_t = 8)]
    pg_samples: usize,
    /// Learning rate of the policy-gradient rounds.
    #[arg(long, default_value_t = 3e-5)]
    pg_lr: f64,
    /// Selection layouts (seeds 3000000..).
    #[arg(long, default_value_t = 24)]
    selection: usize,
}

/// Runs `sar train-gat`; false when the outcome is a failure (exit code 2).
///
/// # Errors
/// Bad input or a failed step, with its context.
pub fn run(args: Args) -> anyhow::Result<bool> {
    let Args {
        out,
        seed,
        rounds,
        layouts,
        epochs,
        max_vehicles,
        head_dim,
        pair_hidden,
        pg_rounds,
        pg_samples,
        pg_lr,
        selection,
    } = args;
    let cfg = train::gat::GatTrainConfig {
        seed,
        rounds,
        layouts,
        epochs,
        vehicles: (2, max_vehicles),
        head_dim,
        pair_hidden,
        pg_rounds,
        pg_samples,
        pg_lr,
        selection,
        ..Default::default()
    };
    let r = train::gat::train(&cfg, &out, true)?;
    println!(
        "trained on {} labelled decisions in {:.0} s; best round {} ({:+.2} % makespan against the planner on the selection layouts) in {}",
        r.states,
        r.wall_s,
        r.best_round,
        r.best_gap_percent,
        out.join("best").display()
    );
    Ok(true)
}
