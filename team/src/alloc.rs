//! Task allocation (REFERENCE.md section 7): allocators behind one interface, the event-driven
//! run that scores them, and an exact solver of the whole assignment as the optimality
//! reference.
//!
//! A run: at each decision step every idle vehicle gets one open task or stays idle; vehicles
//! fly their paths at one speed; the next decision step comes when the first busy vehicle
//! reaches its task. Metrics are path lengths, so they do not depend on the speed.

use team_link::graph::WaypointGraph;

/// One decision: for each idle vehicle (by index into the run's vehicles), the task node it
/// gets, or `None` (idle).
pub type Decision = Vec<(usize, Option<usize>)>;

/// A live vehicle at a decision step, as allocators that balance the whole fleet see it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FleetVehicle {
    /// Vehicle index.
    pub vehicle: usize,
    /// Node where it is next free: where it is when idle, its task node when busy.
    pub node: usize,
    /// Distance left before it is free there, metres (zero when idle).
    pub free_in_m: f64,
    /// Distance it will have flown when free there, metres.
    pub flown_m: f64,
}

/// A task allocator.
pub trait Allocator {
    /// Short name, for tables.
    fn name(&self) -> &'static str;
    /// Assigns open tasks to idle vehicles. `idle` holds (vehicle, node it is at); every
    /// vehicle in `idle` appears once in the answer, and no task twice. `fleet` is every live
    /// vehicle, idle ones included (one-step rules ignore it).
    fn assign(
        &mut self,
        g: &WaypointGraph,
        idle: &[(usize, usize)],
        open: &[usize],
        fleet: &[FleetVehicle],
    ) -> Decision;
    /// Vehicle `v` is gone (crashed or silent); allocators that plan ahead drop its plan.
    fn vehicle_failed(&mut self, _v: usize) {}
}

/// Greedy: idle vehicles in index order each take the nearest open task.
#[derive(Debug, Default, Clone, Copy)]
pub struct Greedy;

impl Allocator for Greedy {
    fn name(&self) -> &'static str {
        "greedy"
    }
    fn assign(
        &mut self,
        g: &WaypointGraph,
        idle: &[(usize, usize)],
        open: &[usize],
        _fleet: &[FleetVehicle],
    ) -> Decision {
        let mut left: Vec<usize> = open.to_vec();
        idle.iter()
            .map(|&(v, at)| {
                let best = (0..left.len())
                    .min_by(|&a, &b| g.cost(at, left[a]).total_cmp(&g.cost(at, left[b])));
                (v, best.map(|i| left.swap_remove(i)))
            })
            .collect()
    }
}

/// Auction: every idle vehicle bids its path cost on every open task; the lowest bid wins,
/// winner and task leave, and the auction repeats.
#[derive(Debug, Default, Clone, Copy)]
pub struct Auction;

impl Allocator for Auction {
    fn name(&self) -> &'static str {
        "auction"
    }
    fn assign(
        &mut self,
        g: &WaypointGraph,
        idle: &[(usize, usize)],
        open: &[usize],
        _fleet: &[FleetVehicle],
    ) -> Decision {
        let mut out: Decision = idle.iter().map(|&(v, _)| (v, None)).collect();
        let mut bidders: Vec<usize> = (0..idle.len()).collect();
        let mut left: Vec<usize> = open.to_vec();
        while !bidders.is_empty() && !left.is_empty() {
            let mut best = (f64::INFINITY, 0, 0);
            for (bi, &i) in bidders.iter().enumerate() {
                for (ti, &t) in left.iter().enumerate() {
                    let bid = g.cost(idle[i].1, t);
                    if bid < best.0 {
                        best = (bid, bi, ti);
                    }
                }
            }
            let (_, bi, ti) = best;
            out[bidders.swap_remove(bi)].1 = Some(left.swap_remove(ti));
        }
        out
    }
}

/// Optimal one-step matching: the assignment of idle vehicles to open tasks with the least
/// total path cost (Hungarian method), recomputed at every decision step.
#[derive(Debug, Default, Clone, Copy)]
pub struct Matching;

