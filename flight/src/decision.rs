//! One decision of the control loop, without transport or clock: the estimator, the mission,
//! the observation builder, the guidance and the safety layer, fed the samples that arrived
//! and the time they arrived at. The real-time loop ([`crate::control`]) and the replay of a
//! log (`flight replay`, [`crate::replay`]) drive the same [`Decider`], so a replay with the
//! logged inputs makes the logged setpoints bit for bit.
//!
//! What leaves a decision goes through [`Outputs`]: setpoints, events for the supervisor,
//! log records, the vision pose, and (team missions) the next leg.

use crate::config::Config;
use crate::estimator::Estimator;
use crate::gravity::GravityCheck;
use crate::log::LogRecord;
use crate::mission::{Mission, Waypoint};
use crate::safety::{body_velocity, floor_spread_m, Interventions, SafeSetpoint, SafetyLayer};
use crate::vocab::{Connected, SetpointSource};
use crate::vocab::{LoopEvent, LoopStats, Phase};
use perception::samples::{
    DepthImage, ImuSample, LidarScan, SlamPose, VehicleStatus, STATUS_DEGRADED, STATUS_HAS_TARGET,
    STATUS_TEAM,
};
use perception::stream::{Freshness, Stream, StreamState};
use perception::time::monotonic_now_ns;
use policy::obs::{build, EstState, GuidanceRef, MoverNed, Observation};
use policy::{Action, Guidance};
use team_link::mates::MAX_MATES;

/// Decide on every n-th IMU sample (50 Hz at a 200 Hz IMU); the safety layer runs at every
/// decision, the guidance at its own rate.
pub const IMU_PER_DECISION: u64 = 4;
/// Slack on a held policy's period, ns (a quarter of the 20 ms decision period).
const POLICY_SLACK_NS: u64 = 5_000_000;
/// Log the estimate every n-th decision.
const ESTIMATE_LOG_EVERY: u64 = 5;
/// IMU samples the pre-flight gravity check averages (half a second at 200 Hz; a 30 Hz IMU
/// driver takes 3.3 s).
const GRAVITY_SAMPLES: u64 = 100;
/// Holding the last waypoint counts as settled this close to it (horizontally), metres: a
/// team's pads are 1 m apart, and a vehicle touches a landed team-mate at 0.7 m.
pub const SETTLED_M: f32 = 0.1;
/// ... and this slow (horizontally), m/s.
const SETTLED_M_S: f32 = 0.1;
/// The offboard descent ends this high over the floor (the sphere's bottom is the feet), and
/// the autopilot's landing flies the rest: too little height to drift into anything. The
/// filter takes the floor for what lies below, so with its margin the descent slows to a
/// stop some 0.3 m up: at 0.25 m (done at 0.3) the stand-in hovered 0.31-0.34 m over the
/// competition mock-up's pad until the 20 s ran out.
const DESCEND_TO_M: f32 = 0.4;

/// What starts a decision: when, in which phase, on which IMU sample (None: the watchdog).
#[derive(Debug, Clone, Copy)]
pub struct Tick {
    /// Number of the decision, from 1.
    pub n: u64,
    /// Time, CLOCK_MONOTONIC ns: the arrival time of the samples below.
    pub now_ns: u64,
    /// The supervisor's phase.
    pub phase: Phase,
    /// The IMU sample that triggered it (already given to [`Decider::on_imu`]).
    pub imu: Option<ImuSample>,
    /// Publishers connected.
    pub connected: Connected,
}

/// The newest valid samples of the other streams that arrived for this decision.
#[derive(Debug, Clone, Copy, Default)]
pub struct Arrived<'a> {
    /// SLAM pose.
    pub pose: Option<&'a SlamPose>,
    /// Scan.
    pub scan: Option<&'a LidarScan>,
    /// Forward depth image.
    pub fwd: Option<&'a DepthImage>,
    /// Downward depth image.
    pub down: Option<&'a DepthImage>,
    /// Upward ranger image (none on a vehicle without one).
    pub up: Option<&'a DepthImage>,
}

