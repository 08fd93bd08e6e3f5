//! A rosbag2 recording played as drivers: written by an independent writer (`mcap-ros2-support`,
//! `tests/py/write_rosbag.py`), played by `ros2-bridge --play` into the iceoryx2 services at its
//! recorded rate, read back here: every message of the configured topics published (the NaN pose
//! refused), values converted, the recording's day-old stamps mapped onto our clock, other
//! topics counted and skipped; a damaged file ends the play with the reason.

use perception::samples::{DepthImage, ImuSample, LidarScan, SlamPose};
use perception::time::monotonic_now_ns;
use perception::transport::{SensorNode, Stream};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

const BRIDGE: &str = env!("CARGO_BIN_EXE_ros2-bridge");
const SYSTEM_ID: u8 = 204;

fn python() -> String {
    std::env::var("PYTHON").unwrap_or_else(|_| "python3".into())
}

fn config(dir: &Path) -> PathBuf {
    let p = dir.join("play.toml");
    std::fs::write(
        &p,
        format!(
            "domain_id = 46\nsystem_id = {SYSTEM_ID}\ninterfaces = [\"127.0.0.1\"]\n\
             [imu]\ntopic = \"/imu\"\n[scan]\ntopic = \"/scan\"\n\
             [depth_forward]\nimage = \"/camera/depth/image_rect_raw\"\ninfo = \"/camera/depth/camera_info\"\n\
             [pose]\ntopic = \"/pose\"\ntype = \"PoseWithCovarianceStamped\"\n"
        ),
    )
    .expect("config");
    p
}

