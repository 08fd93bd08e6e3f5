//! `sar train`: train the guidance policy against the lockstep SITL.

use flight::config::Config;
use std::path::PathBuf;

/// The command line of `sar train`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Training configuration (TOML).
    #[arg(long, default_value = "train/config/train.toml")]
    config: PathBuf,
    /// Output directory [default: runs/ALGO_REWARD, e.g. runs/td3_apf].
    #[arg(long)]
    out: Option<PathBuf>,
    /// Override the config's learner: td3, sac, ppo, ddqn, dueling, d3qn or fuzzy.
    #[arg(long, value_parser = ["td3", "sac", "ppo", "ddqn", "dueling", "d3qn", "fuzzy"])]
    algo: Option<String>,
    /// Continue from OUT/checkpoint.*.
    #[arg(long)]
    resume: bool,
    /// Override the config's reward: `apf` or `distance`.
    #[arg(long, value_parser = ["apf", "distance"])]
    reward: Option<String>,
    /// Override the config's seed.
    #[arg(long)]
    seed: Option<u64>,
    /// Override the config's state budget.
    #[arg(long)]
    states: Option<u64>,
}

/// Runs `sar train`; false when the outcome is a failure (exit code 2).
///
/// # Errors
/// Bad input or a failed step, with its context.
pub fn run(args: Args) -> anyhow::Result<bool> {
    let Args {
        config,
        out,
        algo,
        resume,
        reward,
        seed,
        states,
    } = args;
    let mut tc = train::trainer::TrainConfig::from_file(&config)?;
    if let Some(r) = reward {
        tc.run.reward = r;
    }
    if let Some(s) = seed {
        tc.run.seed = s;
    }
    if let Some(s) = states {
        tc.run.states = s;
    }
    if let Some(a) = algo {
        tc.run.algo = a;
    }
    tc.check()?;
    let out =
        out.unwrap_or_else(|| PathBuf::from(format!("runs/{}_{}", tc.run.algo, tc.run.reward)));
    let flight_config = Config::bundled()?;
    let opts = train::trainer::RunOptions {
        out: out.clone(),
        resume,
        progress: true,
        max_states: None,
        threads: 2,
    };
    let r = train::trainer::train(&tc, &flight_config, &opts)?;
    println!(
        "trained {} states ({} episodes, {} updates) in {:.0} s; last losses critic {:.4} actor {:.4}",
        r.states, r.episodes, r.updates, r.wall_s, r.last_losses.0, r.last_losses.1
    );
    if r.failed_starts > 0 {
        println!(
            "{} drawn vehicles crashed or were refused before their route and were drawn again",
            r.failed_starts
        );
    }
    for (s, v) in &r.validations {
        println!("validation at {s:>7} states: {v}");
    }
    match r.best {
        Some((s, v)) => println!(
            "best: {v} at {s} states -> {}",
            out.join("best/manifest.json").display()
        ),
        None => println!("no validation ran"),
    }
    println!(
        "learning curve: {} and {}",
        out.join("learning_curve.png").display(),
        out.join("learning_curve.svg").display()
    );
    Ok(true)
}
