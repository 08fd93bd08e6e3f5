//! The shell scripts the README and docs name: each prints its header on `--help`, refuses an
//! unknown option, and parses every option its header documents (issue 31: a header that
//! offered `--profile release` to a script that ignored its arguments). Only the parsing is
//! run: the builds and flights behind them need a cross toolchain or minutes.

use std::path::PathBuf;
use std::process::{Command, Output};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn run(script: &str, args: &[&str]) -> Output {
    Command::new("bash")
        .arg(root().join(script))
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("{script}: {e}"))
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn scripts_parse_the_options_their_headers_document() {
    for (script, option) in [
        ("deploy/cross-aarch64.sh", "--profile"),
        ("scripts/qemu_mission.sh", "--profile"),
        ("scripts/figures.sh", "--slow"),
    ] {
        let help = run(script, &["--help"]);
        let text = String::from_utf8_lossy(&help.stdout);
        assert!(help.status.success(), "{script} --help: {}", stderr(&help));
        assert!(text.contains(option), "{script}'s header: {text}");
        let bad = run(script, &["--no-such-option"]);
        assert!(!bad.status.success(), "{script} took an unknown option");
        assert!(stderr(&bad).contains("unknown option"), "{}", stderr(&bad));
    }
    // Every documented option is parsed (a profile that was never built is then named).
    let cross = run("deploy/cross-aarch64.sh", &["--profile", "fast"]);
    assert!(
        stderr(&cross).contains("--profile takes onboard or release"),
        "{}",
        stderr(&cross)
    );
    let qemu = run(
        "scripts/qemu_mission.sh",
        &[
            "--speed",
            "0.5",
            "--native",
            "--instance",
            "9",
            "--profile",
            "never-built",
        ],
    );
    assert!(
        stderr(&qemu).contains("deploy/cross-aarch64.sh --profile never-built"),
        "{}",
        stderr(&qemu)
    );
    // figures.sh: its options parse up to the check of the last one's value (before any
    // build starts).
    let figures = run(
        "scripts/figures.sh",
        &["--slow", "--out", "/dev/null", "--runs", "none"],
    );
    assert!(
        stderr(&figures).contains("--runs takes a positive number"),
        "{}",
        stderr(&figures)
    );
}
