//! The observation builder (version [`OBS_VERSION`]), shared by flight, training and tests.
//!
//! Layout of `o_t = (depth image, LiDAR sweep, p_t)` (REFERENCE.md section 2):
//! - `scan_m`: 72 sectors of 5 degrees, sector `s` at `pi * s / 36` clockwise from the heading;
//!   each the shortest return within the sector, clipped to [`SCAN_CLIP_M`];
//! - `depth`: the forward depth image pooled to [`DEPTH_W`] x [`DEPTH_H`] by the minimum valid
//!   depth of each cell, in metres clipped to [`DEPTH_CLIP_M`] (no valid pixel reads the clip);
//! - `state`: goal range (m), goal bearing (rad, clockwise from the heading), altitude error
//!   (goal minus current, m, up), height above the floor (m), previous action `[vx, vz, yaw_rate]`.

use crate::Action;
use perception::samples::{DepthImage, LidarScan};

/// Version of the observation layout; a trained policy records the version it expects.
pub const OBS_VERSION: u32 = 1;
/// LiDAR sectors in the observation.
pub const SCAN_SECTORS: usize = 72;
/// Longest range kept, metres.
pub const SCAN_CLIP_M: f32 = 6.0;
/// Pooled depth image width.
pub const DEPTH_W: usize = 16;
/// Pooled depth image height.
pub const DEPTH_H: usize = 12;
/// Longest depth kept, metres.
pub const DEPTH_CLIP_M: f32 = 6.0;
/// Length of the state vector `p_t`.
pub const STATE_LEN: usize = 7;

/// The estimate the observation is built from (local NED unless named otherwise).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct EstState {
    /// Position, local NED, metres.
    pub pos_ned_m: [f32; 3],
    /// Velocity, local NED, m/s.
    pub vel_ned_m_s: [f32; 3],
    /// Heading, radians clockwise from north.
    pub yaw_rad: f32,
    /// Height above the surface below, metres (None until measured).
    pub height_above_floor_m: Option<f32>,
}

/// What guidance is steering to.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct GuidanceRef {
    /// Goal position, local NED, metres.
    pub goal_ned_m: [f32; 3],
}

/// Moving obstacles (team-mates) the observation keeps, nearest first.
pub const NEIGHBOURS: usize = 3;

/// A moving obstacle as it is known: a team-mate's broadcast state, or a training mover's.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct MoverNed {
    /// Position as a vehicle reports its own (its body origin, as the estimate's), local NED,
    /// metres.
    pub pos_ned_m: [f32; 3],
    /// Velocity, local NED, m/s.
    pub vel_ned_m_s: [f32; 3],
}

/// A moving obstacle relative to the vehicle, body frame (FRD: forward, right, down; the
/// heading's rotation only, the vehicle is kept level).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Neighbour {
    /// Its position minus ours, metres, FRD.
    pub rel_pos_frd_m: [f32; 3],
    /// Its velocity minus ours, m/s, FRD.
    pub rel_vel_frd_m_s: [f32; 3],
}

/// One observation, fixed size.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// LiDAR sweep, metres, body frame.
    pub scan_m: [f32; SCAN_SECTORS],
    /// Pooled forward depth, metres, row-major.
    pub depth_m: [f32; DEPTH_W * DEPTH_H],
    /// `p_t`: goal range, goal bearing, altitude error, height above floor, prev vx, prev vz,
    /// prev yaw rate.
    pub state: [f32; STATE_LEN],
    /// Own velocity, m/s, FRD (the `mlp37` features use it; the three-branch actor does not).
    pub vel_frd_m_s: [f32; 3],
    /// The nearest moving obstacles, nearest first; `None` past the last one known.
    pub neighbours: [Option<Neighbour>; NEIGHBOURS],
}

impl Default for Observation {
    fn default() -> Self {
        Self {
            scan_m: [SCAN_CLIP_M; SCAN_SECTORS],
            depth_m: [DEPTH_CLIP_M; DEPTH_W * DEPTH_H],
            state: [0.0; STATE_LEN],
            vel_frd_m_s: [0.0; 3],
            neighbours: [None; NEIGHBOURS],
        }
    }
}

impl Observation {
    /// Range to the goal, metres (horizontal).
    pub fn goal_range_m(&self) -> f32 {
        self.state[0]
    }
    /// Bearing of the goal, radians clockwise from the heading, in (-pi, pi].
    pub fn goal_bearing_rad(&self) -> f32 {
        self.state[1]
    }
    /// Goal height minus current height, metres.
    pub fn altitude_error_m(&self) -> f32 {
        self.state[2]
    }
    /// Nearest scan return and its sector.
    pub fn nearest(&self) -> (usize, f32) {
        self.scan_m
            .iter()
            .copied()
            .enumerate()
            .fold(
                (0, f32::INFINITY),
                |a, (i, r)| if r < a.1 { (i, r) } else { a },
            )
    }
}

