//! One policy copied to a team (the swarm paper's test, REFERENCE.md section 7), in lockstep:
//! every vehicle of a generated task layout (`team::layout`) flies the same guidance in its own
//! [`TrainEnv`], and sees the others as moving obstacles: their boxes in its world (so its
//! sensors see them and touching one is a crash) and their states in its observation (as
//! team-mates' broadcasts would give them). The tasks come from the team layer's own
//! [`Dispatcher`] (its allocator, its legs through the waypoint graph, its re-tasking after a
//! failure: the vehicle holding the lowest-priority task takes over a failed vehicle's more
//! urgent one), and each leg is flown as the flight process's mission flies a leg; after its
//! tasks a vehicle flies home and lands, and leaves the others' worlds.
//!
//! In a failure episode one vehicle still flying to its task drops out at a drawn time; it
//! leaves the others' worlds and the dispatcher is told, as the allocation server is when a
//! vehicle goes silent. A collision is a failure too. Task priority is the map's goal order.
//!
//! What is not modelled: the team-mates' boxes stand still during each 0.1 s decision step
//! (they move up to 10 cm between updates), and the states the observation gets are the
//! simulator's truth, not the team-mates' estimates.

use crate::env::{EnvConfig, EnvError, TrainEnv};
use crate::reward::Outcome;
use policy::obs::MoverNed;
use policy::Guidance;
use team::dispatch::{Answer, Dispatcher, Leg};
use team_link::graph::{GraphConfig, WaypointGraph};
use world::rng::Rng;

