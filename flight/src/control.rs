//! The control loop: one thread, driven by IMU samples; it receives samples, logs them and
//! hands them to the [`Decider`] (estimator, guidance, safety), whose setpoint it sends.
//!
//! The loop sleeps on the IMU stream's iceoryx2 event, which the driver signals after each
//! sample, and decides on every fourth IMU sample (50 Hz at 200 Hz IMU). Between decisions it
//! sleeps through the samples that start none ([`ImuCadence`]): they wait in the subscriber's
//! queue and are taken in order when it wakes, shortly before the decision's own sample, on
//! whose signal it then waits. Other streams are drained at each decision and their newest
//! valid sample is used. An IMU driver that does not signal still works: when a timed-out wait
//! finds a sample anyway, the loop polls every millisecond until signals come.
//!
//! Nothing in the loop allocates or blocks: samples are copied into fixed buffers, records go to
//! the logger through a bounded channel, the setpoint goes to the streamer's watch slot. Every
//! sample the decider takes is logged with its arrival time, with one `Tick` record per
//! decision, so `flight replay` can run the same decisions again.

use crate::config::{Config, LogInputs, VisionConfig};
use crate::decision::{Arrived, Decider, Outputs, Tick};
use crate::log::{FlightLog, LogRecord, SampleRecord, SetpointRecord};
use crate::mission::{Mission, Waypoint};
use crate::safety::{Interventions, SafeSetpoint};
use crate::vocab::{Connected, SetpointSource};
use crate::vocab::{LoopEvent, LoopStats, Phase};
use mavlink_bridge::{SetpointFrame, SetpointStreamer, VelocitySetpoint};
use perception::samples::{DepthImage, ImuSample, LidarScan, SlamPose, VehicleStatus};
use perception::time::monotonic_now_ns;
use perception::transport::{
    SensorNode, SensorPublisher, SensorSubscriber, Stream, TransportError, WakeListener,
};
use policy::obs::MoverNed;
use policy::Guidance;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicU8, Ordering};
use std::sync::mpsc::Sender;
use std::sync::Arc;
use std::time::Duration;
use team_link::mates::MAX_MATES;

/// `log.inputs = "display"`: a depth image when the last logged one is this old (every third
/// image of a 30 Hz stream, 10 Hz), ns.
const DEPTH_DISPLAY_PERIOD_NS: u64 = 90_000_000;
/// Longest sleep on the IMU's event while the driver signals: the loop still looks at its stop
/// flag and the watchdog this often.
const EVENT_TIMEOUT: Duration = Duration::from_millis(20);
/// Poll period for an IMU driver that does not signal (a slow poll: 1 kHz, not 10 kHz).
const FALLBACK_POLL: Duration = Duration::from_millis(1);
/// Without IMU samples for this long, the loop decides anyway (and finds the IMU stale), ns.
const WATCHDOG_NS: u64 = 100_000_000;

/// The IMU's sample period as the loop sees it, so that it can sleep through the samples that
/// start no decision. Woken by every sample, the loop spent more on wake-ups (the kernel's
/// switch and iceoryx2's wait) than on its decisions (docs/benchmarks.md, "The onboard
/// process on the default mission").
#[derive(Debug, Default)]
struct ImuCadence {
    last_stamp_ns: Option<u64>,
    /// Mean period between sample stamps (smoothed), ns.
    period_ns: f64,
    /// Periods averaged since the last gap.
    periods: u32,
}

impl ImuCadence {
    /// Periods averaged before the loop sleeps on the estimate.
    const SETTLED: u32 = 20;
    /// Periods the loop sleeps by: 0.5-20 ms (2 kHz to 50 Hz).
    const PERIOD_NS: std::ops::RangeInclusive<f64> = 0.5e6..=20e6;