fn wrap_pi(a: f32) -> f32 {
    let t = std::f32::consts::TAU;
    let mut a = a % t;
    if a > std::f32::consts::PI {
        a -= t;
    } else if a <= -std::f32::consts::PI {
        a += t;
    }
    a
}

/// NED to FRD by the heading alone.
fn ned_to_frd(v: [f32; 3], yaw_rad: f32) -> [f32; 3] {
    let (s, c) = yaw_rad.sin_cos();
    [c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]]
}

/// Builds the observation into `out` (no allocation). `movers` are the moving obstacles known
/// by their states (team-mates; the sensors see them as well); non-finite ones are skipped.
pub fn build(
    est: &EstState,
    reference: &GuidanceRef,
    scan: Option<&LidarScan>,
    depth: Option<&DepthImage>,
    prev: Action,
    movers: &[MoverNed],
    out: &mut Observation,
) {
    out.scan_m = [SCAN_CLIP_M; SCAN_SECTORS];
    if let Some(s) = scan {
        let n = (s.count as usize).min(s.ranges_m.len());
        let sector = std::f32::consts::TAU / SCAN_SECTORS as f32;
        for i in 0..n {
            let a = (s.angle_min_rad + i as f32 * s.angle_increment_rad)
                .rem_euclid(std::f32::consts::TAU);
            // Sector s covers [s - 0.5, s + 0.5) sector widths around pi*s/36.
            let k = ((a / sector + 0.5) as usize) % SCAN_SECTORS;
            let r = s.ranges_m[i].min(SCAN_CLIP_M);
            if r < out.scan_m[k] {
                out.scan_m[k] = r;
            }
        }
    }
    out.depth_m = [DEPTH_CLIP_M; DEPTH_W * DEPTH_H];
    if let Some(d) = depth {
        let (w, h) = (d.width as usize, d.height as usize);
        let px = d.pixels();
        if w > 0 && h > 0 && px.len() == w * h {
            for row in 0..h {
                let cy = row * DEPTH_H / h;
                for col in 0..w {
                    let cx = col * DEPTH_W / w;
                    let mm = px[row * w + col];
                    if mm > 0 {
                        let m = (f32::from(mm) / 1000.0).min(DEPTH_CLIP_M);
                        let cell = &mut out.depth_m[cy * DEPTH_W + cx];
                        if m < *cell {
                            *cell = m;
                        }
                    }
                }
            }
        }
    }
    let dn = reference.goal_ned_m[0] - est.pos_ned_m[0];
    let de = reference.goal_ned_m[1] - est.pos_ned_m[1];
    let range = (dn * dn + de * de).sqrt();
    let bearing = wrap_pi(de.atan2(dn) - est.yaw_rad);
    let alt_err = est.pos_ned_m[2] - reference.goal_ned_m[2];
    out.state = [
        range,
        if range > 1e-3 { bearing } else { 0.0 },
        alt_err,
        est.height_above_floor_m.unwrap_or(-est.pos_ned_m[2]),
        prev.vx,
        prev.vz_up,
        prev.yaw_rate,
    ];
    out.vel_frd_m_s = ned_to_frd(est.vel_ned_m_s, est.yaw_rad);
    // Insertion into a fixed array, nearest first.
    let mut near: [(f32, Option<Neighbour>); NEIGHBOURS] = [(f32::INFINITY, None); NEIGHBOURS];
    for m in movers {
        let rel = [0, 1, 2].map(|k| m.pos_ned_m[k] - est.pos_ned_m[k]);
        let dvel = [0, 1, 2].map(|k| m.vel_ned_m_s[k] - est.vel_ned_m_s[k]);
        let d2: f32 = rel.iter().map(|x| x * x).sum();
        if !(d2.is_finite() && dvel.iter().all(|v| v.is_finite())) {
            continue;
        }
        let Some(slot) = near.iter().position(|(d, _)| d2 < *d) else {
            continue;
        };
        near.copy_within(slot..NEIGHBOURS - 1, slot + 1);
        near[slot] = (
            d2,
            Some(Neighbour {
                rel_pos_frd_m: ned_to_frd(rel, est.yaw_rad),
                rel_vel_frd_m_s: ned_to_frd(dvel, est.yaw_rad),
            }),
        );
    }
    out.neighbours = near.map(|(_, n)| n);
}