impl Allocator for Matching {
    fn name(&self) -> &'static str {
        "matching"
    }
    fn assign(
        &mut self,
        g: &WaypointGraph,
        idle: &[(usize, usize)],
        open: &[usize],
        _fleet: &[FleetVehicle],
    ) -> Decision {
        let cost: Vec<Vec<f64>> = idle
            .iter()
            .map(|&(_, at)| open.iter().map(|&t| g.cost(at, t)).collect())
            .collect();
        let m = hungarian(&cost);
        idle.iter()
            .zip(m)
            .map(|(&(v, _), col)| (v, col.map(|c| open[c])))
            .collect()
    }
}

/// The exact solver's plan, followed step by step: each idle vehicle takes the next task of
/// its planned route that is still open. Once its route is used up it takes the nearest open
/// task that no live vehicle's plan holds (tasks of a failed vehicle), or waits; after a
/// failure the plan no longer holds, and it takes the nearest open task whoever's plan it is in
/// (a vehicle the plan left idle would otherwise wait at its start while the survivors fly
/// the failed one's share).
#[derive(Debug, Clone)]
pub struct Planned {
    routes: Vec<Vec<usize>>,
    name: &'static str,
    /// A vehicle has failed since the plan was made.
    stale: bool,
}

impl Planned {
    /// Plans with [`exact`] for vehicles at `starts` (their indices are the vehicles').
    ///
    /// # Errors
    /// [`ExactError`] when the problem is too large to plan exactly.
    pub fn new(g: &WaypointGraph, starts: &[usize], tasks: &[usize]) -> Result<Self, ExactError> {
        Ok(Self {
            routes: exact(g, starts, tasks)?.routes,
            name: "plan",
            stale: false,
        })
    }

    /// Follows `routes` (per vehicle, task indices in order), reported as `name`: how the
    /// planners built on this module (the insertion heuristic, the GAT) hand theirs over.
    pub(crate) fn from_routes(routes: Vec<Vec<usize>>, name: &'static str) -> Self {
        Self {
            routes,
            name,
            stale: false,
        }
    }
}

impl Allocator for Planned {
    fn name(&self) -> &'static str {
        self.name
    }
    fn vehicle_failed(&mut self, v: usize) {
        if let Some(r) = self.routes.get_mut(v) {
            r.clear();
        }
        self.stale = true;
    }
    fn assign(
        &mut self,
        g: &WaypointGraph,
        idle: &[(usize, usize)],
        open: &[usize],
        _fleet: &[FleetVehicle],
    ) -> Decision {
        let mut left: Vec<usize> = open.to_vec();
        idle.iter()
            .map(|&(v, at)| {
                let planned = self
                    .routes
                    .get(v)
                    .and_then(|r| r.iter().find(|t| left.contains(t)).copied());
                let (routes, stale) = (&self.routes, self.stale);
                let nearest = |free: &dyn Fn(usize) -> bool| {
                    left.iter()
                        .copied()
                        .filter(|&t| free(t))
                        .min_by(|&a, &b| g.cost(at, a).total_cmp(&g.cost(at, b)))
                };
                let pick = planned
                    .or_else(|| nearest(&|t| !routes.iter().any(|r| r.contains(&t))))
                    .or_else(|| if stale { nearest(&|_| true) } else { None });
                if let Some(t) = pick {
                    left.retain(|&o| o != t);
                }
                (v, pick)
            })
            .collect()
    }
}

