//! MCAP flight logs that open in Foxglove, written through the Foxglove SDK: Foxglove's
//! well-known schemas in protobuf where Foxglove has a panel for the data (LaserScan, RawImage
//! with CameraCalibration, PoseInFrame, FrameTransform, SceneUpdate, Log), and our own typed
//! protobuf channels ([`schema`]) for the rest and for every sample exactly as it arrived.
//! The same channels can also be served live over the Foxglove WebSocket protocol
//! ([`FlightLog::serve_live`]): one context, two sinks.
//!
//! The control loop hands records to a logger thread through a bounded channel (no allocation,
//! no I/O, no lock in the loop); the thread encodes them and the SDK writes lz4 chunks.
//! Chunks are closed at least every second, so a killed process leaves a file readable up to
//! its last finished chunk.
//!
//! Every sample the loop's decider takes is logged at its arrival time (the message's log
//! time), followed by one `/loop/tick` per decision: with the `flight_setup` metadata record,
//! that is what `flight replay` needs to make the same decisions again.
//!
//! Frames: `map` is north-west-up (x north, y west, z up), the right-handed z-up frame Foxglove
//! expects; NED values are converted on the way out. `base_link` is forward-left-up.

pub mod read;
pub mod scene;
pub mod schema;

use scene::{map_scene, nwu, nwu_quat, plan_scene, pose_nwu, stamp, yaw_quat};

use crate::estimator::AltitudeEstimate;
use crate::mission::Waypoint;
use crate::vocab::{Connected, Phase, SetpointSource};
use foxglove::schemas::{
    CameraCalibration, FrameTransform, LaserScan, Log, PoseInFrame, Quaternion, RawImage,
    SceneUpdate,
};
use foxglove::{Channel, ChannelBuilder, Context, McapWriterHandle};
use perception::samples::{DepthImage, ImuSample, LidarScan, SlamPose};
use policy::obs::EstState;
use policy::Action;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::sync::Arc;
use std::time::{Duration, Instant};
use world::World;

/// Records the loop hands to the logger.
#[derive(Debug, Clone)]
pub enum LogRecord {
    /// An IMU sample the decider took, with its arrival time (ns).
    Imu(u64, ImuSample),
    /// A SLAM pose, with its arrival time.
    Pose(u64, SlamPose),
    /// One decision: it takes the samples logged since the previous one.
    Tick {
        /// Decision number, from 1.
        n: u64,
        /// Decision time, ns.
        t_ns: u64,
        /// The supervisor's phase.
        phase: Phase,
        /// Triggered by the last IMU sample (false: the watchdog).
        imu: bool,
        /// Publishers connected.
        connected: Connected,
    },
    /// A team leg taken at decision `tick`.
    Leg {
        /// Decision number.
        tick: u64,
        /// The decision's time, ns.
        t_ns: u64,
        /// Leg id.
        id: u32,
        /// Its waypoints.
        waypoints: Vec<Waypoint>,
    },
    /// The estimate, at `t_ns`.
    Estimate(u64, EstState),
    /// The altitude estimate beside SLAM's own z, stamped on the sensors' clock.
    Altitude(AltitudeEstimate),
    /// The policy's input state vector and its output action.
    Policy {
        /// Time, ns.
        t_ns: u64,
        /// `p_t` of the observation.
        state: [f32; policy::obs::STATE_LEN],
        /// Nearest scan return, metres.
        nearest_m: f32,
        /// The action decided.
        action: Action,
    },
    /// A setpoint the loop sent, after the safety layer.
    Setpoint(SetpointRecord),
    /// A setpoint as a replayed log recorded it (`/setpoint/recorded`, beside the replay's).
    RecordedSetpoint(SetpointRecord),
    /// Vehicle telemetry from MAVLink.
    Telemetry {
        /// Time, ns.
        t_ns: u64,
        /// Armed.
        armed: bool,
        /// Flight mode name.
        mode: &'static str,
        /// Landed state name.
        landed: &'static str,
        /// Position, local NED, metres.
        pos_ned_m: [f32; 3],
        /// Link alive.
        link_alive: bool,
    },
    /// The estimator found a floor change (an `/events` entry `floor_change`, formatted by the
    /// logger thread so the control loop does not allocate).
    FloorChange {
        /// Time, ns.
        t_ns: u64,
        /// The floor's new height, metres up.
        floor_up_m: f32,
    },
    /// Something happened (mode change, goal reached, degraded, outcome...).
    Event {
        /// Time, ns.
        t_ns: u64,
        /// Kind, e.g. `goal_reached`, `degraded`, `outcome`.
        kind: &'static str,
        /// Details.
        text: String,
    },
    /// The setup changed after the log was opened (a setting raised at connect): written as
    /// another `flight_setup` metadata record; readers take the last one.
    Setup(Box<crate::vocab::Setup>),
}

