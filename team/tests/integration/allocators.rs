//! Allocators on small graphs against the exact solver, and the exact solver against brute
//! force.

use std::path::Path;
use team::alloc::{self, Allocator, Auction, Greedy, Matching, Planned, RunMetrics};
use team_link::graph::{GraphConfig, WaypointGraph};
use world::World;

fn layout(name: &str) -> WaypointGraph {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("layouts")
        .join(format!("{name}.toml"));
    let w = World::from_file(&p).expect("layout");
    WaypointGraph::from_world(&w, &GraphConfig::default(), 1.5).expect("graph")
}

fn allocators(g: &WaypointGraph) -> [Box<dyn Allocator>; 5] {
    [
        Box::new(Greedy),
        Box::new(Auction),
        Box::new(Matching),
        Box::new(Planned::insertion(g, &g.starts(), &g.tasks())),
        Box::new(team::gat::Gat::bundled().expect("bundled learned allocator")),
    ]
}

fn check_run(g: &WaypointGraph, starts: &[usize], tasks: &[usize], m: &RunMetrics) {
    let mut done: Vec<usize> = m.routes.iter().flatten().copied().collect();
    done.sort_unstable();
    let mut want = tasks.to_vec();
    want.sort_unstable();
    assert_eq!(done, want, "every task exactly once");
    let again = RunMetrics::of_routes(g, starts, m.routes.clone());
    assert!((again.total_distance_m - m.total_distance_m).abs() < 1e-9);
    assert!((again.makespan_m - m.makespan_m).abs() < 1e-9);
}

/// Every split of the tasks between two vehicles and every order: the true optimum.
fn brute_force_two(g: &WaypointGraph, starts: &[usize], tasks: &[usize]) -> (f64, f64) {
    let n = tasks.len();
    let mut best = (f64::INFINITY, f64::INFINITY);
    let mut perm: Vec<usize> = tasks.to_vec();
    permutations(&mut perm, 0, &mut |p| {
        for cut in 0..=n {
            let m = RunMetrics::of_routes(g, starts, vec![p[..cut].to_vec(), p[cut..].to_vec()]);
            let key = (m.makespan_m, m.total_distance_m);
            if key.0 < best.0 - 1e-9 || ((key.0 - best.0).abs() <= 1e-9 && key.1 < best.1) {
                best = key;
            }
        }
    });
    best
}

fn permutations(p: &mut Vec<usize>, k: usize, f: &mut dyn FnMut(&[usize])) {
    if k == p.len() {
        f(p);
        return;
    }
    for i in k..p.len() {
        p.swap(k, i);
        permutations(p, k + 1, f);
        p.swap(k, i);
    }
}

#[test]
fn no_allocator_beats_the_exact_makespan_and_each_finishes_every_task() {
    for name in ["competition", "demonstration"] {
        let g = layout(name);
        let (starts, tasks) = (g.starts(), g.tasks());
        let exact = alloc::exact(&g, &starts, &tasks).expect("small enough");
        check_run(&g, &starts, &tasks, &exact);
        for mut a in allocators(&g) {
            let m = alloc::run(&g, &starts, &tasks, a.as_mut());
            check_run(&g, &starts, &tasks, &m);
            assert!(
                m.makespan_m >= exact.makespan_m - 1e-9,
                "{name}: {} makespan {} under the exact {}",
                a.name(),
                m.makespan_m,
                exact.makespan_m
            );
        }
    }
}

#[test]
fn on_the_competition_layout_every_allocator_is_optimal() {
    let g = layout("competition");
    let (starts, tasks) = (g.starts(), g.tasks());
    let exact = alloc::exact(&g, &starts, &tasks).expect("small enough");
    for mut a in allocators(&g) {
        let m = alloc::run(&g, &starts, &tasks, a.as_mut());
        assert!(
            (m.makespan_m - exact.makespan_m).abs() < 1e-6,
            "{}",
            a.name()
        );
        assert!((m.total_distance_m - exact.total_distance_m).abs() < 1e-6);
    }
}

