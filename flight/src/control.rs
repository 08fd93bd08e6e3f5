//! The control loop: one thread, driven by IMU samples; estimator, guidance, safety, setpoint.
//!
//! The loop sleeps on the IMU stream's iceoryx2 event, which the driver signals after each
//! sample, and decides on every fourth IMU sample (50 Hz at 200 Hz IMU). Other streams are
//! drained at each decision and their newest valid sample is used. An IMU driver that does not
//! signal still works: when a timed-out wait finds a sample anyway, the loop polls every
//! millisecond until signals come.
//!
//! Nothing in the loop allocates or blocks: samples are copied into fixed buffers, records go to
//! the logger through a bounded channel, the setpoint goes to the streamer's watch slot.

use crate::config::Config;
use crate::estimator::Estimator;
use crate::log::{FlightLog, LogRecord};
use crate::mission::{Mission, Waypoint};
use crate::safety::{body_velocity, floor_spread_m, SafetyLayer};
use mavlink_bridge::{SetpointFrame, SetpointStreamer, VelocitySetpoint};
use perception::samples::{DepthImage, ImuSample, LidarScan, SlamPose};
use perception::time::monotonic_now_ns;
use perception::transport::{
    Freshness, SensorNode, SensorSubscriber, Stream, TransportError, WakeListener,
};
use policy::obs::{build, GuidanceRef, Observation};
use policy::{Action, Guidance};
use std::sync::atomic::{AtomicBool, AtomicU8, Ordering};
use std::sync::mpsc::Sender;
use std::sync::Arc;
use std::time::Duration;

/// Decide on every n-th IMU sample.
const IMU_PER_DECISION: u64 = 4;
/// Longest sleep on the IMU's event while the driver signals: the loop still looks at its stop
/// flag and the watchdog this often.
const EVENT_TIMEOUT: Duration = Duration::from_millis(20);
/// Poll period for an IMU driver that does not signal (a slow poll: 1 kHz, not 10 kHz).
const FALLBACK_POLL: Duration = Duration::from_millis(1);
/// Without IMU samples for this long, the loop decides anyway (and finds the IMU stale), ns.
const WATCHDOG_NS: u64 = 100_000_000;
/// Slack on a held policy's period, ns (a quarter of the 20 ms decision period).
const POLICY_SLACK_NS: u64 = 5_000_000;
/// Log depth images every n-th decision.
const DEPTH_LOG_EVERY: u64 = 5;
/// Log the estimate every n-th decision.
const ESTIMATE_LOG_EVERY: u64 = 5;

/// Phase the supervisor sets for the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Phase {
    /// Not in offboard yet: estimate and log only.
    Standby = 0,
    /// Guidance flies.
    Guiding = 1,
    /// The mission is over; the loop ends.
    Finished = 2,
    /// Offboard take-off: climb to the take-off height over the start point, holding it by
    /// the loop's own estimate (the autopilot's AUTO.TAKEOFF drifts 0.4-0.6 m on PX4 SIH).
    Climbing = 3,
}

/// Shared phase cell (an atomic: the loop never locks).
#[derive(Debug, Default)]
pub struct PhaseCell(AtomicU8);

impl PhaseCell {
    /// Sets the phase.
    pub fn set(&self, p: Phase) {
        self.0.store(p as u8, Ordering::Release);
    }
    /// Reads the phase.
    pub fn get(&self) -> Phase {
        match self.0.load(Ordering::Acquire) {
            1 => Phase::Guiding,
            2 => Phase::Finished,
            3 => Phase::Climbing,
            _ => Phase::Standby,
        }
    }
}