#[test]
fn a_recording_plays_into_the_services_at_its_rate() {
    let dir = std::env::temp_dir().join(format!("ros2-bridge-play-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let bag = dir.join("drive.mcap");
    let w = Command::new(python())
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/py/write_rosbag.py"))
        .arg(&bag)
        .args(["--seconds", "3"])
        .output()
        .expect("python writer (mcap-ros2-support)");
    assert!(
        w.status.success(),
        "writer: {}",
        String::from_utf8_lossy(&w.stderr)
    );
    let node = SensorNode::new("ros2-bridge-play-test", SYSTEM_ID).expect("node");
    let mut imu = node.subscriber::<ImuSample>(Stream::Imu).expect("imu");
    let mut scan = node.subscriber::<LidarScan>(Stream::Scan).expect("scan");
    let mut fwd = node
        .subscriber::<DepthImage>(Stream::DepthForward)
        .expect("fwd");
    let mut pose = node.subscriber::<SlamPose>(Stream::Pose).expect("pose");
    let stats = dir.join("stats.json");
    let t0 = Instant::now();
    let mut bridge = Command::new(BRIDGE)
        .arg("--config")
        .arg(config(&dir))
        .arg("--play")
        .arg(&bag)
        .arg("--stats-json")
        .arg(&stats)
        .spawn()
        .expect("bridge");
    let (mut n_imu, mut n_scan, mut n_fwd, mut n_pose) = (0, 0, 0, 0);
    let (mut first_imu, mut first_scan, mut first_fwd) = (None, None, None);
    let mut newest_age_ns = u64::MAX;
    loop {
        let done = matches!(bridge.try_wait(), Ok(Some(_)));
        while let Some(s) = imu.receive() {
            n_imu += 1;
            first_imu.get_or_insert(s);
            newest_age_ns = newest_age_ns.min(monotonic_now_ns().saturating_sub(s.header.stamp_ns));
        }
        while let Some(s) = scan.receive() {
            n_scan += 1;
            first_scan.get_or_insert(s);
        }
        while let Some(s) = fwd.receive() {
            n_fwd += 1;
            first_fwd.get_or_insert(s);
        }
        while pose.receive().is_some() {
            n_pose += 1;
        }
        if done || t0.elapsed() > Duration::from_secs(30) {
            break;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let status = bridge.wait().expect("bridge");
    let took = t0.elapsed().as_secs_f64();
    assert!(status.success(), "ros2-bridge --play failed");
    assert!(
        took > 2.9 && took < 20.0,
        "at the recorded rate (3 s) or slower: {took:.2} s"
    );
    // What the bridge published, by its own count: every message but the NaN pose.
    let st: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&stats).expect("stats")).expect("json");
    let published = |s: &str| st["streams"][s]["published"].as_u64().unwrap_or(0);
    assert_eq!(
        [
            published("imu"),
            published("scan"),
            published("depth_forward"),
            published("slam_pose")
        ],
        [600, 30, 47, 85],
        "{st}"
    );
    // What a reader here got of it: a subscriber keeps the last few samples, so a reader that
    // falls behind a burst (the IMU messages behind an 848 x 480 image) may lose some.
    for (name, n) in [
        ("imu", n_imu),
        ("scan", n_scan),
        ("depth", n_fwd),
        ("pose", n_pose),
    ] {
        assert!(n > 0, "{name}: none read");
    }
    let i = first_imu.expect("imu");
    assert!((i.accel_body_m_s2[2] + 9.81).abs() < 1e-4, "{i:?}");
    assert!((i.gyro_body_rad_s[2] + 0.1).abs() < 1e-4, "{i:?}");
    assert!(
        newest_age_ns < 50_000_000,
        "stamps mapped onto CLOCK_MONOTONIC: {newest_age_ns} ns"
    );
    let s = first_scan.expect("scan");
    let left = ((-std::f32::consts::FRAC_PI_2 - s.angle_min_rad) / s.angle_increment_rad)
        .round()
        .rem_euclid(s.count as f32) as usize;
    assert_eq!(s.ranges_m[left], 0.9, "{s:?}");
    let f = first_fwd.expect("fwd");
    assert_eq!((f.width, f.height), (94, 53));
    assert_eq!(f.pixels().iter().filter(|&&d| d != 0).min(), Some(&800));
    assert_eq!(st["other_topics"]["/tf_static"], 1, "{st}");
    assert_eq!(
        st["streams"]["slam_pose"]["refused"]["non-finite pose position"], 1,
        "{st}"
    );

    // A damaged recording (played up to the damage), and none at all: an error with the reason.
    let broken = dir.join("broken.mcap");
    let bytes = std::fs::read(&bag).expect("bag");
    std::fs::write(&broken, &bytes[..bytes.len() / 3]).expect("write");
    for (file, why) in [
        (&broken, "not a readable MCAP"),
        (&dir.join("none.mcap"), "none.mcap"),
    ] {
        let out = Command::new(BRIDGE)
            .arg("--config")
            .arg(config(&dir))
            .arg("--play")
            .arg(file)
            .output()
            .expect("bridge");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(why), "{why}: {err}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// Plays `bag` (under `tests/data/ros2/`) with `config` (TOML, the bridge's `system_id` is
/// `system_id`) at `speed`, reading every stream here; returns the bridge's statistics and the
/// samples read.
fn play_real(
    name: &str,
    system_id: u8,
    config: &str,
    speed: f64,
) -> (
    serde_json::Value,
    Vec<ImuSample>,
    Vec<LidarScan>,
    Vec<SlamPose>,
) {
    let dir = std::env::temp_dir().join(format!("ros2-bridge-real-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let cfg = dir.join("bridge.toml");
    std::fs::write(
        &cfg,
        format!("domain_id = 46\nsystem_id = {system_id}\ninterfaces = [\"127.0.0.1\"]\n{config}"),
    )
    .expect("config");
    let bag = Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("../tests/data/ros2/{name}.mcap"));
    let node = SensorNode::new(&format!("ros2-bridge-real-{name}"), system_id).expect("node");
    let mut imu = node.subscriber::<ImuSample>(Stream::Imu).expect("imu");
    let mut scan = node.subscriber::<LidarScan>(Stream::Scan).expect("scan");
    let mut pose = node.subscriber::<SlamPose>(Stream::Pose).expect("pose");
    let stats = dir.join("stats.json");
    let mut bridge = Command::new(BRIDGE)
        .arg("--config")
        .arg(&cfg)
        .arg("--play")
        .arg(&bag)
        .args(["--speed", &speed.to_string()])
        .arg("--stats-json")
        .arg(&stats)
        .spawn()
        .expect("bridge");
    let (mut imus, mut scans, mut poses) = (Vec::new(), Vec::new(), Vec::new());
    let t0 = Instant::now();
    loop {
        let done = matches!(bridge.try_wait(), Ok(Some(_)));
        imu.receive_each(|s| imus.push(*s));
        scan.receive_each(|s| scans.push(*s));
        pose.receive_each(|s| poses.push(*s));
        if done || t0.elapsed() > Duration::from_secs(60) {
            break;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    assert!(
        bridge.wait().expect("bridge").success(),
        "{name}: play failed"
    );
    let st: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&stats).expect("stats")).expect("json");
    let _ = std::fs::remove_dir_all(&dir);
    (st, imus, scans, poses)
}

/// Real sensors (`tests/data/ros2/README.md`): a person's backpack with an IMU and a Hokuyo
/// scanner, and a Husky's IMU and wheel odometry. Every message is taken, none refused, and
/// what arrives is what the sensors saw, in our frames.
#[test]
fn real_recordings_play_through_with_nothing_refused() {
    let (st, imus, scans, _) = play_real(
        "backpack_imu_scan",
        207,
        "[imu]\ntopic = \"/imu\"\n[scan]\ntopic = \"/scan\"\n",
        1.0,
    );
    let n = |s: &str, k: &str| count(&st, s, k);
    assert_eq!(
        [
            n("imu", "received"),
            n("imu", "published"),
            n("scan", "received"),
            n("scan", "published")
        ],
        [593, 593, 106, 106],
        "{st}"
    );
    for s in ["imu", "scan"] {
        assert_eq!(st["streams"][s]["refused"], serde_json::json!({}), "{st}");
        assert_eq!(n(s, "undecodable"), 0, "{st}");
    }
    // The scanner reports "nothing within 60 m" as 60 m and more: read as no return. A fixed
    // recording: 2663 of its 106 x 1079 beams (the README quotes the count).
    assert_eq!(
        st["streams"]["scan"]["special_ranges"][0].as_u64(),
        Some(2663),
        "{st}"
    );
    assert!(
        imus.len() > 500 && scans.len() > 90,
        "read {} and {}",
        imus.len(),
        scans.len()
    );
    // Carried by a person standing upright: gravity's reaction up, -z in FRD, about 1 g.
    let mean_z = imus
        .iter()
        .map(|s| f64::from(s.accel_body_m_s2[2]))
        .sum::<f64>()
        / imus.len() as f64;
    assert!((-10.6..-9.0).contains(&mean_z), "mean z {mean_z}");
    for s in &scans {
        // 1079 beams over 270 degrees into 360 sectors of 0.75 degrees, right of the body
        // first (ROS's counter-clockwise angles are our clockwise ones).
        assert_eq!(s.count, 360);
        let span = s.angle_increment_rad * 360.0;
        assert!((span - 270f32.to_radians()).abs() < 0.01, "{span}");
        let r = &s.ranges_m[..360];
        assert!(r
            .iter()
            .all(|r| r.is_finite() && *r >= s.range_min_m && *r <= s.range_max_m));
        // A museum hall: walls within metres in part of the field, nothing in another.
        assert!(
            r.iter().any(|&r| r < 5.0) && r.iter().any(|&r| r >= 59.9),
            "{r:?}"
        );
    }

    let (st, imus, _, poses) = play_real(
        "husky_imu_odom",
        208,
        "[imu]\ntopic = \"/imu/data\"\n[pose]\ntopic = \"/odom\"\ntype = \"Odometry\"\n",
        10.0,
    );
    assert_eq!(
        [
            count(&st, "imu", "published"),
            count(&st, "slam_pose", "published")
        ],
        [901, 300],
        "{st}"
    );
    for s in ["imu", "slam_pose"] {
        assert_eq!(st["streams"][s]["refused"], serde_json::json!({}), "{st}");
    }
    // The Husky's IMU publishes in its own mounting frame (its y axis up), which the recording
    // gives only as a transform the bridge does not read: gravity arrives on the body's y
    // axis until `[imu] rotation_deg` says how it is mounted. `flight doctor` says so
    // (launcher/tests/integration/ros2.rs).
    let mean = |k: usize| {
        imus.iter()
            .map(|s| f64::from(s.accel_body_m_s2[k]))
            .sum::<f64>()
            / imus.len() as f64
    };
    assert!(
        mean(1) < -9.0 && mean(2).abs() < 1.0,
        "y {} z {}",
        mean(1),
        mean(2)
    );
    // Wheel odometry on flat ground: in the odom frame (ENU) the height stays 0; NED down 0.
    assert!(poses.len() > 250, "{}", poses.len());
    assert!(
        poses.iter().all(|p| p.pos_ned_m[2].abs() < 1e-3),
        "odometry height"
    );
    let moved = {
        let (a, b) = (poses[0].pos_ned_m, poses[poses.len() - 1].pos_ned_m);
        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
    };
    assert!(moved > 1.0, "the Husky drove: {moved} m");
}

/// One of the bridge's counters for a stream.
fn count(st: &serde_json::Value, s: &str, k: &str) -> u64 {
    st["streams"][s][k].as_u64().unwrap_or(0)
}
