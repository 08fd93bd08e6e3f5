//! `train::gat` end to end on a tiny budget: the curve, its plot and the networks it writes,
//! and that `team`'s allocator loads and flies what it wrote.

use std::path::PathBuf;
use train::gat::{train, GatTrainConfig};

fn out_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("sar-gat-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn a_short_run_writes_its_curve_and_networks_that_the_allocator_flies() {
    let out = out_dir("short");
    let cfg = GatTrainConfig {
        rounds: 2,
        layouts: 4,
        selection: 2,
        tasks: (4, 8),
        pg_rounds: 1,
        pg_samples: 2,
        ..Default::default()
    };
    let r = train(&cfg, &out, false).expect("training");
    assert!(r.states > 0 && r.best_round < 3, "{r:?}");
    let curve = std::fs::read_to_string(out.join("curve.csv")).expect("curve");
    assert_eq!(
        curve.lines().count(),
        1 + 3,
        "header, two imitation rounds, one policy-gradient round"
    );
    assert!(out.join("curve.png").exists() && out.join("curve.svg").exists());
    for which in ["best", "last"] {
        let mut gat = team::gat::Gat::load(&out.join(which).join("manifest.json"))
            .unwrap_or_else(|e| panic!("{which}: {e}"));
        let w = team::layout::generate(9, 6, 2).expect("layout");
        let g = team_link::graph::WaypointGraph::from_world(&w, &Default::default(), 1.5)
            .expect("graph");
        let m = team::alloc::run(&g, &g.starts(), &g.tasks(), &mut gat);
        let mut done = m.routes.concat();
        done.sort_unstable();
        assert_eq!(done, g.tasks(), "{which}: every task once");
    }
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn a_config_out_of_range_is_refused() {
    let out = out_dir("bad");
    for cfg in [
        GatTrainConfig {
            rounds: 0,
            ..Default::default()
        },
        GatTrainConfig {
            tasks: (10, 4),
            ..Default::default()
        },
        GatTrainConfig {
            vehicles: (2, 9),
            ..Default::default()
        },
    ] {
        assert!(matches!(
            train(&cfg, &out, false),
            Err(train::gat::GatTrainError::Config(_))
        ));
    }
}
