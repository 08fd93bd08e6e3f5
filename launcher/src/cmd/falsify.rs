//! `sar falsify`: search for arenas where the guidance and the safety layer collide.

use super::learned_guidance;
use anyhow::Context;
use flight::config::Config;
use std::path::{Path, PathBuf};

/// The command line of `sar falsify`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Training configuration (episode settings).
    #[arg(long, default_value = "train/config/train.toml")]
    config: PathBuf,
    /// `apf`, `trained` (the bundled actor), or a policy manifest path.
    #[arg(long, default_value = "trained")]
    guidance: String,
    /// Episodes to fly (a quarter random, the rest by the cross-entropy method).
    #[arg(long, default_value_t = 2000, value_parser = clap::value_parser!(u32).range(1..=1_000_000))]
    budget: u32,
    /// Seed of the search.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Fly without the 3D safety filter (then it must find crashes, or it is not
    /// searching).
    #[arg(long)]
    no_filter: bool,
    /// Where the maps of the collisions go.
    #[arg(long, default_value = "runs/falsify")]
    out: PathBuf,
    /// Fly only this map (one the search wrote: its vehicle is in its header) and say
    /// what happened, instead of searching.
    #[arg(long)]
    map: Option<PathBuf>,
    /// Also write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

/// Runs `sar falsify`; false when the outcome is a failure (exit code 2).
///
/// # Errors
/// Bad input or a failed step, with its context.
pub fn run(args: Args) -> anyhow::Result<bool> {
    let Args {
        config,
        guidance,
        budget,
        seed,
        no_filter,
        out,
        map,
        json,
    } = args;
    match map {
        Some(map) => falsify_one(&config, &guidance, !no_filter, &map),
        None => falsify(
            &config,
            &guidance,
            (budget, seed, !no_filter),
            &out,
            json.as_deref(),
        ),
    }
}

/// `sar falsify --map FILE`: flies one map and says what happened; fails on a collision.
fn falsify_one(config: &Path, guidance: &str, filter: bool, map: &Path) -> anyhow::Result<bool> {
    let (env, params) = falsify_env(config, filter)?;
    let text =
        std::fs::read_to_string(map).with_context(|| format!("reading {}", map.display()))?;
    let flown = match learned_guidance(guidance)? {
        None => {
            train::falsify::fly_map_file(&text, env, 1, &mut policy::apf::ApfGuidance { params })
        }
        Some(mut g) => train::falsify::fly_map_file(&text, env, 1, &mut g),
    }
    .with_context(|| format!("flying {}", map.display()))?;
    println!(
        "{}: {} of 4 goals, smallest clearance {:.3} m, {}",
        map.display(),
        flown.goals,
        flown.min_clearance_m,
        match &flown.crash {
            Some((what, at)) => format!("collided with {what} at {at:.2?}"),
            None => "no collision".into(),
        }
    );
    Ok(!flown.collided)
}

/// The environment `sar falsify` flies in, and the APF parameters.
fn falsify_env(
    config: &Path,
    filter: bool,
) -> anyhow::Result<(train::env::EnvConfig, policy::apf::ApfParams)> {
    let tc = train::trainer::TrainConfig::from_file(config)?;
    let mut flight_config = Config::bundled()?;
    flight_config.safety.filter.enabled = filter;
    let env = train::env::EnvConfig {
        reward: train::reward::RewardKind::Distance { per_metre: 0.0 },
        moving_obstacles: 0,
        ..tc.env_config(&flight_config)
    };
    Ok((env, train::trainer::apf_params(&flight_config)))
}

/// `sar falsify`: the search, its report, the maps of the collisions it found.
fn falsify(
    config: &Path,
    guidance: &str,
    (budget, seed, filter): (u32, u64, bool),
    out: &Path,
    json: Option<&Path>,
) -> anyhow::Result<bool> {
    let (env, params) = falsify_env(config, filter)?;
    let policy = learned_guidance(guidance)?;
    let report = match &policy {
        None => train::falsify::search(
            env,
            budget,
            seed,
            2,
            || policy::apf::ApfGuidance { params },
            true,
        )?,
        Some(g) => train::falsify::search(env, budget, seed, 2, || g.clone(), true)?,
    };
    let filter_word = if filter { "on" } else { "off" };
    println!(
        "falsify {guidance}, filter {filter_word}: {} episodes ({} not flyable), {} collisions, smallest clearance {:.3} m",
        report.episodes,
        report.skipped,
        report.found.len(),
        report.min_clearance_m
    );
    for (f, n, c, m) in &report.by_feature {
        println!(
            "  {:<17} {n:>5} episodes, {c:>4} collisions, smallest clearance {m:.3} m",
            f.name()
        );
    }
    if !report.found.is_empty() {
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        for f in &report.found {
            let p = out.join(format!("{}.toml", f.world.name));
            let text = format!(
                "# guidance {guidance}, filter {filter_word}\n{}",
                f.map_file()
            );
            std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))?;
        }
        println!("maps of the collisions: {}", out.display());
    }
    if let Some(path) = json {
        let v = serde_json::json!({
            "guidance": guidance,
            "filter": filter,
            "episodes": report.episodes,
            "collisions": report.found.len(),
            "min_clearance_m": report.min_clearance_m,
            "by_feature": report.by_feature.iter().map(|(f, n, c, m)| serde_json::json!({
                "feature": f.name(), "episodes": n, "collisions": c, "min_clearance_m": m,
            })).collect::<Vec<_>>(),
            "found": report.found.iter().map(|f| f.world.name.clone()).collect::<Vec<_>>(),
        });
        std::fs::write(path, serde_json::to_string_pretty(&v)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(true)
}
