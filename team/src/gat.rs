//! The learned allocator (REFERENCE.md section 7): what the graph-attention network sees at a
//! decision step, and how its scores become a decision. The network itself is
//! `policy::gat`; `train::gat` trains it.
//!
//! - Nodes: every live vehicle (where it is next free), then every open task. Features (all
//!   distances are path distances over the waypoint graph, divided by the mean distance between
//!   the decision's nodes, so that a layout's size does not matter): kind (vehicle, task),
//!   position from the nodes' centroid, the distance a vehicle will have flown when free
//!   (above the least of the fleet), whether it decides now, how far it is from being free,
//!   a task's distance to the nearest vehicle, each node's mean distance to the open tasks,
//!   and `ln(1 + tasks / vehicles)`. Per (deciding vehicle, task) pair: the distance; the
//!   distance flown on arrival there less the least any other vehicle would have (negative:
//!   this vehicle gets there first); the distance flown on arrival above the fleet's least;
//!   the task's distance to its nearest other open task; the least detour of going to another
//!   open task by way of this one (small: this task is on the way); the least detour of going
//!   to this task by way of another (small: another task is on the way here).
//! - Decoding: each deciding vehicle's softmax over the open tasks and "idle"; the most
//!   probable (vehicle, choice) pairs are taken first, each task once. When no vehicle is
//!   flying and every decider chose idle, the most probable task is taken anyway, so a run
//!   always progresses.

use crate::alloc::{Allocator, Decision, FleetVehicle, Planned};
use policy::gat::{GatNet, GatTape, GraphInput, LoadedGat, Mode};
use policy::net::LoadError;
use std::path::Path;
use team_link::graph::WaypointGraph;

/// Version of the node features below; a manifest must name it.
pub const FEATURE_VERSION: u32 = 1;
/// Features per node.
pub const FEATURES: usize = 9;
/// Features per (deciding vehicle, task) pair.
pub const PAIR_FEATURES: usize = 6;
/// Sampled runs `gat-plan` draws besides the network's own (`team compare`, `team scale`,
/// `team server --allocator gat-plan`).
pub const PLAN_SAMPLES: usize = 128;
/// Normalised distances are clipped here (unreachable pairs have infinite cost).
const DIST_CLIP: f64 = 20.0;

/// Why the learned allocator could not be built.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum GatLoadError {
    /// The manifest or weights could not be loaded.
    #[error(transparent)]
    Load(#[from] LoadError),
    /// The network was trained on other features.
    #[error("the allocator network takes {found} node features of version {version}; this build makes {FEATURES} (and {PAIR_FEATURES} per pair) of version {FEATURE_VERSION}")]
    Features {
        /// Features per node in the manifest.
        found: usize,
        /// Feature version in the manifest.
        version: u32,
    },
}

