//! The training environment: the `sitl` simulation in lockstep, reached the way the flight
//! process reaches PX4 (MAVLink frames through the SITL's endpoint, without sockets), with
//! the flight process's own estimator, observation builder and safety layer in between.
//!
//! It lives in `flight` rather than `policy` because the estimator and the safety layer it
//! must share with the flight binary live here.
//!
//! One [`TrainEnv`] is one vehicle in one world; step several in parallel threads for more
//! experience (nothing is shared between them).

use crate::movers::MovingObstacles;
use crate::reward::{reward, Outcome, RewardKind, Shaping};
use flight::config::{AltitudeConfig, Limits, SafetyConfig};
use flight::decision::IMU_PER_DECISION;
use flight::estimator::Estimator;
use flight::safety::{floor_spread_m, Interventions, SafetyLayer};
use mavlink::dialects::common::{MavCmd, MavMessage, MavResult, COMMAND_LONG_DATA};
use mavlink_bridge::codec::{decode_datagram, DecodeStats, Encoder};
use mavlink_bridge::streamer::setpoint_message;
use mavlink_bridge::{SetpointFrame, VelocitySetpoint};
use perception::samples::{DepthImage, ImuSample, LidarScan, SlamPose};
use policy::obs::{build, GuidanceRef, Observation};
use policy::Action;
use sitl::commander::FlightMode;
use sitl::endpoint::{Endpoint, LinkKind};
use sitl::sensors::{Camera, LatestSamples, SensorConfig, SensorSink, SensorSuite};
use sitl::sim::{Sim, SimConfig, SimError};
use sitl::vehicle::VehicleParams;
use world::rng::Rng;
use world::World;

/// The vehicle an environment simulates: the stand-in's nominal model, or a draw from ranges
/// that cover PX4's measured response (docs/px4.md), for training.
#[derive(Debug, Clone)]
pub struct Variation {
    /// Dynamics.
    pub vehicle: VehicleParams,
    /// Sensors (and their seed).
    pub sensors: SensorConfig,
}

impl Variation {
    /// The stand-in as it flies the default mission, sensors seeded by `seed`.
    pub fn nominal(seed: u64) -> Self {
        Self {
            vehicle: VehicleParams::default(),
            sensors: SensorConfig {
                seed,
                ..SensorConfig::default()
            },
        }
    }

    /// A draw from `rng`: velocity lag 0.3-1.0 s (PX4 SIH: about 1 s to the same half-rise
    /// time), yaw-rate lag 0.15-0.5 s (PX4: about 0.5 s), acceleration limits 1.5-3.5 m/s^2
    /// horizontal and 1.5-3 m/s^2 vertical, a velocity-tracking error of 0-0.35 m/s (PX4:
    /// 0.2-0.4 m/s), and sensor noise from half to twice nominal.
    pub fn draw(rng: &mut Rng, seed: u64) -> Self {
        let mut v = Self::nominal(seed);
        let p = &mut v.vehicle;
        p.velocity_tau_s = rng.uniform(0.3, 1.0);
        p.yaw_rate_tau_s = rng.uniform(0.15, 0.5);
        p.max_accel_xy_m_s2 = rng.uniform(1.5, 3.5);
        p.max_accel_z_m_s2 = rng.uniform(1.5, 3.0);
        p.hold_noise_m_s = rng.uniform(0.0, 0.35);
        p.hold_noise_seed = seed ^ 0x5EED;
        let k = rng.uniform(0.5, 2.0);
        let s = &mut v.sensors;
        s.scan_noise_m *= k;
        s.slam_pos_noise_m *= k;
        s.slam_yaw_noise_rad *= k;
        s.depth_noise_per_m2 *= k;
        s.accel_noise_m_s2 *= k;
        s.gyro_noise_rad_s *= k;
        v
    }

