//! State estimate from SLAM pose, IMU and downward depth.
//!
//! Position x, y and heading are the SLAM pose's; horizontal velocity is the IMU's
//! acceleration held to the pose ([`crate::velocity`]). Altitude is not SLAM's (it drifts in corridors,
//! REFERENCE.md section 6): it is the [`AltitudeFilter`]'s floor offset plus height above the
//! floor, from downward depth and IMU. SLAM z only seeds the floor offset at the first depth
//! reading, and stands in while no depth reading is recent: then the altitude follows SLAM
//! z's changes from where the fused altitude left it, not SLAM z itself (which would jump by
//! its drift, half a metre and more in a corridor); when depth comes back the filter starts
//! again from that altitude, not from what the IMU alone integrated meanwhile. A depth image
//! on which fewer than three regions agree within [`AGREE_M`] (an edge under the camera) is
//! not a reading of the floor.

use crate::altitude::{AltitudeConfig, AltitudeFilter, FloorRegions};
use crate::velocity::{self, VelocityObserver};
use perception::samples::{DepthImage, ImuSample, SlamPose};
use policy::obs::EstState;

/// Smoothing of SLAM z's finite difference, the vertical velocity while depth is stale (0..1,
/// weight of the new value).
const VEL_ALPHA: f32 = 0.3;
/// Depth readings over which the floor offset's seed from SLAM z is averaged (1 s at 30 Hz).
const SEED_READINGS: u32 = 30;
/// Standard gravity, m/s^2.
const GRAVITY_M_S2: f32 = 9.81;
/// A downward image is a floor reading only where at least three of its five regions lie
/// within this of their median, metres: otherwise the median is one region's reading of an
/// edge (a shelf's, a platform's). Hovering at a shelf's edge, the readings walked between
/// its top and the floor, each step small enough to pass for a climb, and the altitude fell
/// 0.9 m below the truth in a second: the filter then climbed the vehicle into the ceiling.
/// (All five within 0.3 m was too strict: beside a pillar one region sees its side, and the
/// readings stopped for long enough that the IMU alone carried the altitude 6 m off.)
pub const AGREE_M: f32 = 0.1;

/// Where the altitude of the estimate comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AltitudeSource {
    /// Downward depth fused with the IMU.
    DepthImu,
    /// The SLAM pose (no recent depth reading).
    Slam,
}

impl AltitudeSource {
    /// Name, for logs.
    pub fn name(self) -> &'static str {
        match self {
            Self::DepthImu => "depth_imu",
            Self::Slam => "slam",
        }
    }
}

/// The altitude part of the estimate, for the log and the evaluation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AltitudeEstimate {
    /// Stamp of the latest IMU sample folded in, ns (the sensors' clock).
    pub stamp_ns: u64,
    /// Altitude used by the estimate, metres up.
    pub altitude_up_m: f32,
    /// SLAM's own altitude, metres up.
    pub slam_up_m: f32,
    /// Height of the body origin above the surface below, metres.
    pub height_above_floor_m: f32,
    /// Height of the surface below, metres up.
    pub floor_up_m: f32,
    /// Floor changes detected so far.
    pub floor_changes: u32,
    /// Where the altitude comes from.
    pub source: AltitudeSource,
}

/// The estimator: a plain struct stepped with samples; no clock, no I/O.
#[derive(Debug, Clone)]
pub struct Estimator {
    config: AltitudeConfig,
    last_pose: Option<SlamPose>,
    /// North and east velocity.
    horizontal: VelocityObserver,
    /// SLAM z's smoothed finite difference, m/s down.
    slam_vel_down_m_s: f32,
    yaw_rate_rad_s: f32,
    altitude: Option<AltitudeFilter>,
    last_imu_ns: Option<u64>,
    last_depth_ns: u64,
    /// Sum and count of `SLAM altitude - height above floor` over the first readings.
    floor_seed: (f32, u32),
    /// Fused altitude less SLAM's at the last depth reading, metres: what carries the
    /// altitude on SLAM's changes while depth is stale.
    slam_offset_up_m: f32,
}

impl Default for Estimator {
    fn default() -> Self {
        Self::new(AltitudeConfig::default())
    }
}

impl Estimator {
    /// An estimator with these altitude gains.
    pub fn new(config: AltitudeConfig) -> Self {
        Self {
            config,
            last_pose: None,
            horizontal: VelocityObserver::default(),
            slam_vel_down_m_s: 0.0,
            yaw_rate_rad_s: 0.0,
            altitude: None,
            last_imu_ns: None,
            last_depth_ns: 0,
            floor_seed: (0.0, 0),
            slam_offset_up_m: 0.0,
        }
    }