/// Builds the network's input for one decision into `out` (its buffers are reused), and the
/// vehicle of each vehicle row into `vehicles`, so that decisions can be mapped back. Vehicles
/// in `idle` missing from `fleet` are added as idle vehicles that have flown the fleet's least.
pub fn observe(
    g: &WaypointGraph,
    idle: &[(usize, usize)],
    open: &[usize],
    fleet: &[FleetVehicle],
    out: &mut GraphInput,
    vehicles: &mut Vec<FleetVehicle>,
) {
    vehicles.clear();
    vehicles.extend_from_slice(fleet);
    let least = fleet
        .iter()
        .map(|f| f.flown_m)
        .fold(f64::INFINITY, f64::min);
    let least = if least.is_finite() { least } else { 0.0 };
    for &(v, at) in idle {
        if !vehicles.iter().any(|f| f.vehicle == v) {
            vehicles.push(FleetVehicle {
                vehicle: v,
                node: at,
                free_in_m: 0.0,
                flown_m: least,
            });
        }
    }
    let nv = vehicles.len();
    let n = nv + open.len();
    let node = |r: usize| {
        if r < nv {
            vehicles[r].node
        } else {
            open[r - nv]
        }
    };
    let cost = |a: usize, b: usize| {
        let c = g.cost(node(a), node(b));
        if c.is_finite() {
            c
        } else {
            f64::NAN
        }
    };
    // Scale: the mean finite distance between distinct nodes.
    let (mut sum, mut count) = (0.0, 0usize);
    for a in 0..n {
        for b in 0..n {
            let c = cost(a, b);
            if a != b && c.is_finite() {
                sum += c;
                count += 1;
            }
        }
    }
    let scale = if count > 0 && sum > 1e-6 {
        sum / count as f64
    } else {
        1.0
    };
    let d = |a: usize, b: usize| {
        let c = cost(a, b) / scale;
        if c.is_finite() {
            c.min(DIST_CLIP)
        } else {
            DIST_CLIP
        }
    };
    out.nodes = n;
    out.dist.clear();
    for a in 0..n {
        for b in 0..n {
            out.dist.push(d(a, b) as f32);
        }
    }
    let pos = |r: usize| g.nodes()[node(r)].pos;
    let (cn, ce) = (0..n).fold((0.0, 0.0), |(x, y), r| {
        (x + pos(r).north_m / n as f64, y + pos(r).east_m / n as f64)
    });
    // The added vehicles have flown `least`, so it is the least of `vehicles` too.
    let least_flown = least;
    let ratio = (1.0 + open.len() as f64 / nv.max(1) as f64).ln();
    out.features.clear();
    for r in 0..n {
        let p = pos(r);
        let mean_to_tasks = if open.is_empty() {
            0.0
        } else {
            (nv..n).map(|t| d(r, t)).sum::<f64>() / open.len() as f64
        };
        let (is_v, flown, deciding, sixth) = if let Some(f) = vehicles.get(r) {
            (
                1.0,
                (f.flown_m - least_flown) / scale,
                if idle.iter().any(|&(v, _)| v == f.vehicle) {
                    1.0
                } else {
                    0.0
                },
                f.free_in_m / scale,
            )
        } else {
            let nearest = (0..nv).map(|v| d(v, r)).fold(DIST_CLIP, f64::min);
            (0.0, 0.0, 0.0, nearest)
        };
        let row = [
            is_v,
            1.0 - is_v,
            (p.north_m - cn) / scale,
            (p.east_m - ce) / scale,
            flown.clamp(-DIST_CLIP, DIST_CLIP),
            deciding,
            sixth.clamp(0.0, DIST_CLIP),
            mean_to_tasks,
            ratio,
        ];
        out.features.extend(row.iter().map(|&x| x as f32));
    }
    out.deciders.clear();
    out.deciders
        .extend((0..nv).filter(|&r| idle.iter().any(|&(v, _)| v == vehicles[r].vehicle)));
    out.tasks.clear();
    out.tasks.extend(nv..n);
    out.pair.clear();
    for &dv in &out.deciders {
        for t in nv..n {
            let dvt = d(dv, t);
            let arrive = |r: usize| (vehicles[r].flown_m - least_flown) / scale + d(r, t);
            let others = (0..nv)
                .filter(|&w| w != dv)
                .map(arrive)
                .fold(DIST_CLIP, f64::min);
            let next = (nv..n)
                .filter(|&o| o != t)
                .map(|o| d(t, o))
                .fold(DIST_CLIP, f64::min);
            let (mut via_this, mut via_other) = (DIST_CLIP, DIST_CLIP);
            for u in (nv..n).filter(|&u| u != t) {
                let dvu = d(dv, u);
                via_this = via_this.min(dvt + d(t, u) - dvu);
                via_other = via_other.min(dvu + d(u, t) - dvt);
            }
            let row = [
                dvt,
                (arrive(dv) - others).clamp(-DIST_CLIP, DIST_CLIP),
                arrive(dv).min(DIST_CLIP),
                next,
                via_this.max(0.0),
                via_other.max(0.0),
            ];
            out.pair.extend(row.iter().map(|&x| x as f32));
        }
    }
}

/// Turns logits (`deciders x (tasks + 1)`) into choices per decider (`Some(task index)` or
/// `None` for idle): most probable pairs first, each task once. `must_progress`: if nothing
/// was assigned, the most probable task is assigned anyway.
pub fn decode(
    logits: &[f32],
    deciders: usize,
    tasks: usize,
    must_progress: bool,
) -> Vec<Option<usize>> {
    let m = tasks + 1;
    let mut prob = vec![0.0f32; deciders * m];
    for d in 0..deciders {
        let row = &logits[d * m..(d + 1) * m];
        let mx = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let z: f32 = row.iter().map(|x| (x - mx).exp()).sum();
        for c in 0..m {
            prob[d * m + c] = (row[c] - mx).exp() / z;
        }
    }
    let mut order: Vec<usize> = (0..deciders * m).collect();
    order.sort_by(|&a, &b| prob[b].total_cmp(&prob[a]));
    let mut choice: Vec<Option<Option<usize>>> = vec![None; deciders];
    let mut taken = vec![false; tasks];
    for &k in &order {
        let (d, c) = (k / m, k % m);
        if choice[d].is_some() {
            continue;
        }
        if c == tasks {
            choice[d] = Some(None);
        } else if !taken[c] {
            taken[c] = true;
            choice[d] = Some(Some(c));
        }
    }
    let mut out: Vec<Option<usize>> = choice.into_iter().map(Option::flatten).collect();
    if must_progress && tasks > 0 && out.iter().all(Option::is_none) {
        let best = (0..deciders * m)
            .filter(|k| k % m != tasks)
            .max_by(|&a, &b| prob[a].total_cmp(&prob[b]));
        if let Some(k) = best {
            out[k / m] = Some(k % m);
        }
    }
    out
}

