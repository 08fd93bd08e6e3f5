//! `flight doctor` against the stand-in: a ready vehicle passes, a missing one fails in plain
//! words.

use crate::common::{flight_bin, wait_with_deadline, SAR};
use std::process::{Command, Stdio};
use std::time::Duration;

// Not 110: instance i's GCS link sends to 14550 + i, which is where instance i - 30's
// offboard link listens (14580 + i - 30), and the follow test's autopilot is instance 80: run
// together, its offboard link took the doctor's SITL for its peer and the follow mission never
// connected. (Likewise i + 10: 14550 + i is instance i + 10's flight process.)
const INSTANCE: &str = "115";
const SYSTEM_ID: &str = "116";

fn doctor(seconds: &str, log_dir: &std::path::Path) -> (bool, String) {
    let child = Command::new(flight_bin())
        .args(["doctor", "--system-id", SYSTEM_ID, "--seconds", seconds])
        .arg("--log-dir")
        .arg(log_dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("flight doctor");
    let out = wait_with_deadline(child, Duration::from_secs(60));
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.success(), text)
}

#[test]
fn doctor_passes_a_ready_vehicle_and_names_what_is_missing() {
    let dir = crate::common::temp_dir("doctor");
    let mut sitl = Command::new(SAR)
        .args(["sitl", "--instance", INSTANCE])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("sitl");
    // The stand-in's pre-arm checks pass 4 s after start, as PX4's do after boot.
    std::thread::sleep(Duration::from_secs(5));
    let (ok, text) = doctor("1.5", &dir);
    let _ = sitl.kill();
    let _ = sitl.wait();
    assert!(ok, "{text}");
    assert!(
        text.contains(&format!("HEARTBEAT from system {SYSTEM_ID}")),
        "{text}"
    );
    assert!(text.contains("COM_OF_LOSS_T"), "{text}");
    for stream in ["imu", "scan", "depth_forward", "depth_down", "slam_pose"] {
        let line = text
            .lines()
            .find(|l| l.split_whitespace().nth(1) == Some(stream))
            .unwrap_or_else(|| panic!("no line for {stream}:\n{text}"));
        assert!(line.trim_start().starts_with("ok"), "{line}");
        assert!(line.contains("signals its event"), "{line}");
    }
    assert!(text.contains("MB free"), "{text}");

    // Nothing running: the link and every stream fail, each saying what to look at.
    let (ok, text) = doctor("0.3", &dir);
    assert!(!ok, "{text}");
    assert!(text.contains("no HEARTBEAT"), "{text}");
    assert!(
        text.contains(&format!("no samples on sar/v{SYSTEM_ID}/imu")),
        "{text}"
    );
    assert!(text.contains("NOT READY"), "{text}");
}
