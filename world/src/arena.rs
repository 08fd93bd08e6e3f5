//! Seeded arenas of the obstacle kinds a policy must handle (issue 12): corridors 1.5-2.5 m
//! wide, offset walls with gaps at opposite ends, pillars (some on the line between goals),
//! barriers to fly over, platforms to climb onto and off, and crates. Each arena is an
//! ordinary map ([`World`]); [`World::to_toml`] writes it in the map format, so validation and
//! tests load generated arenas like any other map file.
//!
//! The route is a loop of cells, one feature and one goal per cell: north along the west lane,
//! round the end of a divider, south along the east lane, so both ends of the route are near
//! the start. Every feature kind appears once in each run of six cells, in an order drawn
//! from the seed. Goals
//! stay at least 0.7 m from every box in plan (platforms excepted: goals hover over them),
//! and every obstacle a vehicle cannot fly over leaves a way around it, which
//! `team/tests/integration/arenas.rs` checks with the waypoint graph.

use crate::map::{BoxKind, Goal, MapBox, StartPose, World};
use crate::rng::Rng;
use nalgebra::Vector3;
use std::fmt::Write;

/// Height of the walls (and of pillars), metres.
pub const WALL_HEIGHT_M: f64 = 2.4;
/// Height above the ground at which goals are flown, metres.
pub const FLIGHT_HEIGHT_M: f64 = 1.5;
/// The tallest barrier or crate; at [`FLIGHT_HEIGHT_M`] the vehicle passes 0.5 m above it.
pub const LOW_OBSTACLE_MAX_M: f64 = 1.0;
const THICK_M: f64 = 0.1;
/// Thickness of the wall between the two lanes, metres.
const DIVIDER_M: f64 = 0.2;
/// Open floor at the south end (the start, and where the lanes meet), metres.
const SOUTH_M: f64 = 1.5;
/// Open floor north of the cells, metres.
const TURN_M: f64 = 0.6;

/// The obstacle kind of one cell.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Feature {
    /// Two walls along the route, 1.5-2.5 m apart; the goal is inside.
    Corridor,
    /// Two walls across the arena, each with a gap at the opposite end to the other's.
    OffsetWalls,
    /// A pillar, on the line between the previous goal and this one in two cases of three.
    Pillar,
    /// A low wall across the whole arena, flown over.
    Barrier,
    /// A raised floor with the goal above it: climb onto it, and off it towards the next.
    Platform,
    /// A crate beside the route, before a goal lower than the flight height (a descent).
    Crate,
    /// A beam across the lane (it does not stand on the floor), its underside 1.6-2.1 m up,
    /// with the goal beyond it low enough to be reached under it. With
    /// [`ArenaConfig::overhangs`] only.
    Beam,
    /// A table on the line to the goal (a top on four thin legs that the scan at flight
    /// height does not see), the goal beyond it lower than the flight height. With
    /// [`ArenaConfig::overhangs`] only.
    Table,
}

/// Every feature of the planar arenas, in a fixed order (the generator shuffles it per seed).
pub const FEATURES: [Feature; 6] = [
    Feature::Corridor,
    Feature::OffsetWalls,
    Feature::Pillar,
    Feature::Barrier,
    Feature::Platform,
    Feature::Crate,
];

/// ... and with [`ArenaConfig::overhangs`]: what hangs and what stands on legs too.
pub const FEATURES_3D: [Feature; 8] = {
    let mut all = [Feature::Beam; 8];
    let mut k = 0;
    while k < FEATURES.len() {
        all[k] = FEATURES[k];
        k += 1;
    }
    all[7] = Feature::Table;
    all
};

impl Feature {
    /// Name used in box and goal names, and in per-feature failure counts.
    pub fn name(self) -> &'static str {
        match self {
            Feature::Corridor => "corridor",
            Feature::OffsetWalls => "gap",
            Feature::Pillar => "pillar",
            Feature::Barrier => "barrier",
            Feature::Platform => "platform",
            Feature::Crate => "crate",
            Feature::Beam => "beam",
            Feature::Table => "table",
        }
    }

    /// The feature a generated goal belongs to, from its name (`g3_pillar` -> Pillar).
    pub fn of_goal(goal_name: &str) -> Option<Feature> {
        let tail = goal_name.rsplit('_').next()?;
        FEATURES_3D.into_iter().find(|f| f.name() == tail)
    }
}

