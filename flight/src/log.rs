//! MCAP flight logs that open in Foxglove: JSON messages with `foxglove.*` schemas where
//! Foxglove has a panel for them, and small `sar.*` schemas for the rest.
//!
//! The control loop hands records to a logger thread through a bounded channel (no allocation,
//! no I/O, no lock in the loop); the thread serialises and writes zstd chunks. Chunks are
//! closed at least every second, so a killed process leaves a file readable up to its last
//! finished chunk.
//!
//! Frames: `map` is north-west-up (x north, y west, z up), the right-handed z-up frame Foxglove
//! expects; NED values are converted on the way out. `base_link` is forward-left-up.

use crate::estimator::AltitudeEstimate;
use perception::samples::{DepthImage, ImuSample, LidarScan, SlamPose};
use policy::obs::EstState;
use policy::Action;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender, TrySendError};
use std::sync::Arc;
use std::time::{Duration, Instant};
use world::{BoxKind, World};

/// Records the loop hands to the logger.
#[derive(Debug, Clone)]
pub enum LogRecord {
    /// An IMU sample.
    Imu(ImuSample),
    /// A scan.
    Scan(LidarScan),
    /// A forward depth image.
    DepthForward(DepthImage),
    /// A downward depth image.
    DepthDown(DepthImage),
    /// A SLAM pose.
    Pose(SlamPose),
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
    /// The setpoint sent, after the safety layer.
    Setpoint {
        /// Time, ns.
        t_ns: u64,
        /// Body velocity (forward, right, down), m/s.
        vel_body_frd_m_s: [f32; 3],
        /// Yaw rate, rad/s.
        yaw_rate_rad_s: f32,
        /// Safety interventions, as flags: emergency, vz limited, ledge hold, slowed.
        interventions: [bool; 4],
    },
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
}

/// Topics and their schema names.
pub const TOPICS: [(&str, &str); 15] = [
    ("/imu", "sar.Imu"),
    ("/scan", "foxglove.LaserScan"),
    ("/depth/forward", "foxglove.RawImage"),
    ("/depth/down", "foxglove.RawImage"),
    ("/slam/pose", "foxglove.PoseInFrame"),
    ("/estimate", "sar.Estimate"),
    ("/estimate/pose", "foxglove.PoseInFrame"),
    ("/policy/input", "sar.PolicyInput"),
    ("/policy/output", "sar.Action"),
    ("/setpoint", "sar.Setpoint"),
    ("/vehicle/telemetry", "sar.Telemetry"),
    ("/events", "sar.Event"),
    ("/map", "foxglove.SceneUpdate"),
    ("/vehicle/pose", "foxglove.PoseInFrame"),
    ("/estimate/altitude", "sar.Altitude"),
];

