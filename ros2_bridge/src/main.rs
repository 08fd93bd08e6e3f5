//! `ros2-bridge`: ROS 2 sensor topics into the vehicle's iceoryx2 services, and the flight
//! process's state out as ROS 2 topics (README "Real sensors").

use anyhow::Context;
use clap::Parser;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// ROS 2 sensor topics (DDS, no ROS installation) into the vehicle's sensor services.
#[derive(Debug, Parser)]
#[command(name = "ros2-bridge", version, about)]
struct Cli {
    /// The bridge's configuration (ros2_bridge/config/example.toml).
    #[arg(long)]
    config: PathBuf,
    /// Also write the counts as JSON here when stopped.
    #[arg(long)]
    stats_json: Option<PathBuf>,
    /// Play this rosbag2 recording (MCAP storage, CDR) into the services instead of reading
    /// DDS; the configuration's topics say which stream each feeds. Ends with the recording.
    #[arg(long, value_name = "BAG.mcap")]
    play: Option<PathBuf>,
    /// With --play: times the recorded rate.
    #[arg(long, default_value_t = 1.0, requires = "play")]
    speed: f64,
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    let config = ros2_bridge::config::Config::from_file(&cli.config)?;
    let stop = Arc::new(AtomicBool::new(false));
    let worker = {
        let (stop, config, bag, speed) =
            (stop.clone(), config.clone(), cli.play.clone(), cli.speed);
        std::thread::Builder::new()
            .name("ros2-bridge".into())
            .spawn(move || -> anyhow::Result<(ros2_bridge::inputs::Counts, Option<ros2_bridge::play::Played>)> {
                match bag {
                    Some(b) => {
                        let p = ros2_bridge::play::play(&config, &b, speed, &stop)?;
                        Ok((p.counts.clone(), Some(p)))
                    }
                    None => Ok((ros2_bridge::bridge::run(&config, &stop)?, None)),
                }
            })
            .context("bridge thread")?
    };
    match &cli.play {
        Some(b) => eprintln!(
            "ros2-bridge: playing {} at {}x -> sar/v{}/...; SIGINT or SIGTERM stops",
            b.display(),
            cli.speed,
            config.system_id
        ),
        None => eprintln!(
            "ros2-bridge: DDS domain {} -> sar/v{}/...; SIGINT or SIGTERM stops",
            config.domain_id, config.system_id
        ),
    }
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
        anyhow::Ok(())
    })?;
    stop.store(true, Ordering::Relaxed);
    let (counts, played) = worker
        .join()
        .map_err(|_| anyhow::anyhow!("the bridge thread panicked"))??;
    if let Some(p) = &played {
        println!(
            "played {:.1} s of recording in {:.1} s; other topics {:?}",
            p.recorded_s, p.played_s, p.other_topics
        );
    }
    for (name, c) in &counts.streams {
        let q = |v: &[u32]| {
            ros2_bridge::inputs::StreamCounts::quantiles(v)
                .map_or("-".to_string(), |(m, p)| format!("{m} us / {p} us"))
        };
        println!(
            "{name:<14} received {:>7}  published {:>7}  undecodable {}  refused {:?}  handling median/p99 {}  age {}",
            c.received,
            c.published,
            c.undecodable,
            c.refused,
            q(&c.handling_us),
            q(&c.age_us)
        );
    }
    if counts.sensors_out > 0 || counts.state_out > 0 {
        println!(
            "out: {} sensor samples, {} statuses",
            counts.sensors_out, counts.state_out
        );
    }
    if let Some(o) = counts.clock_offset_ns {
        println!("clock: monotonic - ROS time = {:.6} s", o as f64 / 1e9);
    }
    if let Some(p) = &cli.stats_json {
        let mut v = match &played {
            Some(p) => serde_json::to_value(p)?,
            None => serde_json::to_value(&counts)?,
        };
        for (name, c) in &counts.streams {
            let q = ros2_bridge::inputs::StreamCounts::quantiles;
            v["streams"][name]["handling_us"] = serde_json::json!(q(&c.handling_us));
            v["streams"][name]["age_us"] = serde_json::json!(q(&c.age_us));
        }
        std::fs::write(p, serde_json::to_string_pretty(&v)?)
            .with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}