/// The large samples, on a queue of their own: a record is as large as the largest kind it
/// can be, and copying 14 KiB depth images' worth for every IMU sample would cost more than
/// the logging itself.
#[derive(Debug, Clone)]
pub enum SampleRecord {
    /// A scan, with its arrival time.
    Scan(u64, LidarScan),
    /// A forward depth image, with its arrival time.
    DepthForward(u64, DepthImage),
    /// A downward depth image, with its arrival time.
    DepthDown(u64, DepthImage),
    /// An image of the upward ranger, with its arrival time.
    DepthUp(u64, DepthImage),
    /// The team-mates' states the decision at `tick` took (a fixed array: the loop does not
    /// allocate; on the samples' queue, as large as it is), the first `count` current.
    TeamMates {
        /// Decision number.
        tick: u64,
        /// The decision's time, ns.
        t_ns: u64,
        /// How many of `mates` are current.
        count: u8,
        /// Positions and velocities, local NED.
        mates: [policy::obs::MoverNed; team_link::mates::MAX_MATES],
    },
}

/// A setpoint the loop sent and why.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SetpointRecord {
    /// Decision time, ns.
    pub t_ns: u64,
    /// Why it was sent.
    pub source: SetpointSource,
    /// Body velocity (forward, right, down), m/s.
    pub vel_body_frd_m_s: [f32; 3],
    /// Yaw rate, rad/s.
    pub yaw_rate_rad_s: f32,
    /// Safety interventions, as flags: emergency, vz limited, ledge hold, slowed, link-loss
    /// limited, 3D filter.
    pub interventions: [bool; 6],
}

impl SetpointRecord {
    /// The record of setpoint `sp`, sent at the decision at `now_ns` for `source`.
    pub fn new(
        now_ns: u64,
        sp: &crate::safety::SafeSetpoint,
        source: SetpointSource,
        iv: crate::safety::Interventions,
    ) -> Self {
        Self {
            t_ns: now_ns,
            source,
            vel_body_frd_m_s: sp.vel_body_frd_m_s(),
            yaw_rate_rad_s: sp.yaw_rate_rad_s(),
            interventions: [
                iv.emergency,
                iv.vz_limited,
                iv.ledge_hold,
                iv.slowed,
                iv.link_loss_limited,
                iv.filtered,
            ],
        }
    }

    /// As its log message.
    pub fn message(&self) -> schema::Setpoint {
        schema::Setpoint {
            t_ns: self.t_ns,
            source: self.source.name().into(),
            vel_body_frd_m_s: self.vel_body_frd_m_s.to_vec(),
            yaw_rate_rad_s: self.yaw_rate_rad_s,
            emergency: self.interventions[0],
            vz_limited: self.interventions[1],
            ledge_hold: self.interventions[2],
            slowed: self.interventions[3],
            link_loss_limited: self.interventions[4],
            filtered: self.interventions[5],
        }
    }

    /// From its log message; None when it does not make sense.
    pub fn from_message(m: &schema::Setpoint) -> Option<Self> {
        Some(Self {
            t_ns: m.t_ns,
            source: SetpointSource::from_name(&m.source)?,
            vel_body_frd_m_s: m.vel_body_frd_m_s.as_slice().try_into().ok()?,
            yaw_rate_rad_s: m.yaw_rate_rad_s,
            interventions: [
                m.emergency,
                m.vz_limited,
                m.ledge_hold,
                m.slowed,
                m.link_loss_limited,
                m.filtered,
            ],
        })
    }
}

/// Topics and their schema names, as a reader finds them.
pub const TOPICS: [(&str, &str); 27] = [
    ("/imu", "imu.Imu"),
    ("/scan", "foxglove.LaserScan"),
    ("/sensors/scan", "scansample.ScanSample"),
    ("/depth/forward", "foxglove.RawImage"),
    ("/depth/forward/calibration", "foxglove.CameraCalibration"),
    ("/depth/down", "foxglove.RawImage"),
    ("/depth/down/calibration", "foxglove.CameraCalibration"),
    ("/depth/up", "foxglove.RawImage"),
    ("/depth/up/calibration", "foxglove.CameraCalibration"),
    ("/slam/pose", "foxglove.PoseInFrame"),
    ("/sensors/pose", "posesample.PoseSample"),
    ("/estimate", "estimate.Estimate"),
    ("/estimate/pose", "foxglove.PoseInFrame"),
    ("/tf", "foxglove.FrameTransform"),
    ("/estimate/altitude", "altitude.Altitude"),
    ("/policy/input", "policyinput.PolicyInput"),
    ("/policy/output", "action.Action"),
    ("/setpoint", "setpoint.Setpoint"),
    ("/setpoint/recorded", "setpoint.Setpoint"),
    ("/vehicle/telemetry", "telemetry.Telemetry"),
    ("/vehicle/pose", "foxglove.PoseInFrame"),
    ("/events", "foxglove.Log"),
    ("/map", "foxglove.SceneUpdate"),
    ("/mission/plan", "foxglove.SceneUpdate"),
    ("/loop/tick", "tick.Tick"),
    ("/mission/leg", "leg.Leg"),
    ("/team/mates", "teammates.TeamMates"),
];

