//! `sar validate`: score a guidance on the validation protocol.

use super::learned_guidance;
use anyhow::Context;
use flight::config::Config;
use std::path::{Path, PathBuf};

/// The command line of `sar validate`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Training configuration (its validation arena, episode settings and run count).
    #[arg(long, default_value = "train/config/train.toml")]
    config: PathBuf,
    /// `apf`, `trained` (the bundled actor), or a policy manifest path.
    #[arg(long, default_value = "apf")]
    guidance: String,
    /// Override the number of runs.
    #[arg(long)]
    runs: Option<u32>,
    /// Another arena (a map whose goals are the route) instead of the validation arena.
    #[arg(long, conflicts_with = "generated")]
    arena: Option<PathBuf>,
    /// Score on N generated arenas (`world::arena`, seeds SEED..SEED+N) instead.
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u32).range(1..=1000))]
    generated: Option<u32>,
    /// First seed of the generated arenas.
    #[arg(long, default_value_t = 1_000_000, requires = "generated")]
    seed: u64,
    /// Also write each generated arena as a map file into this directory.
    #[arg(long, value_name = "DIR", requires = "generated")]
    save_arenas: Option<PathBuf>,
    /// Generated arenas with overhangs: beams and tables too, under a ceiling
    /// (`world::arena::ArenaConfig::with_overhangs`; eight goals each).
    #[arg(long, requires = "generated")]
    overhangs: bool,
    /// Decide at this rate instead of the config's (the flight loop decides at 50 Hz);
    /// the time allowed per goal stays the same.
    #[arg(long)]
    decision_hz: Option<f64>,
    /// Moving obstacles in every run (team-mate-sized boxes flying about the arena at
    /// 0.2-0.6 m/s, `train::movers`); the protocol's arenas are static (0).
    #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u8).range(0..=8))]
    moving_obstacles: u8,
    /// Fly without the 3D safety filter (the planar rules only): the baseline that shows
    /// what the filter prevents. Never how a vehicle flies.
    #[arg(long)]
    no_filter: bool,
    /// Also write the score as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

/// Runs `sar validate`; false when the outcome is a failure (exit code 2).
///
/// # Errors
/// Bad input or a failed step, with its context.
pub fn run(args: Args) -> anyhow::Result<bool> {
    let Args {
        config,
        guidance,
        runs,
        arena,
        generated,
        seed,
        save_arenas,
        overhangs,
        decision_hz,
        moving_obstacles,
        no_filter,
        json,
    } = args;
    let arena_config = if overhangs {
        world::arena::ArenaConfig::with_overhangs()
    } else {
        world::arena::ArenaConfig::default()
    };
    let tc = train::trainer::TrainConfig::from_file(&config)?;
    let arenas = match generated {
        Some(n) => {
            let arenas: Vec<world::World> = (0..u64::from(n))
                .map(|k| world::arena::generate(seed.wrapping_add(k), &arena_config))
                .collect();
            if let Some(dir) = &save_arenas {
                std::fs::create_dir_all(dir)
                    .with_context(|| format!("creating {}", dir.display()))?;
                for w in &arenas {
                    let p = dir.join(format!("{}.toml", w.name));
                    std::fs::write(&p, w.to_toml())
                        .with_context(|| format!("writing {}", p.display()))?;
                }
            }
            arenas
        }
        None => vec![train::trainer::load_map(
            arena.as_deref().unwrap_or(&tc.run.validation_arena),
        )?],
    };
    validate(
        &tc,
        &guidance,
        (runs, decision_hz, !no_filter),
        usize::from(moving_obstacles),
        &arenas,
        json.as_deref(),
    )
}

