//! The default mission with every sensor stream through ROS 2 (issue 28): the SITL publishes
//! its sensors under another vehicle's services (`--sensor-id`), a bridge sends them out as
//! ROS 2 topics (`/sim/...`), a node of an independent middleware (Eclipse Cyclone DDS,
//! `tests/py/ros2_peer.py --relay /sim`) decodes each message and publishes it again under the
//! names drivers use (`/scan`, `/camera/depth/image_rect_raw`, ...), and the vehicle's bridge
//! feeds them to the flight process, which knows nothing of it. Forty seconds in, the node
//! sends one message of each bad kind among the good ones: each is refused and counted, and the
//! flight flies on. DDS stays on this host (unicast discovery to 127.0.0.1).

use crate::common::{
    flight_bin, json_line, python, script, summary, temp_dir, wait_with_deadline, SAR,
};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::Duration;

/// This test's own PX4 instance (vehicle 79), the SITL's sensors as vehicle 179's, DDS domain.
/// Instance 71 collided: its flight link's port (14540 + i) is instance 31's SITL port (14580 +
/// i), and another test flies instance 31 at the same time.
const INSTANCE: u8 = 78;
const VEHICLE: u8 = 79;
const SIM_SENSORS: u8 = 179;
const DOMAIN: u16 = 43;
/// The sensor topics `tests/py/ros2_peer.py --relay` republishes, as config tables.
const PEER_TOPICS: &str = include_str!("../../../tests/py/ros2_peer_topics.toml");

fn bridge_bin() -> PathBuf {
    let bin = flight_bin().with_file_name("ros2-bridge");
    assert!(
        bin.is_file(),
        "{} is missing: cargo test --workspace builds it",
        bin.display()
    );
    bin
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).expect("config");
    p
}

/// `ros2-bridge --play bag` with `cfg` at `speed` times the recorded rate.
fn play(cfg: &Path, bag: &Path, speed: f64) -> Child {
    Command::new(bridge_bin())
        .arg("--config")
        .arg(cfg)
        .arg("--play")
        .arg(bag)
        .args(["--speed", &speed.to_string()])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("ros2-bridge --play")
}

