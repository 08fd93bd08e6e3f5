//! Vision pose into PX4: ODOMETRY from the companion's state estimate, which is how an indoor
//! vehicle without GNSS feeds PX4's EKF2 (`EKF2_EV_CTRL`).
//!
//! The frame is the caller's choice ([`VisionFrame`]), because it decides what PX4 can do:
//! measured on PX4 v1.16 SIH with GNSS off, a pose in MAV_FRAME_LOCAL_FRD is fused (position,
//! height, velocity, yaw) but EKF2 never counts its heading as aligned, so there is no global
//! position and no AUTO mode (take-off, hold, land) can arm; in MAV_FRAME_LOCAL_NED, with an
//! origin set (SET_GPS_GLOBAL_ORIGIN, [`crate::Vehicle::set_global_origin`]), it is aligned and
//! the whole mission flies. Velocity goes in the same frame as the pose. On a UDP link the
//! producer (the control loop) sends each pose from its own thread, as the setpoint streamer
//! does; on a serial link it writes a watch slot and a task sends each new pose once.

use crate::link::DirectSender;
use crate::vehicle::Vehicle;
use mavlink::dialects::common::*;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use tokio::sync::watch;

/// The frame an ODOMETRY pose is declared in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VisionFrame {
    /// MAV_FRAME_LOCAL_NED: the map's x axis is taken as north (the usual indoor setup).
    LocalNed,
    /// MAV_FRAME_LOCAL_FRD: an arena-fixed frame of unknown heading.
    LocalFrd,
}

impl VisionFrame {
    fn mav(self) -> MavFrame {
        match self {
            VisionFrame::LocalNed => MavFrame::MAV_FRAME_LOCAL_NED,
            VisionFrame::LocalFrd => MavFrame::MAV_FRAME_LOCAL_FRD,
        }
    }
}

/// A pose estimate for the autopilot, in the map frame (x forward along the map's north axis,
/// y right, z down).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VisionPose {
    /// When the pose was measured (the sensor sample's stamp), microseconds.
    pub stamp_us: u64,
    /// Position, map frame, metres.
    pub pos_m: [f32; 3],
    /// Heading, radians, clockwise from the map's x axis.
    pub yaw_rad: f32,
    /// Velocity, map frame, m/s; `None` when the estimator has none.
    pub vel_m_s: Option<[f32; 3]>,
    /// Position standard deviation, metres (each axis).
    pub pos_sigma_m: f32,
    /// Velocity standard deviation, m/s (each axis).
    pub vel_sigma_m_s: f32,
    /// Heading standard deviation, radians.
    pub yaw_sigma_rad: f32,
    /// Quality, 0 (failed) to 100 (best); MAVLink's -1 (unknown) is not used.
    pub quality_pct: u8,
}

impl VisionPose {
    fn is_finite(&self) -> bool {
        self.pos_m.iter().all(|v| v.is_finite())
            && self.yaw_rad.is_finite()
            && self.vel_m_s.is_none_or(|v| v.iter().all(|x| x.is_finite()))
            && self.pos_sigma_m.is_finite()
            && self.vel_sigma_m_s.is_finite()
            && self.yaw_sigma_rad.is_finite()
    }
}

/// The ODOMETRY message that carries `p`; `reset_counter` counts discontinuities (a SLAM
/// relocalisation) so PX4 resets its vision states instead of fusing a jump.
pub fn odometry_message(p: &VisionPose, frame: VisionFrame, reset_counter: u8) -> MavMessage {
    let (s, c) = (p.yaw_rad * 0.5).sin_cos();
    let nan = f32::NAN;
    let pv = p.pos_sigma_m * p.pos_sigma_m;
    let av = p.yaw_sigma_rad * p.yaw_sigma_rad;
    // Upper-right triangle of the 6x6 covariance, row-major: the diagonal sits at 0, 6, 11,
    // 15, 18, 20. Roll and pitch are not estimated here: unknown (NaN would void the whole
    // matrix for PX4, so a large variance says the same).
    let mut pose_covariance = [0.0f32; 21];
    pose_covariance[0] = pv;
    pose_covariance[6] = pv;
    pose_covariance[11] = pv;
    pose_covariance[15] = 1.0;
    pose_covariance[18] = 1.0;
    pose_covariance[20] = av;
    let mut velocity_covariance = [nan; 21];
    let [vx, vy, vz] = match p.vel_m_s {
        Some(v) => {
            velocity_covariance = [0.0; 21];
            let vv = p.vel_sigma_m_s * p.vel_sigma_m_s;
            velocity_covariance[0] = vv;
            velocity_covariance[6] = vv;
            velocity_covariance[11] = vv;
            v
        }
        None => [nan; 3],
    };
    MavMessage::ODOMETRY(ODOMETRY_DATA {
        time_usec: p.stamp_us,
        x: p.pos_m[0],
        y: p.pos_m[1],
        z: p.pos_m[2],
        q: [c, 0.0, 0.0, s],
        vx,
        vy,
        vz,
        rollspeed: nan,
        pitchspeed: nan,
        yawspeed: nan,
        pose_covariance,
        velocity_covariance,
        frame_id: frame.mav(),
        child_frame_id: frame.mav(),
        reset_counter,
        estimator_type: MavEstimatorType::MAV_ESTIMATOR_TYPE_VIO,
        quality: p.quality_pct.min(100) as i8,
    })
}

