//! `sar team-copy`: one guidance copied to every vehicle of a team, in lockstep.

use super::learned_guidance;
use anyhow::Context;
use flight::config::Config;
use std::path::{Path, PathBuf};

/// The command line of `sar team-copy`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Training configuration (episode settings).
    #[arg(long, default_value = "train/config/train.toml")]
    config: PathBuf,
    /// `apf`, `trained` (the bundled actor), or a policy manifest path.
    #[arg(long, default_value = "apf")]
    guidance: String,
    /// Episodes (layouts SEED..SEED+N).
    #[arg(long, default_value_t = 50, value_parser = clap::value_parser!(u64).range(1..=10000))]
    episodes: u64,
    /// First layout seed (neither training nor checkpoint selection draws team layouts).
    #[arg(long, default_value_t = 5_000_000)]
    seed: u64,
    /// Vehicles (and tasks) per layout.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u8).range(2..=8))]
    vehicles: u8,
    /// The dispatcher's separation, metres, as `team server` uses it (a way home that would
    /// pass this close to another vehicle's active leg waits; legs to tasks never do); 0
    /// lets every way home go at once too (the swarm paper's test: only the guidance keeps
    /// them apart).
    #[arg(long, default_value_t = 1.0)]
    separation_m: f64,
    /// Also write every episode and the totals as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Also draw plan views (PNG and SVG) into this directory: the first two episodes and
    /// every one with a crash or a missed priority task.
    #[arg(long, value_name = "DIR")]
    plots: Option<PathBuf>,
    /// Also write each episode's layout as a map file into this directory (to fly it with
    /// `sar sitl --vehicles N` and the flight processes: `scripts/team_mission.sh`).
    #[arg(long, value_name = "DIR")]
    save_layouts: Option<PathBuf>,
}

/// Runs `sar team-copy`; false when the outcome is a failure (exit code 2).
///
/// # Errors
/// Bad input or a failed step, with its context.
pub fn run(args: Args) -> anyhow::Result<bool> {
    let Args {
        config,
        guidance,
        episodes,
        seed,
        vehicles,
        separation_m,
        json,
        plots,
        save_layouts,
    } = args;
    team_copy(
        &config,
        &guidance,
        (episodes, seed, vehicles, separation_m),
        json.as_deref(),
        (plots.as_deref(), save_layouts.as_deref()),
    )
}

/// `sar team-copy`: flies the episodes, prints the totals, writes the JSON.
fn team_copy(
    config: &Path,
    guidance: &str,
    (episodes, seed, vehicles, separation_m): (u64, u64, u8, f64),
    json: Option<&Path>,
    (plots, save_layouts): (Option<&Path>, Option<&Path>),
) -> anyhow::Result<bool> {
    let tc = train::trainer::TrainConfig::from_file(config)?;
    let flight_config = Config::bundled()?;
    let env = train::env::EnvConfig {
        reward: train::reward::RewardKind::Distance { per_metre: 0.0 },
        ..tc.env_config(&flight_config)
    };
    anyhow::ensure!(
        separation_m.is_finite() && (0.0..=10.0).contains(&separation_m),
        "--separation-m must be in [0, 10]"
    );
    let cfg = train::team_copy::TeamCopyConfig {
        vehicles: usize::from(vehicles),
        separation_m,
        ..Default::default()
    };
    if let Some(dir) = save_layouts {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        for k in 0..episodes {
            let w = train::team_copy::layout(seed + k, usize::from(vehicles))?;
            let p = dir.join(format!("layout_{}.toml", seed + k));
            std::fs::write(&p, w.to_toml()).with_context(|| format!("writing {}", p.display()))?;
        }
    }
    let policy = learned_guidance(guidance)?;
    let params = train::trainer::apf_params(&flight_config);
    let all = match &policy {
        None => train::team_copy::evaluate(
            seed,
            episodes,
            env,
            cfg,
            2,
            || policy::apf::ApfGuidance { params },
            true,
        )?,
        Some(g) => train::team_copy::evaluate(seed, episodes, env, cfg, 2, || g.clone(), true)?,
    };
    let score = train::team_copy::TeamScore::of(&all);
    println!(
        "{guidance}, {vehicles} vehicles, layouts {seed}..{}: {score}",
        seed + episodes
    );
    for e in all
        .iter()
        .filter(|e| !e.priority_reached || e.collisions > 0)
    {
        println!(
            "  layout {}: {}/{} tasks, priority {}, crashes (vehicle, s, nearest team-mate m) {:?}, failure {:?}",
            e.seed, e.tasks_reached, vehicles, e.priority_reached, e.crashes, e.failed
        );
    }
    if let Some(dir) = plots {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        for e in all
            .iter()
            .filter(|e| e.seed < seed + 2 || e.collisions > 0 || !e.priority_reached)
        {
            let world = train::team_copy::layout(e.seed, usize::from(vehicles))?;
            let names: Vec<String> = (0..e.tracks.len())
                .map(|v| format!("vehicle {v}"))
                .collect();
            let tracks: Vec<(&str, &[[f32; 3]])> = names
                .iter()
                .zip(&e.tracks)
                .map(|(n, t)| (n.as_str(), t.as_slice()))
                .collect();
            let title = format!(
                "{guidance}, layout {}: {}/{vehicles} tasks, {} crashed{}",
                e.seed,
                e.tasks_reached,
                e.collisions,
                e.failed
                    .map(|(v, t)| format!(", vehicle {v} failed at {t:.1} s"))
                    .unwrap_or_default()
            );
            let fig = plots::plan_view_tracks(&world, &tracks, &title)?;
            let (png, _) = fig.write(&dir.join(format!("team_{}", e.seed)))?;
            println!("  {}", png.display());
        }
    }
    if let Some(p) = json {
        let eps: Vec<serde_json::Value> = all
            .iter()
            .map(|e| {
                serde_json::json!({
                    "seed": e.seed, "failed": e.failed.map(|(v, t)| serde_json::json!({"vehicle": v, "at_s": t})),
                    "priority_reached": e.priority_reached, "all_reached": e.all_reached,
                    "tasks_reached": e.tasks_reached, "collisions": e.collisions,
                    "retasked": e.retasked, "time_s": e.time_s,
                    "crashes": e.crashes.iter().map(|c| serde_json::json!({"vehicle": c.0, "at_s": c.1, "nearest_mate_m": c.2})).collect::<Vec<_>>(),
                    "tracks_ned_m": e.tracks,
                })
            })
            .collect();
        let v = serde_json::json!({
            "guidance": guidance, "vehicles": vehicles, "first_seed": seed, "separation_m": separation_m,
            "episodes": score.episodes, "with_failure": score.with_failure,
            "priority_reached": score.priority_reached, "all_reached": score.all_reached,
            "priority_reached_with_failure": score.priority_reached_with_failure,
            "all_reached_with_failure": score.all_reached_with_failure,
            "collisions": score.collisions, "mean_all_time_s": score.mean_all_time_s,
            "per_episode": eps,
        });
        std::fs::write(p, v.to_string()).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(true)
}
