//! The waypoint graph (REFERENCE.md section 7): the map's task points and start poses as nodes,
//! edges weighted by the length of a collision-free path between them.
//!
//! Paths are found on a grid roadmap over the free space (walls and obstacles inflated by the
//! clearance; platforms are flown over, so they do not block), then shortened by cutting every
//! corner that a straight line clears. What is left are the intermediate waypoints a vehicle
//! needs where direct flight is blocked.

use std::cmp::Ordering;
use std::collections::BinaryHeap;
use world::{BoxKind, World};

/// A point of the map's plan, metres (x north, y east).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Point {
    /// North, metres.
    pub north_m: f64,
    /// East, metres.
    pub east_m: f64,
}

impl Point {
    /// A point.
    pub fn new(north_m: f64, east_m: f64) -> Self {
        Self { north_m, east_m }
    }

    /// Straight-line distance, metres.
    pub fn dist(&self, o: &Point) -> f64 {
        (self.north_m - o.north_m).hypot(self.east_m - o.east_m)
    }
}

/// What a node stands for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NodeKind {
    /// A task point (one of the map's goals).
    Task,
    /// A take-off point (one of the map's start poses).
    Start,
}

/// A node of the graph.
#[derive(Debug, Clone, PartialEq)]
pub struct Node {
    /// Name from the map.
    pub name: String,
    /// Task or start.
    pub kind: NodeKind,
    /// Position.
    pub pos: Point,
    /// Flight height from the map (tasks; starts use the mission's take-off height), metres up.
    pub height_m: f64,
}

/// How the roadmap is built.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GraphConfig {
    /// Walls and obstacles are inflated by this much, metres (vehicle radius plus margin).
    pub clearance_m: f64,
    /// Grid spacing of the roadmap, metres.
    pub grid_m: f64,
    /// A box whose top is at least this far below the lowest node's flight height is flown
    /// over (a barrier, a crate), so it does not block, metres.
    pub fly_over_m: f64,
}

impl Default for GraphConfig {
    fn default() -> Self {
        Self {
            clearance_m: 0.5,
            grid_m: 0.25,
            fly_over_m: 0.3,
        }
    }
}

/// Why a graph could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum GraphError {
    /// A node sits inside an inflated wall or obstacle.
    #[error("node `{0}` is closer than the clearance to a wall or obstacle")]
    Blocked(String),
    /// Two nodes have no collision-free path between them.
    #[error("no collision-free path from `{0}` to `{1}`")]
    Unreachable(String, String),
    /// Bad configuration.
    #[error("graph config: {0}")]
    Config(String),
    /// The map is too large for a roadmap at this grid spacing.
    #[error("the map spans {cells:.0} roadmap cells at {grid_m} m spacing; at most {MAX_GRID_CELLS} are built")]
    TooLarge {
        /// Cells the map would need.
        cells: f64,
        /// Grid spacing, metres.
        grid_m: f64,
    },
}

/// Most roadmap cells a map may need (500 m x 500 m at 0.25 m); a map file cannot make the
/// graph allocate more than this.
pub const MAX_GRID_CELLS: usize = 4_000_000;

/// An inflated plan-view rectangle.
#[derive(Debug, Clone, Copy)]
struct Rect {
    min: [f64; 2],
    max: [f64; 2],
}

impl Rect {
    fn contains(&self, p: &Point) -> bool {
        p.north_m > self.min[0]
            && p.north_m < self.max[0]
            && p.east_m > self.min[1]
            && p.east_m < self.max[1]
    }

