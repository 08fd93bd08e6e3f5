//! The relay binary as a user runs it: what it refuses before it opens anything. (Also what
//! makes `cargo test --workspace` build the binary that the two-host bench tests run.)

use std::process::Command;

const RELAY: &str = env!("CARGO_BIN_EXE_relay");

fn refused(args: &[&str], why: &str) {
    let out = Command::new(RELAY).args(args).output().expect("relay runs");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{args:?} was accepted");
    assert!(err.contains(why), "{args:?}: {err}");
}

#[test]
fn bad_command_lines_are_refused_with_the_reason() {
    refused(&["out"], "give --listen or --connect");
    refused(
        &["in", "--connect", "tcp/DESK_ADDRESS:7447"],
        "expected tcp/ADDRESS:PORT",
    );
    refused(
        &["in", "--connect", "udp/127.0.0.1:7447"],
        "expected tcp/ADDRESS:PORT",
    );
    refused(
        &[
            "out",
            "--listen",
            "tcp/127.0.0.1:7447",
            "--key",
            "/nonexistent/key",
        ],
        "key file /nonexistent/key",
    );
    refused(
        &["out", "--system-id", "0", "--listen", "tcp/127.0.0.1:1"],
        "system-id",
    );
    refused(
        &[
            "in",
            "--streams",
            "imu,lidar",
            "--connect",
            "tcp/127.0.0.1:1",
        ],
        "stream \"lidar\"",
    );
    refused(
        &["in", "--back", "imu", "--connect", "tcp/127.0.0.1:1"],
        "cannot go both ways",
    );
    refused(
        &["out", "--system-id", "1,255", "--listen", "tcp/127.0.0.1:1"],
        "system-id",
    );
    refused(&["sideways"], "unrecognized subcommand");
}

#[test]
fn help_names_both_directions() {
    let out = Command::new(RELAY)
        .arg("--help")
        .output()
        .expect("relay runs");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success());
    for d in ["out", "in"] {
        assert!(text.contains(d), "{text}");
    }
}
