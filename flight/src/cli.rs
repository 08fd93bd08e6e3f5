//! The command line of a flight, shared by the onboard binary (`flight run`) and the launcher
//! (`sar mission`): one set of options, one way to load and check them, one report.

use crate::config::Config;
use crate::onboard::FlightSummary;
use anyhow::Context;
use std::path::{Path, PathBuf};
use world::World;

/// The options of a flight, shared by `flight run` and the launcher's `sar mission`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct FlyArgs {
    /// Configuration file (TOML); the bundled one when omitted.
    #[arg(short, long)]
    pub config: Option<PathBuf>,
    /// Map with the mission's goals; overrides the config's `mission.map`.
    #[arg(short, long)]
    pub map: Option<PathBuf>,
    /// Directory of the MCAP log; overrides the config's `log.dir`.
    #[arg(long)]
    pub log_dir: Option<PathBuf>,
    /// Also write the flight summary as JSON to this file.
    #[arg(long)]
    pub summary_json: Option<PathBuf>,
    /// Vehicle system id (PX4 instance + 1); overrides the config (and its default URL).
    #[arg(long)]
    pub system_id: Option<u8>,
    /// Guidance: `apf`, `trained` (the bundled trained actor), or `policy` (with --policy, or
    /// the config's `guidance.manifest`).
    #[arg(long, value_parser = ["trained", "apf", "policy"])]
    pub guidance: Option<String>,
    /// Fly a learned policy from this manifest (implies --guidance policy).
    #[arg(long, value_name = "MANIFEST")]
    pub policy: Option<PathBuf>,
    /// Team mission: take legs from the allocation server at this address (`team server`)
    /// instead of flying the map's goals.
    #[arg(long, value_name = "ADDR")]
    pub team_server: Option<std::net::SocketAddr>,
    /// MAVLink 2 signing key file for the team link (64 hex digits, mode 600); overrides the
    /// config's `team.key_file` (README "Signing").
    #[arg(long, value_name = "FILE")]
    pub team_key: Option<PathBuf>,
    /// Set the autopilot's estimator origin at connect (`LAT,LON,ALT`, degrees and metres);
    /// overrides the config's `vision.global_origin`. EKF2 on vision alone needs one
    /// (PX4 SIH's home: 47.397742,8.545594,489.4).
    #[arg(long, value_name = "LAT,LON,ALT", value_parser = parse_origin)]
    pub global_origin: Option<[f64; 3]>,
    /// Who flies the take-off: `autopilot` (AUTO.TAKEOFF) or `offboard` (the loop climbs
    /// holding the start point); overrides the config's `mission.takeoff`.
    #[arg(long, value_parser = ["autopilot", "offboard"])]
    pub takeoff: Option<String>,
    /// Also serve the flight live over the Foxglove WebSocket protocol (Foxglove: Open
    /// connection, `ws://ADDR`), on loopback unless told otherwise.
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = "127.0.0.1:8765")]
    pub live: Option<std::net::SocketAddr>,
}

/// Parses `LAT,LON,ALT` (degrees, degrees, metres), in range.
///
/// # Errors
/// Not three numbers, or out of range.
pub fn parse_origin(s: &str) -> Result<[f64; 3], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>().map_err(|e| format!("`{x}`: {e}")))
        .collect::<Result<_, _>>()?;
    match v.as_slice() {
        &[lat, lon, alt]
            if lat.abs() < 89.0 && lon.abs() <= 180.0 && alt.is_finite() && alt.abs() < 1e4 =>
        {
            Ok([lat, lon, alt])
        }
        _ => Err("expected LAT,LON,ALT in range (degrees, degrees, metres)".into()),
    }
}

/// The configuration and map that `fly` asks for: the config file (or the bundled one) with
/// the command line's overrides applied, checked.
///
/// # Errors
/// A config or map that does not load, or options that conflict.
pub fn load(fly: &FlyArgs) -> anyhow::Result<(Config, World)> {
    let mut config = match &fly.config {
        Some(p) => Config::from_file(p)?,
        None => Config::bundled()?,
    };
    if let Some(m) = &fly.map {
        config.mission.map = Some(m.clone());
    }
    if let Some(d) = &fly.log_dir {
        config.log_dir = d.clone();
    }
    match (fly.guidance.as_deref(), &fly.policy) {
        (Some("apf"), Some(_)) => anyhow::bail!("--policy conflicts with --guidance apf"),
        (Some("trained"), Some(_)) => anyhow::bail!("--policy conflicts with --guidance trained"),
        (Some("apf"), None) => {
            config.guidance = crate::config::GuidanceKind::Apf {
                repulse_within_m: config.apf_repulse_within_m,
            }
        }
        (Some("trained"), None) => config.guidance = crate::config::GuidanceKind::Trained,
        (_, Some(p)) => {
            config.guidance = crate::config::GuidanceKind::Policy {
                manifest: p.clone(),
            }
        }
        (Some(_), None) => anyhow::ensure!(
            matches!(config.guidance, crate::config::GuidanceKind::Policy { .. }),
            "--guidance policy needs --policy MANIFEST (or guidance.manifest in the config)"
        ),
        (None, None) => {}
    }
    match fly.takeoff.as_deref() {
        Some("offboard") => config.mission.takeoff = crate::config::TakeoffKind::Offboard,
        Some(_) => config.mission.takeoff = crate::config::TakeoffKind::Autopilot,
        None => {}
    }
    if let Some(o) = fly.global_origin {
        config.vision.global_origin = Some(o);
    }
    config.live = fly.live;
    if let Some(k) = &fly.team_key {
        config.team_key_file = Some(k.clone());
    }
    if let Some(id) = fly.system_id {
        anyhow::ensure!(id > 0, "--system-id: 0 is the broadcast id");
        config.system_id = id;
        config.mavlink_url = format!("udpin:127.0.0.1:{}", 14540 + u16::from(id - 1));
    }
    let world = match &config.mission.map {
        Some(p) => World::from_file(p)?,
        None => World::default_arena(),
    };
    Ok((config, world))
}

/// Flies `config` on a fresh tokio runtime (the MAVLink tasks and the supervisor) and returns
/// the summary when the vehicle is down.
///
/// # Errors
/// What [`crate::onboard::fly`] returns, or a runtime that does not start.
pub fn fly(
    config: Config,
    world: World,
    team_server: Option<std::net::SocketAddr>,
) -> anyhow::Result<FlightSummary> {
    // One thread for all MAVLink tasks and the supervisor: they wait on sockets and timers,
    // and a second worker only adds cross-thread wake-ups (CPU on a Jetson for nothing).
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("async runtime")?;
    rt.block_on(crate::onboard::fly(config, world, 0, team_server))
}

/// Prints the summary and `extra` (what the caller measured beside it), writes the summary JSON
/// with `extra_json`'s fields added; true when the mission succeeded.
///
/// # Errors
/// The summary JSON cannot be written.
pub fn report(
    summary: &FlightSummary,
    extra: &str,
    extra_json: serde_json::Map<String, serde_json::Value>,
    summary_json: Option<&Path>,
) -> anyhow::Result<bool> {
    print!("{}{extra}", summary.render());
    let mut json = summary.to_json();
    if let Some(obj) = json.as_object_mut() {
        obj.extend(extra_json);
    }
    println!();
    if let Some(p) = summary_json {
        std::fs::write(p, json.to_string()).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(summary.success())
}
