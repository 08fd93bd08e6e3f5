//! The onboard process: connects to PX4, starts the control loop thread, supervises the
//! mission (arm, take off, offboard, land, disarm), logs telemetry, and reports the outcome.

use crate::config::{signing_key, Config, GuidanceKind, Limits, TakeoffKind};
use crate::control::{ControlLoop, PhaseCell, Subscribers};
use crate::log::{FlightLog, LogRecord};
use crate::mission::{Mission, Waypoint};
use crate::vocab::{LoopEvent, LoopStats, Phase};
use anyhow::{bail, Context};
use mavlink::dialects::common::{
    MavLandedState, MavMessage, ATTITUDE_DATA, ATTITUDE_QUATERNION_DATA, LOCAL_POSITION_NED_DATA,
    SYS_STATUS_DATA,
};
use mavlink::MessageData;
use mavlink_bridge::{BridgeConfig, Px4Mode, SetpointStreamer, Vehicle};
use perception::time::monotonic_now_ns;
use perception::transport::SensorNode;
use policy::apf::{ApfGuidance, ApfParams};
use policy::Guidance;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};
use world::World;

/// How a flight ended.
#[derive(Debug, Clone)]
pub struct FlightSummary {
    /// Guidance that flew.
    pub guidance: String,
    /// Goals reached and goals in the mission.
    pub goals: (usize, usize),
    /// Crash reports seen on MAVLink.
    pub collisions: u64,
    /// Time from take-off command to disarm, seconds.
    pub flight_time_s: f32,
    /// Path length, metres.
    pub path_length_m: f32,
    /// Shortest scan return while guiding, metres.
    pub min_clearance_m: f32,
    /// Landed and disarmed at the end.
    pub landed_disarmed: bool,
    /// Why the mission ended early, if it did.
    pub abort_reason: Option<String>,
    /// The MCAP log.
    pub log_path: PathBuf,
    /// Figures of the control loop.
    pub loop_stats: LoopStats,
    /// Log records dropped because the logger fell behind.
    pub log_dropped: u64,
    /// Why the log could not be written to its end (a full disk), if it could not.
    pub log_error: Option<String>,
    /// The plan-view plot of the flight (SVG, with a PNG beside it), if one was drawn: the
    /// flight process draws none; `sar mission` draws it from `loop_stats.track_ned_m`.
    pub plot_path: Option<PathBuf>,
    /// When the vehicle touched down at the end (CLOCK_MONOTONIC, ns; comparable between
    /// processes on one machine), if it landed under this process's command.
    pub touchdown_ns: Option<u64>,
}

impl FlightSummary {
    /// True when every goal was reached without a collision and the vehicle is down.
    pub fn success(&self) -> bool {
        self.goals.0 == self.goals.1
            && self.collisions == 0
            && self.landed_disarmed
            && self.abort_reason.is_none()
    }

    /// Median and 99th percentile of the sample-to-setpoint latency, nanoseconds.
    pub fn latency_ns(&self) -> (u64, u64) {
        median_p99(&self.loop_stats.latencies_ns)
    }

    /// Median and 99th percentile of the decision's compute time (observation, guidance,
    /// safety layer), nanoseconds.
    pub fn compute_ns(&self) -> (u64, u64) {
        median_p99(&self.loop_stats.compute_ns)
    }

    /// The summary as JSON (for tests and tools).
    pub fn to_json(&self) -> serde_json::Value {
        let (p50, p99) = self.latency_ns();
        let (c50, c99) = self.compute_ns();
        serde_json::json!({
            "success": self.success(),
            "guidance": self.guidance,
            "goals_reached": self.goals.0,
            "goal_count": self.goals.1,
            "collisions": self.collisions,
            "flight_time_s": self.flight_time_s,
            "path_length_m": self.path_length_m,
            "min_clearance_m": if self.min_clearance_m.is_finite() { Some(self.min_clearance_m) } else { None },
            "landed_disarmed": self.landed_disarmed,
            "abort_reason": self.abort_reason,
            "log_path": self.log_path.display().to_string(),
            "plot_path": self.plot_path.as_ref().map(|p| p.display().to_string()),
            "log_dropped": self.log_dropped,
            "log_error": self.log_error,
            "decisions": self.loop_stats.decisions,
            "emergencies": self.loop_stats.emergencies,
            "filtered": self.loop_stats.filtered,
            "degraded_decisions": self.loop_stats.degraded_decisions,
            "rejected": self.loop_stats.rejected,
            "received": self.loop_stats.received,
            "latency_median_ns": p50,
            "latency_p99_ns": p99,
            "compute_median_ns": c50,
            "compute_p99_ns": c99,
            "touchdown_monotonic_ns": self.touchdown_ns,
        })
    }

