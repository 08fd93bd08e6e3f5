//! The 3D safety filter's cost per decision: taking the range sensors' new samples into the
//! local obstacle map, then filtering one command, as the control loop does every 20 ms.
//!
//! The samples are the SITL's own renderings (`sitl::sensors`) along a flight through the
//! default arena: up the west corridor at 0.8 m/s and 1.5 m, across the hall past the pillar,
//! and over the ledge into the raised room, at 200 Hz physics and the sensors' own rates.
//!
//! Run: `cargo bench -p flight --bench safety_filter`. Results go in docs/benchmarks.md.

use flight::config::Config;
use flight::safety::SafetyLayer;
use nalgebra::Vector3;
use perception::samples::{DepthImage, ImuSample, LidarScan, SlamPose};
use policy::obs::{EstState, Observation};
use policy::Action;
use sitl::sensors::{Camera, Scene, SensorConfig, SensorSink, SensorSuite};
use sitl::vehicle::VehicleState;
use std::time::Instant;
use world::World;

/// The newest sample of each range sensor, and whether it is new since the last decision.
#[derive(Default)]
struct Latest {
    scan: Option<Box<LidarScan>>,
    fwd: Option<Box<DepthImage>>,
    down: Option<Box<DepthImage>>,
    up: Option<Box<DepthImage>>,
}

impl SensorSink for Latest {
    fn imu(&mut self, _: &ImuSample) {}
    fn scan(&mut self, s: &LidarScan) {
        self.scan = Some(Box::new(*s));
    }
    fn depth(&mut self, camera: Camera, d: &DepthImage) {
        let slot = match camera {
            Camera::Forward => &mut self.fwd,
            Camera::Down => &mut self.down,
            Camera::Up => &mut self.up,
        };
        *slot = Some(Box::new(*d));
    }
    fn pose(&mut self, _: &SlamPose) {}
}

fn mean(v: &[u64]) -> f64 {
    v.iter().sum::<u64>() as f64 / v.len().max(1) as f64 / 1000.0
}

fn pct(v: &mut [u64], p: f64) -> f64 {
    v.sort_unstable();
    v[((v.len() as f64 - 1.0) * p).round() as usize] as f64 / 1000.0
}

/// Waypoints (north, east, up) of the bench's route; flown in straight legs at 0.8 m/s.
const ROUTE: [[f64; 3]; 6] = [
    [1.1, 1.1, 1.5],
    [9.7, 1.1, 1.5],
    [9.7, 4.0, 1.5],
    [6.0, 4.6, 1.5],
    [4.0, 4.1, 1.9],
    [2.5, 4.1, 1.9],
];

fn main() {
    let cfg = Config::bundled().expect("config");
    let world = World::default_arena();
    let mut layer = SafetyLayer::new(cfg.limits, cfg.safety);
    let mut sensors = SensorSuite::new(SensorConfig::default(), 0);
    let mut latest = Latest::default();
    // A goal far ahead: no slow-down near it, the filter alone shapes the command.
    let mut obs = Observation::default();
    obs.state[0] = 10.0;
    let (mut observe, mut filter, mut both) = (Vec::new(), Vec::new(), Vec::new());
    let dt = 0.005;
    let mut t = 0.0;
    let mut step = 0u64;
    for leg in ROUTE.windows(2) {
        let (a, b) = (Vector3::from(leg[0]), Vector3::from(leg[1]));
        let d = b - a;
        let secs = d.norm() / 0.8;
        let yaw = d.y.atan2(d.x);
        let vel = d / secs;
        let mut s = 0.0;
        while s < secs {
            let p = a + vel * s;
            let v = VehicleState {
                pos_ned_m: Vector3::new(p.x, p.y, -p.z),
                vel_ned_m_s: Vector3::new(vel.x, vel.y, -vel.z),
                accel_ned_m_s2: Vector3::zeros(),
                yaw_rad: yaw,
                yaw_rate_rad_s: 0.0,
                on_ground: false,
            };
            let scene = Scene {
                world: &world,
                vehicle: &v,
                now_s: t,
                armed: true,
            };
            sensors.poll(&scene, &mut latest);
            step += 1;
            // A decision every 20 ms.
            if step.is_multiple_of(4) {
                let est = EstState {
                    pos_ned_m: [p.x as f32, p.y as f32, -p.z as f32],
                    vel_ned_m_s: [vel.x as f32, vel.y as f32, -vel.z as f32],
                    yaw_rad: yaw as f32,
                    height_above_floor_m: None,
                };
                let cmd = Action {
                    vx: 1.0,
                    yaw_rate: 0.0,
                    vz_up: if vel.z > 0.0 { 1.0 } else { -0.3 },
                };
                let t0 = Instant::now();
                layer.observe(
                    &est,
                    latest.scan.as_deref(),
                    latest.fwd.as_deref(),
                    latest.down.as_deref(),
                    latest.up.as_deref(),
                );
                let t1 = Instant::now();
                let out = layer.apply(cmd, &obs, None, &est);
                let t2 = Instant::now();
                std::hint::black_box(out);
                observe.push((t1 - t0).as_nanos() as u64);
                filter.push((t2 - t1).as_nanos() as u64);
                both.push((t2 - t0).as_nanos() as u64);
            }
            s += dt;
            t += dt;
        }
    }
    let n = both.len();
    println!("3D safety filter along the default arena's route, {n} decisions:");
    println!(
        "  map update (scan + both depth images when new): median {:.1} us, p99 {:.1} us, mean {:.1} us",
        pct(&mut observe, 0.5),
        pct(&mut observe, 0.99),
        mean(&observe)
    );
    println!(
        "  safety layer apply (rules + filter):             median {:.1} us, p99 {:.1} us, mean {:.1} us",
        pct(&mut filter, 0.5),
        pct(&mut filter, 0.99),
        mean(&filter)
    );
    println!(
        "  per decision, both:                              median {:.1} us, p99 {:.1} us, mean {:.1} us",
        pct(&mut both, 0.5),
        pct(&mut both, 0.99),
        mean(&both)
    );
    println!("  points held at the end: {}", layer.local_map().len());
}
