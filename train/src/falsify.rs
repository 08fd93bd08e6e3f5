//! The falsifier: a search, in lockstep, for the arena, goals and vehicle where a guidance and
//! the safety layer together collide (`sar falsify`, docs/safety.md).
//!
//! Each candidate is a corridor with one feature between two goals, flown there and back by
//! a drawn vehicle: a beam across it, a platform's edge, a barrier to fly over, a shelf
//! hanging from a wall, a pillar near a wall, a stub wall with the goal behind it, a table.
//! Its parameters (feature size and place, the goals' heights relative to it, corridor
//! width, a ceiling, the autopilot's latency, lag and tracking error) reach beyond
//! `world::arena`'s ranges. Random draws seed the search; then the cross-entropy method fits
//! a distribution to the candidates of smallest clearance and draws from it, so the search
//! pushes towards contact. Every collision found is kept as a map file (the feature and
//! nothing else) with the vehicle in its header, to become a regression case.

use crate::env::{EnvConfig, EnvError, TrainEnv, Variation};
use crate::reward::Outcome;
use policy::Guidance;
use std::fmt::Write as _;
use world::map::{BoxKind, Goal, MapBox, StartPose};
use world::rng::Rng;
use world::World;

/// Features a candidate can hold.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Feature {
    /// A beam across the corridor, flown under or over.
    Beam,
    /// A raised floor from the feature on, climbed onto and descended from.
    PlatformEdge,
    /// A wall across from the floor to part height, flown over.
    Barrier,
    /// A shelf hanging from one wall over part of the width.
    Shelf,
    /// A pillar near one wall (or on the line).
    PillarNearWall,
    /// A stub wall from one side, the far goal behind it.
    GoalBehindWall,
    /// A table top on legs across the middle.
    Table,
}

/// Every feature, in the order the search's categorical distribution holds them.
pub const FEATURES: [Feature; 7] = [
    Feature::Beam,
    Feature::PlatformEdge,
    Feature::Barrier,
    Feature::Shelf,
    Feature::PillarNearWall,
    Feature::GoalBehindWall,
    Feature::Table,
];

impl Feature {
    /// Name in reports and file names.
    pub fn name(self) -> &'static str {
        match self {
            Self::Beam => "beam",
            Self::PlatformEdge => "platform_edge",
            Self::Barrier => "barrier",
            Self::Shelf => "shelf",
            Self::PillarNearWall => "pillar_near_wall",
            Self::GoalBehindWall => "goal_behind_wall",
            Self::Table => "table",
        }
    }
}

/// Continuous parameters of a candidate, each in [0, 1].
const PARAMS: usize = 11;

/// One candidate: a feature and its parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Candidate {
    /// The feature.
    pub feature: Feature,
    /// Parameters in [0, 1]: width, place, goal heights, two feature sizes, lateral offset,
    /// latency, tracking error, lag, ceiling.
    pub u: [f64; PARAMS],
}

/// The vehicle a candidate flies.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleDraw {
    /// Latency of the demand, seconds.
    pub delay_s: f64,
    /// Velocity-tracking error, m/s.
    pub tracking_m_s: f64,
    /// Velocity lag, seconds.
    pub lag_s: f64,
}

impl VehicleDraw {
    /// The vehicle model with these values, sensors seeded by `seed`.
    pub fn variation(&self, seed: u64) -> Variation {
        let mut v = Variation::nominal(seed);
        v.vehicle.command_delay_s = self.delay_s;
        v.vehicle.hold_noise_m_s = self.tracking_m_s;
        v.vehicle.hold_noise_seed = seed ^ 0x5EED;
        v.vehicle.velocity_tau_s = self.lag_s;
        v
    }

    /// As the header line of a regression map says it.
    pub fn header(&self) -> String {
        format!(
            "# falsify: delay_s={:.3} tracking_m_s={:.3} lag_s={:.3}",
            self.delay_s, self.tracking_m_s, self.lag_s
        )
    }