    /// This vehicle with a horizontal speed limit of 0.6-1.5 m/s (below the 0.8 m/s the
    /// flight limits command, for some vehicles) and a loop latency of 0-250 ms (PX4 SIH's
    /// 0.2 s inside, docs/px4.md), drawn from `rng` (`[run] randomise_latency`).
    pub fn with_latency(mut self, rng: &mut Rng) -> Self {
        self.vehicle.max_speed_xy_m_s = rng.uniform(0.6, 1.5);
        self.vehicle.command_delay_s = rng.uniform(0.0, 0.25);
        self
    }
}

/// How an episode runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnvConfig {
    /// Decisions per simulated second.
    pub decision_hz: f64,
    /// Decisions before the episode times out.
    pub max_steps: u32,
    /// Horizontal goal tolerance, metres.
    pub goal_tolerance_m: f32,
    /// Vertical goal tolerance, metres.
    pub goal_height_tolerance_m: f32,
    /// Take-off height, metres.
    pub takeoff_height_m: f32,
    /// Which reward.
    pub reward: RewardKind,
    /// Speed limits (action 1.0 means these).
    pub limits: Limits,
    /// Safety layer settings.
    pub safety: SafetyConfig,
    /// Altitude filter settings of the estimator.
    pub altitude: AltitudeConfig,
    /// Clearance shaping added to the reward (zero weights: none).
    pub shaping: Shaping,
    /// Moving obstacles flying about the arena once the vehicle is up (`crate::movers`,
    /// drawn from the sensors' seed; `[run] moving_obstacles`, `sar validate
    /// --moving-obstacles`); 0 for none.
    pub moving_obstacles: usize,
    /// Longest hover of a moving obstacle at each point it reaches, seconds (each draws
    /// 0..this; `[run] mover_pause_s`); 0: they never stop.
    pub mover_pause_s: f64,
}

/// Why an environment could not be made or reset.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum EnvError {
    /// The simulation refused the world or the start.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// The stand-in vehicle refused to arm, take off or enter offboard.
    #[error("the SITL refused {what}: {result:?}")]
    Refused {
        /// Which command.
        what: &'static str,
        /// PX4's answer (None: no answer).
        result: Option<MavResult>,
    },
}

/// What a step returns.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    /// The reward of the action taken.
    pub reward: f32,
    /// How the episode ended, if it did.
    pub outcome: Option<Outcome>,
}

/// Sensor samples straight into the estimator, as the control loop does with its
/// subscriptions; the latest of each kept for the observation.
struct Feed {
    est: Estimator,
    latest: LatestSamples,
}

impl SensorSink for Feed {
    fn imu(&mut self, s: &ImuSample) {
        self.est.on_imu(s);
        self.latest.imu(s);
    }
    fn scan(&mut self, s: &LidarScan) {
        self.latest.scan(s);
    }
    fn depth(&mut self, camera: Camera, s: &DepthImage) {
        if camera == Camera::Down {
            self.est.on_down_depth(s);
        }
        self.latest.depth(camera, s);
    }
    fn pose(&mut self, s: &SlamPose) {
        self.est.on_pose(s);
        self.latest.pose(s);
    }
}

/// One vehicle, one world, one goal at a time.
pub struct TrainEnv {
    config: EnvConfig,
    sim: Sim,
    endpoint: Endpoint,
    encoder: Encoder,
    sensors: SensorSuite,
    feed: Feed,
    safety: SafetyLayer,
    obs: Observation,
    prev: Action,
    goal_ned_m: [f32; 3],
    steps: u32,
    out: Vec<u8>,
    stats: DecodeStats,
    movers: Option<MovingObstacles>,
    /// The movers' states as the observation takes them (team-mates' broadcasts, in flight).
    mover_states: Vec<policy::obs::MoverNed>,
    /// Team-mates' box feet ([`TrainEnv::set_team_mates`]), kept for its capacity.
    mate_feet: Vec<nalgebra::Vector3<f64>>,
    /// The sensor feed's sample counts when the safety layer last took samples in.
    fed_counts: [u64; 6],
    /// Safety layer runs per decision ([`safety_runs_per_decision`]).
    safety_runs: u32,
}

