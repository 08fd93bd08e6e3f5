//! Simulated sensors, ray-cast against the map: planar LiDAR scan, forward and downward depth
//! images, IMU with noise and bias, SLAM pose with noise.
//!
//! The same code serves lockstep (tests, training) and real time: [`SensorSuite::poll`] emits
//! every sample due at the simulation's time into a [`SensorSink`].
//!
//! Simplifications, on purpose: sensors are mounted level (the kinematic model has no roll or
//! pitch dynamics), so the IMU frame and the camera frames are heading-aligned.
//!
//! Noise models (all seeded by [`SensorConfig::seed`]):
//! - scan: Gaussian range noise `scan_noise_m`; no return reads `range_max_m`;
//! - depth: Gaussian noise of `depth_noise_per_m2 * d^2` metres, a fraction `depth_invalid`
//!   of pixels read 0 (invalid), and a fraction `outlier_fraction` of each camera's pixels read
//!   a range drawn uniformly between 0.1 m and the camera's longest range;
//! - IMU: a constant bias per run (uniform within `accel_bias_m_s2` / `gyro_bias_rad_s`) plus
//!   white noise `accel_noise_m_s2` / `gyro_noise_rad_s`;
//! - SLAM: Gaussian position noise `slam_pos_noise_m` and heading noise `slam_yaw_noise_rad`,
//!   plus a z drift where the geometry is corridor-like ([`crate::slam_drift`]).

use crate::slam_drift::{SlamDrift, SlamDriftConfig};
use crate::vehicle::VehicleState;
use nalgebra::Vector3;
use perception::samples::{
    DepthImage, ImuSample, LidarScan, SampleHeader, SlamPose, DEPTH_MAX_PIXELS, SCAN_MAX_SECTORS,
};
use world::raycast;
use world::rng::Rng;
use world::World;

/// Standard gravity, m/s^2.
const GRAVITY_M_S2: f64 = 9.81;
/// Height of the LiDAR above the body origin (bottom of the landing gear), metres.
pub const LIDAR_MOUNT_UP_M: f64 = 0.3;
/// Height of the cameras above the body origin, metres.
pub const CAMERA_MOUNT_UP_M: f64 = 0.2;

/// A pinhole depth camera.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraConfig {
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Horizontal field of view, degrees.
    pub hfov_deg: f64,
    /// Vertical field of view, degrees.
    pub vfov_deg: f64,
    /// Longest range reported, metres (beyond: invalid).
    pub max_range_m: f64,
    /// Frame rate, Hz.
    pub rate_hz: f64,
    /// Fraction of pixels that read a random range (speckle, reflections).
    pub outlier_fraction: f64,
}

/// Sensor rates, geometry and noise.
#[derive(Debug, Clone, PartialEq)]
pub struct SensorConfig {
    /// Seed of every noise source.
    pub seed: u64,
    /// IMU rate, Hz.
    pub imu_rate_hz: f64,
    /// Accelerometer white noise, m/s^2 (1 sigma).
    pub accel_noise_m_s2: f64,
    /// Gyro white noise, rad/s (1 sigma).
    pub gyro_noise_rad_s: f64,
    /// Accelerometer bias bound, m/s^2.
    pub accel_bias_m_s2: f64,
    /// Gyro bias bound, rad/s.
    pub gyro_bias_rad_s: f64,
    /// Scan rate, Hz.
    pub scan_rate_hz: f64,
    /// Sectors per scan (72 x 5 degrees by default).
    pub scan_sectors: usize,
    /// Shortest range, metres.
    pub scan_range_min_m: f64,
    /// Longest range, metres.
    pub scan_range_max_m: f64,
    /// Range noise, metres (1 sigma).
    pub scan_noise_m: f64,
    /// Forward camera (a D455-like field of view at a small resolution).
    pub depth_forward: CameraConfig,
    /// Downward camera.
    pub depth_down: CameraConfig,
    /// Upward ranger (None: the vehicle has none, and nothing is published).
    pub depth_up: Option<CameraConfig>,
    /// Depth noise coefficient: sigma = k * d^2, metres.
    pub depth_noise_per_m2: f64,
    /// Fraction of pixels reported invalid (0).
    pub depth_invalid: f64,
    /// SLAM pose rate, Hz.
    pub slam_rate_hz: f64,
    /// SLAM position noise, metres (1 sigma).
    pub slam_pos_noise_m: f64,
    /// SLAM heading noise, radians (1 sigma).
    pub slam_yaw_noise_rad: f64,
    /// SLAM z drift in corridor-like geometry.
    pub slam_z_drift: SlamDriftConfig,
}

