//! `sar validate` with its default training configuration, on a one-goal arena: the paths the
//! launcher defaults to exist, and the protocol runs and reports.

use crate::common::{temp_dir, wait_with_deadline, SAR};
use std::process::{Command, Stdio};
use std::time::Duration;

/// Runs `sar validate ARGS` from the workspace root (as the README's commands are) to its end.
fn sar_validate(args: &[&std::ffi::OsStr], limit: Duration) -> std::process::Output {
    let child = Command::new(SAR)
        .current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
        .arg("validate")
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("sar validate");
    wait_with_deadline(child, limit)
}

#[test]
fn validate_runs_with_the_default_training_config() {
    let dir = temp_dir("validate");
    let arena = dir.join("one_goal.toml");
    std::fs::write(
        &arena,
        "name = \"one\"\nfloor_height_m = 0.0\n[[goals]]\nname = \"ahead\"\npos_m = [2.0, 0.0, 1.5]\n[[starts]]\nname = \"s\"\npos_m = [0.0, 0.0]\n",
    )
    .expect("arena");
    let json = dir.join("score.json");
    let out = sar_validate(
        &[
            "--guidance".as_ref(),
            "apf".as_ref(),
            "--runs".as_ref(),
            "1".as_ref(),
            "--arena".as_ref(),
            arena.as_os_str(),
            "--json".as_ref(),
            json.as_os_str(),
        ],
        Duration::from_secs(120),
    );
    assert!(
        out.status.success(),
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).expect("json")).expect("score");
    assert_eq!(v["attempts"], 1, "{v}");
    assert_eq!(v["goals"], 1, "{v}");
}

#[test]
fn validate_scores_generated_arenas_one_by_one_and_saves_them() {
    let dir = temp_dir("validate-generated");
    let json = dir.join("score.json");
    let maps = dir.join("arenas");
    let out = sar_validate(
        &[
            "--guidance".as_ref(),
            "apf".as_ref(),
            "--runs".as_ref(),
            "1".as_ref(),
            "--generated".as_ref(),
            "2".as_ref(),
            "--seed".as_ref(),
            "5".as_ref(),
            "--save-arenas".as_ref(),
            maps.as_os_str(),
            "--json".as_ref(),
            json.as_os_str(),
        ],
        Duration::from_secs(300),
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).expect("json")).expect("score");
    let arenas = v["arenas"].as_array().expect("per-arena results");
    assert_eq!(arenas.len(), 2, "{v}");
    assert_eq!(arenas[0]["arena"], "generated_5");
    assert_eq!(arenas[1]["arena"], "generated_6");
    // Six goals an arena, one run each; the totals add up.
    assert_eq!(v["attempts"], 12, "{v}");
    let goals: u64 = arenas
        .iter()
        .map(|a| a["goals"].as_u64().expect("goals"))
        .sum();
    assert_eq!(v["goals"].as_u64(), Some(goals));
    // The saved maps load as maps, with the generated goals.
    for name in ["generated_5", "generated_6"] {
        let w = world::World::from_file(&maps.join(format!("{name}.toml"))).expect(name);
        assert_eq!(w.goals.len(), 6);
    }
    assert!(text.contains("on 2 arenas"), "{text}");
}