fn schema_json(name: &str) -> Value {
    let time = json!({"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}});
    let vec3 = json!({"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}}});
    let quat = json!({"type": "object", "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}, "w": {"type": "number"}}});
    let pose = json!({"type": "object", "properties": {"position": vec3, "orientation": quat}});
    let props = match name {
        "foxglove.LaserScan" => json!({
            "timestamp": time, "frame_id": {"type": "string"}, "pose": pose,
            "start_angle": {"type": "number"}, "end_angle": {"type": "number"},
            "ranges": {"type": "array", "items": {"type": "number"}},
            "intensities": {"type": "array", "items": {"type": "number"}}
        }),
        "foxglove.RawImage" => json!({
            "timestamp": time, "frame_id": {"type": "string"}, "width": {"type": "integer"},
            "height": {"type": "integer"}, "encoding": {"type": "string"}, "step": {"type": "integer"},
            "data": {"type": "string", "contentEncoding": "base64"}
        }),
        "foxglove.PoseInFrame" => {
            json!({"timestamp": time, "frame_id": {"type": "string"}, "pose": pose})
        }
        "foxglove.SceneUpdate" => json!({
            "deletions": {"type": "array"},
            "entities": {"type": "array", "items": {"type": "object", "properties": {
                "timestamp": time, "frame_id": {"type": "string"}, "id": {"type": "string"},
                "lifetime": time, "frame_locked": {"type": "boolean"},
                "cubes": {"type": "array", "items": {"type": "object", "properties": {
                    "pose": pose, "size": vec3,
                    "color": {"type": "object", "properties": {"r": {"type": "number"}, "g": {"type": "number"}, "b": {"type": "number"}, "a": {"type": "number"}}}
                }}}
            }}}
        }),
        "sar.Altitude" => json!({
            "timestamp": time, "altitude_up_m": {"type": "number"}, "slam_up_m": {"type": "number"},
            "height_above_floor_m": {"type": "number"}, "floor_up_m": {"type": "number"},
            "floor_changes": {"type": "integer"}, "source": {"type": "string"}
        }),
        _ => json!({"timestamp": time}),
    };
    json!({"title": name, "type": "object", "properties": props})
}

fn stamp(t_ns: u64) -> Value {
    json!({"sec": t_ns / 1_000_000_000, "nsec": t_ns % 1_000_000_000})
}

/// NED position to the NWU `map` frame.
fn nwu(p: [f32; 3]) -> Value {
    json!({"x": p[0], "y": -p[1], "z": -p[2]})
}

/// Heading about NED down (clockwise) to a quaternion about NWU up.
fn yaw_quat(yaw_ned_rad: f32) -> Value {
    let h = -yaw_ned_rad / 2.0;
    json!({"x": 0.0, "y": 0.0, "z": h.sin(), "w": h.cos()})
}

fn identity_pose() -> Value {
    json!({"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}})
}

fn map_scene(world: &World, t_ns: u64) -> Value {
    let cubes: Vec<Value> = world
        .boxes
        .iter()
        .map(|b| {
            let c = [
                (b.min_m[0] + b.max_m[0]) / 2.0,
                (b.min_m[1] + b.max_m[1]) / 2.0,
                (b.min_m[2] + b.max_m[2]) / 2.0,
            ];
            let color = match b.kind {
                BoxKind::Wall => json!({"r": 0.6, "g": 0.6, "b": 0.65, "a": 0.6}),
                BoxKind::Obstacle => json!({"r": 0.9, "g": 0.4, "b": 0.2, "a": 0.8}),
                BoxKind::Platform => json!({"r": 0.3, "g": 0.6, "b": 0.9, "a": 0.5}),
            };
            json!({
                "pose": {"position": {"x": c[0], "y": -c[1], "z": c[2]}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
                "size": {"x": b.max_m[0] - b.min_m[0], "y": b.max_m[1] - b.min_m[1], "z": b.max_m[2] - b.min_m[2]},
                "color": color
            })
        })
        .collect();
    let goals: Vec<Value> = world
        .goals
        .iter()
        .map(|g| {
            json!({
                "pose": {"position": {"x": g.pos_ned_m.x, "y": -g.pos_ned_m.y, "z": -g.pos_ned_m.z}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
                "size": {"x": 0.2, "y": 0.2, "z": 0.2},
                "color": {"r": 0.1, "g": 0.9, "b": 0.2, "a": 1.0}
            })
        })
        .collect();
    let entity = |id: &str, cubes: Vec<Value>| {
        json!({
            "timestamp": stamp(t_ns), "frame_id": "map", "id": id,
            "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": true, "metadata": [],
            "arrows": [], "cubes": cubes, "spheres": [], "cylinders": [], "lines": [],
            "triangles": [], "texts": [], "models": []
        })
    };
    json!({"deletions": [], "entities": [entity(&world.name, cubes), entity("goals", goals)]})
}

fn to_json(rec: &LogRecord) -> (usize, u64, Value) {
    use base64::Engine;
    let depth = |d: &DepthImage, frame: &str| {
        let px = d.pixels();
        let mut bytes = Vec::with_capacity(px.len() * 2);
        for v in px {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        json!({
            "timestamp": stamp(d.header.stamp_ns), "frame_id": frame, "width": d.width,
            "height": d.height, "encoding": "16UC1", "step": d.width * 2,
            "data": base64::engine::general_purpose::STANDARD.encode(bytes)
        })
    };
    match rec {
        LogRecord::Imu(s) => (
            0,
            s.header.stamp_ns,
            json!({
                "timestamp": stamp(s.header.stamp_ns), "seq": s.header.seq,
                "accel_body_m_s2": s.accel_body_m_s2, "gyro_body_rad_s": s.gyro_body_rad_s
            }),
        ),
        LogRecord::Scan(s) => {
            let n = (s.count as usize).min(s.ranges_m.len());
            // Our sectors run clockwise (FRD); Foxglove's angles run anticlockwise (FLU).
            let end = -(s.angle_min_rad + s.angle_increment_rad * (n.max(1) - 1) as f32);
            (
                1,
                s.header.stamp_ns,
                json!({
                    "timestamp": stamp(s.header.stamp_ns), "frame_id": "base_link", "pose": identity_pose(),
                    "start_angle": -s.angle_min_rad, "end_angle": end,
                    "ranges": &s.ranges_m[..n], "intensities": []
                }),
            )
        }
        LogRecord::DepthForward(d) => (2, d.header.stamp_ns, depth(d, "camera_forward")),
        LogRecord::DepthDown(d) => (3, d.header.stamp_ns, depth(d, "camera_down")),
        LogRecord::Pose(p) => (
            4,
            p.header.stamp_ns,
            json!({
                "timestamp": stamp(p.header.stamp_ns), "frame_id": "map",
                "pose": {"position": nwu(p.pos_ned_m), "orientation": yaw_quat(p.yaw_rad())}
            }),
        ),
        LogRecord::Estimate(t, e) => (
            5,
            *t,
            json!({
                "timestamp": stamp(*t), "pos_ned_m": e.pos_ned_m, "vel_ned_m_s": e.vel_ned_m_s,
                "yaw_rad": e.yaw_rad, "height_above_floor_m": e.height_above_floor_m
            }),
        ),
        LogRecord::Altitude(a) => (
            14,
            a.stamp_ns,
            json!({
                "timestamp": stamp(a.stamp_ns), "altitude_up_m": a.altitude_up_m,
                "slam_up_m": a.slam_up_m, "height_above_floor_m": a.height_above_floor_m,
                "floor_up_m": a.floor_up_m, "floor_changes": a.floor_changes,
                "source": a.source.name()
            }),
        ),
        LogRecord::Policy {
            t_ns,
            state,
            nearest_m,
            action,
        } => (
            7,
            *t_ns,
            json!({
                "timestamp": stamp(*t_ns), "goal_range_m": state[0], "goal_bearing_rad": state[1],
                "altitude_error_m": state[2], "height_above_floor_m": state[3],
                "prev_action": [state[4], state[5], state[6]], "nearest_m": nearest_m,
                "action": [action.vx, action.yaw_rate, action.vz_up]
            }),
        ),
        LogRecord::Setpoint {
            t_ns,
            vel_body_frd_m_s,
            yaw_rate_rad_s,
            interventions,
        } => (
            9,
            *t_ns,
            json!({
                "timestamp": stamp(*t_ns), "vel_body_frd_m_s": vel_body_frd_m_s, "yaw_rate_rad_s": yaw_rate_rad_s,
                "emergency": interventions[0], "vz_limited": interventions[1],
                "ledge_hold": interventions[2], "slowed": interventions[3]
            }),
        ),
        LogRecord::Telemetry {
            t_ns,
            armed,
            mode,
            landed,
            pos_ned_m,
            link_alive,
        } => (
            10,
            *t_ns,
            json!({
                "timestamp": stamp(*t_ns), "armed": armed, "mode": mode, "landed": landed,
                "pos_ned_m": pos_ned_m, "link_alive": link_alive
            }),
        ),
        LogRecord::FloorChange { t_ns, floor_up_m } => (
            11,
            *t_ns,
            json!({
                "timestamp": stamp(*t_ns), "kind": "floor_change",
                "text": format!("floor now {floor_up_m:.2} m up")
            }),
        ),
        LogRecord::Event { t_ns, kind, text } => (
            11,
            *t_ns,
            json!({
                "timestamp": stamp(*t_ns), "kind": kind, "text": text
            }),
        ),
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
    /// MCAP writer error.
    #[error("mcap: {0}")]
    Mcap(#[from] mcap::McapError),
}

/// A flight log being written.
pub struct FlightLog {
    tx: Option<SyncSender<LogRecord>>,
    thread: Option<std::thread::JoinHandle<Result<u64, LogError>>>,
    dropped: Arc<AtomicU64>,
    path: PathBuf,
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
    /// Creates `dir/flight-<stamp>.mcap` and starts the logger thread; the map is written first.
    ///
    /// # Errors
    /// [`LogError`] when the file cannot be created.
    pub fn create(dir: &Path, world: &World, t_ns: u64) -> Result<Self, LogError> {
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
        let mut writer = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            // In the logger thread: zstd's worker threads (one per CPU by default) only add
            // wake-ups and memory for 256 KiB chunks.
            .compression_threads(0)
            .chunk_size(Some(256 * 1024))
            .profile("")
            .create(BufWriter::new(file))?;
        let mut ids = Vec::with_capacity(TOPICS.len());
        for (topic, schema) in TOPICS {
            let data = serde_json::to_vec(&schema_json(schema)).unwrap_or_default();
            let sid = writer.add_schema(schema, "jsonschema", &data)?;
            ids.push(writer.add_channel(sid, topic, "json", &BTreeMap::new())?);
        }
        let scene = serde_json::to_vec(&map_scene(world, t_ns)).unwrap_or_default();
        writer.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: ids[12],
                sequence: 0,
                log_time: t_ns,
                publish_time: t_ns,
            },
            &scene,
        )?;
        let (tx, rx) = sync_channel(256);
        let dropped = Arc::new(AtomicU64::new(0));
        let thread = std::thread::Builder::new()
            .name("mcap-log".into())
            .spawn(move || write_loop(writer, ids, rx))
            .map_err(|source| LogError::Io {
                path: "logger thread".into(),
                source,
            })?;
        Ok(Self {
            tx: Some(tx),
            thread: Some(thread),
            dropped,
            path,
        })
    }

    /// Path of the file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Queues a record; never blocks. Records that do not fit are counted as dropped.
    pub fn log(&self, rec: LogRecord) {
        if let Some(tx) = &self.tx {
            if let Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) = tx.try_send(rec) {
                self.dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Records dropped because the logger fell behind.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }

    /// Writes what is queued, the summary and the footer; returns the messages written.
    ///
    /// # Errors
    /// [`LogError`] from the writer.
    pub fn finish(mut self) -> Result<u64, LogError> {
        self.tx = None;
        match self.thread.take().map(|t| t.join()) {
            Some(Ok(r)) => r,
            _ => Ok(0),
        }
    }
}

impl Drop for FlightLog {
    fn drop(&mut self) {
        self.tx = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// How often the logger thread drains the channel.
const DRAIN_PERIOD: Duration = Duration::from_millis(50);

fn write_loop(
    mut writer: mcap::Writer<BufWriter<File>>,
    ids: Vec<u16>,
    rx: Receiver<LogRecord>,
) -> Result<u64, LogError> {
    let mut seq = vec![0u32; ids.len()];
    let mut written = 0u64;
    let mut last_flush = Instant::now();
    let mut write = |writer: &mut mcap::Writer<BufWriter<File>>,
                     idx: usize,
                     t: u64,
                     v: &Value|
     -> Result<(), LogError> {
        let data = serde_json::to_vec(v).unwrap_or_default();
        seq[idx] += 1;
        writer.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: ids[idx],
                sequence: seq[idx],
                log_time: t,
                publish_time: t,
            },
            &data,
        )?;
        Ok(())
    };
    // Drain, then sleep: a blocking receive would make every send in the control thread a
    // futex wake of this thread, several per decision. 50 ms of records fit the channel.
    let mut open = true;
    while open {
        let rec = match rx.try_recv() {
            Ok(rec) => Some(rec),
            Err(std::sync::mpsc::TryRecvError::Empty) => None,
            Err(std::sync::mpsc::TryRecvError::Disconnected) => {
                open = false;
                None
            }
        };
        match rec {
            Some(rec) => {
                let (idx, t, v) = to_json(&rec);
                write(&mut writer, idx, t, &v)?;
                written += 1;
                // Poses and estimates also feed Foxglove's 3D panel.
                match &rec {
                    LogRecord::Estimate(t, e) => {
                        let v = json!({"timestamp": stamp(*t), "frame_id": "map",
                            "pose": {"position": nwu(e.pos_ned_m), "orientation": yaw_quat(e.yaw_rad)}});
                        write(&mut writer, 6, *t, &v)?;
                        written += 1;
                    }
                    LogRecord::Telemetry {
                        t_ns, pos_ned_m, ..
                    } => {
                        let v = json!({"timestamp": stamp(*t_ns), "frame_id": "map",
                            "pose": {"position": nwu(*pos_ned_m), "orientation": yaw_quat(0.0)}});
                        write(&mut writer, 13, *t_ns, &v)?;
                        written += 1;
                    }
                    LogRecord::Policy { t_ns, action, .. } => {
                        let v = json!({"timestamp": stamp(*t_ns), "vx": action.vx,
                            "yaw_rate": action.yaw_rate, "vz_up": action.vz_up});
                        write(&mut writer, 8, *t_ns, &v)?;
                        written += 1;
                    }
                    _ => {}
                }
            }
            None if open => std::thread::sleep(DRAIN_PERIOD),
            None => {}
        }
        if last_flush.elapsed() >= Duration::from_secs(1) {
            // Close the chunk so a killed process leaves at most a second unreadable.
            writer.flush()?;
            last_flush = Instant::now();
        }
    }
    writer.finish()?;
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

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
