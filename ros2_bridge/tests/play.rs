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
    // falls behind a burst loses some (an unoptimised build reduces each 848 x 480 image in
    // tens of milliseconds, and the IMU messages behind it then come at once).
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