/// The shape of generated arenas.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArenaConfig {
    /// Cells (and goals) along the route; at least 1.
    pub cells: usize,
    /// Also beams and tables ([`FEATURES_3D`], blocks of eight cells), under a ceiling at
    /// 3.0-3.3 m. Off by default, so that the planar arenas (the training and test sets so
    /// far) stay what they were.
    pub overhangs: bool,
}

impl Default for ArenaConfig {
    fn default() -> Self {
        Self {
            cells: 6,
            overhangs: false,
        }
    }
}

impl ArenaConfig {
    /// Arenas with overhangs: one of each of the eight features.
    pub fn with_overhangs() -> Self {
        Self {
            cells: FEATURES_3D.len(),
            overhangs: true,
        }
    }
}

/// A lane of the loop in plan: `u` along the direction of flight, `v` across, from the lane's
/// west face (`v` = 0) to its east face (`v` = width).
#[derive(Debug, Clone, Copy)]
struct Lane {
    /// North of `u` = 0, metres.
    x_origin_m: f64,
    /// +1 northbound, -1 southbound.
    dir: f64,
    /// East of `v` = 0, metres.
    y_lo_m: f64,
    /// Width, metres.
    width_m: f64,
}

impl Lane {
    fn to_map(self, u: f64, v: f64) -> [f64; 2] {
        [self.x_origin_m + self.dir * u, self.y_lo_m + v]
    }

    fn to_lane(self, p: [f64; 2]) -> [f64; 2] {
        [(p[0] - self.x_origin_m) * self.dir, p[1] - self.y_lo_m]
    }
}

/// Builds one cell's boxes and goal.
struct Builder {
    rng: Rng,
    lane: Lane,
    boxes: Vec<MapBox>,
    goals: Vec<Goal>,
    /// The previous goal in plan, map frame (north, east): the start for the first cell.
    prev: [f64; 2],
}

impl Builder {
    /// A box given in lane coordinates (`[u, v, up]` corners, in any order along `u`).
    fn add(&mut self, name: String, kind: BoxKind, a: [f64; 3], b: [f64; 3]) {
        let (pa, pb) = (self.lane.to_map(a[0], a[1]), self.lane.to_map(b[0], b[1]));
        self.boxes.push(MapBox {
            name,
            kind,
            min_m: [pa[0].min(pb[0]), pa[1].min(pb[1]), a[2].min(b[2])],
            max_m: [pa[0].max(pb[0]), pa[1].max(pb[1]), a[2].max(b[2])],
        });
    }

    /// A goal at lane coordinates (`u`, `v`), `up_m` above the floor.
    fn goal(&mut self, i: usize, f: Feature, u: f64, v: f64, up_m: f64) {
        let p = self.lane.to_map(u, v);
        self.goals.push(Goal {
            name: format!("g{i}_{}", f.name()),
            pos_ned_m: Vector3::new(p[0], p[1], -up_m),
        });
        self.prev = p;
    }

    /// The previous goal in lane coordinates.
    fn prev_local(&self) -> [f64; 2] {
        self.lane.to_lane(self.prev)
    }

    /// A `v` at least `margin_m` from both faces of the lane.
    fn across(&mut self, margin_m: f64) -> f64 {
        self.rng.uniform(margin_m, self.lane.width_m - margin_m)
    }