    /// True when the segment a-b passes through the open rectangle (slab test).
    fn crosses(&self, a: &Point, b: &Point) -> bool {
        let (o, d) = (
            [a.north_m, a.east_m],
            [b.north_m - a.north_m, b.east_m - a.east_m],
        );
        let (mut t0, mut t1) = (0.0f64, 1.0f64);
        for k in 0..2 {
            if d[k].abs() < 1e-12 {
                if o[k] <= self.min[k] || o[k] >= self.max[k] {
                    return false;
                }
            } else {
                let (mut lo, mut hi) = ((self.min[k] - o[k]) / d[k], (self.max[k] - o[k]) / d[k]);
                if lo > hi {
                    std::mem::swap(&mut lo, &mut hi);
                }
                t0 = t0.max(lo);
                t1 = t1.min(hi);
                if t0 >= t1 {
                    return false;
                }
            }
        }
        true
    }
}

/// The free space of a map at flight height, for line-of-sight tests.
#[derive(Debug, Clone)]
pub struct FreeSpace {
    rects: Vec<Rect>,
    bounds: Rect,
}

impl FreeSpace {
    /// Walls and obstacles of `world` that reach above `over_m` (metres up; platforms never
    /// block), inflated by `clearance_m`.
    pub fn new(world: &World, clearance_m: f64, over_m: f64) -> Self {
        let mut bounds = Rect {
            min: [f64::MAX; 2],
            max: [f64::MIN; 2],
        };
        let mut rects = Vec::new();
        for b in &world.boxes {
            for k in 0..2 {
                bounds.min[k] = bounds.min[k].min(b.min_m[k]);
                bounds.max[k] = bounds.max[k].max(b.max_m[k]);
            }
            if b.kind != BoxKind::Platform && b.max_m[2] > over_m {
                rects.push(Rect {
                    min: [b.min_m[0] - clearance_m, b.min_m[1] - clearance_m],
                    max: [b.max_m[0] + clearance_m, b.max_m[1] + clearance_m],
                });
            }
        }
        Self { rects, bounds }
    }

    /// True when `p` is inside the map and clear of every inflated box.
    pub fn is_free(&self, p: &Point) -> bool {
        self.bounds.contains(p) && !self.rects.iter().any(|r| r.contains(p))
    }

    /// True when the straight segment a-b is clear.
    pub fn visible(&self, a: &Point, b: &Point) -> bool {
        !self.rects.iter().any(|r| r.crosses(a, b))
    }
}

/// The waypoint graph with all-pairs shortest paths.
#[derive(Debug, Clone)]
pub struct WaypointGraph {
    free: FreeSpace,
    grid: Grid,
    nodes: Vec<Node>,
    /// `cost[a][b]`: path length, metres.
    cost: Vec<Vec<f64>>,
    /// `paths[a][b]`: waypoints from a to b, both ends included.
    paths: Vec<Vec<Vec<Point>>>,
}