/// Where a decision's results go.
pub trait Outputs {
    /// Sends the setpoint of the decision at `now_ns`; returns the time it was handed over
    /// (CLOCK_MONOTONIC ns).
    fn setpoint(
        &mut self,
        now_ns: u64,
        sp: SafeSetpoint,
        source: SetpointSource,
        iv: Interventions,
    ) -> u64;
    /// Tells the supervisor.
    fn event(&mut self, e: LoopEvent);
    /// Logs a record.
    fn log(&mut self, rec: LogRecord);
    /// A new SLAM pose arrived with this estimate (the vision pose for the autopilot).
    fn pose_estimate(&mut self, pose: &SlamPose, state: &policy::obs::EstState);
    /// Team missions: the next leg, if one arrived (called while guiding at decision `tick`,
    /// time `now_ns`).
    fn take_leg(&mut self, tick: u64, now_ns: u64) -> Option<(u32, Vec<Waypoint>)>;
    /// Team missions: the team-mates' states known at decision `tick` (relayed by the
    /// allocation server) written into `out`; how many, or `None` for no change since the
    /// last call. Called while guiding, before the observation is built.
    fn team_mates(
        &mut self,
        tick: u64,
        now_ns: u64,
        out: &mut [MoverNed; MAX_MATES],
    ) -> Option<usize>;
}

/// The decision state of one flight.
pub struct Decider {
    est: Estimator,
    safety: SafetyLayer,
    mission: Mission,
    guidance: Box<dyn Guidance + Send>,
    imu: StreamState<ImuSample>,
    scan: StreamState<LidarScan>,
    fwd: StreamState<DepthImage>,
    down: StreamState<DepthImage>,
    pose: StreamState<SlamPose>,
    obs: Observation,
    prev: Action,
    imu_count: u64,
    stale_since: Option<u64>,
    land_sent: bool,
    /// A team mission has nothing to complete until its first leg arrives.
    complete_sent: bool,
    /// [`LoopEvent::Settled`] sent for the current leg.
    settled_sent: bool,
    team: bool,
    leg_id: u32,
    last_pos: Option<[f32; 3]>,
    /// Team-mates' states (`Outputs::team_mates`): the first `n_mates` are current.
    mates: [MoverNed; MAX_MATES],
    n_mates: usize,
    land_after_ns: u64,
    decision_count: u64,
    floor_changes: u32,
    climb_from: Option<[f32; 2]>,
    climb_done_sent: bool,
    /// The IMU's first samples, for the pre-flight check of its mounting.
    gravity: GravityCheck,
    gravity_judged: bool,
    /// Where the offboard descent holds (north, east), once it began.
    descend_over: Option<[f32; 2]>,
    descent_done_sent: bool,
    /// The mission was turned back home ([`Phase::Homing`]).
    turned_back: bool,
    climb_up_m: f32,
    policy_period_ns: Option<u64>,
    last_policy_ns: Option<u64>,
    /// Figures gathered.
    pub stats: LoopStats,
}

impl Decider {
    /// A decider for `mission` flown by `guidance` under `config`; `team`: legs come from an
    /// allocation server.
    pub fn new(
        config: &Config,
        mission: Mission,
        guidance: Box<dyn Guidance + Send>,
        team: bool,
    ) -> Self {
        // A policy trained at a lower decision rate gets a new observation that often and its
        // action is held in between, as in training; the safety layer still runs on every
        // decision. A quarter of the 50 Hz period of slack keeps 10 Hz from slipping to 8.3.
        let policy_period_ns = guidance
            .decision_hz()
            .map(|hz| (1e9 / f64::from(hz)) as u64);
        let stats = LoopStats {
            min_clearance_m: f32::INFINITY,
            goal_count: mission.goal_count(),
            latencies_ns: Vec::with_capacity(100_000),
            compute_ns: Vec::with_capacity(100_000),
            track_ned_m: Vec::with_capacity(20_000),
            ..LoopStats::default()
        };
        Self {
            est: Estimator::new(config.altitude),
            safety: SafetyLayer::new(config.limits, config.safety),
            mission,
            guidance,
            imu: StreamState::new(Stream::Imu),
            scan: StreamState::new(Stream::Scan),
            fwd: StreamState::new(Stream::DepthForward),
            down: StreamState::new(Stream::DepthDown),
            pose: StreamState::new(Stream::Pose),
            obs: Observation::default(),
            prev: Action::default(),
            imu_count: 0,
            stale_since: None,
            land_sent: false,
            complete_sent: team,
            settled_sent: false,
            team,
            leg_id: 0,
            last_pos: None,
            mates: [MoverNed::default(); MAX_MATES],
            n_mates: 0,
            land_after_ns: (config.degraded.land_after_stale_s * 1e9) as u64,
            decision_count: 0,
            floor_changes: 0,
            climb_from: None,
            climb_done_sent: false,
            gravity: GravityCheck::default(),
            gravity_judged: false,
            descend_over: None,
            descent_done_sent: false,
            turned_back: false,
            climb_up_m: config.mission.takeoff_height_m,
            policy_period_ns,
            last_policy_ns: None,
            stats,
        }
    }

