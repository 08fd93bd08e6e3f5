//! `team server`: the allocation server.

use super::load_gat;
use anyhow::Context;
use std::path::PathBuf;
use team_link::graph::{GraphConfig, WaypointGraph};
use world::World;

/// The command line of `team server`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Layout (a map file); the bundled arena when omitted.
    #[arg(long)]
    map: Option<PathBuf>,
    /// Address to listen on.
    #[arg(long, default_value = "127.0.0.1:14700")]
    listen: std::net::SocketAddr,
    /// Vehicle system ids, one per start pose of the map, in order.
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    vehicles: Vec<u8>,
    /// Allocator: greedy, auction, matching, plan (the exact solver's plan, step by step),
    /// insertion (the classical planner's plan, for layouts too large for exact), gat
    /// (the learned graph-attention allocator, deciding at each request) or gat-plan (the
    /// best of the learned allocator's own run and 128 sampled ones, planned at start).
    #[arg(long, default_value = "plan", value_parser = ["greedy", "auction", "matching", "plan", "insertion", "gat", "gat-plan"])]
    allocator: String,
    /// The learned allocator's manifest (with `--allocator gat` or `gat-plan`); the bundled one when
    /// omitted.
    #[arg(long, value_name = "MANIFEST")]
    gat: Option<PathBuf>,
    /// Seconds of silence after which a vehicle has failed.
    #[arg(long, default_value_t = 3.0)]
    silence_s: f64,
    /// Synchronised delivery: each vehicle ends hovering over its start pad (its delivery
    /// point) and all land together when all are there.
    #[arg(long)]
    sync_landing: bool,
    /// A way home that would pass this close to another vehicle's active leg waits,
    /// metres (legs to tasks never wait); 0 issues every leg at once.
    #[arg(long, default_value_t = 1.0)]
    separation_m: f64,
    /// MAVLink 2 signing key file (64 hex digits, mode 600): sign everything sent, refuse
    /// unsigned, wrongly signed and replayed frames (README "Signing").
    #[arg(long, value_name = "FILE")]
    key: Option<PathBuf>,
}

/// Runs `team server`.
///
/// # Errors
/// Bad input or a failed step, with its context.
pub fn run(args: Args) -> anyhow::Result<()> {
    let Args {
        map,
        listen,
        vehicles,
        allocator,
        gat,
        silence_s,
        sync_landing,
        separation_m,
        key,
    } = args;
    // Refused before anything starts: a key others can read is no secret.
    let signing = key
        .as_deref()
        .map(mavlink_bridge::signing::SigningKey::from_file)
        .transpose()?;
    let world = match &map {
        Some(p) => World::from_file(p)?,
        None => World::default_arena(),
    };
    let g = WaypointGraph::from_world(&world, &GraphConfig::default(), 1.5)
        .with_context(|| format!("waypoint graph of `{}`", world.name))?;
    let starts = g.starts();
    anyhow::ensure!(
        vehicles.len() <= starts.len() && !vehicles.is_empty(),
        "--vehicles: {} given, the map has {} start poses",
        vehicles.len(),
        starts.len()
    );
    anyhow::ensure!(
        silence_s.is_finite() && silence_s > 0.0,
        "--silence-s must be positive"
    );
    anyhow::ensure!(
        separation_m.is_finite() && (0.0..=10.0).contains(&separation_m),
        "--separation-m must be in [0, 10]"
    );
    let starts = starts[..vehicles.len()].to_vec();
    let alloc: Box<dyn team::alloc::Allocator + Send> = match allocator.as_str() {
        "greedy" => Box::new(team::alloc::Greedy),
        "auction" => Box::new(team::alloc::Auction),
        "matching" => Box::new(team::alloc::Matching),
        "insertion" => Box::new(team::alloc::Planned::insertion(&g, &starts, &g.tasks())),
        "gat" => Box::new(load_gat(gat.as_deref())?),
        "gat-plan" => Box::new(team::alloc::Planned::gat(
            &mut load_gat(gat.as_deref())?,
            &g,
            &starts,
            &g.tasks(),
            team::gat::PLAN_SAMPLES,
        )),
        _ => Box::new(
            team::alloc::Planned::new(&g, &starts, &g.tasks())
                .context("--allocator plan (use greedy, auction or matching)")?,
        ),
    };
    let dispatcher = team::dispatch::Dispatcher::new(g, starts, alloc, separation_m)
        .with_sync_landing(sync_landing);
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("async runtime")?;
    rt.block_on(async {
        let sock = tokio::net::UdpSocket::bind(listen)
            .await
            .with_context(|| format!("cannot listen on {listen}"))?;
        eprintln!("team: allocation server on {listen}, vehicles {vehicles:?}");
        let config = team::server::ServerConfig {
            vehicles,
            silence_timeout: std::time::Duration::from_secs_f64(silence_s),
            startup_grace: std::time::Duration::from_secs(30),
            signing,
        };
        let t0 = std::time::Instant::now();
        let mut refused = 0u64;
        team::server::serve(sock, dispatcher, config, |e| {
            // A flood of forged frames must not flood the log: the first ten refusals
            // and every hundredth after them.
            if matches!(e, team::server::ServerEvent::Refused(..)) {
                refused += 1;
                if refused > 10 && !refused.is_multiple_of(100) {
                    return;
                }
            }
            eprintln!("team: t={:.1} s {e:?}", t0.elapsed().as_secs_f64())
        })
        .await?;
        anyhow::Ok(())
    })?;

    Ok(())
}