/// Scores `guidance` on the protocol over `arenas`; prints each arena's score, the failures
/// by goal, and for generated arenas the failures by feature; writes the JSON.
fn validate(
    tc: &train::trainer::TrainConfig,
    guidance: &str,
    (runs, decision_hz, filter): (Option<u32>, Option<f64>, bool),
    moving_obstacles: usize,
    arenas: &[world::World],
    json: Option<&Path>,
) -> anyhow::Result<bool> {
    let mut flight_config = Config::bundled()?;
    flight_config.safety.filter.enabled = filter;
    let mut env = train::env::EnvConfig {
        reward: train::reward::RewardKind::Distance { per_metre: 0.0 },
        // The command line's, not the training config's: scores compare on the same arenas,
        // among the same movers (ones that never stop).
        moving_obstacles,
        mover_pause_s: 0.0,
        ..tc.env_config(&flight_config)
    };
    if let Some(hz) = decision_hz {
        anyhow::ensure!(
            hz.is_finite() && (1.0..=100.0).contains(&hz),
            "--decision-hz must be in [1, 100]"
        );
        env.max_steps = (f64::from(env.max_steps) * hz / env.decision_hz).round() as u32;
        env.decision_hz = hz;
    }
    let runs = runs.unwrap_or(tc.run.validation_runs);
    let policy = learned_guidance(guidance)?;
    let params = train::trainer::apf_params(&flight_config);
    let mut per_arena = Vec::with_capacity(arenas.len());
    let mut total = train::validate::Score::default();
    let mut by_feature: std::collections::BTreeMap<String, u32> = Default::default();
    let mut clearance_by_feature: std::collections::BTreeMap<String, f32> = Default::default();
    for w in arenas {
        let score = match &policy {
            None => {
                train::validate::protocol(w, env, runs, 2, || policy::apf::ApfGuidance { params })?
            }
            Some(g) => train::validate::protocol(w, env, runs, 2, || g.clone())?,
        };
        println!("{guidance} on {} ({runs} runs): {score}", w.name);
        let mut by_goal: std::collections::BTreeMap<(String, String), Vec<u64>> =
            Default::default();
        for (run, goal, outcome) in &score.failures {
            by_goal
                .entry((goal.clone(), format!("{outcome:?}")))
                .or_default()
                .push(*run);
            if let Some(f) = world::arena::Feature::of_goal(goal) {
                *by_feature.entry(f.name().to_string()).or_default() += 1;
            }
        }
        for ((goal, outcome), seeds) in by_goal {
            println!("  {outcome:<9} at {goal:<20} runs {seeds:?}");
        }
        for (goal, c) in &score.clearance_by_goal_m {
            if let Some(f) = world::arena::Feature::of_goal(goal) {
                let e = clearance_by_feature
                    .entry(f.name().to_string())
                    .or_insert(f32::INFINITY);
                *e = e.min(*c);
            }
        }
        let finite = |v: f32| v.is_finite().then_some(v);
        per_arena.push(serde_json::json!({
            "arena": w.name, "attempts": score.attempts, "goals": score.goals,
            "collisions": score.collisions, "timeouts": score.timeouts,
            "mean_goal_time_s": score.mean_goal_time_s,
            "min_clearance_m": finite(score.min_clearance_m),
            "clearance_by_goal_m": score.clearance_by_goal_m.iter()
                .map(|(g, c)| (g.clone(), serde_json::json!(finite(*c))))
                .collect::<serde_json::Map<_, _>>(),
        }));
        total.merge(&score);
    }
    if arenas.len() > 1 {
        println!(
            "{guidance} on {} arenas ({runs} runs each): {total}",
            arenas.len()
        );
        if !by_feature.is_empty() {
            println!("  failures by feature: {by_feature:?}");
        }
        if !clearance_by_feature.is_empty() {
            let c: Vec<String> = clearance_by_feature
                .iter()
                .map(|(f, c)| format!("{f} {c:.2} m"))
                .collect();
            println!("  min clearance by feature: {}", c.join(", "));
        }
    }
    if let Some(p) = json {
        let names: Vec<&str> = arenas.iter().map(|w| w.name.as_str()).collect();
        let v = serde_json::json!({
            "guidance": guidance, "arena": names.join(","), "runs": runs,
            "attempts": total.attempts, "goals": total.goals,
            "collisions": total.collisions, "timeouts": total.timeouts,
            "mean_goal_time_s": total.mean_goal_time_s,
            "min_clearance_m": total.min_clearance_m.is_finite().then_some(total.min_clearance_m),
            "arenas": per_arena, "failures_by_feature": by_feature,
            "min_clearance_by_feature_m": clearance_by_feature,
        });
        std::fs::write(p, v.to_string()).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(true)
}