    /// From a regression map's header line, if it has one.
    pub fn from_header(text: &str) -> Option<Self> {
        let line = text.lines().find_map(|l| l.strip_prefix("# falsify:"))?;
        let mut d = Self {
            delay_s: 0.0,
            tracking_m_s: 0.0,
            lag_s: 0.4,
        };
        for kv in line.split_whitespace() {
            let (k, v) = kv.split_once('=')?;
            let v: f64 = v.parse().ok().filter(|v: &f64| v.is_finite())?;
            match k {
                "delay_s" => d.delay_s = v.clamp(0.0, 0.5),
                "tracking_m_s" => d.tracking_m_s = v.clamp(0.0, 1.0),
                "lag_s" => d.lag_s = v.clamp(0.05, 2.0),
                _ => return None,
            }
        }
        Some(d)
    }
}

fn lerp(u: f64, lo: f64, hi: f64) -> f64 {
    lo + u.clamp(0.0, 1.0) * (hi - lo)
}

fn wall_box(name: &str, kind: BoxKind, min: [f64; 3], max: [f64; 3]) -> MapBox {
    MapBox {
        name: name.into(),
        kind,
        min_m: min,
        max_m: max,
    }
}

impl Candidate {
    /// A uniform draw.
    pub fn random(rng: &mut Rng) -> Self {
        let k = (rng.uniform(0.0, FEATURES.len() as f64) as usize).min(FEATURES.len() - 1);
        let mut u = [0.0; PARAMS];
        for x in &mut u {
            *x = rng.uniform(0.0, 1.0);
        }
        Self {
            feature: FEATURES[k],
            u,
        }
    }

    /// The vehicle it flies: anywhere in the envelope the safety filter is set for. Its
    /// `reaction_s` (1.0 s) covers the latency and the lag together (PX4 SIH: 0.2 s and
    /// about 0.4 s, docs/px4.md); the tracking error reaches 0.3 m/s per axis (the stand-in
    /// matches PX4 SIH's square at 0.25). A slower autopilot, or a disturbance near the
    /// vehicle's top speed, is outside what any setting of the filter can answer for: the
    /// command has no authority left (docs/safety.md).
    pub fn vehicle(&self) -> VehicleDraw {
        // Rounded as the map's header writes them, so that what is flown is what the file
        // says (as the world goes through the map format): at full precision a tracking
        // error 0.0004 m/s off its header flew another episode, and most collisions the
        // search found did not replay from their files.
        let mm = |x: f64| (x * 1000.0).round() / 1000.0;
        VehicleDraw {
            delay_s: mm(lerp(self.u[7], 0.0, 0.3)),
            tracking_m_s: mm(lerp(self.u[8], 0.0, 0.3)),
            lag_s: mm(lerp(self.u[9], 0.3, 0.7)),
        }
    }

