//! Sensor sample types: `#[repr(C)]`, self-contained, fixed size, so they travel through
//! shared memory as they are. The byte layout is documented in `perception/LAYOUT.md`.
//!
//! Every sample starts with a [`SampleHeader`]: a monotonic timestamp (CLOCK_MONOTONIC in
//! nanoseconds, the same clock in every process on the machine) and a per-stream sequence number.

#[cfg(feature = "iceoryx")]
use iceoryx2::prelude::ZeroCopySend;

/// Largest number of LiDAR sectors a scan can carry.
pub const SCAN_MAX_SECTORS: usize = 360;
/// Largest depth image, pixels (e.g. 96 x 72).
pub const DEPTH_MAX_PIXELS: usize = 96 * 72;

/// Timestamp and sequence number common to all samples.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
#[cfg_attr(feature = "iceoryx", derive(ZeroCopySend))]
pub struct SampleHeader {
    /// Sample time, CLOCK_MONOTONIC nanoseconds (simulation time in lockstep).
    pub stamp_ns: u64,
    /// Sequence number, +1 per sample of the stream.
    pub seq: u64,
}

/// IMU sample: specific force and angular rate in the body frame (FRD).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq)]
#[cfg_attr(feature = "iceoryx", derive(ZeroCopySend))]
#[cfg_attr(feature = "iceoryx", type_name("sar::ImuSample"))]
pub struct ImuSample {
    /// Time and sequence.
    pub header: SampleHeader,
    /// Specific force, body FRD, m/s^2 (about [0, 0, -9.81] at rest).
    pub accel_body_m_s2: [f32; 3],
    /// Angular rate, body FRD, rad/s.
    pub gyro_body_rad_s: [f32; 3],
}

/// Planar LiDAR scan: `count` ranges, sector `i` at `angle_min_rad + i * angle_increment_rad`
/// in the body frame (0 = forward, positive clockwise seen from above).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "iceoryx", derive(ZeroCopySend))]
#[cfg_attr(feature = "iceoryx", type_name("sar::LidarScan"))]
pub struct LidarScan {
    /// Time and sequence.
    pub header: SampleHeader,
    /// Angle of sector 0, radians.
    pub angle_min_rad: f32,
    /// Angle between sectors, radians.
    pub angle_increment_rad: f32,
    /// Shortest valid range, metres.
    pub range_min_m: f32,
    /// Longest valid range, metres; a sector with no return reads exactly this.
    pub range_max_m: f32,
    /// Number of valid entries in `ranges_m`.
    pub count: u32,
    /// Always 0 (keeps `ranges_m` 8-byte aligned for other languages).
    pub reserved: u32,
    /// Ranges, metres; only the first `count` are meaningful.
    pub ranges_m: [f32; SCAN_MAX_SECTORS],
}

impl Default for LidarScan {
    fn default() -> Self {
        Self {
            header: SampleHeader::default(),
            angle_min_rad: 0.0,
            angle_increment_rad: 0.0,
            range_min_m: 0.0,
            range_max_m: 0.0,
            count: 0,
            reserved: 0,
            ranges_m: [0.0; SCAN_MAX_SECTORS],
        }
    }
}

/// Depth image, row-major, millimetres as u16 (0 = invalid pixel), pinhole intrinsics.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "iceoryx", derive(ZeroCopySend))]
#[cfg_attr(feature = "iceoryx", type_name("sar::DepthImage"))]
pub struct DepthImage {
    /// Time and sequence.
    pub header: SampleHeader,
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Focal length x, pixels.
    pub fx: f32,
    /// Focal length y, pixels.
    pub fy: f32,
    /// Principal point x, pixels.
    pub cx: f32,
    /// Principal point y, pixels.
    pub cy: f32,
    /// Depth along the optical axis, millimetres; 0 = no valid depth.
    pub depth_mm: [u16; DEPTH_MAX_PIXELS],
}

impl Default for DepthImage {
    fn default() -> Self {
        Self {
            header: SampleHeader::default(),
            width: 0,
            height: 0,
            fx: 0.0,
            fy: 0.0,
            cx: 0.0,
            cy: 0.0,
            depth_mm: [0; DEPTH_MAX_PIXELS],
        }
    }
}

