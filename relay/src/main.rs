//! `relay`: one vehicle's sensor services between iceoryx2 and Zenoh (docs/hil_bench.md).
//!
//! `relay out` on the host whose drivers (or SITL) publish, `relay in` on the flight
//! process's host; one side listens, the other connects. Runs until SIGINT or SIGTERM, then
//! prints each stream's counts and latencies (and writes them as JSON with `--stats-json`).

use anyhow::Context;
use clap::{Parser, Subcommand};
use relay::link::{Key, LinkConfig};
use relay::stats::{StreamCounts, StreamSummary};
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
    /// Vehicle system id: its services `sar/v{id}/...` are carried, and no others.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u8).range(1..=254))]
    system_id: u8,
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

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let (outbound, args) = match cli.direction {
        Direction::Out(a) => (true, a),
        Direction::In(a) => (false, a),
    };
    if args.listen.is_empty() && args.connect.is_empty() {
        anyhow::bail!("give --listen or --connect (tcp/ADDRESS:PORT): the relay names its link");
    }
    let key = args.key.as_deref().map(Key::from_file).transpose()?;
    let link = LinkConfig {
        listen: args.listen.clone(),
        connect: args.connect.clone(),
        key,
    };
    let session = link.open().context("opening the Zenoh session")?;
    let stop = Arc::new(AtomicBool::new(false));
    let id = args.system_id;
    let worker = {
        let stop = stop.clone();
        let session = session.clone();
        std::thread::Builder::new()
            .name("relay".into())
            .spawn(move || {
                if outbound {
                    relay::outbound::run(id, &session, &stop).map(|c| (c, 0))
                } else {
                    relay::inbound::run(id, &session, &stop)
                }
            })
            .context("starting the relay thread")?
    };
    eprintln!(
        "relay {}: vehicle {id}, listen {:?}, connect {:?}{}; SIGINT or SIGTERM stops",
        if outbound {
            "out (iceoryx2 -> zenoh)"
        } else {
            "in (zenoh -> iceoryx2)"
        },
        args.listen,
        args.connect,
        if link.key.is_some() {
            ", authenticated"
        } else {
            ""
        },
    );
    wait_for_stop(&worker)?;
    stop.store(true, Ordering::Relaxed);
    let (counts, stray) = worker
        .join()
        .map_err(|_| anyhow::anyhow!("the relay thread panicked"))??;
    report(&counts, stray, args.stats_json.as_deref())
}

/// Blocks until SIGINT or SIGTERM, or until the relay thread ends by itself (an error).
fn wait_for_stop<T>(worker: &std::thread::JoinHandle<T>) -> anyhow::Result<()> {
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
                _ = tick.tick() => if worker.is_finished() { break },
            }
        }
        Ok(())
    })
}

fn report(
    counts: &[StreamCounts],
    stray: u64,
    json: Option<&std::path::Path>,
) -> anyhow::Result<()> {
    let summaries: Vec<StreamSummary> = counts.iter().map(StreamCounts::summary).collect();
    for s in &summaries {
        println!("{s}");
    }
    if stray > 0 {
        println!("{stray} samples on keys that are none of this vehicle's streams: dropped");
    }
    if let Some(path) = json {
        let text = serde_json::to_string_pretty(&serde_json::json!({
            "streams": summaries,
            "stray": stray,
        }))?;
        std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