#[derive(PartialEq)]
struct Queued(f64, usize);
impl Eq for Queued {}
impl PartialOrd for Queued {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Queued {
    fn cmp(&self, o: &Self) -> Ordering {
        // Min-heap on distance.
        o.0.total_cmp(&self.0).then(o.1.cmp(&self.1))
    }
}

impl WaypointGraph {
    /// Builds the graph of `world`: its goals are the tasks, its start poses the starts;
    /// `flight_height_m` is the height given to starts.
    ///
    /// # Errors
    /// [`GraphError`] when a node is blocked or two nodes cannot reach each other.
    pub fn from_world(
        world: &World,
        config: &GraphConfig,
        flight_height_m: f64,
    ) -> Result<Self, GraphError> {
        if !(config.grid_m.is_finite() && config.grid_m >= 0.05) {
            return Err(GraphError::Config(format!(
                "grid_m {} must be at least 0.05",
                config.grid_m
            )));
        }
        if !(config.clearance_m.is_finite() && config.clearance_m >= 0.0) {
            return Err(GraphError::Config(format!(
                "clearance_m {} must be a non-negative number",
                config.clearance_m
            )));
        }
        if !(config.fly_over_m.is_finite() && config.fly_over_m >= 0.0) {
            return Err(GraphError::Config(format!(
                "fly_over_m {} must be a non-negative number",
                config.fly_over_m
            )));
        }
        let mut nodes: Vec<Node> = world
            .goals
            .iter()
            .map(|g| Node {
                name: g.name.clone(),
                kind: NodeKind::Task,
                pos: Point::new(g.pos_ned_m.x, g.pos_ned_m.y),
                height_m: -g.pos_ned_m.z,
            })
            .collect();
        nodes.extend(world.starts.iter().map(|s| Node {
            name: s.name.clone(),
            kind: NodeKind::Start,
            pos: Point::new(s.north_m, s.east_m),
            height_m: world.start_ground_m(s) + flight_height_m,
        }));
        // Flown over: boxes whose top is `fly_over_m` below the lowest flight height.
        let lowest_m = nodes
            .iter()
            .map(|n| n.height_m)
            .fold(f64::INFINITY, f64::min);
        let over_m = if lowest_m.is_finite() {
            lowest_m - config.fly_over_m
        } else {
            f64::NEG_INFINITY
        };
        let free = FreeSpace::new(world, config.clearance_m, over_m);
        if let Some(n) = nodes.iter().find(|n| !free.is_free(&n.pos)) {
            return Err(GraphError::Blocked(n.name.clone()));
        }
        let grid = Grid::new(&free, config.grid_m)?;
        let n = nodes.len();
        let mut cost = vec![vec![0.0; n]; n];
        let mut paths = vec![vec![Vec::new(); n]; n];
        for a in 0..n {
            let (dist, prev) = grid.dijkstra_from(&free, &nodes[a].pos);
            for b in 0..n {
                let path = if a == b {
                    vec![nodes[a].pos]
                } else if free.visible(&nodes[a].pos, &nodes[b].pos) {
                    vec![nodes[a].pos, nodes[b].pos]
                } else {
                    grid.detour(&free, (&dist, &prev), &nodes[a].pos, &nodes[b].pos)
                        .ok_or_else(|| {
                            GraphError::Unreachable(nodes[a].name.clone(), nodes[b].name.clone())
                        })?
                };
                cost[a][b] = path.windows(2).fold(0.0, |l, w| l + w[0].dist(&w[1]));
                paths[a][b] = path;
            }
        }
        Ok(Self {
            free,
            grid,
            nodes,
            cost,
            paths,
        })
    }

    /// A collision-free path from any free point `p` (a vehicle mid-leg) to node `to`: `p`,
    /// the intermediate waypoints, the node. `None` when `p` is not free or nothing connects.
    pub fn route_from(&self, p: Point, to: usize) -> Option<Vec<Point>> {
        let target = self.nodes.get(to)?.pos;
        if !self.free.is_free(&p) {
            return None;
        }
        if self.free.visible(&p, &target) {
            return Some(vec![p, target]);
        }
        let (dist, prev) = self.grid.dijkstra_from(&self.free, &p);
        self.grid.detour(&self.free, (&dist, &prev), &p, &target)
    }

    /// The nodes: tasks first (in map order), then starts.
    pub fn nodes(&self) -> &[Node] {
        &self.nodes
    }

    /// Indices of the task nodes.
    pub fn tasks(&self) -> Vec<usize> {
        self.kind_indices(NodeKind::Task)
    }

    /// Indices of the start nodes.
    pub fn starts(&self) -> Vec<usize> {
        self.kind_indices(NodeKind::Start)
    }

    fn kind_indices(&self, kind: NodeKind) -> Vec<usize> {
        (0..self.nodes.len())
            .filter(|&i| self.nodes[i].kind == kind)
            .collect()
    }

    /// Index of the node called `name`.
    pub fn index_of(&self, name: &str) -> Option<usize> {
        self.nodes.iter().position(|n| n.name == name)
    }

    /// Length of the collision-free path from `a` to `b`, metres.
    pub fn cost(&self, a: usize, b: usize) -> f64 {
        self.cost[a][b]
    }

