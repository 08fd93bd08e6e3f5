//! The validation protocol (SAR paper §8.1.1, REFERENCE.md section 4): `runs` runs through the
//! validation arena's goals in map order (odd runs in reverse), each run with its own sensor
//! seed, counting goals reached, collisions and timeouts. Every run takes off from the map's
//! first start.
//!
//! After a collision or a timeout the run goes on from the map's start nearest the failed goal
//! (a fresh take-off), so one failure costs one goal, not the rest of the run.
//!
//! Each goal is flown as the flight process's mission flies it (`flight::mission`): where the
//! previous goal (or the start) cannot see it, through the corners of the map's waypoint
//! graph, each passed within [`flight::mission::VIA_PASS_M`]. Every corner gets the
//! environment's step budget; the attempt counts once, at the goal.

use crate::env::{EnvConfig, EnvError, TrainEnv};
use crate::reward::Outcome;
use policy::Guidance;
use world::World;

/// The score of one guidance on the protocol.
#[derive(Debug, Clone, PartialEq)]
pub struct Score {
    /// Goal attempts.
    pub attempts: u32,
    /// Goals reached.
    pub goals: u32,
    /// Attempts that ended in a collision.
    pub collisions: u32,
    /// Attempts that ran out of time.
    pub timeouts: u32,
    /// Mean simulated time to a reached goal, seconds.
    pub mean_goal_time_s: f64,
    /// Failed attempts: (run seed, goal name, outcome).
    pub failures: Vec<(u64, String, Outcome)>,
    /// Shortest scan return from the vehicle's centre over every attempt, metres (the flight
    /// summary's minimum clearance; infinite before any attempt).
    pub min_clearance_m: f32,
    /// The same per goal (over its attempts in every run), by goal name.
    pub clearance_by_goal_m: std::collections::BTreeMap<String, f32>,
}

impl Default for Score {
    fn default() -> Self {
        Self {
            attempts: 0,
            goals: 0,
            collisions: 0,
            timeouts: 0,
            mean_goal_time_s: 0.0,
            failures: Vec::new(),
            min_clearance_m: f32::INFINITY,
            clearance_by_goal_m: Default::default(),
        }
    }
}

impl Score {
    /// Better on the protocol: within the collision limit (at most 2, with at least
    /// one goal) before not, then more goals, then fewer collisions, then faster.
    pub fn better_than(&self, other: &Score) -> bool {
        let key = |s: &Score| {
            (
                s.collisions <= 2 && s.goals > 0,
                s.goals,
                std::cmp::Reverse(s.collisions),
            )
        };
        key(self) > key(other)
            || (key(self) == key(other) && self.mean_goal_time_s < other.mean_goal_time_s)
    }

    /// Adds `o`'s attempts, outcomes and failures to this score.
    pub fn merge(&mut self, o: &Score) {
        let total_t =
            self.mean_goal_time_s * f64::from(self.goals) + o.mean_goal_time_s * f64::from(o.goals);
        self.attempts += o.attempts;
        self.goals += o.goals;
        self.collisions += o.collisions;
        self.timeouts += o.timeouts;
        self.failures.extend(o.failures.iter().cloned());
        self.min_clearance_m = self.min_clearance_m.min(o.min_clearance_m);
        for (goal, c) in &o.clearance_by_goal_m {
            let e = self
                .clearance_by_goal_m
                .entry(goal.clone())
                .or_insert(f32::INFINITY);
            *e = e.min(*c);
        }
        self.mean_goal_time_s = if self.goals > 0 {
            total_t / f64::from(self.goals)
        } else {
            0.0
        };
    }
}

impl std::fmt::Display for Score {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}/{} goals, {} collisions, {} timeouts, {:.1} s mean per goal, min clearance {:.2} m",
            self.goals,
            self.attempts,
            self.collisions,
            self.timeouts,
            self.mean_goal_time_s,
            self.min_clearance_m
        )
    }
}

/// A map's goals as a route (names and local NED positions), in map order or reversed.
pub fn route(world: &World, reverse: bool) -> Vec<(&str, [f32; 3])> {
    let mut goals: Vec<(&str, [f32; 3])> = world
        .goals
        .iter()
        .map(|g| {
            let p = g.pos_ned_m.cast::<f32>();
            (g.name.as_str(), [p.x, p.y, p.z])
        })
        .collect();
    if reverse {
        goals.reverse();
    }
    goals
}

