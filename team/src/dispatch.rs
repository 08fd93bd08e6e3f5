//! The allocation server's logic, without I/O: who holds which task, what each vehicle is told
//! to fly next, and what happens when a vehicle fails. `server` puts it on MAVLink.
//!
//! - A vehicle asks for its next task; the allocator decides for that vehicle (each request
//!   is one decision step) and the answer is the path to the chosen task node, intermediate
//!   waypoints included. With no task left, the answer is the path back to the vehicle's
//!   start, ending in a landing (or, for synchronised delivery, in a hover there).
//! - The way home yields: a path home that passes within `separation_m` of another vehicle's
//!   active path is not issued; the vehicle is told to wait (hovering where its last task
//!   was) and asks again, unless it hovers within `separation_m` of that path itself (then
//!   it is in the way, and waiting would hold both). A leg to a task is never held: the vehicle would hover where it is
//!   (at its start, or at the task it just finished), which is often in the way of the leg it
//!   waits for, and both would then wait until the mission's time is up; a task is also what
//!   is urgent, the way home is not. Flying past a team-mate is the onboard guidance's and
//!   safety layer's job (they see team-mates as obstacles).
//! - Failure: the failed vehicle's task goes back to the pool. Tasks have priorities (map
//!   order: earlier is more urgent); if the failed task outranks the lowest-priority task a
//!   live vehicle is flying to, that vehicle is re-tasked to the failed one from where it is,
//!   and its own task goes back to the pool. One re-tasking per failure, and only ever towards
//!   a more urgent task, so it cannot oscillate. A task left in the pool when every live
//!   vehicle is already on its way home (or hovering there) goes to the nearest of them.
//! - Stuck: a vehicle on a leg that makes no headway for [`STUCK_FOR_S`] is sent the leg
//!   again, routed from where it is ([`Dispatcher::reroute_stuck`]).

use crate::alloc::{Allocator, FleetVehicle};
use team_link::graph::{Point, WaypointGraph};

/// What a vehicle is told to fly.
#[derive(Debug, Clone, PartialEq)]
pub struct Leg {
    /// Task node flown to (`None` for the way home).
    pub task: Option<usize>,
    /// Waypoints after the vehicle's current position, the target last.
    pub waypoints: Vec<Point>,
    /// Height to fly at, metres up.
    pub height_m: f64,
    /// True when the leg ends with a landing (the way home).
    pub land_at_end: bool,
    /// True when the leg ends hovering until the server commands the landing (synchronised
    /// delivery).
    pub hold_at_end: bool,
}

/// The dispatcher's answer to a request.
#[derive(Debug, Clone, PartialEq)]
pub enum Answer {
    /// Fly this leg.
    Fly(Leg),
    /// Nothing can be issued now (tasks all held, or the way home would conflict); ask again.
    Wait,
    /// Done: already home.
    Done,
}

#[derive(Debug, Clone, PartialEq)]
enum VehicleState {
    /// At a node, not flying a leg.
    At(usize),
    /// Flying to a task node along `path` (its first point is where the leg started).
    ToTask { task: usize, path: Vec<Point> },
    /// Flying home along `path`.
    Home { path: Vec<Point> },
    /// Hovering at its delivery point, ready to land with the others.
    Ready,
    /// Landed at its start after the last task.
    Finished,
    /// Crashed or silent.
    Failed,
}

/// A vehicle on a leg that stays within this of one point for [`STUCK_FOR_S`] is stuck,
/// metres.
pub const STUCK_WITHIN_M: f64 = 0.5;
/// How long a vehicle may stay within [`STUCK_WITHIN_M`] of one point before it is sent its
/// leg again, from where it is, seconds.
pub const STUCK_FOR_S: f64 = 20.0;

/// Length of a polyline, metres.
fn path_length(path: &[Point]) -> f64 {
    path.windows(2).map(|w| w[0].dist(&w[1])).sum()
}

/// The dispatcher.
pub struct Dispatcher {
    graph: WaypointGraph,
    alloc: Box<dyn Allocator + Send>,
    starts: Vec<usize>,
    state: Vec<VehicleState>,
    /// Last reported positions (plan view).
    positions: Vec<Option<Point>>,
    /// Where and when (seconds) each vehicle on a leg was last seen to make headway.
    headway: Vec<Option<(Point, f64)>>,
    open: Vec<usize>,
    done: Vec<usize>,
    /// Length of every leg issued to each vehicle so far, metres (a re-tasked leg counts
    /// whole, so this errs long).
    flown_m: Vec<f64>,
    separation_m: f64,
    sync_landing: bool,
    /// Re-taskings made after failures: (vehicle, from task or `None` when it was going home,
    /// to task).
    pub retasked: Vec<(usize, Option<usize>, usize)>,
}