impl std::fmt::Debug for TrainEnv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TrainEnv")
            .field("goal_ned_m", &self.goal_ned_m)
            .field("steps", &self.steps)
            .finish_non_exhaustive()
    }
}

const SYSTEM_ID: u8 = 1;
/// How many times the safety layer runs in one decision of a guidance deciding at
/// `decision_hz`, on a vehicle whose IMU samples at `imu_rate_hz`: the flight loop decides on
/// every [`IMU_PER_DECISION`]-th sample (50 Hz at 200 Hz), and runs the safety layer at each
/// whatever the guidance's own rate. At least once.
fn safety_runs_per_decision(imu_rate_hz: f64, decision_hz: f64) -> u32 {
    let n = (imu_rate_hz / IMU_PER_DECISION as f64 / decision_hz).round();
    if n.is_finite() && n >= 1.0 {
        n.min(1000.0) as u32
    } else {
        1
    }
}

/// Moving obstacles start at least this far from the vehicle, metres.
const MOVER_START_CLEARANCE_M: f64 = 2.5;

impl TrainEnv {
    /// A vehicle on start pose `start` of `world`, armed, in the air at the take-off height
    /// and in OFFBOARD (through the same commands the flight process sends), with sensors
    /// seeded by `seed`.
    ///
    /// # Errors
    /// [`EnvError`] when the simulation or the vehicle refuses.
    pub fn new(world: World, start: usize, config: EnvConfig, seed: u64) -> Result<Self, EnvError> {
        Self::with_vehicle(world, start, config, &Variation::nominal(seed))
    }