impl Default for SensorConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            imu_rate_hz: 200.0,
            accel_noise_m_s2: 0.05,
            gyro_noise_rad_s: 0.003,
            accel_bias_m_s2: 0.05,
            gyro_bias_rad_s: 0.002,
            scan_rate_hz: 10.0,
            scan_sectors: 72,
            scan_range_min_m: 0.1,
            scan_range_max_m: 12.0,
            scan_noise_m: 0.01,
            depth_forward: CameraConfig {
                width: 64,
                height: 48,
                hfov_deg: 87.0,
                vfov_deg: 58.0,
                max_range_m: 6.0,
                rate_hz: 30.0,
                outlier_fraction: 0.0,
            },
            depth_down: CameraConfig {
                width: 32,
                height: 24,
                hfov_deg: 60.0,
                vfov_deg: 45.0,
                max_range_m: 6.0,
                rate_hz: 30.0,
                outlier_fraction: 0.02,
            },
            depth_up: Some(CameraConfig {
                width: 8,
                height: 8,
                hfov_deg: 45.0,
                vfov_deg: 45.0,
                max_range_m: 4.0,
                rate_hz: 15.0,
                outlier_fraction: 0.0,
            }),
            depth_noise_per_m2: 0.002,
            depth_invalid: 0.01,
            slam_rate_hz: 30.0,
            slam_pos_noise_m: 0.01,
            slam_yaw_noise_rad: 0.003,
            slam_z_drift: SlamDriftConfig::default(),
        }
    }
}

/// Which camera an image comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Camera {
    /// Looking forward along the heading.
    Forward,
    /// Looking straight down.
    Down,
    /// Looking straight up: a multizone time-of-flight ranger (8 x 8 zones over 45 degrees,
    /// as the VL53L5CX), since no camera sees a ceiling or a slab overhead.
    Up,
}

/// What the sensors see at one instant: the world and the vehicle's true state, whether it
/// comes from the built-in model ([`crate::sim::Sim::scene`]) or from an autopilot's ground
/// truth ([`crate::follow`]).
#[derive(Debug, Clone, Copy)]
pub struct Scene<'a> {
    /// The map.
    pub world: &'a World,
    /// True state of the vehicle.
    pub vehicle: &'a VehicleState,
    /// Time since the start, seconds (the samples' clock).
    pub now_s: f64,
    /// Motors running (at rest and disarmed the IMU feels exactly gravity).
    pub armed: bool,
}

/// Where simulated samples go: shared memory in real time, a buffer in lockstep.
pub trait SensorSink {
    /// An IMU sample.
    fn imu(&mut self, sample: &ImuSample);
    /// A LiDAR scan.
    fn scan(&mut self, sample: &LidarScan);
    /// A depth image.
    fn depth(&mut self, camera: Camera, sample: &DepthImage);
    /// A SLAM pose.
    fn pose(&mut self, sample: &SlamPose);
}

#[derive(Debug, Clone)]
struct Schedule {
    period_s: f64,
    next_s: f64,
}

impl Schedule {
    fn new(rate_hz: f64) -> Self {
        Self {
            period_s: 1.0 / rate_hz.max(0.1),
            next_s: 0.0,
        }
    }

    fn due(&mut self, now_s: f64) -> bool {
        if now_s + 1e-9 < self.next_s {
            return false;
        }
        self.next_s = (self.next_s + self.period_s).max(now_s);
        true
    }
}

