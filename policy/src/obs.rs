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
}

impl Default for Observation {
    fn default() -> Self {
        Self {
            scan_m: [SCAN_CLIP_M; SCAN_SECTORS],
            depth_m: [DEPTH_CLIP_M; DEPTH_W * DEPTH_H],
            state: [0.0; STATE_LEN],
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

/// Builds the observation into `out` (no allocation).
pub fn build(
    est: &EstState,
    reference: &GuidanceRef,
    scan: Option<&LidarScan>,
    depth: Option<&DepthImage>,
    prev: Action,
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
}

#[cfg(test)]
mod tests {
    use super::*;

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
        let mut scan = LidarScan {
            angle_increment_rad: std::f32::consts::TAU / 72.0,
            range_min_m: 0.1,
            range_max_m: 12.0,
            count: 72,
            ..LidarScan::default()
        };
        scan.ranges_m[..72].fill(10.0);
        scan.ranges_m[18] = 0.9; // 90 degrees right
        let mut o = Observation::default();
        build(&est, &r, Some(&scan), None, Action::default(), &mut o);
        assert!((o.goal_range_m() - 3.0).abs() < 1e-5);
        // North is 90 degrees to the left of an east-facing vehicle.
        assert!((o.goal_bearing_rad() + std::f32::consts::FRAC_PI_2).abs() < 1e-5);
        assert!((o.altitude_error_m() - 1.0).abs() < 1e-5);
        assert_eq!(o.nearest(), (18, 0.9));
        assert_eq!(o.scan_m[0], SCAN_CLIP_M);
    }
}
