//! Follow mode end to end, with no PX4: the stand-in plays the autopilot (its own model flies
//! and it sends HIL_STATE_QUATERNION on PX4 SIH's display link, sensors off), and a second
//! SITL process in follow mode renders every sensor from that ground truth, as it does for PX4
//! SIH. The flight process flies the autopilot and feeds it ODOMETRY.
//!
//! Each test has its own PX4 instance, so ports and iceoryx2 services never collide.

use mavlink_bridge::{BridgeConfig, SetpointFrame, SetpointStreamer, Vehicle, VelocitySetpoint};
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crate::common::{temp_dir, wait_with_deadline, SAR};

/// A child process stopped with SIGTERM when dropped; `finish` stops it and returns stderr.
struct Proc(Option<Child>);

impl Proc {
    fn spawn(args: &[&str]) -> Self {
        let child = Command::new(SAR)
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn flight");
        Self(Some(child))
    }

    fn finish(mut self) -> String {
        let Some(mut child) = self.0.take() else {
            return String::new();
        };
        if let Ok(pid) = i32::try_from(child.id()) {
            // SAFETY: signalling our own child.
            unsafe {
                libc::kill(pid, libc::SIGTERM);
            }
        }
        let _ = child.wait();
        let mut err = String::new();
        if let Some(mut e) = child.stderr.take() {
            let _ = e.read_to_string(&mut err);
        }
        err
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(mut child) = self.0.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

#[test]
fn a_mission_flies_an_autopilot_whose_sensors_a_follower_renders() {
    let dir = temp_dir("follow-mission");
    let sj = dir.join("summary.json");
    let map = two_goal_arena(&dir);
    // The autopilot: the stand-in's own model, no sensors of its own (the follower has them).
    let autopilot = Proc::spawn(&["sitl", "--instance", "80", "--no-sensors"]);
    let mission = Command::new(SAR)
        .args([
            "mission",
            "--instance",
            "80",
            "--follow",
            "udpin:127.0.0.1:19490",
            "--global-origin",
            "47.397742,8.545594,489.4",
            // The take-off the PX4 runs use (docs/px4.md): OFFBOARD on the ground, then the
            // loop climbs holding the pad.
            "--takeoff",
            "offboard",
            "--map",
        ])
        .arg(&map)
        .arg("--log-dir")
        .arg(&dir)
        .arg("--summary-json")
        .arg(&sj)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn mission");
    let out = wait_with_deadline(mission, Duration::from_secs(400));
    let autopilot_err = autopilot.finish();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "mission failed ({}):\n{stdout}\n{stderr}\nautopilot:\n{autopilot_err}",
        out.status
    );
    assert!(
        stderr.contains("following the autopilot on udpin:127.0.0.1:19490"),
        "{stderr}"
    );
    assert!(
        stderr.contains("took_off: 1.5 m, offboard climb"),
        "the loop flew the climb: {stderr}"
    );
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&sj).expect("summary")).expect("json");
    assert_eq!(s["goal_count"], 2, "{s}");
    assert_eq!(s["goals_reached"], 2, "{s}");
    assert_eq!(s["collisions"], 0, "{s}");
    assert_eq!(s["landed_disarmed"], true, "{s}");
    let clearance = s["min_clearance_m"].as_f64().expect("clearance");
    assert!(clearance > 0.5, "min clearance {clearance} m");
    // The follower's truth log follows the autopilot all the way (armed, airborne, back).
    let log = PathBuf::from(s["log_path"].as_str().expect("log path"));
    let truth = sitl::truth_log::read(&log.with_extension("truth.csv")).expect("truth log");
    assert!(truth.iter().any(|r| r.armed), "armed rows");
    let top = truth.iter().map(|r| -r.pos_ned_m[2]).fold(0.0, f64::max);
    assert!(top > 1.3, "the follower saw the climb: {top} m");
    assert!(truth.iter().all(|r| r.crashes == 0), "no contact");
    // The autopilot got the flight process's vision pose, close to its own truth.
    let line = autopilot_err
        .lines()
        .find(|l| l.contains("vision pose(s) (ODOMETRY) received"))
        .unwrap_or_else(|| panic!("no ODOMETRY report:\n{autopilot_err}"));
    let count: u64 = line
        .split(": ")
        .nth(2)
        .and_then(|p| p.split(" vision pose(s)").next())
        .and_then(|n| n.trim().parse().ok())
        .unwrap_or_else(|| panic!("count in `{line}`"));
    // The SLAM pose comes at 30 Hz; most of the flight's time must have reached it.
    let flight_s = s["flight_time_s"].as_f64().expect("flight time");
    assert!(
        count as f64 > 20.0 * flight_s && flight_s > 15.0,
        "ODOMETRY at the SLAM rate over the {flight_s} s flight: {line}"
    );
    let err_m: f64 = line
        .rsplit("the last ")
        .next()
        .and_then(|t| t.split(" m").next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("error in `{line}`"));
    assert!(err_m < 0.2, "vision pose off the autopilot's truth: {line}");
}

/// The default arena with its first two goals only (up the corridor, into the hall): the
/// same walls, sensors and take-off as the default mission, in under half its flight time
/// (CI time; the full mission flies in `mission.rs`).
fn two_goal_arena(dir: &Path) -> PathBuf {
    let full = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../world/maps/sar_arena.toml"
    ))
    .expect("default arena");
    let third = full
        .find("[[goals]]\nname = \"hall_south\"")
        .expect("third goal");
    let starts = full.find("[[starts]]").expect("starts");
    let path = dir.join("two_goals.toml");
    std::fs::write(&path, format!("{}{}", &full[..third], &full[starts..])).expect("map");
    path
}