/// All simulated sensors of one vehicle.
#[derive(Debug)]
pub struct SensorSuite {
    config: SensorConfig,
    rng: Rng,
    epoch_ns: u64,
    accel_bias: [f64; 3],
    gyro_bias: [f64; 3],
    imu_s: Schedule,
    scan_s: Schedule,
    fwd_s: Schedule,
    down_s: Schedule,
    up_s: Schedule,
    slam_s: Schedule,
    drift: SlamDrift,
    enabled: bool,
    // Samples are large; keep them here so `poll` never allocates.
    scan: Box<LidarScan>,
    image: Box<DepthImage>,
}

impl SensorSuite {
    /// Sensors stamping samples with `epoch_ns + simulation time` (0 in lockstep; CLOCK_MONOTONIC
    /// at start in real time, so stamps share the flight process's clock).
    pub fn new(config: SensorConfig, epoch_ns: u64) -> Self {
        let mut rng = Rng::new(config.seed);
        let mut bias = |bound: f64| {
            [
                rng.uniform(-bound, bound),
                rng.uniform(-bound, bound),
                rng.uniform(-bound, bound),
            ]
        };
        let accel_bias = bias(config.accel_bias_m_s2);
        let gyro_bias = bias(config.gyro_bias_rad_s);
        let drift = SlamDrift::new(config.slam_z_drift, &mut rng);
        Self {
            imu_s: Schedule::new(config.imu_rate_hz),
            scan_s: Schedule::new(config.scan_rate_hz),
            fwd_s: Schedule::new(config.depth_forward.rate_hz),
            down_s: Schedule::new(config.depth_down.rate_hz),
            up_s: Schedule::new(config.depth_up.as_ref().map_or(0.0, |c| c.rate_hz)),
            slam_s: Schedule::new(config.slam_rate_hz),
            rng,
            epoch_ns,
            accel_bias,
            gyro_bias,
            drift,
            config,
            enabled: true,
            scan: Box::new(LidarScan::default()),
            image: Box::new(DepthImage::default()),
        }
    }

    /// Stops (or restarts) every sensor, as a crashed driver would.
    pub fn set_enabled(&mut self, enabled: bool) {
        self.enabled = enabled;
    }

    /// The configuration in use.
    pub fn config(&self) -> &SensorConfig {
        &self.config
    }

    /// The stamp a sample taken at `now_s` (scene time) carries, ns.
    pub fn stamp_ns(&self, now_s: f64) -> u64 {
        self.epoch_ns + (now_s.max(0.0) * 1e9) as u64
    }

    /// The SLAM pose's current z error, metres (NED: positive reads lower than the truth).
    pub fn slam_z_error_m(&self) -> f64 {
        self.drift.z_error_m()
    }

    /// Emits every sample due at the simulation's current time.
    pub fn poll(&mut self, sim: &Scene<'_>, sink: &mut impl SensorSink) {
        if !self.enabled {
            return;
        }
        let now = sim.now_s;
        let header = SampleHeader {
            stamp_ns: self.stamp_ns(now),
            seq: 0,
        };
        if self.imu_s.due(now) {
            let s = self.imu(sim, header);
            sink.imu(&s);
        }
        if self.slam_s.due(now) {
            let s = self.slam(sim, header);
            sink.pose(&s);
        }
        if self.scan_s.due(now) {
            self.fill_scan(sim, header);
            sink.scan(&self.scan);
        }
        if self.fwd_s.due(now) {
            self.fill_image(sim, header, Camera::Forward);
            sink.depth(Camera::Forward, &self.image);
        }
        if self.down_s.due(now) {
            self.fill_image(sim, header, Camera::Down);
            sink.depth(Camera::Down, &self.image);
        }
        if self.config.depth_up.is_some() && self.up_s.due(now) {
            self.fill_image(sim, header, Camera::Up);
            sink.depth(Camera::Up, &self.image);
        }
    }

