//! The mission: take off, visit the map's goals in order, come back the same way, land.
//!
//! Between two waypoints that cannot see each other the mission routes through the map's
//! waypoint graph (`team_link::graph`, the roadmap the team layer plans on): the corners of the
//! collision-free path become pass-through waypoints ("via"), accepted within
//! [`VIA_PASS_M`]. Guidance then only ever flies towards a point it can see.

use policy::obs::EstState;
use team_link::graph::{GraphConfig, WaypointGraph};
use world::World;

/// A pass-through waypoint counts as reached this close (horizontally), metres: the graph's
/// corners sit at its clearance from an obstacle, nearer than guidance may fly.
pub const VIA_PASS_M: f32 = 0.8;

/// One waypoint of the mission.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Waypoint {
    /// Name (a goal's name, or "home").
    pub name: String,
    /// Position, local NED, metres.
    pub pos_ned_m: [f32; 3],
    /// True for the map's goals (the way back is not counted as goals).
    pub is_goal: bool,
    /// A corner of a planned path, passed within [`VIA_PASS_M`] rather than reached.
    #[serde(default)]
    pub via: bool,
}

/// Clearances the mission's roadmap is tried at, widest first, metres. A passage narrower
/// than twice the safety layer's emergency range (0.6 m) makes the override fire from both
/// walls, so routes keep 0.7 m where the map allows it; the team layer's 0.5 m is the last
/// resort.
const ROUTE_CLEARANCES_M: [f64; 3] = [0.7, 0.6, 0.5];

/// The map's waypoint graph, as missions route on it: at the widest clearance at which every
/// node reaches every other (None when none does; missions then fly direct).
pub fn graph_of(world: &World, takeoff_height_m: f32) -> Option<WaypointGraph> {
    ROUTE_CLEARANCES_M.iter().find_map(|&c| {
        let config = GraphConfig {
            clearance_m: c,
            ..GraphConfig::default()
        };
        WaypointGraph::from_world(world, &config, f64::from(takeoff_height_m)).ok()
    })
}

/// The graph node of the map's start pose `start` (the graph numbers the goals in map order,
/// then the starts; a goal's node is its index).
pub fn start_node(world: &World, start: usize) -> usize {
    world.goals.len() + start
}

/// The corners of the graph's path from node `from` to node `to`, at height `down_m` (NED),
/// without the two ends; empty when the two see each other or either is unknown.
pub fn vias(graph: &WaypointGraph, from: usize, to: usize, down_m: f32) -> Vec<[f32; 3]> {
    if from >= graph.nodes().len() || to >= graph.nodes().len() {
        return Vec::new();
    }
    let path = graph.path(from, to);
    path.get(1..path.len().saturating_sub(1))
        .unwrap_or(&[])
        .iter()
        .map(|p| [p.north_m as f32, p.east_m as f32, down_m])
        .collect()
}

/// The corners on the way from graph node `from` to the map's goal called `name` (flown at
/// `down_m`), and that goal's node; no corners without a graph or a known `from`.
pub fn vias_to_goal(
    graph: Option<&WaypointGraph>,
    world: &World,
    from: Option<usize>,
    name: &str,
    down_m: f32,
) -> (Vec<[f32; 3]>, Option<usize>) {
    // A goal's graph node is its index in the map.
    let node = world.goals.iter().position(|g| g.name == name);
    let corners = match (graph, from, node) {
        (Some(g), Some(a), Some(b)) => vias(g, a, b, down_m),
        _ => Vec::new(),
    };
    (corners, node)
}

/// Progress through the waypoints.
#[derive(Debug, Clone)]
pub struct Mission {
    waypoints: Vec<Waypoint>,
    current: usize,
    tolerance_m: f32,
    height_tolerance_m: f32,
}

