//! The default mission flown by the aarch64 onboard binary under qemu-user against the native
//! SITL: what a Jetson runs, on this machine. Needs the cross build (`deploy/cross-aarch64.sh`)
//! and `qemu-aarch64-static`; `FLIGHT_AARCH64=<binary>` turns it on. Without it the test says
//! loudly that it skipped (a cross toolchain and a build of about 11 minutes are not in CI).

use crate::common::{temp_dir, wait_with_deadline, SAR};
use std::process::{Command, Stdio};
use std::time::Duration;

#[test]
fn the_aarch64_onboard_binary_flies_the_default_mission_under_qemu() {
    let Some(binary) = std::env::var_os("FLIGHT_AARCH64") else {
        eprintln!(
            "SKIPPED (loudly): FLIGHT_AARCH64 is not set; build with deploy/cross-aarch64.sh and \
             set it to target/cross/aarch64-unknown-linux-gnu/onboard/flight"
        );
        return;
    };
    let dir = temp_dir("aarch64");
    let sj = dir.join("summary.json");
    // Instance 124: none 10, 30 or 40 from another test's here (120's flight link port,
    // 14540 + 120, was the follow test's SITL port, 14580 + 80).
    let mut sitl = Command::new(SAR)
        .args(["sitl", "--instance", "124"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("sitl");
    // `-L /`: the arm64 loader and libc of one glibc build (deploy/cross-aarch64.sh says why).
    let child = Command::new("qemu-aarch64-static")
        .args(["-L", "/"])
        .arg(&binary)
        .args(["run", "--system-id", "125", "--log-dir"])
        .arg(&dir)
        .arg("--summary-json")
        .arg(&sj)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("qemu-aarch64-static");
    let out = wait_with_deadline(child, Duration::from_secs(400));
    let _ = sitl.kill();
    let _ = sitl.wait();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&sj).expect("summary")).expect("json");
    assert_eq!(s["goals_reached"], s["goal_count"], "{s}");
    assert_eq!(s["collisions"], 0, "{s}");
    assert_eq!(s["landed_disarmed"], true, "{s}");
    println!("{text}");
}
