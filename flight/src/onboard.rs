//! The onboard process: connects to PX4, starts the control loop thread, drives the
//! [`crate::supervisor`] through the mission (arm, take off, offboard, land, disarm), logs
//! telemetry, and reports the outcome.

use crate::config::{signing_key, Config, GuidanceKind, Limits};
use crate::control::{ControlLoop, PhaseCell, Subscribers};
use crate::log::{FlightLog, LogRecord};
use crate::mission::{Mission, Waypoint};
use crate::supervisor::{Action, Command, Input, Supervisor, VehicleView};
use crate::vocab::{LoopEvent, LoopStats, Setup};
use anyhow::{bail, Context};
use mavlink::dialects::common::{
    MavLandedState, MavMessage, ATTITUDE_DATA, ATTITUDE_QUATERNION_DATA, LOCAL_POSITION_NED_DATA,
    SYS_STATUS_DATA,
};
use mavlink::MessageData;
use mavlink_bridge::{BridgeConfig, SetpointStreamer, Vehicle};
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
            "outcome:        {}\nguidance:       {}\ngoals reached:  {} / {}\ncollisions:     {}\nflight time:    {:.1} s\npath length:    {:.1} m\nmin clearance:  {:.2} m (scan, from the vehicle centre)\nlanded+disarmed:{}\ndecisions:      {} (emergency overrides {}, 3D filter changed {}, degraded {})\nrejected samples (imu, scan, fwd, down, pose, up): {:?}\nsample stamp to setpoint: median {:.1} us, p99 {:.1} us (with the SITL, stamps lag up to one 2.5 ms physics tick; see docs/benchmarks.md)\ndecision compute: median {:.1} us, p99 {:.1} us\nlog:            {} ({} records dropped)\n",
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
async fn request_telemetry(vehicle: &Vehicle, log: &FlightLog) {
    for (id, interval) in TELEMETRY {
        if let Err(e) = vehicle.set_message_interval(id, interval).await {
            note(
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
/// Setup failures: a policy that does not load, no sensor transport, no log file, no vehicle
/// on the link. Nothing has flown when one comes back.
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
    let mission = mission_of(&config, &world, start_index, team_server.is_some());
    let (guidance, limits) = guidance_of(&config)?;
    let guidance_name = guidance.name().to_string();
    let config = Config { limits, ..config };
    let setup = Setup::of(&config, &mission, team_server.is_some(), &guidance_name);
    let log = Arc::new(
        FlightLog::create(&config.log_dir, &world, monotonic_now_ns(), &setup)
            .context("flight log")?,
    );
    // The live view lasts as long as this handle: the whole flight.
    let _live = serve_live(&config, &log).await?;
    match rotated {
        Ok(0) => {}
        Ok(n) => note(
            &log,
            "log",
            format!("removed the logs of {n} old flight(s)"),
        ),
        Err(e) => note(&log, "log", format!("old logs not rotated: {e}")),
    }
    let (vehicle, config) = connect(config, &setup, &log).await?;
    let collisions = Arc::new(AtomicU64::new(0));
    let log_tasks = spawn_log_tasks(&vehicle, &log, &collisions);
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
    let streamer = Arc::new(SetpointStreamer::start(
        &vehicle,
        50.0,
        Duration::from_millis(200),
    ));
    let (mut control, legs) =
        start_control(&config, mission, guidance, &vehicle, &streamer, &log, &team)?;
    let mut supervisor = Supervisor::new(
        config.mission.takeoff,
        config.mission.takeoff_height_m,
        config.mission.timeout_s,
        team.is_some(),
        &guidance_name,
    );
    let airborne = airborne_at_start(&vehicle).await;
    let started = Instant::now();
    let parts = Parts {
        vehicle,
        streamer,
        log: log.clone(),
        phase: control.phase.clone(),
        decisions: control.decisions.clone(),
        collisions: collisions.clone(),
        legs,
    };
    drive(
        &mut supervisor,
        &parts,
        &mut control.events,
        &mut team,
        airborne,
    )
    .await?;
    // The streamer hovers no one once the summary is written; drop it with the parts.
    drop(parts);
    control.stop.store(true, Ordering::Relaxed);
    let loop_stats = loop_figures(control.stats, &log).await;
    let (landed_disarmed, touchdown_ns) = supervisor.landed();
    let summary = FlightSummary {
        guidance: guidance_name,
        goals: (loop_stats.goals_reached, loop_stats.goal_count),
        collisions: collisions.load(Ordering::Relaxed),
        flight_time_s: started.elapsed().as_secs_f32(),
        path_length_m: loop_stats.path_length_m,
        min_clearance_m: loop_stats.min_clearance_m,
        landed_disarmed,
        abort_reason: supervisor.abort_reason().map(str::to_string),
        log_path: log.path().to_path_buf(),
        log_dropped: log.dropped(),
        log_error: None,
        plot_path: None,
        loop_stats,
        touchdown_ns,
    };
    Ok(close_log(summary, log, log_tasks).await)
}

/// The map's mission from `start_index`, or an empty one that the team server's legs fill.
fn mission_of(config: &Config, world: &World, start_index: usize, team: bool) -> Mission {
    let m = &config.mission;
    if team {
        Mission::empty(m.goal_tolerance_m, m.goal_height_tolerance_m)
    } else {
        Mission::from_world(
            world,
            start_index,
            m.takeoff_height_m,
            m.goal_tolerance_m,
            m.goal_height_tolerance_m,
        )
    }
}

/// Logs an event and says it on stderr.
fn note(log: &FlightLog, kind: &'static str, text: String) {
    eprintln!("flight: {kind}: {text}");
    log.log(LogRecord::Event {
        t_ns: monotonic_now_ns(),
        kind,
        text,
    });
}

/// The live Foxglove view, when configured.
async fn serve_live(
    config: &Config,
    log: &FlightLog,
) -> anyhow::Result<Option<foxglove::WebSocketServerHandle>> {
    let Some(addr) = config.live else {
        return Ok(None);
    };
    let server = log
        .serve_live(addr)
        .await
        .with_context(|| format!("live view on {addr}"))?;
    eprintln!(
        "flight: live: Foxglove WebSocket on ws://{}:{} (Foxglove: Open connection)",
        addr.ip(),
        server.port()
    );
    Ok(Some(server))
}

/// Connects to the autopilot: the link, the telemetry rates, the coast its link-loss failsafe
/// needs, the estimator's origin when configured. Returns the vehicle and the configuration
/// as the autopilot raised it.
async fn connect(
    config: Config,
    setup: &Setup,
    log: &FlightLog,
) -> anyhow::Result<(Vehicle, Config)> {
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
    note(
        log,
        "connected",
        format!("vehicle {} on {}", config.system_id, config.mavlink_url),
    );
    request_telemetry(&vehicle, log).await;
    let config = with_autopilot_coast(config, &vehicle, log).await;
    if config.safety != setup.safety {
        // Replay must decide with the raised setting too.
        log.log(LogRecord::Setup(Box::new(Setup {
            safety: config.safety,
            ..setup.clone()
        })));
    }
    if let Some([lat, lon, alt]) = config.vision.global_origin {
        vehicle
            .set_global_origin(lat, lon, alt)
            .await
            .context("estimator origin")?;
        note(log, "origin", format!("{lat:.7}, {lon:.7}, {alt:.1} m"));
    }
    Ok((vehicle, config))
}

/// Crash reports (counted in `collisions`) and telemetry into the log, until aborted.
fn spawn_log_tasks(
    vehicle: &Vehicle,
    log: &Arc<FlightLog>,
    collisions: &Arc<AtomicU64>,
) -> [tokio::task::JoinHandle<()>; 2] {
    let statustext = {
        let mut frames = vehicle.link().subscribe();
        let (log, collisions) = (log.clone(), collisions.clone());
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
    let telemetry = {
        let (vehicle, log) = (vehicle.clone(), log.clone());
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_millis(100));
            let mut last_mode = None;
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
    [statustext, telemetry]
}

/// Where team legs go to the control loop (id, waypoints).
type Legs = mpsc::Sender<(u32, Vec<Waypoint>)>;

/// The running control loop, as the supervisor sees it.
struct Control {
    phase: Arc<PhaseCell>,
    stop: Arc<AtomicBool>,
    decisions: Arc<AtomicU64>,
    events: tokio::sync::mpsc::UnboundedReceiver<LoopEvent>,
    /// The loop's figures come back on a channel, not through `join`: a loop stuck in a call
    /// must not keep the vehicle from landing.
    stats: tokio::sync::oneshot::Receiver<LoopStats>,
}

/// Starts the control loop thread on its own sensor ports; returns it, and where team legs
/// go to it.
#[allow(clippy::too_many_arguments)]
fn start_control(
    config: &Config,
    mission: Mission,
    guidance: Box<dyn Guidance + Send>,
    vehicle: &Vehicle,
    streamer: &Arc<SetpointStreamer>,
    log: &Arc<FlightLog>,
    team: &Option<team_link::client::TeamClient>,
) -> anyhow::Result<(Control, Legs)> {
    let (legs_tx, legs_rx) = mpsc::channel::<(u32, Vec<Waypoint>)>();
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
                vehicle,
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
        Some(Ok(())) => note(
            log,
            "realtime",
            format!("control thread at SCHED_FIFO priority {priority}"),
        ),
        Some(Err(e)) => note(
            log,
            "realtime",
            format!("control thread stays at normal priority: {e}"),
        ),
        None => {}
    }
    if let Err(e) = opened {
        bail!("sensor transport: {e}");
    }
    // Events arrive on a std channel (the loop never touches async code); relay them.
    let (async_tx, async_rx) = tokio::sync::mpsc::unbounded_channel();
    std::thread::spawn(move || {
        while let Ok(e) = ev_rx.recv() {
            if async_tx.send(e).is_err() {
                return;
            }
        }
    });
    let control = Control {
        phase,
        stop,
        decisions,
        events: async_rx,
        stats: stats_rx,
    };
    Ok((control, legs_tx))
}

/// What the supervisor's actions act on.
struct Parts {
    vehicle: Vehicle,
    streamer: Arc<SetpointStreamer>,
    log: Arc<FlightLog>,
    phase: Arc<PhaseCell>,
    decisions: Arc<AtomicU64>,
    collisions: Arc<AtomicU64>,
    legs: Legs,
}

/// A command in flight; it answers as the supervisor's input.
type Pending = std::pin::Pin<Box<dyn std::future::Future<Output = Input> + Send>>;

/// The supervisor's driver: turns MAVLink, control-loop, team-link, timer and signal events
/// into [`Supervisor::step`] calls and carries out the actions, until the flight is over.
async fn drive(
    supervisor: &mut Supervisor,
    parts: &Parts,
    events: &mut tokio::sync::mpsc::UnboundedReceiver<LoopEvent>,
    team: &mut Option<team_link::client::TeamClient>,
    airborne: Option<&'static str>,
) -> anyhow::Result<()> {
    use tokio::signal::unix::{signal, SignalKind};
    // One stream each, made once: a signal between two iterations is kept, not lost.
    let mut int = signal(SignalKind::interrupt()).context("Ctrl-C handler")?;
    let mut term = signal(SignalKind::terminate()).context("SIGTERM handler")?;
    let t0 = Instant::now();
    let mut state = parts.vehicle.watch_state();
    let mut seen = view_of(&state.borrow_and_update());
    let mut inputs =
        std::collections::VecDeque::from([Input::Vehicle(seen), Input::Connected { airborne }]);
    let mut pending: Option<Pending> = None;
    let mut tick = tokio::time::interval(Duration::from_millis(250));
    // The client sends at 10 Hz: team-mates avoid each other from these.
    let mut position_tick = tokio::time::interval(Duration::from_millis(100));
    let team_position = team.as_ref().map(|c| c.position.clone());
    let mut crashes = 0;
    let mut state_open = true;
    loop {
        while let Some(input) = inputs.pop_front() {
            for action in supervisor.step(input, t0.elapsed()) {
                match action {
                    Action::Run(c) => pending = Some(run_command(parts, c)),
                    Action::LoopPhase(p) => parts.phase.set(p),
                    Action::Leg { id, waypoints } => {
                        let _ = parts.legs.send((id, waypoints));
                    }
                    Action::Reached(id) => {
                        if let Some(c) = team.as_ref() {
                            let _ = c.reached.send(id);
                        }
                    }
                    Action::Event(kind, text) => note(&parts.log, kind, text),
                    Action::Finish => return Ok(()),
                }
            }
        }
        let input = tokio::select! {
            i = async {
                match pending.as_mut() {
                    Some(f) => f.await,
                    None => std::future::pending().await,
                }
            } => {
                pending = None;
                i
            }
            e = events.recv() => e.map_or(Input::LoopEnded, Input::Loop),
            i = async {
                match team.as_mut() {
                    Some(c) => c.instructions.recv().await,
                    None => std::future::pending().await,
                }
            } => i.map_or(Input::TeamStopped, Input::Team),
            changed = state.changed(), if state_open => {
                let v = match changed {
                    Ok(()) => view_of(&state.borrow_and_update()),
                    Err(_) => {
                        // The link task is gone: the vehicle is unreachable either way.
                        state_open = false;
                        VehicleView { link_alive: false, ..seen }
                    }
                };
                if v == seen {
                    continue;
                }
                seen = v;
                Input::Vehicle(v)
            }
            _ = tick.tick() => {
                let n = parts.collisions.load(Ordering::Relaxed);
                if n > crashes {
                    crashes = n;
                    Input::Collision
                } else {
                    Input::Tick { decisions: parts.decisions.load(Ordering::Relaxed) }
                }
            }
            _ = position_tick.tick(), if team_position.is_some() => {
                // The server re-tasks from where the vehicle is.
                let st = parts.vehicle.state();
                if let (Some(tx), Some(p)) = (&team_position, st.pos_ned_m) {
                    tx.send_replace(Some(policy::obs::MoverNed {
                        pos_ned_m: p,
                        vel_ned_m_s: st.vel_ned_m_s.unwrap_or_default(),
                    }));
                }
                continue;
            }
            _ = int.recv() => Input::Signal("interrupted (Ctrl-C)"),
            _ = term.recv() => Input::Signal("terminated (SIGTERM)"),
        };
        inputs.push_back(input);
    }
}

/// What the supervisor reads of the bridge's vehicle state.
fn view_of(s: &mavlink_bridge::VehicleState) -> VehicleView {
    VehicleView {
        armed: s.armed,
        mode: s.mode,
        link_alive: s.link_alive,
    }
}

/// Starts `command` on the vehicle; its outcome comes back as the supervisor's input.
fn run_command(parts: &Parts, command: Command) -> Pending {
    let (vehicle, streamer, log) = (
        parts.vehicle.clone(),
        parts.streamer.clone(),
        parts.log.clone(),
    );
    Box::pin(async move {
        let result = match &command {
            // PX4 fails its pre-arm checks for a few seconds after boot.
            Command::WaitArmable => vehicle
                .wait_armable(Duration::from_secs(30))
                .await
                .map(|_| ()),
            Command::Arm => retry_temporarily_rejected(|| vehicle.arm()).await,
            Command::Takeoff(h) => vehicle.takeoff(*h).await,
            Command::Offboard { pre_stream, retry } => match retry {
                true => {
                    retry_temporarily_rejected(|| vehicle.start_offboard(&streamer, *pre_stream))
                        .await
                }
                false => vehicle.start_offboard(&streamer, *pre_stream).await,
            },
            Command::Land => {
                let (landed_disarmed, touchdown_ns) = land_and_disarm(&vehicle, &log).await;
                return Input::Down {
                    landed_disarmed,
                    touchdown_ns,
                };
            }
        };
        Input::Done(command, result.map_err(|e| error_chain(&e)))
    })
}

/// An error with its causes, as anyhow's `{:#}` writes them.
fn error_chain(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        text.push_str(": ");
        text.push_str(&s.to_string());
        source = s.source();
    }
    text
}

/// How long the landed vehicle's mission waits for the control loop's figures. The vehicle is
/// down by then, so waiting costs nothing; one loaded CI run lost the figures waiting 3 s.
const STATS_WAIT: Duration = Duration::from_secs(10);

/// The control loop's figures, once it has stopped (empty if it cannot give them).
async fn loop_figures(
    stats: tokio::sync::oneshot::Receiver<LoopStats>,
    log: &FlightLog,
) -> LoopStats {
    match tokio::time::timeout(STATS_WAIT, stats).await {
        Ok(Ok(stats)) => stats,
        Ok(Err(_)) => {
            note(
                log,
                "control",
                "the control loop ended without its figures (it panicked); they are lost".into(),
            );
            LoopStats::default()
        }
        Err(_) => {
            note(
                log,
                "control",
                format!(
                    "the control loop did not stop within {} s; its figures are lost",
                    STATS_WAIT.as_secs()
                ),
            );
            LoopStats::default()
        }
    }
}

/// Writes the outcome into the log and closes it: a log that could not be written (a full
/// disk) does not lose the flight's summary, since the vehicle is down either way.
async fn close_log(
    mut summary: FlightSummary,
    log: Arc<FlightLog>,
    tasks: [tokio::task::JoinHandle<()>; 2],
) -> FlightSummary {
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
    // The logging tasks hold the last other references to the log: stop them, then close it.
    for t in tasks {
        t.abort();
        let _ = t.await;
    }
    if let Ok(log) = Arc::try_unwrap(log) {
        if let Err(e) = log.finish() {
            eprintln!("flight: log: {e} (the log ends at its last complete chunk)");
            summary.log_error = Some(e.to_string());
        }
    }
    summary
}

/// What the autopilot's failsafe adds to COM_OF_LOSS_T before it acts, seconds (PX4 SIH:
/// 0.1-1.1 s, docs/px4.md), for the coast the safety layer plans for.
const FAILSAFE_REACTION_S: f32 = 0.5;

/// The configuration with `safety.link_loss_coast_s` raised to what the autopilot's
/// COM_OF_LOSS_T says, when it says more.
async fn with_autopilot_coast(mut config: Config, vehicle: &Vehicle, log: &FlightLog) -> Config {
    let configured = config.safety.link_loss_coast_s;
    match vehicle.read_param("COM_OF_LOSS_T").await {
        Ok(Some(t)) if t.is_finite() && t >= 0.0 => {
            let needed = t as f32 + FAILSAFE_REACTION_S;
            if needed > configured {
                config.safety.link_loss_coast_s = needed.min(10.0);
                note(
                    log,
                    "safety",
                    format!(
                        "COM_OF_LOSS_T is {t:.1} s: planning for {:.1} s of coasting after a link loss (configured {configured:.1} s)",
                        config.safety.link_loss_coast_s
                    ),
                );
            }
        }
        other => note(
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
