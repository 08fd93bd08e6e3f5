//! `sar altitude-report`: a flight log's altitude against a SITL truth log.

use anyhow::Context;
use std::path::PathBuf;

/// The command line of `sar altitude-report`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The MCAP flight log.
    #[arg(long)]
    log: PathBuf,
    /// The truth CSV.
    #[arg(long)]
    truth: PathBuf,
    /// Also write the plot here, as PNG and SVG (PLOT's extension, if any, is replaced:
    /// `--plot a.svg` writes `a.png` and `a.svg`).
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Also write the figures as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

/// Runs `sar altitude-report`; false when the outcome is a failure (exit code 2).
///
/// # Errors
/// Bad input or a failed step, with its context.
pub fn run(args: Args) -> anyhow::Result<bool> {
    let Args {
        log,
        truth,
        plot,
        json,
    } = args;
    let r = launcher::altitude_eval::evaluate(&log, &truth)?;
    print!("{}", r.render());
    if let Some(p) = plot {
        let (png, svg) = r.plot()?.write(&p.with_extension(""))?;
        println!("plot: {} and {}", png.display(), svg.display());
    }
    if let Some(p) = json {
        std::fs::write(&p, r.to_json().to_string())
            .with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(true)
}