    /// Takes a new SLAM pose.
    pub fn on_pose(&mut self, p: &SlamPose) {
        if let Some(prev) = &self.last_pose {
            let dt = p.header.stamp_ns.saturating_sub(prev.header.stamp_ns) as f32 * 1e-9;
            if dt > 1e-4 && dt < 0.5 {
                let v = (p.pos_ned_m[2] - prev.pos_ned_m[2]) / dt;
                self.slam_vel_down_m_s += VEL_ALPHA * (v - self.slam_vel_down_m_s);
            }
        }
        self.horizontal.on_pose(p);
        self.last_pose = Some(*p);
    }

    /// Takes a new IMU sample: yaw rate, and vertical acceleration for the altitude filter.
    pub fn on_imu(&mut self, s: &ImuSample) {
        self.yaw_rate_rad_s = s.gyro_body_rad_s[2];
        self.horizontal.on_imu(s);
        let t = s.header.stamp_ns;
        if let (Some(prev), Some(f)) = (self.last_imu_ns, self.altitude.as_mut()) {
            // The specific force turned into NED by the last pose's attitude (a tilted
            // airframe's body z is not down), as the horizontal observer holds it; before the
            // first pose, body z.
            let f_down = match self.horizontal.attitude() {
                Some(q) => velocity::rotate(q, s.accel_body_m_s2)[2],
                None => s.accel_body_m_s2[2],
            };
            let accel_up = -(f_down + GRAVITY_M_S2);
            f.on_imu(accel_up, t.saturating_sub(prev) as f32 * 1e-9);
        }
        self.last_imu_ns = Some(t);
    }

    /// Takes a downward depth image: height below the camera by the five-region median
    /// ([`crate::altitude::downward_altimetry`]), fused into the altitude; frames without enough valid pixels
    /// are skipped. The floor offset is seeded from SLAM z, averaged over the first second of
    /// readings (SLAM has not drifted yet where it started).
    pub fn on_down_depth(&mut self, d: &DepthImage) {
        let Some(regions) = FloorRegions::of(d) else {
            return;
        };
        if !regions.agreed(AGREE_M) {
            return;
        }
        let h_cam = regions.height_m();
        let h = (h_cam - self.config.camera_mount_up_m).max(0.0);
        let t = d.header.stamp_ns;
        let Some(p) = &self.last_pose else {
            return;
        };
        let slam_up = -p.pos_ned_m[2];
        let f = self
            .altitude
            .get_or_insert_with(|| AltitudeFilter::new(self.config, slam_up - h));
        if self.floor_seed.1 < SEED_READINGS {
            self.floor_seed.0 += slam_up - h;
            self.floor_seed.1 += 1;
            f.reseed_floor(self.floor_seed.0 / self.floor_seed.1 as f32);
        }
        let stale_s = t.saturating_sub(self.last_depth_ns) as f32 * 1e-9;
        if self.last_depth_ns != 0 && stale_s > self.config.depth_timeout_s {
            // SLAM carried the altitude meanwhile (what the estimate showed): go on from it.
            f.restart(t, h, slam_up + self.slam_offset_up_m);
        } else {
            f.on_height(t, h);
        }
        self.slam_offset_up_m = f.altitude_up_m() - slam_up;
        self.last_depth_ns = t;
    }

    /// SLAM's altitude carried from where the fused one left it (SLAM's alone before any
    /// depth reading), metres up.
    fn slam_carried_up_m(&self) -> f32 {
        self.last_pose.map_or(0.0, |p| -p.pos_ned_m[2]) + self.slam_offset_up_m
    }

    /// True once a pose has arrived.
    pub fn ready(&self) -> bool {
        self.last_pose.is_some()
    }

    /// Yaw rate, rad/s, from the gyro.
    pub fn yaw_rate_rad_s(&self) -> f32 {
        self.yaw_rate_rad_s
    }

    /// The altitude filter, while its depth readings are recent.
    fn fresh_altitude(&self) -> Option<&AltitudeFilter> {
        let now = self.last_imu_ns.unwrap_or(0).max(self.last_depth_ns);
        let age_s = now.saturating_sub(self.last_depth_ns) as f32 * 1e-9;
        self.altitude
            .as_ref()
            .filter(|_| age_s <= self.config.depth_timeout_s)
    }