/// What the loop tells the supervisor.
#[derive(Debug, Clone, PartialEq)]
pub enum LoopEvent {
    /// A map goal was reached.
    GoalReached(String),
    /// Every waypoint was reached: time to land.
    MissionComplete,
    /// Team missions: every waypoint of leg `id` was reached.
    LegComplete(u32),
    /// Sensors went stale: hovering.
    Degraded(&'static str),
    /// Sensors are fresh again.
    Recovered,
    /// Sensors stayed stale: land now.
    LandNow(&'static str),
    /// The offboard climb reached the take-off height.
    ClimbDone,
}

/// Figures the loop gathered.
#[derive(Debug, Clone, Default)]
pub struct LoopStats {
    /// Decisions made while guiding.
    pub decisions: u64,
    /// Goals reached.
    pub goals_reached: usize,
    /// Goals in the mission.
    pub goal_count: usize,
    /// Shortest scan return while guiding, metres (from the vehicle's centre).
    pub min_clearance_m: f32,
    /// Horizontal and vertical path length while guiding, metres.
    pub path_length_m: f32,
    /// Samples rejected by validation: imu, scan, forward depth, down depth, pose.
    pub rejected: [u64; 5],
    /// Samples received: same order.
    pub received: [u64; 5],
    /// Latency from IMU sample stamp to setpoint handed over, nanoseconds, per decision.
    pub latencies_ns: Vec<u64>,
    /// Compute time of each decision (observation, guidance, safety layer), nanoseconds.
    pub compute_ns: Vec<u64>,
    /// Estimated positions while guiding (local NED, metres), every tenth decision.
    pub track_ned_m: Vec<[f32; 3]>,
    /// Decisions where the emergency override fired.
    pub emergencies: u64,
    /// Decisions spent hovering on stale sensors.
    pub degraded_decisions: u64,
}

/// The sensor subscribers of one vehicle.
pub struct Subscribers {
    imu: SensorSubscriber<ImuSample>,
    scan: SensorSubscriber<LidarScan>,
    fwd: SensorSubscriber<DepthImage>,
    down: SensorSubscriber<DepthImage>,
    pose: SensorSubscriber<SlamPose>,
    imu_wake: WakeListener,
}

impl Subscribers {
    /// Opens the five streams of vehicle `node`, and the IMU's wake-up event.
    ///
    /// # Errors
    /// [`TransportError`] if a service cannot be opened.
    pub fn open(node: &SensorNode) -> Result<Self, TransportError> {
        Ok(Self {
            imu: node.subscriber(Stream::Imu)?,
            scan: node.subscriber(Stream::Scan)?,
            fwd: node.subscriber(Stream::DepthForward)?,
            down: node.subscriber(Stream::DepthDown)?,
            pose: node.subscriber(Stream::Pose)?,
            imu_wake: node.wake_listener(Stream::Imu)?,
        })
    }
}

/// How the loop waits for the next IMU sample: on the driver's signal, or by a slow poll for a
/// driver that does not signal.
#[derive(Debug)]
struct Waiter {
    /// The last timed-out wait found a sample: the driver publishes without signalling.
    polling: bool,
    /// The last wait timed out.
    timed_out: bool,
}

impl Waiter {
    /// Sleeps until the IMU's signal, the timeout of the current mode, or `at_most`
    /// (the watchdog's deadline), whichever comes first.
    fn wait(&mut self, wake: &WakeListener, at_most: Duration) {
        let timeout = if self.polling {
            FALLBACK_POLL
        } else {
            EVENT_TIMEOUT
        }
        .min(at_most);
        match wake.wait(timeout) {
            Ok(0) => self.timed_out = true,
            Ok(_) => {
                self.timed_out = false;
                self.polling = false;
            }
            // Never spin on a broken wait: sleep as a poll would.
            Err(_) => {
                self.timed_out = true;
                std::thread::sleep(FALLBACK_POLL);
            }
        }
    }

    /// An IMU sample arrived; if no signal woke us, the driver does not signal.
    fn on_sample(&mut self) {
        if self.timed_out {
            self.polling = true;
        }
    }
}

/// Everything the loop needs, built before it starts.
pub struct ControlLoop {
    /// Configuration.
    pub config: Config,
    /// Mission progress.
    pub mission: Mission,
    /// Guidance in use.
    pub guidance: Box<dyn Guidance + Send>,
    /// Setpoint output.
    pub streamer: Arc<SetpointStreamer>,
    /// Vision pose to the autopilot, sent on each new SLAM pose (None: not sent).
    pub odometry: Option<Arc<mavlink_bridge::OdometrySender>>,
    /// Supervisor's phase.
    pub phase: Arc<PhaseCell>,
    /// Events to the supervisor.
    pub events: Sender<LoopEvent>,
    /// The flight log.
    pub log: Arc<FlightLog>,
    /// Set to stop the loop.
    pub stop: Arc<AtomicBool>,
    /// Team missions: legs from the allocation server, each replacing the mission's waypoints.
    pub legs: Option<std::sync::mpsc::Receiver<(u32, Vec<Waypoint>)>>,
}

impl ControlLoop {
    /// Runs until the phase is [`Phase::Finished`] or `stop` is set.
    pub fn run(mut self, mut subs: Subscribers) -> LoopStats {
        let mut est = Estimator::new(self.config.altitude);
        let safety = SafetyLayer::new(self.config.limits, self.config.safety);
        let mut stats = LoopStats {
            min_clearance_m: f32::INFINITY,
            goal_count: self.mission.goal_count(),
            latencies_ns: Vec::with_capacity(100_000),
            compute_ns: Vec::with_capacity(100_000),
            track_ned_m: Vec::with_capacity(20_000),
            ..LoopStats::default()
        };
        let mut obs = Observation::default();
        let mut prev = Action::default();
        let mut imu_count = 0u64;
        let mut stale_since: Option<u64> = None;
        let mut land_sent = false;
        // A team mission has nothing to complete until its first leg arrives.
        let mut complete_sent = self.legs.is_some();
        let mut leg_id = 0u32;
        let mut last_pos: Option<[f32; 3]> = None;
        let land_after_ns = (self.config.degraded.land_after_stale_s * 1e9) as u64;
        let mut decision_count = 0u64;
        let mut floor_changes = 0u32;
        let mut last_decision_ns = monotonic_now_ns();
        // Offboard climb: hold the point where it started, up to the take-off height.
        let mut climb_from: Option<[f32; 2]> = None;
        let mut climb_done_sent = false;
        let climb_up_m = self.config.mission.takeoff_height_m;
        let mut waiter = Waiter {
            polling: false,
            timed_out: false,
        };
        // The vision pose for the autopilot waits until the setpoint is out: handing it to the
        // runtime thread wakes that thread, which would otherwise delay the setpoint.
        let mut vision: Option<mavlink_bridge::VisionPose> = None;
        // A policy trained at a lower decision rate gets a new observation that often and its
        // action is held in between, as in training; the safety layer still runs on every
        // decision. A quarter of the 50 Hz period of slack keeps 10 Hz from slipping to 8.3.
        let policy_period_ns = self
            .guidance
            .decision_hz()
            .map(|hz| (1e9 / f64::from(hz)) as u64);
        let mut last_policy_ns: Option<u64> = None;
        loop {
            if let (Some(v), Some(odometry)) = (vision.take(), &self.odometry) {
                odometry.set(v);
            }
            if self.stop.load(Ordering::Relaxed) || self.phase.get() == Phase::Finished {
                break;
            }
            let now = monotonic_now_ns();
            let imu = match subs.imu.poll(now) {
                Some(imu) => {
                    waiter.on_sample();
                    est.on_imu(&imu);
                    imu_count += 1;
                    if imu_count % IMU_PER_DECISION != 0 {
                        // The queue is drained: sleep now rather than poll it empty first.
                        waiter.wait(&subs.imu_wake, EVENT_TIMEOUT);
                        continue;
                    }
                    self.log.log(LogRecord::Imu(imu));
                    Some(imu)
                }
                // Without IMU samples the loop still wakes up, so a dead IMU is noticed.
                None if now.saturating_sub(last_decision_ns) > WATCHDOG_NS => None,
                None => {
                    // Wake for the watchdog on time, so a dead IMU still gets its 10 Hz.
                    let left_ns = WATCHDOG_NS.saturating_sub(now.saturating_sub(last_decision_ns));
                    waiter.wait(&subs.imu_wake, Duration::from_nanos(left_ns + 1));
                    continue;
                }
            };
            last_decision_ns = now;
            if let Some(p) = subs.pose.poll(now) {
                est.on_pose(&p);
                self.log.log(LogRecord::Pose(p));
                if self.odometry.is_some() {
                    let s = est.state();
                    let v = &self.config.vision;
                    vision = Some(mavlink_bridge::VisionPose {
                        stamp_us: p.header.stamp_ns / 1000,
                        pos_m: s.pos_ned_m,
                        yaw_rad: s.yaw_rad,
                        vel_m_s: Some(s.vel_ned_m_s),
                        pos_sigma_m: v.pos_sigma_m,
                        vel_sigma_m_s: v.vel_sigma_m_s,
                        yaw_sigma_rad: v.yaw_sigma_rad,
                        quality_pct: (p.quality.clamp(0.0, 1.0) * 100.0) as u8,
                    });
                }
            }
            if let Some(s) = subs.scan.poll(now) {
                self.log.log(LogRecord::Scan(s));
            }
            decision_count += 1;
            // Depth images are the bulk of the log: keep 10 Hz of the 30 Hz streams.
            let log_depth = decision_count % DEPTH_LOG_EVERY == 0;
            if let Some(d) = subs.fwd.poll(now) {
                if log_depth {
                    self.log.log(LogRecord::DepthForward(d));
                }
            }
            if let Some(d) = subs.down.poll(now) {
                est.on_down_depth(&d);
                if log_depth {
                    self.log.log(LogRecord::DepthDown(d));
                }
            }
            let state = est.state();
            if decision_count % ESTIMATE_LOG_EVERY == 0 {
                self.log.log(LogRecord::Estimate(now, state));
            }
            // Every decision: the altitude evaluation compares this with the truth at 50 Hz.
            let altitude = est.altitude();
            self.log.log(LogRecord::Altitude(altitude));
            if altitude.floor_changes > floor_changes {
                floor_changes = altitude.floor_changes;
                self.log.log(LogRecord::FloorChange {
                    t_ns: now,
                    floor_up_m: altitude.floor_up_m,
                });
            }
            let phase = self.phase.get();
            if !matches!(phase, Phase::Guiding | Phase::Climbing) {
                continue;
            }
            // Degraded operation (climbing too): stale pose or scan means hover; if it lasts,
            // land.
            let worst = subs
                .pose
                .freshness(now)
                .max(subs.scan.freshness(now))
                .max(subs.imu.freshness(now));
            let Some(imu) = imu.filter(|_| worst == Freshness::Fresh && est.ready()) else {
                stats.degraded_decisions += 1;
                self.streamer.set(VelocitySetpoint::HOVER);
                let since = *stale_since.get_or_insert_with(|| {
                    let _ = self.events.send(LoopEvent::Degraded("pose or scan stale"));
                    now
                });
                if now.saturating_sub(since) > land_after_ns && !land_sent {
                    land_sent = true;
                    let _ = self.events.send(LoopEvent::LandNow("sensors stale"));
                }
                continue;
            };
            if stale_since.take().is_some() {
                let _ = self.events.send(LoopEvent::Recovered);
            }
            if phase == Phase::Climbing {
                let hold = *climb_from.get_or_insert([state.pos_ned_m[0], state.pos_ned_m[1]]);
                let scan = subs.scan.latest();
                let fwd = subs.fwd.latest();
                build(&state, &GuidanceRef::default(), scan, fwd, prev, &mut obs);
                let (sp, done) = safety.climb(&state, hold, climb_up_m, &obs);
                self.streamer.set(VelocitySetpoint {
                    frame: SetpointFrame::BodyNed,
                    vel_m_s: sp.vel_body_frd_m_s(),
                    yaw_rate_rad_s: sp.yaw_rate_rad_s(),
                });
                if done && !climb_done_sent {
                    climb_done_sent = true;
                    let _ = self.events.send(LoopEvent::ClimbDone);
                }
                continue;
            }
            if let Some((id, leg)) = self.legs.as_ref().and_then(|rx| rx.try_recv().ok()) {
                // A leg that replaces one in flight (a re-tasking) takes its goal with it.
                stats.goal_count -= self.mission.goals_left().min(stats.goal_count);
                stats.goal_count += leg.iter().filter(|w| w.is_goal).count();
                self.mission.set_leg(leg);
                leg_id = id;
                complete_sent = false;
            }
            if let Some(w) = self.mission.update(&state) {
                if w.is_goal {
                    stats.goals_reached += 1;
                    let _ = self.events.send(LoopEvent::GoalReached(w.name.clone()));
                }
            }
            let Some(target) = self.mission.target() else {
                self.streamer.set(VelocitySetpoint::HOVER);
                if !complete_sent {
                    complete_sent = true;
                    let _ = self.events.send(if self.legs.is_some() {
                        LoopEvent::LegComplete(leg_id)
                    } else {
                        LoopEvent::MissionComplete
                    });
                }
                continue;
            };
            let reference = GuidanceRef {
                goal_ned_m: target.pos_ned_m,
            };
            let scan = subs.scan.latest();
            let fwd = subs.fwd.latest();
            let compute_from = monotonic_now_ns();
            build(&state, &reference, scan, fwd, prev, &mut obs);
            let due = match (policy_period_ns, last_policy_ns) {
                (Some(period), Some(last)) => now.saturating_sub(last) + POLICY_SLACK_NS >= period,
                _ => true,
            };
            let action = if due {
                last_policy_ns = Some(now);
                self.guidance.decide(&obs).clamped()
            } else {
                prev
            };
            let spread = subs.down.latest().and_then(floor_spread_m);
            let (sp, iv) = safety.apply(action, &obs, spread, body_velocity(&state));
            let computed_ns = monotonic_now_ns();
            self.streamer.set(VelocitySetpoint {
                frame: SetpointFrame::BodyNed,
                vel_m_s: sp.vel_body_frd_m_s(),
                yaw_rate_rad_s: sp.yaw_rate_rad_s(),
            });
            let done_ns = monotonic_now_ns();
            if stats.latencies_ns.len() < stats.latencies_ns.capacity() {
                stats
                    .latencies_ns
                    .push(done_ns.saturating_sub(imu.header.stamp_ns));
            }
            if stats.compute_ns.len() < stats.compute_ns.capacity() {
                stats
                    .compute_ns
                    .push(computed_ns.saturating_sub(compute_from));
            }
            prev = action;
            stats.decisions += 1;
            stats.emergencies += u64::from(iv.emergency);
            let (_, nearest) = obs.nearest();
            stats.min_clearance_m = stats.min_clearance_m.min(nearest);
            if let Some(lp) = last_pos {
                let d: f32 = (0..3)
                    .map(|k| (state.pos_ned_m[k] - lp[k]).powi(2))
                    .sum::<f32>()
                    .sqrt();
                stats.path_length_m += d;
            }
            last_pos = Some(state.pos_ned_m);
            if stats.decisions % 10 == 0 && stats.track_ned_m.len() < stats.track_ned_m.capacity() {
                stats.track_ned_m.push(state.pos_ned_m);
            }
            self.log.log(LogRecord::Policy {
                t_ns: done_ns,
                state: obs.state,
                nearest_m: nearest,
                action,
            });
            self.log.log(LogRecord::Setpoint {
                t_ns: done_ns,
                vel_body_frd_m_s: sp.vel_body_frd_m_s(),
                yaw_rate_rad_s: sp.yaw_rate_rad_s(),
                interventions: [iv.emergency, iv.vz_limited, iv.ledge_hold, iv.slowed],
            });
        }
        let all = [
            subs.imu.stats(),
            subs.scan.stats(),
            subs.fwd.stats(),
            subs.down.stats(),
            subs.pose.stats(),
        ];
        for (i, s) in all.iter().enumerate() {
            stats.rejected[i] = s.rejected;
            stats.received[i] = s.received;
        }
        stats
    }
}
