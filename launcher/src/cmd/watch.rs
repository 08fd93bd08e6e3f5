//! `sar watch`: a ground station's view of a fleet. Each flight process publishes its status
//! on `sar/vN/status` (10 Hz); on a ground host the relay brings it over the network
//! (`relay in --back status` on each vehicle, `relay out --back status` here). This command
//! reads every vehicle's status from iceoryx2, prints a line per vehicle every few seconds,
//! serves the fleet live over the Foxglove WebSocket protocol (the arena, each vehicle with its
//! trail, its target and a label, its pose and its status), and says what it saw when it
//! stops: on SIGINT or SIGTERM, or with `--until-gone` once every vehicle was seen and went
//! silent (its flight ended).

use anyhow::Context;
use flight::log::scene::{map_scene, nwu, pose_nwu, rgba, stamp, yaw_quat};
use flight::vocab::Phase;
use foxglove::schemas::{
    LinePrimitive, Point3, PoseInFrame, SceneEntity, SceneUpdate, SpherePrimitive, TextPrimitive,
    Vector3,
};
use foxglove::{Channel, ChannelBuilder, Context as FoxgloveContext};
use perception::samples::{VehicleStatus, STATUS_DEGRADED, STATUS_HAS_TARGET};
use perception::stream::Freshness;
use perception::time::monotonic_now_ns;
use perception::transport::{SensorNode, SensorSubscriber, Stream};
use serde::Serialize;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

/// `sar watch` options.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// The vehicles' system ids, comma-separated.
    #[arg(long, required = true, value_delimiter = ',',
          value_parser = clap::value_parser!(u8).range(1..=254))]
    vehicles: Vec<u8>,
    /// The arena to draw under them (a map file, `world/maps/README.md`).
    #[arg(long)]
    map: Option<PathBuf>,
    /// Serve the view over the Foxglove WebSocket protocol here (loopback by default: the
    /// protocol has no authentication).
    #[arg(long, default_value = "127.0.0.1:8766")]
    live: SocketAddr,
    /// Write what was seen of each vehicle as JSON here when stopped.
    #[arg(long)]
    summary_json: Option<PathBuf>,
    /// Stop once every vehicle was seen and its status went dead (no sample for 2 s, or
    /// no publisher).
    #[arg(long)]
    until_gone: bool,
}

/// How often the subscribers are read (the status comes at 10 Hz).
const POLL: Duration = Duration::from_millis(50);
/// How often the console gets a line per vehicle, and a late Foxglove client the arena.
const REPORT_EVERY_NS: u64 = 5_000_000_000;
/// Positions kept for a vehicle's trail (a minute at 10 Hz).
const TRAIL: usize = 600;

/// A vehicle's status as the view shows it (`/fleet/vN/status`).
#[derive(Clone, PartialEq, foxglove::Encode)]
struct FleetStatus {
    /// System id.
    system_id: u32,
    /// Stamp of the decision reported, CLOCK_MONOTONIC ns.
    stamp_ns: u64,
    /// Sequence number.
    seq: u64,
    /// The control loop's phase.
    phase: String,
    /// Sensors stale: hovering or landing.
    degraded: bool,
    /// Goals reached.
    goals_reached: u32,
    /// Goals of the mission.
    goal_count: u32,
    /// Team leg being flown.
    leg_id: u32,
    /// Estimated position, NED, m.
    pos_ned_m: Vec<f32>,
    /// Waypoint flown to, NED, m (the position when none).
    target_ned_m: Vec<f32>,
    /// Last setpoint, body FRD, m/s.
    setpoint_body_frd_m_s: Vec<f32>,
}

/// One vehicle: its subscriber, its channels and what was seen.
struct Watched {
    id: u8,
    _node: SensorNode,
    sub: SensorSubscriber<VehicleStatus>,
    pose: Channel<PoseInFrame>,
    status: Channel<FleetStatus>,
    trail: std::collections::VecDeque<[f32; 3]>,
    seen: Seen,
}

/// What was seen of one vehicle (the summary).
#[derive(Debug, Clone, Default, Serialize)]
struct Seen {
    system_id: u8,
    received: u64,
    rejected: u64,
    gaps: u64,
    phases: Vec<String>,
    last: Option<LastStatus>,
    max_goals_reached: u16,
    legs: Vec<u32>,
    distance_m: f32,
    degraded_samples: u64,
    gone: bool,
}

/// The last status of a vehicle, as the summary writes it.
#[derive(Debug, Clone, Serialize)]
struct LastStatus {
    stamp_ns: u64,
    seq: u64,
    phase: String,
    pos_ned_m: [f32; 3],
    goals_reached: u16,
    goal_count: u16,
    leg_id: u32,
}

fn phase_name(p: u8) -> String {
    format!("{:?}", Phase::from_u8(p)).to_lowercase()
}