    /// Human-readable summary.
    pub fn render(&self) -> String {
        let (p50, p99) = self.latency_ns();
        let (c50, c99) = self.compute_ns();
        format!(
            "outcome:        {}\nguidance:       {}\ngoals reached:  {} / {}\ncollisions:     {}\nflight time:    {:.1} s\npath length:    {:.1} m\nmin clearance:  {:.2} m (scan, from the vehicle centre)\nlanded+disarmed:{}\ndecisions:      {} (emergency overrides {}, 3D filter changed {}, degraded {})\nrejected samples (imu, scan, fwd, down, pose): {:?}\nsample stamp to setpoint: median {:.1} us, p99 {:.1} us (with the SITL, stamps lag up to one 2.5 ms physics tick; see docs/benchmarks.md)\ndecision compute: median {:.1} us, p99 {:.1} us\nlog:            {} ({} records dropped)\n",
            if self.success() { "SUCCESS" } else { "FAILURE" },
            self.guidance,
            self.goals.0,
            self.goals.1,
            self.collisions,
            self.flight_time_s,
            self.path_length_m,
            self.min_clearance_m,
            if self.landed_disarmed { " yes" } else { " no" },
            self.loop_stats.decisions,
            self.loop_stats.emergencies,
            self.loop_stats.filtered,
            self.loop_stats.degraded_decisions,
            self.loop_stats.rejected,
            p50 as f64 / 1000.0,
            p99 as f64 / 1000.0,
            c50 as f64 / 1000.0,
            c99 as f64 / 1000.0,
            self.log_path.display(),
            self.log_dropped,
        ) + &self
            .abort_reason
            .as_ref()
            .map(|r| format!("aborted:        {r}\n"))
            .unwrap_or_default()
            + &self
                .plot_path
                .as_ref()
                .map(|p| format!("plot:           {}\n", p.display()))
                .unwrap_or_default()
            + &self
                .log_error
                .as_ref()
                .map(|e| format!("log error:      {e}\n"))
                .unwrap_or_default()
    }
}

/// Telemetry the flight process uses, at the rates it needs: PX4's onboard link streams
/// attitude at 50-100 Hz by default, which costs a companion computer CPU (and a serial link
/// bandwidth) for messages nobody reads. The loop flies on its own estimate; these feed the
/// supervisor and the log.
const TELEMETRY: [(u32, Option<Duration>); 4] = [
    (ATTITUDE_DATA::ID, Some(Duration::from_millis(200))),
    (ATTITUDE_QUATERNION_DATA::ID, None),
    (
        LOCAL_POSITION_NED_DATA::ID,
        Some(Duration::from_millis(100)),
    ),
    (SYS_STATUS_DATA::ID, Some(Duration::from_millis(500))),
];

/// Sets the autopilot's telemetry rates; an autopilot that refuses keeps its own (logged).
async fn request_telemetry(
    vehicle: &Vehicle,
    log: &FlightLog,
    event: &impl Fn(&FlightLog, &'static str, String),
) {
    for (id, interval) in TELEMETRY {
        if let Err(e) = vehicle.set_message_interval(id, interval).await {
            event(
                log,
                "telemetry",
                format!("rate of message {id} unchanged: {e}"),
            );
        }
    }
}

fn median_p99(v: &[u64]) -> (u64, u64) {
    let mut v = v.to_vec();
    v.sort_unstable();
    let pct = |p: f64| {
        v.get(((v.len() as f64 - 1.0) * p).round() as usize)
            .copied()
            .unwrap_or(0)
    };
    (pct(0.5), pct(0.99))
}

/// The configured guidance, and the speed limits it flies under: a policy's manifest says what
/// its action 1.0 means, capped by the configuration's limits. A policy is loaded (and
/// checked) here, before anything flies.
///
/// # Errors
/// A policy manifest or weights file that does not load.
pub fn guidance_of(config: &Config) -> anyhow::Result<(Box<dyn Guidance + Send>, Limits)> {
    Ok(match &config.guidance {
        GuidanceKind::Apf { repulse_within_m } => (
            Box::new(ApfGuidance {
                params: ApfParams {
                    repulse_within_m: *repulse_within_m,
                    ..ApfParams::default()
                },
            }),
            config.limits,
        ),
        GuidanceKind::Policy { manifest } => {
            let loaded = policy::net::load(manifest)
                .with_context(|| format!("policy manifest {}", manifest.display()))?;
            learned(loaded, config, &manifest.display().to_string(), None)?
        }
        GuidanceKind::Trained => {
            let loaded = policy::net::bundled().context("the bundled trained policy")?;
            let name = format!("trained ({})", loaded.manifest.provenance.trained_by);
            learned(
                loaded,
                config,
                "bundled (policy/weights/td3_apf)",
                Some(name),
            )?
        }
    })
}

/// A learned actor and its limits: the manifest's action scale capped by the configuration's.
fn learned(
    loaded: policy::net::LoadedPolicy,
    config: &Config,
    what: &str,
    name: Option<String>,
) -> anyhow::Result<(Box<dyn Guidance + Send>, Limits)> {
    let a = loaded.manifest.action_scale;
    anyhow::ensure!(
        [a.vx_m_s, a.yaw_rate_rad_s, a.vz_m_s]
            .iter()
            .all(|v| v.is_finite() && *v > 0.0),
        "policy manifest {what}: action_scale values must be positive"
    );
    let limits = Limits {
        max_forward_m_s: a.vx_m_s.min(config.limits.max_forward_m_s),
        max_yaw_rate_rad_s: a.yaw_rate_rad_s.min(config.limits.max_yaw_rate_rad_s),
        max_vertical_m_s: a.vz_m_s.min(config.limits.max_vertical_m_s),
    };
    let mut g = policy::net::PolicyGuidance::new(loaded)
        .with_context(|| format!("policy manifest {what}"))?;
    if let Some(n) = name {
        g = g.named(n);
    }
    Ok((Box::new(g), limits))
}

fn landed_name(s: Option<MavLandedState>) -> &'static str {
    match s {
        Some(MavLandedState::MAV_LANDED_STATE_ON_GROUND) => "on_ground",
        Some(MavLandedState::MAV_LANDED_STATE_IN_AIR) => "in_air",
        Some(MavLandedState::MAV_LANDED_STATE_TAKEOFF) => "takeoff",
        Some(MavLandedState::MAV_LANDED_STATE_LANDING) => "landing",
        _ => "unknown",
    }
}