    /// The path from `a` to `b`: `a`, the intermediate waypoints, `b`.
    pub fn path(&self, a: usize, b: usize) -> &[Point] {
        &self.paths[a][b]
    }
}

/// Removes every waypoint the path can skip with a clear straight line (string pulling).
fn shortcut(free: &FreeSpace, path: &[Point]) -> Vec<Point> {
    let mut out = vec![path[0]];
    let mut i = 0;
    while i + 1 < path.len() {
        let mut j = path.len() - 1;
        while j > i + 1 && !free.visible(&path[i], &path[j]) {
            j -= 1;
        }
        out.push(path[j]);
        i = j;
    }
    out
}

/// The grid roadmap: free cells, 8-connected where the straight step is clear.
#[derive(Debug, Clone)]
struct Grid {
    origin: Point,
    step_m: f64,
    cols: usize,
    cells: Vec<Option<Point>>,
}

impl Grid {
    fn new(free: &FreeSpace, step_m: f64) -> Result<Self, GraphError> {
        let b = free.bounds;
        let origin = Point::new(b.min[0], b.min[1]);
        let span = |k: usize| ((b.max[k] - b.min[k]) / step_m).ceil().max(0.0) + 1.0;
        let cells = span(0) * span(1);
        if !(cells.is_finite() && cells <= MAX_GRID_CELLS as f64) {
            return Err(GraphError::TooLarge {
                cells,
                grid_m: step_m,
            });
        }
        let (rows, cols) = (span(0) as usize, span(1) as usize);
        let mut cells = Vec::with_capacity(rows * cols);
        for r in 0..rows {
            for c in 0..cols {
                let p = Point::new(
                    origin.north_m + r as f64 * step_m,
                    origin.east_m + c as f64 * step_m,
                );
                cells.push(free.is_free(&p).then_some(p));
            }
        }
        Ok(Self {
            origin,
            step_m,
            cols,
            cells,
        })
    }

    fn neighbours(&self, i: usize) -> impl Iterator<Item = usize> + '_ {
        let (r, c) = ((i / self.cols) as i64, (i % self.cols) as i64);
        let rows = (self.cells.len() / self.cols) as i64;
        let cols = self.cols as i64;
        (-1i64..=1)
            .flat_map(move |dr| (-1i64..=1).map(move |dc| (dr, dc)))
            .filter(|&(dr, dc)| dr != 0 || dc != 0)
            .filter_map(move |(dr, dc)| {
                let (rr, cc) = (r + dr, c + dc);
                (rr >= 0 && rr < rows && cc >= 0 && cc < cols).then(|| (rr * cols + cc) as usize)
            })
    }

    /// Free cells a point can reach in a straight line, among those within two steps.
    fn attach(&self, free: &FreeSpace, p: &Point) -> Vec<usize> {
        let r = ((p.north_m - self.origin.north_m) / self.step_m).round() as i64;
        let c = ((p.east_m - self.origin.east_m) / self.step_m).round() as i64;
        let rows = (self.cells.len() / self.cols) as i64;
        let mut out = Vec::new();
        for rr in (r - 2).max(0)..=(r + 2).min(rows - 1) {
            for cc in (c - 2).max(0)..=(c + 2).min(self.cols as i64 - 1) {
                let i = (rr * self.cols as i64 + cc) as usize;
                if let Some(q) = self.cells[i] {
                    if free.visible(p, &q) {
                        out.push(i);
                    }
                }
            }
        }
        out
    }