    /// The arena: a corridor 10 m long with the feature, a pad at its south end, goal `a`
    /// before the feature and `b` beyond it. None where the draw leaves no valid map.
    pub fn world(&self, name: &str) -> Option<World> {
        const L: f64 = 10.0;
        const T: f64 = 0.1;
        let u = &self.u;
        let w = lerp(u[0], 1.6, 3.0);
        let x = lerp(u[1], 3.5, 6.5);
        let mut ha = lerp(u[2], 0.6, 2.0);
        let mut hb = lerp(u[3], 0.6, 2.0);
        let ceiling = (u[10] > 0.5).then(|| lerp((u[10] - 0.5) * 2.0, 2.5, 3.2));
        let top = ceiling.unwrap_or(2.4);
        let side = (u[6] - 0.5) * (w - 1.2);
        let (ya, mut yb) = (w / 2.0 + side, w / 2.0 - side);
        let mut boxes = vec![
            wall_box("wall_south", BoxKind::Wall, [0.0, 0.0, 0.0], [T, w, top]),
            wall_box("wall_north", BoxKind::Wall, [L - T, 0.0, 0.0], [L, w, top]),
            wall_box("wall_west", BoxKind::Wall, [T, 0.0, 0.0], [L - T, T, top]),
            wall_box("wall_east", BoxKind::Wall, [T, w - T, 0.0], [L - T, w, top]),
        ];
        let (inner_w0, inner_w1) = (T, w - T);
        match self.feature {
            Feature::Beam => {
                let b = lerp(u[4], 0.9, 2.0);
                let t = lerp(u[5], 0.1, 0.4);
                boxes.push(wall_box(
                    "beam",
                    BoxKind::Obstacle,
                    [x, inner_w0, b],
                    [x + 0.2, inner_w1, b + t],
                ));
            }
            Feature::PlatformEdge => {
                let t = lerp(u[4], 0.3, 1.2);
                boxes.push(wall_box(
                    "platform",
                    BoxKind::Platform,
                    [x, inner_w0, 0.0],
                    [L - T, inner_w1, t],
                ));
                hb = hb.max(t + lerp(u[5], 0.4, 1.6));
            }
            Feature::Barrier => {
                let t = lerp(u[4], 0.5, 1.5);
                boxes.push(wall_box(
                    "barrier",
                    BoxKind::Wall,
                    [x, inner_w0, 0.0],
                    [x + 0.2, inner_w1, t],
                ));
            }
            Feature::Shelf => {
                let b = lerp(u[4], 0.8, 1.8);
                let reach = lerp(u[5], 0.3, 0.8) * (w - 2.0 * T);
                boxes.push(wall_box(
                    "shelf",
                    BoxKind::Obstacle,
                    [x, inner_w0, b],
                    [x + 1.0, inner_w0 + reach, b + 0.1],
                ));
            }
            Feature::PillarNearWall => {
                // The gap to the west wall from 0.1 m (on the wall) to the corridor's middle.
                let gap = lerp(u[4], 0.0, (w - 2.0 * T - 0.4) / 2.0);
                boxes.push(wall_box(
                    "pillar",
                    BoxKind::Obstacle,
                    [x, inner_w0 + gap, 0.0],
                    [x + 0.4, inner_w0 + gap + 0.4, top],
                ));
            }
            Feature::GoalBehindWall => {
                let reach = lerp(u[4], 0.4, 0.8) * (w - 2.0 * T);
                boxes.push(wall_box(
                    "stub_wall",
                    BoxKind::Wall,
                    [x, inner_w0, 0.0],
                    [x + 0.2, inner_w0 + reach, top],
                ));
                // The far goal right behind the stub.
                yb = inner_w0 + reach / 2.0;
            }
            Feature::Table => {
                let t = lerp(u[4], 0.6, 0.9);
                let len = lerp(u[5], 0.6, 1.6);
                let (y0, y1) = (inner_w0 + 0.3, inner_w1 - 0.3);
                boxes.push(wall_box(
                    "table_top",
                    BoxKind::Obstacle,
                    [x, y0, t - 0.04],
                    [x + len, y1, t],
                ));
                for (k, (lx, ly)) in [
                    (x, y0),
                    (x + len - 0.05, y0),
                    (x, y1 - 0.05),
                    (x + len - 0.05, y1 - 0.05),
                ]
                .into_iter()
                .enumerate()
                {
                    boxes.push(wall_box(
                        &format!("table_leg_{k}"),
                        BoxKind::Obstacle,
                        [lx, ly, 0.0],
                        [lx + 0.05, ly + 0.05, t - 0.04],
                    ));
                }
                ha = ha.min(1.4);
                hb = hb.min(1.4);
            }
        }
        // Goals whose sphere (0.8 m above the feet) stays under the top by the mission's
        // height tolerance (0.25 m) and the filter's margin: a goal nearer than that asks for
        // contact, and nothing on the vehicle looks up to see a ceiling it flies under.
        ha = ha.min(top - 1.15);
        hb = hb.min(top - 1.15);
        let mut world = World {
            name: name.into(),
            floor_height_m: 0.0,
            ceiling_height_m: ceiling,
            boxes,
            goals: Vec::new(),
            starts: Vec::new(),
            movers: Vec::new(),
        };
        world.starts.push(StartPose {
            name: "pad".into(),
            north_m: 1.0,
            east_m: w / 2.0,
            yaw_rad: 0.0,
            up_m: None,
        });
        for (n, gx, gy, h) in [("a", 2.0, ya, ha), ("b", 8.0, yb, hb)] {
            let ground = world.surface_below_m(gx, gy, h);
            world.goals.push(Goal {
                name: n.into(),
                pos_ned_m: nalgebra::Vector3::new(
                    gx,
                    gy,
                    -(ground.max(0.0) + (h - ground).max(0.3)),
                ),
            });
        }
        // Through the map format, so that what is flown is what a file would say.
        World::from_toml(&world.to_toml()).ok()
    }
}

