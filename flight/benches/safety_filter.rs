//! The 3D safety filter's cost per decision: taking the range sensors' new samples into the
//! local obstacle map, then filtering one command, as the control loop does every 20 ms.
//!
//! The samples are the SITL's own renderings (`sitl::sensors`) along a flight through the
//! default arena: up the west corridor at 0.8 m/s and 1.5 m, across the hall past the pillar,
//! and over the ledge into the raised room, at 200 Hz physics and the sensors' own rates.
//!
//! Two runs. **Closed loop** (the figure): a guidance steers at each waypoint in turn at the
//! limits, the vehicle follows the layer's setpoint through a first-order lag (0.3 s), and
//! the sensors render where it is. **Open loop** (the stress case): the vehicle flies the
//! route at 0.8 m/s whatever the layer sends, so the filter's disturbance estimate, which
//! takes the motion for a push, grows to its 1.5 m/s cap and every bound reaches farthest
//! (about 4.7 m against 2.4 m): the most points a decision can meet. Until 2026-12-23 the
//! bench ran only that case and called it the per-decision cost.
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

/// Time per decision, ns, and what the filter met.
#[derive(Default)]
struct Run {
    observe: Vec<u64>,
    apply: Vec<u64>,
    both: Vec<u64>,
    /// Commands the filter changed.
    changed: usize,
    /// Constraints that bound, summed over the decisions.
    constraints: u64,
    points_at_end: usize,
    /// Flight time, seconds.
    flown_s: f64,
}

/// The vehicle's velocity lag behind the setpoint in the closed loop, seconds.
const LAG_S: f64 = 0.3;
/// A waypoint is reached within this, metres.
const REACHED_M: f64 = 0.3;

/// Flies the route: closed (the vehicle follows the layer's setpoint) or open loop (it flies
/// the route at 0.8 m/s whatever the layer sends).
fn fly(closed: bool) -> Run {
    let cfg = Config::bundled().expect("config");
    let world = World::default_arena();
    let mut layer = SafetyLayer::new(cfg.limits, cfg.safety);
    let mut sensors = SensorSuite::new(SensorConfig::default(), 0);
    let mut latest = Latest::default();
    // A goal far ahead: no slow-down near it, the filter alone shapes the command.
    let mut obs = Observation::default();
    obs.state[0] = 10.0;
    let mut run = Run::default();
    let dt = 0.005;
    let mut t = 0.0;
    let mut step = 0u64;
    let mut pos = Vector3::from(ROUTE[0]);
    let mut vel = Vector3::zeros();
    // The setpoint in force, local frame (north, east, up).
    let mut set = Vector3::zeros();
    for leg in ROUTE.windows(2) {
        let (a, b) = (Vector3::from(leg[0]), Vector3::from(leg[1]));
        let secs = (b - a).norm() / 0.8;
        let (yaw, open_vel) = ((b - a).y.atan2((b - a).x), (b - a) / secs);
        if !closed {
            pos = a;
        }
        let mut s = 0.0;
        // Closed: until the waypoint is reached (or three times the leg's time).
        while if closed {
            (b - pos).norm() > REACHED_M && s < 3.0 * secs
        } else {
            s < secs
        } {
            if closed {
                vel += (set - vel) * (dt / LAG_S);
                pos += vel * dt;
            } else {
                vel = open_vel;
                pos = a + open_vel * s;
            }
            let v = VehicleState {
                pos_ned_m: Vector3::new(pos.x, pos.y, -pos.z),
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
                    pos_ned_m: [pos.x as f32, pos.y as f32, -pos.z as f32],
                    vel_ned_m_s: [vel.x as f32, vel.y as f32, -vel.z as f32],
                    yaw_rad: yaw as f32,
                    height_above_floor_m: None,
                };
                let cmd = if closed {
                    // At the limits towards the waypoint, slowing within the last metre.
                    let to = b - pos;
                    Action {
                        vx: to.xy().norm().min(1.0) as f32,
                        yaw_rate: 0.0,
                        vz_up: (to.z / 0.3).clamp(-1.0, 1.0) as f32,
                    }
                } else {
                    Action {
                        vx: 1.0,
                        yaw_rate: 0.0,
                        vz_up: if open_vel.z > 0.0 { 1.0 } else { -0.3 },
                    }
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
                let (out, _) = layer.apply(cmd, &obs, None, &est);
                let t2 = Instant::now();
                std::hint::black_box(out);
                run.observe.push((t1 - t0).as_nanos() as u64);
                run.apply.push((t2 - t1).as_nanos() as u64);
                run.both.push((t2 - t0).as_nanos() as u64);
                let report = layer.last_filter();
                run.changed += usize::from(report.changed);
                run.constraints += u64::from(report.constraints);
                // Body (forward, right, down) to the local frame (north, east, up).
                let [f, r, d] = out.vel_body_frd_m_s().map(f64::from);
                let (sy, cy) = yaw.sin_cos();
                set = Vector3::new(cy * f - sy * r, sy * f + cy * r, -d);
            }
            s += dt;
            t += dt;
        }
    }
    run.points_at_end = layer.local_map().len();
    run.flown_s = t;
    run
}

fn report(name: &str, mut run: Run) {
    let n = run.both.len();
    println!(
        "3D safety filter along the default arena's route, {name}: {n} decisions over {:.1} s, {} commands changed, {:.0} constraints bound per decision",
        run.flown_s,
        run.changed,
        run.constraints as f64 / n.max(1) as f64
    );
    for (label, v) in [
        (
            "map update (scan + both depth images when new)",
            &mut run.observe,
        ),
        (
            "safety layer apply (rules + filter)            ",
            &mut run.apply,
        ),
        (
            "per decision, both                             ",
            &mut run.both,
        ),
    ] {
        let m = mean(v);
        println!(
            "  {label}: median {:.1} us, p99 {:.1} us, mean {m:.1} us",
            pct(v, 0.5),
            pct(v, 0.99)
        );
    }
    println!("  points held at the end: {}", run.points_at_end);
}

fn main() {
    report("closed loop", fly(true));
    report(
        "open loop (motion ignores the setpoint: the largest reach)",
        fly(false),
    );
}