/// Flies the mission of `world` with `config`; returns the summary (also on a failed mission).
///
/// # Errors
/// Setup failures: no sensor transport, no log file, no vehicle on the link.
pub async fn fly(
    config: Config,
    world: World,
    start_index: usize,
    team_server: Option<std::net::SocketAddr>,
) -> anyhow::Result<FlightSummary> {
    // Room for this flight first; a directory that cannot be tidied still takes the log.
    let rotated = crate::log::rotate(&config.log_dir, config.log_keep);
    // The guidance and the mission before anything else: a policy that does not load stops
    // the flight here, and the log's setup record names both.
    let mission = if team_server.is_some() {
        Mission::empty(
            config.mission.goal_tolerance_m,
            config.mission.goal_height_tolerance_m,
        )
    } else {
        Mission::from_world(
            &world,
            start_index,
            config.mission.takeoff_height_m,
            config.mission.goal_tolerance_m,
            config.mission.goal_height_tolerance_m,
        )
    };
    let (guidance, limits) = guidance_of(&config)?;
    let guidance_name = guidance.name().to_string();
    let config = Config { limits, ..config };
    let setup = crate::vocab::Setup::of(&config, &mission, team_server.is_some(), &guidance_name);
    let log = Arc::new(
        FlightLog::create(&config.log_dir, &world, monotonic_now_ns(), &setup)
            .context("flight log")?,
    );
    // The live view lasts as long as this handle: the whole flight.
    let _live = match config.live {
        Some(addr) => {
            let server = log
                .serve_live(addr)
                .await
                .with_context(|| format!("live view on {addr}"))?;
            eprintln!(
                "flight: live: Foxglove WebSocket on ws://{}:{} (Foxglove: Open connection)",
                addr.ip(),
                server.port()
            );
            Some(server)
        }
        None => None,
    };
    let event = |log: &FlightLog, kind: &'static str, text: String| {
        eprintln!("flight: {kind}: {text}");
        log.log(LogRecord::Event {
            t_ns: monotonic_now_ns(),
            kind,
            text,
        });
    };
    match rotated {
        Ok(0) => {}
        Ok(n) => event(
            &log,
            "log",
            format!("removed the logs of {n} old flight(s)"),
        ),
        Err(e) => event(&log, "log", format!("old logs not rotated: {e}")),
    }
    let vehicle = Vehicle::connect(
        &config.mavlink_url,
        BridgeConfig {
            system_id: config.system_id,
            signing_key: signing_key(config.signing_key_file.as_deref())
                .context("the autopilot link's signing key")?,
            ..BridgeConfig::default()
        },
    )
    .await
    .context("MAVLink link")?;
    if let Err(e) = vehicle.wait_connected(Duration::from_secs(15)).await {
        let refused = vehicle.link().counters.refused_in.load(Ordering::Relaxed);
        if refused > 0 {
            // Measured: PX4 v1.16 neither signs nor checks signatures (README, Signing).
            bail!(
                "no vehicle on the MAVLink link: {refused} frame(s) came unsigned or wrongly \
                 signed and were refused. An autopilot that does not sign (PX4 v1.16) cannot be \
                 flown with vehicle.signing_key_file set; provision the key to it, or leave the \
                 key out on a link that no one else can reach"
            );
        }
        return Err(anyhow::Error::new(e).context("no vehicle on the MAVLink link"));
    }
    event(
        &log,
        "connected",
        format!("vehicle {} on {}", config.system_id, config.mavlink_url),
    );
    request_telemetry(&vehicle, &log, &event).await;
    let config = with_autopilot_coast(config, &vehicle, &log, &event).await;
    if config.safety != setup.safety {
        // Replay must decide with the raised setting too.
        log.log(LogRecord::Setup(Box::new(crate::vocab::Setup {
            safety: config.safety,
            ..setup
        })));
    }

    // Crash reports and telemetry into the log.
    let collisions = Arc::new(AtomicU64::new(0));
    let statustext_task = {
        let mut frames = vehicle.link().subscribe();
        let log = log.clone();
        let collisions = collisions.clone();
        tokio::spawn(async move {
            while let Ok(f) = frames.recv().await {
                if let MavMessage::STATUSTEXT(t) = &f.msg {
                    let text = mavlink_bridge::vehicle::statustext(t);
                    if text.starts_with("Crash") {
                        collisions.fetch_add(1, Ordering::Relaxed);
                    }
                    log.log(LogRecord::Event {
                        t_ns: monotonic_now_ns(),
                        kind: "statustext",
                        text,
                    });
                }
            }
        })
    };
    let telemetry_task = {
        let vehicle = vehicle.clone();
        let log = log.clone();
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_millis(100));
            let mut last_mode = None;
            let mut was_alive = true;
            loop {
                tick.tick().await;
                let s = vehicle.state();
                if s.mode != last_mode {
                    last_mode = s.mode;
                    log.log(LogRecord::Event {
                        t_ns: monotonic_now_ns(),
                        kind: "mode",
                        text: s.mode.map_or("unknown", |m| m.name()).to_string(),
                    });
                }
                if s.link_alive != was_alive {
                    was_alive = s.link_alive;
                    let text = if s.link_alive {
                        "MAVLink link back".to_string()
                    } else {
                        "MAVLink link lost: the vehicle's own failsafe takes over".to_string()
                    };
                    eprintln!("flight: link: {text}");
                    log.log(LogRecord::Event {
                        t_ns: monotonic_now_ns(),
                        kind: "link",
                        text,
                    });
                }
                log.log(LogRecord::Telemetry {
                    t_ns: monotonic_now_ns(),
                    armed: s.armed,
                    mode: s.mode.map_or("unknown", |m| m.name()),
                    landed: landed_name(s.landed),
                    pos_ned_m: s.pos_ned_m.unwrap_or_default(),
                    link_alive: s.link_alive,
                });
            }
        })
    };

    // A team mission's legs come from the allocation server; otherwise the map's goals.
    let mut team = match team_server {
        Some(addr) => {
            // A key that cannot be read, or that others may read, stops the flight here.
            let key = signing_key(config.team_key_file.as_deref())?;
            Some(
                team_link::client::spawn_signed(addr, config.system_id, key)
                    .await
                    .with_context(|| format!("team client for the allocation server {addr}"))?,
            )
        }
        None => None,
    };
    let (legs_tx, legs_rx) = mpsc::channel::<(u32, Vec<Waypoint>)>();
    let streamer = Arc::new(SetpointStreamer::start(
        &vehicle,
        50.0,
        Duration::from_millis(200),
    ));
    let phase = Arc::new(PhaseCell::default());
    let stop = Arc::new(AtomicBool::new(false));
    let decisions = Arc::new(AtomicU64::new(0));
    let (ev_tx, ev_rx) = mpsc::channel();
    let control = ControlLoop {
        config: config.clone(),
        mission,
        guidance,
        streamer: streamer.clone(),
        odometry: config.vision.send_odometry.then(|| {
            Arc::new(mavlink_bridge::OdometrySender::start(
                &vehicle,
                config.vision.frame,
            ))
        }),
        phase: phase.clone(),
        events: ev_tx,
        log: log.clone(),
        stop: stop.clone(),
        legs: team.is_some().then_some(legs_rx),
        decisions: decisions.clone(),
        mates: team.as_ref().map(|c| c.mates.clone()),
    };
    // iceoryx2 ports stay on the thread that made them, so the loop thread opens its own. It
    // answers once: how its scheduling went (when asked for real time), then the sensors.
    type Ready = (Option<Result<(), String>>, Result<(), String>);
    let (ready_tx, ready_rx) = std::sync::mpsc::sync_channel::<Ready>(1);
    // The loop's figures come back on a channel, not through `join`: a loop stuck in a call
    // must not keep the vehicle from landing.
    let (stats_tx, stats_rx) = tokio::sync::oneshot::channel::<LoopStats>();
    let system_id = config.system_id;
    let priority = config.realtime_priority;
    std::thread::Builder::new()
        .name("control".into())
        .spawn(move || {
            let scheduled =
                (priority > 0).then(|| crate::realtime::make_current_thread_fifo(priority));
            let opened = SensorNode::new(&format!("flight-v{system_id}"), system_id)
                .and_then(|node| Subscribers::open(&node).map(|subs| (node, subs)));
            let stats = match opened {
                Ok((_node, subs)) => {
                    let _ = ready_tx.send((scheduled, Ok(())));
                    control.run(subs)
                }
                Err(e) => {
                    let _ = ready_tx.send((scheduled, Err(e.to_string())));
                    LoopStats::default()
                }
            };
            let _ = stats_tx.send(stats);
        })
        .context("control thread")?;
    let Ok((scheduled, opened)) = ready_rx.recv() else {
        bail!("control thread ended before opening the sensors");
    };
    match scheduled {
        Some(Ok(())) => event(
            &log,
            "realtime",
            format!("control thread at SCHED_FIFO priority {priority}"),
        ),
        Some(Err(e)) => event(
            &log,
            "realtime",
            format!("control thread stays at normal priority: {e}"),
        ),
        None => {}
    }
    if let Err(e) = opened {
        bail!("sensor transport: {e}");
    }
    // Events arrive on a std channel (the loop never touches async code); relay them.
    let (async_tx, mut async_rx) = tokio::sync::mpsc::unbounded_channel();
    std::thread::spawn(move || {
        while let Ok(e) = ev_rx.recv() {
            if async_tx.send(e).is_err() {
                return;
            }
        }
    });

    let started = Instant::now();
    let mut abort: Option<String> = None;
    let mut handed_over = false;
    let result: anyhow::Result<()> = async {
        if let Some([lat, lon, alt]) = config.vision.global_origin {
            vehicle
                .set_global_origin(lat, lon, alt)
                .await
                .context("estimator origin")?;
            event(&log, "origin", format!("{lat:.7}, {lon:.7}, {alt:.1} m"));
        }
        let h = config.mission.takeoff_height_m;
        let flying = airborne_at_start(&vehicle).await;
        if let Some(mode) = flying {
            // A restarted flight process (or a second one) finds the vehicle in the air: take
            // it over where it is, rather than arm and take off again.
            event(
                &log,
                "takeover",
                format!("the vehicle is armed and in the air ({mode}): taking it over"),
            );
            retry_temporarily_rejected(|| {
                vehicle.start_offboard(&streamer, Duration::from_millis(500))
            })
            .await
            .context("offboard, taking over a flying vehicle")?;
            phase.set(Phase::Climbing);
            climb(&mut async_rx, &log, &event, h).await?;
            event(&log, "took_over", format!("holding {h} m or higher"));
        }
        match config.mission.takeoff {
            _ if flying.is_some() => {}
            TakeoffKind::Autopilot => {
                arm(&vehicle, &log, &event).await?;
                vehicle.takeoff(h).await.context("take off")?;
                event(&log, "took_off", format!("{h} m"));
                vehicle
                    .start_offboard(&streamer, Duration::from_millis(1200))
                    .await
                    .context("offboard")?;
            }
            TakeoffKind::Offboard => {
                arm(&vehicle, &log, &event).await?;
                retry_temporarily_rejected(|| {
                    vehicle.start_offboard(&streamer, Duration::from_millis(500))
                })
                .await
                .context("offboard on the ground")?;
                phase.set(Phase::Climbing);
                climb(&mut async_rx, &log, &event, h).await?;
                event(&log, "took_off", format!("{h} m, offboard climb"));
            }
        }
        event(&log, "offboard", guidance_name.clone());
        phase.set(Phase::Guiding);
        let deadline =
            tokio::time::Instant::now() + Duration::from_secs_f32(config.mission.timeout_s);
        // One stream each, made once: a signal between two iterations is kept, not lost.
        use tokio::signal::unix::{signal, SignalKind};
        let mut int = signal(SignalKind::interrupt()).context("Ctrl-C handler")?;
        let mut term = signal(SignalKind::terminate()).context("SIGTERM handler")?;
        // Team missions: whether a leg is being flown, whether it ends with the landing.
        let (mut flying_leg, mut final_leg, mut hold_leg, mut legs_seen) =
            (false, false, false, 0u32);
        let mut current_leg = 0u32;
        // The final leg is done: land once the loop holds the pad (or after SETTLE_WAIT).
        let mut settle_by: Option<tokio::time::Instant> = None;
        // The client sends at 10 Hz: team-mates avoid each other from these.
        let mut position_tick = tokio::time::interval(Duration::from_millis(100));
        let team_position = team.as_ref().map(|c| c.position.clone());
        // An autopilot other than ours says nothing on MAVLink when a simulator force-disarms
        // it after contact (or its own failsafe does): disarmed in flight ends the mission.
        let disarmed = vehicle.wait_for("disarm", Duration::from_secs(86_400), |s| !s.armed);
        tokio::pin!(disarmed);
        // The autopilot leaving OFFBOARD while the link is up: a pilot, a GCS or its own
        // failsafe has the vehicle now.
        let left_offboard = vehicle.wait_for("OFFBOARD left", Duration::from_secs(86_400), |s| {
            s.armed && s.link_alive && s.mode.is_some_and(|m| m != Px4Mode::Offboard)
        });
        tokio::pin!(left_offboard);
        // The loop's pulse: no decision for LOOP_STALL means it is stuck (the streamer hovers
        // the vehicle meanwhile); land.
        let mut pulse = tokio::time::interval(Duration::from_millis(250));
        let (mut last_decisions, mut last_pulse) = (decisions.load(Ordering::Relaxed), Instant::now());
        loop {
            let next_leg = async {
                match team.as_mut() {
                    Some(c) => c.instructions.recv().await,
                    None => std::future::pending().await,
                }
            };
            let ev = tokio::select! {
                e = async_rx.recv() => e,
                _ = position_tick.tick(), if team_position.is_some() => {
                    // The server re-tasks from where the vehicle is.
                    let st = vehicle.state();
                    if let (Some(tx), Some(p)) = (&team_position, st.pos_ned_m) {
                        tx.send_replace(Some(policy::obs::MoverNed {
                            pos_ned_m: p,
                            vel_ned_m_s: st.vel_ned_m_s.unwrap_or_default(),
                        }));
                    }
                    continue;
                }
                ins = next_leg => {
                    let leg = match ins {
                        None => bail!("team client stopped"),
                        Some(team_link::client::Instruction::Land) => {
                            event(&log, "land_commanded", "all vehicles ready".into());
                            break;
                        }
                        Some(team_link::client::Instruction::ServerLost) => {
                            abort = Some(format!(
                                "the allocation server has been silent for {} s: landing",
                                team_link::client::SERVER_SILENT.as_secs()
                            ));
                            break;
                        }
                        Some(team_link::client::Instruction::Fly(leg)) => leg,
                    };
                    legs_seen += 1;
                    let n = leg.waypoints_ned_m.len();
                    let home = leg.land_at_end || leg.hold_at_end;
                    let waypoints: Vec<Waypoint> = leg
                        .waypoints_ned_m
                        .iter()
                        .enumerate()
                        .map(|(i, p)| Waypoint {
                            name: if i + 1 < n {
                                format!("leg {legs_seen} waypoint {}", i + 1)
                            } else if home {
                                "home".into()
                            } else {
                                format!("task {legs_seen}")
                            },
                            pos_ned_m: *p,
                            is_goal: i + 1 == n && !home,
                            // The server's corners, passed as the mission's own are.
                            via: i + 1 < n,
                        })
                        .collect();
                    event(
                        &log,
                        "leg",
                        format!(
                            "{} waypoint(s) to ({:.2}, {:.2}){}",
                            n,
                            leg.waypoints_ned_m.last().map_or(0.0, |p| p[0]),
                            leg.waypoints_ned_m.last().map_or(0.0, |p| p[1]),
                            if leg.land_at_end {
                                ", then land"
                            } else if leg.hold_at_end {
                                ", then hold for the landing order"
                            } else {
                                ""
                            }
                        ),
                    );
                    hold_leg = leg.hold_at_end;
                    // A re-tasking on the way home: no landing yet.
                    settle_by = None;
                    current_leg = leg.id;
                    flying_leg = true;
                    final_leg = leg.land_at_end;
                    let _ = legs_tx.send((leg.id, waypoints));
                    continue;
                }
                _ = &mut disarmed => {
                    abort = Some("the vehicle disarmed in flight".into());
                    break;
                }
                s = &mut left_offboard => {
                    let mode = s.ok().and_then(|s| s.mode);
                    let name = mode.map_or("an unknown mode", |m| m.name());
                    if mode.is_some_and(Px4Mode::is_piloted) {
                        // Someone flies it by hand: do not fight them for it.
                        handed_over = true;
                        abort = Some(format!("the autopilot left OFFBOARD for {name}: handed over"));
                    } else {
                        abort = Some(format!("the autopilot left OFFBOARD for {name}: landing"));
                    }
                    break;
                }
                _ = pulse.tick() => {
                    let n = decisions.load(Ordering::Relaxed);
                    if n != last_decisions {
                        (last_decisions, last_pulse) = (n, Instant::now());
                    } else if last_pulse.elapsed() >= LOOP_STALL {
                        abort = Some(format!(
                            "the control loop stalled: no decision for {} ms",
                            last_pulse.elapsed().as_millis()
                        ));
                        break;
                    }
                    continue;
                }
                _ = int.recv() => {
                    abort = Some("interrupted (Ctrl-C)".into());
                    break;
                }
                _ = term.recv() => {
                    abort = Some("terminated (SIGTERM)".into());
                    break;
                }
                _ = tokio::time::sleep_until(deadline) => {
                    abort = Some(format!("mission timeout {} s", config.mission.timeout_s));
                    break;
                }
                _ = async {
                    match settle_by {
                        Some(t) => tokio::time::sleep_until(t).await,
                        None => std::future::pending().await,
                    }
                } => {
                    event(&log, "mission_complete", format!("not settled over the pad within {} s", SETTLE_WAIT.as_secs()));
                    break;
                }
            };
            match ev {
                Some(LoopEvent::GoalReached(name)) => event(&log, "goal_reached", name),
                Some(LoopEvent::MissionComplete) => {
                    event(&log, "mission_complete", String::new());
                    break;
                }
                Some(LoopEvent::LegComplete(id)) => {
                    // Only the leg being flown counts: a replaced leg's completion may still
                    // be on its way.
                    let Some(c) = team.as_ref().filter(|_| flying_leg && id == current_leg) else {
                        continue;
                    };
                    flying_leg = false;
                    let _ = c.reached.send(id);
                    if hold_leg {
                        event(&log, "ready", "hovering for the landing order".into());
                        continue;
                    }
                    if !final_leg {
                        event(&log, "leg_done", String::new());
                        continue;
                    }
                    settle_by = Some(tokio::time::Instant::now() + SETTLE_WAIT);
                    continue;
                }
                Some(LoopEvent::Settled(id)) => {
                    if settle_by.is_some() && id == current_leg {
                        event(&log, "mission_complete", String::new());
                        break;
                    }
                }
                Some(LoopEvent::Degraded(why)) => {
                    event(&log, "degraded", format!("hovering: {why}"))
                }
                Some(LoopEvent::Recovered) => event(&log, "recovered", String::new()),
                // Only sent while climbing, before this loop runs.
                Some(LoopEvent::ClimbDone) => {}
                Some(LoopEvent::LandNow(why)) => {
                    abort = Some(format!("landed early: {why}"));
                    break;
                }
                None => bail!("control loop ended"),
            }
            if collisions.load(Ordering::Relaxed) > 0 {
                abort = Some("collision".into());
                break;
            }
        }
        Ok(())
    }
    .await;
    if let Err(e) = &result {
        abort.get_or_insert_with(|| format!("{e:#}"));
    }
    // Whatever happened: land, then disarm; unless someone else flies it now.
    let (landed_disarmed, touchdown_ns) = if handed_over {
        event(
            &log,
            "handed_over",
            "no more commands: the vehicle is the pilot's".into(),
        );
        (false, None)
    } else {
        land_and_disarm(&vehicle, &log).await
    };
    phase.set(Phase::Finished);
    stop.store(true, Ordering::Relaxed);
    let loop_stats = match tokio::time::timeout(STATS_WAIT, stats_rx).await {
        Ok(Ok(stats)) => stats,
        Ok(Err(_)) => {
            event(
                &log,
                "control",
                "the control loop ended without its figures (it panicked); they are lost".into(),
            );
            LoopStats::default()
        }
        Err(_) => {
            event(
                &log,
                "control",
                format!(
                    "the control loop did not stop within {} s; its figures are lost",
                    STATS_WAIT.as_secs()
                ),
            );
            LoopStats::default()
        }
    };
    let mut summary = FlightSummary {
        guidance: guidance_name,
        goals: (loop_stats.goals_reached, loop_stats.goal_count),
        collisions: collisions.load(Ordering::Relaxed),
        flight_time_s: started.elapsed().as_secs_f32(),
        path_length_m: loop_stats.path_length_m,
        min_clearance_m: loop_stats.min_clearance_m,
        landed_disarmed,
        abort_reason: abort,
        log_path: log.path().to_path_buf(),
        log_dropped: log.dropped(),
        log_error: None,
        plot_path: None,
        loop_stats,
        touchdown_ns,
    };
    log.log(LogRecord::Event {
        t_ns: monotonic_now_ns(),
        kind: "outcome",
        text: format!(
            "{}; goals {}/{}; collisions {}",
            if summary.success() {
                "success"
            } else {
                "failure"
            },
            summary.goals.0,
            summary.goals.1,
            summary.collisions
        ),
    });
    drop(streamer);
    // The logging tasks hold the last other references to the log: stop them, then close it.
    statustext_task.abort();
    telemetry_task.abort();
    let _ = statustext_task.await;
    let _ = telemetry_task.await;
    // A log that could not be written (a full disk) does not lose the flight's summary: the
    // vehicle is down either way.
    if let Ok(log) = Arc::try_unwrap(log) {
        if let Err(e) = log.finish() {
            eprintln!("flight: log: {e} (the log ends at its last complete chunk)");
            summary.log_error = Some(e.to_string());
        }
    }
    Ok(summary)
}

