//! Command-line options of the stand-in, shared by the `sitl` binary and `sar sitl`.

use crate::runner::{start, SitlOptions};
use crate::sensors::SensorConfig;
use crate::sim::SimConfig;
use anyhow::Context;
use std::path::PathBuf;
use world::World;

/// Options of a stand-in vehicle run.
#[derive(Debug, Clone, clap::Args)]
pub struct SitlArgs {
    /// PX4 SITL instance: ports shift by this number, system id is instance + 1.
    #[arg(short, long, default_value_t = 0)]
    pub instance: u8,
    /// Map file (TOML); the bundled SAR arena when omitted.
    #[arg(short, long)]
    pub map: Option<PathBuf>,
    /// Index of the map's start pose.
    #[arg(long, default_value_t = 0)]
    pub start: usize,
    /// Simulated seconds per wall-clock second.
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    /// Do not publish simulated sensors over iceoryx2.
    #[arg(long)]
    pub no_sensors: bool,
    /// Seed of the sensor noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Fault injection: the sensor publishers die at this simulated time, seconds.
    #[arg(long, value_name = "SECONDS")]
    pub kill_sensors_at: Option<f64>,
    /// Fault injection: the killed sensor publishers come back this long after, seconds.
    #[arg(long, value_name = "SECONDS", requires = "kill_sensors_at")]
    pub restart_sensors_after: Option<f64>,
    /// Fault injection: STREAM publishes nothing from FROM_S for FOR_S simulated seconds
    /// (`scan:25:0.5`; streams: imu, scan, depth_forward, depth_down, slam_pose, depth_up). Repeatable.
    #[arg(long, value_name = "STREAM:FROM_S:FOR_S")]
    pub stall: Vec<crate::faults::Stall>,
    /// Vehicles in the world: instance i + k and start pose `start` + k for vehicle k, each
    /// with its own ports, system id and sensor services; each sees the others.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u8).range(1..=8))]
    pub vehicles: u8,
    /// Write ground truth (position, surface height below, SLAM z error) to this CSV file,
    /// stamped on the sensors' clock (the first vehicle's).
    #[arg(long, value_name = "CSV")]
    pub truth_log: Option<PathBuf>,
    /// Follow an autopilot instead of flying the built-in model: its ground truth
    /// (HIL_STATE_QUATERNION, as PX4 SIH sends on its display link) arrives on this link
    /// (`udpin:127.0.0.1:19410` for PX4 SIH instance 0, or `serial:/dev/ttyACM0:921600`),
    /// and every sensor is rendered from it; contact with the arena force-disarms the
    /// autopilot. No PX4 ports are bound: the autopilot has them. Start it before take-off.
    /// Several URLs, comma-separated, follow several autopilots in one world (vehicle k is
    /// instance + k, start pose start + k), each seeing the others.
    #[arg(long, value_name = "URL")]
    pub follow: Option<String>,
    /// What the built-in autopilot reports and flies on: `px4-sih` (the default) an estimate
    /// off the truth as PX4 SIH's EKF2 is (the position wanders some tenths of a metre, the
    /// velocity loop misses by a Gauss-Markov error of 0.16 m/s; docs/px4.md), seeded by
    /// `--seed`; `exact` the truth. The truth log and the display link always carry the truth.
    #[arg(long, value_enum, default_value_t = EstimateKind::Px4Sih)]
    pub estimate: EstimateKind,
    /// Velocity-tracking error of the built-in model, m/s (1 sigma, correlated over 5 s);
    /// `--estimate` sets it when omitted: 0.16 for `px4-sih`, 0 for `exact`.
    #[arg(long, value_name = "M_S")]
    pub hold_noise: Option<f64>,
    /// Require MAVLink 2 signing with the key in this file (64 hex digits, mode 600) on every
    /// link, as an autopilot that enforces signing does. Without it everything is accepted and
    /// SETUP_SIGNING is ignored, as PX4 v1.16 does (`scripts/signing_probe.py`).
    #[arg(long, value_name = "FILE")]
    pub signing_key: Option<PathBuf>,
    /// Address the MAVLink links bind (loopback by default; on a two-host bench, this host's
    /// address on the link to the companion computer).
    #[arg(long, value_name = "ADDR", default_value = "127.0.0.1")]
    pub host: std::net::IpAddr,
    /// Publish the sensors as vehicle N's services (`sar/vN/...`) instead of the vehicle's
    /// own (with `--vehicles`, N, N + 1, ...): a driver in between republishes them (the ROS 2
    /// bridge's bench, README "Real sensors").
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u8).range(1..=254))]
    pub sensor_id: Option<u8>,
    /// Where the links send until they hear a peer, if not `--host`: the companion
    /// computer's address (PX4's `mavlink start -t`). With `--vehicles N`, one address per
    /// vehicle, comma-separated (each vehicle's companion is its own host); the last one
    /// serves the vehicles after it.
    #[arg(long, value_name = "ADDR", value_delimiter = ',')]
    pub partner: Vec<std::net::IpAddr>,
}

