//! Obstacles that fly, for training a policy that is later copied to a team whose members see
//! each other as moving obstacles (the swarm paper's setup, REFERENCE.md section 7). Each is
//! a team-mate-sized box ([`World::set_movers`], as the SITL places real team-mates) flying
//! straight at its own speed between random free points of the arena at the vehicle's flight
//! height. The sensors see them and touching one is a crash, as with any box.

use nalgebra::Vector3;
use world::rng::Rng;
use world::World;

/// Clearance a mover's path keeps from the map's boxes, metres (its box is 0.6 m wide).
const PATH_CLEARANCE_M: f64 = 0.5;
/// Spacing of the points a path is checked at, metres.
const PATH_CHECK_STEP_M: f64 = 0.25;
/// Tries at a new free target before a mover waits where it is for this step.
const TARGET_TRIES: usize = 16;
/// Chance that a mover hovers at a point it reaches (for up to its longest pause).
const PAUSE_CHANCE: f64 = 0.5;

/// The moving obstacles of one environment.
#[derive(Debug, Clone)]
pub struct MovingObstacles {
    /// The world without movers: paths are checked against the map alone.
    statics: World,
    /// Box positions, local NED (the box's feet, as [`World::set_movers`] takes them).
    pos_ned_m: Vec<Vector3<f64>>,
    target_ned_m: Vec<Vector3<f64>>,
    speed_m_s: Vec<f64>,
    /// Hover time left at the current point, seconds.
    pause_left_s: Vec<f64>,
    /// Longest hover at a reached point, seconds.
    max_pause_s: f64,
    rng: Rng,
    lo: [f64; 2],
    hi: [f64; 2],
}

impl MovingObstacles {
    /// `count` movers in `world` with their feet at `height_m` (up), where a team-mate flying
    /// at that height has its body origin (its box then spans the LiDAR's height), each
    /// starting at least `keep_clear_m` from `clear_of_ned_m` (the vehicle), at 0.2-0.6 m/s,
    /// hovering for up to `max_pause_s` at half the points they reach, drawn from `seed`.
    pub fn new(
        world: &World,
        count: usize,
        max_pause_s: f64,
        height_m: f64,
        clear_of_ned_m: Vector3<f64>,
        keep_clear_m: f64,
        seed: u64,
    ) -> Self {
        let mut statics = world.clone();
        statics.movers.clear();
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for b in &statics.boxes {
            for k in 0..2 {
                lo[k] = lo[k].min(b.min_m[k]);
                hi[k] = hi[k].max(b.max_m[k]);
            }
        }
        if !(lo[0] < hi[0] && lo[1] < hi[1]) {
            // No walls: a 10 m square around the vehicle.
            lo = [clear_of_ned_m.x - 5.0, clear_of_ned_m.y - 5.0];
            hi = [clear_of_ned_m.x + 5.0, clear_of_ned_m.y + 5.0];
        }
        let mut m = Self {
            statics,
            pos_ned_m: Vec::with_capacity(count),
            target_ned_m: Vec::with_capacity(count),
            speed_m_s: Vec::with_capacity(count),
            pause_left_s: Vec::with_capacity(count),
            max_pause_s: if max_pause_s.is_finite() {
                max_pause_s.max(0.0)
            } else {
                0.0
            },
            rng: Rng::new(seed ^ 0x00B5_7AC1E5),
            lo,
            hi,
        };
        // As a team-mate at the flight height: its box spans the feet to 0.5 m above, and the
        // LiDAR (0.3 m above the body origin) sees it.
        let feet_z = -height_m;
        for _ in 0..count {
            let mut start = None;
            for _ in 0..TARGET_TRIES * 4 {
                let p = m.random_point(feet_z);
                if horizontal(&p, &clear_of_ned_m) >= keep_clear_m && m.is_free(&p) {
                    start = Some(p);
                    break;
                }
            }
            // No free start far enough from the vehicle: fewer movers rather than one on it.
            let Some(p) = start else { continue };
            m.pos_ned_m.push(p);
            m.target_ned_m.push(p);
            let s = m.rng.uniform(0.2, 0.6);
            m.speed_m_s.push(s);
            m.pause_left_s.push(0.0);
        }
        m
    }