    /// The altitude part of the estimate.
    pub fn altitude(&self) -> AltitudeEstimate {
        let slam_up_m = self.last_pose.map_or(0.0, |p| -p.pos_ned_m[2]);
        let floor_changes = self
            .altitude
            .as_ref()
            .map_or(0, AltitudeFilter::floor_changes);
        let stamp_ns = self.last_imu_ns.unwrap_or(0);
        match self.fresh_altitude() {
            Some(f) => AltitudeEstimate {
                stamp_ns,
                altitude_up_m: f.altitude_up_m(),
                slam_up_m,
                height_above_floor_m: f.height_above_floor_m(),
                floor_up_m: f.altitude_up_m() - f.height_above_floor_m(),
                floor_changes,
                source: AltitudeSource::DepthImu,
            },
            None => {
                let floor_up_m = self
                    .altitude
                    .as_ref()
                    .map_or(0.0, |f| f.altitude_up_m() - f.height_above_floor_m());
                let altitude_up_m = self.slam_carried_up_m();
                AltitudeEstimate {
                    stamp_ns,
                    altitude_up_m,
                    slam_up_m,
                    height_above_floor_m: altitude_up_m - floor_up_m,
                    floor_up_m,
                    floor_changes,
                    source: AltitudeSource::Slam,
                }
            }
        }
    }