    fn imu(&mut self, sim: &Scene<'_>, header: SampleHeader) -> ImuSample {
        let v = sim.vehicle;
        let c = &self.config;
        // Specific force: what the accelerometer feels (reaction to gravity when at rest).
        let f_ned = v.accel_ned_m_s2 - Vector3::new(0.0, 0.0, GRAVITY_M_S2);
        let f_ned = if v.on_ground && !sim.armed {
            -Vector3::new(0.0, 0.0, GRAVITY_M_S2)
        } else {
            f_ned
        };
        let (s, co) = v.yaw_rad.sin_cos();
        let f_body = [
            co * f_ned.x + s * f_ned.y,
            -s * f_ned.x + co * f_ned.y,
            f_ned.z,
        ];
        let gyro = [0.0, 0.0, v.yaw_rate_rad_s];
        let mut out = ImuSample {
            header,
            ..ImuSample::default()
        };
        for k in 0..3 {
            out.accel_body_m_s2[k] =
                (f_body[k] + self.accel_bias[k] + self.rng.gauss(c.accel_noise_m_s2)) as f32;
            out.gyro_body_rad_s[k] =
                (gyro[k] + self.gyro_bias[k] + self.rng.gauss(c.gyro_noise_rad_s)) as f32;
        }
        out
    }

    fn slam(&mut self, sim: &Scene<'_>, header: SampleHeader) -> SlamPose {
        let v = sim.vehicle;
        let c = &self.config;
        let yaw = v.yaw_rad + self.rng.gauss(c.slam_yaw_noise_rad);
        let z_error = self.drift.update(sim.world, &v.pos_ned_m, &mut self.rng);
        let (sh, ch) = (yaw / 2.0).sin_cos();
        SlamPose {
            header,
            pos_ned_m: [
                (v.pos_ned_m.x + self.rng.gauss(c.slam_pos_noise_m)) as f32,
                (v.pos_ned_m.y + self.rng.gauss(c.slam_pos_noise_m)) as f32,
                (v.pos_ned_m.z + z_error + self.rng.gauss(c.slam_pos_noise_m)) as f32,
            ],
            q_ned_from_body: [ch as f32, 0.0, 0.0, sh as f32],
            quality: 1.0,
        }
    }

    fn fill_scan(&mut self, sim: &Scene<'_>, header: SampleHeader) {
        let v = sim.vehicle;
        let c = &self.config;
        let n = c.scan_sectors.clamp(1, SCAN_MAX_SECTORS);
        let inc = std::f64::consts::TAU / n as f64;
        let origin = v.pos_ned_m - Vector3::new(0.0, 0.0, LIDAR_MOUNT_UP_M);
        let s = &mut *self.scan;
        s.header = header;
        s.angle_min_rad = 0.0;
        s.angle_increment_rad = inc as f32;
        s.range_min_m = c.scan_range_min_m as f32;
        s.range_max_m = c.scan_range_max_m as f32;
        s.count = n as u32;
        s.reserved = 0;
        for i in 0..n {
            // Sector i points at angle i * inc clockwise from the heading (NED: +yaw).
            let a = v.yaw_rad + i as f64 * inc;
            let dir = Vector3::new(a.cos(), a.sin(), 0.0);
            let r = raycast(sim.world, &origin, &dir)
                .map(|r| r + self.rng.gauss(c.scan_noise_m))
                .unwrap_or(c.scan_range_max_m)
                .clamp(c.scan_range_min_m, c.scan_range_max_m);
            s.ranges_m[i] = r as f32;
        }
    }