    /// A valid IMU sample arrived at `now_ns`; returns true when it is time to decide.
    pub fn on_imu(&mut self, imu: &ImuSample, now_ns: u64) -> bool {
        self.est.on_imu(imu);
        if self.gravity.samples() < GRAVITY_SAMPLES {
            self.gravity.take(imu);
        }
        self.imu.accept(imu, now_ns);
        self.imu_count += 1;
        self.imu_count.is_multiple_of(IMU_PER_DECISION)
    }

    /// IMU samples still to come before the next decision (after a decision's sample: all of
    /// a decision's).
    pub fn imu_until_decision(&self) -> u64 {
        IMU_PER_DECISION - self.imu_count % IMU_PER_DECISION
    }

    /// The guidance's name.
    pub fn guidance_name(&self) -> &str {
        self.guidance.name()
    }

    /// The vehicle's status as this decider knows it at `now_ns` in `phase`, after the
    /// decision whose setpoint was `setpoint_body_frd_m_s` (for `sar/vN/status`).
    pub fn status(
        &self,
        now_ns: u64,
        phase: Phase,
        setpoint_body_frd_m_s: [f32; 3],
    ) -> VehicleStatus {
        let est = self.est.state();
        let target = self.mission.target().map(|w| w.pos_ned_m);
        let reached = self.stats.goals_reached;
        let count = reached + self.mission.goals_left();
        let to_u16 = |n: usize| u16::try_from(n).unwrap_or(u16::MAX);
        let mut flags = 0;
        for (on, bit) in [
            (self.stale_since.is_some(), STATUS_DEGRADED),
            (target.is_some(), STATUS_HAS_TARGET),
            (self.team, STATUS_TEAM),
        ] {
            if on {
                flags |= bit;
            }
        }
        VehicleStatus {
            header: perception::samples::SampleHeader {
                stamp_ns: now_ns,
                seq: 0,
            },
            pos_ned_m: est.pos_ned_m,
            vel_ned_m_s: est.vel_ned_m_s,
            yaw_rad: est.yaw_rad,
            target_ned_m: target.unwrap_or(est.pos_ned_m),
            setpoint_body_frd_m_s,
            leg_id: self.leg_id,
            goals_reached: to_u16(reached).min(to_u16(count)),
            goal_count: to_u16(count),
            phase: phase as u8,
            flags,
            reserved: [0; 2],
        }
    }

    /// One decision: the new samples taken in, then by phase a hover (stale sensors), the
    /// take-off climb, a hold at the last waypoint, or the guidance through the safety layer.
    pub fn decide(&mut self, tick: &Tick, arrived: Arrived<'_>, out: &mut impl Outputs) {
        let now = tick.now_ns;
        let state = self.take_in(now, &arrived, out);
        let phase = tick.phase;
        // The IMU's first samples, judged once: on the ground (Standby) a mounting the samples
        // were not turned by refuses the flight before anything arms, and the supervisor arms
        // only once this passed (crate::gravity).
        if !self.gravity_judged && self.gravity.samples() >= GRAVITY_SAMPLES {
            self.gravity_judged = true;
            if phase != Phase::Standby {
                // Taken over in the air: nothing to gate.
            } else if self.gravity.mounting_wrong() {
                out.event(LoopEvent::PreflightRefused(
                    "the IMU's gravity is more than 25 degrees from the body's down: its samples are not in the body's frame (its mounting rotation; `flight doctor` shows it)",
                ));
            } else {
                out.event(LoopEvent::PreflightPassed);
            }
        }
        if !matches!(
            phase,
            Phase::Guiding | Phase::Climbing | Phase::Descending | Phase::Homing
        ) {
            return;
        }
        // Degraded operation (climbing too): stale pose or scan means hover; if it lasts,
        // land.
        let c = tick.connected;
        let worst = self
            .pose
            .freshness(now, c.pose)
            .max(self.scan.freshness(now, c.scan))
            .max(self.imu.freshness(now, c.imu));
        let Some(imu) = tick
            .imu
            .filter(|_| worst == Freshness::Fresh && self.est.ready())
        else {
            self.hover_degraded(now, out);
            return;
        };
        if self.stale_since.take().is_some() {
            out.event(LoopEvent::Recovered);
        }
        if phase == Phase::Climbing {
            self.climb(now, &state, out);
            return;
        }
        if phase == Phase::Descending {
            self.descend(now, &state, out);
            return;
        }
        if phase == Phase::Homing && !self.turned_back {
            self.turned_back = true;
            self.mission.turn_back();
        }
        self.take_team_input(tick, out);
        if let Some(w) = self.mission.update(&state) {
            if w.is_goal {
                self.stats.goals_reached += 1;
                out.event(LoopEvent::GoalReached(w.name.clone()));
            }
        }
        match self.mission.target().map(|w| w.pos_ned_m) {
            Some(goal_ned_m) => self.guide(now, imu.header.stamp_ns, &state, goal_ned_m, out),
            None => self.hold_last(now, &state, out),
        }
    }

