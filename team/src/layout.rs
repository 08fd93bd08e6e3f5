//! Seeded task layouts for comparing allocators at scale (issue 16): a grid of square rooms
//! joined by doors, tasks at random points in the rooms, the vehicles' start poses side by side
//! in the first room. Every room can be reached: the doors include a spanning tree of the
//! room grid, and a third of the other walls get a door too, so there are loops.

use world::arena::wall;
use world::map::{Goal, StartPose, World};
use world::rng::Rng;

/// Side of a room, metres.
pub const ROOM_M: f64 = 4.0;
/// Width of a door, metres: the waypoint graph's 0.5 m clearance from each side leaves 0.6 m.
pub const DOOR_M: f64 = 1.6;
/// Tasks keep this far from the walls of their room, metres.
const MARGIN_M: f64 = 0.8;
/// Tasks and starts keep this far from each other, metres.
const SPACING_M: f64 = 0.6;
const THICK_M: f64 = 0.1;
/// The most vehicles a layout starts (a 3 x 3 block in the first room, less its centre).
pub const MAX_VEHICLES: usize = 8;

/// Why a layout was not made.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum LayoutError {
    /// Zero tasks, zero vehicles, or more vehicles than the first room holds.
    #[error("a layout needs 1 to {MAX_VEHICLES} vehicles and at least one task (got {vehicles} vehicles, {tasks} tasks)")]
    Size {
        /// Vehicles asked for.
        vehicles: usize,
        /// Tasks asked for.
        tasks: usize,
    },
}