/// Why an episode could not be flown.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TeamCopyError {
    /// The layout could not be made.
    #[error("layout: {0}")]
    Layout(#[from] team::layout::LayoutError),
    /// The layout's waypoint graph could not be built.
    #[error("waypoint graph: {0}")]
    Graph(#[from] team_link::graph::GraphError),
    /// A vehicle's environment refused its start.
    #[error(transparent)]
    Env(#[from] EnvError),
}

/// How the episodes are flown.
#[derive(Debug, Clone, Copy)]
pub struct TeamCopyConfig {
    /// Vehicles (and tasks) per layout.
    pub vehicles: usize,
    /// Simulated time an episode may take, seconds.
    pub max_s: f64,
    /// A failure happens at a time drawn in this range, seconds after the start.
    pub fail_between_s: (f64, f64),
    /// The dispatcher's separation, metres (`team server`'s is 1 m: a way home that passes
    /// that close to another vehicle's active leg waits; legs to tasks never do). 0: every
    /// leg goes at once, and only the guidance keeps the vehicles apart, as in the swarm paper.
    pub separation_m: f64,
}

impl Default for TeamCopyConfig {
    fn default() -> Self {
        Self {
            vehicles: 3,
            max_s: 120.0,
            fail_between_s: (3.0, 12.0),
            separation_m: 1.0,
        }
    }
}

/// What one episode gave.
#[derive(Debug, Clone, PartialEq)]
pub struct TeamEpisode {
    /// Layout seed.
    pub seed: u64,
    /// The vehicle that failed and when (seconds), in a failure episode where one was still
    /// flying to its task at the drawn time.
    pub failed: Option<(usize, f64)>,
    /// The most urgent task (the map's first goal) was reached.
    pub priority_reached: bool,
    /// Every task was reached.
    pub all_reached: bool,
    /// Tasks reached.
    pub tasks_reached: usize,
    /// Vehicles that crashed (into a wall or a team-mate).
    pub collisions: usize,
    /// Each crash: vehicle, time (s), and the distance to the nearest team-mate's centre then
    /// (metres; infinite alone), which tells a team-mate from a wall.
    pub crashes: Vec<(usize, f64, f32)>,
    /// Re-taskings the dispatcher made.
    pub retasked: usize,
    /// Each vehicle's true track, local NED, one point per decision while it is in the world.
    pub tracks: Vec<Vec<[f32; 3]>>,
    /// Simulated time when the last task was reached or the episode ended, seconds.
    pub time_s: f64,
}

/// One vehicle's progress through its legs.
struct Member {
    env: TrainEnv,
    /// Waypoints of the current leg still to reach (local NED), the leg's end last.
    legs: Vec<[f32; 3]>,
    /// The current leg's task, if it flies to one.
    task: Option<usize>,
    /// Alive and still taking legs.
    active: bool,
    /// Crashed, failed or landed: out of the world.
    gone: bool,
}

/// The waypoints of `leg`, local NED, at its height.
fn waypoints(leg: &Leg) -> Vec<[f32; 3]> {
    leg.waypoints
        .iter()
        .map(|p| [p.north_m as f32, p.east_m as f32, -(leg.height_m as f32)])
        .collect()
}

impl Member {
    /// Takes `answer`: a leg is flown (to a task, or home to land), waiting hovers and asks
    /// again next step, done hovers where it is.
    fn take(&mut self, answer: Answer) {
        match answer {
            Answer::Fly(leg) => {
                self.task = leg.task;
                self.legs = waypoints(&leg);
                self.legs.reverse();
                if let Some(&t) = self.legs.last() {
                    self.env.set_goal(t);
                }
            }
            Answer::Done => {
                self.active = false;
                self.legs.clear();
                self.task = None;
            }
            Answer::Wait => {}
        }
    }
}

/// The layout of episode `seed`: `vehicles` start poses and as many tasks.
///
/// # Errors
/// [`TeamCopyError::Layout`] for a team size the layouts do not hold.
pub fn layout(seed: u64, vehicles: usize) -> Result<world::World, TeamCopyError> {
    Ok(team::layout::generate(seed, vehicles, vehicles)?)
}

/// Flies one episode on layout `seed` with copies of the guidance `make` gives; `fail` asks for
/// a vehicle failure.
///
/// # Errors
/// [`TeamCopyError`] when the layout, its graph or a start is refused.
pub fn episode<G: Guidance>(
    seed: u64,
    env: EnvConfig,
    cfg: TeamCopyConfig,
    fail: bool,
    make: &dyn Fn() -> G,
) -> Result<TeamEpisode, TeamCopyError> {
    let world = layout(seed, cfg.vehicles)?;
    let graph = WaypointGraph::from_world(
        &world,
        &GraphConfig::default(),
        f64::from(env.takeoff_height_m),
    )?;
    let starts = graph.starts();
    let tasks = graph.tasks();
    // Priority: a task's place in the map's goal list, the lowest node most urgent (as the
    // dispatcher ranks them).
    let priority = tasks.iter().min().copied();
    // As `team server` does by default: the exact solver's plan.
    let alloc: Box<dyn team::alloc::Allocator + Send> =
        match team::alloc::Planned::new(&graph, &starts, &tasks) {
            Ok(p) => Box::new(p),
            Err(_) => Box::new(team::alloc::Matching),
        };
    let mut dispatcher = Dispatcher::new(graph, starts, alloc, cfg.separation_m);
    // The environments' own movers stay off: the team-mates are the moving obstacles.
    let env = EnvConfig {
        moving_obstacles: 0,
        ..env
    };
    let mut members = Vec::with_capacity(cfg.vehicles);
    for v in 0..cfg.vehicles {
        members.push(Member {
            env: TrainEnv::new(world.clone(), v, env, seed ^ ((v as u64 + 1) << 40))?,
            legs: Vec::new(),
            task: None,
            active: true,
            gone: false,
        });
    }
    let mut guidance: Vec<G> = (0..cfg.vehicles).map(|_| make()).collect();
    let mut rng = Rng::new(seed ^ 0x7EA3_C0B1);
    let fail_at_s = rng.uniform(cfg.fail_between_s.0, cfg.fail_between_s.1);
    let fail_pick = rng.next_u64();
    let dt = 1.0 / env.decision_hz;
    let steps = (cfg.max_s / dt).ceil() as u64;
    let mut failed = None;
    let mut collisions = 0;
    let mut crashes = Vec::new();
    let mut tracks = vec![Vec::new(); cfg.vehicles];
    let mut mates: Vec<MoverNed> = Vec::with_capacity(cfg.vehicles);
    let mut states: Vec<Option<MoverNed>> = vec![None; cfg.vehicles];
    let mut last_done_s = 0.0;
    let mut t_s = 0.0;
    for (v, m) in members.iter_mut().enumerate() {
        let a = dispatcher.request(v);
        m.take(a);
    }
    for step in 0..steps {
        t_s = step as f64 * dt;
        if fail && failed.is_none() && t_s >= fail_at_s {
            let flying: Vec<usize> = (0..cfg.vehicles)
                .filter(|&v| !members[v].gone && members[v].task.is_some())
                .collect();
            if !flying.is_empty() {
                let v = flying[(fail_pick % flying.len() as u64) as usize];
                members[v].gone = true;
                members[v].active = false;
                failed = Some((v, t_s));
                if let Some((w, leg)) = dispatcher.failed(v) {
                    members[w].active = true;
                    members[w].take(Answer::Fly(leg));
                }
            }
        }
        for (v, m) in members.iter().enumerate() {
            states[v] = (!m.gone).then(|| m.env.true_state());
            if let Some(s) = &states[v] {
                tracks[v].push(s.pos_ned_m);
            }
            // What each vehicle reports to the server (LOCAL_POSITION_NED) for re-tasking.
            if let Some(s) = &states[v] {
                let p = s.pos_ned_m.map(f64::from);
                dispatcher.position(v, team_link::graph::Point::new(p[0], p[1]));
            }
        }
        // As the server does on every pass: tasks nobody will ask for go to a vehicle on its
        // way home.
        if let Some((w, leg)) = dispatcher.rescue_open_tasks() {
            members[w].active = true;
            members[w].take(Answer::Fly(leg));
        }
        // ... and a vehicle stuck on its leg gets it again, from where it is.
        for (w, leg) in dispatcher.reroute_stuck(t_s) {
            members[w].take(Answer::Fly(leg));
        }
        for v in 0..cfg.vehicles {
            if members[v].gone {
                continue;
            }
            mates.clear();
            mates.extend(
                states
                    .iter()
                    .enumerate()
                    .filter(|(w, _)| *w != v)
                    .filter_map(|(_, s)| *s),
            );
            let m = &mut members[v];
            m.env.set_team_mates(&mates);
            if !m.active || m.legs.is_empty() {
                // Waiting for a leg, or done: hovering where it is.
                if m.active {
                    m.take(dispatcher.request(v));
                }
                continue;
            }
            let a = guidance[v].decide(m.env.observation());
            let out = m.env.step(a).outcome;
            if out == Some(Outcome::Collision) {
                collisions += 1;
                let me = m.env.true_state().pos_ned_m;
                let nearest = mates
                    .iter()
                    .map(|o| {
                        let d: f32 = (0..3).map(|k| (o.pos_ned_m[k] - me[k]).powi(2)).sum();
                        d.sqrt()
                    })
                    .fold(f32::INFINITY, f32::min);
                crashes.push((v, t_s, nearest));
                m.gone = true;
                m.active = false;
                states[v] = None;
                if let Some((w, leg)) = dispatcher.failed(v) {
                    members[w].active = true;
                    members[w].take(Answer::Fly(leg));
                }
                continue;
            }
            let last = m.legs.len() == 1;
            let passed = if last {
                out == Some(Outcome::GoalReached)
            } else {
                out == Some(Outcome::GoalReached)
                    || m.env.observation().goal_range_m() < flight::mission::VIA_PASS_M
            };
            if passed {
                m.legs.pop();
                if let Some(&t) = m.legs.last() {
                    m.env.set_goal(t);
                } else {
                    dispatcher.reached(v);
                    if m.task.take().is_some() {
                        last_done_s = t_s + dt;
                        m.take(dispatcher.request(v));
                    } else {
                        // Home: it lands at its start, under the others' flight height, and
                        // leaves their worlds.
                        m.active = false;
                        m.gone = true;
                        states[v] = None;
                    }
                }
            } else if out == Some(Outcome::Timeout) {
                // The per-goal step budget is the training episode's; here only the episode's
                // time limit counts: go on towards the same point.
                if let Some(&t) = m.legs.last() {
                    m.env.set_goal(t);
                }
            }
        }
        let done = dispatcher.done();
        if done.len() == tasks.len() || members.iter().all(|m| !m.active || m.gone) {
            break;
        }
    }
    let done = dispatcher.done();
    Ok(TeamEpisode {
        seed,
        failed,
        priority_reached: priority.is_some_and(|p| done.contains(&p)),
        all_reached: done.len() == tasks.len(),
        tasks_reached: done.len(),
        collisions,
        crashes,
        retasked: dispatcher.retasked.len(),
        tracks,
        time_s: if done.len() == tasks.len() {
            last_done_s
        } else {
            t_s
        },
    })
}

/// Totals over episodes.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TeamScore {
    /// Episodes flown.
    pub episodes: usize,
    /// Of which a vehicle failed.
    pub with_failure: usize,
    /// Episodes whose most urgent task was reached.
    pub priority_reached: usize,
    /// Episodes whose tasks were all reached.
    pub all_reached: usize,
    /// The same two among the failure episodes.
    pub priority_reached_with_failure: usize,
    /// Every task reached in a failure episode (by the survivors).
    pub all_reached_with_failure: usize,
    /// Crashed vehicles in all.
    pub collisions: usize,
    /// Mean time of the episodes whose tasks were all reached, seconds.
    pub mean_all_time_s: f64,
}

impl TeamScore {
    /// Sums `episodes`.
    pub fn of(episodes: &[TeamEpisode]) -> Self {
        let mut s = Self {
            episodes: episodes.len(),
            ..Self::default()
        };
        let mut t = 0.0;
        for e in episodes {
            let f = e.failed.is_some();
            s.with_failure += usize::from(f);
            s.priority_reached += usize::from(e.priority_reached);
            s.all_reached += usize::from(e.all_reached);
            s.priority_reached_with_failure += usize::from(f && e.priority_reached);
            s.all_reached_with_failure += usize::from(f && e.all_reached);
            s.collisions += e.collisions;
            if e.all_reached {
                t += e.time_s;
            }
        }
        s.mean_all_time_s = if s.all_reached > 0 {
            t / s.all_reached as f64
        } else {
            0.0
        };
        s
    }
}

impl std::fmt::Display for TeamScore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let pct = |n: usize, d: usize| {
            if d > 0 {
                100.0 * n as f64 / d as f64
            } else {
                0.0
            }
        };
        write!(
            f,
            "{} episodes ({} with a failure): priority task {}/{} ({:.1} %), all tasks {}/{} \
             ({:.1} %); with a failure: priority {}/{}, all {}/{}; {} crashed vehicles; \
             {:.1} s mean to all tasks",
            self.episodes,
            self.with_failure,
            self.priority_reached,
            self.episodes,
            pct(self.priority_reached, self.episodes),
            self.all_reached,
            self.episodes,
            pct(self.all_reached, self.episodes),
            self.priority_reached_with_failure,
            self.with_failure,
            self.all_reached_with_failure,
            self.with_failure,
            self.collisions,
            self.mean_all_time_s
        )
    }
}