impl Watched {
    fn open(id: u8, ctx: &Arc<FoxgloveContext>) -> anyhow::Result<Self> {
        let node = SensorNode::new(&format!("sar-watch-v{id}"), id)
            .with_context(|| format!("iceoryx2 node for vehicle {id}"))?;
        let sub = node
            .subscriber::<VehicleStatus>(Stream::Status)
            .with_context(|| format!("sar/v{id}/status"))?;
        Ok(Self {
            id,
            _node: node,
            sub,
            pose: ChannelBuilder::new(format!("/fleet/v{id}/pose"))
                .context(ctx)
                .build(),
            status: ChannelBuilder::new(format!("/fleet/v{id}/status"))
                .context(ctx)
                .build(),
            trail: std::collections::VecDeque::with_capacity(TRAIL),
            seen: Seen {
                system_id: id,
                ..Seen::default()
            },
        })
    }

    /// Takes every status waiting; true when one came.
    fn take(&mut self) -> bool {
        let mut any = false;
        while let Some(s) = self.sub.receive() {
            any = true;
            self.record(&s);
        }
        let st = self.sub.stats();
        (self.seen.received, self.seen.rejected, self.seen.gaps) =
            (st.received, st.rejected, st.gaps);
        any
    }

    fn record(&mut self, s: &VehicleStatus) {
        let phase = phase_name(s.phase);
        if self.seen.phases.last() != Some(&phase) {
            self.seen.phases.push(phase.clone());
        }
        if s.leg_id != 0 && self.seen.legs.last() != Some(&s.leg_id) {
            self.seen.legs.push(s.leg_id);
        }
        if let Some(prev) = self.trail.back() {
            let d: f32 = (0..3).map(|i| (s.pos_ned_m[i] - prev[i]).powi(2)).sum();
            self.seen.distance_m += d.sqrt();
        }
        if self.trail.len() == TRAIL {
            self.trail.pop_front();
        }
        self.trail.push_back(s.pos_ned_m);
        self.seen.max_goals_reached = self.seen.max_goals_reached.max(s.goals_reached);
        self.seen.degraded_samples += u64::from(s.flags & STATUS_DEGRADED != 0);
        self.seen.last = Some(LastStatus {
            stamp_ns: s.header.stamp_ns,
            seq: s.header.seq,
            phase: phase.clone(),
            pos_ned_m: s.pos_ned_m,
            goals_reached: s.goals_reached,
            goal_count: s.goal_count,
            leg_id: s.leg_id,
        });
        let t = s.header.stamp_ns;
        self.pose.log_with_time(
            &PoseInFrame {
                timestamp: stamp(t),
                frame_id: "map".into(),
                pose: pose_nwu(s.pos_ned_m, yaw_quat(s.yaw_rad)),
            },
            t,
        );
        self.status.log_with_time(
            &FleetStatus {
                system_id: u32::from(self.id),
                stamp_ns: t,
                seq: s.header.seq,
                phase,
                degraded: s.flags & STATUS_DEGRADED != 0,
                goals_reached: u32::from(s.goals_reached),
                goal_count: u32::from(s.goal_count),
                leg_id: s.leg_id,
                pos_ned_m: s.pos_ned_m.to_vec(),
                target_ned_m: s.target_ned_m.to_vec(),
                setpoint_body_frd_m_s: s.setpoint_body_frd_m_s.to_vec(),
            },
            t,
        );
    }

    /// The vehicle in the 3D view: a sphere, its trail, a line to its target, a label.
    fn entity(&self, now_ns: u64) -> Option<SceneEntity> {
        let last = self.sub.latest()?;
        // One hue per vehicle, so a trail is told from another.
        let hue = f64::from(self.id % 6) / 6.0;
        let (r, g, b) = (
            0.5 + 0.5 * (std::f64::consts::TAU * hue).cos(),
            0.5 + 0.5 * (std::f64::consts::TAU * (hue + 0.33)).cos(),
            0.5 + 0.5 * (std::f64::consts::TAU * (hue + 0.67)).cos(),
        );
        let point = |p: &[f32; 3]| {
            let v = nwu(*p);
            Point3 {
                x: v.x,
                y: v.y,
                z: v.z,
            }
        };
        let flat = |p| pose_nwu(p, yaw_quat(0.0));
        let mut lines = vec![LinePrimitive {
            r#type: 0,
            pose: flat([0.0; 3]),
            thickness: 0.03,
            points: self.trail.iter().map(point).collect(),
            color: rgba(r, g, b, 0.8),
            ..LinePrimitive::default()
        }];
        if last.flags & STATUS_HAS_TARGET != 0 {
            lines.push(LinePrimitive {
                r#type: 0,
                pose: flat([0.0; 3]),
                thickness: 0.015,
                points: vec![point(&last.pos_ned_m), point(&last.target_ned_m)],
                color: rgba(r, g, b, 0.4),
                ..LinePrimitive::default()
            });
        }
        let label = format!(
            "v{} {}{} {}/{}",
            self.id,
            phase_name(last.phase),
            if last.flags & STATUS_DEGRADED != 0 {
                " (degraded)"
            } else {
                ""
            },
            last.goals_reached,
            last.goal_count
        );
        let above = [
            last.pos_ned_m[0],
            last.pos_ned_m[1],
            last.pos_ned_m[2] - 0.6,
        ];
        Some(SceneEntity {
            timestamp: stamp(now_ns),
            frame_id: "map".into(),
            id: format!("v{}", self.id),
            frame_locked: true,
            spheres: vec![SpherePrimitive {
                pose: pose_nwu(last.pos_ned_m, yaw_quat(last.yaw_rad)),
                size: Some(Vector3 {
                    x: 0.5,
                    y: 0.5,
                    z: 0.2,
                }),
                color: rgba(r, g, b, 1.0),
            }],
            lines,
            texts: vec![TextPrimitive {
                pose: flat(above),
                billboard: true,
                font_size: 14.0,
                scale_invariant: true,
                color: rgba(1.0, 1.0, 1.0, 1.0),
                text: label,
            }],
            ..SceneEntity::default()
        })
    }