    /// Takes the new samples into the estimator, the stream states and the safety layer's
    /// map (every phase: what the sensors saw during the climb is known once guiding
    /// starts), logs the estimate and the altitude; the estimate.
    fn take_in(&mut self, now: u64, arrived: &Arrived<'_>, out: &mut impl Outputs) -> EstState {
        if let Some(p) = arrived.pose {
            self.est.on_pose(p);
            self.pose.accept(p, now);
            out.pose_estimate(p, &self.est.state());
        }
        if let Some(s) = arrived.scan {
            self.scan.accept(s, now);
        }
        self.decision_count += 1;
        if let Some(d) = arrived.fwd {
            self.fwd.accept(d, now);
        }
        if let Some(d) = arrived.down {
            self.est.on_down_depth(d);
            self.down.accept(d, now);
        }
        let state = self.est.state();
        self.safety.set_movers(&self.mates[..self.n_mates]);
        self.safety
            .observe(&state, arrived.scan, arrived.fwd, arrived.down, arrived.up);
        if self.decision_count.is_multiple_of(ESTIMATE_LOG_EVERY) {
            out.log(LogRecord::Estimate(now, state));
        }
        // Every decision: the altitude evaluation compares this with the truth at 50 Hz.
        let altitude = self.est.altitude();
        out.log(LogRecord::Altitude(altitude));
        if altitude.floor_changes > self.floor_changes {
            self.floor_changes = altitude.floor_changes;
            out.log(LogRecord::FloorChange {
                t_ns: now,
                floor_up_m: altitude.floor_up_m,
            });
        }
        state
    }

    /// The one observation of `state` towards `reference`, from the latest scan and forward
    /// image, with the team-mates unless `with_mates` is false (the take-off climb).
    fn observe(&mut self, state: &EstState, reference: GuidanceRef, with_mates: bool) {
        let mates = if with_mates {
            &self.mates[..self.n_mates]
        } else {
            &[]
        };
        build(
            state,
            &reference,
            self.scan.latest(),
            self.fwd.latest(),
            self.prev,
            mates,
            &mut self.obs,
        );
    }

    /// Stale sensors: a hover, and the landing once they stay stale.
    fn hover_degraded(&mut self, now: u64, out: &mut impl Outputs) {
        self.stats.degraded_decisions += 1;
        out.setpoint(
            now,
            SafeSetpoint::HOVER,
            SetpointSource::Degraded,
            Interventions::default(),
        );
        let since = *self.stale_since.get_or_insert_with(|| {
            out.event(LoopEvent::Degraded("pose or scan stale"));
            now
        });
        if now.saturating_sub(since) > self.land_after_ns && !self.land_sent {
            self.land_sent = true;
            out.event(LoopEvent::LandNow("sensors stale"));
        }
    }

    /// The take-off climb over the point where it began.
    fn climb(&mut self, now: u64, state: &EstState, out: &mut impl Outputs) {
        let hold = *self
            .climb_from
            .get_or_insert([state.pos_ned_m[0], state.pos_ned_m[1]]);
        self.observe(state, GuidanceRef::default(), false);
        let (sp, done) = self.safety.climb(state, hold, self.climb_up_m, &self.obs);
        out.setpoint(now, sp, SetpointSource::Climb, Interventions::default());
        if done && !self.climb_done_sent {
            self.climb_done_sent = true;
            out.event(LoopEvent::ClimbDone);
        }
    }