/// Sends each pose written to it as ODOMETRY to the vehicle.
#[derive(Debug)]
pub struct OdometrySender {
    pose: watch::Sender<Option<VisionPose>>,
    sent: watch::Receiver<u64>,
    task: tokio::task::JoinHandle<()>,
    /// UDP links: the poses go out from the caller's thread (handing each to the task woke
    /// the runtime's thread at the decision rate for one datagram).
    direct: Option<(Arc<DirectSender>, VisionFrame)>,
    sent_direct: AtomicU64,
}

impl OdometrySender {
    /// Starts the sending task on the vehicle's link; poses go out declared in `frame`.
    pub fn start(vehicle: &Vehicle, frame: VisionFrame) -> Self {
        let (pose_tx, mut pose_rx) = watch::channel(None::<VisionPose>);
        let (sent_tx, sent_rx) = watch::channel(0u64);
        let link = vehicle.link().clone();
        let task = tokio::spawn(async move {
            let mut sent = 0u64;
            while pose_rx.changed().await.is_ok() {
                let Some(p) = *pose_rx.borrow_and_update() else {
                    continue;
                };
                if !p.is_finite() {
                    continue;
                }
                if link.send(odometry_message(&p, frame, 0)).await.is_err() {
                    return;
                }
                sent += 1;
                let _ = sent_tx.send(sent);
            }
        });
        Self {
            pose: pose_tx,
            sent: sent_rx,
            task,
            direct: vehicle.link().direct().map(|d| (d, frame)),
            sent_direct: AtomicU64::new(0),
        }
    }

    /// Sends `pose` now (UDP links) or queues it for the task, where a pose not yet sent is
    /// replaced (the newest wins). A pose that is not finite is not sent.
    pub fn set(&self, pose: VisionPose) {
        match &self.direct {
            Some((direct, frame)) => {
                if pose.is_finite() && direct.send(&odometry_message(&pose, *frame, 0)) {
                    self.sent_direct.fetch_add(1, Ordering::Relaxed);
                }
            }
            None => {
                let _ = self.pose.send(Some(pose));
            }
        }
    }

    /// ODOMETRY messages sent so far.
    pub fn sent(&self) -> u64 {
        *self.sent.borrow() + self.sent_direct.load(Ordering::Relaxed)
    }
}

impl Drop for OdometrySender {
    fn drop(&mut self) {
        self.task.abort();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn covariance_diagonal_and_frames_are_where_px4_reads_them() {
        let p = VisionPose {
            stamp_us: 7,
            pos_m: [1.0, 2.0, -1.5],
            yaw_rad: std::f32::consts::FRAC_PI_2,
            vel_m_s: None,
            pos_sigma_m: 0.1,
            vel_sigma_m_s: 0.2,
            yaw_sigma_rad: 0.01,
            quality_pct: 90,
        };
        let MavMessage::ODOMETRY(m) = odometry_message(&p, VisionFrame::LocalFrd, 0) else {
            panic!("not ODOMETRY");
        };
        assert_eq!(m.frame_id, MavFrame::MAV_FRAME_LOCAL_FRD);
        assert!((m.pose_covariance[0] - 0.01).abs() < 1e-6);
        assert!((m.pose_covariance[6] - 0.01).abs() < 1e-6);
        assert!((m.pose_covariance[11] - 0.01).abs() < 1e-6);
        assert!((m.pose_covariance[20] - 1e-4).abs() < 1e-8);
        // Heading 90 degrees: q = (cos 45, 0, 0, sin 45).
        assert!((m.q[0] - m.q[3]).abs() < 1e-6 && m.q[3] > 0.7);
        assert!(m.vx.is_nan() && m.velocity_covariance[0].is_nan());
        assert_eq!(m.quality, 90);
    }
}
