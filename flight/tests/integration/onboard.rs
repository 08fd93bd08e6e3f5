//! The onboard binary as a vehicle gets it: what it links, and how it starts.

use std::process::Command;

const FLIGHT: &str = env!("CARGO_BIN_EXE_flight");

/// `cargo tree` of the flight package over the edges `edges`, one node per line.
fn flight_tree(edges: &str) -> String {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let manifest = concat!(env!("CARGO_MANIFEST_DIR"), "/Cargo.toml");
    let tree = |extra: &[&str]| {
        Command::new(&cargo)
            .args(["tree", "-p", "flight", "-e", edges, "--prefix", "none"])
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
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// The flight package's normal dependencies, one crate name each.
fn dependency_names() -> Vec<String> {
    flight_tree("normal")
        .lines()
        .filter_map(|l| l.split_whitespace().next().map(str::to_string))
        .collect()
}

#[test]
fn the_onboard_binary_builds_policy_without_the_training_passes_or_the_gat() {
    // `policy`'s batched training passes and the allocator's network are behind its
    // `training` feature, which the ground side and the trainer turn on.
    let tree = flight_tree("normal,features");
    assert!(
        tree.contains("policy feature \"default\""),
        "no policy features in:\n{tree}"
    );
    assert!(
        !tree.contains("policy feature \"training\""),
        "flight builds policy with its training passes:\n{tree}"
    );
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
        // The network relay is its own process (issue 29), and so is the ROS 2 bridge with
        // its DDS (issue 28).
                | "relay"
                | "ros2_bridge"
                | "rustdds"
        ) || n.starts_with("candle")
            || n.starts_with("zenoh")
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

/// The workspace's crates, each with `src/`.
const CRATES: [&str; 13] = [
    "world",
    "perception",
    "policy",
    "sitl",
    "mavlink_bridge",
    "flight",
    "team_link",
    "team",
    "train",
    "launcher",
    "plots",
    "fuzz",
    "relay",
];

/// A crate's top-level modules and the siblings each names through `crate::` (comments
/// aside), test modules included: a test that imports a module back is a cycle too.
fn module_imports(src: &std::path::Path) -> std::collections::BTreeMap<String, Vec<String>> {
    fn rust_files(p: &std::path::Path, out: &mut Vec<std::path::PathBuf>) {
        if p.is_dir() {
            for e in std::fs::read_dir(p).expect("read dir").flatten() {
                rust_files(&e.path(), out);
            }
        } else if p.extension().is_some_and(|e| e == "rs") {
            out.push(p.to_path_buf());
        }
    }
    let mut modules = std::collections::BTreeMap::new();
    for e in std::fs::read_dir(src).expect("src").flatten() {
        let p = e.path();
        let stem = p.file_stem().map(|s| s.to_string_lossy().to_string());
        match stem.as_deref() {
            Some("lib" | "main") | None => {}
            Some(name) if p.is_dir() || p.extension().is_some_and(|e| e == "rs") => {
                let mut files = Vec::new();
                rust_files(&p, &mut files);
                modules.insert(name.to_string(), files);
            }
            Some(_) => {}
        }
    }
    let names: Vec<String> = modules.keys().cloned().collect();
    let mut graph = std::collections::BTreeMap::new();
    for (m, files) in &modules {
        let mut deps = std::collections::BTreeSet::new();
        for f in files {
            let text = std::fs::read_to_string(f).expect("read");
            for line in text.lines().filter(|l| !l.trim_start().starts_with("//")) {
                // `crate::a::...` and `crate::{a, b::c}`.
                for (i, _) in line.match_indices("crate::") {
                    let rest = &line[i + "crate::".len()..];
                    let parts: Vec<&str> = match rest.strip_prefix('{') {
                        Some(group) => group.split('}').next().unwrap_or("").split(',').collect(),
                        None => vec![rest],
                    };
                    for part in parts {
                        let name: String = part
                            .trim()
                            .chars()
                            .take_while(|c| c.is_alphanumeric() || *c == '_')
                            .collect();
                        if names.contains(&name) && &name != m {
                            deps.insert(name);
                        }
                    }
                }
            }
        }
        graph.insert(m.clone(), deps.into_iter().collect());
    }
    graph
}

/// A cycle through `from`, if there is one (a path back to it).
fn cycle_from(
    graph: &std::collections::BTreeMap<String, Vec<String>>,
    from: &str,
) -> Option<Vec<String>> {
    let mut stack = vec![(from.to_string(), vec![from.to_string()])];
    let mut seen = std::collections::BTreeSet::new();
    while let Some((m, path)) = stack.pop() {
        for d in graph.get(&m).into_iter().flatten() {
            if d == from {
                let mut p = path.clone();
                p.push(d.clone());
                return Some(p);
            }
            if seen.insert(d.clone()) {
                let mut p = path.clone();
                p.push(d.clone());
                stack.push((d.clone(), p));
            }
        }
    }
    None
}

#[test]
fn no_module_imports_a_module_that_imports_it_back_in_any_crate() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut cycles = Vec::new();
    for c in CRATES {
        let graph = module_imports(&root.join(c).join("src"));
        assert!(!graph.is_empty(), "{c} has no modules?");
        for m in graph.keys() {
            if let Some(p) = cycle_from(&graph, m) {
                cycles.push(format!("{c}: {}", p.join(" -> ")));
            }
        }
    }
    // The check itself: flight's onboard module imports the control loop's, and a cycle
    // through a test module and a brace group is found.
    let flight = module_imports(&root.join("flight/src"));
    assert!(flight["onboard"].contains(&"control".to_string()));
    let dir = std::env::temp_dir().join(format!("module-cycle-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("c")).expect("dir");
    std::fs::write(dir.join("a.rs"), "use crate::{x::Y, b::Z};\n").expect("a");
    std::fs::write(dir.join("b.rs"), "// crate::a in a comment\n").expect("b");
    std::fs::write(
        dir.join("c/mod.rs"),
        "#[cfg(test)]\nmod t { use crate::a::W; }\n",
    )
    .expect("c");
    let g = module_imports(&dir);
    assert_eq!(cycle_from(&g, "a"), None, "{g:?}");
    std::fs::write(dir.join("b.rs"), "fn f() { crate::c::g() }\n").expect("b");
    let g = module_imports(&dir);
    assert_eq!(
        cycle_from(&g, "a").map(|p| p.join(" -> ")).as_deref(),
        Some("a -> b -> c -> a"),
        "{g:?}"
    );
    let _ = std::fs::remove_dir_all(&dir);
    assert!(cycles.is_empty(), "module cycles: {cycles:#?}");
}