    /// The offboard descent over the last waypoint (the pad), or where it began.
    fn descend(&mut self, now: u64, state: &EstState, out: &mut impl Outputs) {
        let here = [state.pos_ned_m[0], state.pos_ned_m[1]];
        self.observe(state, GuidanceRef::default(), true);
        // Chosen once, from the scan where the descent begins: the pad, with room for the
        // autopilot's landing to drift ([`SafetyLayer::landing_point`]).
        let hold = *self.descend_over.get_or_insert_with(|| {
            let pad = self
                .mission
                .waypoints()
                .last()
                .map_or(here, |w| [w.pos_ned_m[0], w.pos_ned_m[1]]);
            self.safety.landing_point(state, pad, &self.obs)
        });
        let (sp, done) = self.safety.descend(state, hold, DESCEND_TO_M, &self.obs);
        out.setpoint(now, sp, SetpointSource::Descent, Interventions::default());
        if done && !self.descent_done_sent {
            self.descent_done_sent = true;
            out.event(LoopEvent::DescentDone);
        }
    }

    /// A new leg from the team server, and the team-mates' positions.
    fn take_team_input(&mut self, tick: &Tick, out: &mut impl Outputs) {
        if let Some((id, leg)) = out.take_leg(tick.n, tick.now_ns) {
            // A leg that replaces one in flight (a re-tasking) takes its goal with it.
            let stats = &mut self.stats;
            stats.goal_count -= self.mission.goals_left().min(stats.goal_count);
            stats.goal_count += leg.iter().filter(|w| w.is_goal).count();
            self.mission.set_leg(leg);
            self.leg_id = id;
            self.complete_sent = false;
            self.settled_sent = false;
        }
        if let Some(n) = out.team_mates(tick.n, tick.now_ns, &mut self.mates) {
            self.n_mates = n.min(MAX_MATES);
        }
    }

    /// Every waypoint flown: hold the last one (hover before a team's first leg), say so
    /// once, and once more when the vehicle has settled there.
    fn hold_last(&mut self, now: u64, state: &EstState, out: &mut impl Outputs) {
        let hold = self.mission.waypoints().last().map(|w| w.pos_ned_m);
        let sp = match hold {
            Some(p) => {
                self.observe(state, GuidanceRef { goal_ned_m: p }, true);
                self.safety.hold(state, [p[0], p[1]], &self.obs)
            }
            // A team mission before its first leg: nothing to hold yet.
            None => SafeSetpoint::HOVER,
        };
        out.setpoint(now, sp, SetpointSource::Idle, Interventions::default());
        if !self.complete_sent {
            self.complete_sent = true;
            out.event(if self.team {
                LoopEvent::LegComplete(self.leg_id)
            } else {
                LoopEvent::MissionComplete
            });
        }
        if let Some(p) = hold.filter(|_| !self.settled_sent) {
            let off = (p[0] - state.pos_ned_m[0]).hypot(p[1] - state.pos_ned_m[1]);
            let [vf, vr] = body_velocity(state);
            if off < SETTLED_M && vf.hypot(vr) < SETTLED_M_S {
                self.settled_sent = true;
                out.event(LoopEvent::Settled(self.leg_id));
            }
        }
    }

