//! The allocator comparison on a layout: every allocator's run and the exact optimum, as a
//! table in the shape of the SAR paper's (total distance, makespan, decision steps).

use crate::alloc::{self, Allocator, Auction, Greedy, Matching, Planned, RunMetrics};
use crate::gat::Gat;
use crate::layout::{self, LayoutError};
use std::fmt::Write;
use std::time::{Duration, Instant};
use team_link::graph::{GraphConfig, GraphError, WaypointGraph};

/// One row of the comparison.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    /// Method name.
    pub method: &'static str,
    /// Its run.
    pub metrics: RunMetrics,
}

/// Runs every allocator (the learned one when `gat` is given), then the exact solver (when the
/// layout is small enough), from every start node to every task node of `g`.
pub fn compare(g: &WaypointGraph, gat: Option<Gat>) -> Vec<Row> {
    let (starts, tasks) = (g.starts(), g.tasks());
    let mut allocators: Vec<Box<dyn Allocator>> =
        vec![Box::new(Greedy), Box::new(Auction), Box::new(Matching)];
    if let Some(mut gat) = gat {
        let planned = Planned::gat(&mut gat, g, &starts, &tasks, crate::gat::PLAN_SAMPLES);
        allocators.push(Box::new(gat));
        allocators.push(Box::new(planned));
    }
    allocators.push(Box::new(Planned::insertion(g, &starts, &tasks)));
    let mut rows: Vec<Row> = allocators
        .iter_mut()
        .map(|a| Row {
            method: a.name(),
            metrics: alloc::run(g, &starts, &tasks, a.as_mut()),
        })
        .collect();
    if let Ok(m) = alloc::exact(g, &starts, &tasks) {
        rows.push(Row {
            method: "exact",
            metrics: m,
        });
    }
    rows
}

/// The rows as a Markdown table, with gaps to the exact optimum when it is there.
pub fn markdown(g: &WaypointGraph, rows: &[Row]) -> String {
    let exact = rows.iter().find(|r| r.method == "exact");
    let mut s = String::from(
        "| method | total distance (m) | makespan (m) | decision steps | makespan gap to exact | routes |\n| --- | ---: | ---: | ---: | ---: | --- |\n",
    );
    for r in rows {
        let m = &r.metrics;
        let gap = exact.map_or("n/a".to_string(), |e| {
            format!(
                "{:+.1} %",
                100.0 * (m.makespan_m - e.metrics.makespan_m) / e.metrics.makespan_m.max(1e-9)
            )
        });
        let routes: Vec<String> = m
            .routes
            .iter()
            .map(|route| {
                route
                    .iter()
                    .map(|&t| g.nodes()[t].name.as_str())
                    .collect::<Vec<_>>()
                    .join(" > ")
            })
            .collect();
        let _ = writeln!(
            s,
            "| {} | {:.2} | {:.2} | {} | {} | {} |",
            r.method,
            m.total_distance_m,
            m.makespan_m,
            m.decision_steps,
            gap,
            routes.join(" / ")
        );
    }
    s
}

/// Why a scale cell could not be scored.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ScaleError {
    /// The layout generator refused the size.
    #[error(transparent)]
    Layout(#[from] LayoutError),
    /// A generated layout had no waypoint graph.
    #[error("layout seed {seed}: {source}")]
    Graph {
        /// Layout seed.
        seed: u64,
        /// Why.
        source: GraphError,
    },
}

/// One method's mean over the layouts of one size.
#[derive(Debug, Clone, PartialEq)]
pub struct ScaleRow {
    /// Tasks.
    pub tasks: usize,
    /// Vehicles.
    pub vehicles: usize,
    /// Method name.
    pub method: &'static str,
    /// Mean makespan, metres.
    pub makespan_m: f64,
    /// Mean total distance, metres.
    pub total_distance_m: f64,
    /// Median time of one decision step (one `assign` call), microseconds.
    pub decision_us: f64,
    /// Mean time to plan before the first step (planners only), milliseconds.
    pub plan_ms: Option<f64>,
    /// Layouts scored (the exact solver declines large ones).
    pub layouts: usize,
}

/// An allocator that times its decisions.
struct Timed<'a> {
    inner: &'a mut dyn Allocator,
    times: Vec<Duration>,
}

impl Allocator for Timed<'_> {
    fn name(&self) -> &'static str {
        self.inner.name()
    }
    fn assign(
        &mut self,
        g: &WaypointGraph,
        idle: &[(usize, usize)],
        open: &[usize],
        fleet: &[alloc::FleetVehicle],
    ) -> alloc::Decision {
        let t = Instant::now();
        let d = self.inner.assign(g, idle, open, fleet);
        self.times.push(t.elapsed());
        d
    }
}