/// Samples one choice per decider from the network's softmax over the choices still open to
/// it (`deciders x (tasks + 1)` logits; choice `tasks` is idle), in decider order, each task
/// once. `must_progress`: the last decider may not idle when nobody took a task. Writes which
/// choices each decider had into `allowed` and what it took into `chosen` (the trainer's
/// policy gradient needs both).
pub fn sample(
    logits: &[f32],
    deciders: usize,
    tasks: usize,
    must_progress: bool,
    rng: &mut world::rng::Rng,
    allowed: &mut Vec<bool>,
    chosen: &mut Vec<usize>,
) {
    let m = tasks + 1;
    let mut taken = vec![false; tasks];
    let mut prob = vec![0.0f32; m];
    allowed.clear();
    allowed.resize(deciders * m, false);
    chosen.clear();
    for d in 0..deciders {
        let must = must_progress && d + 1 == deciders && !taken.iter().any(|&t| t);
        let ok = &mut allowed[d * m..(d + 1) * m];
        for (c, a) in ok.iter_mut().enumerate() {
            *a = if c == tasks { !must } else { !taken[c] };
        }
        masked_softmax(&logits[d * m..(d + 1) * m], ok, &mut prob);
        let mut u = rng.uniform(0.0, 1.0) as f32;
        let mut pick = tasks;
        for c in (0..m).filter(|&c| ok[c]) {
            pick = c;
            u -= prob[c];
            if u <= 0.0 {
                break;
            }
        }
        if pick < tasks {
            taken[pick] = true;
        }
        chosen.push(pick);
    }
}

/// Softmax of `row` over the choices `ok` allows (zero elsewhere), into `p`.
pub fn masked_softmax(row: &[f32], ok: &[bool], p: &mut [f32]) {
    let mx = row
        .iter()
        .zip(ok)
        .filter(|(_, &a)| a)
        .map(|(&x, _)| x)
        .fold(f32::NEG_INFINITY, f32::max);
    for ((q, &x), &a) in p.iter_mut().zip(row).zip(ok) {
        *q = if a { (x - mx).exp() } else { 0.0 };
    }
    let z: f32 = p.iter().sum();
    if z > 0.0 {
        p.iter_mut().for_each(|q| *q /= z);
    }
}

/// The network deciding by sampling its softmax instead of taking the most probable choices:
/// one draw of the run that [`plan`] picks the best of.
struct Sampled<'a> {
    gat: &'a mut Gat,
    rng: world::rng::Rng,
    allowed: Vec<bool>,
    chosen: Vec<usize>,
    picks: Vec<Option<usize>>,
}

impl Allocator for Sampled<'_> {
    fn name(&self) -> &'static str {
        "gat-sampled"
    }
    fn assign(
        &mut self,
        g: &WaypointGraph,
        idle: &[(usize, usize)],
        open: &[usize],
        fleet: &[FleetVehicle],
    ) -> Decision {
        if self.gat.scores(g, idle, open, fleet).is_none() {
            return idle.iter().map(|&(v, _)| (v, None)).collect();
        }
        let flying = self.gat.last_any_flying();
        sample(
            self.gat.tape.logits(0),
            self.gat.input.deciders.len(),
            open.len(),
            !flying,
            &mut self.rng,
            &mut self.allowed,
            &mut self.chosen,
        );
        self.picks.clear();
        self.picks
            .extend(self.chosen.iter().map(|&c| (c < open.len()).then_some(c)));
        self.gat.decision(idle, open, &self.picks)
    }
}