    fn line(&self) -> String {
        match &self.seen.last {
            None => format!("v{}: not seen yet", self.id),
            Some(l) => format!(
                "v{}: {:<10} at ({:6.2}, {:6.2}, {:6.2}) m  goals {}/{}  leg {}  {} statuses",
                self.id,
                l.phase,
                l.pos_ned_m[0],
                l.pos_ned_m[1],
                l.pos_ned_m[2],
                l.goals_reached,
                l.goal_count,
                l.leg_id,
                self.seen.received
            ),
        }
    }
}

/// Runs the view until stopped; Ok(true) when every vehicle was seen.
///
/// # Errors
/// An unreadable map, no iceoryx2, a live address that cannot be bound.
pub fn run(args: Args) -> anyhow::Result<bool> {
    let world = args
        .map
        .as_deref()
        .map(|p| world::World::from_file(p).with_context(|| format!("map {}", p.display())))
        .transpose()?;
    let ctx = FoxgloveContext::new();
    let mut ids = args.vehicles.clone();
    ids.sort_unstable();
    ids.dedup();
    let mut fleet = ids
        .iter()
        .map(|&id| Watched::open(id, &ctx))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let map: Channel<SceneUpdate> = ChannelBuilder::new("/map").context(&ctx).build();
    let scene: Channel<SceneUpdate> = ChannelBuilder::new("/fleet").context(&ctx).build();
    let server = foxglove::WebSocketServer::new()
        .name("sar watch")
        .context(&ctx)
        .bind(args.live.ip().to_string(), args.live.port())
        .start_blocking()
        .with_context(|| format!("serving the live view on {}", args.live))?;
    eprintln!(
        "sar watch: vehicles {ids:?}; live view ws://{} (Foxglove: Open connection); \
         SIGINT or SIGTERM stops",
        args.live
    );
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("runtime")?;
    rt.block_on(async {
        use tokio::signal::unix::{signal, SignalKind};
        let mut term = signal(SignalKind::terminate()).context("SIGTERM handler")?;
        let mut int = signal(SignalKind::interrupt()).context("SIGINT handler")?;
        let mut tick = tokio::time::interval(POLL);
        let mut last_report = 0u64;
        loop {
            tokio::select! {
                _ = term.recv() => break,
                _ = int.recv() => break,
                _ = tick.tick() => {}
            }
            let now = monotonic_now_ns();
            let mut changed = false;
            for v in &mut fleet {
                changed |= v.take();
            }
            if changed {
                scene.log_with_time(
                    &SceneUpdate {
                        deletions: Vec::new(),
                        entities: fleet.iter().filter_map(|v| v.entity(now)).collect(),
                    },
                    now,
                );
            }
            if now.saturating_sub(last_report) >= REPORT_EVERY_NS {
                last_report = now;
                if let Some(w) = &world {
                    map.log_with_time(&map_scene(w, now), now);
                }
                for v in &fleet {
                    eprintln!("{}", v.line());
                }
            }
            for v in &mut fleet {
                v.seen.gone = v.seen.last.is_some() && v.sub.freshness(now) == Freshness::Dead;
            }
            if args.until_gone && fleet.iter().all(|v| v.seen.gone) {
                break;
            }
        }
        anyhow::Ok(())
    })?;
    server.stop().wait_blocking();
    for v in &fleet {
        eprintln!("{}", v.line());
    }
    let seen: Vec<Seen> = fleet.iter().map(|v| v.seen.clone()).collect();
    if let Some(p) = &args.summary_json {
        let text = serde_json::to_string_pretty(&serde_json::json!({ "vehicles": seen }))?;
        std::fs::write(p, text).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(seen.iter().all(|s| s.last.is_some()))
}
