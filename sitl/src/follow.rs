//! Follow mode: the built-in vehicle model is off; the vehicle's true state comes from an
//! autopilot's ground truth (PX4 SIH's HIL_STATE_QUATERNION on its display link), and the same
//! sensor code renders every sensor of the arena from it.
//!
//! - [`Follower`] is the pure part: it maps ground-truth fixes into the map frame (the first
//!   fix is the start pad, PX4's home), dead-reckons between fixes, derives the acceleration
//!   for the IMU, and checks contact with the arena. No I/O, no clock.
//! - [`run`] is the I/O edge: a MAVLink link by URL (UDP or serial, so PX4 SIH on a flight
//!   controller works the same), the sensor publishers, and a force-disarm sent to the
//!   autopilot when the vehicle touches the arena, as hitting a wall would stop it.
//!
//! The start pad must be under the vehicle when the first fix arrives: start the follower
//! before take-off. PX4 SIH's ground is flat at its home altitude, so it cannot land on a
//! platform of the map; flying into one is contact, as with any box.

use crate::geo::Geodetic;
use crate::runner::{IceoryxSink, Truth};
use crate::sensors::{Scene, SensorConfig, SensorSuite};
use crate::sim::CrashRecord;
use crate::vehicle::{wrap_pi, CrashCause, VehicleState};
use mavlink::dialects::common::{
    MavCmd, MavMessage, MavModeFlag, COMMAND_LONG_DATA, HIL_STATE_QUATERNION_DATA,
};
use nalgebra::Vector3;
use std::time::{Duration, Instant};
use tokio::sync::watch;
use world::{Contact, World};

/// Magic param2 of MAV_CMD_COMPONENT_ARM_DISARM that forces a disarm in the air.
const FORCE_DISARM_MAGIC: f32 = 21196.0;
/// Longest dead-reckoning past the last fix, seconds; beyond it the state holds still.
const MAX_EXTRAPOLATION_S: f64 = 0.2;
/// Time constant of the low-pass on the differentiated velocity, seconds.
const ACCEL_TAU_S: f64 = 0.08;
/// Within this height of the surface below, and slower than [`ON_GROUND_MAX_VZ_M_S`], the
/// vehicle counts as resting on it.
const ON_GROUND_TOLERANCE_M: f64 = 0.05;
/// See [`ON_GROUND_TOLERANCE_M`].
const ON_GROUND_MAX_VZ_M_S: f64 = 0.3;

/// Settings of a follower.
#[derive(Debug, Clone, PartialEq)]
pub struct FollowConfig {
    /// Index of the map's start pose that the first fix is placed at.
    pub start_index: usize,
    /// Radius of the collision sphere, metres (the built-in model's default).
    pub radius_m: f64,
    /// Touch-down speed above which ground contact is a crash, m/s.
    pub crash_speed_m_s: f64,
}

impl Default for FollowConfig {
    fn default() -> Self {
        let v = crate::vehicle::VehicleParams::default();
        Self {
            start_index: 0,
            radius_m: v.radius_m,
            crash_speed_m_s: v.crash_speed_m_s,
        }
    }
}

/// Why a fix was not taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum FixError {
    /// Latitude, longitude or altitude out of range.
    #[error("position out of range")]
    BadPosition,
    /// The attitude quaternion is not a finite unit quaternion.
    #[error("attitude is not a unit quaternion")]
    BadAttitude,
    /// Body rates are not finite.
    #[error("body rates are not finite")]
    BadRates,
    /// The fix is older than the last one taken (time_usec went back).
    #[error("time went backwards")]
    Stale,
}

/// Why a follower could not be built.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum FollowError {
    /// The start index names no start pose of the map.
    #[error("start pose {index} does not exist (the map has {count})")]
    NoSuchStart {
        /// Index asked for.
        index: usize,
        /// Number of start poses in the map.
        count: usize,
    },
}

