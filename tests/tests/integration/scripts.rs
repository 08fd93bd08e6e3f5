//! The scripts the README and docs name: each prints its header on `--help` (a Python script
//! its docstring), a shell script refuses an unknown option, and parses every option its header documents (issue 31: a header that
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

/// Asserts that the script refused (a non-zero exit) and said `says` on stderr.
fn assert_refused(o: &Output, says: &str) {
    assert!(!o.status.success(), "exited 0: {}", stderr(o));
    assert!(stderr(o).contains(says), "{}", stderr(o));
}

#[test]
fn scripts_parse_the_options_their_headers_document() {
    for (script, option) in [
        ("deploy/cross-aarch64.sh", "--profile"),
        ("scripts/qemu_mission.sh", "--profile"),
        ("scripts/figures.sh", "--slow"),
        ("scripts/ros2_latency.sh", "--out"),
    ] {
        let help = run(script, &["--help"]);
        let text = String::from_utf8_lossy(&help.stdout);
        assert!(help.status.success(), "{script} --help: {}", stderr(&help));
        assert!(text.contains(option), "{script}'s header: {text}");
        assert_refused(&run(script, &["--no-such-option"]), "unknown option");
    }
    // Every documented option is parsed (a profile that was never built is then named).
    let cross = run("deploy/cross-aarch64.sh", &["--profile", "fast"]);
    assert_refused(&cross, "--profile takes onboard or release");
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
    assert_refused(&qemu, "deploy/cross-aarch64.sh --profile never-built");
    // figures.sh: its options parse up to the check of the last one's value (before any
    // build starts).
    let figures = run(
        "scripts/figures.sh",
        &["--slow", "--out", "/dev/null", "--runs", "none"],
    );
    assert_refused(&figures, "--runs takes a positive number");
    assert_refused(
        &run("scripts/ros2_latency.sh", &["--out"]),
        "--out needs a directory",
    );
}

/// `deploy/install.sh` into a prefix: a directory for `--binary` (the README once wrote
/// `--binary flight`, the crate's directory) is refused; a file is installed with the unit,
/// the README that the unit names, and the config.
#[test]
fn install_takes_a_binary_file_into_a_prefix_and_refuses_a_directory() {
    let prefix = std::env::temp_dir().join(format!("install-test-{}", std::process::id()));
    let p = prefix.to_string_lossy().into_owned();
    let dir = run("deploy/install.sh", &["--prefix", &p, "--binary", "flight"]);
    assert_refused(&dir, "not an executable file");
    let none = run("deploy/install.sh", &["--binary"]);
    assert_refused(&none, "--binary needs");
    let ok = run(
        "deploy/install.sh",
        &["--prefix", &p, "--binary", "/bin/true"],
    );
    assert!(ok.status.success(), "{}", stderr(&ok));
    for f in [
        "usr/local/bin/flight",
        "etc/systemd/system/flight.service",
        "usr/local/share/doc/flight/README.md",
        "etc/flight/flight.toml",
    ] {
        assert!(prefix.join(f).is_file(), "{f} not installed");
    }
    let unit = std::fs::read_to_string(prefix.join("etc/systemd/system/flight.service"))
        .unwrap_or_default();
    assert!(unit.contains("file:///usr/local/share/doc/flight/README.md"));
    assert!(
        !prefix.join("usr/local/bin/relay").exists(),
        "the relay only when asked"
    );
    // The bench's relay: its binary, unit and settings, only with --relay.
    let relay = run(
        "deploy/install.sh",
        &[
            "--prefix",
            &p,
            "--binary",
            "/bin/true",
            "--relay",
            "/bin/true",
        ],
    );
    assert!(relay.status.success(), "{}", stderr(&relay));
    for f in [
        "usr/local/bin/relay",
        "etc/systemd/system/relay.service",
        "etc/flight/relay.env",
    ] {
        assert!(prefix.join(f).is_file(), "{f} not installed");
    }
    let bad = run(
        "deploy/install.sh",
        &["--prefix", &p, "--binary", "/bin/true", "--relay", "relay"],
    );
    assert_refused(&bad, "not an executable file");
    // The ROS 2 bridge: its binary, unit and the example config, only with --ros2-bridge.
    assert!(!prefix.join("usr/local/bin/ros2-bridge").exists());
    let bridge = run(
        "deploy/install.sh",
        &[
            "--prefix",
            &p,
            "--binary",
            "/bin/true",
            "--ros2-bridge",
            "/bin/true",
        ],
    );
    assert!(bridge.status.success(), "{}", stderr(&bridge));
    for f in [
        "usr/local/bin/ros2-bridge",
        "etc/systemd/system/ros2-bridge.service",
        "etc/flight/ros2_bridge.toml",
    ] {
        assert!(prefix.join(f).is_file(), "{f} not installed");
    }
    let _ = std::fs::remove_dir_all(&prefix);
}