    /// As [`TrainEnv::new`], with the vehicle's dynamics and sensor noise as `v` says.
    ///
    /// # Errors
    /// [`EnvError`] when the simulation or the vehicle refuses.
    pub fn with_vehicle(
        world: World,
        start: usize,
        config: EnvConfig,
        v: &Variation,
    ) -> Result<Self, EnvError> {
        let sim = Sim::new(
            world,
            SimConfig {
                start_index: start,
                // A booted vehicle: the boot-time health wait (PX4 SIH's 4 s) teaches nothing
                // and would cost every restart 200 decisions of waiting.
                health_after_s: 0.0,
                vehicle: v.vehicle.clone(),
                ..SimConfig::default()
            },
        )?;
        let mut env = Self {
            safety: SafetyLayer::new(config.limits, config.safety),
            config,
            sim,
            endpoint: Endpoint::new(SYSTEM_ID, &[LinkKind::Onboard], FlightMode::Hold),
            encoder: Encoder::new(255, 190),
            sensors: SensorSuite::new(v.sensors.clone(), 0),
            feed: Feed {
                est: Estimator::new(config.altitude),
                latest: LatestSamples::default(),
            },
            obs: Observation::default(),
            prev: Action::default(),
            goal_ned_m: [0.0; 3],
            steps: 0,
            out: Vec::with_capacity(512),
            stats: DecodeStats::default(),
            movers: None,
            mover_states: Vec::new(),
            mate_feet: Vec::new(),
            fed_counts: [0; 6],
            safety_runs: safety_runs_per_decision(v.sensors.imu_rate_hz, config.decision_hz),
        };
        env.run_s(1.0, None);
        let nan = f32::NAN;
        env.command(
            "arm",
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        )?;
        let h = env.config.takeoff_height_m;
        env.command(
            "take-off",
            MavCmd::MAV_CMD_NAV_TAKEOFF,
            [nan, 0.0, 0.0, nan, nan, nan, h],
        )?;
        env.run_s(f64::from(h) / 0.5 + 3.0, None);
        // The stream runs before the switch, as the flight process does it.
        env.run_s(1.2, Some(VelocitySetpoint::HOVER));
        // A slow vehicle (a drawn Variation) may still be climbing: OFFBOARD is refused
        // until the take-off is done. Ask again each second, five times, as the flight
        // process does with PX4.
        let mut tries = 0;
        loop {
            match env.command(
                "offboard",
                MavCmd::MAV_CMD_DO_SET_MODE,
                [129.0, 6.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            ) {
                Ok(()) => break,
                Err(e) if tries >= 5 => return Err(e),
                Err(_) => {
                    tries += 1;
                    env.run_s(1.0, Some(VelocitySetpoint::HOVER));
                }
            }
        }
        if env.config.moving_obstacles > 0 {
            // Placed once the vehicle is up, clear of it, so that take-off stays as it was.
            let at = env.sim.vehicle.state.pos_ned_m;
            let movers = MovingObstacles::new(
                &env.sim.world,
                env.config.moving_obstacles,
                env.config.mover_pause_s,
                f64::from(env.config.takeoff_height_m),
                at,
                MOVER_START_CLEARANCE_M,
                v.sensors.seed,
            );
            env.movers = Some(movers);
        }
        Ok(env)
    }

    /// Starts an episode towards `goal_ned_m` from wherever the vehicle is.
    pub fn set_goal(&mut self, goal_ned_m: [f32; 3]) -> &Observation {
        self.goal_ned_m = goal_ned_m;
        self.steps = 0;
        self.prev = Action::default();
        self.observe();
        &self.obs
    }

    /// The current observation.
    pub fn observation(&self) -> &Observation {
        &self.obs
    }

    /// True position, local NED, metres (for evaluation only; the policy never sees it).
    pub fn true_position_ned_m(&self) -> [f64; 3] {
        let p = self.sim.vehicle.state.pos_ned_m;
        [p.x, p.y, p.z]
    }

    /// Where the moving obstacles are (box feet, local NED; empty without them).
    pub fn moving_obstacles_ned_m(&self) -> &[nalgebra::Vector3<f64>] {
        self.movers.as_ref().map_or(&[], |m| m.positions_ned_m())
    }

    /// True state as a team-mate's broadcast would give it: position (the body origin, at the
    /// feet) and velocity, local NED.
    pub fn true_state(&self) -> policy::obs::MoverNed {
        let st = &self.sim.vehicle.state;
        let (p, v) = (st.pos_ned_m, st.vel_ned_m_s);
        policy::obs::MoverNed {
            pos_ned_m: [p.x as f32, p.y as f32, p.z as f32],
            vel_ned_m_s: [v.x as f32, v.y as f32, v.z as f32],
        }
    }

    /// Places team-mates (positions and velocities, local NED): the sensors see their boxes
    /// ([`World::set_movers`], feet at the position, as the SITL places a team's vehicles),
    /// touching one is a crash, and the observation knows their states (from the next
    /// observation on). For an environment without its own moving obstacles; they stay where
    /// they are put until the next call.
    pub fn set_team_mates(&mut self, mates: &[policy::obs::MoverNed]) {
        self.mate_feet.clear();
        self.mate_feet.extend(
            mates
                .iter()
                .map(|m| nalgebra::Vector3::from(m.pos_ned_m.map(f64::from))),
        );
        self.sim.world.set_movers(&self.mate_feet);
        self.mover_states.clear();
        self.mover_states.extend_from_slice(mates);
    }

    /// The vehicle crashed (it stays crashed: make a new environment).
    pub fn crashed(&self) -> bool {
        !self.sim.crashes().is_empty()
    }

    /// The safety layer (its filter's state, for reports).
    pub fn safety(&self) -> &SafetyLayer {
        &self.safety
    }

    /// Sets the vehicle's velocity-tracking error from now on, m/s (1 sigma): a search may
    /// take off without it (the take-off is the autopilot's, not the safety layer's).
    pub fn set_tracking_error_m_s(&mut self, sigma_m_s: f64) {
        self.sim.vehicle.params.hold_noise_m_s = sigma_m_s.max(0.0);
    }

    /// True clearance of the collision sphere from every box and the ceiling, metres (the
    /// floor is contact, not clearance); negative inside something.
    pub fn true_clearance_m(&self) -> f64 {
        let v = &self.sim.vehicle;
        self.sim.world.clearance_m(&v.sphere_centre_ned_m()) - v.params.radius_m
    }

    /// What the vehicle crashed into, and where it was (true position, local NED), if it did.
    pub fn crash(&self) -> Option<(String, [f64; 3])> {
        self.sim
            .crashes()
            .first()
            .map(|c| (format!("{:?}", c.cause), self.true_position_ned_m()))
    }

    /// Applies `action` through the safety layer for one decision period.
    pub fn step(&mut self, action: Action) -> Step {
        let before = self.obs.clone();
        // The guidance's command is held for its decision period, and the safety layer runs
        // at the flight loop's rate under it, each time on the estimate and the samples of
        // that moment, as on the vehicle (flight::decision holds a 10 Hz policy between its
        // 50 Hz decisions). Run once per decision instead, the filter answered 0.1 s late, and
        // the falsifier searched a vehicle slower than the one that flies.
        let n = self.safety_runs;
        let period_s = 1.0 / (self.config.decision_hz * f64::from(n));
        let mut emergency = false;
        for k in 0..n {
            if k > 0 {
                // The observation of this moment, as the flight loop builds it every decision
                // (the command held is now the previous one).
                self.prev = action.clamped();
                self.observe();
            }
            let (sp, iv) = self.safe_setpoint(action);
            emergency |= iv.emergency;
            self.run_s(period_s, Some(sp));
        }
        self.prev = action.clamped();
        self.steps += 1;
        self.observe();
        let est = self.feed.est.state();
        let dn = self.goal_ned_m[0] - est.pos_ned_m[0];
        let de = self.goal_ned_m[1] - est.pos_ned_m[1];
        let dz = (self.goal_ned_m[2] - est.pos_ned_m[2]).abs();
        let outcome = if self.crashed() {
            Some(Outcome::Collision)
        } else if dn.hypot(de) < self.config.goal_tolerance_m
            && dz < self.config.goal_height_tolerance_m
        {
            Some(Outcome::GoalReached)
        } else if self.steps >= self.config.max_steps {
            Some(Outcome::Timeout)
        } else {
            None
        };
        let base = reward(
            &self.config.reward,
            &before,
            action,
            self.obs.goal_range_m(),
            outcome,
        );
        let shaped = if matches!(outcome, Some(Outcome::GoalReached | Outcome::Collision)) {
            0.0
        } else {
            self.config.shaping.penalty(
                self.obs.nearest().1,
                emergency,
                before.goal_range_m() - self.obs.goal_range_m(),
            )
        };
        Step {
            reward: base - shaped,
            outcome,
        }
    }

    /// Takes the samples that arrived since the last call into the safety layer's map (as
    /// the flight loop takes each decision's new samples) and passes `action` through it.
    fn safe_setpoint(&mut self, action: Action) -> (VelocitySetpoint, Interventions) {
        let est = self.feed.est.state();
        let l = &self.feed.latest;
        // Samples received per stream: imu, scan, forward, down, pose, up.
        let new = l.counts;
        let fresh = |i: usize| new[i] != self.fed_counts[i];
        let (scan, fwd, down, up) = (fresh(1), fresh(2), fresh(3), fresh(5));
        self.safety.set_movers(&self.mover_states);
        self.safety.observe(
            &est,
            l.scan.as_deref().filter(|_| scan),
            l.depth_forward.as_deref().filter(|_| fwd),
            l.depth_down.as_deref().filter(|_| down),
            l.depth_up.as_deref().filter(|_| up),
        );
        self.fed_counts = new;
        let spread = l.depth_down.as_deref().and_then(floor_spread_m);
        let (sp, iv) = self.safety.apply(action, &self.obs, spread, &est);
        let sp = VelocitySetpoint {
            frame: SetpointFrame::BodyNed,
            vel_m_s: sp.vel_body_frd_m_s(),
            yaw_rate_rad_s: sp.yaw_rate_rad_s(),
        };
        (sp, iv)
    }

    fn observe(&mut self) {
        let est = self.feed.est.state();
        let reference = GuidanceRef {
            goal_ned_m: self.goal_ned_m,
        };
        if let Some(m) = &self.movers {
            m.states(&mut self.mover_states);
        }
        build(
            &est,
            &reference,
            self.feed.latest.scan.as_deref(),
            self.feed.latest.depth_forward.as_deref(),
            self.prev,
            &self.mover_states,
            &mut self.obs,
        );
    }

    /// Steps `seconds` of simulated time, streaming `sp` at 50 Hz if given.
    fn run_s(&mut self, seconds: f64, sp: Option<VelocitySetpoint>) {
        let dt = self.sim.dt_s();
        let steps = (seconds / dt).round().max(1.0) as u64;
        // 50 Hz, as the flight process's streamer.
        let every = ((0.02 / dt).round() as u64).max(1);
        for i in 0..steps {
            if let Some(sp) = sp.filter(|_| i % every == 0) {
                let msg = setpoint_message(&sp, SYSTEM_ID, (self.sim.now_s() * 1e3) as u32);
                self.send(&msg);
            }
            self.sim.step();
            if let Some(m) = &mut self.movers {
                m.step(&mut self.sim.world, dt);
            }
            self.sensors.poll(&self.sim.scene(), &mut self.feed);
            self.endpoint.tick(&mut self.sim);
            self.drain();
        }
    }

    fn send(&mut self, msg: &MavMessage) {
        self.out.clear();
        self.encoder.encode(msg, &mut self.out);
        self.endpoint.receive(0, &self.out, &mut self.sim);
    }

    /// Drops telemetry; returns the result of the last COMMAND_ACK, if any.
    fn drain(&mut self) -> Option<MavResult> {
        let mut ack = None;
        let stats = &mut self.stats;
        self.endpoint.take_outgoing(0, &mut self.out, |frame| {
            decode_datagram(frame, stats, |f| {
                if let MavMessage::COMMAND_ACK(a) = f.msg {
                    ack = Some(a.result);
                }
            });
        });
        ack
    }

    fn command(
        &mut self,
        what: &'static str,
        command: MavCmd,
        p: [f32; 7],
    ) -> Result<(), EnvError> {
        self.drain();
        self.send(&MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            command,
            param1: p[0],
            param2: p[1],
            param3: p[2],
            param4: p[3],
            param5: p[4],
            param6: p[5],
            param7: p[6],
            target_system: SYSTEM_ID,
            target_component: 1,
            ..COMMAND_LONG_DATA::default()
        }));
        match self.drain() {
            Some(MavResult::MAV_RESULT_ACCEPTED) => Ok(()),
            result => Err(EnvError::Refused { what, result }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use policy::apf::{ApfGuidance, ApfParams};
    use policy::Guidance;

    fn config(reward: RewardKind) -> EnvConfig {
        let c = flight::config::Config::bundled().expect("config");
        EnvConfig {
            decision_hz: 10.0,
            max_steps: 300,
            goal_tolerance_m: 0.3,
            goal_height_tolerance_m: 0.25,
            takeoff_height_m: 1.5,
            reward,
            limits: c.limits,
            safety: c.safety,
            altitude: c.altitude,
            shaping: crate::reward::Shaping::default(),
            moving_obstacles: 0,
            mover_pause_s: 0.0,
        }
    }

    #[test]
    fn the_safety_layer_runs_at_the_flight_loops_rate_under_a_held_guidance() {
        // 200 Hz IMU, a decision every 4th sample: 50 Hz, five runs under a 10 Hz policy.
        assert_eq!(safety_runs_per_decision(200.0, 10.0), 5);
        assert_eq!(safety_runs_per_decision(200.0, 50.0), 1);
        assert_eq!(safety_runs_per_decision(400.0, 10.0), 10);
        // A guidance faster than the loop, or a bad rate: once per decision.
        assert_eq!(safety_runs_per_decision(200.0, 100.0), 1);
        assert_eq!(safety_runs_per_decision(200.0, 0.0), 1);
        assert_eq!(safety_runs_per_decision(f64::NAN, 10.0), 1);
    }

    #[test]
    fn drawn_vehicles_stay_in_their_ranges_and_repeat_per_seed() {
        let mut rng = Rng::new(4);
        let mut slow = 0;
        for k in 0..200 {
            let v = Variation::draw(&mut rng, k);
            let p = &v.vehicle;
            assert!((0.3..=1.0).contains(&p.velocity_tau_s));
            assert!((0.15..=0.5).contains(&p.yaw_rate_tau_s));
            assert!((1.5..=3.5).contains(&p.max_accel_xy_m_s2));
            assert!((1.5..=3.0).contains(&p.max_accel_z_m_s2));
            assert!((0.0..=0.35).contains(&p.hold_noise_m_s));
            assert_eq!(p.command_delay_s, 0.0, "latency only when asked");
            let l = v.clone().with_latency(&mut rng).vehicle;
            assert!((0.6..=1.5).contains(&l.max_speed_xy_m_s));
            assert!((0.0..=0.25).contains(&l.command_delay_s));
            let k_noise = v.sensors.scan_noise_m / SensorConfig::default().scan_noise_m;
            assert!((0.5..=2.0).contains(&k_noise));
            assert_eq!(v.sensors.seed, k);
            slow += usize::from(p.velocity_tau_s > 0.8);
        }
        // PX4 SIH's response (about 1 s) is inside the range and drawn.
        assert!(slow > 10, "{slow} slow vehicles in 200");
        let a = Variation::draw(&mut Rng::new(9), 1);
        let b = Variation::draw(&mut Rng::new(9), 1);
        assert_eq!(a.vehicle.velocity_tau_s, b.vehicle.velocity_tau_s);
    }

    #[test]
    fn the_apf_controller_flies_an_episode_and_earns_the_apf_reward() {
        let kind = RewardKind::ApfReference(ApfParams::default());
        let mut env = TrainEnv::new(World::default_arena(), 0, config(kind), 3).expect("env");
        let p = env.true_position_ned_m();
        assert!(
            (p[2] + 1.5).abs() < 0.2,
            "in the air at take-off height: {p:?}"
        );
        // 3 m up the west corridor.
        env.set_goal([4.1, 1.1, -1.5]);
        let mut apf = ApfGuidance {
            params: ApfParams::default(),
        };
        let (mut total, mut steps) = (0.0, 0);
        let outcome = loop {
            let a = apf.decide(env.observation());
            let s = env.step(a);
            total += s.reward;
            steps += 1;
            if let Some(o) = s.outcome {
                break o;
            }
        };
        assert_eq!(outcome, Outcome::GoalReached, "after {steps} steps");
        // The reference action earns about 1 a step (less only where the safety layer
        // reshapes it), then the goal's +2.
        assert!(
            total / steps as f32 > 0.8,
            "mean reward {}",
            total / steps as f32
        );
        let p = env.true_position_ned_m();
        assert!(
            (p[0] - 4.1).abs() < 0.5 && (p[1] - 1.1).abs() < 0.5,
            "{p:?}"
        );
    }

    #[test]
    fn the_safety_layer_keeps_a_wall_seeking_policy_off_the_wall() {
        let mut env = TrainEnv::new(
            World::default_arena(),
            0,
            config(RewardKind::Distance { per_metre: 1.0 }),
            4,
        )
        .expect("env");
        // Face west (the wall is 1 m away): turn for a while, then full speed ahead. The
        // safety layer's emergency override stops it short of the wall.
        env.set_goal([1.1, -3.0, -1.5]);
        let mut last = None;
        for i in 0..120 {
            let a = if i < 20 {
                Action {
                    vx: 0.0,
                    yaw_rate: -1.0,
                    vz_up: 0.0,
                }
            } else {
                Action {
                    vx: 1.0,
                    yaw_rate: 0.0,
                    vz_up: 0.0,
                }
            };
            let s = env.step(a);
            last = s.outcome;
            if last.is_some() {
                break;
            }
        }
        assert!(!env.crashed(), "the safety layer keeps it off the wall");
        assert_ne!(last, Some(Outcome::GoalReached));
    }

    #[test]
    fn moving_obstacles_fly_and_the_sensors_see_them() {
        let c = config(RewardKind::Distance { per_metre: 1.0 });
        let moving = EnvConfig {
            moving_obstacles: 3,
            ..c
        };
        let mut a = TrainEnv::new(World::default_arena(), 0, c, 11).expect("env");
        let mut b = TrainEnv::new(World::default_arena(), 0, moving, 11).expect("env");
        assert!(a.moving_obstacles_ned_m().is_empty());
        assert_eq!(b.moving_obstacles_ned_m().len(), 3);
        let start: Vec<_> = b.moving_obstacles_ned_m().to_vec();
        a.set_goal([3.0, 0.0, -1.5]);
        b.set_goal([3.0, 0.0, -1.5]);
        // Hover for 20 s: the same vehicle and sensor noise, so any difference between the
        // scans is the movers.
        let mut differs = 0;
        for _ in 0..200 {
            a.step(Action::default());
            b.step(Action::default());
            if a.observation().scan_m != b.observation().scan_m {
                differs += 1;
            }
            if b.crashed() {
                break; // a mover flew into the hovering vehicle: also seen, the hard way
            }
        }
        assert!(differs > 0, "the scan never showed a mover");
        assert_ne!(start, b.moving_obstacles_ned_m(), "the movers moved");
    }

    #[test]
    fn a_team_mate_is_seen_by_the_lidar_and_known_to_the_observation() {
        let c = config(RewardKind::Distance { per_metre: 1.0 });
        let mut env = TrainEnv::new(World::default_arena(), 0, c, 12).expect("env");
        env.set_goal([3.0, 0.0, -1.5]);
        env.step(Action::default());
        let me = env.true_state();
        let ahead = |o: &Observation| o.scan_m[0].min(o.scan_m[1]).min(o.scan_m[71]);
        let clear_before = ahead(env.observation());
        // A team-mate 1.5 m ahead (the vehicle faces north), at the same height, coming closer.
        let mate = policy::obs::MoverNed {
            pos_ned_m: [me.pos_ned_m[0] + 1.5, me.pos_ned_m[1], me.pos_ned_m[2]],
            vel_ned_m_s: [-0.5, 0.0, 0.0],
        };
        env.set_team_mates(&[mate]);
        env.step(Action::default());
        let o = env.observation();
        let n = o.neighbours[0].expect("the team-mate is in the observation");
        assert!((n.rel_pos_frd_m[0] - 1.5).abs() < 0.1, "{n:?}");
        assert!(n.rel_pos_frd_m[1].abs() < 0.1, "{n:?}");
        // Relative to our own (estimated) velocity.
        let closing = -0.5 - o.vel_frd_m_s[0];
        assert!((n.rel_vel_frd_m_s[0] - closing).abs() < 1e-4, "{n:?}");
        assert!(o.neighbours[1].is_none());
        // Its box's face is 0.3 m nearer than its origin; the LiDAR sees it ahead.
        let range = ahead(o);
        assert!(
            range < 1.4 && range < clear_before,
            "ahead {range} m, before {clear_before} m"
        );
        env.set_team_mates(&[]);
        env.step(Action::default());
        assert!(env.observation().neighbours.iter().all(Option::is_none));
    }
}