    /// Takes the stamp of the next IMU sample; a gap (or a stamp out of order) restarts it.
    fn observe(&mut self, stamp_ns: u64) {
        if let Some(last) = self.last_stamp_ns {
            let dt = stamp_ns.wrapping_sub(last) as f64;
            if Self::PERIOD_NS.contains(&dt) {
                self.period_ns = if self.periods == 0 {
                    dt
                } else {
                    self.period_ns + 0.05 * (dt - self.period_ns)
                };
                self.periods = self.periods.saturating_add(1);
            } else {
                self.periods = 0;
            }
        }
        self.last_stamp_ns = Some(stamp_ns);
    }

    /// How long the loop may sleep at `now_ns` after the sample that arrived at `arrived_ns`,
    /// with `left` samples to the next decision's and a queue of `buffer`: until a fifth of a
    /// period after the sample before the decision's, so that the decision's own sample still
    /// finds the loop waiting on its signal unless the sleep overruns by four fifths of a
    /// period. None: wake for every sample (a short queue, an unsettled or odd rate).
    fn sleep_after(
        &self,
        left: u64,
        buffer: usize,
        arrived_ns: u64,
        now_ns: u64,
    ) -> Option<Duration> {
        let p = self.period_ns;
        let ok = self.periods >= Self::SETTLED && Self::PERIOD_NS.contains(&p);
        // The samples slept through, and the decision's if the sleep overruns.
        if !ok || left < 2 || (buffer as u64) < left + 1 {
            return None;
        }
        let wake_ns = arrived_ns.saturating_add((((left - 1) as f64 + 0.2) * p) as u64);
        let d = wake_ns.checked_sub(now_ns)?;
        (d > 0).then(|| Duration::from_nanos(d))
    }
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
        Phase::from_u8(self.0.load(Ordering::Acquire))
    }
}

/// The sensor subscribers of one vehicle, and its status publisher.
pub struct Subscribers {
    imu: SensorSubscriber<ImuSample>,
    scan: SensorSubscriber<LidarScan>,
    fwd: SensorSubscriber<DepthImage>,
    down: SensorSubscriber<DepthImage>,
    up: SensorSubscriber<DepthImage>,
    pose: SensorSubscriber<SlamPose>,
    imu_wake: WakeListener,
    /// `sar/vN/status`, for ground stations; a vehicle flies without it (the reason is
    /// logged).
    status: Result<SensorPublisher<VehicleStatus>, String>,
}

impl Subscribers {
    /// `stats` with what each stream received and rejected, in [`LoopStats`]' order.
    fn stats_into(&self, mut stats: LoopStats) -> LoopStats {
        let all = [
            self.imu.stats(),
            self.scan.stats(),
            self.fwd.stats(),
            self.down.stats(),
            self.pose.stats(),
            self.up.stats(),
        ];
        for (i, s) in all.iter().enumerate() {
            stats.rejected[i] = s.rejected;
            stats.received[i] = s.received;
        }
        stats
    }