/// Length of the `mlp37` feature vector.
pub const MLP37_LEN: usize = 37;
/// Distances in the `mlp37` features are divided by this and clipped to 1 (the LiDAR clip).
const MLP37_RANGE_M: f32 = SCAN_CLIP_M;
/// Velocities in the `mlp37` features are divided by this, m/s.
const MLP37_SPEED_M_S: f32 = 1.0;
/// Static obstacles the `mlp37` features keep.
const STATICS: usize = 3;
/// Two static obstacles are told apart when their sectors are this many apart (30 degrees).
const STATIC_SEPARATION_SECTORS: usize = 6;

/// The swarm paper's 37-d observation (REFERENCE.md section 7), scaled for a network, from
/// an [`Observation`]. Its list sums to 28; the 9 that make 37 are read here as the three
/// neighbours' relative velocities, which a policy needs to tell a moving obstacle from a
/// still one. Layout: goal direction (unit, FRD, 3) and distance (1); own velocity (FRD, 3);
/// the 3 nearest moving obstacles' directions (unit, FRD, 9) and distances (3); the 3 nearest
/// static obstacles' directions (forward and right of the LiDAR sector, 6) and distances (3);
/// the moving obstacles' relative velocities (FRD, 9). Distances are over [`SCAN_CLIP_M`]
/// clipped to 1, velocities in m/s; a missing obstacle is at distance 1 with zero direction
/// and velocity. The LiDAR sees team-mates too, so one may also fill a static slot.
pub fn mlp37(o: &Observation, out: &mut [f32; MLP37_LEN]) {
    let scaled = |d: f32| (d / MLP37_RANGE_M).clamp(0.0, 1.0);
    let unit = |v: [f32; 3]| {
        let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        if n > 1e-6 {
            [v[0] / n, v[1] / n, v[2] / n]
        } else {
            [0.0; 3]
        }
    };
    // The goal: horizontal range and bearing, and the height to climb (FRD: down positive).
    let (range, bearing) = (o.goal_range_m(), o.goal_bearing_rad());
    let goal = [
        range * bearing.cos(),
        range * bearing.sin(),
        -o.altitude_error_m(),
    ];
    out[..3].copy_from_slice(&unit(goal));
    let goal_dist = (goal[0] * goal[0] + goal[1] * goal[1] + goal[2] * goal[2]).sqrt();
    out[3] = scaled(goal_dist);
    for k in 0..3 {
        out[4 + k] = o.vel_frd_m_s[k] / MLP37_SPEED_M_S;
    }
    for (i, n) in o.neighbours.iter().enumerate() {
        let (dir, dist, vel) = match n {
            Some(n) => {
                let p = n.rel_pos_frd_m;
                let d = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
                (
                    unit(p),
                    scaled(d),
                    n.rel_vel_frd_m_s.map(|v| v / MLP37_SPEED_M_S),
                )
            }
            None => ([0.0; 3], 1.0, [0.0; 3]),
        };
        out[7 + 3 * i..10 + 3 * i].copy_from_slice(&dir);
        out[16 + i] = dist;
        out[28 + 3 * i..31 + 3 * i].copy_from_slice(&vel);
    }
    // Static obstacles: the nearest sector, then the nearest far enough from those taken.
    let mut taken = [usize::MAX; STATICS];
    for i in 0..STATICS {
        let mut best = (usize::MAX, SCAN_CLIP_M);
        for (s, &r) in o.scan_m.iter().enumerate() {
            let apart = taken[..i].iter().all(|&t| {
                let gap = s.abs_diff(t);
                t == usize::MAX || gap.min(SCAN_SECTORS - gap) >= STATIC_SEPARATION_SECTORS
            });
            if apart && r < best.1 {
                best = (s, r);
            }
        }
        taken[i] = best.0;
        let (dir, dist) = if best.0 == usize::MAX {
            ([0.0; 2], 1.0)
        } else {
            let a = std::f32::consts::TAU * best.0 as f32 / SCAN_SECTORS as f32;
            ([a.cos(), a.sin()], scaled(best.1))
        };
        out[19 + 2 * i..21 + 2 * i].copy_from_slice(&dir);
        out[25 + i] = dist;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A full 72-sector sweep with every return at `range_m`.
    fn ring_scan(range_m: f32) -> LidarScan {
        let mut scan = LidarScan {
            angle_increment_rad: std::f32::consts::TAU / 72.0,
            range_min_m: 0.1,
            range_max_m: 12.0,
            count: 72,
            ..LidarScan::default()
        };
        scan.ranges_m[..72].fill(range_m);
        scan
    }

    #[test]
    fn goal_geometry_and_scan_sectors() {
        let est = EstState {
            pos_ned_m: [0.0, 0.0, -1.0],
            yaw_rad: std::f32::consts::FRAC_PI_2, // facing east
            ..EstState::default()
        };
        let r = GuidanceRef {
            goal_ned_m: [3.0, 0.0, -2.0],
        };
        let mut scan = ring_scan(10.0);
        scan.ranges_m[18] = 0.9; // 90 degrees right
        let mut o = Observation::default();
        build(&est, &r, Some(&scan), None, Action::default(), &[], &mut o);
        assert!((o.goal_range_m() - 3.0).abs() < 1e-5);
        // North is 90 degrees to the left of an east-facing vehicle.
        assert!((o.goal_bearing_rad() + std::f32::consts::FRAC_PI_2).abs() < 1e-5);
        assert!((o.altitude_error_m() - 1.0).abs() < 1e-5);
        assert_eq!(o.nearest(), (18, 0.9));
        assert_eq!(o.scan_m[0], SCAN_CLIP_M);
    }

    #[test]
    fn neighbours_nearest_first_in_the_body_frame_and_the_37_features() {
        let est = EstState {
            pos_ned_m: [0.0, 0.0, -1.5],
            vel_ned_m_s: [0.0, 0.5, 0.0],
            yaw_rad: std::f32::consts::FRAC_PI_2, // facing east
            height_above_floor_m: Some(1.5),
        };
        let r = GuidanceRef {
            goal_ned_m: [0.0, 4.0, -1.5], // 4 m ahead
        };
        let mover = |n: f32, e: f32| MoverNed {
            pos_ned_m: [n, e, -1.5],
            vel_ned_m_s: [0.0; 3],
        };
        let movers = [
            mover(0.0, 5.0),      // 5 m ahead
            mover(-2.0, 0.0),     // 2 m south: right of an east-facing vehicle
            mover(f32::NAN, 0.0), // skipped
            mover(0.0, 9.0),      // 9 m ahead
            mover(3.0, 0.0),      // 3 m north: left
        ];
        let mut scan = ring_scan(10.0);
        scan.ranges_m[18] = 0.9; // right
        scan.ranges_m[19] = 1.0; // right again: the same obstacle
        scan.ranges_m[54] = 2.4; // left
        let mut o = Observation::default();
        build(
            &est,
            &r,
            Some(&scan),
            None,
            Action::default(),
            &movers,
            &mut o,
        );
        let near: Vec<[f32; 3]> = o
            .neighbours
            .iter()
            .flatten()
            .map(|n| n.rel_pos_frd_m)
            .collect();
        let close = |a: [f32; 3], b: [f32; 3]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5);
        assert_eq!(near.len(), 3);
        assert!(close(near[0], [0.0, 2.0, 0.0]), "{near:?}");
        assert!(close(near[1], [0.0, -3.0, 0.0]), "{near:?}");
        assert!(close(near[2], [5.0, 0.0, 0.0]), "{near:?}");
        // A still mover closes at our own speed: we fly 0.5 m/s east, i.e. forward.
        let v = o.neighbours[0].expect("one").rel_vel_frd_m_s;
        assert!(close(v, [-0.5, 0.0, 0.0]), "{v:?}");
        assert!(close(o.vel_frd_m_s, [0.5, 0.0, 0.0]));
        let mut f = [0.0; MLP37_LEN];
        mlp37(&o, &mut f);
        assert!(
            close([f[0], f[1], f[2]], [1.0, 0.0, 0.0]),
            "goal ahead: {f:?}"
        );
        assert!((f[3] - 4.0 / SCAN_CLIP_M).abs() < 1e-5);
        assert!(close([f[7], f[8], f[9]], [0.0, 1.0, 0.0]));
        assert!((f[16] - 2.0 / SCAN_CLIP_M).abs() < 1e-5);
        assert!((f[18] - 5.0 / SCAN_CLIP_M).abs() < 1e-5);
        // Statics: sector 18 (right), then sector 54 (left; 19 is too close to 18), then
        // the clip distance somewhere else.
        assert!(
            (f[19] - 0.0).abs() < 1e-5 && (f[20] - 1.0).abs() < 1e-5,
            "{f:?}"
        );
        assert!((f[25] - 0.9 / SCAN_CLIP_M).abs() < 1e-5);
        assert!(
            (f[21] - 0.0).abs() < 1e-5 && (f[22] + 1.0).abs() < 1e-5,
            "{f:?}"
        );
        assert!((f[26] - 2.4 / SCAN_CLIP_M).abs() < 1e-5);
        assert!((f[27] - 1.0).abs() < 1e-5);
        assert!(close([f[28], f[29], f[30]], [-0.5, 0.0, 0.0]));
        assert!(f.iter().all(|x| x.is_finite()));
        // Nothing known: distances at 1, no direction.
        build(&est, &r, None, None, Action::default(), &[], &mut o);
        mlp37(&o, &mut f);
        assert!(o.neighbours.iter().all(Option::is_none));
        assert_eq!(&f[16..19], &[1.0; 3]);
        assert_eq!(&f[7..16], &[0.0; 9]);
    }
}
