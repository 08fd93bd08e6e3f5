//! Regression cases of the 3D safety filter: every map under `tests/regressions/` is a
//! collision that `sar falsify --no-filter` found (the guidance and the planar rules alone
//! crashed there, on the vehicle its header names), and the hand-built test arenas under
//! `world/maps/test/`. With the filter (the bundled configuration: the seen-headroom rule on,
//! the SITL's upward ranger), neither guidance may collide on any of them; those under
//! `tests/regressions/needs_headroom/` are a ceiling no camera had seen, and those under
//! `tests/regressions/found_with_filter/` collisions that the search found with an earlier
//! version of the filter on (docs/safety.md).

use flight::config::Config;
use std::path::{Path, PathBuf};
use train::env::EnvConfig;
use train::trainer::TrainConfig;

fn repo(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join(rel)
}

fn env_config(filter: bool) -> (EnvConfig, policy::apf::ApfParams) {
    let tc = TrainConfig::from_file(&repo("train/config/train.toml")).expect("train config");
    let mut flight = Config::bundled().expect("config");
    flight.safety.filter.enabled = filter;
    let env = EnvConfig {
        moving_obstacles: 0,
        ..tc.env_config(&flight)
    };
    (env, train::trainer::apf_params(&flight))
}

fn maps_in(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    v.sort();
    v
}

/// Every regression map flown by `guidance` with the filter on: the crashes (none expected).
fn regression_crashes(guidance: &str) -> Vec<String> {
    let maps = maps_in(&repo("tests/regressions"));
    assert!(maps.len() >= 5, "the regression maps are there: {maps:?}");
    let ceilings = maps_in(&repo("tests/regressions/needs_headroom"));
    assert!(!ceilings.is_empty(), "the ceiling maps are there");
    let with_filter = maps_in(&repo("tests/regressions/found_with_filter"));
    assert!(with_filter.len() >= 5, "{with_filter:?}");
    let (env, params) = env_config(true);
    let mut g: Box<dyn policy::Guidance> = if guidance == "trained" {
        let loaded = policy::net::bundled().expect("bundled policy");
        Box::new(policy::net::PolicyGuidance::new(loaded).expect("guidance"))
    } else {
        Box::new(policy::apf::ApfGuidance { params })
    };
    let mut crashed = Vec::new();
    for p in maps.iter().chain(&ceilings).chain(&with_filter) {
        let text = std::fs::read_to_string(p).expect("map");
        let f = train::falsify::fly_map_file(&text, env, 1, g.as_mut()).expect("flies");
        if f.collided {
            crashed.push(format!("{} ({guidance}): {:?}", p.display(), f.crash));
        }
    }
    crashed
}

// One test per guidance: they run side by side on CI's two cores (the pass over every map is
// the longest of this binary's tests).
#[test]
fn no_falsifier_regression_map_collides_with_the_filter_under_apf() {
    let crashed = regression_crashes("apf");
    assert!(crashed.is_empty(), "{crashed:#?}");
}

#[test]
fn no_falsifier_regression_map_collides_with_the_filter_under_the_trained_policy() {
    let crashed = regression_crashes("trained");
    assert!(crashed.is_empty(), "{crashed:#?}");
}

#[test]
fn each_regression_map_is_a_crash_without_the_filter() {
    // The cases were found with the filter off: there they still crash for the guidance
    // they were found with, so the test above is about the filter, not an easy map.
    let (env, params) = env_config(false);
    let mut apf = policy::apf::ApfGuidance { params };
    let loaded = policy::net::bundled().expect("bundled policy");
    let mut trained = policy::net::PolicyGuidance::new(loaded).expect("guidance");
    let mut maps = maps_in(&repo("tests/regressions"));
    maps.extend(maps_in(&repo("tests/regressions/needs_headroom")));
    maps.extend(maps_in(&repo("tests/regressions/found_with_filter")));
    for p in maps {
        let text = std::fs::read_to_string(&p).expect("map");
        let g: &mut dyn policy::Guidance = if text.contains("guidance trained") {
            &mut trained
        } else {
            &mut apf
        };
        let f = train::falsify::fly_map_file(&text, env, 1, g).expect("flies");
        assert!(f.collided, "{}: no crash without the filter", p.display());
    }
}

#[test]
fn the_hand_built_arenas_have_no_collision_with_the_filter() {
    let (env, params) = env_config(true);
    let loaded = policy::net::bundled().expect("bundled policy");
    let trained = policy::net::PolicyGuidance::new(loaded).expect("guidance");
    // One run each (the route forward, restarts after failures), the one guidance forward
    // and the other reversed: the debug build flies the simulation unoptimised. The full
    // protocol, 20 runs, is `sar validate --arena` (docs/safety.md).
    for p in maps_in(&repo("world/maps/test")) {
        let w = world::World::from_file(&p).expect("map");
        let mut apf = policy::apf::ApfGuidance { params };
        let a = train::validate::run_once(&w, env, &mut apf, 1, false).expect("apf");
        assert_eq!(a.collisions, 0, "{}: apf {a}", p.display());
        let mut tr = trained.clone();
        let t = train::validate::run_once(&w, env, &mut tr, 2, true).expect("trained");
        assert_eq!(t.collisions, 0, "{}: trained {t}", p.display());
    }
}