/// The learned allocator planning ahead: the network's own run (most probable choices) and
/// `samples` runs that sample its softmax, from vehicles at `starts`; the one with the least
/// makespan (then the least total distance) is kept. Sampling a learned constructive policy
/// and keeping the best is the usual way to trade planning time for makespan; every run is
/// the network's, no other planner takes part. Deterministic for a given `seed`.
pub fn plan(
    gat: &mut Gat,
    g: &WaypointGraph,
    starts: &[usize],
    tasks: &[usize],
    samples: usize,
    seed: u64,
) -> crate::alloc::RunMetrics {
    let better = |a: &crate::alloc::RunMetrics, b: &crate::alloc::RunMetrics| {
        (a.makespan_m, a.total_distance_m) < (b.makespan_m, b.total_distance_m)
    };
    let mut best = crate::alloc::run(g, starts, tasks, gat);
    let mut sampled = Sampled {
        gat,
        rng: world::rng::Rng::new(seed),
        allowed: Vec::new(),
        chosen: Vec::new(),
        picks: Vec::new(),
    };
    for _ in 0..samples {
        let m = crate::alloc::run(g, starts, tasks, &mut sampled);
        // A sampled run that left tasks undone cannot win.
        if m.routes.iter().map(Vec::len).sum::<usize>() == tasks.len() && better(&m, &best) {
            best = m;
        }
    }
    best
}

/// Manifest of the allocator this project trained (`sar train-gat`), compiled in.
const BUNDLED_MANIFEST: &str = include_str!("../weights/gat/manifest.json");
/// Its weights.
const BUNDLED_WEIGHTS: &[u8] = include_bytes!("../weights/gat/gat.safetensors");

/// The graph-attention allocator.
#[derive(Debug, Clone)]
pub struct Gat {
    net: GatNet,
    input: GraphInput,
    tape: GatTape,
    vehicles: Vec<FleetVehicle>,
}

impl Gat {
    /// The allocator over a loaded network.
    ///
    /// # Errors
    /// [`GatLoadError::Features`] when the network was trained on other features.
    pub fn new(loaded: LoadedGat) -> Result<Self, GatLoadError> {
        let m = &loaded.manifest;
        if m.architecture.features != FEATURES
            || m.architecture.pair_features != PAIR_FEATURES
            || m.feature_version != FEATURE_VERSION
        {
            return Err(GatLoadError::Features {
                found: m.architecture.features,
                version: m.feature_version,
            });
        }
        Ok(Self::from_net(loaded.net))
    }

    /// The allocator over a network (trainer's use: its features are this module's).
    pub fn from_net(net: GatNet) -> Self {
        Self {
            net,
            input: GraphInput::default(),
            tape: GatTape::default(),
            vehicles: Vec::new(),
        }
    }

