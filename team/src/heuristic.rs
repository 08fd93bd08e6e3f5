//! A classical planner of the whole assignment for sizes the exact solver cannot take:
//! insertion, then local search, on makespan first and total distance second (the exact
//! solver's order).
//!
//! - Insertion: each task where it raises the objective least (any vehicle, any position), in
//!   several orders (farthest from every start first, nearest first, seeded shuffles); each
//!   start is searched and the best plan kept.
//! - Local search, first improvement until none is left: move one task to any position of any
//!   route (relocate), exchange two tasks of different routes (swap), and reverse a stretch of
//!   one route (2-opt; routes are open paths from the start, with no return).
//!
//! Moves are scored from the changed route lengths alone, so a pass over `n` tasks costs
//! about `n^2` route-length updates; at 100 tasks and 8 vehicles a plan takes a fraction of a
//! second.

use crate::alloc::{Planned, RunMetrics};
use team_link::graph::WaypointGraph;

/// Improvements smaller than this (metres) are not taken, so the search ends.
const EPS_M: f64 = 1e-9;

/// Makespan, then total distance; `a` better than `b`.
fn better(a: (f64, f64), b: (f64, f64)) -> bool {
    a.0 < b.0 - EPS_M || (a.0 <= b.0 + EPS_M && a.1 < b.1 - EPS_M)
}

struct Plan<'g> {
    g: &'g WaypointGraph,
    starts: Vec<usize>,
    /// Distance each vehicle has flown before its start node (zero for a fresh plan).
    flown: Vec<f64>,
    routes: Vec<Vec<usize>>,
    len: Vec<f64>,
}

impl Plan<'_> {
    fn length(&self, v: usize, route: &[usize]) -> f64 {
        let mut at = self.starts[v];
        let mut l = self.flown[v];
        for &t in route {
            l += self.g.cost(at, t);
            at = t;
        }
        l
    }

    /// The objective with routes `a` and `b` (possibly equal) at the lengths given.
    fn objective_with(&self, changed: &[(usize, f64)]) -> (f64, f64) {
        let mut span = 0.0f64;
        let mut total = 0.0;
        for v in 0..self.len.len() {
            let l = changed
                .iter()
                .find(|(c, _)| *c == v)
                .map_or(self.len[v], |(_, l)| *l);
            span = span.max(l);
            total += l;
        }
        (span, total)
    }

    fn objective(&self) -> (f64, f64) {
        self.objective_with(&[])
    }

    /// Length of route `v` with `t` inserted before position `i`.
    fn with_insert(&self, v: usize, i: usize, t: usize) -> f64 {
        let r = &self.routes[v];
        let prev = if i == 0 { self.starts[v] } else { r[i - 1] };
        let mut l = self.len[v] + self.g.cost(prev, t);
        if let Some(&next) = r.get(i) {
            l += self.g.cost(t, next) - self.g.cost(prev, next);
        }
        l
    }

    /// Length of route `v` without its task at position `i`.
    fn without(&self, v: usize, i: usize) -> f64 {
        let r = &self.routes[v];
        let prev = if i == 0 { self.starts[v] } else { r[i - 1] };
        let mut l = self.len[v] - self.g.cost(prev, r[i]);
        if let Some(&next) = r.get(i + 1) {
            l += self.g.cost(prev, next) - self.g.cost(r[i], next);
        }
        l
    }

    fn insert_best(&mut self, t: usize) {
        let mut best: Option<((f64, f64), usize, usize, f64)> = None;
        for v in 0..self.routes.len() {
            for i in 0..=self.routes[v].len() {
                let l = self.with_insert(v, i, t);
                let o = self.objective_with(&[(v, l)]);
                if best.is_none_or(|(b, ..)| better(o, b)) {
                    best = Some((o, v, i, l));
                }
            }
        }
        if let Some((_, v, i, l)) = best {
            self.routes[v].insert(i, t);
            self.len[v] = l;
        }
    }

    /// One relocate move that improves the objective, taken; false when none does.
    fn relocate(&mut self) -> bool {
        let cur = self.objective();
        for a in 0..self.routes.len() {
            for i in 0..self.routes[a].len() {
                let t = self.routes[a][i];
                let la = self.without(a, i);
                for b in 0..self.routes.len() {
                    if b == a {
                        // Within one route: remove, then insert into the shortened route.
                        let mut r = self.routes[a].clone();
                        r.remove(i);
                        for j in 0..=r.len() {
                            if j == i {
                                continue;
                            }
                            let mut r2 = r.clone();
                            r2.insert(j, t);
                            let l = self.length(a, &r2);
                            if better(self.objective_with(&[(a, l)]), cur) {
                                self.routes[a] = r2;
                                self.len[a] = l;
                                return true;
                            }
                        }
                        continue;
                    }
                    for j in 0..=self.routes[b].len() {
                        let lb = self.with_insert(b, j, t);
                        if better(self.objective_with(&[(a, la), (b, lb)]), cur) {
                            self.routes[a].remove(i);
                            self.routes[b].insert(j, t);
                            self.len[a] = la;
                            self.len[b] = lb;
                            return true;
                        }
                    }
                }
            }
        }
        false
    }

    /// One improving exchange of two tasks on different routes, taken.
    fn swap(&mut self) -> bool {
        let cur = self.objective();
        for a in 0..self.routes.len() {
            for b in a + 1..self.routes.len() {
                for i in 0..self.routes[a].len() {
                    for j in 0..self.routes[b].len() {
                        let (ta, tb) = (self.routes[a][i], self.routes[b][j]);
                        let la = self.len[a] + replace_delta(self, a, i, tb);
                        let lb = self.len[b] + replace_delta(self, b, j, ta);
                        if better(self.objective_with(&[(a, la), (b, lb)]), cur) {
                            self.routes[a][i] = tb;
                            self.routes[b][j] = ta;
                            self.len[a] = la;
                            self.len[b] = lb;
                            return true;
                        }
                    }
                }
            }
        }
        false
    }

    /// One improving reversal of a stretch of one route, taken.
    fn two_opt(&mut self) -> bool {
        let cur = self.objective();
        for v in 0..self.routes.len() {
            let n = self.routes[v].len();
            for i in 0..n {
                for j in i + 1..n {
                    let mut r = self.routes[v].clone();
                    r[i..=j].reverse();
                    let l = self.length(v, &r);
                    if better(self.objective_with(&[(v, l)]), cur) {
                        self.routes[v] = r;
                        self.len[v] = l;
                        return true;
                    }
                }
            }
        }
        false
    }
}