fn stop(mut c: Child) -> Output {
    let _ = Command::new("kill")
        .args(["-TERM", &c.id().to_string()])
        .status();
    for _ in 0..100 {
        if let Ok(Some(_)) = c.try_wait() {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = c.kill();
    c.wait_with_output().expect("output")
}

#[test]
fn the_default_mission_flies_with_every_sensor_through_ros2_and_cyclone_dds() {
    let dir = temp_dir("ros2");
    let sim = write(
        &dir,
        "sim.toml",
        &format!(
            "domain_id = {DOMAIN}\nsystem_id = {VEHICLE}\ninterfaces = [\"127.0.0.1\"]\n\
             [sensors_out]\nsystem_id = {SIM_SENSORS}\nprefix = \"/sim\"\nmap_frame = \"nwu\"\n"
        ),
    );
    let vehicle = write(
        &dir,
        "vehicle.toml",
        &format!(
            r#"domain_id = {DOMAIN}
system_id = {VEHICLE}
interfaces = ["127.0.0.1"]
{PEER_TOPICS}
[pose]
topic = "/pose"
type = "PoseStamped"
map_frame = "nwu"
"#
        ),
    );
    let sitl = Command::new(SAR)
        .args(["sitl", "--instance", &INSTANCE.to_string()])
        .args(["--sensor-id", &SIM_SENSORS.to_string()])
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(dir.join("sitl.err")).expect("log"))
        .spawn()
        .expect("sitl");
    let bridge = |config: &Path, name: &str| {
        Command::new(bridge_bin())
            .arg("--config")
            .arg(config)
            .arg("--stats-json")
            .arg(dir.join(format!("{name}.json")))
            .stdout(std::fs::File::create(dir.join(format!("{name}.txt"))).expect("log"))
            .stderr(Stdio::piped())
            .spawn()
            .expect("ros2-bridge")
    };
    let out_bridge = bridge(&sim, "bridge_sim");
    let in_bridge = bridge(&vehicle, "bridge_vehicle");
    let relay = Command::new(python())
        .arg(script("ros2_peer.py"))
        .args([
            "--domain",
            &DOMAIN.to_string(),
            "--relay",
            "/sim",
            "--seconds",
            "600",
        ])
        // Mid-flight, one message of each bad kind among the good ones.
        .args(["--bad-at", "40"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("cyclone dds relay");
    std::thread::sleep(Duration::from_secs(2));
    let flight = Command::new(flight_bin())
        .args(["run", "--system-id", &VEHICLE.to_string(), "--log-dir"])
        .arg(&dir)
        .arg("--summary-json")
        .arg(dir.join("summary.json"))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("flight");
    let out = wait_with_deadline(flight, Duration::from_secs(420));
    let relay = stop(relay);
    let _ = stop(in_bridge);
    let _ = stop(out_bridge);
    let _ = stop(sitl);
    let read = |n: &str| std::fs::read_to_string(dir.join(n)).unwrap_or_default();
    let stdout = String::from_utf8_lossy(&out.stdout);
    eprintln!(
        "{stdout}\nvehicle bridge:\n{}\nsim bridge:\n{}\nrelay: {}",
        read("bridge_vehicle.txt"),
        read("bridge_sim.txt"),
        String::from_utf8_lossy(&relay.stdout).trim()
    );
    assert!(
        out.status.success(),
        "mission through ROS 2 failed ({}):\n{stdout}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    let s = summary(&dir.join("summary.json"));
    assert_eq!(s["goal_count"], 5, "{s}");
    assert_eq!(s["goals_reached"], 5, "{s}");
    assert_eq!(s["collisions"], 0, "{s}");
    assert_eq!(s["landed_disarmed"], true, "{s}");
    assert_eq!(s["rejected"], serde_json::json!([0, 0, 0, 0, 0, 0]), "{s}");
    // imu, scan, forward, down, pose: every one came, through ROS 2 (the SITL published none
    // of the vehicle's own services).
    for i in 0..5 {
        assert!(
            s["received"][i].as_u64().unwrap_or(0) > 100,
            "stream {i}: {s}"
        );
    }
    let relayed = json_line(&String::from_utf8_lossy(&relay.stdout), "ros2_peer.py");
    for t in [
        "imu",
        "scan",
        "camera/depth/image_rect_raw",
        "down/depth/image_rect_raw",
        "pose",
    ] {
        assert!(
            relayed["relayed"][t].as_u64().unwrap_or(0) > 100,
            "{t}: {relayed}"
        );
    }
    assert_eq!(
        relayed["bad_sent"].as_array().map(Vec::len),
        Some(6),
        "{relayed}"
    );
    let stats: serde_json::Value =
        serde_json::from_str(&read("bridge_vehicle.json")).expect("bridge stats");
    // Each bad message refused once, by its reason; nothing else refused; the flight above
    // flew on (no degraded decision needed: one bad message is one missing sample).
    let bad = [
        ("imu", "stamp far from its arrival"),
        ("scan", "scan: no beams"),
        ("depth_forward", "image size disagrees"),
        ("depth_down", "image far too large"),
        ("slam_pose", "non-finite pose position"),
    ];
    for st in ["imu", "scan", "depth_forward", "depth_down", "slam_pose"] {
        let c = &stats["streams"][st];
        assert!(c["published"].as_u64().unwrap_or(0) > 100, "{st}: {stats}");
        assert_eq!(c["undecodable"], 0, "{st}: {stats}");
        let refused = c["refused"].as_object().cloned().unwrap_or_default();
        let total: u64 = refused.values().filter_map(|v| v.as_u64()).sum();
        let want = if st == "depth_forward" { 2 } else { 1 };
        assert_eq!(total, want, "{st}: {stats}");
        for (_, why) in bad.iter().filter(|(s, _)| *s == st) {
            assert!(
                refused.keys().any(|k| k.contains(why)),
                "{st}: {why}: {stats}"
            );
        }
    }
    assert!(
        stats["streams"]["depth_forward"]["refused"]
            .as_object()
            .is_some_and(|m| m.keys().any(|k| k.contains("rgb8"))),
        "{stats}"
    );
}

/// `flight doctor` against a real recording played through the bridge
/// (`tests/data/ros2/husky_imu_odom.mcap`): the Husky's IMU driver publishes in the IMU's own
/// mounting (its y axis up). Without `[imu] rotation_deg` the doctor fails the vehicle on it
/// (the estimator would read 1 g of vertical acceleration, and no turn), told the mounting, it
/// passes it, and the estimator's yaw rate follows the turn the odometry shows.
#[test]
fn the_doctor_finds_a_real_imus_mounting_until_the_bridge_is_told_it() {
    const SYSTEM_ID: u8 = 209;
    let dir = temp_dir("ros2-doctor");
    let bag = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/data/ros2/husky_imu_odom.mcap");
    for (mounting, expect) in [("", "FAIL"), ("rotation_deg = [90.0, 0.0, 0.0]\n", "ok")] {
        let cfg = write(
            &dir,
            "husky.toml",
            &format!(
                "domain_id = 48\nsystem_id = {SYSTEM_ID}\ninterfaces = [\"127.0.0.1\"]\n\
                 [imu]\ntopic = \"/imu/data\"\n{mounting}[pose]\ntopic = \"/odom\"\ntype = \"Odometry\"\n"
            ),
        );
        let bridge = play(&cfg, &bag, 1.0);
        std::thread::sleep(Duration::from_millis(500));
        // No autopilot here: the link's findings fail; the sensors' are what this is about.
        let out = Command::new(flight_bin())
            .args([
                "doctor",
                "--system-id",
                &SYSTEM_ID.to_string(),
                "--seconds",
                "3",
            ])
            .arg("--log-dir")
            .arg(&dir)
            .output()
            .expect("flight doctor");
        let _ = stop(bridge);
        let text = String::from_utf8_lossy(&out.stdout);
        let line = text
            .lines()
            .find(|l| l.split_whitespace().nth(1) == Some("gravity"))
            .unwrap_or_else(|| panic!("no gravity line:\n{text}"));
        assert!(
            line.trim_start().starts_with(expect),
            "{mounting:?}: {line}\n{text}"
        );
        if expect == "FAIL" {
            assert!(line.contains("rotation_deg"), "{line}");
        }
        let imu = text
            .lines()
            .find(|l| l.split_whitespace().nth(1) == Some("imu"))
            .unwrap_or_else(|| panic!("no imu line:\n{text}"));
        assert!(imu.contains("Hz"), "{imu}");

        // The estimator on the same recording (ten times its rate): the Husky turns 77 degrees
        // by its odometry. Its yaw rate is the gyro's z: without the mounting it is the IMU's
        // z, a horizontal axis, and reads no turn at all.
        let (turned, gyro_turned, speed) = estimate_along(&cfg, &bag, SYSTEM_ID);
        eprintln!(
            "{mounting:?}: odometry turned {turned:.3} rad, the estimator's yaw rate {gyro_turned:.3} rad, speed {speed:.2} m/s\n{line}"
        );
        // Clockwise seen from above: positive in NED.
        assert!(turned > 1.2, "the odometry's heading change: {turned} rad");
        if expect == "ok" {
            assert!(
                (gyro_turned - turned).abs() < 0.25 * turned,
                "the estimator's yaw rate, integrated: {gyro_turned} rad against {turned}"
            );
        } else {
            assert!(gyro_turned.abs() < 0.2, "{gyro_turned} rad");
        }
        assert!(
            (0.6..1.3).contains(&speed),
            "the estimate's speed {speed} m/s (odometry: about 1)"
        );
    }
}

/// Plays `bag` ten times faster through the bridge and feeds what arrives into the flight
/// process's estimator: the pose's heading change (rad), the estimator's yaw rate integrated
/// over the IMU's stamps (rad), and the estimate's median horizontal speed (m/s). Played
/// faster, the stamps run faster too (they are mapped onto the time of play, as a driver's
/// would be), so the integral and the speed are scaled back by the speed of play.
fn estimate_along(cfg: &Path, bag: &Path, system_id: u8) -> (f64, f64, f64) {
    use perception::samples::{ImuSample, SlamPose};
    use perception::transport::{SensorNode, Stream};
    const SPEED: f64 = 10.0;
    let node = SensorNode::new("ros2-doctor-estimate", system_id).expect("node");
    let mut imu = node.subscriber::<ImuSample>(Stream::Imu).expect("imu");
    let mut pose = node.subscriber::<SlamPose>(Stream::Pose).expect("pose");
    let mut play = play(cfg, bag, SPEED);
    let mut est = flight::estimator::Estimator::default();
    let mut last_heading: Option<f64> = None;
    let (mut turned, mut gyro_turned, mut prev_imu_ns) = (0.0, 0.0, None::<u64>);
    let mut speeds = Vec::new();
    let t0 = std::time::Instant::now();
    loop {
        let done = matches!(play.try_wait(), Ok(Some(_)));
        // In stamp order is not needed: each stream is integrated on its own.
        imu.receive_each(|s| {
            est.on_imu(s);
            if let Some(p) = prev_imu_ns {
                gyro_turned += f64::from(est.yaw_rate_rad_s())
                    * s.header.stamp_ns.saturating_sub(p) as f64
                    * 1e-9;
            }
            prev_imu_ns = Some(s.header.stamp_ns);
        });
        pose.receive_each(|p| {
            est.on_pose(p);
            let h = f64::from(p.yaw_rad());
            if let Some(last) = last_heading {
                use std::f64::consts::PI;
                turned += (h - last + PI).rem_euclid(2.0 * PI) - PI;
            }
            last_heading = Some(h);
            let v = est.state().vel_ned_m_s;
            speeds.push(f64::from(v[0].hypot(v[1])));
        });
        if done || t0.elapsed() > Duration::from_secs(30) {
            break;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    speeds.sort_by(f64::total_cmp);
    let speed = speeds.get(speeds.len() / 2).copied().unwrap_or(0.0);
    (turned, gyro_turned * SPEED, speed / SPEED)
}

/// The same recording under a flight process (the stand-in as its autopilot, the stand-in's
/// own sensors on another vehicle's services): the IMU in its own mounting is refused before
/// anything arms (`flight::gravity`, the supervisor's pre-flight gate).
#[test]
fn a_real_imu_in_its_own_mounting_keeps_the_vehicle_on_the_ground() {
    // Instance 95: its ports (14635, 14645, 14675) are no other test's (doctor.rs says how
    // they collide).
    const INSTANCE: u8 = 95;
    const VEHICLE: u8 = 96;
    let dir = temp_dir("ros2-preflight");
    let bag = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/data/ros2/husky_imu_odom.mcap");
    let cfg = write(
        &dir,
        "husky.toml",
        &format!(
            "domain_id = 49\nsystem_id = {VEHICLE}\ninterfaces = [\"127.0.0.1\"]\n\
             [imu]\ntopic = \"/imu/data\"\n[pose]\ntopic = \"/odom\"\ntype = \"Odometry\"\n"
        ),
    );
    let sitl = Command::new(SAR)
        .args([
            "sitl",
            "--instance",
            &INSTANCE.to_string(),
            "--sensor-id",
            "195",
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("sitl");
    let bridge = play(&cfg, &bag, 1.0);
    let flight = Command::new(flight_bin())
        .args(["run", "--system-id", &VEHICLE.to_string(), "--log-dir"])
        .arg(&dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("flight");
    let out = wait_with_deadline(flight, Duration::from_secs(60));
    let _ = stop(bridge);
    let _ = stop(sitl);
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(!out.status.success(), "{text}");
    assert!(
        text.contains("pre-flight: the IMU's gravity is more than 25 degrees"),
        "{text}"
    );
    assert!(!text.contains("flight: armed"), "armed: {text}");
}