    /// Opens the six streams of vehicle `node` (the upward ranger's may have no publisher),
    /// the IMU's wake-up event, and the status publisher.
    ///
    /// # Errors
    /// [`TransportError`] if a service cannot be opened.
    pub fn open(node: &SensorNode) -> Result<Self, TransportError> {
        Ok(Self {
            imu: node.subscriber(Stream::Imu)?,
            scan: node.subscriber(Stream::Scan)?,
            fwd: node.subscriber(Stream::DepthForward)?,
            down: node.subscriber(Stream::DepthDown)?,
            up: node.subscriber(Stream::DepthUp)?,
            pose: node.subscriber(Stream::Pose)?,
            imu_wake: node.wake_listener(Stream::Imu)?,
            status: node.publisher(Stream::Status).map_err(|e| e.to_string()),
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
    /// Decisions made so far: the supervisor's sign that the loop lives.
    pub decisions: Arc<AtomicU64>,
    /// Team missions: the team-mates' states the allocation server relays.
    pub mates: Option<Arc<team_link::mates::TeamMates>>,
}

/// The status goes out on every n-th decision (10 Hz at 50 Hz).
const STATUS_EVERY: u64 = 5;

/// A team-mate not heard for this long is forgotten (the client sends at 10 Hz).
const MATE_MAX_AGE_NS: u64 = 1_000_000_000;

/// The real-time loop's outputs: the streamer, the supervisor's channel, the flight log.
struct Live<'a> {
    streamer: &'a SetpointStreamer,
    events: &'a Sender<LoopEvent>,
    log: &'a FlightLog,
    legs: Option<&'a std::sync::mpsc::Receiver<(u32, Vec<Waypoint>)>>,
    mates: Option<&'a team_link::mates::TeamMates>,
    vision: Option<&'a VisionConfig>,
    /// The vision pose waits until the setpoint is out: sending it (a datagram from this
    /// thread on a UDP link, a wake of the runtime's thread on a serial one) would otherwise
    /// delay the setpoint.
    pending_vision: Option<mavlink_bridge::VisionPose>,
    /// The last setpoint sent, body FRD, m/s (for the status).
    last_setpoint_m_s: [f32; 3],
}

impl Live<'_> {
    /// Sends the vision pose that waited for the setpoint, if any.
    fn send_pending_vision(&mut self, odometry: Option<&mavlink_bridge::OdometrySender>) {
        if let (Some(v), Some(odometry)) = (self.pending_vision.take(), odometry) {
            odometry.set(v);
        }
    }
}

impl Outputs for Live<'_> {
    fn setpoint(
        &mut self,
        now_ns: u64,
        sp: SafeSetpoint,
        source: SetpointSource,
        iv: Interventions,
    ) -> u64 {
        self.streamer.set(VelocitySetpoint {
            frame: SetpointFrame::BodyNed,
            vel_m_s: sp.vel_body_frd_m_s(),
            yaw_rate_rad_s: sp.yaw_rate_rad_s(),
        });
        let done_ns = monotonic_now_ns();
        self.last_setpoint_m_s = sp.vel_body_frd_m_s();
        self.log.log(LogRecord::Setpoint(SetpointRecord::new(
            now_ns, &sp, source, iv,
        )));
        done_ns
    }

    fn event(&mut self, e: LoopEvent) {
        let _ = self.events.send(e);
    }

    fn log(&mut self, rec: LogRecord) {
        self.log.log(rec);
    }