/// How the autopilot's frame sits in the map: the first fix is the start pad.
#[derive(Debug, Clone, Copy)]
struct Origin {
    geo: Geodetic,
    /// Added to the autopilot's heading to get the map heading, radians.
    yaw_offset_rad: f64,
    /// Start pad in the map: north, east, height of the surface (up).
    pad: Vector3<f64>,
}

impl Origin {
    fn rotate(&self, v: &Vector3<f64>) -> Vector3<f64> {
        let (s, c) = self.yaw_offset_rad.sin_cos();
        Vector3::new(c * v.x - s * v.y, s * v.x + c * v.y, v.z)
    }
}

/// The last fix, in the map frame.
#[derive(Debug, Clone, Copy)]
struct Fix {
    /// Local time it was taken at, seconds (the follower's clock).
    at_s: f64,
    /// The autopilot's own stamp, seconds.
    stamp_s: f64,
    pos_ned_m: Vector3<f64>,
    vel_ned_m_s: Vector3<f64>,
    yaw_rad: f64,
    yaw_rate_rad_s: f64,
}

/// Vehicle state from an autopilot's ground truth, placed in a map.
#[derive(Debug, Clone)]
pub struct Follower {
    world: World,
    config: FollowConfig,
    start_yaw_rad: f64,
    origin: Option<Origin>,
    fix: Option<Fix>,
    accel_ned_m_s2: Vector3<f64>,
    state: VehicleState,
    armed: bool,
    crash: Option<CrashRecord>,
    fixes: u64,
    rejected: u64,
}

/// Roll, pitch and yaw (radians) of a unit quaternion `[w, x, y, z]`, NED from body.
fn euler(q: &[f64; 4]) -> (f64, f64, f64) {
    let [w, x, y, z] = *q;
    let roll = (2.0 * (w * x + y * z)).atan2(1.0 - 2.0 * (x * x + y * y));
    let pitch = (2.0 * (w * y - z * x)).clamp(-1.0, 1.0).asin();
    let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
    (roll, pitch, yaw)
}

impl Follower {
    /// A follower in `world`; the vehicle rests on the start pad until the first fix.
    ///
    /// # Errors
    /// [`FollowError::NoSuchStart`] when the map lacks the start pose.
    pub fn new(world: World, config: FollowConfig) -> Result<Self, FollowError> {
        let start = world
            .starts
            .get(config.start_index)
            .ok_or(FollowError::NoSuchStart {
                index: config.start_index,
                count: world.starts.len(),
            })?
            .clone();
        let ground = world.start_ground_m(&start);
        let state = VehicleState {
            pos_ned_m: Vector3::new(start.north_m, start.east_m, -ground),
            vel_ned_m_s: Vector3::zeros(),
            accel_ned_m_s2: Vector3::zeros(),
            yaw_rad: wrap_pi(start.yaw_rad),
            yaw_rate_rad_s: 0.0,
            on_ground: true,
        };
        Ok(Self {
            world,
            config,
            start_yaw_rad: start.yaw_rad,
            origin: None,
            fix: None,
            accel_ned_m_s2: Vector3::zeros(),
            state,
            armed: false,
            crash: None,
            fixes: 0,
            rejected: 0,
        })
    }

    /// The map.
    pub fn world(&self) -> &World {
        &self.world
    }

    /// The map, to place team-mates in ([`World::set_movers`]).
    pub fn world_mut(&mut self) -> &mut World {
        &mut self.world
    }

    /// The vehicle's state at the last [`Follower::advance`].
    pub fn state(&self) -> &VehicleState {
        &self.state
    }

    /// Fixes taken and refused so far.
    pub fn counts(&self) -> (u64, u64) {
        (self.fixes, self.rejected)
    }

    /// True once a fix has placed the autopilot in the map.
    pub fn placed(&self) -> bool {
        self.origin.is_some()
    }

    /// The first contact with the arena, if any.
    pub fn crash(&self) -> Option<&CrashRecord> {
        self.crash.as_ref()
    }