    /// Fills the cell from `x0` of length `len` along the lane (lane coordinates: `x` is `u`,
    /// `y` is `v`); `i` numbers the cell.
    fn cell(&mut self, i: usize, f: Feature, x0: f64, len: f64, gap_west: bool) {
        let w = self.lane.width_m;
        let name = |s: &str| format!("c{i}_{s}");
        let x_goal = x0 + len - 0.7;
        match f {
            Feature::Corridor => {
                // Between the outer wall and a wall along the lane, 1.5-2.5 m from it (the
                // divider may not run beside this cell).
                let cw = self.rng.uniform(1.5, 2.5);
                let west = self.lane.dir > 0.0;
                let (x_a, x_b) = (x0 + 0.3, x0 + len - 0.3);
                let (y, c) = if west {
                    (cw, cw / 2.0)
                } else {
                    (w - cw - THICK_M, w - cw / 2.0)
                };
                self.add(
                    name("corridor_wall"),
                    BoxKind::Wall,
                    [x_a, y, 0.0],
                    [x_b, y + THICK_M, WALL_HEIGHT_M],
                );
                self.goal(i, f, x0 + len / 2.0, c, FLIGHT_HEIGHT_M);
            }
            Feature::OffsetWalls => {
                let mut west = gap_west;
                for (k, frac) in [0.25, 0.55].into_iter().enumerate() {
                    let gap = self.rng.uniform(1.5, 2.5f64.min(w - 1.2));
                    let x = x0 + len * frac;
                    let (y_a, y_b) = if west { (gap, w) } else { (0.0, w - gap) };
                    self.add(
                        name(&format!("wall{k}")),
                        BoxKind::Wall,
                        [x - 0.1, y_a, 0.0],
                        [x + 0.1, y_b, WALL_HEIGHT_M],
                    );
                    west = !west;
                }
                // Beyond the second wall, on the side away from its gap.
                let y = if west { 1.3 } else { w - 1.3 };
                self.goal(i, f, x_goal, y, FLIGHT_HEIGHT_M);
            }
            Feature::Pillar => {
                let side = self.rng.uniform(0.45, 0.65);
                let y_goal = self.across(1.3);
                let on_line = self.rng.uniform(0.0, 1.0) < 2.0 / 3.0;
                let prev = self.prev_local();
                // The midpoint of the leg, or beside it (never closer than 0.7 m to a goal).
                let (mx, my) = ((prev[0] + x_goal) / 2.0, (prev[1] + y_goal) / 2.0);
                let my = if on_line {
                    my
                } else if my > w / 2.0 {
                    my - 1.2
                } else {
                    my + 1.2
                };
                let my = my.clamp(1.2, w - 1.2);
                let mx = mx.clamp(x0 + 0.4, x_goal - 0.7 - side);
                let label = if on_line { "pillar_on_line" } else { "pillar" };
                self.add(
                    name(label),
                    BoxKind::Obstacle,
                    [mx - side / 2.0, my - side / 2.0, 0.0],
                    [mx + side / 2.0, my + side / 2.0, WALL_HEIGHT_M],
                );
                self.goal(i, f, x_goal, y_goal, FLIGHT_HEIGHT_M);
            }
            Feature::Barrier => {
                let h = self.rng.uniform(0.7, 0.9);
                let x = x0 + len / 2.0;
                self.add(
                    name("barrier"),
                    BoxKind::Wall,
                    [x - 0.1, 0.0, 0.0],
                    [x + 0.1, w, h],
                );
                let y = self.across(1.3);
                self.goal(i, f, x_goal, y, FLIGHT_HEIGHT_M);
            }
            Feature::Platform => {
                let h = self.rng.uniform(0.5, 0.8);
                let half = self.rng.uniform(1.0, 1.4);
                let half = half.min(w / 2.0 - 0.2);
                let c = self.across(half + 0.1);
                let (x_a, x_b) = (x0 + 0.8, x0 + len - 0.2);
                self.add(
                    name("platform"),
                    BoxKind::Platform,
                    [x_a, c - half, 0.0],
                    [x_b, c + half, h],
                );
                // Over the platform, at the flight height above its top (under the walls).
                let up = (h + FLIGHT_HEIGHT_M).min(WALL_HEIGHT_M - 0.3);
                self.goal(i, f, (x_a + x_b) / 2.0, c, up);
            }
            Feature::Crate => {
                let size = self.rng.uniform(0.6, 0.9);
                let h = self.rng.uniform(0.6, LOW_OBSTACLE_MAX_M);
                let y_goal = self.across(1.3);
                let prev = self.prev_local();
                // Beside the leg, 0.9-1.2 m off its line, half-way along.
                let off = self.rng.uniform(0.9, 1.2);
                let my = (prev[1] + y_goal) / 2.0;
                let my = if my + off + size < w - 0.3 {
                    my + off
                } else {
                    my - off
                };
                let my = my.clamp(0.2 + size / 2.0, w - 0.2 - size / 2.0);
                let mx = (x0 + 0.4 + size / 2.0).max((prev[0] + x_goal) / 2.0);
                let mx = mx.min(x_goal - 0.7 - size / 2.0);
                self.add(
                    name("crate"),
                    BoxKind::Obstacle,
                    [mx - size / 2.0, my - size / 2.0, 0.0],
                    [mx + size / 2.0, my + size / 2.0, h],
                );
                // A descent: the goal is lower than the flight height.
                let up = self.rng.uniform(1.0, 1.3);
                self.goal(i, f, x_goal, y_goal, up);
            }
            Feature::Beam => {
                let under = self.rng.uniform(1.6, 2.1);
                let depth = self.rng.uniform(0.15, 0.3);
                let x = x0 + len / 2.0;
                self.add(
                    name("beam"),
                    BoxKind::Obstacle,
                    [x - depth / 2.0, 0.0, under],
                    [x + depth / 2.0, w, (under + 0.25).min(WALL_HEIGHT_M)],
                );
                // Low enough that the vehicle (0.8 m tall) passes under with 0.1 m to
                // spare, and 0.6 m up at least.
                let up = self.rng.uniform(0.6, under - 0.9);
                let y = self.across(1.3);
                self.goal(i, f, x_goal, y, up);
            }
            Feature::Table => {
                let (tl, tw) = (self.rng.uniform(1.0, 1.6), self.rng.uniform(0.7, 1.0));
                let top = self.rng.uniform(0.7, 0.8);
                let y_goal = self.across(1.3);
                let prev = self.prev_local();
                // On the line of the leg, half-way, clear of the goal by 0.7 m.
                let mx =
                    ((prev[0] + x_goal) / 2.0).clamp(x0 + 0.3 + tl / 2.0, x_goal - 0.7 - tl / 2.0);
                let my = ((prev[1] + y_goal) / 2.0).clamp(0.2 + tw / 2.0, w - 0.2 - tw / 2.0);
                let (ua, ub) = (mx - tl / 2.0, mx + tl / 2.0);
                let (va, vb) = (my - tw / 2.0, my + tw / 2.0);
                self.add(
                    name("table_top"),
                    BoxKind::Obstacle,
                    [ua, va, top - 0.04],
                    [ub, vb, top],
                );
                const LEG_M: f64 = 0.05;
                for (k, (u, v)) in [
                    (ua, va),
                    (ua, vb - LEG_M),
                    (ub - LEG_M, va),
                    (ub - LEG_M, vb - LEG_M),
                ]
                .into_iter()
                .enumerate()
                {
                    self.add(
                        name(&format!("table_leg{k}")),
                        BoxKind::Obstacle,
                        [u, v, 0.0],
                        [u + LEG_M, v + LEG_M, top - 0.04],
                    );
                }
                // A descent past the table: the goal is lower than the flight height.
                let up = self.rng.uniform(1.0, 1.3);
                self.goal(i, f, x_goal, y_goal, up);
            }
        }
    }
}