    /// The current estimate.
    pub fn state(&self) -> EstState {
        let p = self.last_pose.unwrap_or_default();
        let mut pos_ned_m = p.pos_ned_m;
        let [vn, ve] = self.horizontal.vel_ne_m_s();
        let mut vel_ned_m_s = [vn, ve, self.slam_vel_down_m_s];
        let mut height_above_floor_m = None;
        if let Some(f) = self.fresh_altitude() {
            pos_ned_m[2] = -f.altitude_up_m();
            vel_ned_m_s[2] = -f.vel_up_m_s();
            height_above_floor_m = Some(f.height_above_floor_m());
        } else {
            pos_ned_m[2] = -self.slam_carried_up_m();
        }
        EstState {
            pos_ned_m,
            vel_ned_m_s,
            yaw_rad: if self.last_pose.is_some() {
                p.yaw_rad()
            } else {
                0.0
            },
            height_above_floor_m,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use perception::samples::SampleHeader;

    fn pose(t_ns: u64, down_m: f32) -> SlamPose {
        SlamPose {
            header: SampleHeader {
                stamp_ns: t_ns,
                seq: 0,
            },
            pos_ned_m: [1.0, 2.0, down_m],
            q_ned_from_body: [1.0, 0.0, 0.0, 0.0],
            quality: 1.0,
        }
    }

    fn flat_image(t_ns: u64, depth_mm: u16) -> DepthImage {
        let mut d = DepthImage {
            header: SampleHeader {
                stamp_ns: t_ns,
                seq: 0,
            },
            width: 16,
            height: 12,
            fx: 10.0,
            fy: 10.0,
            cx: 7.5,
            cy: 5.5,
            ..DepthImage::default()
        };
        d.depth_mm[..16 * 12].fill(depth_mm);
        d
    }

    fn imu(t_ns: u64) -> ImuSample {
        ImuSample {
            header: SampleHeader {
                stamp_ns: t_ns,
                seq: 0,
            },
            accel_body_m_s2: [0.0, 0.0, -GRAVITY_M_S2],
            gyro_body_rad_s: [0.0; 3],
        }
    }

    #[test]
    fn depth_altitude_replaces_a_drifting_slam_z_and_falls_back_when_depth_stops() {
        let mut e = Estimator::default();
        // Hovering 1.5 m up (camera 1.7 m above the floor); after 40 readings SLAM z drifts
        // down 1 cm per step.
        let slam_down = |i: u64| -1.5 + 0.01 * i.saturating_sub(240) as f32;
        for i in 0..400u64 {
            let t = i * 5_000_000;
            e.on_imu(&imu(t));
            if i % 6 == 0 {
                e.on_pose(&pose(t, slam_down(i)));
                e.on_down_depth(&flat_image(t, 1700));
            }
        }
        let s = e.state();
        assert!((s.pos_ned_m[2] + 1.5).abs() < 0.02, "{:?}", s.pos_ned_m);
        let a = e.altitude();
        assert_eq!(a.source, AltitudeSource::DepthImu);
        assert!((a.slam_up_m + slam_down(396)).abs() < 1e-3);
        assert!(a.slam_up_m < 0.0, "SLAM drifted by more than the altitude");
        // Depth stops: after the timeout SLAM carries the altitude, and the estimate says
        // so. It goes on from where the fused altitude was, not from SLAM's drifted z: SLAM
        // reads 0.1 m up while the vehicle hovers at 1.5 m.
        let drifted = slam_down(396);
        for i in 400..600u64 {
            let t = i * 5_000_000;
            e.on_imu(&imu(t));
            e.on_pose(&pose(t, drifted));
        }
        assert_eq!(e.altitude().source, AltitudeSource::Slam);
        assert!(
            (e.state().pos_ned_m[2] + 1.5).abs() < 0.02,
            "{:?}",
            e.state()
        );
        assert_eq!(e.state().height_above_floor_m, None);
        // SLAM's changes carry it: SLAM climbs 0.2 m, so does the estimate.
        e.on_pose(&pose(600 * 5_000_000, drifted - 0.2));
        assert!(
            (e.state().pos_ned_m[2] + 1.7).abs() < 0.02,
            "{:?}",
            e.state()
        );
        assert!((e.altitude().altitude_up_m - 1.7).abs() < 0.02);
    }

    #[test]
    fn a_tilted_airframe_s_accelerometer_is_turned_by_the_pose_s_attitude() {
        // Hovering still, rolled 20 degrees (the pose says so): the accelerometer reads
        // gravity's reaction along the tilted body z, 0.59 m/s^2 short of 1 g on it. Taken
        // as level, that is a fall the depth readings keep pulling back; turned by the
        // attitude, nothing moves.
        let roll = 20f32.to_radians();
        let q = [(roll / 2.0).cos(), (roll / 2.0).sin(), 0.0, 0.0];
        let g = GRAVITY_M_S2;
        let f = [0.0, -g * roll.sin(), -g * roll.cos()];
        let mut e = Estimator::default();
        let mut worst = 0.0f32;
        for i in 0..600u64 {
            let t = i * 5_000_000;
            e.on_imu(&ImuSample {
                accel_body_m_s2: f,
                ..imu(t)
            });
            if i % 6 == 0 {
                e.on_pose(&SlamPose {
                    q_ned_from_body: q,
                    ..pose(t, -1.5)
                });
            }
            if i % 20 == 0 {
                e.on_down_depth(&flat_image(t, 1700));
            }
            if i > 200 {
                let v = e.state().vel_ned_m_s;
                worst = worst.max(v[2].abs()).max(v[0].hypot(v[1]));
            }
        }
        assert!(worst < 0.02, "{worst}");
    }

    #[test]
    fn after_a_long_dropout_depth_goes_on_from_the_carried_altitude_not_the_imus() {
        let mut e = Estimator::default();
        for i in 0..120u64 {
            let t = i * 5_000_000;
            e.on_imu(&imu(t));
            if i % 6 == 0 {
                e.on_pose(&pose(t, -1.5));
                e.on_down_depth(&flat_image(t, 1700));
            }
        }
        let changes = e.altitude().floor_changes;
        // 3 s without depth, the IMU biased 0.3 m/s^2 up: alone it would carry the height
        // 1.35 m off. SLAM holds, and carries the altitude.
        for i in 120..720u64 {
            let t = i * 5_000_000;
            let mut s = imu(t);
            s.accel_body_m_s2[2] -= 0.3;
            e.on_imu(&s);
            if i % 6 == 0 {
                e.on_pose(&pose(t, -1.5));
            }
        }
        assert!(
            (e.state().pos_ned_m[2] + 1.5).abs() < 0.02,
            "{:?}",
            e.state()
        );
        // Depth is back over the same floor: the altitude goes on at 1.5 m, no floor change.
        let t = 720 * 5_000_000;
        e.on_imu(&imu(t));
        e.on_down_depth(&flat_image(t, 1700));
        assert!(
            (e.state().pos_ned_m[2] + 1.5).abs() < 0.02,
            "{:?}",
            e.state()
        );
        assert_eq!(e.altitude().floor_changes, changes);
        assert_eq!(e.altitude().source, AltitudeSource::DepthImu);
    }

    #[test]
    fn an_edge_under_the_camera_is_not_a_reading_of_the_floor() {
        let mut e = Estimator::default();
        for i in 0..120u64 {
            let t = i * 5_000_000;
            e.on_imu(&imu(t));
            if i % 6 == 0 {
                e.on_pose(&pose(t, -1.5));
                e.on_down_depth(&flat_image(t, 1700));
            }
        }
        let before = e.state().pos_ned_m[2];
        // Hovering at an edge: nothing moves the altitude.
        for i in 120..240u64 {
            let t = i * 5_000_000;
            e.on_imu(&imu(t));
            if i % 6 == 0 {
                e.on_pose(&pose(t, -1.5));
                // Three levels, no three regions agreeing: the top-left quadrant 0.5 m, the
                // bottom-left 1.0 m, the rest of the left half 0.75 m, the right half the floor.
                let mut d = flat_image(t, 1700);
                for row in 0..12 {
                    let mm = match row {
                        0..=4 => 500,
                        7..=11 => 1000,
                        _ => 750,
                    };
                    d.depth_mm[row * 16..row * 16 + 8].fill(mm);
                }
                e.on_down_depth(&d);
            }
        }
        assert!(
            (e.state().pos_ned_m[2] - before).abs() < 0.02,
            "{:?}",
            e.state()
        );
    }
}
