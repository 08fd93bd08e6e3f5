//! Our sensor samples as ROS 2 messages, the other way: what a simulator publishes when it
//! stands in for ROS 2 drivers (the SITL's sensors as `/sim/imu`, `/sim/scan`, ...), so a
//! flight can be flown with every stream through ROS 2. The inverse of [`crate::convert`]:
//! FRD to FLU, clockwise sectors to counter-clockwise beams (no return as +inf, REP 117),
//! depth images as 16UC1 with their camera info, the pose in the map frame; stamps on the
//! system clock, as a ROS driver's are.

use crate::frames::{attitude_map_from_flu, position_map, MapFrame};
use crate::msg;
use perception::samples::{DepthImage, ImuSample, LidarScan, SlamPose};

/// CLOCK_MONOTONIC to the system clock (ROS time), fixed at start.
#[derive(Debug, Clone, Copy)]
pub struct RosClock {
    offset_ns: i128,
}

impl RosClock {
    /// The offset now.
    pub fn now() -> Self {
        let real = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as i128);
        let mono = i128::from(perception::time::monotonic_now_ns());
        Self {
            offset_ns: real - mono,
        }
    }

    /// A monotonic stamp as ROS time.
    pub fn time(&self, stamp_ns: u64) -> msg::Time {
        let t = (i128::from(stamp_ns) + self.offset_ns).max(0);
        msg::Time {
            sec: i32::try_from(t / 1_000_000_000).unwrap_or(i32::MAX),
            nanosec: (t % 1_000_000_000) as u32,
        }
    }
}

fn header(clock: &RosClock, stamp_ns: u64, frame: &str) -> msg::Header {
    msg::Header {
        stamp: clock.time(stamp_ns),
        frame_id: frame.to_string(),
    }
}

fn flu(v: [f32; 3]) -> msg::Vector3 {
    msg::Vector3 {
        x: f64::from(v[0]),
        y: -f64::from(v[1]),
        z: -f64::from(v[2]),
    }
}

/// An IMU sample as `sensor_msgs/Imu` (no orientation: covariance element 0 is -1).
pub fn imu(s: &ImuSample, clock: &RosClock) -> msg::Imu {
    let mut orientation_covariance = [0.0; 9];
    orientation_covariance[0] = -1.0;
    msg::Imu {
        header: header(clock, s.header.stamp_ns, "imu_link"),
        orientation_covariance,
        angular_velocity: flu(s.gyro_body_rad_s),
        linear_acceleration: flu(s.accel_body_m_s2),
        ..msg::Imu::default()
    }
}

/// A scan as `sensor_msgs/LaserScan` in a scanner frame aligned with the body (FLU).
pub fn scan(s: &LidarScan, clock: &RosClock) -> msg::LaserScan {
    let n = (s.count as usize).min(s.ranges_m.len());
    // Our bearings run clockwise; ROS's angles counter-clockwise: the last sector first.
    let last = s.angle_min_rad + s.angle_increment_rad * (n.max(1) - 1) as f32;
    let ranges = s.ranges_m[..n]
        .iter()
        .rev()
        .map(|&r| if r >= s.range_max_m { f32::INFINITY } else { r })
        .collect();
    msg::LaserScan {
        header: header(clock, s.header.stamp_ns, "laser"),
        angle_min: -last,
        angle_max: -s.angle_min_rad,
        angle_increment: s.angle_increment_rad,
        time_increment: 0.0,
        scan_time: 0.1,
        range_min: s.range_min_m,
        range_max: s.range_max_m,
        ranges,
        intensities: Vec::new(),
    }
}