/// Minimum-cost assignment of rows to columns (each row at most one column, each column at
/// most one row, as many pairs as the smaller side). Returns each row's column.
pub fn hungarian(cost: &[Vec<f64>]) -> Vec<Option<usize>> {
    let rows = cost.len();
    let cols = cost.first().map_or(0, Vec::len);
    if rows == 0 || cols == 0 {
        return vec![None; rows];
    }
    // Square it up with zero-cost dummies; then the classic O(n^3) potentials method.
    let n = rows.max(cols);
    let at = |i: usize, j: usize| -> f64 {
        if i < rows && j < cols {
            cost[i][j]
        } else {
            0.0
        }
    };
    let (mut u, mut v) = (vec![0.0f64; n + 1], vec![0.0f64; n + 1]);
    let mut p = vec![0usize; n + 1]; // p[j]: row matched to column j (1-based, 0 = none)
    let mut way = vec![0usize; n + 1];
    for i in 1..=n {
        p[0] = i;
        let mut j0 = 0;
        let mut minv = vec![f64::INFINITY; n + 1];
        let mut used = vec![false; n + 1];
        loop {
            used[j0] = true;
            let i0 = p[j0];
            let mut delta = f64::INFINITY;
            let mut j1 = 0;
            for j in 1..=n {
                if !used[j] {
                    let cur = at(i0 - 1, j - 1) - u[i0] - v[j];
                    if cur < minv[j] {
                        minv[j] = cur;
                        way[j] = j0;
                    }
                    if minv[j] < delta {
                        delta = minv[j];
                        j1 = j;
                    }
                }
            }
            for j in 0..=n {
                if used[j] {
                    u[p[j]] += delta;
                    v[j] -= delta;
                } else {
                    minv[j] -= delta;
                }
            }
            j0 = j1;
            if p[j0] == 0 {
                break;
            }
        }
        loop {
            let j1 = way[j0];
            p[j0] = p[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut out = vec![None; rows];
    for j in 1..=n {
        if p[j] >= 1 && p[j] <= rows && j <= cols {
            out[p[j] - 1] = Some(j - 1);
        }
    }
    out
}

/// What a run cost.
#[derive(Debug, Clone, PartialEq)]
pub struct RunMetrics {
    /// Sum of every vehicle's path, metres.
    pub total_distance_m: f64,
    /// The longest single-vehicle path, metres.
    pub makespan_m: f64,
    /// Decision steps that assigned at least one task.
    pub decision_steps: usize,
    /// Each vehicle's tasks, in the order flown.
    pub routes: Vec<Vec<usize>>,
}

impl RunMetrics {
    /// Metrics of given routes from `starts` (each vehicle flies its route in order).
    pub fn of_routes(g: &WaypointGraph, starts: &[usize], routes: Vec<Vec<usize>>) -> Self {
        let lengths: Vec<f64> = starts
            .iter()
            .zip(&routes)
            .map(|(&s, r)| route_length(g, s, r))
            .collect();
        Self {
            total_distance_m: lengths.iter().sum(),
            makespan_m: lengths.iter().copied().fold(0.0, f64::max),
            decision_steps: routes.iter().map(Vec::len).max().unwrap_or(0),
            routes,
        }
    }
}

fn route_length(g: &WaypointGraph, start: usize, route: &[usize]) -> f64 {
    let mut at = start;
    let mut len = 0.0;
    for &t in route {
        len += g.cost(at, t);
        at = t;
    }
    len
}

/// Runs `alloc` until every task is done; vehicles start at `starts` (nodes).
pub fn run(
    g: &WaypointGraph,
    starts: &[usize],
    tasks: &[usize],
    alloc: &mut dyn Allocator,
) -> RunMetrics {
    #[derive(Clone, Copy)]
    struct Busy {
        task: usize,
        arrives_m: f64,
    }
    let nv = starts.len();
    let mut at: Vec<usize> = starts.to_vec();
    let mut busy: Vec<Option<Busy>> = vec![None; nv];
    let mut open: Vec<usize> = tasks.to_vec();
    let mut routes = vec![Vec::new(); nv];
    // Distance each vehicle will have flown when next free.
    let mut flown = vec![0.0f64; nv];
    let mut steps = 0;
    // The run's clock: metres flown at unit speed.
    let mut now = 0.0f64;
    loop {
        let idle: Vec<(usize, usize)> = (0..nv)
            .filter(|&v| busy[v].is_none())
            .map(|v| (v, at[v]))
            .collect();
        if !idle.is_empty() && !open.is_empty() {
            let fleet: Vec<FleetVehicle> = (0..nv)
                .map(|v| FleetVehicle {
                    vehicle: v,
                    node: busy[v].map_or(at[v], |b| b.task),
                    free_in_m: busy[v].map_or(0.0, |b| b.arrives_m - now),
                    flown_m: flown[v],
                })
                .collect();
            let decision = alloc.assign(g, &idle, &open, &fleet);
            let mut assigned = false;
            for (v, task) in decision {
                let Some(t) = task else { continue };
                // An allocator that breaks the contract loses the assignment, not the run.
                let Some(k) = open.iter().position(|&o| o == t) else {
                    continue;
                };
                if v >= nv || busy[v].is_some() {
                    continue;
                }
                open.swap_remove(k);
                flown[v] += g.cost(at[v], t);
                busy[v] = Some(Busy {
                    task: t,
                    arrives_m: now + g.cost(at[v], t),
                });
                assigned = true;
            }
            if assigned {
                steps += 1;
            } else if busy.iter().all(Option::is_none) {
                break; // nobody flies and nobody will: the allocator left tasks undone
            }
        }
        // Advance to the next arrival; vehicles arriving at the same moment are decided for
        // together.
        let Some(next) = busy
            .iter()
            .flatten()
            .map(|b| b.arrives_m)
            .min_by(f64::total_cmp)
        else {
            break;
        };
        now = next;
        for v in 0..nv {
            if let Some(b) = busy[v].filter(|b| b.arrives_m <= now + 1e-9) {
                busy[v] = None;
                at[v] = b.task;
                routes[v].push(b.task);
            }
        }
    }
    let mut m = RunMetrics::of_routes(g, starts, routes);
    m.decision_steps = steps;
    m
}

/// Why the exact solver declined.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ExactError {
    /// Too many tasks or vehicles to enumerate.
    #[error("{vehicles} vehicles x {tasks} tasks is too large for the exact solver")]
    TooLarge {
        /// Vehicles.
        vehicles: usize,
        /// Tasks.
        tasks: usize,
    },
}

/// The exact solution of the whole assignment: every task to one vehicle, each vehicle's tasks
/// in its best order; least makespan, ties broken by least total distance.
///
/// Held-Karp per vehicle gives the shortest route through each subset of tasks; every
/// split of the tasks among the vehicles is then tried.
///
/// # Errors
/// [`ExactError::TooLarge`] beyond 12 tasks or `vehicles^tasks > 2e6`.
pub fn exact(
    g: &WaypointGraph,
    starts: &[usize],
    tasks: &[usize],
) -> Result<RunMetrics, ExactError> {
    let (nv, nt) = (starts.len(), tasks.len());
    let too_large = ExactError::TooLarge {
        vehicles: nv,
        tasks: nt,
    };
    if nt > 12 || nv == 0 || (nv as f64).powi(nt as i32) > 2e6 {
        return Err(too_large);
    }
    let full = 1usize << nt;
    // best[v][S]: shortest route of vehicle v through subset S, and its order.
    let mut best: Vec<Vec<(f64, Vec<usize>)>> = Vec::with_capacity(nv);
    for &s in starts {
        // dp[S][last]: shortest path from s visiting S, ending at task `last`.
        let mut dp = vec![vec![f64::INFINITY; nt]; full];
        let mut parent = vec![vec![usize::MAX; nt]; full];
        for (k, &t) in tasks.iter().enumerate() {
            dp[1 << k][k] = g.cost(s, t);
        }
        for set in 1..full {
            for last in 0..nt {
                let d = dp[set][last];
                if set & (1 << last) == 0 || !d.is_finite() {
                    continue;
                }
                for next in 0..nt {
                    if set & (1 << next) != 0 {
                        continue;
                    }
                    let ns = set | (1 << next);
                    let nd = d + g.cost(tasks[last], tasks[next]);
                    if nd < dp[ns][next] {
                        dp[ns][next] = nd;
                        parent[ns][next] = last;
                    }
                }
            }
        }
        let mut per_set = vec![(0.0, Vec::new()); full];
        for (set, slot) in per_set.iter_mut().enumerate().skip(1) {
            let Some(last) = (0..nt)
                .filter(|&l| set & (1 << l) != 0)
                .min_by(|&a, &b| dp[set][a].total_cmp(&dp[set][b]))
            else {
                continue;
            };
            let mut order = Vec::new();
            let (mut cur, mut l) = (set, last);
            while l != usize::MAX {
                order.push(tasks[l]);
                let p = parent[cur][l];
                cur &= !(1 << l);
                l = p;
            }
            order.reverse();
            *slot = (dp[set][last], order);
        }
        best.push(per_set);
    }
    // Every split: task k goes to vehicle owner[k].
    let mut owner = vec![0usize; nt];
    let mut best_split: Option<(f64, f64, Vec<usize>)> = None;
    loop {
        let mut sets = vec![0usize; nv];
        for (k, &o) in owner.iter().enumerate() {
            sets[o] |= 1 << k;
        }
        let lens: Vec<f64> = (0..nv).map(|v| best[v][sets[v]].0).collect();
        let makespan = lens.iter().copied().fold(0.0, f64::max);
        let total: f64 = lens.iter().sum();
        let better = best_split.as_ref().is_none_or(|(m, t, _)| {
            makespan < m - 1e-9 || ((makespan - m).abs() <= 1e-9 && total < t - 1e-9)
        });
        if better {
            best_split = Some((makespan, total, sets));
        }
        // Next split (counting in base nv).
        let mut k = 0;
        while k < nt {
            owner[k] += 1;
            if owner[k] < nv {
                break;
            }
            owner[k] = 0;
            k += 1;
        }
        if k == nt {
            break;
        }
    }
    let sets = best_split.map(|(_, _, s)| s).unwrap_or_else(|| vec![0; nv]);
    let routes = (0..nv).map(|v| best[v][sets[v]].1.clone()).collect();
    Ok(RunMetrics::of_routes(g, starts, routes))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hungarian_finds_the_cheapest_matching() {
        let c = vec![
            vec![4.0, 1.0, 3.0],
            vec![2.0, 0.0, 5.0],
            vec![3.0, 2.0, 2.0],
        ];
        let m = hungarian(&c);
        let total: f64 = m
            .iter()
            .enumerate()
            .map(|(i, j)| c[i][j.expect("all")])
            .sum();
        assert_eq!(total, 5.0);
        // More rows than columns: one row stays unmatched.
        let m = hungarian(&[vec![1.0], vec![0.5]]);
        assert_eq!(m, vec![None, Some(0)]);
        // Brute force on random 5x5s.
        let mut x = 7u64;
        let mut rnd = || {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (x >> 33) as f64 / (1u64 << 31) as f64
        };
        for _ in 0..50 {
            let c: Vec<Vec<f64>> = (0..5).map(|_| (0..5).map(|_| rnd()).collect()).collect();
            let m = hungarian(&c);
            let got: f64 = m
                .iter()
                .enumerate()
                .map(|(i, j)| c[i][j.expect("all")])
                .sum();
            let mut perm = [0usize, 1, 2, 3, 4];
            let mut best = f64::INFINITY;
            permute(&mut perm, 0, &mut |p| {
                best = best.min((0..5).map(|i| c[i][p[i]]).sum());
            });
            assert!((got - best).abs() < 1e-9, "{got} vs {best}");
        }
    }

    #[test]
    fn after_a_failure_a_vehicle_the_plan_left_idle_takes_a_planned_task() {
        let w = world::World::from_file(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("layouts/demonstration.toml"),
        )
        .expect("layout");
        let g = WaypointGraph::from_world(&w, &team_link::graph::GraphConfig::default(), 1.5)
            .expect("graph");
        let (t, s) = (g.tasks(), g.starts());
        // Vehicle 0 has nothing planned; vehicle 1 plans two tasks, vehicle 2 one.
        let mut p = Planned {
            routes: vec![vec![], vec![t[0], t[1]], vec![t[2]]],
            name: "plan",
            stale: false,
        };
        let idle = [(0, s[0])];
        // Vehicle 1 flies to t[0]; t[1] is open but planned for it: vehicle 0 leaves it.
        assert_eq!(p.assign(&g, &idle, &[t[1]], &[]), vec![(0, None)]);
        // Vehicle 2 fails: the plan is stale, and vehicle 0 helps with what is left.
        p.vehicle_failed(2);
        assert_eq!(p.assign(&g, &idle, &[t[1]], &[]), vec![(0, Some(t[1]))]);
        // The failed vehicle's own task (planned for nobody now) goes before another's.
        let got = p.assign(&g, &idle, &[t[1], t[2]], &[]);
        assert_eq!(got, vec![(0, Some(t[2]))]);
    }

    fn permute(p: &mut [usize; 5], k: usize, f: &mut dyn FnMut(&[usize; 5])) {
        if k == p.len() {
            f(p);
            return;
        }
        for i in k..p.len() {
            p.swap(k, i);
            permute(p, k + 1, f);
            p.swap(k, i);
        }
    }
}
