//! Independent MAVLink peers fly the stand-in: pymavlink as a ground station would, and MAVSDK
//! (its native 4.x binding) as a companion app would.
//!
//! Needs Python 3 with pymavlink and mavsdk (`.ci/run` installs both); set `PYTHON` to pick
//! the interpreter. Without them the tests fail with the script's import error: never skipped.

mod util;

use std::time::Duration;
use util::{start_sitl, OPEN_FLOOR};

/// Runs a script from `tests/py` and returns its stdout; panics with its output on failure.
async fn run_script(name: &str, args: &[&str]) -> String {
    let script = format!("{}/py/{name}", env!("CARGO_MANIFEST_DIR"));
    let python = std::env::var("PYTHON").unwrap_or_else(|_| "python3".into());
    let args: Vec<String> = args.iter().map(|a| a.to_string()).collect();
    let out = tokio::task::spawn_blocking(move || {
        std::process::Command::new(python)
            .arg(script)
            .args(args)
            .output()
    })
    .await
    .expect("join")
    .expect("python3 runs");
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success() && stdout.lines().any(|l| l == "OK"),
        "{name} failed ({}):\n{stdout}\n{stderr}",
        out.status
    );
    stdout
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pymavlink_drives_arm_takeoff_offboard_square_land() {
    let instance = 16;
    let sitl = start_sitl(instance, OPEN_FLOOR).await;
    let stdout = run_script("gcs_sequence.py", &["--instance", &instance.to_string()]).await;
    assert_eq!(stdout.matches("reached, error").count(), 4, "{stdout}");
    tokio::time::sleep(Duration::from_millis(100)).await;
    let t = sitl.truth();
    assert!(t.crashes.is_empty(), "{:?}", t.crashes);
    assert!(!t.armed);
    assert_eq!(t.landed, sitl::commander::LandedState::OnGround);
    assert_eq!(t.gcs_link.decode.bad_crc, 0);
    assert!(t.gcs_link.setpoints > 50, "{:?}", t.gcs_link);
    sitl.stop().await.expect("stop");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mavsdk_sees_a_healthy_px4_quadrotor_and_flies_it() {
    let instance = 21;
    let sitl = start_sitl(instance, OPEN_FLOOR).await;
    let stdout = run_script("mavsdk_sequence.py", &[&instance.to_string()]).await;
    assert!(stdout.contains("Autopilot.PX4"), "{stdout}");
    assert!(stdout.contains("is_armable=True"), "{stdout}");
    let t = sitl.truth();
    assert!(t.crashes.is_empty(), "{:?}", t.crashes);
    assert!(!t.armed);
    assert!(t.onboard_link.setpoints > 50, "{:?}", t.onboard_link);
    sitl.stop().await.expect("stop");
}