/// Every method on `layouts` generated layouts (seeds `seed`, `seed + 1`, ...) of `tasks`
/// tasks and `vehicles` vehicles: greedy, auction, matching, the learned allocator (when
/// given, deciding step by step and planning as `gat-plan`), insertion (planned, then followed step by step), and exact where it takes the size.
///
/// # Errors
/// [`ScaleError`] when a layout cannot be made or has no graph.
pub fn scale(
    tasks: usize,
    vehicles: usize,
    layouts: usize,
    seed: u64,
    mut gat: Option<&mut Gat>,
) -> Result<Vec<ScaleRow>, ScaleError> {
    const METHODS: [&str; 7] = [
        "greedy",
        "auction",
        "matching",
        "gat",
        "gat-plan",
        "insertion",
        "exact",
    ];
    /// One method's samples: makespans, distances, decision times, plan times.
    type Samples = (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>);
    let mut acc: Vec<Samples> = vec![Default::default(); METHODS.len()];
    for k in 0..layouts {
        let s = seed + k as u64;
        let world = layout::generate(s, tasks, vehicles)?;
        let g = WaypointGraph::from_world(&world, &GraphConfig::default(), 1.5)
            .map_err(|source| ScaleError::Graph { seed: s, source })?;
        let (starts, task_nodes) = (g.starts(), g.tasks());
        for (m, name) in METHODS.iter().enumerate() {
            let t0 = Instant::now();
            let mut planned;
            let (inner, plan_ms): (&mut dyn Allocator, Option<f64>) = match *name {
                "greedy" => (&mut Greedy, None),
                "auction" => (&mut Auction, None),
                "matching" => (&mut Matching, None),
                "gat" => match gat.as_deref_mut() {
                    Some(g) => (g, None),
                    None => continue,
                },
                "gat-plan" => match gat.as_deref_mut() {
                    Some(n) => {
                        planned =
                            Planned::gat(n, &g, &starts, &task_nodes, crate::gat::PLAN_SAMPLES);
                        (&mut planned, Some(t0.elapsed().as_secs_f64() * 1e3))
                    }
                    None => continue,
                },
                "insertion" => {
                    planned = Planned::insertion(&g, &starts, &task_nodes);
                    (&mut planned, Some(t0.elapsed().as_secs_f64() * 1e3))
                }
                _ => match Planned::new(&g, &starts, &task_nodes) {
                    Ok(p) => {
                        planned = p;
                        (&mut planned, Some(t0.elapsed().as_secs_f64() * 1e3))
                    }
                    Err(_) => continue,
                },
            };
            let mut timed = Timed {
                inner,
                times: Vec::new(),
            };
            let metrics = alloc::run(&g, &starts, &task_nodes, &mut timed);
            let a = &mut acc[m];
            a.0.push(metrics.makespan_m);
            a.1.push(metrics.total_distance_m);
            a.2.extend(timed.times.iter().map(|d| d.as_secs_f64() * 1e6));
            a.3.extend(plan_ms);
        }
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    Ok(METHODS
        .iter()
        .zip(acc)
        .filter(|(_, a)| !a.0.is_empty())
        .map(|(name, (ms, td, mut dt, pt))| {
            dt.sort_by(f64::total_cmp);
            ScaleRow {
                tasks,
                vehicles,
                method: name,
                makespan_m: mean(&ms),
                total_distance_m: mean(&td),
                decision_us: dt.get(dt.len() / 2).copied().unwrap_or(0.0),
                plan_ms: (!pt.is_empty()).then(|| mean(&pt)),
                layouts: ms.len(),
            }
        })
        .collect())
}

/// Scale rows as a Markdown table; the makespan gap is to the best method of the same size.
pub fn scale_markdown(rows: &[ScaleRow]) -> String {
    let mut s = String::from(
        "| tasks | vehicles | method | makespan (m) | vs best | total distance (m) | decision step (median) | plan | layouts |\n| ---: | ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: |\n",
    );
    for r in rows {
        let best = rows
            .iter()
            .filter(|o| o.tasks == r.tasks && o.vehicles == r.vehicles && o.layouts == r.layouts)
            .map(|o| o.makespan_m)
            .fold(f64::INFINITY, f64::min);
        let plan = r.plan_ms.map_or("-".to_string(), |p| format!("{p:.1} ms"));
        let _ = writeln!(
            s,
            "| {} | {} | {} | {:.2} | {:+.1} % | {:.2} | {:.1} us | {} | {} |",
            r.tasks,
            r.vehicles,
            r.method,
            r.makespan_m,
            100.0 * (r.makespan_m - best) / best.max(1e-9),
            r.total_distance_m,
            r.decision_us,
            plan,
            r.layouts
        );
    }
    s
}