impl Mission {
    /// The goals of `world` in order, then back through them to above the start, routed
    /// through the map's waypoint graph where two waypoints cannot see each other.
    pub fn from_world(
        world: &World,
        start_index: usize,
        takeoff_height_m: f32,
        tolerance_m: f32,
        height_tolerance_m: f32,
    ) -> Self {
        let start_index = if start_index < world.starts.len() {
            start_index
        } else {
            0
        };
        // (waypoint, its graph node): the goals, the way back, home.
        let mut stops: Vec<(Waypoint, usize)> = world
            .goals
            .iter()
            .enumerate()
            .map(|(i, g)| {
                let w = Waypoint {
                    name: g.name.clone(),
                    pos_ned_m: [
                        g.pos_ned_m.x as f32,
                        g.pos_ned_m.y as f32,
                        g.pos_ned_m.z as f32,
                    ],
                    is_goal: true,
                    via: false,
                };
                (w, i)
            })
            .collect();
        let back: Vec<(Waypoint, usize)> = stops
            .iter()
            .rev()
            .skip(1)
            .map(|(w, i)| {
                let w = Waypoint {
                    name: format!("back:{}", w.name),
                    is_goal: false,
                    ..w.clone()
                };
                (w, *i)
            })
            .collect();
        stops.extend(back);
        if let Some(s) = world.starts.get(start_index) {
            let ground = world.start_ground_m(s) as f32;
            let w = Waypoint {
                name: "home".into(),
                pos_ned_m: [
                    s.north_m as f32,
                    s.east_m as f32,
                    -(ground + takeoff_height_m),
                ],
                is_goal: false,
                via: false,
            };
            stops.push((w, start_node(world, start_index)));
        }
        let graph = graph_of(world, takeoff_height_m);
        let mut from = start_node(world, start_index);
        let mut from_down_m = -takeoff_height_m;
        let mut waypoints = Vec::new();
        for (w, node) in stops {
            // Out to a goal, the corners are flown at the goal's height; back, at the height
            // they were flown out (the goal left behind): at the lower goal's height, the way
            // back from a mezzanine's deck to a goal below it ran into the deck's edge.
            let via_down_m = if w.is_goal {
                w.pos_ned_m[2]
            } else {
                from_down_m
            };
            if let Some(g) = &graph {
                for (k, p) in vias(g, from, node, via_down_m).into_iter().enumerate() {
                    waypoints.push(Waypoint {
                        name: format!("via {} to {}", k + 1, w.name),
                        pos_ned_m: p,
                        is_goal: false,
                        via: true,
                    });
                }
            }
            from = node;
            from_down_m = w.pos_ned_m[2];
            waypoints.push(w);
        }
        Self {
            waypoints,
            current: 0,
            tolerance_m,
            height_tolerance_m,
        }
    }

    /// A mission with no waypoints yet: a team mission, whose legs come from the allocation
    /// server ([`Mission::set_leg`]).
    pub fn empty(tolerance_m: f32, height_tolerance_m: f32) -> Self {
        Self {
            waypoints: Vec::new(),
            current: 0,
            tolerance_m,
            height_tolerance_m,
        }
    }

    /// The horizontal and vertical goal tolerances, metres.
    pub fn tolerances_m(&self) -> (f32, f32) {
        (self.tolerance_m, self.height_tolerance_m)
    }

    /// Replaces what is left to fly with `waypoints` (a new leg, or a re-tasking).
    pub fn set_leg(&mut self, waypoints: Vec<Waypoint>) {
        self.waypoints = waypoints;
        self.current = 0;
    }

    /// The waypoint being flown to, or None when all are reached.
    pub fn target(&self) -> Option<&Waypoint> {
        self.waypoints.get(self.current)
    }

    /// Every waypoint.
    pub fn waypoints(&self) -> &[Waypoint] {
        &self.waypoints
    }

    /// Goals reached so far.
    pub fn goals_reached(&self) -> usize {
        self.waypoints[..self.current.min(self.waypoints.len())]
            .iter()
            .filter(|w| w.is_goal)
            .count()
    }

    /// Goals not reached yet.
    pub fn goals_left(&self) -> usize {
        self.waypoints
            .get(self.current..)
            .map_or(0, |rest| rest.iter().filter(|w| w.is_goal).count())
    }

    /// Number of goals in the mission.
    pub fn goal_count(&self) -> usize {
        self.waypoints.iter().filter(|w| w.is_goal).count()
    }

