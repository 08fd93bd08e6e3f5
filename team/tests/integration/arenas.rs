//! Every leg of every generated arena is connected: the waypoint graph, at the vehicle's
//! collision radius, finds a path between every pair of goals and starts. Barriers and crates
//! are flown over at the flight height, so the planar graph leaves them out.

use team_link::graph::{GraphConfig, WaypointGraph};
use world::arena::{generate, ArenaConfig, FLIGHT_HEIGHT_M, LOW_OBSTACLE_MAX_M};

#[test]
fn every_leg_of_a_generated_arena_is_connected() {
    for seed in 0..40 {
        let mut w = generate(seed, &ArenaConfig::default());
        let before = w.boxes.len();
        w.boxes.retain(|b| b.max_m[2] > LOW_OBSTACLE_MAX_M);
        assert!(w.boxes.len() < before, "seed {seed}: no low obstacle");
        let g = WaypointGraph::from_world(
            &w,
            &GraphConfig {
                clearance_m: 0.4,
                grid_m: 0.2,
                fly_over_m: 0.3,
            },
            FLIGHT_HEIGHT_M,
        )
        .unwrap_or_else(|e| panic!("seed {seed}: {e}\n{}", w.to_toml()));
        // The graph is built only when every pair connects; its legs are finite.
        let n = g.nodes().len();
        assert_eq!(n, w.goals.len() + w.starts.len());
        for a in 0..n {
            for b in 0..n {
                assert!(g.cost(a, b).is_finite(), "seed {seed}: {a} -> {b}");
            }
        }
    }
}