    fn pose_estimate(&mut self, p: &SlamPose, s: &policy::obs::EstState) {
        if let Some(v) = self.vision {
            self.pending_vision = Some(mavlink_bridge::VisionPose {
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

    fn team_mates(
        &mut self,
        tick: u64,
        now_ns: u64,
        out: &mut [MoverNed; MAX_MATES],
    ) -> Option<usize> {
        let n = self.mates?.snapshot(now_ns, MATE_MAX_AGE_NS, out);
        // Replay needs what each decision knew.
        self.log.log_sample(SampleRecord::TeamMates {
            tick,
            t_ns: now_ns,
            count: n as u8,
            mates: *out,
        });
        Some(n)
    }

    fn take_leg(&mut self, tick: u64, now_ns: u64) -> Option<(u32, Vec<Waypoint>)> {
        let (id, leg) = self.legs?.try_recv().ok()?;
        // Replay needs the leg and the decision it was taken at.
        self.log.log(LogRecord::Leg {
            tick,
            t_ns: now_ns,
            id,
            waypoints: leg.clone(),
        });
        Some((id, leg))
    }
}

impl ControlLoop {
    /// Runs until the phase is [`Phase::Finished`] or `stop` is set.
    pub fn run(self, mut subs: Subscribers) -> LoopStats {
        let mut decider = Decider::new(
            &self.config,
            self.mission,
            self.guidance,
            self.legs.is_some(),
        );
        let mut out = Live {
            streamer: &self.streamer,
            events: &self.events,
            log: &self.log,
            legs: self.legs.as_ref(),
            mates: self.mates.as_deref(),
            vision: self.odometry.is_some().then_some(&self.config.vision),
            pending_vision: None,
            last_setpoint_m_s: [0.0; 3],
        };
        if let Err(why) = &subs.status {
            self.log.log(LogRecord::Event {
                t_ns: monotonic_now_ns(),
                kind: "status",
                text: format!("no status for ground stations: {why}"),
            });
        }
        let mut last_decision_ns = monotonic_now_ns();
        let mut tick_n = 0u64;
        let all_inputs = self.config.log_inputs == LogInputs::All;
        let mut inputs = InputLog {
            all: all_inputs,
            fwd_logged_ns: 0,
            down_logged_ns: 0,
        };
        let mut waiter = Waiter {
            polling: false,
            timed_out: false,
        };
        let mut cadence = ImuCadence::default();
        // Read once: iceoryx2 takes a lock to report it.
        let imu_buffer = subs.imu.buffer_size();
        loop {
            out.send_pending_vision(self.odometry.as_deref());
            if self.stop.load(Ordering::Relaxed) || self.phase.get() == Phase::Finished {
                break;
            }
            let now = monotonic_now_ns();
            // One sample at a time, in order: each is an estimator step, and a decision
            // follows its own sample before the next is taken (as `flight replay` does).
            let imu = match subs.imu.take_oldest() {
                Some(imu) => {
                    waiter.on_sample();
                    cadence.observe(imu.header.stamp_ns);
                    let due = decider.on_imu(&imu, now);
                    // Every sample the decider takes is logged, so that a replay takes the same
                    // (`log.inputs = "display"`: only those that start a decision).
                    if all_inputs || due {
                        self.log.log(LogRecord::Imu(now, imu));
                    }
                    if !due {
                        // The next queued sample, or (none left) the wait below.
                        continue;
                    }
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
            tick_n += 1;
            self.decisions.store(tick_n, Ordering::Relaxed);
            let taken = Taken {
                pose: subs.pose.receive(),
                scan: subs.scan.receive(),
                fwd: subs.fwd.receive(),
                down: subs.down.receive(),
                up: subs.up.receive(),
            };
            let tick = Tick {
                n: tick_n,
                now_ns: now,
                phase: self.phase.get(),
                imu,
                connected: Connected {
                    imu: subs.imu.publisher_connected(),
                    scan: subs.scan.publisher_connected(),
                    pose: subs.pose.publisher_connected(),
                },
            };
            let arrived = Arrived {
                pose: taken.pose.as_ref(),
                scan: taken.scan.as_ref(),
                fwd: taken.fwd.as_ref(),
                down: taken.down.as_ref(),
                up: taken.up.as_ref(),
            };
            decider.decide(&tick, arrived, &mut out);
            if let (Ok(p), true) = (&mut subs.status, tick_n.is_multiple_of(STATUS_EVERY)) {
                // After the setpoint: whoever watches may wait, the vehicle may not. A failed
                // send is the watcher's loss only.
                let _ = p.publish(&decider.status(now, tick.phase, out.last_setpoint_m_s));
            }
            inputs.log(&self.log, &tick, taken);
            // Sleep through the samples before the next decision's (they queue; a driver
            // that does not signal is polled as before).
            if imu.is_some() && !waiter.polling {
                let left = decider.imu_until_decision();
                if let Some(d) = cadence.sleep_after(left, imu_buffer, now, monotonic_now_ns()) {
                    // The vision pose first: the autopilot's estimator fuses it by its stamp
                    // and should not wait out the sleep for it.
                    out.send_pending_vision(self.odometry.as_deref());
                    std::thread::sleep(d);
                }
            }
        }
        subs.stats_into(decider.stats)
    }
}

/// The samples a decision took besides its IMU sample.
struct Taken {
    pose: Option<SlamPose>,
    scan: Option<LidarScan>,
    fwd: Option<DepthImage>,
    down: Option<DepthImage>,
    up: Option<DepthImage>,
}

/// What a decision took, logged after its setpoint is out: `flight replay` orders by arrival
/// time, not by the order records reach the file.
struct InputLog {
    /// Every depth image (`log.inputs = "all"`), or 10 Hz of each 30 Hz stream.
    all: bool,
    fwd_logged_ns: u64,
    down_logged_ns: u64,
}

impl InputLog {
    /// Logs the decision's samples and its tick.
    fn log(&mut self, log: &FlightLog, tick: &Tick, taken: Taken) {
        let now = tick.now_ns;
        let Taken {
            pose,
            scan,
            fwd,
            down,
            up,
        } = taken;
        if let Some(p) = pose {
            log.log(LogRecord::Pose(now, p));
        }
        if let Some(s) = scan {
            log.log_sample(SampleRecord::Scan(now, s));
        }
        // Depth images are the bulk of the log: "display" keeps 10 Hz of the 30 Hz streams.
        if let Some(d) = fwd {
            if self.all || now.saturating_sub(self.fwd_logged_ns) >= DEPTH_DISPLAY_PERIOD_NS {
                self.fwd_logged_ns = now;
                log.log_sample(SampleRecord::DepthForward(now, d));
            }
        }
        if let Some(d) = down {
            if self.all || now.saturating_sub(self.down_logged_ns) >= DEPTH_DISPLAY_PERIOD_NS {
                self.down_logged_ns = now;
                log.log_sample(SampleRecord::DepthDown(now, d));
            }
        }
        // 8 x 8 zones at 15 Hz: every one.
        if let Some(d) = up {
            log.log_sample(SampleRecord::DepthUp(now, d));
        }
        log.log(LogRecord::Tick {
            n: tick.n,
            t_ns: now,
            phase: tick.phase,
            imu: tick.imu.is_some(),
            connected: tick.connected,
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settled(period_ns: u64) -> ImuCadence {
        let mut c = ImuCadence::default();
        for k in 0..=u64::from(ImuCadence::SETTLED) {
            c.observe(1_000_000_000 + k * period_ns);
        }
        c
    }

    #[test]
    fn the_loop_sleeps_to_a_fifth_of_a_period_past_the_sample_before_the_decisions() {
        // 200 Hz, a decision every fourth sample, decided 0.3 ms after its sample arrived.
        let c = settled(5_000_000);
        let d = c.sleep_after(4, 8, 0, 300_000).expect("sleeps");
        assert_eq!(d, Duration::from_nanos(16_000_000 - 300_000));
        // 400 Hz: the same share of the shorter period.
        let d = settled(2_500_000).sleep_after(4, 8, 0, 0).expect("sleeps");
        assert_eq!(d, Duration::from_nanos(8_000_000));
        // A decision that took past the wake-up: no sleep.
        assert_eq!(c.sleep_after(4, 8, 0, 17_000_000), None);
    }

    #[test]
    fn it_wakes_for_every_sample_on_a_short_queue_an_unsettled_rate_or_a_gap() {
        let c = settled(5_000_000);
        // iceoryx2's default queue of 2 (a driver's service): the samples would overwrite.
        assert_eq!(c.sleep_after(4, 2, 0, 0), None);
        assert_eq!(c.sleep_after(4, 4, 0, 0), None);
        // One sample to go: nothing to sleep through.
        assert_eq!(c.sleep_after(1, 8, 0, 0), None);
        // Too few periods seen.
        let mut young = ImuCadence::default();
        for k in 0..5 {
            young.observe(k * 5_000_000);
        }
        assert_eq!(young.sleep_after(4, 8, 0, 0), None);
        // A gap of half a second restarts the estimate.
        let mut gap = settled(5_000_000);
        let last = gap.last_stamp_ns.expect("stamp");
        gap.observe(last + 500_000_000);
        assert_eq!(gap.sleep_after(4, 8, 0, 0), None);
        // A stamp that goes back restarts it too.
        let mut back = settled(5_000_000);
        back.observe(1);
        assert_eq!(back.sleep_after(4, 8, 0, 0), None);
    }
}