    /// Takes note of the autopilot's armed state (from its HEARTBEAT).
    pub fn set_armed(&mut self, armed: bool) {
        self.armed = armed;
    }

    /// Armed, as the autopilot last said.
    pub fn armed(&self) -> bool {
        self.armed
    }

    /// What the sensors see at `now_s`.
    pub fn scene(&self, now_s: f64) -> Scene<'_> {
        Scene {
            world: &self.world,
            vehicle: &self.state,
            now_s,
            armed: self.armed,
        }
    }

    /// Takes one ground-truth message received at `now_s` (the follower's clock).
    ///
    /// # Errors
    /// [`FixError`] for a message that cannot be a real state; the previous fix stays.
    pub fn on_fix(&mut self, now_s: f64, m: &HIL_STATE_QUATERNION_DATA) -> Result<(), FixError> {
        let r = self.take_fix(now_s, m);
        match r {
            Ok(()) => self.fixes += 1,
            Err(_) => self.rejected += 1,
        }
        r
    }

    fn take_fix(&mut self, now_s: f64, m: &HIL_STATE_QUATERNION_DATA) -> Result<(), FixError> {
        let geo = Geodetic::from_hil(m.lat, m.lon, m.alt);
        if !geo.is_valid() {
            return Err(FixError::BadPosition);
        }
        let q = m.attitude_quaternion.map(f64::from);
        let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        if !norm.is_finite() || (norm - 1.0).abs() > 0.05 {
            return Err(FixError::BadAttitude);
        }
        let q = q.map(|v| v / norm);
        let rates = [m.rollspeed, m.pitchspeed, m.yawspeed].map(f64::from);
        if rates.iter().any(|r| !r.is_finite()) {
            return Err(FixError::BadRates);
        }
        let stamp_s = m.time_usec as f64 * 1e-6;
        if self.fix.is_some_and(|f| stamp_s < f.stamp_s) {
            return Err(FixError::Stale);
        }
        let (roll, pitch, yaw) = euler(&q);
        let origin = *self.origin.get_or_insert_with(|| {
            let pad_ground = -self.state.pos_ned_m.z;
            Origin {
                geo,
                yaw_offset_rad: wrap_pi(self.start_yaw_rad - yaw),
                pad: Vector3::new(self.state.pos_ned_m.x, self.state.pos_ned_m.y, pad_ground),
            }
        });
        let rel = origin.rotate(&origin.geo.ned_to(&geo));
        let pos_ned_m = Vector3::new(
            origin.pad.x + rel.x,
            origin.pad.y + rel.y,
            -origin.pad.z + rel.z,
        );
        let vel = Vector3::new(f64::from(m.vx), f64::from(m.vy), f64::from(m.vz)) * 0.01;
        let vel_ned_m_s = origin.rotate(&vel);
        // Heading rate from body rates (the yaw-angle derivative of the Euler sequence).
        let (sr, cr) = roll.sin_cos();
        let cp = pitch.cos().max(0.05);
        let yaw_rate_rad_s = (sr * rates[1] + cr * rates[2]) / cp;
        if let Some(prev) = self.fix {
            // PX4 v1.16 leaves time_usec at 0 on this stream: fall back to the arrival time.
            let dt = if stamp_s > prev.stamp_s {
                stamp_s - prev.stamp_s
            } else {
                now_s - prev.at_s
            };
            if dt > 1e-4 {
                let raw = (vel_ned_m_s - prev.vel_ned_m_s) / dt;
                let a = dt / (ACCEL_TAU_S + dt);
                self.accel_ned_m_s2 += (raw - self.accel_ned_m_s2) * a;
            }
        }
        self.fix = Some(Fix {
            at_s: now_s,
            stamp_s,
            pos_ned_m,
            vel_ned_m_s,
            yaw_rad: wrap_pi(yaw + origin.yaw_offset_rad),
            yaw_rate_rad_s,
        });
        Ok(())
    }

    /// Moves the state to `now_s` (dead-reckoning from the last fix) and checks contact;
    /// returns the crash when this step made one.
    pub fn advance(&mut self, now_s: f64) -> Option<CrashRecord> {
        let fix = self.fix?;
        let dt = (now_s - fix.at_s).clamp(0.0, MAX_EXTRAPOLATION_S);
        let raw = fix.pos_ned_m + fix.vel_ned_m_s * dt;
        let ground_ned_z =
            -self
                .world
                .surface_below_m(raw.x, raw.y, -raw.z + crate::vehicle::STEP_UP_M);
        let s = &mut self.state;
        let impact_m_s = fix.vel_ned_m_s.z;
        // Render from on the surface, never inside it: PX4 SIH's ground contact lets the
        // vehicle sink a few centimetres at touch-down. Contact is checked at the unclamped
        // position, so flying down through a platform (PX4's ground is flat) is a crash.
        let mut pos = raw;
        if pos.z > ground_ned_z {
            pos.z = ground_ned_z;
        }
        s.on_ground = pos.z >= ground_ned_z - ON_GROUND_TOLERANCE_M
            && fix.vel_ned_m_s.z.abs() < ON_GROUND_MAX_VZ_M_S;
        s.pos_ned_m = pos;
        s.vel_ned_m_s = fix.vel_ned_m_s;
        s.accel_ned_m_s2 = if s.on_ground {
            Vector3::zeros()
        } else {
            self.accel_ned_m_s2
        };
        s.yaw_rad = wrap_pi(fix.yaw_rad + fix.yaw_rate_rad_s * dt);
        s.yaw_rate_rad_s = fix.yaw_rate_rad_s;
        if self.crash.is_some() {
            return None;
        }
        let centre = raw - Vector3::new(0.0, 0.0, self.config.radius_m);
        let cause = if let Some(Contact::Box(name)) =
            self.world.sphere_contact(&centre, self.config.radius_m)
        {
            Some(CrashCause::Box(name))
        } else if pos.z >= ground_ned_z - ON_GROUND_TOLERANCE_M
            && impact_m_s > self.config.crash_speed_m_s
        {
            Some(CrashCause::Ground {
                speed_m_s: impact_m_s,
            })
        } else {
            None
        };
        let record = cause.map(|cause| CrashRecord {
            time_s: now_s,
            cause,
        });
        self.crash.clone_from(&record);
        record
    }
}

