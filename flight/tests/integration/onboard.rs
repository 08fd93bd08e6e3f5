//! The onboard binary as a vehicle gets it: what it links, and how it starts.

use std::process::Command;

const FLIGHT: &str = env!("CARGO_BIN_EXE_flight");

/// `cargo tree` of the flight package's normal dependencies, one crate name per line.
fn dependency_names() -> Vec<String> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let manifest = concat!(env!("CARGO_MANIFEST_DIR"), "/Cargo.toml");
    let tree = |extra: &[&str]| {
        Command::new(&cargo)
            .args(["tree", "-p", "flight", "-e", "normal", "--prefix", "none"])
            .args(["--manifest-path", manifest])
            .args(extra)
            .output()
            .expect("cargo tree")
    };
    // Offline first: the lock file and the crates are there once the tests are built.
    let mut out = tree(&["--offline"]);
    if !out.status.success() {
        out = tree(&[]);
    }
    assert!(
        out.status.success(),
        "cargo tree failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| l.split_whitespace().next().map(str::to_string))
        .collect()
}

#[test]
fn the_onboard_binary_links_no_simulator_trainer_plotting_or_team_ground_crate() {
    let names = dependency_names();
    // What it must link: otherwise the tree below proves nothing.
    for needed in [
        "flight",
        "iceoryx2",
        "mavlink",
        "mcap",
        "policy",
        "team_link",
        "world",
    ] {
        assert!(
            names.iter().any(|n| n == needed),
            "{needed} missing: {names:?}"
        );
    }
    let banned = |n: &str| {
        matches!(
            n,
            "sitl" | "train" | "launcher" | "png" | "indicatif" | "tokenizers" | "plots"
        // The team layer's ground side: allocators, the exact solver, the GAT, the server.
                | "team"
        ) || n.starts_with("candle")
            || n.starts_with("plotters")
    };
    let found: Vec<&String> = names.iter().filter(|n| banned(n)).collect();
    assert!(found.is_empty(), "the onboard binary links {found:?}");
}

#[test]
fn the_onboard_binary_names_its_commands_and_refuses_unknown_ones() {
    let help = Command::new(FLIGHT).arg("--help").output().expect("help");
    let text = String::from_utf8_lossy(&help.stdout);
    assert!(help.status.success());
    for cmd in ["run", "doctor", "log-summary"] {
        assert!(text.contains(cmd), "{cmd} not in:\n{text}");
    }
    // The desk-side commands live in `sar`, not on the vehicle.
    for cmd in ["sitl", "train", "mission"] {
        let out = Command::new(FLIGHT).arg(cmd).output().expect("run");
        assert!(!out.status.success(), "flight {cmd} was accepted");
    }
}
