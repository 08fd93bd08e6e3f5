//! The allocator comparison on a layout: every allocator's run and the exact optimum, as a
//! table in the shape of the SAR paper's (total distance, makespan, decision steps).

use crate::alloc::{self, Allocator, Auction, Greedy, Matching, RunMetrics};
use crate::graph::WaypointGraph;
use std::fmt::Write;

/// One row of the comparison.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    /// Method name.
    pub method: &'static str,
    /// Its run.
    pub metrics: RunMetrics,
}

/// Runs every allocator, then the exact solver (when the layout is small enough), from every
/// start node to every task node of `g`.
pub fn compare(g: &WaypointGraph) -> Vec<Row> {
    let (starts, tasks) = (g.starts(), g.tasks());
    let mut allocators: [Box<dyn Allocator>; 3] =
        [Box::new(Greedy), Box::new(Auction), Box::new(Matching)];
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