/// How long the landed vehicle's mission waits for the control loop's figures. The vehicle is
/// down by then, so waiting costs nothing; one loaded CI run lost the figures waiting 3 s.
const STATS_WAIT: Duration = Duration::from_secs(10);

/// Longest the final leg's landing waits for the loop to hold the pad ([`LoopEvent::Settled`]):
/// from the goal tolerance at the hold's 0.3 m/s it takes 1-2 s.
const SETTLE_WAIT: Duration = Duration::from_secs(5);

/// No decision for this long while guiding: the control loop is stuck.
const LOOP_STALL: Duration = Duration::from_secs(1);

/// What the autopilot's failsafe adds to COM_OF_LOSS_T before it acts, seconds (PX4 SIH:
/// 0.1-1.1 s, docs/px4.md), for the coast the safety layer plans for.
const FAILSAFE_REACTION_S: f32 = 0.5;

/// The configuration with `safety.link_loss_coast_s` raised to what the autopilot's
/// COM_OF_LOSS_T says, when it says more.
async fn with_autopilot_coast(
    mut config: Config,
    vehicle: &Vehicle,
    log: &FlightLog,
    event: &impl Fn(&FlightLog, &'static str, String),
) -> Config {
    let configured = config.safety.link_loss_coast_s;
    match vehicle.read_param("COM_OF_LOSS_T").await {
        Ok(Some(t)) if t.is_finite() && t >= 0.0 => {
            let needed = t as f32 + FAILSAFE_REACTION_S;
            if needed > configured {
                config.safety.link_loss_coast_s = needed.min(10.0);
                event(
                    log,
                    "safety",
                    format!(
                        "COM_OF_LOSS_T is {t:.1} s: planning for {:.1} s of coasting after a link loss (configured {configured:.1} s)",
                        config.safety.link_loss_coast_s
                    ),
                );
            }
        }
        other => event(
            log,
            "safety",
            format!(
                "COM_OF_LOSS_T not read ({}): planning for the configured {configured:.1} s of coasting",
                match other {
                    Ok(_) => "no usable value".to_string(),
                    Err(e) => e.to_string(),
                }
            ),
        ),
    }
    config
}

/// The vehicle's mode when it is already armed and off the ground (a landed state not yet
/// reported counts as in the air: arming and taking off again would be worse).
async fn airborne_at_start(vehicle: &Vehicle) -> Option<&'static str> {
    if !vehicle.state().armed {
        return None;
    }
    let s = vehicle
        .wait_for("landed state", Duration::from_secs(2), |s| {
            s.landed.is_some()
        })
        .await
        .unwrap_or_else(|_| vehicle.state());
    (s.armed && s.landed != Some(MavLandedState::MAV_LANDED_STATE_ON_GROUND))
        .then(|| s.mode.map_or("unknown mode", |m| m.name()))
}