impl DepthImage {
    /// The valid pixels, `width * height` of them (empty if the sample is malformed).
    pub fn pixels(&self) -> &[u16] {
        let n = (self.width as usize).saturating_mul(self.height as usize);
        self.depth_mm.get(..n).unwrap_or(&[])
    }
}

/// SLAM pose: position in local NED and attitude, with the SLAM's own quality figure.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq)]
#[cfg_attr(feature = "iceoryx", derive(ZeroCopySend))]
#[cfg_attr(feature = "iceoryx", type_name("sar::SlamPose"))]
pub struct SlamPose {
    /// Time and sequence.
    pub header: SampleHeader,
    /// Position, local NED, metres.
    pub pos_ned_m: [f32; 3],
    /// Attitude quaternion rotating body FRD into NED, (w, x, y, z).
    pub q_ned_from_body: [f32; 4],
    /// Tracking quality, 0 (lost) .. 1 (good).
    pub quality: f32,
}

/// The flight process's status, published at 10 Hz on `sar/vN/status` for whoever watches
/// the vehicle (a ground station, over the relay): where it thinks it is, where it goes, how
/// far the mission is. Not a sensor sample: the flight process publishes it and reads none.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq)]
#[cfg_attr(feature = "iceoryx", derive(ZeroCopySend))]
#[cfg_attr(feature = "iceoryx", type_name("sar::VehicleStatus"))]
pub struct VehicleStatus {
    /// Time of the decision it reports, and sequence.
    pub header: SampleHeader,
    /// Estimated position, local NED, metres.
    pub pos_ned_m: [f32; 3],
    /// Estimated velocity, local NED, m/s.
    pub vel_ned_m_s: [f32; 3],
    /// Estimated heading, radians (0 = north, positive clockwise seen from above).
    pub yaw_rad: f32,
    /// The waypoint being flown to, local NED, metres (the position itself when there is
    /// none: `STATUS_HAS_TARGET` clear).
    pub target_ned_m: [f32; 3],
    /// The last setpoint sent, body FRD velocity, m/s.
    pub setpoint_body_frd_m_s: [f32; 3],
    /// Team missions: the leg being flown (0 before the first, or without a team).
    pub leg_id: u32,
    /// Goals reached so far.
    pub goals_reached: u16,
    /// Goals of the mission (or the legs received so far).
    pub goal_count: u16,
    /// The control loop's phase (`flight::vocab::Phase` as a number, 0 ..= 5).
    pub phase: u8,
    /// `STATUS_*` bits.
    pub flags: u8,
    /// Always 0.
    pub reserved: [u8; 2],
}

/// [`VehicleStatus::flags`]: the sensors are stale and the vehicle hovers (or lands).
pub const STATUS_DEGRADED: u8 = 1;
/// [`VehicleStatus::flags`]: `target_ned_m` is a waypoint.
pub const STATUS_HAS_TARGET: u8 = 2;
/// [`VehicleStatus::flags`]: the vehicle flies legs from a team server.
pub const STATUS_TEAM: u8 = 4;
/// Highest phase number a status may carry.
pub const STATUS_MAX_PHASE: u8 = 5;