/// How to run a follower.
#[derive(Debug, Clone)]
pub struct FollowOptions {
    /// Where the ground truth comes from: `udpin:127.0.0.1:19410` for PX4 SIH instance 0.
    pub url: String,
    /// The vehicle's MAVLink system id; it also names the sensor services (`sar/v{id}/...`).
    pub system_id: u8,
    /// Simulated sensors (`None`: follow and check contact only).
    pub sensors: Option<SensorConfig>,
    /// Sensor and truth step, seconds.
    pub dt_s: f64,
    /// Several autopilots in one world: the shared positions and this vehicle's slot; each
    /// follower then sees the others as boxes, as `sitl --vehicles N` does.
    pub team: Option<(std::sync::Arc<crate::runner::TeamPositions>, usize)>,
}

/// Why following stopped or could not start.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum FollowRunError {
    /// The link could not be opened.
    #[error(transparent)]
    Link(#[from] mavlink_bridge::link::LinkError),
    /// The sensor transport could not be set up.
    #[error(transparent)]
    Transport(#[from] perception::transport::TransportError),
    /// The step is not a positive number below 0.1 s.
    #[error("step {0} s must be in (0, 0.1]")]
    BadStep(f64),
}

/// A follower's own component id on the link (MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY would be
/// wrong: this is a simulator; 1..=255 free ids, PX4 ignores ours).
const FOLLOWER_COMPONENT: u8 = 200;

fn force_disarm(target_system: u8) -> MavMessage {
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: 0.0,
        param2: FORCE_DISARM_MAGIC,
        command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        target_system,
        target_component: 1,
        ..COMMAND_LONG_DATA::default()
    })
}