/// A layout of `tasks` tasks and `vehicles` start poses, from `seed`. The rooms number about a
/// third of the tasks (at least four), in a near-square grid.
///
/// # Errors
/// [`LayoutError::Size`] for no task, no vehicle or more than [`MAX_VEHICLES`].
pub fn generate(seed: u64, tasks: usize, vehicles: usize) -> Result<World, LayoutError> {
    if tasks == 0 || vehicles == 0 || vehicles > MAX_VEHICLES {
        return Err(LayoutError::Size { vehicles, tasks });
    }
    let mut rng = Rng::new(seed);
    let rooms = tasks.div_ceil(3).max(4);
    let cols = (rooms as f64).sqrt().ceil() as usize;
    let rows = rooms.div_ceil(cols);
    let (len_n, len_e) = (rows as f64 * ROOM_M, cols as f64 * ROOM_M);
    let mut boxes = vec![
        wall("outer_south", [-THICK_M, -THICK_M], [0.0, len_e + THICK_M]),
        wall(
            "outer_north",
            [len_n, -THICK_M],
            [len_n + THICK_M, len_e + THICK_M],
        ),
        wall("outer_west", [0.0, -THICK_M], [len_n, 0.0]),
        wall("outer_east", [0.0, len_e], [len_n, len_e + THICK_M]),
    ];
    // Inner walls: between (r, c) and (r + 1, c) ("north" walls), and (r, c) and (r, c + 1)
    // ("east" walls). A random spanning tree opens doors first (Kruskal over shuffled edges).
    let mut edges: Vec<(usize, usize, bool)> = Vec::new();
    for r in 0..rows {
        for c in 0..cols {
            if r + 1 < rows {
                edges.push((r, c, true));
            }
            if c + 1 < cols {
                edges.push((r, c, false));
            }
        }
    }
    rng.shuffle(&mut edges);
    let mut parent: Vec<usize> = (0..rows * cols).collect();
    fn root(p: &mut [usize], mut i: usize) -> usize {
        while p[i] != i {
            p[i] = p[p[i]];
            i = p[i];
        }
        i
    }
    for &(r, c, north) in &edges {
        let a = r * cols + c;
        let b = if north { a + cols } else { a + 1 };
        let (ra, rb) = (root(&mut parent, a), root(&mut parent, b));
        let door = if ra != rb {
            parent[ra] = rb;
            true
        } else {
            rng.uniform(0.0, 1.0) < 1.0 / 3.0
        };
        let (n0, e0) = (r as f64 * ROOM_M, c as f64 * ROOM_M);
        let name = format!("wall_{r}_{c}_{}", if north { "n" } else { "e" });
        // The wall runs along one side of the room; a door leaves a gap at a random offset.
        let offset = rng.uniform(0.3, ROOM_M - DOOR_M - 0.3);
        let spans: Vec<(f64, f64)> = if door {
            vec![(0.0, offset), (offset + DOOR_M, ROOM_M)]
        } else {
            vec![(0.0, ROOM_M)]
        };
        for (k, (s0, s1)) in spans.into_iter().enumerate() {
            let b = if north {
                let n = n0 + ROOM_M;
                wall(
                    &format!("{name}{k}"),
                    [n - THICK_M / 2.0, e0 + s0],
                    [n + THICK_M / 2.0, e0 + s1],
                )
            } else {
                let e = e0 + ROOM_M;
                wall(
                    &format!("{name}{k}"),
                    [n0 + s0, e - THICK_M / 2.0],
                    [n0 + s1, e + THICK_M / 2.0],
                )
            };
            boxes.push(b);
        }
    }
    // Starts: a 3 x 3 block 1 m apart in room (0, 0), its centre left free.
    let starts: Vec<StartPose> = [
        (1, 1),
        (1, 2),
        (1, 3),
        (2, 1),
        (2, 3),
        (3, 1),
        (3, 2),
        (3, 3),
    ]
    .iter()
    .take(vehicles)
    .enumerate()
    .map(|(k, &(n, e))| StartPose {
        name: format!("start_{k}"),
        north_m: f64::from(n),
        east_m: f64::from(e),
        yaw_rad: 0.0,
        up_m: None,
    })
    .collect();
    let mut taken: Vec<(f64, f64)> = starts.iter().map(|s| (s.north_m, s.east_m)).collect();
    let mut goals = Vec::with_capacity(tasks);
    while goals.len() < tasks {
        let room = (rng.uniform(0.0, (rows * cols) as f64) as usize).min(rows * cols - 1);
        let (r, c) = (room / cols, room % cols);
        let n = r as f64 * ROOM_M + rng.uniform(MARGIN_M, ROOM_M - MARGIN_M);
        let e = c as f64 * ROOM_M + rng.uniform(MARGIN_M, ROOM_M - MARGIN_M);
        if taken
            .iter()
            .any(|&(tn, te)| (tn - n).hypot(te - e) < SPACING_M)
        {
            continue;
        }
        taken.push((n, e));
        goals.push(Goal {
            name: format!("task_{}", goals.len()),
            pos_ned_m: nalgebra::Vector3::new(n, e, -1.5),
        });
    }
    Ok(World {
        name: format!("layout_{tasks}t_{vehicles}v_{seed}"),
        floor_height_m: 0.0,
        ceiling_height_m: None,
        boxes,
        goals,
        starts,
        movers: Vec::new(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use team_link::graph::{GraphConfig, WaypointGraph};

    #[test]
    fn every_task_of_a_layout_is_reachable_from_every_start() {
        for (tasks, vehicles, seed) in [(5, 2, 1), (20, 4, 2), (50, 8, 3)] {
            let w = generate(seed, tasks, vehicles).expect("layout");
            assert_eq!((w.goals.len(), w.starts.len()), (tasks, vehicles));
            // The graph refuses a blocked node or an unreachable pair.
            let g = WaypointGraph::from_world(&w, &GraphConfig::default(), 1.5)
                .unwrap_or_else(|e| panic!("{tasks} tasks, seed {seed}: {e}"));
            let (s, t) = (g.starts(), g.tasks());
            assert!(s
                .iter()
                .all(|&a| t.iter().all(|&b| g.cost(a, b).is_finite())));
            // Walls matter: some pair's path is longer than the straight line.
            assert!(t.iter().any(|&a| t
                .iter()
                .any(|&b| g.cost(a, b) > 1.2 * g.nodes()[a].pos.dist(&g.nodes()[b].pos))));
        }
    }

    #[test]
    fn a_seed_gives_one_layout_and_sizes_are_checked() {
        assert_eq!(generate(7, 10, 3), generate(7, 10, 3));
        assert_ne!(generate(7, 10, 3), generate(8, 10, 3));
        assert!(generate(1, 0, 2).is_err());
        assert!(generate(1, 5, 9).is_err());
    }
}