impl std::fmt::Debug for Dispatcher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Dispatcher")
            .field("state", &self.state)
            .field("open", &self.open)
            .field("done", &self.done)
            .finish_non_exhaustive()
    }
}

/// Smallest distance between segments a-b and c-d, metres.
fn segment_distance(a: &Point, b: &Point, c: &Point, d: &Point) -> f64 {
    let cross = |o: &Point, p: &Point, q: &Point| {
        (p.north_m - o.north_m) * (q.east_m - o.east_m)
            - (p.east_m - o.east_m) * (q.north_m - o.north_m)
    };
    let (d1, d2, d3, d4) = (
        cross(c, d, a),
        cross(c, d, b),
        cross(a, b, c),
        cross(a, b, d),
    );
    if ((d1 > 0.0) != (d2 > 0.0)) && ((d3 > 0.0) != (d4 > 0.0)) {
        return 0.0;
    }
    let point_seg = |p: &Point, s: &Point, e: &Point| {
        let (dx, dy) = (e.north_m - s.north_m, e.east_m - s.east_m);
        let l2 = dx * dx + dy * dy;
        let t = if l2 > 0.0 {
            (((p.north_m - s.north_m) * dx + (p.east_m - s.east_m) * dy) / l2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        p.dist(&Point::new(s.north_m + t * dx, s.east_m + t * dy))
    };
    point_seg(a, c, d)
        .min(point_seg(b, c, d))
        .min(point_seg(c, a, b))
        .min(point_seg(d, a, b))
}

/// Smallest distance between two polylines (a single point counts as a zero-length one).
fn paths_distance(p: &[Point], q: &[Point]) -> f64 {
    let segs = |v: &[Point]| -> Vec<(Point, Point)> {
        match v.len() {
            0 => Vec::new(),
            1 => vec![(v[0], v[0])],
            _ => v.windows(2).map(|w| (w[0], w[1])).collect(),
        }
    };
    let (a, b) = (segs(p), segs(q));
    let mut best = f64::INFINITY;
    for s in &a {
        for t in &b {
            best = best.min(segment_distance(&s.0, &s.1, &t.0, &t.1));
        }
    }
    best
}

impl Dispatcher {
    /// A dispatcher for vehicles starting at `starts` (nodes of `graph`), one per vehicle
    /// index; every task node of the graph is to be visited.
    pub fn new(
        graph: WaypointGraph,
        starts: Vec<usize>,
        alloc: Box<dyn Allocator + Send>,
        separation_m: f64,
    ) -> Self {
        let open = graph.tasks();
        Self {
            state: starts.iter().map(|&s| VehicleState::At(s)).collect(),
            positions: vec![None; starts.len()],
            headway: vec![None; starts.len()],
            flown_m: vec![0.0; starts.len()],
            graph,
            alloc,
            starts,
            open,
            done: Vec::new(),
            separation_m,
            sync_landing: false,
            retasked: Vec::new(),
        }
    }

    /// Synchronised delivery: the last leg ends hovering at the vehicle's start (its delivery
    /// point); when every live vehicle is there, [`Dispatcher::landing_due`] lands them all.
    pub fn with_sync_landing(mut self, on: bool) -> Self {
        self.sync_landing = on;
        self
    }

    /// Vehicle `v` reports where it is (plan view); used to re-task it mid-leg.
    pub fn position(&mut self, v: usize, p: Point) {
        if let Some(slot) = self.positions.get_mut(v) {
            if p.north_m.is_finite() && p.east_m.is_finite() {
                *slot = Some(p);
            }
        }
    }

    /// The vehicles to command to land now: every live vehicle is ready (synchronised
    /// delivery), so all of them, at once; they count as finished from here.
    pub fn landing_due(&mut self) -> Vec<usize> {
        // Tasks still open here are ones no vehicle could be sent back for
        // (`rescue_open_tasks` runs first): waiting would not help.
        let all_there = self.state.iter().all(|s| {
            matches!(
                s,
                VehicleState::Ready | VehicleState::Finished | VehicleState::Failed
            )
        });
        if !all_there {
            return Vec::new();
        }
        let ready: Vec<usize> = (0..self.state.len())
            .filter(|&v| self.state[v] == VehicleState::Ready)
            .collect();
        for &v in &ready {
            self.state[v] = VehicleState::Finished;
        }
        ready
    }

    /// The graph.
    pub fn graph(&self) -> &WaypointGraph {
        &self.graph
    }

    /// Tasks completed, in order.
    pub fn done(&self) -> &[usize] {
        &self.done
    }

    /// Tasks not yet held by anyone.
    pub fn open(&self) -> &[usize] {
        &self.open
    }

    /// The task vehicle `v` is flying to.
    pub fn task_of(&self, v: usize) -> Option<usize> {
        match self.state.get(v) {
            Some(VehicleState::ToTask { task, .. }) => Some(*task),
            _ => None,
        }
    }

    /// True once vehicle `v` is home and landed (its silence from then on is no failure).
    pub fn is_finished(&self, v: usize) -> bool {
        matches!(self.state.get(v), Some(VehicleState::Finished))
    }

    /// True once vehicle `v` has been reported failed.
    pub fn is_failed(&self, v: usize) -> bool {
        matches!(self.state.get(v), Some(VehicleState::Failed))
    }

    /// True once every live vehicle has finished (every task done, or none left able to do
    /// the rest: see [`Dispatcher::open`]).
    pub fn finished(&self) -> bool {
        self.state
            .iter()
            .all(|s| matches!(s, VehicleState::Finished | VehicleState::Failed))
    }

    /// The path vehicle `w` flies. Vehicles that wait or hover do not block others: two of
    /// them could otherwise wait on each other for ever; flying past one is the onboard
    /// safety layer's job (it sees team-mates like any obstacle).
    fn occupied(&self, w: usize) -> Option<&[Point]> {
        match self.state.get(w)? {
            VehicleState::ToTask { path, .. } | VehicleState::Home { path } => Some(path),
            _ => None,
        }
    }

    fn conflicts(&self, v: usize, path: &[Point]) -> bool {
        (0..self.state.len())
            .filter(|&w| w != v)
            .filter_map(|w| self.occupied(w))
            .any(|other| paths_distance(path, other) < self.separation_m)
    }

    /// Whether vehicle `v`, waiting at node `at` (or where it last reported),
    /// hovers within `separation_m` of another vehicle's path: holding it there would hold
    /// that vehicle up too, and then both wait until the mission's time is up (layout
    /// 5000000, real processes, 2026-12-17), so it goes home instead.
    fn in_the_way(&self, v: usize, at: usize) -> bool {
        let here = [self.graph.nodes().get(at).map(|n| n.pos), self.positions[v]];
        (0..self.state.len())
            .filter(|&w| w != v)
            .filter_map(|w| self.occupied(w))
            .any(|other| {
                here.iter()
                    .flatten()
                    .any(|p| paths_distance(&[*p], other) < self.separation_m)
            })
    }

    fn leg_of(&self, path: &[Point], to: usize, task: Option<usize>) -> Leg {
        let home = task.is_none();
        Leg {
            task,
            // A vehicle already at its target (home, never sent anywhere) still gets that one
            // point, so the leg exists and ends as legs do.
            waypoints: if path.len() > 1 {
                path[1..].to_vec()
            } else {
                path.to_vec()
            },
            height_m: self.graph.nodes()[to].height_m,
            land_at_end: home && !self.sync_landing,
            hold_at_end: home && self.sync_landing,
        }
    }

    /// Vehicle `v` asks for its next leg.
    pub fn request(&mut self, v: usize) -> Answer {
        let at = match self.state.get(v) {
            Some(VehicleState::At(n)) => *n,
            Some(VehicleState::Finished | VehicleState::Ready) => return Answer::Done,
            // Asking again while flying a leg (a lost answer): repeat it.
            Some(VehicleState::ToTask { task, path }) => {
                return Answer::Fly(self.leg_of(path, *task, Some(*task)))
            }
            Some(VehicleState::Home { path }) => {
                return Answer::Fly(self.leg_of(path, self.starts[v], None))
            }
            Some(VehicleState::Failed) | None => return Answer::Wait,
        };
        if self.open.is_empty() {
            let home = self.starts[v];
            let path = self.graph.path(at, home).to_vec();
            if self.conflicts(v, &path) && !self.in_the_way(v, at) {
                return Answer::Wait;
            }
            let leg = self.leg_of(&path, home, None);
            self.state[v] = VehicleState::Home { path };
            return Answer::Fly(leg);
        }
        let fleet = self.fleet();
        let decision = self
            .alloc
            .assign(&self.graph, &[(v, at)], &self.open, &fleet);
        let Some(task) = decision
            .into_iter()
            .find(|(w, _)| *w == v)
            .and_then(|(_, t)| t)
        else {
            return Answer::Wait;
        };
        let path = self.graph.path(at, task).to_vec();
        if !self.open.contains(&task) {
            return Answer::Wait;
        }
        self.open.retain(|&t| t != task);
        let leg = self.leg_of(&path, task, Some(task));
        self.flown_m[v] += path_length(&path);
        self.state[v] = VehicleState::ToTask { task, path };
        Answer::Fly(leg)
    }

    /// The live vehicles that can still take tasks, for allocators that balance the fleet: at
    /// a node, or flying to a task (free there after the rest of the leg, estimated from the
    /// last reported position).
    fn fleet(&self) -> Vec<FleetVehicle> {
        (0..self.state.len())
            .filter_map(|v| {
                let (node, free_in_m) = match &self.state[v] {
                    VehicleState::At(n) => (*n, 0.0),
                    VehicleState::ToTask { task, path } => {
                        let target = self.graph.nodes()[*task].pos;
                        let left = self.positions[v]
                            .map_or(path_length(path), |p| p.dist(&target))
                            .min(path_length(path));
                        (*task, left)
                    }
                    _ => return None,
                };
                Some(FleetVehicle {
                    vehicle: v,
                    node,
                    free_in_m,
                    flown_m: self.flown_m[v],
                })
            })
            .collect()
    }

    /// Vehicle `v` reached the end of its leg.
    pub fn reached(&mut self, v: usize) {
        match self.state.get(v).cloned() {
            Some(VehicleState::ToTask { task, .. }) => {
                self.done.push(task);
                self.state[v] = VehicleState::At(task);
            }
            Some(VehicleState::Home { .. }) => {
                self.state[v] = if self.sync_landing {
                    VehicleState::Ready
                } else {
                    VehicleState::Finished
                }
            }
            _ => {}
        }
    }

    /// Vehicles flying a leg that have stayed within [`STUCK_WITHIN_M`] of one point for
    /// [`STUCK_FOR_S`] (at `now_s`, seconds, any clock), each with its leg again, routed
    /// from where it is. A vehicle pushed off its path (guidance avoiding a team-mate or a
    /// wall) can end up where the straight line to its next waypoint runs into a wall end:
    /// guidance then hovers there, and a route from the position goes round the corner
    /// (layouts 5000002 and 5000006, real processes, 2026-12-17: 250 s each).
    pub fn reroute_stuck(&mut self, now_s: f64) -> Vec<(usize, Leg)> {
        let mut out = Vec::new();
        for v in 0..self.state.len() {
            let target = match &self.state[v] {
                VehicleState::ToTask { task, .. } => Some((*task, Some(*task))),
                VehicleState::Home { .. } => Some((self.starts[v], None)),
                _ => None,
            };
            let (Some((to, task)), Some(here)) = (target, self.positions[v]) else {
                self.headway[v] = None;
                continue;
            };
            match self.headway[v] {
                Some((p, t)) if p.dist(&here) <= STUCK_WITHIN_M => {
                    if now_s - t < STUCK_FOR_S {
                        continue;
                    }
                }
                _ => {
                    self.headway[v] = Some((here, now_s));
                    continue;
                }
            }
            self.headway[v] = Some((here, now_s));
            let Some(path) = self.graph.route_from(here, to) else {
                continue;
            };
            let leg = self.leg_of(&path, to, task);
            self.state[v] = match task {
                Some(task) => VehicleState::ToTask { task, path },
                None => VehicleState::Home { path },
            };
            out.push((v, leg));
        }
        out
    }

    /// Sends vehicle `w` from where it is to `task` (a task leg: never held, as in
    /// [`Dispatcher::request`]); None when its position is unknown or no clear route exists.
    fn retask(&mut self, w: usize, task: usize) -> Option<Leg> {
        let from = self.positions.get(w).copied().flatten()?;
        let path = self.graph.route_from(from, task)?;
        let leg = self.leg_of(&path, task, Some(task));
        self.flown_m[w] += path_length(&path);
        self.state[w] = VehicleState::ToTask { task, path };
        Some(leg)
    }

    /// Vehicle `v` crashed or went silent. Returns the re-tasked vehicle and its new leg, if
    /// the failure moved one (the failed task outranked a live vehicle's, or nobody else was
    /// left to take it).
    pub fn failed(&mut self, v: usize) -> Option<(usize, Leg)> {
        let lost = self.task_of(v);
        match self.state.get(v) {
            None | Some(VehicleState::Failed) => return None,
            _ => self.state[v] = VehicleState::Failed,
        }
        self.alloc.vehicle_failed(v);
        let lost = lost?;
        // Priority: a task's place in the map's goal list, lower index more urgent.
        let holder = (0..self.state.len())
            .filter_map(|w| self.task_of(w).map(|t| (w, t)))
            .max_by_key(|&(_, t)| t);
        if let Some((w, t)) = holder.filter(|&(_, t)| lost < t) {
            if let Some(leg) = self.retask(w, lost) {
                self.open.push(t);
                self.retasked.push((w, Some(t), lost));
                return Some((w, leg));
            }
        }
        self.open.push(lost);
        self.rescue_open_tasks()
    }

    /// Tasks in the pool that nobody will ask for (every live vehicle is on its way home or
    /// hovering there): the nearest such vehicle goes back for the first. Called after a
    /// failure and periodically, since a refused re-tasking (no route) may succeed
    /// later.
    pub fn rescue_open_tasks(&mut self) -> Option<(usize, Leg)> {
        let lost = *self.open.first()?;
        // Someone still flies tasks or waits at one: they will ask for it.
        let busy = self
            .state
            .iter()
            .any(|s| matches!(s, VehicleState::At(_) | VehicleState::ToTask { .. }));
        if busy {
            return None;
        }
        let target = self.graph.nodes()[lost].pos;
        let mut candidates: Vec<(usize, f64)> = (0..self.state.len())
            .filter(|&w| {
                matches!(
                    self.state[w],
                    VehicleState::Home { .. } | VehicleState::Ready
                )
            })
            .filter_map(|w| self.positions[w].map(|p| (w, p.dist(&target))))
            .collect();
        candidates.sort_by(|a, b| a.1.total_cmp(&b.1));
        for (w, _) in candidates {
            let previous = self.state[w].clone();
            if let Some(leg) = self.retask(w, lost) {
                self.open.retain(|&t| t != lost);
                self.retasked.push((w, None, lost));
                return Some((w, leg));
            }
            self.state[w] = previous;
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::alloc::Matching;
    use team_link::graph::GraphConfig;
    use world::World;

    fn dispatcher() -> Dispatcher {
        with(Box::new(Matching))
    }

    fn with(alloc: Box<dyn Allocator + Send>) -> Dispatcher {
        let w = World::from_file(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("layouts/demonstration.toml"),
        )
        .expect("layout");
        let g = WaypointGraph::from_world(&w, &GraphConfig::default(), 1.5).expect("graph");
        let starts = g.starts();
        Dispatcher::new(g, starts, alloc, 1.0)
    }

    #[test]
    fn every_task_is_done_once_and_both_fly_home() {
        every_task_once(dispatcher());
        // The learned allocator decides per request from the fleet the dispatcher reports.
        every_task_once(with(Box::new(
            crate::gat::Gat::bundled().expect("bundled allocator"),
        )));
    }

    fn every_task_once(mut d: Dispatcher) {
        let mut flown = 0;
        for _ in 0..100 {
            for v in 0..2 {
                if let Answer::Fly(_) = d.request(v) {
                    flown += 1;
                    d.reached(v);
                }
            }
            if d.finished() {
                break;
            }
        }
        assert!(d.finished(), "{d:?}");
        let mut done = d.done().to_vec();
        done.sort_unstable();
        assert_eq!(done, d.graph().tasks());
        assert_eq!(flown, 7 + 2, "seven tasks and two ways home");
        assert_eq!(d.request(0), Answer::Done);
    }

    #[test]
    fn a_failed_vehicles_urgent_task_is_taken_over_once() {
        let mut d = dispatcher();
        let (Answer::Fly(a), Answer::Fly(b)) = (d.request(0), d.request(1)) else {
            panic!("both get a task: {d:?}");
        };
        let (ta, tb) = (a.task.expect("task"), b.task.expect("task"));
        // The vehicle holding the more urgent task (lower index) fails.
        let (failed, other) = if ta < tb { (0, 1) } else { (1, 0) };
        let (urgent, lesser) = (ta.min(tb), ta.max(tb));
        // The other vehicle is half-way along its first segment.
        let own = if other == 0 { &a } else { &b };
        let start = d.graph().nodes()[d.graph().starts()[other]].pos;
        let first = own.waypoints[0];
        let mid = Point::new(
            (start.north_m + first.north_m) / 2.0,
            (start.east_m + first.east_m) / 2.0,
        );
        d.position(other, mid);
        let (w, leg) = d.failed(failed).expect("re-tasked");
        assert_eq!(w, other);
        assert_eq!(leg.task, Some(urgent));
        // The new leg starts from where the vehicle is, on a clear route.
        let route = d.graph().route_from(mid, urgent).expect("route");
        assert_eq!(leg.waypoints, route[1..].to_vec());
        assert_eq!(d.task_of(other), Some(urgent));
        assert!(
            d.open().contains(&lesser),
            "the lesser task is back in the pool"
        );
        // A second report of the same failure changes nothing.
        assert_eq!(d.failed(failed), None);
        assert_eq!(d.retasked.len(), 1);
    }

    #[test]
    fn a_less_urgent_failed_task_just_returns_to_the_pool() {
        let mut d = dispatcher();
        let (Answer::Fly(a), Answer::Fly(b)) = (d.request(0), d.request(1)) else {
            panic!("both get a task");
        };
        let (ta, tb) = (a.task.expect("task"), b.task.expect("task"));
        let failed = if ta > tb { 0 } else { 1 };
        assert_eq!(d.failed(failed), None);
        assert!(d.open().contains(&ta.max(tb)));
        assert!(d.retasked.is_empty());
    }

    #[test]
    fn following_the_plan_a_failed_vehicles_tasks_are_still_done() {
        let w = World::from_file(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("layouts/demonstration.toml"),
        )
        .expect("layout");
        let g = WaypointGraph::from_world(&w, &GraphConfig::default(), 1.5).expect("graph");
        let starts = g.starts();
        let plan = crate::alloc::Planned::new(&g, &starts, &g.tasks()).expect("plan");
        let mut d = Dispatcher::new(g, starts, Box::new(plan), 1.0);
        assert!(matches!(d.request(0), Answer::Fly(_)));
        assert!(matches!(d.request(1), Answer::Fly(_)));
        d.failed(1);
        for _ in 0..50 {
            if let Answer::Fly(_) = d.request(0) {
                d.reached(0);
            }
        }
        assert!(d.finished(), "{d:?}");
        let mut done = d.done().to_vec();
        done.sort_unstable();
        assert_eq!(done, d.graph().tasks());
    }

    #[test]
    fn synchronised_delivery_lands_everyone_only_when_all_are_ready() {
        let mut d = dispatcher().with_sync_landing(true);
        let mut ready = [false; 2];
        for _ in 0..100 {
            for v in 0..2 {
                if let Answer::Fly(leg) = d.request(v) {
                    assert!(!leg.land_at_end, "nobody lands on its own");
                    d.reached(v);
                    if leg.hold_at_end {
                        ready[v] = true;
                        if !ready[1 - v] {
                            assert!(d.landing_due().is_empty(), "the first one waits");
                        }
                    }
                }
            }
            if ready == [true, true] {
                break;
            }
        }
        assert_eq!(d.landing_due(), vec![0, 1]);
        assert!(d.finished());
        assert!(d.landing_due().is_empty(), "commanded once");
    }

    #[test]
    fn a_task_freed_when_the_others_fly_home_is_taken_back() {
        // No separation here: the test is about the pool, not about conflicts.
        let g = dispatcher().graph().clone();
        let starts = g.starts();
        let mut d = Dispatcher::new(g, starts, Box::new(Matching), 0.0);
        // Vehicle 1 takes a task; vehicle 0 does all the others and heads home.
        let Answer::Fly(held) = d.request(1) else {
            panic!("task for 1")
        };
        let held = held.task.expect("task");
        loop {
            match d.request(0) {
                Answer::Fly(leg) if leg.task.is_some() => d.reached(0),
                Answer::Fly(_) => break, // on the way home
                other => panic!("{other:?}"),
            }
        }
        d.position(0, d.graph().nodes()[d.done()[d.done().len() - 1]].pos);
        let (w, leg) = d.failed(1).expect("someone goes back for it");
        assert_eq!((w, leg.task), (0, Some(held)));
        d.reached(0);
        assert!(matches!(d.request(0), Answer::Fly(l) if l.task.is_none()));
        d.reached(0);
        assert!(d.finished());
    }

    #[test]
    fn a_task_leg_is_never_held_and_the_way_home_yields() {
        let mut d = dispatcher();
        // A separation no two paths keep: every path conflicts with every other, and every
        // vehicle is in every other's way.
        d.separation_m = 100.0;
        let (Answer::Fly(a), Answer::Fly(b)) = (d.request(0), d.request(1)) else {
            panic!("both get a task at once: {d:?}");
        };
        assert!(a.task.is_some() && b.task.is_some());
        // Vehicle 0 does every task left while vehicle 1 still flies to its first; then,
        // hovering in vehicle 1's way, it goes home rather than wait.
        d.reached(0);
        let last = loop {
            match d.request(0) {
                Answer::Fly(l) if l.task.is_some() => d.reached(0),
                other => break other,
            }
        };
        assert!(matches!(last, Answer::Fly(l) if l.land_at_end), "{d:?}");
        d.reached(1);
        let VehicleState::At(at1) = d.state[1] else {
            panic!("vehicle 1 waits at its task: {d:?}");
        };
        let path0 = d.occupied(0).expect("vehicle 0 flies home").to_vec();
        let path1 = d.graph.path(at1, d.starts[1]).to_vec();
        let cross = paths_distance(&path1, &path0);
        let clear = paths_distance(&[d.graph.nodes()[at1].pos], &path0);
        assert!(
            cross < clear,
            "the two ways home meet near the starts: {cross} {clear}"
        );
        // The ways home come closer than the separation, but vehicle 1 hovers clear of
        // vehicle 0's: it waits for vehicle 0 to land.
        d.separation_m = (cross + clear) / 2.0;
        assert_eq!(d.request(1), Answer::Wait);
        // Hovering within the separation of vehicle 0's way, it would hold vehicle 0 up
        // while it waits for it: it goes.
        d.separation_m = clear + 0.1;
        assert!(matches!(d.request(1), Answer::Fly(l) if l.land_at_end));
    }

    #[test]
    fn a_vehicle_without_headway_for_20_s_gets_its_leg_again_from_where_it_is() {
        let mut d = dispatcher();
        let (Answer::Fly(a), Answer::Fly(_)) = (d.request(0), d.request(1)) else {
            panic!("both get a task: {d:?}");
        };
        let start0 = d.graph.nodes()[d.starts[0]].pos;
        let start1 = d.graph.nodes()[d.starts[1]].pos;
        // Vehicle 0 hovers at its start; vehicle 1 makes headway (1 m every 10 s).
        for (k, t) in [0.0, 10.0, 19.0].into_iter().enumerate() {
            d.position(0, start0);
            d.position(1, Point::new(start1.north_m + k as f64, start1.east_m));
            assert!(d.reroute_stuck(t).is_empty(), "at {t} s: {d:?}");
        }
        d.position(0, Point::new(start0.north_m + 0.3, start0.east_m));
        d.position(1, Point::new(start1.north_m + 3.0, start1.east_m));
        let again = d.reroute_stuck(20.5);
        assert_eq!(again.len(), 1, "{again:?}");
        let (v, leg) = &again[0];
        assert_eq!((*v, leg.task), (0, a.task), "the same task, vehicle 0 only");
        assert_eq!(leg.waypoints.last(), a.waypoints.last());
        // Counted afresh from the new leg: not again at once.
        assert!(d.reroute_stuck(21.0).is_empty());
        // Waiting or done, nobody is stuck.
        d.reached(0);
        d.position(0, start0);
        assert!(d.reroute_stuck(60.0).iter().all(|(v, _)| *v != 0));
    }

    #[test]
    fn crossing_paths_are_not_issued_together() {
        let a = [Point::new(0.0, 0.0), Point::new(4.0, 4.0)];
        let b = [Point::new(0.0, 4.0), Point::new(4.0, 0.0)];
        assert_eq!(paths_distance(&a, &b), 0.0);
        let c = [Point::new(0.0, 6.0), Point::new(4.0, 6.0)];
        assert!((paths_distance(&a, &c) - 2.0).abs() < 1e-9);
    }
}