/// What the stand-in autopilot's estimate is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum EstimateKind {
    /// Off the truth as PX4 SIH's EKF2 is.
    Px4Sih,
    /// The truth.
    Exact,
}

impl EstimateKind {
    /// The simulation's settings for this estimate, seeded from `seed`.
    pub fn sim_config(self, seed: u64) -> SimConfig {
        match self {
            Self::Px4Sih => SimConfig::px4_sih_estimate(seed),
            Self::Exact => SimConfig::default(),
        }
    }
}

/// Runs the stand-in until Ctrl-C (SIGINT) or SIGTERM.
///
/// # Errors
/// A bad map, a taken port, or a failed sensor transport.
pub fn run(args: SitlArgs) -> anyhow::Result<()> {
    let world = match &args.map {
        Some(path) => World::from_file(path)?,
        None => World::default_arena(),
    };
    anyhow::ensure!(
        args.hold_noise
            .is_none_or(|h| h.is_finite() && (0.0..=2.0).contains(&h)),
        "--hold-noise must be in [0, 2] m/s"
    );
    if let Some(url) = &args.follow {
        anyhow::ensure!(
            args.kill_sensors_at.is_none() && args.stall.is_empty() && (args.speed - 1.0).abs() < 1e-9,
            "--follow runs at the autopilot's pace: --speed, --kill-sensors-at and --stall do not apply"
        );
        anyhow::ensure!(
            args.partner.is_empty() && args.host.is_loopback(),
            "--follow binds no PX4 ports (the autopilot has them): --host and --partner do not apply"
        );
        return run_follow(world, url, &args);
    }
    let n = usize::from(args.vehicles);
    if args.start + n > world.starts.len() {
        anyhow::bail!(
            "{} vehicle(s) from start pose {} need {} start poses; map `{}` has {}",
            n,
            args.start,
            args.start + n,
            world.name,
            world.starts.len()
        );
    }
    let positions = (n > 1).then(|| crate::runner::TeamPositions::new(n));
    let signing_key = args
        .signing_key
        .as_deref()
        .map(mavlink_bridge::signing::SigningKey::from_file)
        .transpose()?;
    let options: Vec<SitlOptions> = (0..n)
        .map(|k| SitlOptions {
            instance: args.instance.saturating_add(k as u8),
            sim: {
                let mut sim = args.estimate.sim_config(args.seed + k as u64);
                sim.start_index = args.start + k;
                if let Some(h) = args.hold_noise {
                    sim.vehicle.hold_noise_m_s = h;
                }
                sim
            },
            speed: args.speed,
            sensors: (!args.no_sensors).then(|| SensorConfig {
                seed: args.seed + k as u64,
                ..SensorConfig::default()
            }),
            sensor_faults: crate::faults::SensorFaults {
                kill_at_s: args.kill_sensors_at,
                restart_after_s: args.restart_sensors_after,
                stalls: args.stall.clone(),
            },
            team: positions.clone().map(|p| (p, k)),
            signing_key: signing_key.clone(),
            host: args.host,
            partner: args.partner.get(k).or(args.partner.last()).copied(),
            sensor_id: args.sensor_id.map(|n| n.saturating_add(k as u8)),
        })
        .collect();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    rt.block_on(async move {
        // Handlers go in before the first packet leaves: a peer that hears us may signal at once.
        let stop = stop_signal()?;
        let mut csv = truth_csv(&args)?;
        let mut handles = Vec::with_capacity(options.len());
        for o in options {
            let handle = start(world.clone(), o).await?;
            let p = handle.ports;
            eprintln!(
                "sitl: system {} up; offboard link udp {}:{} -> {}:{}, GCS link :{} -> :{}; Ctrl-C stops",
                handle.system_id,
                args.host,
                p.onboard_listen,
                handle.partner,
                p.onboard_remote,
                p.gcs_listen,
                p.gcs_remote
            );
            handles.push(handle);
        }
        let Some(handle) = handles.first() else {
            anyhow::bail!("no vehicle to run");
        };
        let signals = async {
            stop.await;
            Ok(())
        };
        record_truth(handle.watch(), csv.as_mut(), signals).await?;
        if let Some(c) = csv {
            c.finish()?;
        }
        for handle in handles {
            let truth = handle.truth();
            let id = handle.system_id;
            handle.stop().await?;
            eprintln!(
                "sitl: system {id} stopped at t = {:.1} s, {} crash(es){}",
                truth.time_s,
                truth.crashes.len(),
                truth
                    .min_teammate_distance_m
                    .map(|d| format!(", closest team-mate {d:.2} m"))
                    .unwrap_or_default()
            );
            if let Some(p) = truth.vision_pos_m {
                let e = ((f64::from(p[0]) - truth.pos_ned_m.x).powi(2)
                    + (f64::from(p[1]) - truth.pos_ned_m.y).powi(2)
                    + (f64::from(p[2]) - truth.pos_ned_m.z).powi(2))
                .sqrt();
                eprintln!(
                    "sitl: system {id}: {} vision pose(s) (ODOMETRY) received, the last {e:.2} m from the truth",
                    truth.onboard_link.odometry
                );
            }
        }
        Ok(())
    })
}