/// A route's goals, each preceded by the corners of the map's roadmap that a routed mission
/// passes on its way there (as [`run_once`] flies them; none where the map has no graph):
/// training on these flies the legs that a mission flies.
pub fn routed(world: &World, reverse: bool, takeoff_height_m: f32) -> Vec<[f32; 3]> {
    let graph = flight::mission::graph_of(world, takeoff_height_m);
    // Every route takes off from start 0.
    let mut from = Some(flight::mission::start_node(world, 0));
    let mut out = Vec::new();
    for (name, goal) in route(world, reverse) {
        let (corners, node) =
            flight::mission::vias_to_goal(graph.as_ref(), world, from, name, goal[2]);
        out.extend(corners);
        out.push(goal);
        from = node;
    }
    out
}

/// Index of the start pose nearest `goal` (north, east).
fn nearest_start(world: &World, n: f64, e: f64) -> usize {
    world
        .starts
        .iter()
        .enumerate()
        .min_by(|a, b| {
            let da = (a.1.north_m - n).hypot(a.1.east_m - e);
            let db = (b.1.north_m - n).hypot(b.1.east_m - e);
            da.total_cmp(&db)
        })
        .map_or(0, |(i, _)| i)
}

/// One run: every goal of `world` (reversed when `reverse`), sensors seeded by `seed`.
///
/// # Errors
/// [`EnvError`] when the simulation refuses a start.
pub fn run_once(
    world: &World,
    config: EnvConfig,
    guidance: &mut dyn Guidance,
    seed: u64,
    reverse: bool,
) -> Result<Score, EnvError> {
    let goals = route(world, reverse);
    let mut score = Score::default();
    let mut total_t = 0.0;
    let mut env = TrainEnv::new(world.clone(), 0, config, seed)?;
    let mut restarts = 0u64;
    let graph = flight::mission::graph_of(world, config.takeoff_height_m);
    let mut from = Some(flight::mission::start_node(world, 0));
    for (name, goal) in goals {
        score.attempts += 1;
        let (vias, node) =
            flight::mission::vias_to_goal(graph.as_ref(), world, from, name, goal[2]);
        let mut legs = vias.iter().copied().chain(std::iter::once(goal));
        let mut target = legs.next().unwrap_or(goal);
        let mut is_via = !vias.is_empty();
        env.set_goal(target);
        let mut steps = 0u32;
        let mut clearance = env.observation().nearest().1;
        let outcome = loop {
            let a = guidance.decide(env.observation());
            steps += 1;
            let out = env.step(a).outcome;
            clearance = clearance.min(env.observation().nearest().1);
            let passed = is_via
                && (out == Some(Outcome::GoalReached)
                    || env.observation().goal_range_m() < flight::mission::VIA_PASS_M);
            if passed && out != Some(Outcome::Collision) {
                if let Some(next) = legs.next() {
                    target = next;
                    is_via = target != goal;
                    env.set_goal(target);
                    continue;
                }
            }
            if let Some(o) = out {
                break o;
            }
        };
        score.min_clearance_m = score.min_clearance_m.min(clearance);
        let e = score
            .clearance_by_goal_m
            .entry(name.to_string())
            .or_insert(f32::INFINITY);
        *e = e.min(clearance);
        match outcome {
            Outcome::GoalReached => {
                score.goals += 1;
                total_t += f64::from(steps) / config.decision_hz;
                from = node;
            }
            Outcome::Collision | Outcome::Timeout => {
                if outcome == Outcome::Collision {
                    score.collisions += 1;
                } else {
                    score.timeouts += 1;
                }
                score.failures.push((seed, name.to_string(), outcome));
                restarts += 1;
                let s = nearest_start(world, f64::from(goal[0]), f64::from(goal[1]));
                env = TrainEnv::new(world.clone(), s, config, seed ^ (restarts << 32))?;
                from = Some(flight::mission::start_node(world, s));
            }
        }
    }
    score.mean_goal_time_s = if score.goals > 0 {
        total_t / f64::from(score.goals)
    } else {
        0.0
    };
    Ok(score)
}

/// The whole protocol: `runs` runs (seeds `1..=runs`, odd runs reversed) over `threads`
/// threads, each thread with its own guidance from `make`.
///
/// # Errors
/// The first [`EnvError`] of any run.
pub fn protocol<G, F>(
    world: &World,
    config: EnvConfig,
    runs: u32,
    threads: usize,
    make: F,
) -> Result<Score, EnvError>
where
    G: Guidance,
    F: Fn() -> G + Sync,
{
    let threads = threads.clamp(1, runs.max(1) as usize);
    let results: Vec<Result<Score, EnvError>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                let make = &make;
                s.spawn(move || {
                    let mut g = make();
                    let mut total = Score::default();
                    for run in (1..=runs).filter(|r| (*r as usize) % threads == t) {
                        let sc = run_once(world, config, &mut g, u64::from(run), run % 2 == 0)?;
                        total.merge(&sc);
                    }
                    Ok(total)
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
            .collect()
    });
    let mut total = Score::default();
    for r in results {
        total.merge(&r?);
    }
    Ok(total)
}