    /// Where the movers are (box feet, local NED).
    pub fn positions_ned_m(&self) -> &[Vector3<f64>] {
        &self.pos_ned_m
    }

    /// The movers as a team-mate's broadcast would give them: positions (a box's feet, where
    /// a vehicle's body origin is) and velocities, local NED, written over `out` (which keeps
    /// its capacity).
    pub fn states(&self, out: &mut Vec<policy::obs::MoverNed>) {
        out.clear();
        for i in 0..self.pos_ned_m.len() {
            let (p, t) = (self.pos_ned_m[i], self.target_ned_m[i]);
            let d = t - p;
            let left = d.norm();
            // Waiting at its target or hovering: still.
            let v = if left > 1e-9 && self.pause_left_s[i] <= 0.0 {
                d * (self.speed_m_s[i] / left)
            } else {
                Vector3::zeros()
            };
            out.push(policy::obs::MoverNed {
                pos_ned_m: [p.x as f32, p.y as f32, p.z as f32],
                vel_ned_m_s: [v.x as f32, v.y as f32, v.z as f32],
            });
        }
    }

    /// Advances every mover by `dt_s` and places their boxes in `world`.
    pub fn step(&mut self, world: &mut World, dt_s: f64) {
        for i in 0..self.pos_ned_m.len() {
            let (p, t) = (self.pos_ned_m[i], self.target_ned_m[i]);
            let d = t - p;
            let left = d.norm();
            let stride = self.speed_m_s[i] * dt_s;
            if self.pause_left_s[i] > 0.0 {
                self.pause_left_s[i] -= dt_s;
            } else if left <= stride {
                self.pos_ned_m[i] = t;
                if let Some(next) = self.reachable_target(t) {
                    self.target_ned_m[i] = next;
                }
                if self.max_pause_s > 0.0 && self.rng.uniform(0.0, 1.0) < PAUSE_CHANCE {
                    self.pause_left_s[i] = self.rng.uniform(0.0, self.max_pause_s);
                }
            } else {
                self.pos_ned_m[i] = p + d * (stride / left);
            }
        }
        world.set_movers(&self.pos_ned_m);
    }

    /// A random point of the arena at the movers' height (free or not).
    fn random_point(&mut self, feet_z: f64) -> Vector3<f64> {
        Vector3::new(
            self.rng.uniform(self.lo[0], self.hi[0]),
            self.rng.uniform(self.lo[1], self.hi[1]),
            feet_z,
        )
    }

    /// Whether a mover's box at `feet_ned_m` keeps [`PATH_CLEARANCE_M`] from the map's boxes.
    fn is_free(&self, feet_ned_m: &Vector3<f64>) -> bool {
        self.statics.clearance_m(&centre(feet_ned_m)) >= PATH_CLEARANCE_M
    }

    /// A free point reachable in a straight line from `from`, if one is found.
    fn reachable_target(&mut self, from: Vector3<f64>) -> Option<Vector3<f64>> {
        for _ in 0..TARGET_TRIES {
            let to = self.random_point(from.z);
            if self.path_clear(from, to) {
                return Some(to);
            }
        }
        None
    }

    /// Whether every point of the segment keeps [`PATH_CLEARANCE_M`] from the map's boxes.
    fn path_clear(&self, from: Vector3<f64>, to: Vector3<f64>) -> bool {
        let len = (to - from).norm();
        let n = (len / PATH_CHECK_STEP_M).ceil().max(1.0) as usize;
        (0..=n).all(|k| self.is_free(&(from + (to - from) * (k as f64 / n as f64))))
    }
}