/// Follow mode: see [`SitlArgs::follow`].
fn run_follow(world: World, urls: &str, args: &SitlArgs) -> anyhow::Result<()> {
    use crate::follow::{FollowConfig, FollowOptions, Follower};
    let urls: Vec<&str> = urls.split(',').map(str::trim).collect();
    let n = urls.len();
    anyhow::ensure!(
        args.vehicles == 1 || usize::from(args.vehicles) == n,
        "--vehicles {} with {n} --follow URL(s): give one URL per vehicle",
        args.vehicles
    );
    let positions = (n > 1).then(|| crate::runner::TeamPositions::new(n));
    // Vehicle k: instance + k (system id and sensor services), start pose start + k.
    let mut parts = Vec::with_capacity(n);
    for (k, url) in urls.iter().enumerate() {
        let follower = Follower::new(
            world.clone(),
            FollowConfig {
                start_index: args.start + k,
                ..FollowConfig::default()
            },
        )?;
        let system_id = args.instance.saturating_add(1 + k as u8);
        let options = FollowOptions {
            url: url.to_string(),
            system_id,
            sensors: (!args.no_sensors).then(|| SensorConfig {
                seed: args.seed + k as u64,
                ..SensorConfig::default()
            }),
            dt_s: SimConfig::default().dt_s,
            team: positions.clone().map(|p| (p, k)),
        };
        let (truth_tx, updates) =
            tokio::sync::watch::channel(crate::follow::truth_of(&follower, 0.0, None, 0));
        eprintln!(
            "sitl: following the autopilot on {url} as system {system_id}{}; Ctrl-C stops",
            if args.no_sensors {
                ""
            } else {
                ", sensors on iceoryx2"
            }
        );
        parts.push((follower, options, truth_tx, updates));
    }
    let mut parts = parts.into_iter();
    let Some((follower, options, truth_tx, updates)) = parts.next() else {
        anyhow::bail!("--follow needs a URL");
    };
    // The others each on their own thread: iceoryx2 ports stay on the thread that made them.
    let mut others = Vec::new();
    for (f, o, tx, rx) in parts {
        let id = o.system_id;
        std::thread::Builder::new()
            .name(format!("follow-{id}"))
            .spawn(move || {
                let rt = match tokio::runtime::Builder::new_current_thread()
                    .enable_all()
                    .build()
                {
                    Ok(rt) => rt,
                    Err(e) => return eprintln!("sitl: follower {id}: no runtime: {e}"),
                };
                if let Err(e) = rt.block_on(crate::follow::run(f, o, tx)) {
                    eprintln!("sitl: follower {id} stopped: {e}");
                }
            })
            .context("cannot start a follower thread")?;
        others.push((id, rx));
    }
    let system_id = options.system_id;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("cannot start the async runtime")?;
    rt.block_on(async move {
        let stop = stop_signal()?;
        let mut csv = truth_csv(args)?;
        let follow = crate::follow::run(follower, options, truth_tx);
        let until = async {
            tokio::select! {
                _ = stop => Ok(()),
                r = follow => r.context("follow mode"),
            }
        };
        let last = record_truth(updates, csv.as_mut(), until).await?;
        if let Some(c) = csv {
            c.finish()?;
        }
        let report = |id: u8, t: &crate::runner::Truth| {
            eprintln!(
                "sitl: system {id} (followed) stopped at t = {:.1} s, {} crash(es){}",
                t.time_s,
                t.crashes.len(),
                t.min_teammate_distance_m
                    .map(|d| format!(", closest team-mate {d:.2} m"))
                    .unwrap_or_default()
            );
        };
        if let Some(t) = last {
            report(system_id, &t);
        }
        for (id, rx) in &others {
            report(*id, &rx.borrow());
        }
        Ok(())
    })
}