/// What one candidate's flight came to.
#[derive(Debug, Clone, PartialEq)]
pub struct Flown {
    /// Smallest true clearance of the sphere, metres (negative: contact).
    pub min_clearance_m: f64,
    /// It collided.
    pub collided: bool,
    /// Goals reached (of four: there and back, twice).
    pub goals: u32,
    /// What was hit, and where (true position of the feet, local NED).
    pub crash: Option<(String, [f64; 3])>,
}

/// Flies `world`'s route a, b, a, b with `guidance` on vehicle `v`.
///
/// # Errors
/// [`EnvError`] when the simulated vehicle refuses (it never should).
pub fn fly(
    world: &World,
    config: EnvConfig,
    v: &VehicleDraw,
    seed: u64,
    guidance: &mut dyn Guidance,
) -> Result<Flown, EnvError> {
    // The take-off is the autopilot's (AUTO.TAKEOFF), outside the safety layer: it is flown
    // without the tracking error, which starts once the guidance flies.
    let mut variation = v.variation(seed);
    variation.vehicle.hold_noise_m_s = 0.0;
    let mut env = TrainEnv::with_vehicle(world.clone(), 0, config, &variation)?;
    env.set_tracking_error_m_s(v.tracking_m_s);
    let goals: Vec<[f32; 3]> = world
        .goals
        .iter()
        .map(|g| g.pos_ned_m.cast::<f32>().into())
        .collect();
    let mut out = Flown {
        min_clearance_m: env.true_clearance_m(),
        collided: false,
        goals: 0,
        crash: None,
    };
    for g in goals.iter().chain(goals.iter()).copied() {
        env.set_goal(g);
        let outcome = loop {
            let a = guidance.decide(env.observation());
            let o = env.step(a).outcome;
            out.min_clearance_m = out.min_clearance_m.min(env.true_clearance_m());
            if let Some(o) = o {
                break o;
            }
        };
        match outcome {
            Outcome::GoalReached => out.goals += 1,
            Outcome::Collision => {
                out.collided = true;
                out.crash = env.crash();
                out.min_clearance_m = out.min_clearance_m.min(-0.01);
                break;
            }
            Outcome::Timeout => {}
        }
    }
    Ok(out)
}

/// Flies a map file as the search wrote it (the vehicle from its header; the nominal one
/// without).
///
/// # Errors
/// [`FalsifyError`] when the map does not load or the simulated vehicle refuses.
pub fn fly_map_file(
    text: &str,
    config: EnvConfig,
    seed: u64,
    guidance: &mut dyn Guidance,
) -> Result<Flown, FalsifyError> {
    let world = World::from_toml(text).map_err(FalsifyError::Map)?;
    let v = VehicleDraw::from_header(text).unwrap_or(VehicleDraw {
        delay_s: 0.0,
        tracking_m_s: 0.0,
        lag_s: 0.4,
    });
    if world.goals.is_empty() {
        return Err(FalsifyError::NoGoals);
    }
    // A map the search wrote flies with the noise it was found with.
    let seed = episode_seed(&world.name).unwrap_or(seed);
    fly(&world, config, &v, seed, guidance).map_err(FalsifyError::Env)
}

