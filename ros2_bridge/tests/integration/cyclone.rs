//! The bridge against an independent ROS 2 middleware: Eclipse Cyclone DDS (the `cyclonedds`
//! Python package, the DDS of ROS 2's rmw_cyclonedds) publishes hand-built messages of each
//! sensor type with ROS 2's names on the wire (`tests/py/ros2_peer.py`), the bridge turns them
//! into our iceoryx2 samples, read back here and by the iceoryx2 Python binding
//! (`tests/py/read_samples.py`) value for value with the frames converted; the
//! bad ones are refused and counted by reason; and the state the bridge sends out is read by
//! the same Cyclone DDS peer. DDS stays on this host: discovery by unicast to 127.0.0.1.

use perception::samples::{
    DepthImage, ImuSample, LidarScan, SampleHeader, SlamPose, VehicleStatus, STATUS_HAS_TARGET,
};
use perception::time::monotonic_now_ns;
use perception::transport::{SensorNode, Stream};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

const BRIDGE: &str = env!("CARGO_BIN_EXE_ros2-bridge");
/// This test's own vehicle and DDS domain (nothing else here uses them).
const SYSTEM_ID: u8 = 201;
const DOMAIN: u16 = 41;

fn python() -> String {
    std::env::var("PYTHON").unwrap_or_else(|_| "python3".into())
}

fn peer_script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/py/ros2_peer.py")
}

/// The sensor topics the peer publishes, as config tables.
const PEER_TOPICS: &str = include_str!("../../../tests/py/ros2_peer_topics.toml");

fn config(dir: &Path) -> PathBuf {
    let p = dir.join("bridge.toml");
    std::fs::write(
        &p,
        format!(
            r#"domain_id = {DOMAIN}
system_id = {SYSTEM_ID}
interfaces = ["127.0.0.1"]
{PEER_TOPICS}
[pose]
topic = "/pose"
type = "PoseWithCovarianceStamped"
map_frame = "enu"
[state]
"#
        ),
    )
    .expect("config");
    p
}

/// The first sample of a stream and how many came.
#[derive(Default)]
struct Seen<T> {
    first: Option<T>,
    count: u64,
}

impl<T: Copy> Seen<T> {
    fn take(&mut self, s: T) {
        self.first.get_or_insert(s);
        self.count += 1;
    }
}