/// Two maps: an open floor where the autopilot flies, and the same floor with a wall 1.5 m
/// north of the pad, which only the follower knows.
fn maps(dir: &Path) -> (PathBuf, PathBuf) {
    let open = dir.join("open.toml");
    let pad = "[[starts]]\nname = \"pad\"\npos_m = [1.1, 1.1]\nyaw_deg = 0.0\n";
    std::fs::write(
        &open,
        format!("name = \"open\"\nfloor_height_m = 0.0\n{pad}"),
    )
    .expect("map");
    let wall = dir.join("wall.toml");
    std::fs::write(
        &wall,
        format!(
            "name = \"wall\"\nfloor_height_m = 0.0\n\
             [[boxes]]\nname = \"north_wall\"\nkind = \"wall\"\nmin_m = [2.6, -3.0, 0.0]\nmax_m = [2.8, 5.0, 2.4]\n{pad}"
        ),
    )
    .expect("map");
    (open, wall)
}

#[test]
fn contact_in_the_followers_world_force_disarms_the_autopilot() {
    let dir = temp_dir("follow-contact");
    let (open, wall) = maps(&dir);
    // The autopilot's estimate exact: the check below reads where it says it was disarmed.
    let autopilot = Proc::spawn(&[
        "sitl",
        "--instance",
        "81",
        "--no-sensors",
        "--estimate",
        "exact",
        "--map",
        open.to_str().expect("utf-8"),
    ]);
    let follower = Proc::spawn(&[
        "sitl",
        "--instance",
        "81",
        "--follow",
        "udpin:127.0.0.1:19491",
        "--map",
        wall.to_str().expect("utf-8"),
    ]);
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("runtime");
    let disarmed_in_air = rt.block_on(async {
        let v = Vehicle::connect(
            "udpin:127.0.0.1:14621",
            BridgeConfig {
                system_id: 82,
                ..BridgeConfig::default()
            },
        )
        .await
        .expect("bridge");
        v.wait_armable(Duration::from_secs(15))
            .await
            .expect("armable");
        v.arm().await.expect("arm");
        v.takeoff(1.5).await.expect("take-off in the open");
        let streamer = SetpointStreamer::start(&v, 20.0, Duration::from_millis(300));
        v.start_offboard(&streamer, Duration::from_millis(500))
            .await
            .expect("offboard");
        // North at 0.5 m/s: free in the autopilot's world, a wall in the follower's.
        let north = VelocitySetpoint {
            frame: SetpointFrame::LocalNed,
            vel_m_s: [0.5, 0.0, 0.0],
            yaw_rate_rad_s: 0.0,
        };
        let deadline = Instant::now() + Duration::from_secs(10);
        while v.state().armed && Instant::now() < deadline {
            streamer.set(north);
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        let s = v.state();
        assert!(!s.armed, "the autopilot was disarmed");
        s.pos_ned_m
    });
    let follower_err = follower.finish();
    drop(autopilot);
    assert!(
        follower_err.contains("Crash detected: collision with north_wall"),
        "{follower_err}"
    );
    assert!(
        follower_err.contains("1 crash(es)"),
        "reported at stop: {follower_err}"
    );
    let p = disarmed_in_air.expect("position known");
    assert!(
        (1.6..2.6).contains(&p[0]) && -p[2] > 0.5,
        "disarmed in the air at the wall, at {p:?}"
    );
}

#[test]
fn one_follower_renders_two_autopilots_that_see_each_other() {
    // Two stand-in autopilots in one world (systems 93 and 94), followed by one process.
    let map = Path::new(env!("CARGO_MANIFEST_DIR")).join("../world/maps/team_arena.toml");
    let map = map.to_str().expect("utf-8");
    let autopilots = Proc::spawn(&[
        "sitl",
        "--instance",
        "92",
        "--vehicles",
        "2",
        "--no-sensors",
        "--map",
        map,
    ]);
    let follower = Proc::spawn(&[
        "sitl",
        "--instance",
        "92",
        "--follow",
        "udpin:127.0.0.1:19502,udpin:127.0.0.1:19503",
        "--map",
        map,
    ]);
    let mut subs = [93u8, 94].map(|id| {
        let n =
            perception::transport::SensorNode::new(&format!("follow-two-{id}"), id).expect("node");
        let s = n
            .subscriber::<perception::samples::SlamPose>(perception::transport::Stream::Pose)
            .expect("pose subscriber");
        (n, s)
    });
    let mut seen = [None, None];
    let deadline = Instant::now() + Duration::from_secs(10);
    while seen.iter().any(Option::is_none) && Instant::now() < deadline {
        for (k, (_, s)) in subs.iter_mut().enumerate() {
            if let Some(p) = s.poll(perception::time::monotonic_now_ns()) {
                seen[k] = Some(p.pos_ned_m);
            }
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    std::thread::sleep(Duration::from_millis(500));
    let err = follower.finish();
    drop(autopilots);
    let [Some(a), Some(b)] = seen else {
        panic!("SLAM poses from both followed vehicles: {seen:?}\n{err}");
    };
    // Each on its own start pose of the map.
    let world = world::World::from_file(Path::new(map)).expect("map");
    for (p, s) in [(a, &world.starts[0]), (b, &world.starts[1])] {
        let d =
            ((f64::from(p[0]) - s.north_m).powi(2) + (f64::from(p[1]) - s.east_m).powi(2)).sqrt();
        assert!(d < 0.1, "pose {p:?} is not on start {}", s.name);
    }
    for id in [93, 94] {
        assert!(
            err.contains(&format!("system {id} (followed) stopped"))
                && err
                    .lines()
                    .any(|l| l.contains(&format!("system {id} (followed)"))
                        && l.contains("closest team-mate")),
            "each follower sees the other: {err}"
        );
    }
}