/// Change of route `v`'s length when its task at `i` is replaced by `t`.
fn replace_delta(p: &Plan, v: usize, i: usize, t: usize) -> f64 {
    let r = &p.routes[v];
    let prev = if i == 0 { p.starts[v] } else { r[i - 1] };
    let old = r[i];
    let mut d = p.g.cost(prev, t) - p.g.cost(prev, old);
    if let Some(&next) = r.get(i + 1) {
        d += p.g.cost(t, next) - p.g.cost(old, next);
    }
    d
}

/// Insertion orders tried: farthest-first, nearest-first, then this many seeded shuffles. Local
/// search ends in a local optimum; other starting plans end in others, and the best is kept.
const SHUFFLES: usize = 6;

/// Plans every task of `tasks` for vehicles at `starts`: insertion, then local search (module
/// doc), from several insertion orders; the best plan is kept. The routes are in the
/// vehicles' order. Deterministic.
pub fn plan(g: &WaypointGraph, starts: &[usize], tasks: &[usize]) -> RunMetrics {
    let routes = plan_from(g, starts, &vec![0.0; starts.len()], tasks);
    RunMetrics::of_routes(g, starts, routes)
}

/// [`plan`] from the middle of a run: vehicle `v` is free at `starts[v]` having flown
/// `flown_m[v]` by then, and the makespan counts that. Returns each vehicle's route.
pub fn plan_from(
    g: &WaypointGraph,
    starts: &[usize],
    flown_m: &[f64],
    tasks: &[usize],
) -> Vec<Vec<usize>> {
    if starts.is_empty() || flown_m.len() != starts.len() {
        return vec![Vec::new(); starts.len()];
    }
    let near = |t: usize| {
        starts
            .iter()
            .map(|&s| g.cost(s, t))
            .fold(f64::INFINITY, f64::min)
    };
    let mut far_first: Vec<usize> = tasks.to_vec();
    far_first.sort_by(|&a, &b| near(b).total_cmp(&near(a)));
    let near_first: Vec<usize> = far_first.iter().rev().copied().collect();
    let mut rng = world::rng::Rng::new(0x1A5E_7710);
    let shuffles = (0..SHUFFLES).map(|_| {
        let mut o = far_first.clone();
        rng.shuffle(&mut o);
        o
    });
    let mut best: Option<Plan> = None;
    for order in [far_first.clone(), near_first].into_iter().chain(shuffles) {
        let mut p = Plan {
            g,
            starts: starts.to_vec(),
            flown: flown_m.to_vec(),
            routes: vec![Vec::new(); starts.len()],
            len: flown_m.to_vec(),
        };
        for t in order {
            p.insert_best(t);
        }
        while p.relocate() || p.swap() || p.two_opt() {}
        if best
            .as_ref()
            .is_none_or(|b| better(p.objective(), b.objective()))
        {
            best = Some(p);
        }
    }
    best.map_or_else(|| vec![Vec::new(); starts.len()], |p| p.routes)
}

impl Planned {
    /// Plans with [`plan`] (insertion and local search), for any size.
    pub fn insertion(g: &WaypointGraph, starts: &[usize], tasks: &[usize]) -> Self {
        Self::from_routes(plan(g, starts, tasks).routes, "insertion")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::alloc::{exact, run, Matching};
    use crate::layout;
    use team_link::graph::GraphConfig;

    fn graph(seed: u64, tasks: usize, vehicles: usize) -> WaypointGraph {
        let w = layout::generate(seed, tasks, vehicles).expect("layout");
        WaypointGraph::from_world(&w, &GraphConfig::default(), 1.5).expect("graph")
    }

    #[test]
    fn the_plan_does_every_task_once_and_is_never_better_than_exact() {
        for seed in 1..=4 {
            let g = graph(seed, 8, 2);
            let (s, t) = (g.starts(), g.tasks());
            let h = plan(&g, &s, &t);
            let mut done: Vec<usize> = h.routes.concat();
            done.sort_unstable();
            assert_eq!(done, t, "every task once");
            let e = exact(&g, &s, &t).expect("exact");
            assert!(h.makespan_m >= e.makespan_m - 1e-6, "exact is the optimum");
            // Close to it on these small layouts (measured: within a few per cent).
            assert!(
                h.makespan_m <= 1.15 * e.makespan_m,
                "seed {seed}: {} against {}",
                h.makespan_m,
                e.makespan_m
            );
        }
    }

    #[test]
    fn the_plan_beats_one_step_matching_on_a_larger_layout() {
        let g = graph(5, 40, 4);
        let (s, t) = (g.starts(), g.tasks());
        let h = plan(&g, &s, &t);
        let m = run(&g, &s, &t, &mut Matching);
        assert!(
            h.makespan_m < m.makespan_m,
            "{} vs {}",
            h.makespan_m,
            m.makespan_m
        );
    }
}