/// The seed of the episode a search map is named after: its name ends in `_SEED_EPISODE`
/// (`falsify_1_806` as the search writes it, or a name given to it by hand that keeps the
/// suffix, `shelf_end_1_806`). Reading only the `falsify_` prefix, every renamed regression
/// map flew with other sensor noise than the collision it was kept for.
fn episode_seed(name: &str) -> Option<u64> {
    let (rest, e) = name.rsplit_once('_')?;
    let (_, s) = rest.rsplit_once('_')?;
    let (s, e): (u64, u64) = (s.parse().ok()?, e.parse().ok()?);
    Some(s ^ (e << 20))
}

/// Why a map file could not be flown.
#[derive(Debug, thiserror::Error)]
pub enum FalsifyError {
    /// The map is not valid.
    #[error(transparent)]
    Map(world::MapError),
    /// It has no goals to fly to.
    #[error("the map has no goals")]
    NoGoals,
    /// The simulated vehicle refused.
    #[error(transparent)]
    Env(EnvError),
}

/// A collision the search found.
#[derive(Debug, Clone)]
pub struct Found {
    /// The candidate.
    pub candidate: Candidate,
    /// Its map.
    pub world: World,
    /// Its vehicle.
    pub vehicle: VehicleDraw,
    /// Episode number in the search.
    pub episode: u32,
}

impl Found {
    /// The map file of this collision: the vehicle in its header, then the map.
    pub fn map_file(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "# Found by `sar falsify` (episode {}): feature {}.",
            self.episode,
            self.candidate.feature.name()
        );
        let _ = writeln!(s, "{}", self.vehicle.header());
        s + &self.world.to_toml()
    }
}

/// The search's result.
#[derive(Debug, Clone, Default)]
pub struct Report {
    /// Episodes drawn.
    pub episodes: u32,
    /// Draws that made no valid map or vehicle (not flown).
    pub skipped: u32,
    /// Collisions found.
    pub found: Vec<Found>,
    /// Smallest clearance seen, metres.
    pub min_clearance_m: f64,
    /// Per feature: episodes, collisions, smallest clearance.
    pub by_feature: Vec<(Feature, u32, u32, f64)>,
}

/// Searches `budget` episodes (a quarter random, the rest by the cross-entropy method in
/// batches), `threads` at a time, each thread flying its own guidance from `make`, with a
/// progress bar if `progress`.
///
/// # Errors
/// The first [`EnvError`].
pub fn search<G, F>(
    config: EnvConfig,
    budget: u32,
    seed: u64,
    threads: usize,
    make: F,
    progress: bool,
) -> Result<Report, EnvError>
where
    G: Guidance,
    F: Fn() -> G + Sync,
{
    const BATCH: usize = 50;
    const ELITE: f64 = 0.2;
    let mut rng = Rng::new(seed);
    let mut report = Report {
        min_clearance_m: f64::INFINITY,
        by_feature: FEATURES.iter().map(|&f| (f, 0, 0, f64::INFINITY)).collect(),
        ..Report::default()
    };
    let mut history: Vec<(Candidate, f64)> = Vec::new();
    let random_until = (budget / 4).max(1);
    let bar = if progress {
        indicatif::ProgressBar::new(u64::from(budget))
    } else {
        indicatif::ProgressBar::hidden()
    };
    while report.episodes < budget {
        let n = BATCH.min((budget - report.episodes) as usize);
        let batch: Vec<Candidate> = (0..n)
            .map(|_| {
                if report.episodes < random_until || history.len() < 10 {
                    Candidate::random(&mut rng)
                } else {
                    cem_draw(&history, ELITE, &mut rng)
                }
            })
            .collect();
        let first = report.episodes;
        let results = fly_batch(&batch, config, seed, first, threads, &make)?;
        for (k, (c, r)) in batch.iter().zip(results).enumerate() {
            let ep = first + k as u32;
            let Some((world, flown)) = r else {
                report.skipped += 1;
                continue;
            };
            let score = flown.min_clearance_m;
            history.push((*c, score));
            report.min_clearance_m = report.min_clearance_m.min(score);
            if let Some(e) = report.by_feature.iter_mut().find(|e| e.0 == c.feature) {
                e.1 += 1;
                e.2 += u32::from(flown.collided);
                e.3 = e.3.min(score);
            }
            if flown.collided {
                report.found.push(Found {
                    candidate: *c,
                    world,
                    vehicle: c.vehicle(),
                    episode: ep,
                });
            }
        }
        report.episodes += n as u32;
        bar.set_position(u64::from(report.episodes));
        bar.set_message(format!("{} collisions", report.found.len()));
    }
    bar.finish_and_clear();
    Ok(report)
}