/// The metadata record that holds the flight's setup (JSON under key `json`).
pub const SETUP_METADATA: &str = "flight_setup";

fn depth_image(d: &DepthImage, frame: &str) -> (RawImage, CameraCalibration) {
    let px = d.pixels();
    let mut bytes = Vec::with_capacity(px.len() * 2);
    for v in px {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    let (fx, fy, cx, cy) = (
        f64::from(d.fx),
        f64::from(d.fy),
        f64::from(d.cx),
        f64::from(d.cy),
    );
    (
        RawImage {
            timestamp: stamp(d.header.stamp_ns),
            frame_id: frame.into(),
            width: d.width,
            height: d.height,
            encoding: "16UC1".into(),
            step: d.width * 2,
            data: bytes.into(),
        },
        CameraCalibration {
            timestamp: stamp(d.header.stamp_ns),
            frame_id: frame.into(),
            width: d.width,
            height: d.height,
            distortion_model: String::new(),
            d: Vec::new(),
            k: vec![fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
            r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: vec![fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
        },
    )
}

fn foxglove_log(t_ns: u64, level: foxglove::schemas::log::Level, name: &str, text: String) -> Log {
    Log {
        timestamp: stamp(t_ns),
        level: level as i32,
        message: text,
        name: name.into(),
        file: String::new(),
        line: 0,
    }
}

/// The logger's channels, one per topic of [`TOPICS`].
struct Channels {
    imu: Channel<schema::Imu>,
    scan: Channel<LaserScan>,
    scan_raw: Channel<schema::ScanSample>,
    fwd: Channel<RawImage>,
    fwd_cal: Channel<CameraCalibration>,
    fwd_cal_last: Option<Vec<f64>>,
    down: Channel<RawImage>,
    down_cal: Channel<CameraCalibration>,
    down_cal_last: Option<Vec<f64>>,
    up: Channel<RawImage>,
    up_cal: Channel<CameraCalibration>,
    up_cal_last: Option<Vec<f64>>,
    pose: Channel<PoseInFrame>,
    pose_raw: Channel<schema::PoseSample>,
    estimate: Channel<schema::Estimate>,
    estimate_pose: Channel<PoseInFrame>,
    tf: Channel<FrameTransform>,
    altitude: Channel<schema::Altitude>,
    policy_in: Channel<schema::PolicyInput>,
    policy_out: Channel<schema::Action>,
    setpoint: Channel<schema::Setpoint>,
    setpoint_recorded: Channel<schema::Setpoint>,
    telemetry: Channel<schema::Telemetry>,
    vehicle_pose: Channel<PoseInFrame>,
    events: Channel<Log>,
    map: Channel<SceneUpdate>,
    plan: Channel<SceneUpdate>,
    tick: Channel<schema::Tick>,
    leg: Channel<schema::Leg>,
    mates: Channel<schema::TeamMates>,
}

impl Channels {
    fn new(ctx: &Arc<Context>) -> Self {
        fn ch<T: foxglove::Encode>(ctx: &Arc<Context>, topic: &str) -> Channel<T> {
            ChannelBuilder::new(topic).context(ctx).build::<T>()
        }
        Self {
            imu: ch(ctx, "/imu"),
            scan: ch(ctx, "/scan"),
            scan_raw: ch(ctx, "/sensors/scan"),
            fwd: ch(ctx, "/depth/forward"),
            fwd_cal: ch(ctx, "/depth/forward/calibration"),
            fwd_cal_last: None,
            down: ch(ctx, "/depth/down"),
            down_cal: ch(ctx, "/depth/down/calibration"),
            down_cal_last: None,
            up: ch(ctx, "/depth/up"),
            up_cal: ch(ctx, "/depth/up/calibration"),
            up_cal_last: None,
            pose: ch(ctx, "/slam/pose"),
            pose_raw: ch(ctx, "/sensors/pose"),
            estimate: ch(ctx, "/estimate"),
            estimate_pose: ch(ctx, "/estimate/pose"),
            tf: ch(ctx, "/tf"),
            altitude: ch(ctx, "/estimate/altitude"),
            policy_in: ch(ctx, "/policy/input"),
            policy_out: ch(ctx, "/policy/output"),
            setpoint: ch(ctx, "/setpoint"),
            setpoint_recorded: ch(ctx, "/setpoint/recorded"),
            telemetry: ch(ctx, "/vehicle/telemetry"),
            vehicle_pose: ch(ctx, "/vehicle/pose"),
            events: ch(ctx, "/events"),
            map: ch(ctx, "/map"),
            plan: ch(ctx, "/mission/plan"),
            tick: ch(ctx, "/loop/tick"),
            leg: ch(ctx, "/mission/leg"),
            mates: ch(ctx, "/team/mates"),
        }
    }

    /// Encodes and writes one large sample (and its Foxglove view).
    fn write_sample(&mut self, rec: &SampleRecord) {
        match rec {
            SampleRecord::TeamMates {
                tick,
                t_ns,
                count,
                mates,
            } => {
                let current = &mates[..usize::from(*count).min(mates.len())];
                self.mates.log_with_time(
                    &schema::TeamMates {
                        tick: *tick,
                        pos_ned_m: current.iter().flat_map(|m| m.pos_ned_m).collect(),
                        vel_ned_m_s: current.iter().flat_map(|m| m.vel_ned_m_s).collect(),
                    },
                    *t_ns,
                );
            }
            SampleRecord::Scan(t, s) => {
                let n = (s.count as usize).min(s.ranges_m.len());
                let ranges = &s.ranges_m[..n];
                // Our sectors run clockwise (FRD); Foxglove's angles run anticlockwise (FLU).
                let end = -(s.angle_min_rad + s.angle_increment_rad * (n.max(1) - 1) as f32);
                self.scan.log_with_time(
                    &LaserScan {
                        timestamp: stamp(s.header.stamp_ns),
                        frame_id: "base_link".into(),
                        pose: pose_nwu(
                            [0.0; 3],
                            Quaternion {
                                w: 1.0,
                                ..Quaternion::default()
                            },
                        ),
                        start_angle: -f64::from(s.angle_min_rad),
                        end_angle: f64::from(end),
                        ranges: ranges.iter().map(|r| f64::from(*r)).collect(),
                        intensities: Vec::new(),
                    },
                    *t,
                );
                self.scan_raw.log_with_time(
                    &schema::ScanSample {
                        stamp_ns: s.header.stamp_ns,
                        seq: s.header.seq,
                        angle_min_rad: s.angle_min_rad,
                        angle_increment_rad: s.angle_increment_rad,
                        range_min_m: s.range_min_m,
                        range_max_m: s.range_max_m,
                        ranges_m: ranges.to_vec(),
                    },
                    *t,
                );
            }
            // The calibration goes first, and only when it changes (the first image, a new
            // camera mode): a reader takes it for every image after it.
            SampleRecord::DepthForward(t, d) => {
                let (img, cal) = depth_image(d, "camera_forward");
                if self.fwd_cal_last.as_ref() != Some(&cal.k) {
                    self.fwd_cal.log_with_time(&cal, *t);
                    self.fwd_cal_last = Some(cal.k);
                }
                self.fwd.log_with_time(&img, *t);
            }
            SampleRecord::DepthDown(t, d) => {
                let (img, cal) = depth_image(d, "camera_down");
                if self.down_cal_last.as_ref() != Some(&cal.k) {
                    self.down_cal.log_with_time(&cal, *t);
                    self.down_cal_last = Some(cal.k);
                }
                self.down.log_with_time(&img, *t);
            }
            SampleRecord::DepthUp(t, d) => {
                let (img, cal) = depth_image(d, "ranger_up");
                if self.up_cal_last.as_ref() != Some(&cal.k) {
                    self.up_cal.log_with_time(&cal, *t);
                    self.up_cal_last = Some(cal.k);
                }
                self.up.log_with_time(&img, *t);
            }
        }
    }

    /// A SLAM pose: Foxglove's pose view and the raw sample.
    fn write_pose(&self, t: &u64, p: &SlamPose) {
        self.pose.log_with_time(
            &PoseInFrame {
                timestamp: stamp(p.header.stamp_ns),
                frame_id: "map".into(),
                pose: pose_nwu(p.pos_ned_m, nwu_quat(p.q_ned_from_body)),
            },
            *t,
        );
        self.pose_raw.log_with_time(
            &schema::PoseSample {
                stamp_ns: p.header.stamp_ns,
                seq: p.header.seq,
                pos_ned_m: p.pos_ned_m.to_vec(),
                q_ned_from_body: p.q_ned_from_body.to_vec(),
                quality: p.quality,
            },
            *t,
        );
    }

    /// A leg: its waypoints and the plan's scene.
    fn write_leg(&self, tick: &u64, t_ns: &u64, id: &u32, waypoints: &[Waypoint]) {
        // On the loop's clock, as every other record (the SDK's default is the wall
        // clock).
        self.leg.log_with_time(
            &schema::Leg {
                tick: *tick,
                id: *id,
                names: waypoints.iter().map(|w| w.name.clone()).collect(),
                pos_ned_m: waypoints.iter().flat_map(|w| w.pos_ned_m).collect(),
                is_goal: waypoints.iter().map(|w| w.is_goal).collect(),
                via: waypoints.iter().map(|w| w.via).collect(),
            },
            *t_ns,
        );
        self.plan
            .log_with_time(&plan_scene(waypoints, *t_ns), *t_ns);
    }

    /// An estimate: the record, its pose and the vehicle's frame for the 3D panel.
    fn write_estimate(&self, t: &u64, e: &EstState) {
        self.estimate.log_with_time(
            &schema::Estimate {
                t_ns: *t,
                pos_ned_m: e.pos_ned_m.to_vec(),
                vel_ned_m_s: e.vel_ned_m_s.to_vec(),
                yaw_rad: e.yaw_rad,
                height_above_floor_m: e.height_above_floor_m,
            },
            *t,
        );
        // Poses and the vehicle frame also feed Foxglove's 3D panel.
        self.estimate_pose.log_with_time(
            &PoseInFrame {
                timestamp: stamp(*t),
                frame_id: "map".into(),
                pose: pose_nwu(e.pos_ned_m, yaw_quat(e.yaw_rad)),
            },
            *t,
        );
        self.tf.log_with_time(
            &FrameTransform {
                timestamp: stamp(*t),
                parent_frame_id: "map".into(),
                child_frame_id: "base_link".into(),
                translation: Some(nwu(e.pos_ned_m)),
                rotation: Some(yaw_quat(e.yaw_rad)),
            },
            *t,
        );
    }

    /// The policy's input and its action.
    fn write_policy(
        &self,
        t_ns: &u64,
        state: &[f32; policy::obs::STATE_LEN],
        nearest_m: &f32,
        action: &Action,
    ) {
        self.policy_in.log_with_time(
            &schema::PolicyInput {
                t_ns: *t_ns,
                goal_range_m: state[0],
                goal_bearing_rad: state[1],
                altitude_error_m: state[2],
                height_above_floor_m: state[3],
                prev_action: state[4..7].to_vec(),
                nearest_m: *nearest_m,
                action: vec![action.vx, action.yaw_rate, action.vz_up],
            },
            *t_ns,
        );
        self.policy_out.log_with_time(
            &schema::Action {
                t_ns: *t_ns,
                vx: action.vx,
                yaw_rate: action.yaw_rate,
                vz_up: action.vz_up,
            },
            *t_ns,
        );
    }

    /// Autopilot telemetry and the autopilot's position as a pose.
    fn write_telemetry(
        &self,
        t_ns: &u64,
        armed: &bool,
        mode: &&'static str,
        landed: &&'static str,
        pos_ned_m: &[f32; 3],
        link_alive: &bool,
    ) {
        self.telemetry.log_with_time(
            &schema::Telemetry {
                t_ns: *t_ns,
                armed: *armed,
                mode: (*mode).into(),
                landed: (*landed).into(),
                pos_ned_m: pos_ned_m.to_vec(),
                link_alive: *link_alive,
            },
            *t_ns,
        );
        self.vehicle_pose.log_with_time(
            &PoseInFrame {
                timestamp: stamp(*t_ns),
                frame_id: "map".into(),
                pose: pose_nwu(*pos_ned_m, yaw_quat(0.0)),
            },
            *t_ns,
        );
    }

    /// Encodes and writes one record (and its Foxglove views).
    fn write(&self, rec: &LogRecord) {
        use foxglove::schemas::log::Level;
        match rec {
            LogRecord::Imu(t, s) => self.imu.log_with_time(
                &schema::Imu {
                    stamp_ns: s.header.stamp_ns,
                    seq: s.header.seq,
                    accel_body_m_s2: s.accel_body_m_s2.to_vec(),
                    gyro_body_rad_s: s.gyro_body_rad_s.to_vec(),
                },
                *t,
            ),
            LogRecord::Pose(t, p) => self.write_pose(t, p),
            LogRecord::Tick {
                n,
                t_ns,
                phase,
                imu,
                connected,
            } => self.tick.log_with_time(
                &schema::Tick {
                    n: *n,
                    t_ns: *t_ns,
                    phase: *phase as u32,
                    imu: *imu,
                    connected: u32::from(connected.bits()),
                },
                *t_ns,
            ),
            LogRecord::Leg {
                tick,
                t_ns,
                id,
                waypoints,
            } => self.write_leg(tick, t_ns, id, waypoints),
            LogRecord::Estimate(t, e) => self.write_estimate(t, e),
            LogRecord::Altitude(a) => self.altitude.log_with_time(
                &schema::Altitude {
                    stamp_ns: a.stamp_ns,
                    altitude_up_m: a.altitude_up_m,
                    slam_up_m: a.slam_up_m,
                    height_above_floor_m: a.height_above_floor_m,
                    floor_up_m: a.floor_up_m,
                    floor_changes: a.floor_changes,
                    source: a.source.name().into(),
                },
                a.stamp_ns,
            ),
            LogRecord::Policy {
                t_ns,
                state,
                nearest_m,
                action,
            } => self.write_policy(t_ns, state, nearest_m, action),
            LogRecord::Setpoint(sp) => self.setpoint.log_with_time(&sp.message(), sp.t_ns),
            LogRecord::RecordedSetpoint(sp) => {
                self.setpoint_recorded.log_with_time(&sp.message(), sp.t_ns)
            }
            LogRecord::Telemetry {
                t_ns,
                armed,
                mode,
                landed,
                pos_ned_m,
                link_alive,
            } => self.write_telemetry(t_ns, armed, mode, landed, pos_ned_m, link_alive),
            LogRecord::FloorChange { t_ns, floor_up_m } => self.events.log_with_time(
                &foxglove_log(
                    *t_ns,
                    Level::Info,
                    "floor_change",
                    format!("floor now {floor_up_m:.2} m up"),
                ),
                *t_ns,
            ),
            LogRecord::Event { t_ns, kind, text } => {
                let level = match *kind {
                    "degraded" | "collision" | "log" => Level::Warning,
                    _ => Level::Info,
                };
                self.events
                    .log_with_time(&foxglove_log(*t_ns, level, kind, text.clone()), *t_ns);
            }
            // Metadata, not a message: the writer loop takes it.
            LogRecord::Setup(_) => {}
        }
    }
}

/// Why the log could not be written.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum LogError {
    /// File system error.
    #[error("log file {path}: {source}")]
    Io {
        /// Path.
        path: String,
        /// Underlying error.
        source: std::io::Error,
    },
    /// The Foxglove SDK's writer or server failed.
    #[error("foxglove: {0}")]
    Sdk(foxglove::FoxgloveError),
}

/// A flight log being written.
pub struct FlightLog {
    /// Batch logs (a replay) wait for room instead of dropping.
    batch: bool,
    tx: Option<SyncSender<LogRecord>>,
    tx_samples: Option<SyncSender<SampleRecord>>,
    thread: Option<std::thread::JoinHandle<Result<u64, LogError>>>,
    dropped: Arc<AtomicU64>,
    path: PathBuf,
    context: Arc<Context>,
}

impl std::fmt::Debug for FlightLog {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FlightLog")
            .field("path", &self.path)
            .finish()
    }
}

/// Log rotation: makes room for one more flight in `dir` so that at most `keep` flights'
/// logs remain (0: keep all). The oldest flights go first, each with the files beside its log
/// (plan view, truth, altitude plot: the same stem). Returns how many flights were removed.
///
/// # Errors
/// The directory cannot be read, or a file cannot be removed.
pub fn rotate(dir: &Path, keep: u32) -> std::io::Result<usize> {
    if keep == 0 || !dir.is_dir() {
        return Ok(0);
    }
    let mut logs: Vec<(std::time::SystemTime, String)> = Vec::new();
    let mut names: Vec<String> = Vec::new();
    for entry in std::fs::read_dir(dir)? {
        let entry = entry?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with("flight-") && name.ends_with(".mcap") {
            let modified = entry
                .metadata()
                .and_then(|m| m.modified())
                .unwrap_or(std::time::UNIX_EPOCH);
            logs.push((modified, name.trim_end_matches(".mcap").to_string()));
        }
        names.push(name);
    }
    logs.sort();
    let excess = (logs.len() + 1).saturating_sub(keep as usize);
    for (_, stem) in logs.iter().take(excess) {
        let prefix = format!("{stem}.");
        for name in names.iter().filter(|n| n.starts_with(&prefix)) {
            std::fs::remove_file(dir.join(name))?;
        }
    }
    Ok(excess)
}

impl FlightLog {
    /// Creates `dir/flight-<stamp>.mcap` and starts the logger thread; the setup (as the
    /// `flight_setup` metadata record), the map and the planned waypoints are written first.
    ///
    /// # Errors
    /// [`LogError`] when the file cannot be created.
    pub fn create(
        dir: &Path,
        world: &World,
        t_ns: u64,
        setup: &crate::vocab::Setup,
    ) -> Result<Self, LogError> {
        Self::open(dir, Some(world), t_ns, setup, false)
    }

    /// A log written as fast as records come (a replay): [`Self::log`] waits for room rather
    /// than drop a record, and the logger never sleeps. No map when `world` is None.
    ///
    /// # Errors
    /// [`LogError`] when the file cannot be created.
    pub fn create_batch(
        dir: &Path,
        world: Option<&World>,
        t_ns: u64,
        setup: &crate::vocab::Setup,
    ) -> Result<Self, LogError> {
        Self::open(dir, world, t_ns, setup, true)
    }

    fn open(
        dir: &Path,
        world: Option<&World>,
        t_ns: u64,
        setup: &crate::vocab::Setup,
        batch: bool,
    ) -> Result<Self, LogError> {
        std::fs::create_dir_all(dir).map_err(|source| LogError::Io {
            path: dir.display().to_string(),
            source,
        })?;
        let wall = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_millis())
            .unwrap_or(0);
        let path = dir.join(format!("flight-{wall}-{}.mcap", std::process::id()));
        let file = File::create(&path).map_err(|source| LogError::Io {
            path: path.display().to_string(),
            source,
        })?;
        let options = foxglove::McapWriteOptions::new()
            // lz4, not zstd: still lossless, cheaper for the logger (compression was half its
            // CPU with zstd, by perf; docs/benchmarks.md), and the vehicle's build loses zstd's
            // C library (38 s of compiler time on a cold build). The files grow.
            // lz4 compresses in the logger thread itself (zstd needed `compression_threads(0)`
            // to keep it from starting a worker per CPU).
            .compression(Some(foxglove::McapCompression::Lz4))
            .chunk_size(Some(1024 * 1024))
            .profile("");
        // Its own context: tests fly several vehicles in one process, each with its log.
        let context = Context::new();
        let mcap = foxglove::McapWriter::with_options(options)
            .context(&context)
            .create(BufWriter::new(file))
            .map_err(LogError::Sdk)?;
        write_setup(&mcap, setup)?;
        let channels = Channels::new(&context);
        if let Some(world) = world {
            channels.map.log_with_time(&map_scene(world, t_ns), t_ns);
        }
        channels
            .plan
            .log_with_time(&plan_scene(&setup.waypoints(), t_ns), t_ns);
        let (tx, rx) = sync_channel(LOG_QUEUE);
        let (tx_samples, rx_samples) = sync_channel(SAMPLE_QUEUE);
        let dropped = Arc::new(AtomicU64::new(0));
        let thread = std::thread::Builder::new()
            .name("mcap-log".into())
            .spawn(move || write_loop(mcap, channels, rx, rx_samples, batch))
            .map_err(|source| LogError::Io {
                path: "logger thread".into(),
                source,
            })?;
        Ok(Self {
            batch,
            tx: Some(tx),
            tx_samples: Some(tx_samples),
            thread: Some(thread),
            dropped,
            path,
            context,
        })
    }

    /// Path of the file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Also serves the log's channels live over the Foxglove WebSocket protocol on `addr`
    /// (loopback unless told otherwise), for as long as the returned handle lives.
    ///
    /// # Errors
    /// [`LogError::Sdk`] when the server cannot bind.
    pub async fn serve_live(
        &self,
        addr: std::net::SocketAddr,
    ) -> Result<foxglove::WebSocketServerHandle, LogError> {
        foxglove::WebSocketServer::new()
            .name("sar flight")
            .context(&self.context)
            .bind(addr.ip().to_string(), addr.port())
            .start()
            .await
            .map_err(LogError::Sdk)
    }

    /// Queues a record; never blocks. Records that do not fit are counted as dropped. A batch
    /// log waits for room instead.
    pub fn log(&self, rec: LogRecord) {
        if self.batch {
            return self.log_blocking(rec);
        }
        if let Some(tx) = &self.tx {
            if let Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) = tx.try_send(rec) {
                self.dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Queues a large sample; never blocks (a batch log waits for room). Samples that do not
    /// fit are counted as dropped.
    pub fn log_sample(&self, rec: SampleRecord) {
        let Some(tx) = &self.tx_samples else { return };
        let lost = if self.batch {
            tx.send(rec).is_err()
        } else {
            tx.try_send(rec).is_err()
        };
        if lost {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Queues a record, waiting for room.
    pub fn log_blocking(&self, rec: LogRecord) {
        if let Some(tx) = &self.tx {
            if tx.send(rec).is_err() {
                self.dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Records dropped because the logger fell behind.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }

    /// Writes what is queued, the summary and the footer; returns the records written.
    ///
    /// # Errors
    /// [`LogError`] from the writer.
    pub fn finish(mut self) -> Result<u64, LogError> {
        self.tx = None;
        self.tx_samples = None;
        match self.thread.take().map(|t| t.join()) {
            Some(Ok(r)) => r,
            _ => Ok(0),
        }
    }
}

impl Drop for FlightLog {
    fn drop(&mut self) {
        self.tx = None;
        self.tx_samples = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Records the channel holds: 50 ms of a flight's records (about 30) many times over; a record
/// can be 14 KiB (a depth image), so not more.
const LOG_QUEUE: usize = 256;
/// Large samples the second queue holds: 50 ms of them (about 4; 6 with the team-mates of a
/// team mission) many times over.
const SAMPLE_QUEUE: usize = 64;
/// How often the logger thread drains the channel.
const DRAIN_PERIOD: Duration = Duration::from_millis(50);

/// The next record of a queue, if one is there; clears `open` when the queue is closed.
fn take<T>(rx: &Receiver<T>, open: &mut bool) -> Option<T> {
    match rx.try_recv() {
        Ok(rec) => Some(rec),
        Err(std::sync::mpsc::TryRecvError::Empty) => None,
        Err(std::sync::mpsc::TryRecvError::Disconnected) => {
            *open = false;
            None
        }
    }
}

/// Writes `setup` as a `flight_setup` metadata record.
fn write_setup(
    mcap: &McapWriterHandle<BufWriter<File>>,
    setup: &crate::vocab::Setup,
) -> Result<(), LogError> {
    let json = serde_json::to_string(setup).unwrap_or_default();
    mcap.write_metadata(SETUP_METADATA, BTreeMap::from([("json".to_string(), json)]))
        .map_err(LogError::Sdk)
}

fn write_loop(
    mcap: McapWriterHandle<BufWriter<File>>,
    mut channels: Channels,
    rx: Receiver<LogRecord>,
    rx_samples: Receiver<SampleRecord>,
    batch: bool,
) -> Result<u64, LogError> {
    let mut written = 0u64;
    let mut last_flush = Instant::now();
    let mut failed: Option<LogError> = None;
    // Drain, then sleep: a blocking receive would make every send in the control thread a
    // futex wake of this thread, several per decision. 50 ms of records fit the queues. The
    // two queues are not in step; `flight replay` orders by arrival time, not file order.
    let (mut open, mut samples_open) = (true, true);
    while open || samples_open {
        let mut idle = true;
        if let Some(rec) = take(&rx, &mut open) {
            if let LogRecord::Setup(setup) = &rec {
                if let Err(e) = write_setup(&mcap, setup) {
                    failed.get_or_insert(e);
                }
            }
            channels.write(&rec);
            written += 1;
            idle = false;
        }
        if let Some(rec) = take(&rx_samples, &mut samples_open) {
            channels.write_sample(&rec);
            written += 1;
            idle = false;
        }
        if idle && (open || samples_open) {
            if batch {
                // A replay: as fast as records come.
                std::thread::yield_now();
            } else {
                std::thread::sleep(DRAIN_PERIOD);
            }
        }
        if last_flush.elapsed() >= Duration::from_secs(1) {
            // Close the chunk so a killed process leaves at most a second unreadable. A write
            // error (a full disk) is kept for the end: the flight goes on without its log.
            if let Err(e) = mcap.flush() {
                failed.get_or_insert(LogError::Sdk(e));
            }
            last_flush = Instant::now();
        }
    }
    let closed = mcap.close().map_err(LogError::Sdk);
    match (failed, closed) {
        (Some(e), _) | (None, Err(e)) => Err(e),
        (None, Ok(_)) => Ok(written),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The control loop copies a record into the queue for every IMU sample: large samples
    /// go on their own queue so that a record stays small.
    #[test]
    fn a_log_record_is_small() {
        let size = std::mem::size_of::<LogRecord>();
        assert!(size <= 96, "LogRecord is {size} bytes");
        assert!(std::mem::size_of::<SampleRecord>() > 10_000);
    }

    /// Every topic the Foxglove layout in `docs/` shows is one the log writes.
    #[test]
    fn the_foxglove_layout_names_only_logged_topics() {
        fn walk(v: &serde_json::Value, found: &mut Vec<String>) {
            match v {
                serde_json::Value::Object(m) => {
                    for (k, v) in m {
                        if k.starts_with('/') {
                            found.push(k.clone());
                        }
                        walk(v, found);
                    }
                }
                serde_json::Value::Array(a) => a.iter().for_each(|v| walk(v, found)),
                serde_json::Value::String(s) if s.starts_with('/') => {
                    // A message path: the topic is what comes before the first field.
                    found.push(s.split('.').next().unwrap_or(s).to_string());
                }
                _ => {}
            }
        }
        let layout: serde_json::Value =
            serde_json::from_str(include_str!("../../../docs/foxglove_layout.json"))
                .expect("layout is JSON");
        let mut found = Vec::new();
        walk(&layout["configById"], &mut found);
        assert!(found.len() >= 10, "{found:?}");
        for topic in &found {
            assert!(
                TOPICS.iter().any(|(t, _)| t == topic),
                "layout topic {topic} is not logged"
            );
        }
    }

    #[test]
    fn rotation_keeps_the_newest_flights_with_their_side_files() {
        let dir = std::env::temp_dir().join(format!("flight-rotate-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("dir");
        for i in 0..4u64 {
            let stem = format!("flight-{}-1", 1000 + i);
            std::fs::write(dir.join(format!("{stem}.mcap")), b"x").expect("log");
            std::fs::write(dir.join(format!("{stem}.svg")), b"x").expect("plot");
            // Distinct modification times, oldest first.
            let t = std::time::UNIX_EPOCH + std::time::Duration::from_secs(1_000_000 + i);
            let f = File::options()
                .write(true)
                .open(dir.join(format!("{stem}.mcap")))
                .expect("open");
            f.set_modified(t).expect("mtime");
        }
        std::fs::write(dir.join("notes.txt"), b"mine").expect("other file");
        // Room for one more with keep = 3: the two oldest go.
        assert_eq!(rotate(&dir, 3).expect("rotate"), 2);
        let mut left: Vec<String> = std::fs::read_dir(&dir)
            .expect("read")
            .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
            .collect();
        left.sort();
        assert_eq!(
            left,
            [
                "flight-1002-1.mcap",
                "flight-1002-1.svg",
                "flight-1003-1.mcap",
                "flight-1003-1.svg",
                "notes.txt"
            ]
        );
        assert_eq!(rotate(&dir, 0).expect("keep all"), 0);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
