//! `team scale`: the allocators at scale on generated layouts.

use super::load_gat;
use std::path::PathBuf;

/// The command line of `team scale`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Task counts.
    #[arg(long, value_delimiter = ',', default_value = "5,10,20,50,100")]
    tasks: Vec<usize>,
    /// Vehicle counts (1-8).
    #[arg(long, value_delimiter = ',', default_value = "2,4,8")]
    vehicles: Vec<usize>,
    /// Layouts per size.
    #[arg(long, default_value_t = 5)]
    layouts: usize,
    /// Seed of the first layout.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// The learned allocator's manifest; the bundled one when omitted.
    #[arg(long, value_name = "MANIFEST")]
    gat: Option<PathBuf>,
}

/// Runs `team scale`.
///
/// # Errors
/// Bad input or a failed step, with its context.
pub fn run(args: Args) -> anyhow::Result<()> {
    let Args {
        tasks,
        vehicles,
        layouts,
        seed,
        gat,
    } = args;
    anyhow::ensure!(layouts > 0, "--layouts must be at least 1");
    let mut gat = load_gat(gat.as_deref())?;
    // Progress as one line per size on stderr: the team crate is linked by the onboard
    // binary, which should not carry a progress-bar crate for a desk tool.
    let (n, mut k) = (tasks.len() * vehicles.len(), 0);
    let mut rows = Vec::new();
    for &t in &tasks {
        for &v in &vehicles {
            k += 1;
            let t0 = std::time::Instant::now();
            rows.extend(team::compare::scale(t, v, layouts, seed, Some(&mut gat))?);
            eprintln!(
                "team scale: [{k}/{n}] {t} tasks, {v} vehicles: {:.1} s",
                t0.elapsed().as_secs_f64()
            );
        }
    }
    print!("{}", team::compare::scale_markdown(&rows));

    Ok(())
}
