//! End-to-end flights: the SITL and the flight process as two processes, talking only through
//! iceoryx2 and MAVLink over loopback UDP; logs read back by the Python `mcap` package.
//!
//! Needs Python 3 with `mcap`, `iceoryx2` and `pymavlink` (`.ci/run` installs them). Each test
//! has its own PX4 instance, so ports and iceoryx2 services never collide.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use crate::common::{
    check_mcap, flight_bin, json_line, python, script, summary, temp_dir, wait_with_deadline, SAR,
    SHORT_MAP,
};

/// Runs `sar mission ARGS --log-dir DIR --summary-json SJ` to completion (or the deadline).
fn run_mission(args: &[&str], dir: &Path, sj: &Path, limit: Duration) -> Output {
    let child = Command::new(SAR)
        .arg("mission")
        .args(args)
        .arg("--log-dir")
        .arg(dir)
        .arg("--summary-json")
        .arg(sj)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn flight");
    wait_with_deadline(child, limit)
}

fn path_str(p: &Path) -> &str {
    p.to_str().expect("temp paths are UTF-8")
}

#[test]
fn default_mission_two_processes_all_goals_no_collision() {
    let dir = temp_dir("mission");
    let sj = dir.join("summary.json");
    // A Foxglove WebSocket client watches the flight live while it flies (issue 15).
    let live = Command::new(python())
        .arg(script("live_client.py"))
        .args(["ws://127.0.0.1:8830", "--count", "30", "--timeout", "300"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("live client");
    let out = run_mission(
        &["--instance", "30", "--live", "127.0.0.1:8830"],
        &dir,
        &sj,
        Duration::from_secs(400),
    );
    let live = wait_with_deadline(live, Duration::from_secs(30));
    let live_out = String::from_utf8_lossy(&live.stdout);
    assert!(
        live.status.success(),
        "live client: {live_out}\n{}",
        String::from_utf8_lossy(&live.stderr)
    );
    let live_report = json_line(&live_out, "live client");
    assert_eq!(live_report["first"]["/scan"]["type"], "foxglove.LaserScan");
    assert!(
        live_report["first"]["/scan"]["ranges"]
            .as_u64()
            .is_some_and(|n| n > 0),
        "{live_out}"
    );
    assert_eq!(
        live_report["first"]["/slam/pose"]["type"],
        "foxglove.PoseInFrame"
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "mission failed ({}):\n{stdout}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    let s = summary(&sj);
    assert_eq!(s["goals_reached"], s["goal_count"], "{s}");
    assert_eq!(s["goal_count"], 5);
    assert_eq!(s["collisions"], 0);
    assert_eq!(s["landed_disarmed"], true);
    // The emergency override acts at 0.6 m; the collision sphere is 0.4 m.
    let clearance = s["min_clearance_m"].as_f64().expect("clearance");
    assert!(clearance > 0.5, "min clearance {clearance} m");
    // imu, scan, forward, down, pose, up: none rejected, and the upward ranger streamed.
    assert_eq!(s["rejected"], serde_json::json!([0, 0, 0, 0, 0, 0]));
    assert!(s["received"][5].as_u64().unwrap_or(0) > 100, "{s}");
    // The default guidance: APF again (issue 27: the trained actor falls short of it with the
    // 3D safety filter).
    assert!(stdout.contains("guidance:       apf"), "{stdout}");
    // Issue 6: the SITL's SLAM z drifts in the corridor; the depth + IMU estimate does not.
    let a = &s["altitude"];
    let num = |k: &str| a[k].as_f64().unwrap_or_else(|| panic!("{k} in {a}"));
    assert!(
        num("max_slam_drift_m") > 0.30,
        "raw SLAM drift too small: {a}"
    );
    assert!(num("raw_max_m") > 0.30, "{a}");
    assert!(num("corrected_rmse_m") <= 0.05, "{a}");
    assert!(num("corrected_max_m") <= 0.15, "{a}");
    let real = a["real_floor_changes"].as_array().map_or(0, Vec::len);
    assert_eq!(real, 2, "onto and off the platform: {a}");
    assert_eq!(a["matched"], real, "every floor change detected: {a}");
    assert_eq!(a["invented"], 0, "none invented: {a}");
    assert_eq!(a["split_parts"], 0, "each step detected once: {a}");
    let alt_plot =
        std::fs::read_to_string(s["altitude_plot_path"].as_str().expect("altitude plot"))
            .expect("altitude plot");
    for line in ["truth", "SLAM z", "corrected", "surface below (truth)"] {
        assert!(
            alt_plot.contains(line),
            "{line} in the altitude plot's legend"
        );
    }
    let alt_png = std::fs::read(s["altitude_plot_png_path"].as_str().expect("altitude png"))
        .expect("altitude png");
    assert_eq!(&alt_png[1..4], b"PNG");
    // The stand-alone report reads the same files and agrees.
    let log_path = Path::new(s["log_path"].as_str().expect("log path"));
    let truth = log_path.with_extension("truth.csv");
    let again = Command::new(SAR)
        .args([
            "altitude-report",
            "--log",
            path_str(log_path),
            "--truth",
            path_str(&truth),
        ])
        .output()
        .expect("altitude-report");
    let text = String::from_utf8_lossy(&again.stdout);
    assert!(again.status.success(), "{text}");
    assert!(
        text.contains(&format!("RMSE {:.3} m", num("corrected_rmse_m"))),
        "{text}"
    );
    // A damaged truth file is refused, naming the line.
    let bad = dir.join("bad-truth.csv");
    std::fs::write(&bad, "stamp_ns,time_s,north_m,east_m,down_m,ground_up_m,slam_z_error_m,armed,crashes\n1,0,0,0,0,0,0,2,0\n2,0,0,0,0,0,0,1,0\n").expect("write");
    let refused = Command::new(SAR)
        .args([
            "altitude-report",
            "--log",
            path_str(log_path),
            "--truth",
            path_str(&bad),
        ])
        .output()
        .expect("altitude-report");
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success() && err.contains("line 2"), "{err}");
    let plot = std::fs::read_to_string(s["plot_path"].as_str().expect("plot path")).expect("plot");
    assert!(
        plot.contains("<polyline") && plot.contains("room_platform") && plot.contains("east, m"),
        "plan-view plot"
    );
    let plot_png = std::fs::read(s["plot_png_path"].as_str().expect("plot png")).expect("png");
    assert_eq!(&plot_png[1..4], b"PNG");
    let log = s["log_path"].as_str().expect("log path");
    let report = check_mcap(log, &["--min-duration", "30"]);
    assert_eq!(report["complete"], true);
    assert_eq!(report["goals"].as_array().map(Vec::len), Some(5));
    assert!(report["outcome"]
        .as_str()
        .is_some_and(|o| o.starts_with("success")));
    // Our own summary subcommand agrees with the independent reader.
    let own = Command::new(flight_bin())
        .args(["log-summary", log])
        .output()
        .expect("log-summary");
    let own = String::from_utf8_lossy(&own.stdout);
    let scans = report["counts"]["/scan"].as_u64().expect("scan count");
    assert!(
        own.contains(&format!("foxglove.LaserScan     {scans}")),
        "{own}"
    );
    // Replay with the logged setup: every setpoint again, bit for bit.
    let replay = Command::new(flight_bin())
        .args(["replay", log])
        .output()
        .expect("replay");
    let text = String::from_utf8_lossy(&replay.stdout);
    assert!(
        replay.status.success() && text.contains("every setpoint equals the recorded one"),
        "{text}\n{}",
        String::from_utf8_lossy(&replay.stderr)
    );
    let setpoints = report["counts"]["/setpoint"].as_u64().expect("setpoints");
    assert!(
        text.contains(&format!(
            "{setpoints} recorded, {setpoints} replayed, {setpoints} identical"
        )),
        "{text}"
    );
    // Another guidance on the same inputs (the trained actor; APF flew the mission): a new log
    // with both, and the differences.
    let out_dir = dir.join("replay");
    let cf = Command::new(flight_bin())
        .args(["replay", log, "--guidance", "trained", "--out-dir"])
        .arg(&out_dir)
        .output()
        .expect("counterfactual replay");
    let text = String::from_utf8_lossy(&cf.stdout);
    assert!(cf.status.success(), "{text}");
    assert!(text.contains("guidance:    trained"), "{text}");
    assert!(text.contains("result:      differs"), "{text}");
    let new_log = std::fs::read_dir(&out_dir)
        .expect("replay dir")
        .filter_map(Result::ok)
        .map(|e| e.path())
        .find(|p| p.extension().is_some_and(|x| x == "mcap"))
        .expect("new log");
    let own = Command::new(flight_bin())
        .arg("log-summary")
        .arg(&new_log)
        .output()
        .expect("log-summary");
    let own = String::from_utf8_lossy(&own.stdout);
    assert!(
        own.contains(&format!(
            "/setpoint/recorded   setpoint.Setpoint      {setpoints}"
        )),
        "{own}"
    );
}

#[test]
fn sensor_publisher_killed_mid_flight_hovers_then_lands() {
    let dir = temp_dir("sensors-killed");
    let sj = dir.join("summary.json");
    let out = run_mission(
        &["--instance", "31", "--kill-sensors-at", "20"],
        &dir,
        &sj,
        Duration::from_secs(200),
    );
    assert_eq!(
        out.status.code(),
        Some(2),
        "a mission cut short is a failure"
    );
    let s = summary(&sj);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        s["abort_reason"]
            .as_str()
            .is_some_and(|r| r.contains("sensors stale")),
        "{s}\n{stderr}"
    );
    // With the IMU gone, the loop's 10 Hz watchdog decides: 30 hover decisions over the 3 s
    // before landing (about 56 here), fewer where a loaded machine wakes it late.
    assert!(
        s["degraded_decisions"].as_u64().is_some_and(|n| n > 20),
        "hovered first: {s}\n{stderr}"
    );
    assert_eq!(s["landed_disarmed"], true, "{s}");
    assert_eq!(s["collisions"], 0);
    assert!(stderr.contains("degraded: hovering"), "{stderr}");
    let report = check_mcap(
        s["log_path"].as_str().expect("log"),
        &["--min-duration", "10"],
    );
    assert!(report["outcome"]
        .as_str()
        .is_some_and(|o| o.starts_with("failure")));
}

#[test]
fn flight_process_killed_the_sitl_failsafe_lands_and_the_log_is_readable() {
    let dir = temp_dir("flight-killed");
    let map = dir.join("short.toml");
    std::fs::File::create(&map)
        .and_then(|mut f| {
            f.write_all(
                SHORT_MAP
                    .replace("2.0, 0.0, 1.5", "8.0, 0.0, 1.5")
                    .as_bytes(),
            )
        })
        .expect("map");
    let instance = 32u8;
    let (_sitl, flight) = sitl_and_flight(instance, &map, &dir, None);
    // A ground station on the GCS link watches the vehicle throughout.
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("rt");
    rt.block_on(async move {
        use mavlink_bridge::{BridgeConfig, Px4Mode, Vehicle};
        let gcs = Vehicle::connect(
            &format!("udpin:127.0.0.1:{}", 14550 + u16::from(instance)),
            BridgeConfig {
                system_id: 250,
                component_id: 190,
                ..BridgeConfig::default()
            },
        )
        .await
        .expect("gcs link");
        gcs.wait_for("offboard flight", Duration::from_secs(30), |s| {
            s.mode == Some(Px4Mode::Offboard) && s.pos_ned_m.is_some_and(|p| p[0] > 1.0)
        })
        .await
        .expect("flight under way");
        let pid = i32::try_from(flight.id()).expect("pid");
        // SAFETY: killing our own child process, as a crash would.
        unsafe {
            libc::kill(pid, libc::SIGKILL);
        }
        let _ = wait_with_deadline(flight, Duration::from_secs(5));
        // PX4's rule: COM_OF_LOSS_T (1 s) to hold, COM_FAIL_ACT_T (5 s) in hold, then land.
        gcs.wait_for("hold", Duration::from_secs(4), |s| {
            s.mode == Some(Px4Mode::Hold)
        })
        .await
        .expect("failsafe hold");
        gcs.wait_for("land", Duration::from_secs(8), |s| {
            s.mode == Some(Px4Mode::Land)
        })
        .await
        .expect("failsafe land");
        gcs.wait_for("landed and disarmed", Duration::from_secs(15), |s| {
            !s.armed
                && s.landed
                    == Some(mavlink::dialects::common::MavLandedState::MAV_LANDED_STATE_ON_GROUND)
        })
        .await
        .expect("landed");
    });
    let log = std::fs::read_dir(&dir)
        .expect("dir")
        .filter_map(Result::ok)
        .map(|e| e.path())
        .find(|p| p.extension().is_some_and(|x| x == "mcap"))
        .expect("a log was written");
    let report = check_mcap(
        log.to_str().expect("utf8"),
        &["--truncated-ok", "--min-duration", "2"],
    );
    assert_eq!(
        report["complete"], false,
        "the killed writer never finished"
    );
    assert!(
        report["counts"]["/scan"].as_u64().is_some_and(|n| n > 10),
        "{report}"
    );
    let own = Command::new(flight_bin())
        .arg("log-summary")
        .arg(&log)
        .output()
        .expect("log-summary");
    assert!(own.status.success());
    assert!(String::from_utf8_lossy(&own.stdout).contains("file not finished"));
}

#[test]
fn python_published_scans_are_consumed_and_malformed_ones_rejected() {
    let dir = temp_dir("python-scan");
    let map = dir.join("short.toml");
    std::fs::write(&map, SHORT_MAP).expect("map");
    let instance = 34u8;
    let sj = dir.join("summary.json");
    let (_sitl, flight) = sitl_and_flight(instance, &map, &dir, Some(&sj));
    // While the flight process starts up, a Python driver publishes on the same scan service.
    let py = Command::new(python())
        .arg(script("publish_scan.py"))
        .args(["--system-id", &(instance + 1).to_string(), "--seconds", "4"])
        .output()
        .expect("python publisher");
    let py_out = String::from_utf8_lossy(&py.stdout);
    assert!(
        py.status.success(),
        "publisher failed:\n{py_out}\n{}",
        String::from_utf8_lossy(&py.stderr)
    );
    let out = wait_with_deadline(flight, Duration::from_secs(120));
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s = summary(&sj);
    let malformed: u64 = py_out
        .lines()
        .find_map(|l| l.strip_prefix("malformed "))
        .and_then(|n| n.trim().parse().ok())
        .expect("publisher reports its malformed count");
    assert!(malformed >= 10);
    let rejected = s["rejected"][1].as_u64().expect("scan rejections");
    assert!(
        rejected >= malformed / 2,
        "rejected {rejected} of {malformed} malformed scans: {s}"
    );
    // The marker scans (every range 7.25 m) made it into the log through the flight process.
    let out = Command::new(python())
        .arg(script("find_marker_scan.py"))
        .arg(s["log_path"].as_str().expect("log"))
        .output()
        .expect("python3");
    assert!(
        out.status.success(),
        "no marker scan in the log:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// `sar sitl` and `flight run` as two processes for PX4 instance `instance`.
fn sitl_and_flight(
    instance: u8,
    map: &Path,
    log_dir: &Path,
    summary_json: Option<&Path>,
) -> (KillOnDrop, Child) {
    let sitl = Command::new(SAR)
        .args(["sitl", "--instance", &instance.to_string(), "--map"])
        .arg(map)
        .stderr(Stdio::null())
        .spawn()
        .expect("spawn sitl");
    let mut run = Command::new(flight_bin());
    run.args(["run", "--system-id", &(instance + 1).to_string(), "--map"])
        .arg(map)
        .arg("--log-dir")
        .arg(log_dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    if let Some(p) = summary_json {
        run.arg("--summary-json").arg(p);
    }
    (KillOnDrop(sitl), run.spawn().expect("spawn flight"))
}

struct KillOnDrop(Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        if let Ok(pid) = i32::try_from(self.0.id()) {
            // SAFETY: signalling our own child.
            unsafe {
                libc::kill(pid, libc::SIGTERM);
            }
        }
        let _ = self.0.wait();
    }
}

#[test]
fn shared_memory_of_a_killed_sitl_is_cleaned_up_at_start() {
    let instance = "35";
    let start = || {
        Command::new(SAR)
            .args(["sitl", "--instance", instance])
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn sitl")
    };
    let mut first = start();
    // Give it time to create its node and publishers, then kill it as a crash would.
    std::thread::sleep(Duration::from_millis(1500));
    let pid = i32::try_from(first.id()).expect("pid");
    // SAFETY: killing our own child.
    unsafe {
        libc::kill(pid, libc::SIGKILL);
    }
    let _ = first.wait();
    let cleaned = perception::transport::cleanup_dead_nodes();
    assert!(
        cleaned >= 1,
        "the killed SITL's node was found dead and removed"
    );
    // A new SITL on the same services starts and publishes.
    let second = start();
    let mut second = KillOnDrop(second);
    std::thread::sleep(Duration::from_millis(1500));
    assert!(
        second.0.try_wait().expect("wait").is_none(),
        "second SITL is running"
    );
    let node = perception::transport::SensorNode::new("cleanup-test", 36).expect("node");
    let mut sub = node
        .subscriber::<perception::samples::ImuSample>(perception::transport::Stream::Imu)
        .expect("sub");
    let deadline = Instant::now() + Duration::from_secs(2);
    let mut got = None;
    while got.is_none() && Instant::now() < deadline {
        got = sub.poll(perception::time::monotonic_now_ns());
        std::thread::sleep(Duration::from_millis(5));
    }
    assert!(got.is_some(), "IMU samples flow from the restarted SITL");
}

fn write_policy(dir: &Path, drop_tensor: Option<&str>) -> PathBuf {
    use policy::net::init::{manifest_for, random_tensors, to_safetensors, variant};
    let arch = variant("default").expect("variant");
    let tensors: Vec<_> = random_tensors(&arch, 3)
        .into_iter()
        .filter(|t| Some(t.0.as_str()) != drop_tensor)
        .collect();
    std::fs::write(
        dir.join("w.safetensors"),
        to_safetensors(&tensors).expect("ser"),
    )
    .expect("weights");
    let manifest = manifest_for(arch, "w.safetensors", "random weights (test)");
    let path = dir.join("manifest.json");
    std::fs::write(
        &path,
        serde_json::to_string_pretty(&manifest).expect("json"),
    )
    .expect("manifest");
    path
}

#[test]
fn a_bad_policy_is_refused_before_anything_flies() {
    let dir = temp_dir("bad-policy");
    let manifest = write_policy(&dir, Some("lidar.fc0.weight"));
    let start = Instant::now();
    let out = Command::new(SAR)
        .args(["mission", "--instance", "37", "--policy"])
        .arg(&manifest)
        .output()
        .expect("run");
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("missing tensor `lidar.fc0.weight`"), "{err}");
    assert!(
        !err.contains("SITL started"),
        "refused before starting the SITL: {err}"
    );
    assert!(start.elapsed() < Duration::from_secs(10));
}

/// Flies `sar mission ARGS` on `map` with the bundled config but a mission timeout of
/// `timeout_s`; its output and summary.
fn fly_with_timeout(
    dir: &Path,
    map: &Path,
    timeout_s: f32,
    args: &[&str],
) -> (Output, serde_json::Value) {
    let config = dir.join("config.toml");
    std::fs::write(
        &config,
        flight::config::DEFAULT_CONFIG_TOML
            .replace("timeout_s = 300.0", &format!("timeout_s = {timeout_s:.1}")),
    )
    .expect("config");
    let sj = dir.join("summary.json");
    let mut all = args.to_vec();
    all.extend(["--config", path_str(&config), "--map", path_str(map)]);
    // The mission's time, the way home's (at least a minute), take-off and landing.
    let limit = Duration::from_secs_f32(2.0 * timeout_s + 120.0);
    let out = run_mission(&all, dir, &sj, limit);
    (out, summary(&sj))
}

#[test]
fn at_the_mission_timeout_it_flies_home_the_way_it_came_and_lands_on_its_pad() {
    let dir = temp_dir("timeout-home");
    // One goal near the start, one far beyond it: the time runs out on the way to the second.
    let map = dir.join("far.toml");
    std::fs::write(
        &map,
        SHORT_MAP.replace(
            "[[starts]]",
            "[[goals]]\nname = \"far\"\npos_m = [30.0, 0.0, 1.5]\n[[starts]]",
        ),
    )
    .expect("map");
    let (out, s) = fly_with_timeout(&dir, &map, 12.0, &["--instance", "43", "--guidance", "apf"]);
    // Not a success (a goal was given up), but home: the reason is the timeout's, not the
    // later "not home" one, and nothing else ended the flight.
    assert_eq!(out.status.code(), Some(2), "{s}");
    assert_eq!(
        (s["goals_reached"].as_u64(), s["goal_count"].as_u64()),
        (Some(1), Some(2)),
        "{s}"
    );
    assert_eq!(
        s["abort_reason"], "mission timeout 12 s: flew home the way it came",
        "{s}"
    );
    assert_eq!(s["collisions"], 0);
    assert_eq!(s["landed_disarmed"], true, "{s}");
    // The independent reader: the timeout and the way home are in the log, and the SITL's last
    // SLAM pose is on the pad (the start, at the origin), not where the time ran out.
    let report = check_mcap(
        s["log_path"].as_str().expect("log"),
        &["--min-duration", "10"],
    );
    let events: Vec<&str> = report["events"]
        .as_array()
        .expect("events")
        .iter()
        .filter_map(|e| e.as_str())
        .collect();
    let at = |k: &str| events.iter().position(|e| *e == k);
    assert!(at("mission_timeout") < at("mission_complete"), "{events:?}");
    assert!(at("mission_timeout").is_some(), "{events:?}");
    let p = &report["last_slam_pose_m"];
    let xy = (
        p[0].as_f64().unwrap_or(f64::NAN),
        p[1].as_f64().unwrap_or(f64::NAN),
    );
    // The time ran out some 9 m out; the autopilot's landing drifts up to about 0.6 m.
    assert!(
        xy.0.hypot(xy.1) < 1.0,
        "landed at {p} (the log's frame), not on the pad"
    );
}

#[test]
fn a_learned_policy_flies_through_the_same_loop_and_safety_layer() {
    let dir = temp_dir("policy-flight");
    let manifest = write_policy(&dir, None);
    let map = dir.join("short.toml");
    std::fs::write(&map, SHORT_MAP).expect("map");
    // Random weights will not find the goal (nor home after it): give the mission 10 s, then
    // the way home its minute, then it lands.
    let (out, s) = fly_with_timeout(
        &dir,
        &map,
        10.0,
        &["--instance", "36", "--policy", path_str(&manifest)],
    );
    assert_eq!(out.status.code(), Some(2), "{s}");
    assert!(
        s["guidance"]
            .as_str()
            .is_some_and(|g| g.starts_with("policy")),
        "{s}"
    );
    assert!(s["decisions"].as_u64().is_some_and(|n| n > 100), "{s}");
    assert!(
        s["abort_reason"]
            .as_str()
            .is_some_and(|r| r.contains("timeout")),
        "{s}"
    );
    assert_eq!(s["collisions"], 0);
    assert_eq!(s["landed_disarmed"], true);
}