/// The centre of a mover's box from its feet.
fn centre(feet_ned_m: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(feet_ned_m.x, feet_ned_m.y, feet_ned_m.z - 0.25)
}

fn horizontal(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    (a.x - b.x).hypot(a.y - b.y)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn movers_fly_through_free_space_and_repeat_per_seed() {
        let world = World::default_arena();
        let start = Vector3::new(0.0, 0.0, -1.5);
        let mut a = MovingObstacles::new(&world, 3, 0.0, 1.5, start, 2.5, 7);
        let mut b = MovingObstacles::new(&world, 3, 0.0, 1.5, start, 2.5, 7);
        assert_eq!(a.positions_ned_m().len(), 3);
        for p in a.positions_ned_m() {
            assert!(horizontal(p, &start) >= 2.5, "starts clear of the vehicle");
        }
        let first: Vec<Vector3<f64>> = a.positions_ned_m().to_vec();
        let (mut wa, mut wb) = (world.clone(), world.clone());
        let mut travelled = [0.0f64; 3];
        for _ in 0..(60.0 / 0.02) as usize {
            let before: Vec<Vector3<f64>> = a.positions_ned_m().to_vec();
            a.step(&mut wa, 0.02);
            b.step(&mut wb, 0.02);
            for (i, p) in a.positions_ned_m().iter().enumerate() {
                travelled[i] += (p - before[i]).norm();
                // The mover's path keeps clear of the map, so its box never enters a wall.
                assert!(
                    world.clearance_m(&centre(p)) >= PATH_CLEARANCE_M - 1e-9,
                    "mover {i} at {p:?}"
                );
            }
        }
        assert_eq!(
            a.positions_ned_m(),
            b.positions_ned_m(),
            "same seed, same flight"
        );
        assert_eq!(wa.movers.len(), 3, "boxes placed in the world");
        for (i, t) in travelled.iter().enumerate() {
            // 0.2-0.6 m/s for 60 s, less the moments spent choosing a new target.
            assert!(*t > 5.0, "mover {i} travelled {t} m");
            assert!(*t <= 0.6 * 60.0 + 1e-6, "mover {i} too fast: {t} m");
        }
        assert_ne!(first, a.positions_ned_m(), "they moved");
        let c = MovingObstacles::new(&world, 3, 0.0, 1.5, start, 2.5, 8);
        assert_ne!(
            c.positions_ned_m(),
            &first[..],
            "another seed, other movers"
        );
    }

    #[test]
    fn pausing_movers_hover_still_at_some_points_and_move_on() {
        let world = World::default_arena();
        let start = Vector3::new(0.0, 0.0, -1.5);
        let mut m = MovingObstacles::new(&world, 3, 5.0, 1.5, start, 2.5, 7);
        let mut w = world.clone();
        let (mut still, mut moving, mut travelled) = (0, 0, 0.0);
        let mut states = Vec::new();
        for _ in 0..(120.0 / 0.02) as usize {
            let before: Vec<Vector3<f64>> = m.positions_ned_m().to_vec();
            m.states(&mut states);
            m.step(&mut w, 0.02);
            for (i, p) in m.positions_ned_m().iter().enumerate() {
                let d = (p - before[i]).norm();
                travelled += d;
                let v = states[i].vel_ned_m_s;
                let speed = v.iter().map(|x| x * x).sum::<f32>().sqrt();
                if d == 0.0 {
                    still += 1;
                    // A hovering mover says so in its state (as a hovering team-mate would).
                    assert_eq!(speed, 0.0, "mover {i} still but reports {v:?}");
                } else {
                    moving += 1;
                }
            }
        }
        // 3 movers x 6000 steps: hovers take a visible share, and they still get about.
        assert!(
            still > 600 && moving > 3000,
            "still {still}, moving {moving}"
        );
        assert!(travelled > 15.0, "{travelled} m");
    }
}