/// Resolves on Ctrl-C (SIGINT) or SIGTERM; the handlers are in place once this returns.
fn stop_signal() -> anyhow::Result<impl std::future::Future<Output = ()>> {
    use tokio::signal::unix::{signal, SignalKind};
    let mut int = signal(SignalKind::interrupt()).context("cannot listen for Ctrl-C")?;
    let mut term = signal(SignalKind::terminate()).context("cannot listen for SIGTERM")?;
    Ok(async move {
        tokio::select! {
            _ = int.recv() => {}
            _ = term.recv() => {}
        }
    })
}

/// The truth log `--truth-log` asks for, created.
fn truth_csv(args: &SitlArgs) -> anyhow::Result<Option<crate::truth_log::TruthCsv>> {
    Ok(args
        .truth_log
        .as_deref()
        .map(crate::truth_log::TruthCsv::create)
        .transpose()?)
}

/// Writes every truth update to `csv` until `until` completes (a signal, or the run ending) or
/// the truth channel closes; returns the last truth seen.
async fn record_truth(
    mut updates: tokio::sync::watch::Receiver<crate::runner::Truth>,
    mut csv: Option<&mut crate::truth_log::TruthCsv>,
    until: impl std::future::Future<Output = anyhow::Result<()>>,
) -> anyhow::Result<Option<crate::runner::Truth>> {
    tokio::pin!(until);
    let mut last = None;
    loop {
        tokio::select! {
            r = &mut until => {
                r?;
                return Ok(last);
            }
            r = updates.changed() => {
                if r.is_err() {
                    return Ok(last);
                }
                let t = updates.borrow_and_update().clone();
                if let Some(c) = csv.as_deref_mut() {
                    c.write(&t)?;
                }
                last = Some(t);
            }
        }
    }
}