/// A depth image as `sensor_msgs/Image` (16UC1, millimetres) and its `CameraInfo`.
pub fn depth(d: &DepthImage, clock: &RosClock, frame: &str) -> (msg::Image, msg::CameraInfo) {
    let px = d.pixels();
    let mut data = Vec::with_capacity(px.len() * 2);
    for v in px {
        data.extend_from_slice(&v.to_le_bytes());
    }
    let h = header(clock, d.header.stamp_ns, frame);
    let (fx, fy, cx, cy) = (
        f64::from(d.fx),
        f64::from(d.fy),
        f64::from(d.cx),
        f64::from(d.cy),
    );
    (
        msg::Image {
            header: h.clone(),
            height: d.height,
            width: d.width,
            encoding: "16UC1".into(),
            is_bigendian: 0,
            step: d.width * 2,
            data,
        },
        msg::CameraInfo {
            header: h,
            height: d.height,
            width: d.width,
            distortion_model: "plumb_bob".into(),
            d: vec![0.0; 5],
            k: [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
            ..msg::CameraInfo::default()
        },
    )
}

/// A SLAM pose as `geometry_msgs/PoseStamped` in the map frame.
pub fn pose(p: &SlamPose, clock: &RosClock, map: MapFrame) -> msg::PoseStamped {
    let pos = position_map(map, p.pos_ned_m);
    let q = attitude_map_from_flu(map, p.q_ned_from_body);
    msg::PoseStamped {
        header: header(clock, p.header.stamp_ns, "map"),
        pose: msg::Pose {
            position: msg::Vector3 {
                x: pos[0],
                y: pos[1],
                z: pos[2],
            },
            orientation: msg::Quaternion {
                x: q[0],
                y: q[1],
                z: q[2],
                w: q[3],
            },
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::convert;
    use crate::frames::Mount;

    #[test]
    fn out_and_back_in_is_the_same_sample() {
        let clock = RosClock::now();
        let mut map = crate::clock::ClockMap::default();
        let t = perception::time::monotonic_now_ns();
        let i = ImuSample {
            accel_body_m_s2: [0.1, -0.2, -9.81],
            gyro_body_rad_s: [0.01, 0.02, -0.3],
            ..ImuSample::default()
        };
        let m = imu(&i, &clock);
        let at = map.map(m.header.stamp, t + 1_000_000).expect("stamp");
        let back = convert::imu(&m, &Mount::default(), at).expect("imu");
        assert_eq!(back.accel_body_m_s2, i.accel_body_m_s2);
        assert_eq!(back.gyro_body_rad_s, i.gyro_body_rad_s);
        let mut s = LidarScan {
            angle_min_rad: -std::f32::consts::PI,
            angle_increment_rad: std::f32::consts::TAU / 72.0,
            range_min_m: 0.1,
            range_max_m: 12.0,
            count: 72,
            ..LidarScan::default()
        };
        for (k, r) in s.ranges_m[..72].iter_mut().enumerate() {
            *r = 1.0 + k as f32 * 0.1;
        }
        s.ranges_m[5] = 12.0;
        let m = scan(&s, &clock);
        assert!(
            m.ranges.iter().any(|r| r.is_infinite()),
            "no return as +inf"
        );
        let (back, notes) = convert::scan(&m, &Mount::default(), 0).expect("scan");
        assert_eq!(notes.no_return, 1);
        assert_eq!(back.count, 72);
        for k in 0..72 {
            let b = s.angle_min_rad + k as f32 * s.angle_increment_rad;
            let j = ((b - back.angle_min_rad) / back.angle_increment_rad)
                .round()
                .rem_euclid(72.0) as usize;
            assert_eq!(back.ranges_m[j], s.ranges_m[k], "sector {k}");
        }
        let p = SlamPose {
            pos_ned_m: [1.0, -2.0, -1.5],
            q_ned_from_body: [0.9238795, 0.0, 0.0, 0.3826834],
            quality: 1.0,
            ..SlamPose::default()
        };
        for frame in [MapFrame::Enu, MapFrame::Nwu] {
            let m = pose(&p, &clock, frame);
            let back = convert::pose(&m.pose, frame, 1.0, 0).expect("pose");
            assert_eq!(back.pos_ned_m, p.pos_ned_m);
            for (a, b) in back.q_ned_from_body.iter().zip(p.q_ned_from_body) {
                assert!((a - b).abs() < 1e-6, "{back:?}");
            }
        }
    }
}