/// Ground truth for tools and the truth log, as the runner publishes it for its own model;
/// `mode` is the autopilot's HEARTBEAT custom mode.
pub fn truth_of(f: &Follower, now_s: f64, suite: Option<&SensorSuite>, mode: u32) -> Truth {
    let s = f.state();
    let mode = crate::commander::FlightMode::from_custom_mode(mode)
        .unwrap_or(crate::commander::FlightMode::Hold);
    Truth {
        time_s: now_s,
        pos_ned_m: s.pos_ned_m,
        vel_ned_m_s: s.vel_ned_m_s,
        yaw_rad: s.yaw_rad,
        armed: f.armed(),
        mode,
        landed: if s.on_ground {
            crate::commander::LandedState::OnGround
        } else {
            crate::commander::LandedState::InAir
        },
        crashes: f.crash().cloned().into_iter().collect(),
        onboard_link: Default::default(),
        gcs_link: Default::default(),
        ground_up_m: f.world().surface_below_m(
            s.pos_ned_m.x,
            s.pos_ned_m.y,
            -s.pos_ned_m.z + crate::vehicle::STEP_UP_M,
        ),
        sensor_stamp_ns: suite.map(|x| x.stamp_ns(now_s)),
        slam_z_error_m: suite.map(SensorSuite::slam_z_error_m),
        min_teammate_distance_m: None,
        vision_pos_m: None,
    }
}