type Flight = Option<(World, Flown)>;

/// Flies a batch over `threads` threads; None for a draw that made no valid map.
fn fly_batch<G, F>(
    batch: &[Candidate],
    config: EnvConfig,
    seed: u64,
    first: u32,
    threads: usize,
    make: &F,
) -> Result<Vec<Flight>, EnvError>
where
    G: Guidance,
    F: Fn() -> G + Sync,
{
    let threads = threads.clamp(1, batch.len().max(1));
    let per: Vec<Result<Vec<(usize, Flight)>, EnvError>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                s.spawn(move || {
                    let mut g = make();
                    let mut out = Vec::new();
                    for (i, c) in batch.iter().enumerate().filter(|(i, _)| i % threads == t) {
                        let ep = u64::from(first) + i as u64;
                        let name = format!("falsify_{seed}_{ep}");
                        // A vehicle the stand-in would not take into OFFBOARD (a drawn one
                        // too slow to finish its take-off) is no candidate either.
                        let r = c.world(&name).and_then(|w| {
                            fly(&w, config, &c.vehicle(), seed ^ (ep << 20), &mut g)
                                .ok()
                                .map(|f| (w, f))
                        });
                        out.push((i, r));
                    }
                    Ok::<_, EnvError>(out)
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
            .collect()
    });
    let mut out: Vec<Flight> = vec![None; batch.len()];
    for r in per {
        for (i, f) in r? {
            out[i] = f;
        }
    }
    Ok(out)
}

