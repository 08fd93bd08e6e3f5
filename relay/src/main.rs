//! `relay`: one vehicle's sensor services between iceoryx2 and Zenoh (docs/hil_bench.md).
//!
//! `relay out` on the host whose drivers (or SITL) publish, `relay in` on the flight
//! process's host; one side listens, the other connects. Runs until SIGINT or SIGTERM, then
//! prints each stream's counts and latencies (and writes them as JSON with `--stats-json`).

use anyhow::Context;
use clap::{Parser, Subcommand};
use relay::link::{Key, LinkConfig};
use relay::stats::{StreamCounts, StreamSummary};
use relay::StreamSet;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

#[derive(Debug, Parser)]
#[command(
    name = "relay",
    version,
    about = "Carry one vehicle's sensor streams between iceoryx2 and Zenoh"
)]
struct Cli {
    #[command(subcommand)]
    direction: Direction,
}

#[derive(Debug, Subcommand)]
enum Direction {
    /// iceoryx2 to Zenoh: on the host whose drivers or SITL publish (the desk).
    Out(Args),
    /// Zenoh to iceoryx2: on the host where the flight process runs (the vehicle).
    In(Args),
}

#[derive(Debug, clap::Args)]
struct Args {
    /// Vehicle system ids, comma-separated: their services `sar/v{id}/...` are carried, and
    /// no others.
    #[arg(long, default_value = "1", value_delimiter = ',',
          value_parser = clap::value_parser!(u8).range(1..=254))]
    system_id: Vec<u8>,
    /// What this direction carries: `sensors` (the six), `status`, `none`, or stream names,
    /// comma-separated.
    #[arg(long, default_value = "sensors", value_parser = parse_streams)]
    streams: StreamSet,
    /// What the relay carries the other way at the same time: `status` on the vehicle (`in`)
    /// and on the desk or ground station (`out`) lets the ground see each vehicle.
    #[arg(long, default_value = "none", value_parser = parse_streams)]
    back: StreamSet,
    /// Listen on this endpoint (`tcp/ADDRESS:PORT`); repeatable.
    #[arg(long)]
    listen: Vec<String>,
    /// Connect to this endpoint (`tcp/ADDRESS:PORT`), retrying until it answers; repeatable.
    #[arg(long)]
    connect: Vec<String>,
    /// Key file, one line `user:password`, mode 600, the same on both ends: a peer without
    /// it is refused at the handshake.
    #[arg(long)]
    key: Option<PathBuf>,
    /// Also write the counts and latencies as JSON here when stopped.
    #[arg(long)]
    stats_json: Option<PathBuf>,
}

fn parse_streams(text: &str) -> Result<StreamSet, String> {
    StreamSet::parse(text).map_err(|e| e.to_string())
}

/// One direction of one vehicle: a thread.
struct Worker {
    system_id: u8,
    outbound: bool,
    thread: std::thread::JoinHandle<Result<(Vec<StreamCounts>, u64), relay::RelayError>>,
}

/// One stream's figures with whose and which way they are.
#[derive(serde::Serialize)]
struct Report {
    vehicle: u8,
    direction: &'static str,
    #[serde(flatten)]
    summary: StreamSummary,
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let (outbound, args) = match cli.direction {
        Direction::Out(a) => (true, a),
        Direction::In(a) => (false, a),
    };
    if args.listen.is_empty() && args.connect.is_empty() {
        anyhow::bail!("give --listen or --connect (tcp/ADDRESS:PORT): the relay names its link");
    }
    if args.streams.iter().any(|s| args.back.contains(s)) {
        anyhow::bail!("a stream cannot go both ways: --streams and --back overlap");
    }
    let key = args.key.as_deref().map(Key::from_file).transpose()?;
    let link = LinkConfig {
        listen: args.listen.clone(),
        connect: args.connect.clone(),
        key,
    };
    let session = link.open().context("opening the Zenoh session")?;
    let stop = Arc::new(AtomicBool::new(false));
    let mut ids = args.system_id.clone();
    ids.sort_unstable();
    ids.dedup();
    let mut workers = Vec::new();
    for &id in &ids {
        for (out, which) in [(outbound, args.streams), (!outbound, args.back)] {
            if which.is_empty() {
                continue;
            }
            let (stop, session) = (stop.clone(), session.clone());
            let thread = std::thread::Builder::new()
                .name(format!("relay v{id} {}", if out { "out" } else { "in" }))
                .spawn(move || {
                    if out {
                        relay::outbound::run(id, which, &session, &stop).map(|c| (c, 0))
                    } else {
                        relay::inbound::run(id, which, &session, &stop)
                    }
                })
                .context("starting a relay thread")?;
            workers.push(Worker {
                system_id: id,
                outbound: out,
                thread,
            });
        }
    }
    let names = |w: StreamSet| w.iter().map(|s| s.name()).collect::<Vec<_>>().join(",");
    eprintln!(
        "relay {}: vehicles {ids:?}, {} {}{}, listen {:?}, connect {:?}{}; SIGINT or SIGTERM stops",
        if outbound {
            "out (iceoryx2 -> zenoh)"
        } else {
            "in (zenoh -> iceoryx2)"
        },
        names(args.streams),
        if outbound { "out" } else { "in" },
        if args.back.is_empty() {
            String::new()
        } else {
            format!(", {} back", names(args.back))
        },
        args.listen,
        args.connect,
        if link.key.is_some() {
            ", authenticated"
        } else {
            ""
        },
    );
    wait_for_stop(&workers)?;
    stop.store(true, Ordering::Relaxed);
    let mut reports = Vec::new();
    let mut stray = 0;
    for w in workers {
        let (counts, s) = w
            .thread
            .join()
            .map_err(|_| anyhow::anyhow!("a relay thread panicked"))??;
        stray += s;
        reports.extend(counts.iter().map(|c| Report {
            vehicle: w.system_id,
            direction: if w.outbound { "out" } else { "in" },
            summary: c.summary(),
        }));
    }
    report(&reports, stray, args.stats_json.as_deref())
}

/// Blocks until SIGINT or SIGTERM, or until a relay thread ends by itself (an error).
fn wait_for_stop(workers: &[Worker]) -> anyhow::Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("signal runtime")?;
    rt.block_on(async {
        use tokio::signal::unix::{signal, SignalKind};
        let mut term = signal(SignalKind::terminate()).context("SIGTERM handler")?;
        let mut int = signal(SignalKind::interrupt()).context("SIGINT handler")?;
        let mut tick = tokio::time::interval(std::time::Duration::from_millis(200));
        loop {
            tokio::select! {
                _ = term.recv() => break,
                _ = int.recv() => break,
                _ = tick.tick() => if workers.iter().any(|w| w.thread.is_finished()) { break },
            }
        }
        Ok(())
    })
}

fn report(reports: &[Report], stray: u64, json: Option<&std::path::Path>) -> anyhow::Result<()> {
    let many = reports.iter().any(|r| r.vehicle != reports[0].vehicle);
    for r in reports {
        if many {
            println!("v{} {:<3} {}", r.vehicle, r.direction, r.summary);
        } else {
            println!("{:<3} {}", r.direction, r.summary);
        }
    }
    if stray > 0 {
        println!("{stray} samples on keys that are none of the carried streams: dropped");
    }
    if let Some(path) = json {
        let text = serde_json::to_string_pretty(&serde_json::json!({
            "streams": reports,
            "stray": stray,
        }))?;
        std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