    /// Distances and predecessors over the grid from `p` (`usize::MAX`: attached to `p`).
    fn dijkstra_from(&self, free: &FreeSpace, p: &Point) -> (Vec<f64>, Vec<usize>) {
        let mut dist = vec![f64::INFINITY; self.cells.len()];
        let mut prev = vec![usize::MAX; self.cells.len()];
        let mut heap = BinaryHeap::new();
        for i in self.attach(free, p) {
            if let Some(q) = self.cells[i] {
                dist[i] = p.dist(&q);
                heap.push(Queued(dist[i], i));
            }
        }
        while let Some(Queued(d, i)) = heap.pop() {
            if d > dist[i] {
                continue;
            }
            let Some(a) = self.cells[i] else { continue };
            for j in self.neighbours(i) {
                let Some(b) = self.cells[j] else { continue };
                let nd = d + a.dist(&b);
                if nd < dist[j] && free.visible(&a, &b) {
                    dist[j] = nd;
                    prev[j] = i;
                    heap.push(Queued(nd, j));
                }
            }
        }
        (dist, prev)
    }

    /// The path from `from` (the source of the search `dist`, `prev`) to `to` over the grid,
    /// string-pulled: `from`, the waypoints a straight line cannot skip, `to`.
    fn detour(
        &self,
        free: &FreeSpace,
        (dist, prev): (&[f64], &[usize]),
        from: &Point,
        to: &Point,
    ) -> Option<Vec<Point>> {
        let raw = self.route_to(free, dist, prev, to)?;
        let mut full = Vec::with_capacity(raw.len() + 2);
        full.push(*from);
        full.extend(raw);
        full.push(*to);
        Some(shortcut(free, &full))
    }