    fn fill_image(&mut self, sim: &Scene<'_>, header: SampleHeader, camera: Camera) {
        let v = sim.vehicle;
        let cam = match camera {
            Camera::Forward => self.config.depth_forward.clone(),
            Camera::Down => self.config.depth_down.clone(),
            Camera::Up => match &self.config.depth_up {
                Some(c) => c.clone(),
                None => return,
            },
        };
        let (w, h) = (cam.width.max(1), cam.height.max(1));
        let (w, h) = if (w as usize) * (h as usize) > DEPTH_MAX_PIXELS {
            (96, 72)
        } else {
            (w, h)
        };
        let fx = f64::from(w) / 2.0 / (cam.hfov_deg.to_radians() / 2.0).tan();
        let fy = f64::from(h) / 2.0 / (cam.vfov_deg.to_radians() / 2.0).tan();
        let (cx, cy) = (f64::from(w) / 2.0 - 0.5, f64::from(h) / 2.0 - 0.5);
        let origin = v.pos_ned_m - Vector3::new(0.0, 0.0, CAMERA_MOUNT_UP_M);
        let (sy, cyaw) = v.yaw_rad.sin_cos();
        let fwd = Vector3::new(cyaw, sy, 0.0);
        let right = Vector3::new(-sy, cyaw, 0.0);
        let down = Vector3::new(0.0, 0.0, 1.0);
        let img = &mut *self.image;
        img.header = header;
        img.width = w;
        img.height = h;
        img.fx = fx as f32;
        img.fy = fy as f32;
        img.cx = cx as f32;
        img.cy = cy as f32;
        for row in 0..h {
            for col in 0..w {
                let xc = (f64::from(col) - cx) / fx;
                let yc = (f64::from(row) - cy) / fy;
                // Optical axis has unit length in `dir`, so the ray parameter is the depth.
                let dir = match camera {
                    Camera::Forward => fwd + right * xc + down * yc,
                    // Looking down: image right is body right, image down is body backward.
                    Camera::Down => down + right * xc - fwd * yc,
                    // Looking up: image right is body right, image down is body forward.
                    Camera::Up => -down + right * xc + fwd * yc,
                };
                let depth = raycast(sim.world, &origin, &dir);
                let noisy = depth
                    .filter(|d| *d * dir.norm() <= cam.max_range_m)
                    .map(|d| d + self.rng.gauss(self.config.depth_noise_per_m2 * d * d));
                let invalid = self.rng.uniform(0.0, 1.0) < self.config.depth_invalid;
                let noisy = if self.rng.uniform(0.0, 1.0) < cam.outlier_fraction {
                    Some(self.rng.uniform(0.1, cam.max_range_m))
                } else {
                    noisy
                };
                let mm = match noisy {
                    Some(d) if !invalid && d > 0.0 => (d * 1000.0).round().min(65535.0) as u16,
                    _ => 0,
                };
                img.depth_mm[(row * w + col) as usize] = mm;
            }
        }
    }
}

/// Keeps the latest sample of each stream; for lockstep use and tests.
#[derive(Debug, Default, Clone)]
pub struct LatestSamples {
    /// Latest IMU sample.
    pub imu: Option<ImuSample>,
    /// Latest scan.
    pub scan: Option<Box<LidarScan>>,
    /// Latest forward depth image.
    pub depth_forward: Option<Box<DepthImage>>,
    /// Latest downward depth image.
    pub depth_down: Option<Box<DepthImage>>,
    /// Latest upward ranger image.
    pub depth_up: Option<Box<DepthImage>>,
    /// Latest SLAM pose.
    pub pose: Option<SlamPose>,
    /// Samples received per stream: imu, scan, forward, down, pose, up.
    pub counts: [u64; 6],
}

impl SensorSink for LatestSamples {
    fn imu(&mut self, s: &ImuSample) {
        self.imu = Some(*s);
        self.counts[0] += 1;
    }
    fn scan(&mut self, s: &LidarScan) {
        match &mut self.scan {
            Some(b) => **b = *s,
            None => self.scan = Some(Box::new(*s)),
        }
        self.counts[1] += 1;
    }
    fn depth(&mut self, camera: Camera, s: &DepthImage) {
        let (slot, i) = match camera {
            Camera::Forward => (&mut self.depth_forward, 2),
            Camera::Down => (&mut self.depth_down, 3),
            Camera::Up => (&mut self.depth_up, 5),
        };
        match slot {
            Some(b) => **b = *s,
            None => *slot = Some(Box::new(*s)),
        }
        self.counts[i] += 1;
    }
    fn pose(&mut self, s: &SlamPose) {
        self.pose = Some(*s);
        self.counts[4] += 1;
    }
}