/// A draw from the cross-entropy distribution of the `elite` fraction of `history` with the
/// smallest clearance: the feature by the elites' counts (one pseudo-count each), each
/// parameter from a normal fitted to the elites of that feature (at least 0.05 wide).
fn cem_draw(history: &[(Candidate, f64)], elite: f64, rng: &mut Rng) -> Candidate {
    let mut sorted: Vec<&(Candidate, f64)> = history.iter().collect();
    sorted.sort_by(|a, b| a.1.total_cmp(&b.1));
    let k = ((sorted.len() as f64 * elite).ceil() as usize).clamp(1, sorted.len());
    let elites = &sorted[..k];
    let counts: Vec<f64> = FEATURES
        .iter()
        .map(|f| 1.0 + elites.iter().filter(|e| e.0.feature == *f).count() as f64)
        .collect();
    let total: f64 = counts.iter().sum();
    let mut pick = rng.uniform(0.0, total);
    let mut feature = FEATURES[0];
    for (f, c) in FEATURES.iter().zip(&counts) {
        if pick < *c {
            feature = *f;
            break;
        }
        pick -= c;
    }
    let of_feature: Vec<&&(Candidate, f64)> =
        elites.iter().filter(|e| e.0.feature == feature).collect();
    let mut u = [0.0; PARAMS];
    for (j, x) in u.iter_mut().enumerate() {
        *x = if of_feature.is_empty() {
            rng.uniform(0.0, 1.0)
        } else {
            let n = of_feature.len() as f64;
            let mean = of_feature.iter().map(|e| e.0.u[j]).sum::<f64>() / n;
            let var = of_feature
                .iter()
                .map(|e| (e.0.u[j] - mean).powi(2))
                .sum::<f64>()
                / n;
            (mean + rng.gauss(var.sqrt().max(0.05))).clamp(0.0, 1.0)
        };
    }
    Candidate { feature, u }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_feature_makes_a_valid_map_that_reads_back() {
        let mut rng = Rng::new(3);
        for f in FEATURES {
            for _ in 0..20 {
                let c = Candidate {
                    feature: f,
                    ..Candidate::random(&mut rng)
                };
                let w = c.world("t").expect("a valid map");
                assert_eq!(w.goals.len(), 2, "{f:?}");
                assert!(w.boxes.len() > 4, "{f:?}: the feature is there");
                let back = World::from_toml(&w.to_toml()).expect("reads back");
                assert_eq!(back.boxes.len(), w.boxes.len());
            }
        }
    }

    #[test]
    fn a_drawn_vehicle_is_the_one_its_header_reads_back() {
        let mut rng = Rng::new(11);
        for _ in 0..200 {
            let v = Candidate::random(&mut rng).vehicle();
            let text = format!("{}\nname = \"x\"\n", v.header());
            assert_eq!(VehicleDraw::from_header(&text), Some(v));
        }
    }

    #[test]
    fn a_renamed_map_keeps_the_noise_of_the_episode_it_was_found_in() {
        assert_eq!(episode_seed("falsify_1_806"), Some(1 ^ (806 << 20)));
        assert_eq!(
            episode_seed("shelf_end_overwritten_1_806"),
            episode_seed("falsify_1_806")
        );
        assert_eq!(episode_seed("falsify_2_806"), Some(2 ^ (806 << 20)));
        assert_eq!(episode_seed("hand_built"), None);
        assert_eq!(episode_seed("office_2"), None);
        assert_eq!(episode_seed("a_b_7"), None);
    }

    #[test]
    fn the_vehicle_header_reads_back_and_bad_headers_are_refused() {
        let v = VehicleDraw {
            delay_s: 0.125,
            tracking_m_s: 0.2,
            lag_s: 0.75,
        };
        let text = format!("# a map\n{}\nname = \"x\"\n", v.header());
        assert_eq!(VehicleDraw::from_header(&text), Some(v));
        assert_eq!(VehicleDraw::from_header("# falsify: delay_s=nan\n"), None);
        assert_eq!(VehicleDraw::from_header("# falsify: speed=3\n"), None);
        assert_eq!(VehicleDraw::from_header("name = \"x\"\n"), None);
    }

    #[test]
    fn the_cross_entropy_draw_follows_the_elites() {
        let mut rng = Rng::new(5);
        // Every low-clearance candidate is a beam with its first parameter near 0.9.
        let mut history = Vec::new();
        for i in 0..100 {
            let mut c = Candidate::random(&mut rng);
            let low = i % 5 == 0;
            if low {
                c.feature = Feature::Beam;
                c.u[0] = 0.9;
            }
            history.push((c, if low { -0.1 } else { 0.5 }));
        }
        let draws: Vec<Candidate> = (0..200)
            .map(|_| cem_draw(&history, 0.2, &mut rng))
            .collect();
        let beams: Vec<&Candidate> = draws
            .iter()
            .filter(|c| c.feature == Feature::Beam)
            .collect();
        assert!(beams.len() > 100, "{} beams of 200", beams.len());
        let mean = beams.iter().map(|c| c.u[0]).sum::<f64>() / beams.len() as f64;
        assert!((mean - 0.9).abs() < 0.05, "{mean}");
    }
}