    /// The guidance towards `goal_ned_m` (at its own rate), through the safety layer; the
    /// decision's statistics (latency from the IMU sample stamped `imu_stamp_ns`).
    fn guide(
        &mut self,
        now: u64,
        imu_stamp_ns: u64,
        state: &EstState,
        goal_ned_m: [f32; 3],
        out: &mut impl Outputs,
    ) {
        let compute_from = monotonic_now_ns();
        self.observe(state, GuidanceRef { goal_ned_m }, true);
        let due = match (self.policy_period_ns, self.last_policy_ns) {
            (Some(period), Some(last)) => now.saturating_sub(last) + POLICY_SLACK_NS >= period,
            _ => true,
        };
        let action = if due {
            self.last_policy_ns = Some(now);
            self.guidance.decide(&self.obs).clamped()
        } else {
            self.prev
        };
        let spread = self.down.latest().and_then(floor_spread_m);
        let (sp, iv) = self.safety.apply(action, &self.obs, spread, state);
        let computed_ns = monotonic_now_ns();
        let done_ns = out.setpoint(now, sp, SetpointSource::Guided, iv);
        let (_, nearest) = self.obs.nearest();
        out.log(LogRecord::Policy {
            t_ns: now,
            state: self.obs.state,
            nearest_m: nearest,
            action,
        });
        self.prev = action;
        let stats = &mut self.stats;
        if stats.latencies_ns.len() < stats.latencies_ns.capacity() {
            stats
                .latencies_ns
                .push(done_ns.saturating_sub(imu_stamp_ns));
        }
        if stats.compute_ns.len() < stats.compute_ns.capacity() {
            stats
                .compute_ns
                .push(computed_ns.saturating_sub(compute_from));
        }
        stats.decisions += 1;
        stats.emergencies += u64::from(iv.emergency);
        stats.filtered += u64::from(iv.filtered);
        stats.min_clearance_m = stats.min_clearance_m.min(nearest);
        if let Some(lp) = self.last_pos {
            let d: f32 = (0..3)
                .map(|k| (state.pos_ned_m[k] - lp[k]).powi(2))
                .sum::<f32>()
                .sqrt();
            stats.path_length_m += d;
        }
        self.last_pos = Some(state.pos_ned_m);
        if stats.decisions.is_multiple_of(10)
            && stats.track_ned_m.len() < stats.track_ned_m.capacity()
        {
            stats.track_ned_m.push(state.pos_ned_m);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::DEFAULT_CONFIG_TOML;

    /// What a decision said to the supervisor; the rest is dropped.
    #[derive(Default)]
    struct Events(Vec<LoopEvent>);

    impl Outputs for Events {
        fn setpoint(
            &mut self,
            now_ns: u64,
            _: SafeSetpoint,
            _: SetpointSource,
            _: Interventions,
        ) -> u64 {
            now_ns
        }
        fn event(&mut self, e: LoopEvent) {
            self.0.push(e);
        }
        fn log(&mut self, _: LogRecord) {}
        fn pose_estimate(&mut self, _: &SlamPose, _: &EstState) {}
        fn take_leg(&mut self, _: u64, _: u64) -> Option<(u32, Vec<Waypoint>)> {
            None
        }
        fn team_mates(&mut self, _: u64, _: u64, _: &mut [MoverNed; MAX_MATES]) -> Option<usize> {
            None
        }
    }

    /// The pre-flight events of a second of IMU samples reading `accel` (FRD), on the ground
    /// (Standby) or already guiding.
    fn first_second(accel: [f32; 3], phase: Phase) -> Vec<LoopEvent> {
        let config = Config::from_toml(DEFAULT_CONFIG_TOML).expect("config");
        let world = world::map::World::default_arena();
        let mission = Mission::from_world(&world, 0, 1.5, 0.3, 0.3);
        let guidance = Box::new(policy::apf::ApfGuidance::default());
        let mut d = Decider::new(&config, mission, guidance, false);
        let mut out = Events::default();
        for n in 1..=250u64 {
            let imu = ImuSample {
                header: perception::samples::SampleHeader {
                    stamp_ns: n * 5_000_000,
                    seq: n,
                },
                accel_body_m_s2: accel,
                ..ImuSample::default()
            };
            if d.on_imu(&imu, imu.header.stamp_ns) {
                let tick = Tick {
                    n,
                    now_ns: imu.header.stamp_ns,
                    phase,
                    imu: Some(imu),
                    connected: Connected {
                        imu: true,
                        scan: true,
                        pose: true,
                    },
                };
                d.decide(&tick, Arrived::default(), &mut out);
            }
        }
        out.0
    }

    #[test]
    fn an_imu_not_in_the_bodys_frame_refuses_the_flight_on_the_ground_once() {
        let refused = |e: &Vec<LoopEvent>| {
            e.iter()
                .filter(|e| matches!(e, LoopEvent::PreflightRefused(_)))
                .count()
        };
        let level = first_second([0.0, 0.0, -9.81], Phase::Standby);
        assert_eq!(refused(&level), 0);
        assert_eq!(
            level
                .iter()
                .filter(|e| **e == LoopEvent::PreflightPassed)
                .count(),
            1
        );
        // The real recording's IMU, its y axis up (README, "Real sensors (ROS 2)").
        assert_eq!(
            refused(&first_second([0.86, -9.62, 0.01], Phase::Standby)),
            1
        );
        // A vehicle taken over in the air is not refused for it.
        assert_eq!(
            refused(&first_second([0.86, -9.62, 0.01], Phase::Guiding)),
            0
        );
    }
}