/// Generates the arena of `seed`.
pub fn generate(seed: u64, config: &ArenaConfig) -> World {
    let mut rng = Rng::new(seed ^ 0xA2E4_A000);
    let width_m = rng.uniform(7.0, 8.5);
    let cells = config.cells.max(1);
    // The feature order: a shuffle of the features per block of as many cells.
    let mut order = Vec::with_capacity(cells);
    while order.len() < cells {
        if config.overhangs {
            let mut block = FEATURES_3D;
            rng.shuffle(&mut block);
            order.extend(block);
        } else {
            let mut block = FEATURES;
            rng.shuffle(&mut block);
            order.extend(block);
        }
    }
    order.truncate(cells);
    // Two lanes, west northbound and east southbound: both ends of the route are near the
    // start, so a route flown in reverse starts with a short leg too.
    let lane_w = (width_m - 2.0 * THICK_M - DIVIDER_M) / 2.0;
    let (west_cells, east_cells) = (cells.div_ceil(2), cells / 2);
    let lens: Vec<f64> = order
        .iter()
        .map(|f| match f {
            Feature::OffsetWalls => rng.uniform(4.0, 4.8),
            Feature::Platform => rng.uniform(3.2, 4.0),
            // The table and 0.7 m of floor either side of it before the goal.
            Feature::Table => rng.uniform(3.4, 4.2),
            _ => rng.uniform(3.0, 4.0),
        })
        .collect();
    let west_len: f64 = lens[..west_cells].iter().sum();
    let east_len: f64 = lens[west_cells..].iter().sum();
    let x_top = SOUTH_M + west_len.max(east_len);
    let length_m = x_top + TURN_M + THICK_M;
    // The divider runs only beside the middle cells: the lanes' first and last cells share
    // open floor, so no leg (the turn, or the start to the route's last goal) has a wall
    // straight across it with its goal behind, a trap for any potential-field controller.
    let divider = (east_cells > 0).then(|| {
        let west_mid = (SOUTH_M + lens[0], SOUTH_M + west_len - lens[west_cells - 1]);
        let east_mid = (x_top - east_len + lens[cells - 1], x_top - lens[west_cells]);
        (west_mid.0.max(east_mid.0), west_mid.1.min(east_mid.1))
    });
    let west = Lane {
        x_origin_m: SOUTH_M,
        dir: 1.0,
        y_lo_m: THICK_M,
        width_m: lane_w,
    };
    let east = Lane {
        x_origin_m: x_top,
        dir: -1.0,
        y_lo_m: THICK_M + lane_w + DIVIDER_M,
        width_m: lane_w,
    };
    let start = [0.8, THICK_M + lane_w / 2.0];
    let mut b = Builder {
        rng,
        lane: west,
        boxes: Vec::new(),
        goals: Vec::new(),
        prev: start,
    };
    let mut gap_west = b.rng.uniform(0.0, 1.0) < 0.5;
    let mut u0 = 0.0;
    for (i, f) in order.into_iter().enumerate() {
        if i == west_cells {
            b.lane = east;
            u0 = 0.0;
        }
        let len = lens[i];
        b.cell(i, f, u0, len, gap_west);
        if f == Feature::OffsetWalls {
            gap_west = !gap_west;
        }
        u0 += len;
    }
    let mut boxes = vec![
        wall("wall_south", [0.0, 0.0], [THICK_M, width_m]),
        wall("wall_north", [length_m - THICK_M, 0.0], [length_m, width_m]),
        wall("wall_west", [THICK_M, 0.0], [length_m - THICK_M, THICK_M]),
        wall(
            "wall_east",
            [THICK_M, width_m - THICK_M],
            [length_m - THICK_M, width_m],
        ),
    ];
    if let Some((from, to)) = divider.filter(|(from, to)| to - from > 0.5) {
        let y = THICK_M + lane_w;
        boxes.push(wall("divider", [from, y], [to, y + DIVIDER_M]));
    }
    boxes.extend(b.boxes);
    let mut world = World {
        name: format!("generated_{seed}"),
        floor_height_m: 0.0,
        ceiling_height_m: None,
        boxes,
        goals: b.goals,
        starts: Vec::new(),
        movers: Vec::new(),
    };
    if config.overhangs {
        world.ceiling_height_m = Some(b.rng.uniform(3.0, 3.3));
        world.name = format!("generated_3d_{seed}");
    }
    // The take-off pose, then one under each goal for restarts after a failure.
    let yaw_rad = world_yaw(&mut b.rng);
    world.starts.push(StartPose {
        name: "start".into(),
        north_m: start[0],
        east_m: start[1],
        yaw_rad,
        up_m: None,
    });
    // Not over a platform: a take-off from its top would start inside it.
    let unders: Vec<StartPose> = world
        .goals
        .iter()
        .filter(|g| world.ground_height_m(g.pos_ned_m.x, g.pos_ned_m.y) <= world.floor_height_m)
        .map(|g| StartPose {
            name: format!("under_{}", g.name),
            north_m: g.pos_ned_m.x,
            east_m: g.pos_ned_m.y,
            yaw_rad: 0.0,
            up_m: None,
        })
        .collect();
    world.starts.extend(unders);
    world
}