    /// Grid waypoints from the search's source to `target`, via the best attached cell.
    fn route_to(
        &self,
        free: &FreeSpace,
        dist: &[f64],
        prev: &[usize],
        target: &Point,
    ) -> Option<Vec<Point>> {
        let end = self
            .attach(free, target)
            .into_iter()
            .filter(|&i| dist[i].is_finite())
            .min_by(|&a, &b| {
                let da = dist[a] + self.cells[a].map_or(f64::INFINITY, |q| q.dist(target));
                let db = dist[b] + self.cells[b].map_or(f64::INFINITY, |q| q.dist(target));
                da.total_cmp(&db)
            })?;
        let mut out = Vec::new();
        let mut i = end;
        loop {
            out.push(self.cells[i]?);
            if prev[i] == usize::MAX {
                break;
            }
            i = prev[i];
        }
        out.reverse();
        Some(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_map_too_large_for_a_roadmap_is_refused_before_allocating() {
        // 10 km across: 1.6e9 cells at 0.25 m (found by the fuzz campaign as an abort).
        let w = World::from_toml(
            "name = \"huge\"\nfloor_height_m = 0.0\n\
             [[boxes]]\nname = \"a\"\nkind = \"wall\"\nmin_m = [-5000.0, -5000.0, 0.0]\nmax_m = [-4999.0, -4999.0, 2.4]\n\
             [[boxes]]\nname = \"b\"\nkind = \"wall\"\nmin_m = [4999.0, 4999.0, 0.0]\nmax_m = [5000.0, 5000.0, 2.4]\n\
             [[goals]]\nname = \"g\"\npos_m = [4.0, 0.0, 1.5]\n\
             [[starts]]\nname = \"s\"\npos_m = [0.0, 0.0]\n",
        )
        .expect("map");
        assert!(matches!(
            WaypointGraph::from_world(&w, &GraphConfig::default(), 1.5),
            Err(GraphError::TooLarge { .. })
        ));
    }

    #[test]
    fn a_barrier_below_the_flight_height_is_flown_over_and_a_wall_is_not() {
        let map = |top: f64| {
            World::from_toml(&format!(
                "name = \"b\"\nfloor_height_m = 0.0\n\
                 [[boxes]]\nname = \"room\"\nkind = \"wall\"\nmin_m = [-1.0, -4.0, 0.0]\nmax_m = [-0.9, 4.0, 2.4]\n\
                 [[boxes]]\nname = \"far\"\nkind = \"wall\"\nmin_m = [6.0, -4.0, 0.0]\nmax_m = [6.1, 4.0, 2.4]\n\
                 [[boxes]]\nname = \"across\"\nkind = \"wall\"\nmin_m = [2.0, -2.0, 0.0]\nmax_m = [2.2, 2.0, {top}]\n\
                 [[goals]]\nname = \"g\"\npos_m = [4.0, 0.0, 1.5]\n\
                 [[starts]]\nname = \"s\"\npos_m = [0.0, 0.0]\n"
            ))
            .expect("map")
        };
        let g = WaypointGraph::from_world(&map(0.9), &GraphConfig::default(), 1.5).expect("graph");
        let (goal, start) = (g.index_of("g").expect("g"), g.index_of("s").expect("s"));
        assert_eq!(
            g.path(start, goal).len(),
            2,
            "0.6 m under the flight height: over it"
        );
        let g = WaypointGraph::from_world(&map(1.4), &GraphConfig::default(), 1.5).expect("graph");
        assert!(g.path(start, goal).len() > 2, "0.1 m under it: round it");
    }

    #[test]
    fn paths_go_round_walls_and_are_near_the_true_shortest() {
        let w = World::default_arena();
        let g = WaypointGraph::from_world(&w, &GraphConfig::default(), 1.5).expect("graph");
        let free = FreeSpace::new(&w, GraphConfig::default().clearance_m, f64::NEG_INFINITY);
        let pad = g.index_of("pad").expect("pad");
        let room = g.index_of("room_platform").expect("room");
        let path = g.path(pad, room);
        assert!(path.len() > 2, "the divider is in the way: {path:?}");
        for s in path.windows(2) {
            assert!(free.visible(&s[0], &s[1]), "segment {s:?} is blocked");
        }
        // Pad (1.1, 1.1) up the corridor, round the divider's end (8.7, 2.1..2.3) and back
        // south through the door: at least the detour's straight legs.
        let lower = Point::new(1.1, 1.1).dist(&Point::new(9.2, 2.2))
            + Point::new(9.2, 2.2).dist(&Point::new(5.0, 4.1))
            + Point::new(5.0, 4.1).dist(&Point::new(2.6, 4.1));
        let c = g.cost(pad, room);
        assert!(c >= lower - 0.5 && c < lower * 1.1, "{c} vs {lower}");
        // Symmetric, zero on the diagonal, triangle inequality within grid error.
        let n = g.nodes().len();
        for a in 0..n {
            assert_eq!(g.cost(a, a), 0.0);
            for b in 0..n {
                assert!((g.cost(a, b) - g.cost(b, a)).abs() < 0.05 * g.cost(a, b).max(1.0));
                for k in 0..n {
                    assert!(g.cost(a, b) <= (g.cost(a, k) + g.cost(k, b)) * 1.05 + 1e-9);
                }
            }
        }
    }

    #[test]
    fn a_route_from_a_point_mid_corridor_goes_round_the_divider() {
        let w = World::default_arena();
        let g = WaypointGraph::from_world(&w, &GraphConfig::default(), 1.5).expect("graph");
        let free = FreeSpace::new(&w, GraphConfig::default().clearance_m, f64::NEG_INFINITY);
        let room = g.index_of("room_platform").expect("room");
        let p = Point::new(5.0, 1.1);
        let path = g.route_from(p, room).expect("route");
        assert_eq!(path[0], p);
        assert!(path.len() > 2);
        for s in path.windows(2) {
            assert!(free.visible(&s[0], &s[1]));
        }
        // Inside a wall: no route.
        assert_eq!(g.route_from(Point::new(4.0, 2.2), room), None);
    }

    #[test]
    fn a_node_in_a_wall_is_refused() {
        let mut w = World::default_arena();
        w.goals[0].pos_ned_m.x = 10.4; // inside the north wall's clearance
        let e = WaypointGraph::from_world(&w, &GraphConfig::default(), 1.5).expect_err("blocked");
        assert_eq!(e, GraphError::Blocked("corridor_north".into()));
    }
}