    /// Advances past the current waypoint when `est` is within tolerance; returns the one
    /// reached. Called every decision, so it only reads (no clone) unless a waypoint is reached.
    pub fn update(&mut self, est: &EstState) -> Option<&Waypoint> {
        let t = self.target()?;
        let dn = t.pos_ned_m[0] - est.pos_ned_m[0];
        let de = t.pos_ned_m[1] - est.pos_ned_m[1];
        let dz = (t.pos_ned_m[2] - est.pos_ned_m[2]).abs();
        let tolerance = if t.via {
            VIA_PASS_M.max(self.tolerance_m)
        } else {
            self.tolerance_m
        };
        if (dn * dn + de * de).sqrt() < tolerance && dz < self.height_tolerance_m {
            self.current += 1;
            self.waypoints.get(self.current - 1)
        } else {
            None
        }
    }

    /// True when every waypoint has been reached.
    pub fn done(&self) -> bool {
        self.current >= self.waypoints.len()
    }

    /// Gives up the goals not reached and flies home the way it came: every waypoint reached
    /// so far, in reverse, at the heights they were flown, then the mission's last waypoint
    /// (home). The reverse of a flown track, not a new route: its segments were flown once, and
    /// the vehicle's stuck spot lies on the first one (PX4's RTL_TYPE 2 returns the same way).
    /// False (nothing changes) when no goal is left: the rest of the mission is the way home.
    pub fn turn_back(&mut self) -> bool {
        if self.goals_left() == 0 {
            return false;
        }
        let Some(home) = self.waypoints.last().cloned() else {
            return false;
        };
        // Reached waypoints stay in front, so goals_reached still counts them. Once a flight,
        // at the timeout: the one allocation is not in every decision.
        self.waypoints.truncate(self.current);
        let back: Vec<Waypoint> = self
            .waypoints
            .iter()
            .rev()
            .map(|w| Waypoint {
                name: format!("back:{}", w.name),
                is_goal: false,
                ..w.clone()
            })
            .chain(std::iter::once(Waypoint {
                is_goal: false,
                via: false,
                ..home
            }))
            .collect();
        self.waypoints.extend(back);
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A room with a wall between the start and the goal: the mission goes round it.
    const WALLED: &str = r#"
name = "walled"
floor_height_m = 0.0
[[boxes]]
name = "south"
kind = "wall"
min_m = [-2.0, -4.0, 0.0]
max_m = [-1.9, 4.0, 2.4]
[[boxes]]
name = "north"
kind = "wall"
min_m = [6.0, -4.0, 0.0]
max_m = [6.1, 4.0, 2.4]
[[boxes]]
name = "west"
kind = "wall"
min_m = [-2.0, -4.0, 0.0]
max_m = [6.1, -3.9, 2.4]
[[boxes]]
name = "east"
kind = "wall"
min_m = [-2.0, 3.9, 0.0]
max_m = [6.1, 4.0, 2.4]
[[boxes]]
name = "wall"
kind = "wall"
min_m = [2.0, -3.9, 0.0]
max_m = [2.2, 1.0, 2.4]
[[goals]]
name = "behind"
pos_m = [4.0, 0.0, 1.5]
[[starts]]
name = "s"
pos_m = [0.0, 0.0]
"#;

    #[test]
    fn the_way_back_retraces_the_corners_at_the_heights_they_were_flown_out() {
        // The mezzanine test arena: out, the corners to a goal are at its height; back from
        // the deck (2.5 m) to a goal under its edge (1.2 m), they were at 1.2 m and one lay
        // in the deck's edge: the vehicle hovered over the deck until the mission timed out.
        let world = World::from_file(std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../world/maps/test/mezzanine.toml"
        )))
        .expect("map");
        let m = Mission::from_world(&world, 0, 1.5, 0.3, 0.25);
        let vias: Vec<&Waypoint> = m.waypoints().iter().filter(|w| w.via).collect();
        assert!(vias.len() >= 2, "{vias:?}");
        for v in vias {
            // The collision sphere (0.4 m, centred 0.4 m above the feet) is clear of every box.
            let [n, e, d] = v.pos_ned_m.map(f64::from);
            let centre = nalgebra::Vector3::new(n, e, d - 0.4);
            assert!(
                world.sphere_contact(&centre, 0.4).is_none(),
                "{} in a box",
                v.name
            );
        }
    }

    #[test]
    fn turned_back_it_retraces_what_it_flew_in_reverse_to_home_and_gives_up_the_rest() {
        let world = World::from_file(std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../world/maps/test/mezzanine.toml"
        )))
        .expect("map");
        let mut m = Mission::from_world(&world, 0, 1.5, 0.3, 0.25);
        let at = |p: [f32; 3]| EstState {
            pos_ned_m: p,
            ..Default::default()
        };
        // Fly the first two goals and their corners; the time runs out on the way to the third.
        while m.goals_reached() < 2 {
            let p = m.target().map(|t| t.pos_ned_m).expect("a target");
            assert!(m.update(&at(p)).is_some());
        }
        let flown: Vec<Waypoint> = m.waypoints()[..m.current].to_vec();
        let home = m.waypoints().last().cloned().expect("home");
        assert!(m.goals_left() > 0);
        assert!(m.turn_back());
        assert_eq!((m.goals_reached(), m.goals_left()), (2, 0));
        let mut back = Vec::new();
        while let Some(t) = m.target().cloned() {
            assert!(!t.is_goal, "{t:?}");
            m.update(&at(t.pos_ned_m));
            back.push(t);
        }
        // Every flown waypoint again, newest first, where it was flown; then home.
        assert_eq!(back.len(), flown.len() + 1);
        for (b, f) in back.iter().zip(flown.iter().rev()) {
            assert_eq!((b.pos_ned_m, b.via), (f.pos_ned_m, f.via));
            assert_eq!(b.name, format!("back:{}", f.name));
        }
        let last = back.last().expect("home");
        assert_eq!(
            (last.name.as_str(), last.pos_ned_m),
            ("home", home.pos_ned_m)
        );
        assert!(m.done());
        // Nothing left to give up: turning back again, or on the way back, changes nothing.
        assert!(!m.turn_back());
        let mut m = Mission::from_world(&world, 0, 1.5, 0.3, 0.25);
        while m.goals_left() > 0 {
            let p = m.target().map(|t| t.pos_ned_m).expect("a target");
            m.update(&at(p));
        }
        let rest = m.waypoints().to_vec();
        assert!(!m.turn_back());
        assert_eq!(m.waypoints(), &rest[..]);
    }

    #[test]
    fn a_goal_behind_a_wall_is_reached_through_pass_through_corners() {
        let world = World::from_toml(WALLED).expect("map");
        let mut m = Mission::from_world(&world, 0, 1.5, 0.3, 0.25);
        let w = m.waypoints().to_vec();
        let names: Vec<&str> = w.iter().map(|w| w.name.as_str()).collect();
        let goal = names.iter().position(|n| *n == "behind").expect("goal");
        assert!(goal >= 1 && w[..goal].iter().all(|w| w.via), "{names:?}");
        // The corners clear the wall's east end (east 1.0) by the graph's clearance.
        assert!(w[..goal].iter().all(|v| v.pos_ned_m[1] >= 1.4), "{w:?}");
        assert_eq!(m.goal_count(), 1);
        assert_eq!(names.last(), Some(&"home"));
        // A via counts within VIA_PASS_M; the goal only within its own tolerance.
        let near = |p: [f32; 3], off: f32| EstState {
            pos_ned_m: [p[0] - off, p[1], p[2]],
            ..Default::default()
        };
        let first = w[0].pos_ned_m;
        assert!(m.update(&near(first, 0.7)).is_some_and(|r| r.via));
        let mut m2 = Mission::from_world(&world, 0, 1.5, 0.3, 0.25);
        while m2.target().is_some_and(|t| t.via) {
            let p = m2.target().map(|t| t.pos_ned_m).unwrap_or_default();
            m2.update(&near(p, 0.0));
        }
        let g = m2.target().map(|t| t.pos_ned_m).unwrap_or_default();
        assert!(
            m2.update(&near(g, 0.7)).is_none(),
            "0.7 m is not at the goal"
        );
        assert!(m2.update(&near(g, 0.1)).is_some_and(|r| r.is_goal));
    }
}