#[test]
fn every_script_prints_its_header_on_help_and_starts_nothing() {
    for dir in ["scripts", "deploy"] {
        let mut names: Vec<String> = std::fs::read_dir(root().join(dir))
            .unwrap_or_else(|e| panic!("{dir}: {e}"))
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".sh") || n.ends_with(".py"))
            .collect();
        names.sort();
        assert!(!names.is_empty(), "{dir} has scripts");
        for n in names {
            let script = format!("{dir}/{n}");
            // A Python script runs as the README shows it (its shebang, its executable bit).
            let help = if n.ends_with(".py") {
                Command::new(root().join(&script))
                    .arg("--help")
                    .output()
                    .unwrap_or_else(|e| panic!("{script}: {e}"))
            } else {
                run(&script, &["--help"])
            };
            let text = String::from_utf8_lossy(&help.stdout);
            assert!(help.status.success(), "{script} --help: {}", stderr(&help));
            if n.ends_with(".py") {
                // A Python script's header is its docstring: its first line is in the help.
                let source = std::fs::read_to_string(root().join(&script))
                    .unwrap_or_else(|e| panic!("{script}: {e}"));
                let first = source
                    .split("\"\"\"")
                    .nth(1)
                    .and_then(|d| d.lines().next())
                    .unwrap_or_else(|| panic!("{script} has no docstring"));
                assert!(
                    !first.trim().is_empty() && text.contains(first.trim()),
                    "{script} --help prints its docstring: {text}"
                );
            } else {
                assert!(
                    !text.trim().is_empty() && text.lines().all(|l| l.starts_with('#')),
                    "{script} --help prints its header only: {text}"
                );
            }
        }
    }
}

/// The README's shell commands: one per logical line (continuations folded, trailing
/// comments and comment lines dropped, runs of spaces made one).
fn readme_commands(readme: &str) -> Vec<String> {
    let mut out = Vec::new();
    let (mut in_sh, mut in_block, mut cur) = (false, false, String::new());
    for line in readme.lines() {
        if let Some(lang) = line.strip_prefix("```") {
            in_sh = !in_block && lang.trim() == "sh";
            in_block = !in_block;
            continue;
        }
        let t = line.trim();
        if !in_sh || t.is_empty() || t.starts_with('#') {
            continue;
        }
        let t = t.find(" #").map_or(t, |i| t[..i].trim_end());
        let joined = if cur.is_empty() {
            t.to_string()
        } else {
            format!("{cur} {t}")
        };
        match joined.strip_suffix('\\') {
            Some(head) => cur = head.trim_end().to_string(),
            None => {
                cur.clear();
                out.push(joined.split_whitespace().collect::<Vec<_>>().join(" "));
            }
        }
    }
    out
}

/// Every Rust source under the crates' `tests/` and `src/` directories, concatenated.
fn test_sources() -> String {
    fn walk(dir: &std::path::Path, out: &mut String) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for e in entries.filter_map(|e| e.ok()) {
            let p = e.path();
            let name = e.file_name().to_string_lossy().into_owned();
            if p.is_dir() && name != "target" && !name.starts_with('.') {
                walk(&p, out);
            } else if name.ends_with(".rs") {
                out.push_str(&std::fs::read_to_string(&p).unwrap_or_default());
            }
        }
    }
    let mut all = String::new();
    walk(&root(), &mut all);
    all
}

#[test]
fn every_readme_command_is_run_by_a_test_or_says_why_not() {
    let readme = std::fs::read_to_string(root().join("README.md")).expect("README.md");
    let listed =
        std::fs::read_to_string(root().join("docs/readme_commands.txt")).expect("the list");
    let commands = readme_commands(&readme);
    assert!(commands.len() >= 10, "{commands:?}");
    let entries: Vec<(&str, &str)> = listed
        .lines()
        .filter(|l| !l.trim().is_empty() && !l.starts_with('#'))
        .map(|l| {
            l.split_once("\t=> ")
                .unwrap_or_else(|| panic!("bad line: {l}"))
        })
        .collect();
    let sources = test_sources();
    for c in &commands {
        assert!(
            entries.iter().any(|(e, _)| e == c),
            "README command missing from docs/readme_commands.txt: {c}"
        );
    }
    for (c, how) in &entries {
        assert!(
            commands.iter().any(|r| r == c),
            "docs/readme_commands.txt lists a command the README no longer has: {c}"
        );
        match how.split_once(' ') {
            Some(("test", name)) => assert!(
                sources.contains(&format!("fn {name}(")) || sources.contains(&format!("{name},")),
                "{c}: no test called {name}"
            ),
            Some(("manual", why)) => assert!(why.len() > 5, "{c}: say why no test runs it"),
            _ => panic!("{c}: `test NAME` or `manual WHY`, not {how}"),
        }
    }
}
