//! State estimate from SLAM pose and IMU (the depth + IMU altitude fusion comes with issue 6).
//!
//! Position and heading are the SLAM pose's; velocity is the pose's finite difference smoothed
//! by a first-order filter; height above the floor comes from the downward depth image.

use perception::samples::{DepthImage, ImuSample, SlamPose};
use policy::obs::EstState;

/// Smoothing of the differentiated velocity (0..1, weight of the new value).
const VEL_ALPHA: f32 = 0.3;

/// The estimator: a plain struct stepped with samples; no clock, no I/O.
#[derive(Debug, Clone, Default)]
pub struct Estimator {
    last_pose: Option<SlamPose>,
    vel_ned_m_s: [f32; 3],
    yaw_rate_rad_s: f32,
    height_above_floor_m: Option<f32>,
}

impl Estimator {
    /// Takes a new SLAM pose.
    pub fn on_pose(&mut self, p: &SlamPose) {
        if let Some(prev) = &self.last_pose {
            let dt = p.header.stamp_ns.saturating_sub(prev.header.stamp_ns) as f32 * 1e-9;
            if dt > 1e-4 && dt < 0.5 {
                for k in 0..3 {
                    let v = (p.pos_ned_m[k] - prev.pos_ned_m[k]) / dt;
                    self.vel_ned_m_s[k] += VEL_ALPHA * (v - self.vel_ned_m_s[k]);
                }
            }
        }
        self.last_pose = Some(*p);
    }

    /// Takes a new IMU sample.
    pub fn on_imu(&mut self, s: &ImuSample) {
        self.yaw_rate_rad_s = s.gyro_body_rad_s[2];
    }

    /// Takes a downward depth image: height below the camera by the five-region median
    /// ([`crate::altitude::downward_altimetry`]); frames without enough valid pixels are skipped.
    pub fn on_down_depth(&mut self, d: &DepthImage) {
        if let Some(h) = crate::altitude::downward_altimetry(d) {
            self.height_above_floor_m = Some(h);
        }
    }

    /// True once a pose has arrived.
    pub fn ready(&self) -> bool {
        self.last_pose.is_some()
    }

    /// Yaw rate, rad/s, from the gyro.
    pub fn yaw_rate_rad_s(&self) -> f32 {
        self.yaw_rate_rad_s
    }

    /// The current estimate.
    pub fn state(&self) -> EstState {
        let p = self.last_pose.unwrap_or_default();
        EstState {
            pos_ned_m: p.pos_ned_m,
            vel_ned_m_s: self.vel_ned_m_s,
            yaw_rad: if self.last_pose.is_some() {
                p.yaw_rad()
            } else {
                0.0
            },
            height_above_floor_m: self.height_above_floor_m,
        }
    }
}