#[test]
fn exact_solver_matches_brute_force_on_every_small_subset() {
    let g = layout("demonstration");
    let starts = g.starts();
    let all = g.tasks();
    // Every 5-task subset of the 7 tasks.
    for skip_a in 0..all.len() {
        for skip_b in skip_a + 1..all.len() {
            let tasks: Vec<usize> = (0..all.len())
                .filter(|&i| i != skip_a && i != skip_b)
                .map(|i| all[i])
                .collect();
            let e = alloc::exact(&g, &starts, &tasks).expect("small");
            let (mk, tot) = brute_force_two(&g, &starts, &tasks);
            assert!((e.makespan_m - mk).abs() < 1e-9, "{} vs {mk}", e.makespan_m);
            assert!((e.total_distance_m - tot).abs() < 1e-9);
        }
    }
}

#[test]
fn the_exact_solver_declines_large_problems() {
    let g = layout("demonstration");
    let starts = vec![g.starts()[0]; 8];
    let tasks: Vec<usize> = g.tasks().into_iter().cycle().take(12).collect();
    assert!(alloc::exact(&g, &starts, &tasks).is_err());
}

#[test]
fn the_cli_refuses_more_vehicles_than_start_poses() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_team"))
        .args(["server", "--vehicles", "1,2,3", "--map"])
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("layouts/demonstration.toml"))
        .output()
        .expect("run");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--vehicles: 3 given, the map has 2 start poses"),
        "{err}"
    );
}

#[test]
fn following_the_plan_step_by_step_flies_the_exact_solution() {
    for name in ["competition", "demonstration"] {
        let g = layout(name);
        let (starts, tasks) = (g.starts(), g.tasks());
        let exact = alloc::exact(&g, &starts, &tasks).expect("small enough");
        let mut plan = Planned::new(&g, &starts, &tasks).expect("plan");
        let m = alloc::run(&g, &starts, &tasks, &mut plan);
        assert!((m.makespan_m - exact.makespan_m).abs() < 1e-9, "{name}");
        assert!((m.total_distance_m - exact.total_distance_m).abs() < 1e-9);
        assert_eq!(m.routes, exact.routes);
    }
}

#[test]
fn the_insertion_planner_finds_the_exact_plan_where_one_step_methods_do_not() {
    let g = layout("demonstration");
    let (starts, tasks) = (g.starts(), g.tasks());
    let exact = alloc::exact(&g, &starts, &tasks).expect("small enough");
    let mut ins = Planned::insertion(&g, &starts, &tasks);
    let m = alloc::run(&g, &starts, &tasks, &mut ins);
    assert!((m.makespan_m - exact.makespan_m).abs() < 1e-6, "{m:?}");
    let one_step = alloc::run(&g, &starts, &tasks, &mut Matching);
    assert!(one_step.makespan_m > 1.2 * m.makespan_m);
}

#[test]
fn the_learned_allocator_finds_the_exact_plan_on_the_demonstration_layout() {
    // One-step methods are 62-68 % above exact here (docs/team.md); the bundled network,
    // deciding one step at a time, balances the two routes as exact does (measured: equal).
    let g = layout("demonstration");
    let (starts, tasks) = (g.starts(), g.tasks());
    let exact = alloc::exact(&g, &starts, &tasks).expect("small enough");
    let mut gat = team::gat::Gat::bundled().expect("bundled learned allocator");
    let m = alloc::run(&g, &starts, &tasks, &mut gat);
    check_run(&g, &starts, &tasks, &m);
    assert!(
        m.makespan_m <= 1.05 * exact.makespan_m,
        "gat {} against exact {}",
        m.makespan_m,
        exact.makespan_m
    );
}

#[test]
fn the_learned_allocator_beats_one_step_matching_above_ten_tasks() {
    let mut gat = team::gat::Gat::bundled().expect("bundled learned allocator");
    for (tasks, vehicles) in [(20, 2), (20, 4), (30, 3)] {
        let (mut ours, mut matching) = (0.0, 0.0);
        for seed in 1..=3 {
            let w = team::layout::generate(seed, tasks, vehicles).expect("layout");
            let g = WaypointGraph::from_world(&w, &GraphConfig::default(), 1.5).expect("graph");
            let (s, t) = (g.starts(), g.tasks());
            let m = alloc::run(&g, &s, &t, &mut gat);
            check_run(&g, &s, &t, &m);
            ours += m.makespan_m;
            matching += alloc::run(&g, &s, &t, &mut Matching).makespan_m;
        }
        // Measured 2026-12-17: 25-60 % below matching at these sizes.
        assert!(
            ours < 0.9 * matching,
            "{tasks} tasks, {vehicles} vehicles: gat {ours} against matching {matching}"
        );
    }
}