#[test]
fn cyclone_dds_messages_become_our_samples_and_our_state_reaches_it() {
    let dir = std::env::temp_dir().join(format!("ros2-bridge-cyclone-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let node = SensorNode::new("ros2-bridge-test", SYSTEM_ID).expect("node");
    let mut imu = node.subscriber::<ImuSample>(Stream::Imu).expect("imu");
    let mut scan = node.subscriber::<LidarScan>(Stream::Scan).expect("scan");
    let mut fwd = node
        .subscriber::<DepthImage>(Stream::DepthForward)
        .expect("fwd");
    let mut down = node
        .subscriber::<DepthImage>(Stream::DepthDown)
        .expect("down");
    let mut pose = node.subscriber::<SlamPose>(Stream::Pose).expect("pose");
    // The flight process's part: its status, for the bridge to send out.
    let stop = Arc::new(AtomicBool::new(false));
    let status = {
        let stop = stop.clone();
        std::thread::spawn(move || {
            let node = SensorNode::new("ros2-bridge-test-status", SYSTEM_ID).expect("node");
            let mut out = node
                .publisher::<VehicleStatus>(Stream::Status)
                .expect("status");
            while !stop.load(Ordering::Relaxed) {
                let s = VehicleStatus {
                    header: SampleHeader {
                        stamp_ns: monotonic_now_ns(),
                        seq: 0,
                    },
                    pos_ned_m: [2.0, 1.0, -1.5],
                    target_ned_m: [3.0, 1.0, -1.5],
                    setpoint_body_frd_m_s: [0.5, 0.2, -0.1],
                    goals_reached: 1,
                    goal_count: 3,
                    phase: 1,
                    flags: STATUS_HAS_TARGET,
                    ..VehicleStatus::default()
                };
                let _ = out.publish(&s);
                std::thread::sleep(Duration::from_millis(100));
            }
        })
    };
    let stats = dir.join("stats.json");
    let mut bridge = Command::new(BRIDGE)
        .arg("--config")
        .arg(config(&dir))
        .arg("--stats-json")
        .arg(&stats)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("bridge");
    // The iceoryx2 Python binding reads the same samples: an independent reader of our side.
    let py_reader = Command::new(python())
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/py/read_samples.py"))
        .args(["--system-id", &SYSTEM_ID.to_string(), "--seconds", "9"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("python reader (iceoryx2)");
    let peer = Command::new(python())
        .arg(peer_script())
        .args(["--domain", &DOMAIN.to_string(), "--seconds", "8", "--bad"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("python peer (cyclonedds)");
    let (mut s_imu, mut s_scan, mut s_fwd, mut s_down, mut s_pose) = (
        Seen::default(),
        Seen::default(),
        Seen::default(),
        Seen::default(),
        Seen::default(),
    );
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(10) {
        while let Some(s) = imu.receive() {
            s_imu.take(s);
        }
        while let Some(s) = scan.receive() {
            s_scan.take(s);
        }
        while let Some(s) = fwd.receive() {
            s_fwd.take(s);
        }
        while let Some(s) = down.receive() {
            s_down.take(s);
        }
        while let Some(s) = pose.receive() {
            s_pose.take(s);
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let peer = peer.wait_with_output().expect("peer");
    let py_read = py_reader.wait_with_output().expect("python reader");
    let _ = Command::new("kill")
        .args(["-TERM", &bridge.id().to_string()])
        .status();
    let t = Instant::now();
    while t.elapsed() < Duration::from_secs(5) && matches!(bridge.try_wait(), Ok(None)) {
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = bridge.kill();
    let out = bridge.wait_with_output().expect("bridge output");
    stop.store(true, Ordering::Relaxed);
    let _ = status.join();
    let peer_out = String::from_utf8_lossy(&peer.stdout);
    let bridge_says = format!(
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        peer.status.success(),
        "peer: {peer_out}\n{}",
        String::from_utf8_lossy(&peer.stderr)
    );
    let report: serde_json::Value = serde_json::from_str(
        peer_out
            .lines()
            .rev()
            .find(|l| l.starts_with('{'))
            .unwrap_or("{}"),
    )
    .expect("peer json");
    eprintln!("peer: {report}\nbridge: {bridge_says}");

    // The Python iceoryx2 reader saw the same, in the documented layout.
    let py: serde_json::Value = serde_json::from_str(
        String::from_utf8_lossy(&py_read.stdout)
            .lines()
            .rev()
            .find(|l| l.starts_with('{'))
            .unwrap_or("{}"),
    )
    .unwrap_or_else(|_| panic!("reader: {}", String::from_utf8_lossy(&py_read.stderr)));
    let f = |v: &serde_json::Value| v.as_f64().unwrap_or(f64::NAN);
    for st in ["imu", "scan", "depth_forward", "depth_down", "slam_pose"] {
        assert!(py[st]["count"].as_u64().unwrap_or(0) > 20, "{st}: {py}");
    }
    let acc = &py["imu"]["first"]["accel"];
    assert!(
        (f(&acc[0]) - 0.1).abs() < 1e-4
            && (f(&acc[1]) + 0.2).abs() < 1e-4
            && (f(&acc[2]) + 9.81).abs() < 1e-4,
        "{py}"
    );
    let pos = &py["slam_pose"]["first"]["pos"];
    assert!(
        (f(&pos[0]) - 2.0).abs() < 1e-4
            && (f(&pos[1]) - 1.0).abs() < 1e-4
            && (f(&pos[2]) + 1.5).abs() < 1e-4,
        "{py}"
    );
    assert_eq!(py["scan"]["first"]["count"], 360, "{py}");

    // Every stream came through, with values converted.
    for (name, n) in [
        ("imu", s_imu.count),
        ("scan", s_scan.count),
        ("depth_forward", s_fwd.count),
        ("depth_down", s_down.count),
        ("slam_pose", s_pose.count),
    ] {
        assert!(n > 20, "{name}: {n} samples\n{bridge_says}");
    }
    let i = s_imu.first.expect("imu");
    let close = |a: f32, b: f32| (a - b).abs() < 1e-4;
    assert!(
        close(i.accel_body_m_s2[0], 0.1)
            && close(i.accel_body_m_s2[1], -0.2)
            && close(i.accel_body_m_s2[2], -9.81),
        "FLU +g up is FRD -g down, left is -right: {i:?}"
    );
    assert!(close(i.gyro_body_rad_s[2], -0.3), "{i:?}");
    let s = s_scan.first.expect("scan");
    assert_eq!(s.count, 360, "720 beams to 360 sectors");
    let left = ((-std::f32::consts::FRAC_PI_2 - s.angle_min_rad) / s.angle_increment_rad)
        .round()
        .rem_euclid(360.0) as usize;
    assert_eq!(
        s.ranges_m[left], 1.0,
        "ROS's left is our -90 degrees: {s:?}"
    );
    assert!(
        s.ranges_m[..360].iter().all(|r| r.is_finite()),
        "inf and NaN became ranges"
    );
    let f = s_fwd.first.expect("fwd");
    assert_eq!((f.width, f.height), (94, 53), "848 x 480 reduced by 9");
    assert_eq!(f.pixels().iter().filter(|&&d| d != 0).min(), Some(&600));
    let d = s_down.first.expect("down");
    assert_eq!((d.width, d.height, d.depth_mm[5]), (64, 48, 1250));
    // The Python reader saw the same images (the peer sends one image per camera, again and
    // again): size, intrinsics, every depth by value, and where the near pixel is.
    for (name, img) in [("depth_forward", &f), ("depth_down", &d)] {
        let p = &py[name]["first"];
        let mut counts = std::collections::BTreeMap::<u16, u64>::new();
        for &px in img.pixels() {
            *counts.entry(px).or_default() += 1;
        }
        let counts: serde_json::Map<String, serde_json::Value> = counts
            .into_iter()
            .map(|(k, v)| (k.to_string(), v.into()))
            .collect();
        assert_eq!(
            p["counts"],
            serde_json::Value::Object(counts),
            "{name}: {p}"
        );
        assert_eq!(
            (p["width"].as_u64(), p["height"].as_u64()),
            (Some(u64::from(img.width)), Some(u64::from(img.height))),
            "{name}: {p}"
        );
        for (k, v) in [
            ("fx", img.fx),
            ("fy", img.fy),
            ("cx", img.cx),
            ("cy", img.cy),
        ] {
            assert!(
                (f64::from(v) - p[k].as_f64().unwrap_or(f64::NAN)).abs() < 1e-3,
                "{name} {k}: {p}"
            );
        }
    }
    // The peer's near pixel (row 200, column 400 of 848 x 480) is in block (22, 44).
    assert_eq!(
        py["depth_forward"]["first"]["near_index"],
        22 * 94 + 44,
        "{py}"
    );
    let p = s_pose.first.expect("pose");
    assert!(
        close(p.pos_ned_m[0], 2.0) && close(p.pos_ned_m[1], 1.0) && close(p.pos_ned_m[2], -1.5),
        "ENU (1, 2, 1.5) is NED (2, 1, -1.5): {p:?}"
    );
    assert!(close(p.quality, 0.9), "sigma 0.1 m: {p:?}");
    // Stamps: on our clock, a few milliseconds before arrival at most.
    let age_ms = (monotonic_now_ns().saturating_sub(i.header.stamp_ns)) / 1_000_000;
    assert!(
        age_ms < 20_000,
        "an IMU stamp on CLOCK_MONOTONIC: {age_ms} ms old"
    );

    // The bad ones: each refused, by reason, and the bridge went on.
    let st: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&stats).expect("stats")).expect("json");
    assert_eq!(
        report["bad_sent"].as_array().map(Vec::len),
        Some(6),
        "{report}"
    );
    let refused = |stream: &str, why: &str| -> u64 {
        st["streams"][stream]["refused"].as_object().map_or(0, |m| {
            m.iter()
                .filter(|(k, _)| k.contains(why))
                .map(|(_, v)| v.as_u64().unwrap_or(0))
                .sum()
        })
    };
    for (stream, why) in [
        ("depth_forward", "encoding \"rgb8\""),
        ("depth_forward", "image size disagrees"),
        ("depth_down", "image far too large"),
        ("slam_pose", "non-finite pose position"),
        ("scan", "no beams"),
        ("imu", "stamp far from its arrival"),
    ] {
        assert_eq!(refused(stream, why), 1, "{stream}: {why}: {st}");
    }
    // Our state, read by Cyclone DDS: the odometry in the map frame (ENU), the setpoint in FLU.
    assert!(
        report["got"]["odometry"].as_u64().unwrap_or(0) > 5,
        "{report}"
    );
    let pos = &report["first"]["odometry"]["position"];
    let num = |v: &serde_json::Value| v.as_f64().unwrap_or(f64::NAN);
    assert!(
        (num(&pos[0]) - 1.0).abs() < 1e-4
            && (num(&pos[1]) - 2.0).abs() < 1e-4
            && (num(&pos[2]) - 1.5).abs() < 1e-4,
        "NED (2, 1, -1.5) is ENU (1, 2, 1.5): {report}"
    );
    let lin = &report["first"]["setpoint"]["linear"];
    assert!(
        (num(&lin[1]) + 0.2).abs() < 1e-4 && (num(&lin[2]) - 0.1).abs() < 1e-4,
        "FRD right and down are FLU -left and -up: {report}"
    );
    assert_eq!(
        report["first"]["diagnostics"]["values"]["goals_reached"], "1",
        "{report}"
    );
}