/// Why a sample was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum SampleError {
    /// A value is NaN or infinite.
    #[error("non-finite value in {0}")]
    NonFinite(&'static str),
    /// A size field is zero or larger than the fixed maximum.
    #[error("size out of range in {0}")]
    BadSize(&'static str),
    /// A value is outside its physical range.
    #[error("value out of range in {0}")]
    OutOfRange(&'static str),
}

fn finite(values: &[f32], what: &'static str) -> Result<(), SampleError> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(SampleError::NonFinite(what))
    }
}

/// Checks done on every received sample before anything uses it.
pub trait Validate {
    /// Ok if every field is usable.
    ///
    /// # Errors
    /// The first problem found.
    fn validate(&self) -> Result<(), SampleError>;
}

impl Validate for ImuSample {
    fn validate(&self) -> Result<(), SampleError> {
        finite(&self.accel_body_m_s2, "imu.accel")?;
        finite(&self.gyro_body_rad_s, "imu.gyro")?;
        // Far beyond what a flying multicopter sees; such values are sensor faults.
        if self.accel_body_m_s2.iter().any(|a| a.abs() > 160.0) {
            return Err(SampleError::OutOfRange("imu.accel"));
        }
        if self.gyro_body_rad_s.iter().any(|g| g.abs() > 35.0) {
            return Err(SampleError::OutOfRange("imu.gyro"));
        }
        Ok(())
    }
}

impl Validate for LidarScan {
    fn validate(&self) -> Result<(), SampleError> {
        let n = self.count as usize;
        if n == 0 || n > SCAN_MAX_SECTORS {
            return Err(SampleError::BadSize("scan.count"));
        }
        finite(
            &[
                self.angle_min_rad,
                self.angle_increment_rad,
                self.range_min_m,
                self.range_max_m,
            ],
            "scan.geometry",
        )?;
        if !(self.range_min_m >= 0.0 && self.range_max_m > self.range_min_m) {
            return Err(SampleError::OutOfRange("scan.range_limits"));
        }
        if self.angle_increment_rad <= 0.0 {
            return Err(SampleError::OutOfRange("scan.angle_increment_rad"));
        }
        finite(&self.ranges_m[..n], "scan.ranges_m")?;
        if self.ranges_m[..n].iter().any(|r| *r < 0.0) {
            return Err(SampleError::OutOfRange("scan.ranges_m"));
        }
        Ok(())
    }
}

impl Validate for DepthImage {
    fn validate(&self) -> Result<(), SampleError> {
        let n = (self.width as usize).saturating_mul(self.height as usize);
        if self.width == 0 || self.height == 0 || n > DEPTH_MAX_PIXELS {
            return Err(SampleError::BadSize("depth.width*height"));
        }
        finite(&[self.fx, self.fy, self.cx, self.cy], "depth.intrinsics")?;
        if self.fx <= 0.0 || self.fy <= 0.0 {
            return Err(SampleError::OutOfRange("depth.focal_length"));
        }
        Ok(())
    }
}

/// Largest SLAM position accepted, metres from the map origin on any axis.
pub const POSE_MAX_M: f32 = 10_000.0;

impl Validate for SlamPose {
    fn validate(&self) -> Result<(), SampleError> {
        finite(&self.pos_ned_m, "pose.pos_ned_m")?;
        // Past any map a SAR vehicle flies in: a SLAM that reports this has lost itself.
        if self.pos_ned_m.iter().any(|p| p.abs() > POSE_MAX_M) {
            return Err(SampleError::OutOfRange("pose.pos_ned_m"));
        }
        finite(&self.q_ned_from_body, "pose.q_ned_from_body")?;
        let n2: f32 = self.q_ned_from_body.iter().map(|q| q * q).sum();
        if (n2 - 1.0).abs() > 0.01 {
            return Err(SampleError::OutOfRange("pose.q_ned_from_body (not unit)"));
        }
        if !(0.0..=1.0).contains(&self.quality) {
            return Err(SampleError::OutOfRange("pose.quality"));
        }
        Ok(())
    }
}

impl Validate for VehicleStatus {
    fn validate(&self) -> Result<(), SampleError> {
        finite(&self.pos_ned_m, "status.pos_ned_m")?;
        finite(&self.vel_ned_m_s, "status.vel_ned_m_s")?;
        finite(&[self.yaw_rad], "status.yaw_rad")?;
        finite(&self.target_ned_m, "status.target_ned_m")?;
        finite(&self.setpoint_body_frd_m_s, "status.setpoint_body_frd_m_s")?;
        let far = |v: &[f32; 3]| v.iter().any(|p| p.abs() > POSE_MAX_M);
        if far(&self.pos_ned_m) || far(&self.target_ned_m) {
            return Err(SampleError::OutOfRange("status.position"));
        }
        // Faster than any multicopter this stack flies: a corrupted sample.
        if self.vel_ned_m_s.iter().any(|v| v.abs() > 100.0) {
            return Err(SampleError::OutOfRange("status.vel_ned_m_s"));
        }
        if self.phase > STATUS_MAX_PHASE {
            return Err(SampleError::OutOfRange("status.phase"));
        }
        if self.goals_reached > self.goal_count {
            return Err(SampleError::OutOfRange("status.goals_reached"));
        }
        if self.flags & !(STATUS_DEGRADED | STATUS_HAS_TARGET | STATUS_TEAM) != 0 {
            return Err(SampleError::OutOfRange("status.flags"));
        }
        Ok(())
    }
}

impl SlamPose {
    /// Heading (yaw), radians, from the attitude quaternion.
    pub fn yaw_rad(&self) -> f32 {
        let [w, x, y, z] = self.q_ned_from_body;
        (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_are_fixed_and_aligned() {
        assert_eq!(std::mem::size_of::<SampleHeader>(), 16);
        assert_eq!(std::mem::size_of::<ImuSample>(), 40);
        assert_eq!(
            std::mem::size_of::<LidarScan>(),
            16 + 24 + 4 * SCAN_MAX_SECTORS
        );
        assert_eq!(std::mem::size_of::<SlamPose>(), 16 + 12 + 16 + 4);
        assert_eq!(std::mem::offset_of!(LidarScan, ranges_m), 40);
        assert_eq!(std::mem::offset_of!(DepthImage, depth_mm), 40);
        // perception/LAYOUT.md documents these sizes for drivers in other languages.
        assert_eq!(std::mem::size_of::<LidarScan>(), 1480);
        assert_eq!(std::mem::size_of::<DepthImage>(), 13864);
    }

    #[test]
    fn malformed_samples_are_rejected() {
        let mut s = LidarScan {
            angle_increment_rad: 0.087,
            range_min_m: 0.1,
            range_max_m: 12.0,
            count: 72,
            ..LidarScan::default()
        };
        s.ranges_m[..72].fill(3.0);
        assert_eq!(s.validate(), Ok(()));
        s.ranges_m[5] = f32::NAN;
        assert_eq!(s.validate(), Err(SampleError::NonFinite("scan.ranges_m")));
        s.ranges_m[5] = 1.0;
        s.count = 1000;
        assert_eq!(s.validate(), Err(SampleError::BadSize("scan.count")));
        let p = SlamPose {
            q_ned_from_body: [0.5, 0.0, 0.0, 0.0],
            ..SlamPose::default()
        };
        assert!(p.validate().is_err());
        let far = SlamPose {
            pos_ned_m: [0.0, 2.0e4, 0.0],
            q_ned_from_body: [1.0, 0.0, 0.0, 0.0],
            quality: 1.0,
            ..SlamPose::default()
        };
        assert_eq!(
            far.validate(),
            Err(SampleError::OutOfRange("pose.pos_ned_m"))
        );
        let d = DepthImage {
            width: 500,
            height: 500,
            fx: 1.0,
            fy: 1.0,
            ..DepthImage::default()
        };
        assert_eq!(
            d.validate(),
            Err(SampleError::BadSize("depth.width*height"))
        );
        assert!(d.pixels().is_empty());
    }

    #[test]
    fn yaw_from_quaternion() {
        let yaw = 0.7_f32;
        let p = SlamPose {
            q_ned_from_body: [(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()],
            quality: 1.0,
            ..SlamPose::default()
        };
        assert!((p.yaw_rad() - yaw).abs() < 1e-6);
    }

    #[test]
    fn a_status_with_an_impossible_field_is_refused() {
        let ok = VehicleStatus {
            goals_reached: 1,
            goal_count: 2,
            phase: 1,
            flags: STATUS_HAS_TARGET | STATUS_TEAM,
            ..VehicleStatus::default()
        };
        assert_eq!(ok.validate(), Ok(()));
        let bad = [
            VehicleStatus {
                pos_ned_m: [f32::NAN, 0.0, 0.0],
                ..ok
            },
            VehicleStatus {
                target_ned_m: [0.0, 2.0 * POSE_MAX_M, 0.0],
                ..ok
            },
            VehicleStatus {
                vel_ned_m_s: [0.0, 0.0, 500.0],
                ..ok
            },
            VehicleStatus { phase: 9, ..ok },
            VehicleStatus {
                goals_reached: 3,
                ..ok
            },
            VehicleStatus { flags: 0x80, ..ok },
        ];
        for b in bad {
            assert!(b.validate().is_err(), "{b:?}");
        }
    }
}