/// Follows the autopilot at `options.url` until the link closes or the future is dropped;
/// publishes the sensors and the truth. Crashes are reported on stderr and answered with a
/// force-disarm, repeated until the autopilot's HEARTBEAT shows it disarmed.
///
/// Runs on the caller's thread (iceoryx2 ports stay where they were made).
///
/// # Errors
/// [`FollowRunError`] when the link or the sensor transport cannot be set up.
pub async fn run(
    mut follower: Follower,
    options: FollowOptions,
    truth_tx: watch::Sender<Truth>,
) -> Result<(), FollowRunError> {
    if !(options.dt_s > 0.0 && options.dt_s <= 0.1) {
        return Err(FollowRunError::BadStep(options.dt_s));
    }
    let link = mavlink_bridge::link::Link::open(&options.url, 255, FOLLOWER_COMPONENT).await?;
    let mut frames = link.subscribe();
    let sink = match options.sensors {
        Some(_) => Some(IceoryxSink::new(options.system_id)?),
        None => None,
    };
    // The samples' clock and the scene's time start together, so a sample is stamped when it
    // is rendered.
    let started = Instant::now();
    let epoch_ns = perception::time::monotonic_now_ns();
    let mut sensors = options
        .sensors
        .zip(sink)
        .map(|(cfg, sink)| (SensorSuite::new(cfg, epoch_ns), sink));
    let mut ticker = tokio::time::interval(Duration::from_secs_f64(options.dt_s));
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut autopilot: Option<u8> = None;
    let mut mates: Vec<Vector3<f64>> = Vec::new();
    let mut closest_mate_m: Option<f64> = None;
    let mut mode = 0u32;
    let mut last_truth_s = f64::NEG_INFINITY;
    let mut last_disarm_s = f64::NEG_INFINITY;
    let mut warned_rejects = 0u64;
    loop {
        tokio::select! {
            r = frames.recv() => {
                let frame = match r {
                    Ok(f) => f,
                    // Lagging behind is not fatal: the next fix is as good as a missed one.
                    Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => continue,
                    Err(tokio::sync::broadcast::error::RecvError::Closed) => return Ok(()),
                };
                let now_s = started.elapsed().as_secs_f64();
                match &frame.msg {
                    MavMessage::HIL_STATE_QUATERNION(m) => {
                        if let Err(e) = follower.on_fix(now_s, m) {
                            let (_, rejected) = follower.counts();
                            // One line per 100 refusals keeps a bad stream from flooding stderr.
                            if rejected > warned_rejects + 99 || warned_rejects == 0 {
                                warned_rejects = rejected;
                                eprintln!("sitl follow: ground truth refused ({e}), {rejected} so far");
                            }
                        }
                        autopilot.get_or_insert(frame.header.system_id as u8);
                    }
                    MavMessage::HEARTBEAT(h) if frame.header.component_id == 1 => {
                        follower.set_armed(h.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED));
                        mode = h.custom_mode;
                        autopilot = Some(frame.header.system_id as u8);
                    }
                    _ => {}
                }
            }
            _ = ticker.tick() => {
                let now_s = started.elapsed().as_secs_f64();
                if let Some(c) = follower.advance(now_s) {
                    eprintln!("sitl follow: Crash detected: {} at t = {:.2} s; force-disarming the autopilot", c.cause, c.time_s);
                }
                if follower.crash().is_some() && follower.armed() && now_s - last_disarm_s >= 0.5 {
                    last_disarm_s = now_s;
                    if let Some(id) = autopilot {
                        // Best effort: the next HEARTBEAT says whether it took.
                        let _ = link.send(force_disarm(id)).await;
                    }
                }
                if follower.placed() {
                    if let Some((suite, sink)) = &mut sensors {
                        suite.poll(&follower.scene(now_s), sink);
                    }
                }
                if now_s - last_truth_s >= 0.02 {
                    last_truth_s = now_s;
                    if let Some((positions, me)) = &options.team {
                        // As the runner does for its own team: 50 Hz is enough for contact
                        // and sensors at these speeds.
                        let own = follower.state().pos_ned_m;
                        if follower.placed() {
                            positions.store(*me, &own);
                        }
                        positions.others(*me, &mut mates);
                        follower.world_mut().set_movers(&mates);
                        for m in &mates {
                            let d = (m - own).norm();
                            closest_mate_m = Some(closest_mate_m.map_or(d, |c: f64| c.min(d)));
                        }
                    }
                    let suite = sensors.as_ref().map(|(s, _)| s);
                    let mut truth = truth_of(&follower, now_s, suite, mode);
                    truth.min_teammate_distance_m = closest_mate_m;
                    let _ = truth_tx.send(truth);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fix_at(
        t_s: f64,
        ned: Vector3<f64>,
        vel: Vector3<f64>,
        yaw: f64,
    ) -> HIL_STATE_QUATERNION_DATA {
        let (lat, lon, alt) = Geodetic::PX4_SIH_HOME.offset(&ned).to_hil();
        let (s, c) = (yaw / 2.0).sin_cos();
        HIL_STATE_QUATERNION_DATA {
            time_usec: (t_s * 1e6) as u64,
            attitude_quaternion: [c as f32, 0.0, 0.0, s as f32],
            lat,
            lon,
            alt,
            vx: (vel.x * 100.0) as i16,
            vy: (vel.y * 100.0) as i16,
            vz: (vel.z * 100.0) as i16,
            ..Default::default()
        }
    }

    #[test]
    fn first_fix_is_the_pad_and_motion_is_rotated_into_the_map() {
        let world = World::default_arena();
        let start = world.starts[0].clone();
        let mut f = Follower::new(world, FollowConfig::default()).expect("follower");
        // The autopilot starts facing east (90 deg) somewhere else on Earth.
        let psi = std::f64::consts::FRAC_PI_2;
        f.on_fix(
            0.0,
            &fix_at(0.0, Vector3::new(3.0, 4.0, 0.0), Vector3::zeros(), psi),
        )
        .expect("fix");
        assert!(f.advance(0.0).is_none());
        assert!((f.state().pos_ned_m.x - start.north_m).abs() < 0.02);
        assert!((f.state().yaw_rad - start.yaw_rad).abs() < 1e-3);
        assert!(f.state().on_ground);
        // One metre up and one metre along its own heading (east for it): forward in the map.
        let fwd_map = Vector3::new(start.yaw_rad.cos(), start.yaw_rad.sin(), 0.0);
        f.on_fix(
            1.0,
            &fix_at(
                1.0,
                Vector3::new(3.0, 5.0, -1.0),
                Vector3::new(0.0, 0.5, 0.0),
                psi,
            ),
        )
        .expect("fix");
        f.advance(1.1);
        let moved = f.state().pos_ned_m - Vector3::new(start.north_m, start.east_m, 0.0);
        assert!((moved.dot(&fwd_map) - 1.05).abs() < 0.03, "{moved}");
        assert!(!f.state().on_ground);
        assert!((f.state().vel_ned_m_s - fwd_map * 0.5).norm() < 0.02);
    }

    #[test]
    fn bad_fixes_are_refused_and_the_last_good_one_stays() {
        let mut f = Follower::new(World::default_arena(), FollowConfig::default()).expect("f");
        f.on_fix(0.0, &fix_at(0.0, Vector3::zeros(), Vector3::zeros(), 0.0))
            .expect("fix");
        let mut bad = fix_at(0.1, Vector3::zeros(), Vector3::zeros(), 0.0);
        bad.attitude_quaternion = [f32::NAN, 0.0, 0.0, 0.0];
        assert_eq!(f.on_fix(0.1, &bad), Err(FixError::BadAttitude));
        let mut bad = fix_at(0.1, Vector3::zeros(), Vector3::zeros(), 0.0);
        bad.lat = i32::MAX;
        assert_eq!(f.on_fix(0.1, &bad), Err(FixError::BadPosition));
        let mut bad = fix_at(0.1, Vector3::zeros(), Vector3::zeros(), 0.0);
        bad.yawspeed = f32::INFINITY;
        assert_eq!(f.on_fix(0.1, &bad), Err(FixError::BadRates));
        f.on_fix(0.5, &fix_at(0.5, Vector3::zeros(), Vector3::zeros(), 0.0))
            .expect("fix");
        assert_eq!(
            f.on_fix(0.6, &fix_at(0.2, Vector3::zeros(), Vector3::zeros(), 0.0)),
            Err(FixError::Stale)
        );
        assert_eq!(f.counts(), (2, 4));
    }

    #[test]
    fn sinking_a_little_at_touch_down_is_not_a_crash() {
        let mut f = Follower::new(World::default_arena(), FollowConfig::default()).expect("f");
        f.on_fix(0.0, &fix_at(0.0, Vector3::zeros(), Vector3::zeros(), 0.0))
            .expect("fix");
        f.on_fix(
            1.0,
            &fix_at(
                1.0,
                Vector3::new(0.0, 0.0, 0.06),
                Vector3::new(0.0, 0.0, 0.2),
                0.0,
            ),
        )
        .expect("fix");
        assert!(f.advance(1.0).is_none(), "{:?}", f.crash());
        assert!(f.state().on_ground && f.state().pos_ned_m.z.abs() < 1e-9);
    }

    #[test]
    fn flying_into_a_wall_is_a_crash_once() {
        let world = World::default_arena();
        let start = world.starts[0].clone();
        let mut f = Follower::new(world, FollowConfig::default()).expect("f");
        f.on_fix(
            0.0,
            &fix_at(0.0, Vector3::zeros(), Vector3::zeros(), start.yaw_rad),
        )
        .expect("fix");
        f.advance(0.0);
        // The pad (1.1, 1.1) is 1 m from the west wall's face: 1 m west and 1 m up is in it.
        assert!(
            start.yaw_rad.abs() < 1e-9,
            "the test assumes the pad faces north"
        );
        let west = Vector3::new(0.0, -1.0, -1.0);
        f.on_fix(1.0, &fix_at(1.0, west, Vector3::zeros(), start.yaw_rad))
            .expect("fix");
        let c = f.advance(1.0).expect("crash");
        assert!(matches!(c.cause, CrashCause::Box(_)), "{:?}", c.cause);
        assert!(f.advance(1.1).is_none(), "reported once");
        assert!(f.crash().is_some());
    }
}
