//! Helpers shared by the launcher's e2e tests.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output};
use std::time::{Duration, Instant};

/// A fresh temporary directory for test `tag` of this process.
pub fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("flight-e2e-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("temp dir");
    d
}

/// Waits for a child with a deadline; kills it and panics with its output if the deadline
/// passes.
pub fn wait_with_deadline(mut child: Child, limit: Duration) -> Output {
    let start = Instant::now();
    loop {
        if child.try_wait().expect("wait").is_some() {
            return child.wait_with_output().expect("output");
        }
        if start.elapsed() > limit {
            let _ = child.kill();
            let out = child.wait_with_output().expect("output");
            panic!(
                "process ran past {limit:?}:\n{}\n{}",
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            );
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// A map with one goal straight ahead, for short flights.
pub const SHORT_MAP: &str = r#"
name = "short"
floor_height_m = 0.0
[[goals]]
name = "ahead"
pos_m = [2.0, 0.0, 1.5]
[[starts]]
name = "s"
pos_m = [0.0, 0.0]
"#;

/// The launcher (`sar mission`, `sar sitl`, `sar altitude-report`).
pub const SAR: &str = env!("CARGO_BIN_EXE_sar");

/// The onboard binary (`flight run`, `flight log-summary`), built beside the launcher by
/// `cargo test --workspace` (the flight package's own tests need it). Another package's binary
/// has no `CARGO_BIN_EXE_*`, so it is found in the same target directory as this test.
pub fn flight_bin() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable");
    // target/<profile>/deps/<test> -> target/<profile>/flight
    let dir = exe
        .parent()
        .and_then(|d| d.parent())
        .expect("target directory");
    let bin = dir.join("flight");
    assert!(
        bin.is_file(),
        "{} is missing: build it with `cargo build -p flight` (cargo test --workspace does)",
        bin.display()
    );
    bin
}

/// The Python the tests run (`PYTHON`, else python3).
pub fn python() -> String {
    std::env::var("PYTHON").unwrap_or_else(|_| "python3".into())
}

/// A script of `tests/py`.
pub fn script(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../tests/py")
        .join(name)
}

/// Reads `log` with the independent reader (`tests/py/check_mcap.py`, Python `mcap` with
/// `mcap-protobuf-support`) and returns its report; panics with its output when it fails.
pub fn check_mcap(log: &str, extra: &[&str]) -> serde_json::Value {
    let out = Command::new(python())
        .arg(script("check_mcap.py"))
        .arg(log)
        .args(extra)
        .output()
        .expect("python3 runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "check_mcap failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    json_line(&stdout, "check_mcap")
}

/// The first line of `text` that is a JSON object (a Python peer's report), parsed; panics
/// naming `what` when there is none.
pub fn json_line(text: &str, what: &str) -> serde_json::Value {
    let line = text
        .lines()
        .find(|l| l.starts_with('{'))
        .unwrap_or_else(|| panic!("no report line from {what}:\n{text}"));
    serde_json::from_str(line).unwrap_or_else(|e| panic!("{what}'s report: {e}: {line}"))
}

/// A flight's summary JSON (`--summary-json`).
pub fn summary(path: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(path).expect("summary json written");
    serde_json::from_str(&text).expect("summary json")
}
