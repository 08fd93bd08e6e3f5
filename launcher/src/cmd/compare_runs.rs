//! `sar compare-runs`: training runs' validation scores in one figure.

use anyhow::Context;
use std::path::PathBuf;

/// The command line of `sar compare-runs`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Output path without extension.
    #[arg(long)]
    out: PathBuf,
    /// The figure's title.
    #[arg(long, default_value = "Validation during training")]
    title: String,
    /// Run directories (each with the `validation.csv` that `sar train` writes), as
    /// `NAME=DIR` to name the line (else the directory's name).
    #[arg(required = true)]
    runs: Vec<String>,
}

/// Runs `sar compare-runs`; false when the outcome is a failure (exit code 2).
///
/// # Errors
/// Bad input or a failed step, with its context.
pub fn run(args: Args) -> anyhow::Result<bool> {
    let Args { out, title, runs } = args;
    let mut lines = Vec::new();
    for r in &runs {
        let (name, dir) = match r.split_once('=') {
            Some((n, d)) => (n.to_string(), PathBuf::from(d)),
            None => {
                let d = PathBuf::from(r);
                let n = d
                    .file_name()
                    .map_or_else(|| r.clone(), |f| f.to_string_lossy().into_owned());
                (n, d)
            }
        };
        let path = dir.join("validation.csv");
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        lines.push((name, validation_points(&text)));
    }
    let series: Vec<plots::Series> = lines
        .iter()
        .enumerate()
        .map(|(i, (name, points))| plots::Series {
            name,
            colour: PALETTE[i % PALETTE.len()],
            points,
        })
        .collect();
    let fig = plots::time_series(
        &title,
        "training states (simulator steps)",
        "goals reached / attempts",
        &series,
        &[],
    )?;
    let (png, svg) = fig.write(&out)?;
    println!("{} and {}", png.display(), svg.display());
    Ok(true)
}

/// Line colours of `sar compare-runs`, told apart in print and on screen.
const PALETTE: [[u8; 3]; 8] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [23, 190, 207],
];

/// (states, goals / attempts) of each row of a `validation.csv`; rows that do not parse are
/// skipped.
fn validation_points(csv: &str) -> Vec<(f64, f64)> {
    csv.lines()
        .skip(1)
        .filter_map(|l| {
            let mut c = l.split(',').map(|x| x.trim().parse::<f64>());
            let states = c.next()?.ok()?;
            let goals = c.next()?.ok()?;
            let attempts = c.next()?.ok()?;
            (attempts > 0.0).then(|| (states, goals / attempts))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::validation_points;

    #[test]
    fn validation_rows_become_fractions_and_bad_rows_are_skipped() {
        let csv = "states,goals,attempts,collisions,timeouts,mean_goal_time_s\n10000,72,144,0,72,9.0\nbad,row\n20000,0,0,0,0,0\n30000,144,144,0,0,8\n";
        assert_eq!(validation_points(csv), vec![(10000.0, 0.5), (30000.0, 1.0)]);
    }
}
