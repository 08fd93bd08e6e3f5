//! An independent MAVLink peer (pymavlink) flies the stand-in as a ground station would.
//!
//! Needs Python 3 with pymavlink (`.ci/run` installs it); set `PYTHON` to pick the interpreter.
//! Without pymavlink the test fails with the script's import error: it is never skipped.

mod util;

use std::time::Duration;
use util::{start_sitl, OPEN_FLOOR};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pymavlink_drives_arm_takeoff_offboard_square_land() {
    let instance = 16;
    let sitl = start_sitl(instance, OPEN_FLOOR).await;
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/py/gcs_sequence.py");
    let python = std::env::var("PYTHON").unwrap_or_else(|_| "python3".into());
    let out = tokio::task::spawn_blocking(move || {
        std::process::Command::new(python)
            .arg(script)
            .arg("--instance")
            .arg(instance.to_string())
            .output()
    })
    .await
    .expect("join")
    .expect("python3 runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success() && stdout.contains("OK"),
        "pymavlink sequence failed ({}):\n{stdout}\n{stderr}",
        out.status
    );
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
