//! The mission: take off, visit the map's goals in order, come back the same way, land.

use policy::obs::EstState;
use world::World;

/// One waypoint of the mission.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Waypoint {
    /// Name (a goal's name, or "home").
    pub name: String,
    /// Position, local NED, metres.
    pub pos_ned_m: [f32; 3],
    /// True for the map's goals (the way back is not counted as goals).
    pub is_goal: bool,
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
    /// The goals of `world` in order, then back through them to above the start.
    pub fn from_world(
        world: &World,
        start_index: usize,
        takeoff_height_m: f32,
        tolerance_m: f32,
        height_tolerance_m: f32,
    ) -> Self {
        let mut waypoints: Vec<Waypoint> = world
            .goals
            .iter()
            .map(|g| Waypoint {
                name: g.name.clone(),
                pos_ned_m: [
                    g.pos_ned_m.x as f32,
                    g.pos_ned_m.y as f32,
                    g.pos_ned_m.z as f32,
                ],
                is_goal: true,
            })
            .collect();
        let back: Vec<Waypoint> = waypoints
            .iter()
            .rev()
            .skip(1)
            .map(|w| Waypoint {
                name: format!("back:{}", w.name),
                is_goal: false,
                ..w.clone()
            })
            .collect();
        waypoints.extend(back);
        if let Some(s) = world.starts.get(start_index).or(world.starts.first()) {
            let ground = world.ground_height_m(s.north_m, s.east_m) as f32;
            waypoints.push(Waypoint {
                name: "home".into(),
                pos_ned_m: [
                    s.north_m as f32,
                    s.east_m as f32,
                    -(ground + takeoff_height_m),
                ],
                is_goal: false,
            });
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
        if (dn * dn + de * de).sqrt() < self.tolerance_m && dz < self.height_tolerance_m {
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
}