/// `episodes` episodes on layouts `seed..seed + episodes`, a failure in every second one
/// (odd offsets), over `threads` threads each with its own guidance copies from `make`; a
/// progress bar on stderr when `progress`.
///
/// # Errors
/// The first [`TeamCopyError`].
pub fn evaluate<G, F>(
    seed: u64,
    episodes: u64,
    env: EnvConfig,
    cfg: TeamCopyConfig,
    threads: usize,
    make: F,
    progress: bool,
) -> Result<Vec<TeamEpisode>, TeamCopyError>
where
    G: Guidance,
    F: Fn() -> G + Sync,
{
    let threads = threads.clamp(1, episodes.max(1) as usize);
    let bar = if progress {
        indicatif::ProgressBar::new(episodes)
    } else {
        indicatif::ProgressBar::hidden()
    };
    let results: Vec<Result<Vec<TeamEpisode>, TeamCopyError>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                let (make, bar) = (&make, &bar);
                s.spawn(move || {
                    let mut out = Vec::new();
                    for k in (0..episodes).filter(|k| (*k as usize) % threads == t) {
                        out.push(episode(seed + k, env, cfg, k % 2 == 1, make)?);
                        bar.inc(1);
                    }
                    Ok(out)
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
            .collect()
    });
    bar.finish_and_clear();
    let mut all = Vec::new();
    for r in results {
        all.extend(r?);
    }
    all.sort_by_key(|e| e.seed);
    Ok(all)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reward::RewardKind;

    fn env() -> EnvConfig {
        let flight = flight::config::Config::bundled().expect("config");
        let mut c = crate::trainer::TrainConfig::from_file(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/train.toml"),
        )
        .expect("config")
        .env_config(&flight);
        c.reward = RewardKind::Distance { per_metre: 0.0 };
        c
    }

    #[test]
    fn a_team_flies_its_tasks_and_a_failure_is_taken_over() {
        let flight = flight::config::Config::bundled().expect("config");
        let params = crate::trainer::apf_params(&flight);
        let make = || policy::apf::ApfGuidance { params };
        let cfg = TeamCopyConfig::default();
        let calm = episode(5_000_000, env(), cfg, false, &make).expect("episode");
        assert_eq!(calm.failed, None);
        assert!(calm.all_reached && calm.priority_reached, "{calm:?}");
        assert_eq!(calm.tracks.len(), 3);
        assert!(calm.tracks.iter().all(|t| t.len() > 10));
        let hurt = episode(5_000_001, env(), cfg, true, &make).expect("episode");
        let (v, at) = hurt.failed.expect("a vehicle failed");
        assert!((3.0..=12.0).contains(&at) && v < 3, "{hurt:?}");
        // The failed vehicle leaves the world: its track ends then.
        assert!(hurt.tracks[v].len() as f64 <= at * 10.0 + 1.5, "{hurt:?}");
        // The failed vehicle's urgent task is taken over and reached. (Not every task: here
        // the two survivors meet face to face on the way to the last and stall.)
        assert!(hurt.retasked >= 1 && hurt.priority_reached, "{hurt:?}");
        // On another layout the re-tasked survivors reach every task, the failed one's too.
        let taken = episode(5_000_005, env(), cfg, true, &make).expect("episode");
        assert!(taken.failed.is_some() && taken.retasked >= 1, "{taken:?}");
        assert!(taken.all_reached, "{taken:?}");
        let again = episode(5_000_001, env(), cfg, true, &make).expect("episode");
        assert_eq!(hurt, again, "an episode repeats from its seed");
    }
}