    /// The network this project trained (`team/weights/gat`), compiled in.
    ///
    /// # Errors
    /// [`GatLoadError`] if the committed files are inconsistent (a test loads them).
    pub fn bundled() -> Result<Self, GatLoadError> {
        let path = Path::new("team/weights/gat/manifest.json");
        let manifest = serde_json::from_str(BUNDLED_MANIFEST).map_err(|e| LoadError::Manifest {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        Self::new(policy::gat::from_parts(manifest, BUNDLED_WEIGHTS, path)?)
    }

    /// Loads a manifest (`sar train-gat`'s `best/manifest.json`).
    ///
    /// # Errors
    /// [`GatLoadError`] naming what is wrong.
    pub fn load(path: &Path) -> Result<Self, GatLoadError> {
        Self::new(policy::gat::load(path)?)
    }

    /// The network.
    pub fn net(&self) -> &GatNet {
        &self.net
    }

    /// The last decision's network input (the trainer records it).
    pub fn last_input(&self) -> &GraphInput {
        &self.input
    }

    /// Builds the decision's input and runs the network: logits, `deciders x (open + 1)`
    /// (deciders in [`Gat::last_input`] order). `None` if the network refused the input.
    pub fn scores(
        &mut self,
        g: &WaypointGraph,
        idle: &[(usize, usize)],
        open: &[usize],
        fleet: &[FleetVehicle],
    ) -> Option<&[f32]> {
        observe(g, idle, open, fleet, &mut self.input, &mut self.vehicles);
        self.net
            .forward(&[&self.input], Mode::Eval, &mut self.tape)
            .ok()?;
        Some(self.tape.logits(0))
    }

    /// Whether any vehicle of the last decision was still flying to its task.
    pub fn last_any_flying(&self) -> bool {
        self.vehicles.iter().any(|f| f.free_in_m > 0.0)
    }

    /// The vehicle of each vehicle row of [`Gat::last_input`].
    pub fn last_vehicles(&self) -> &[FleetVehicle] {
        &self.vehicles
    }
}

impl Allocator for Gat {
    fn name(&self) -> &'static str {
        "gat"
    }

    fn assign(
        &mut self,
        g: &WaypointGraph,
        idle: &[(usize, usize)],
        open: &[usize],
        fleet: &[FleetVehicle],
    ) -> Decision {
        if self.scores(g, idle, open, fleet).is_none() {
            // A malformed decision input cannot come from the graph; stay idle, and the run
            // (or the vehicle asking again) goes on.
            return idle.iter().map(|&(v, _)| (v, None)).collect();
        }
        let flying = self.last_any_flying();
        let picks = decode(
            self.tape.logits(0),
            self.input.deciders.len(),
            open.len(),
            !flying,
        );
        self.decision(idle, open, &picks)
    }
}

impl Gat {
    /// The decision for `idle` from one choice per decider of [`Gat::last_input`] (an index
    /// into `open`, or `None` for idle).
    pub fn decision(
        &self,
        idle: &[(usize, usize)],
        open: &[usize],
        picks: &[Option<usize>],
    ) -> Decision {
        let mut out: Decision = idle.iter().map(|&(v, _)| (v, None)).collect();
        for (&row, pick) in self.input.deciders.iter().zip(picks) {
            let v = self.vehicles[row].vehicle;
            if let Some(slot) = out.iter_mut().find(|(w, _)| *w == v) {
                slot.1 = pick.and_then(|c| open.get(c).copied());
            }
        }
        out
    }
}

impl Planned {
    /// Follows the learned allocator's best of `samples` sampled runs ([`plan`]).
    pub fn gat(
        gat: &mut Gat,
        g: &WaypointGraph,
        starts: &[usize],
        tasks: &[usize],
        samples: usize,
    ) -> Self {
        Self::from_routes(plan(gat, g, starts, tasks, samples, 1).routes, "gat-plan")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decoding_takes_each_task_once_and_progresses_when_asked() {
        // Two deciders, two tasks: both prefer task 0; the first more strongly.
        let logits = [3.0, 1.0, 0.0, 2.0, 1.5, 0.0];
        assert_eq!(decode(&logits, 2, 2, false), vec![Some(0), Some(1)]);
        // Idle preferred by everyone.
        let logits = [0.0, 5.0];
        assert_eq!(decode(&logits, 1, 1, false), vec![None]);
        assert_eq!(decode(&logits, 1, 1, true), vec![Some(0)]);
    }

    #[test]
    fn sampling_respects_what_each_decider_may_take() {
        // Two deciders, one task: the second may not take the task the first took, and with
        // must_progress the last may not idle when nothing was taken.
        let mut rng = world::rng::Rng::new(5);
        let (mut allowed, mut chosen) = (Vec::new(), Vec::new());
        for _ in 0..200 {
            sample(
                &[0.0, 9.0, 0.0, 9.0],
                2,
                1,
                true,
                &mut rng,
                &mut allowed,
                &mut chosen,
            );
            assert_eq!(chosen.len(), 2);
            assert!(!(chosen[0] == 0 && chosen[1] == 0), "task taken twice");
            assert!(chosen.contains(&0), "nobody took the only task");
        }
    }

    #[test]
    fn the_learned_plan_does_every_task_once_and_is_no_worse_than_its_own_run() {
        let mut gat = Gat::bundled().expect("bundled allocator");
        for seed in [3, 4] {
            let w = crate::layout::generate(seed, 10, 3).expect("layout");
            let g = WaypointGraph::from_world(&w, &team_link::graph::GraphConfig::default(), 1.5)
                .expect("graph");
            let (s, t) = (g.starts(), g.tasks());
            let own = crate::alloc::run(&g, &s, &t, &mut gat);
            let best = plan(&mut gat, &g, &s, &t, 16, 1);
            let mut done = best.routes.concat();
            done.sort_unstable();
            assert_eq!(done, t, "every task once");
            assert!(best.makespan_m <= own.makespan_m + 1e-9);
            // Deterministic for a seed; followed step by step it flies the planned routes.
            assert_eq!(plan(&mut gat, &g, &s, &t, 16, 1), best);
            let mut followed = crate::alloc::Planned::gat(&mut gat, &g, &s, &t, 16);
            let m = crate::alloc::run(&g, &s, &t, &mut followed);
            assert!((m.makespan_m - best.makespan_m).abs() < 1e-9);
        }
    }

    #[test]
    fn the_bundled_allocator_loads_and_does_every_task() {
        let gat = Gat::bundled().expect("bundled allocator");
        let w = crate::layout::generate(3, 12, 3).expect("layout");
        let g = WaypointGraph::from_world(&w, &team_link::graph::GraphConfig::default(), 1.5)
            .expect("graph");
        let (s, t) = (g.starts(), g.tasks());
        let mut gat = gat;
        let m = crate::alloc::run(&g, &s, &t, &mut gat);
        let mut done = m.routes.concat();
        done.sort_unstable();
        assert_eq!(done, t, "every task once");
    }
}
