//! `fuzz`: one command for the fuzzing campaign (issue 14). For each target it prints inputs
//! tried, inputs per second and failures, and writes every failing input to `--save DIR`.
//!
//! ```sh
//! cargo run --release -p fuzz -- --iterations 2000000          # every target
//! cargo run --release -p fuzz -- --target decoder --iterations 10000000 --seed 7
//! ```

use anyhow::Context;
use clap::Parser;
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    version,
    about = "Random and mutated inputs against every boundary that takes outside input"
)]
struct Cli {
    /// Target: decoder, sitl-endpoint, team-server, samples, loaders, or all.
    #[arg(long, default_value = "all")]
    target: String,
    /// Inputs per target.
    #[arg(long, default_value_t = 100_000)]
    iterations: u64,
    /// Seed of the inputs (a campaign repeats with the same seed).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Directory for failing inputs (one file each).
    #[arg(long, default_value = "fuzz-failures")]
    save: PathBuf,
}

fn main() -> ExitCode {
    match run() {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::from(1),
        Err(e) => {
            eprintln!("fuzz: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn run() -> anyhow::Result<bool> {
    let cli = Cli::parse();
    let known = [
        "decoder",
        "sitl-endpoint",
        "team-server",
        "samples",
        "loaders",
    ];
    anyhow::ensure!(
        cli.target == "all" || known.contains(&cli.target.as_str()),
        "--target: `{}` is not one of {known:?} or all",
        cli.target
    );
    // Panics are what we count: keep their messages out of the progress display.
    std::panic::set_hook(Box::new(|_| {}));
    let mut clean = true;
    let mut total = 0u64;
    for mut t in fuzz::targets::all() {
        if cli.target != "all" && cli.target != t.name() {
            continue;
        }
        let bar = indicatif::ProgressBar::new(cli.iterations);
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{prefix:>14} [{bar:30}] {pos}/{len} inputs ({per_sec}, eta {eta})",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
            .progress_chars("=> "),
        );
        bar.set_prefix(t.name());
        let out = fuzz::campaign(t.as_mut(), cli.iterations, cli.seed, |n| {
            bar.set_position(n)
        });
        bar.finish_and_clear();
        total += out.tried;
        println!(
            "{:>14}: {} inputs, {:.0} inputs/s, {} failures{}",
            t.name(),
            out.tried,
            out.rate(),
            out.panics,
            if out.unhealthy {
                ", target broken at the end"
            } else {
                ""
            }
        );
        if out.panics > 0 || out.unhealthy {
            clean = false;
            std::fs::create_dir_all(&cli.save)
                .with_context(|| format!("creating {}", cli.save.display()))?;
            for (i, f) in out.failures.iter().enumerate() {
                let p = cli.save.join(format!("{}-{}-{i}.bin", t.name(), cli.seed));
                std::fs::write(&p, f).with_context(|| format!("writing {}", p.display()))?;
                println!("  kept {}", p.display());
            }
        }
    }
    println!("{total} inputs in all, seed {}", cli.seed);
    Ok(clean)
}