/// Waits for the pre-arm checks, then arms.
async fn arm(
    vehicle: &Vehicle,
    log: &FlightLog,
    event: &impl Fn(&FlightLog, &'static str, String),
) -> anyhow::Result<()> {
    // PX4 fails its pre-arm checks for a few seconds after boot.
    vehicle
        .wait_armable(Duration::from_secs(30))
        .await
        .context("pre-arm checks")?;
    retry_temporarily_rejected(|| vehicle.arm())
        .await
        .context("arm")?;
    event(log, "armed", String::new());
    Ok(())
}

/// Waits for the control loop's offboard climb to `h` metres.
async fn climb(
    events: &mut tokio::sync::mpsc::UnboundedReceiver<LoopEvent>,
    log: &FlightLog,
    event: &impl Fn(&FlightLog, &'static str, String),
    h: f32,
) -> anyhow::Result<()> {
    let climbed = tokio::time::timeout(Duration::from_secs_f32(10.0 + 4.0 * h), async {
        loop {
            match events.recv().await {
                Some(LoopEvent::ClimbDone) => return Ok(()),
                Some(LoopEvent::LandNow(why)) => bail!("during the climb: {why}"),
                Some(LoopEvent::Degraded(why)) => {
                    event(log, "degraded", format!("hovering in the climb: {why}"))
                }
                Some(LoopEvent::Recovered) => event(log, "recovered", String::new()),
                // Goals and legs only come while guiding.
                Some(_) => {}
                None => bail!("control loop ended during the climb"),
            }
        }
    })
    .await;
    match climbed {
        Ok(r) => r,
        Err(_) => bail!("offboard climb to {h} m timed out"),
    }
}

/// Lands (unless down already) and disarms; true when the vehicle ended landed and disarmed,
/// with the touch-down time when this call landed it.
async fn land_and_disarm(vehicle: &Vehicle, log: &FlightLog) -> (bool, Option<u64>) {
    let s = vehicle.state();
    let mut touchdown = None;
    if s.armed && s.landed != Some(MavLandedState::MAV_LANDED_STATE_ON_GROUND) {
        match vehicle.land(Duration::from_secs(30)).await {
            Ok(()) => touchdown = Some(monotonic_now_ns()),
            Err(e) => log.log(LogRecord::Event {
                t_ns: monotonic_now_ns(),
                kind: "land_failed",
                text: e.to_string(),
            }),
        }
    }
    if vehicle.state().armed {
        let _ = vehicle.disarm().await;
    }
    let ok = vehicle
        .wait_for("landed and disarmed", Duration::from_secs(5), |s| {
            !s.armed && s.landed == Some(MavLandedState::MAV_LANDED_STATE_ON_GROUND)
        })
        .await
        .is_ok();
    (ok, touchdown)
}

/// Runs `op` again, once a second and five times at most, while PX4 answers
/// TEMPORARILY_REJECTED: measured on PX4 SIH with EKF2 on vision, arming and OFFBOARD on the
/// ground are now and then refused for a second or two after the pre-arm checks pass.
async fn retry_temporarily_rejected<F, Fut>(mut op: F) -> Result<(), mavlink_bridge::CommandError>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Result<(), mavlink_bridge::CommandError>>,
{
    let mut tries = 0;
    loop {
        match op().await {
            Err(mavlink_bridge::CommandError::Denied {
                result: mavlink::dialects::common::MavResult::MAV_RESULT_TEMPORARILY_REJECTED,
                ..
            }) if tries < 5 => {
                tries += 1;
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
            r => return r,
        }
    }
}