/// A heading within 30 degrees of north, clockwise positive.
fn world_yaw(rng: &mut Rng) -> f64 {
    rng.uniform(-30.0, 30.0).to_radians()
}

/// A wall of [`WALL_HEIGHT_M`] on the floor over the plan rectangle `min`..`max` (north, east).
pub fn wall(name: &str, min: [f64; 2], max: [f64; 2]) -> MapBox {
    MapBox {
        name: name.into(),
        kind: BoxKind::Wall,
        min_m: [min[0], min[1], 0.0],
        max_m: [max[0], max[1], WALL_HEIGHT_M],
    }
}

impl World {
    /// The map in the map-file format (`world/maps/README.md`); `World::from_toml` reads it
    /// back to an equal map, up to the millimetre the numbers are written with.
    pub fn to_toml(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(s, "name = {:?}", self.name);
        let _ = writeln!(s, "floor_height_m = {:.3}", self.floor_height_m);
        if let Some(c) = self.ceiling_height_m {
            let _ = writeln!(s, "ceiling_height_m = {c:.3}");
        }
        let v = |a: &[f64; 3]| format!("[{:.3}, {:.3}, {:.3}]", a[0], a[1], a[2]);
        for b in &self.boxes {
            let kind = match b.kind {
                BoxKind::Wall => "wall",
                BoxKind::Obstacle => "obstacle",
                BoxKind::Platform => "platform",
            };
            let _ = write!(
                s,
                "\n[[boxes]]\nname = {:?}\nkind = \"{kind}\"\nmin_m = {}\nmax_m = {}\n",
                b.name,
                v(&b.min_m),
                v(&b.max_m)
            );
        }
        for g in &self.goals {
            let p = [g.pos_ned_m.x, g.pos_ned_m.y, -g.pos_ned_m.z];
            let _ = write!(s, "\n[[goals]]\nname = {:?}\npos_m = {}\n", g.name, v(&p));
        }
        for st in &self.starts {
            let up = st.up_m.map(|u| format!(", {u:.3}")).unwrap_or_default();
            let _ = write!(
                s,
                "\n[[starts]]\nname = {:?}\npos_m = [{:.3}, {:.3}{up}]\nyaw_deg = {:.3}\n",
                st.name,
                st.north_m,
                st.east_m,
                st.yaw_rad.to_degrees()
            );
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Distance in plan from a goal to a box, metres (0 over it).
    fn plan_distance_m(g: &Goal, b: &MapBox) -> f64 {
        (0..2)
            .map(|k| {
                let p = g.pos_ned_m[k];
                (b.min_m[k] - p).max(p - b.max_m[k]).max(0.0).powi(2)
            })
            .sum::<f64>()
            .sqrt()
    }

    #[test]
    fn arenas_load_back_have_every_feature_and_differ_by_seed() {
        for seed in 0..50 {
            let w = generate(seed, &ArenaConfig::default());
            let back = World::from_toml(&w.to_toml())
                .unwrap_or_else(|e| panic!("seed {seed}: {e}\n{}", w.to_toml()));
            assert_eq!(back.boxes.len(), w.boxes.len());
            assert_eq!(back.goals.len(), 6);
            for f in FEATURES {
                assert!(
                    w.goals.iter().any(|g| Feature::of_goal(&g.name) == Some(f)),
                    "seed {seed} lacks {f:?}"
                );
            }
            // Goals keep 0.7 m in plan from every box but platforms.
            for g in &w.goals {
                for b in w.boxes.iter().filter(|b| b.kind != BoxKind::Platform) {
                    let d = plan_distance_m(g, b);
                    assert!(
                        d >= 0.69,
                        "seed {seed}: {} is {d:.2} m from {}",
                        g.name,
                        b.name
                    );
                }
            }
        }
        assert_ne!(
            generate(1, &ArenaConfig::default()),
            generate(2, &ArenaConfig::default())
        );
        assert_eq!(
            generate(7, &ArenaConfig::default()),
            generate(7, &ArenaConfig::default())
        );
    }

    #[test]
    fn arenas_with_overhangs_have_beams_tables_and_a_ceiling_that_a_vehicle_fits_under() {
        const TALL_M: f64 = 0.8;
        for seed in 0..50 {
            let w = generate(seed, &ArenaConfig::with_overhangs());
            let back = World::from_toml(&w.to_toml())
                .unwrap_or_else(|e| panic!("seed {seed}: {e}\n{}", w.to_toml()));
            assert_eq!(back.boxes.len(), w.boxes.len());
            assert!(back.ceiling_height_m.is_some());
            assert_eq!(w.goals.len(), 8);
            for f in FEATURES_3D {
                assert!(
                    w.goals.iter().any(|g| Feature::of_goal(&g.name) == Some(f)),
                    "seed {seed} lacks {f:?}"
                );
            }
            let ceiling = w.ceiling_height_m.expect("a ceiling");
            assert!((3.0..=3.3).contains(&ceiling));
            for g in &w.goals {
                let up = -g.pos_ned_m.z;
                assert!(up + TALL_M + 0.1 < ceiling, "seed {seed}: {}", g.name);
                // Clear in plan of whatever reaches its height, overhangs above it excepted.
                for b in w
                    .boxes
                    .iter()
                    .filter(|b| b.kind != BoxKind::Platform && b.min_m[2] < up + TALL_M)
                {
                    let d = plan_distance_m(g, b);
                    assert!(
                        d >= 0.69,
                        "seed {seed}: {} {d:.2} m from {}",
                        g.name,
                        b.name
                    );
                }
            }
            // A beam hangs (1.6 m up at least) and its goal passes under it with 0.1 m.
            for b in w.boxes.iter().filter(|b| b.name.ends_with("_beam")) {
                assert!(
                    b.min_m[2] >= 1.6 && b.max_m[2] <= WALL_HEIGHT_M,
                    "{}",
                    b.name
                );
                let cell = b.name.trim_end_matches("_beam").trim_start_matches('c');
                let g = w
                    .goals
                    .iter()
                    .find(|g| g.name == format!("g{cell}_beam"))
                    .expect("its goal");
                assert!(-g.pos_ned_m.z + TALL_M + 0.1 <= b.min_m[2] + 1e-9);
            }
            // A table's top stands on its legs: the floor under its middle is the top.
            for b in w.boxes.iter().filter(|b| b.name.ends_with("_table_top")) {
                let (n, e) = (
                    (b.min_m[0] + b.max_m[0]) / 2.0,
                    (b.min_m[1] + b.max_m[1]) / 2.0,
                );
                assert!((w.surface_below_m(n, e, 2.0) - b.max_m[2]).abs() < 1e-9);
                assert!(b.min_m[2] > 0.5);
            }
        }
        // The planar arenas are what they were: no overhang, no ceiling.
        let planar = generate(3, &ArenaConfig::default());
        assert!(planar.ceiling_height_m.is_none());
        assert!(planar.boxes.iter().all(|b| b.min_m[2] == 0.0));
    }

    #[test]
    fn corridors_gaps_and_low_obstacles_are_in_range() {
        for seed in 0..50 {
            let w = generate(
                seed,
                &ArenaConfig {
                    cells: 12,
                    ..ArenaConfig::default()
                },
            );
            // Across a corridor goal, the walls on either side are 1.5-2.5 m apart.
            for g in w
                .goals
                .iter()
                .filter(|g| Feature::of_goal(&g.name) == Some(Feature::Corridor))
            {
                let across = |dir: f64| {
                    crate::map::raycast(&w, &g.pos_ned_m, &Vector3::new(0.0, dir, 0.0))
                        .expect("a wall")
                };
                let width = across(1.0) + across(-1.0);
                assert!(
                    (1.5..=2.5).contains(&width),
                    "seed {seed}: corridor {width}"
                );
            }
            for b in w
                .boxes
                .iter()
                .filter(|b| b.name.ends_with("barrier") || b.name.ends_with("crate"))
            {
                assert!(b.max_m[2] <= LOW_OBSTACLE_MAX_M, "{}", b.name);
            }
        }
    }
}
