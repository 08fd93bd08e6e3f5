//! Fixed-rate offboard setpoint streaming with a watchdog.
//!
//! PX4 leaves OFFBOARD when setpoints stop; a stalled producer must therefore never silence
//! the stream. If no fresh command arrives within the watchdog period, the streamer sends a
//! hover (zero velocity, zero yaw rate) and reports the stall.

use crate::link::DirectSender;
use crate::px4::Px4Mode;
use crate::vehicle::{CommandError, Vehicle};
use mavlink::dialects::common::*;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, AtomicU8, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::Duration;
use tokio::sync::Notify;
use tokio::time::Instant;

/// Frame of a velocity setpoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SetpointFrame {
    /// Local NED: north, east, down.
    LocalNed,
    /// Heading-aligned body frame: forward, right, down (PX4's BODY_NED for velocities).
    BodyNed,
}

/// A velocity and yaw-rate command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VelocitySetpoint {
    /// Frame of `vel_m_s`.
    pub frame: SetpointFrame,
    /// Velocity, m/s, in `frame`.
    pub vel_m_s: [f32; 3],
    /// Yaw rate, rad/s (positive clockwise seen from above).
    pub yaw_rate_rad_s: f32,
}

/// The SET_POSITION_TARGET_LOCAL_NED that carries `sp` (velocity and yaw rate, positions
/// ignored) to `target_system`; what the streamer sends, and what lockstep users send too.
pub fn setpoint_message(sp: &VelocitySetpoint, target_system: u8, time_boot_ms: u32) -> MavMessage {
    let frame = match sp.frame {
        SetpointFrame::LocalNed => MavFrame::MAV_FRAME_LOCAL_NED,
        #[allow(deprecated)] // PX4 accepts BODY_NED (8) for velocity setpoints.
        SetpointFrame::BodyNed => MavFrame::MAV_FRAME_BODY_NED,
    };
    MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
        time_boot_ms,
        vx: sp.vel_m_s[0],
        vy: sp.vel_m_s[1],
        vz: sp.vel_m_s[2],
        yaw_rate: sp.yaw_rate_rad_s,
        type_mask: PositionTargetTypemask::from_bits_truncate(VELOCITY_YAW_RATE_MASK),
        target_system,
        target_component: 1,
        coordinate_frame: frame,
        ..Default::default()
    })
}

impl VelocitySetpoint {
    /// Zero velocity and yaw rate: hover in place.
    pub const HOVER: Self = Self {
        frame: SetpointFrame::LocalNed,
        vel_m_s: [0.0; 3],
        yaw_rate_rad_s: 0.0,
    };

    fn is_finite(&self) -> bool {
        self.vel_m_s.iter().all(|v| v.is_finite()) && self.yaw_rate_rad_s.is_finite()
    }
}

/// Velocity + yaw rate: ignore position (1|2|4), acceleration (64|128|256) and yaw (1024).
const VELOCITY_YAW_RATE_MASK: u16 = 0x05C7;

/// What the streamer has done so far.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StreamerStatus {
    /// Setpoints sent.
    pub sent: u64,
    /// Of those, hovers sent because the producer stalled.
    pub hovers: u64,
    /// True while the producer is stalled.
    pub stalled: bool,
    /// Number of stalls so far.
    pub stalls: u64,
    /// Time streaming started.
    pub since: Option<Instant>,
}

/// The latest command, written by the producer and read by the streaming task without a lock:
/// a sequence lock over atomics (odd sequence while a write is under way).
#[derive(Debug, Default)]
struct CommandSlot {
    seq: AtomicU32,
    /// 0: no command yet; 1: local NED; 2: body.
    frame: AtomicU8,
    vel_m_s: [AtomicU32; 3],
    yaw_rate_rad_s: AtomicU32,
    /// When the command was set, ns since the streamer started.
    at_ns: AtomicU64,
}

impl CommandSlot {
    fn write(&self, sp: &VelocitySetpoint, at_ns: u64) {
        // Writers take the odd sequence in turn (only one producer in practice).
        let mut s = self.seq.load(Ordering::Relaxed);
        loop {
            if s.is_multiple_of(2) {
                match self.seq.compare_exchange_weak(
                    s,
                    s.wrapping_add(1),
                    Ordering::Acquire,
                    Ordering::Relaxed,
                ) {
                    // The odd sequence must be visible before any of the data stores.
                    Ok(_) => {
                        std::sync::atomic::fence(Ordering::Release);
                        break;
                    }
                    Err(now) => s = now,
                }
            } else {
                std::hint::spin_loop();
                s = self.seq.load(Ordering::Relaxed);
            }
        }
        let frame = match sp.frame {
            SetpointFrame::LocalNed => 1,
            SetpointFrame::BodyNed => 2,
        };
        self.frame.store(frame, Ordering::Relaxed);
        for (a, v) in self.vel_m_s.iter().zip(sp.vel_m_s) {
            a.store(v.to_bits(), Ordering::Relaxed);
        }
        self.yaw_rate_rad_s
            .store(sp.yaw_rate_rad_s.to_bits(), Ordering::Relaxed);
        self.at_ns.store(at_ns, Ordering::Relaxed);
        self.seq.store(s.wrapping_add(2), Ordering::Release);
    }

    fn read(&self) -> Option<(u64, VelocitySetpoint)> {
        loop {
            let s = self.seq.load(Ordering::Acquire);
            if s % 2 == 1 {
                std::hint::spin_loop();
                continue;
            }
            let frame = self.frame.load(Ordering::Relaxed);
            let vel = self
                .vel_m_s
                .each_ref()
                .map(|a| f32::from_bits(a.load(Ordering::Relaxed)));
            let yaw = f32::from_bits(self.yaw_rate_rad_s.load(Ordering::Relaxed));
            let at = self.at_ns.load(Ordering::Relaxed);
            std::sync::atomic::fence(Ordering::Acquire);
            if self.seq.load(Ordering::Relaxed) != s {
                continue;
            }
            let frame = match frame {
                1 => SetpointFrame::LocalNed,
                2 => SetpointFrame::BodyNed,
                _ => return None,
            };
            return Some((
                at,
                VelocitySetpoint {
                    frame,
                    vel_m_s: vel,
                    yaw_rate_rad_s: yaw,
                },
            ));
        }
    }
}

/// State shared by the producer's [`SetpointStreamer::set`] and the streaming task.
#[derive(Debug)]
struct Shared {
    command: CommandSlot,
    started: std::time::Instant,
    /// The vehicle's system id as the task last read it (0 before its first HEARTBEAT).
    target_system: AtomicU8,
    /// When the last setpoint went out, ns since start (u64::MAX: never).
    last_sent_ns: AtomicU64,
    sent: AtomicU64,
    hovers: AtomicU64,
    stalls: AtomicU64,
    stalled: AtomicBool,
    since: OnceLock<Instant>,
}

impl Shared {
    fn now_ns(&self) -> u64 {
        self.started.elapsed().as_nanos() as u64
    }

    fn message(&self, sp: &VelocitySetpoint, now_ns: u64) -> MavMessage {
        setpoint_message(
            sp,
            self.target_system.load(Ordering::Relaxed),
            (now_ns / 1_000_000) as u32,
        )
    }

    fn count_sent(&self, now_ns: u64, stale: bool) {
        self.last_sent_ns.store(now_ns, Ordering::Relaxed);
        self.sent.fetch_add(1, Ordering::Relaxed);
        self.since.get_or_init(Instant::now);
        if stale {
            self.hovers.fetch_add(1, Ordering::Relaxed);
            if !self.stalled.swap(true, Ordering::Relaxed) {
                self.stalls.fetch_add(1, Ordering::Relaxed);
            }
        } else {
            self.stalled.store(false, Ordering::Relaxed);
        }
    }
}

/// Periods between the task's looks while the producer sends directly (UDP links).
const LOOK_PERIODS: u32 = 4;

/// Handle to a running setpoint stream.
///
/// On a UDP link, [`SetpointStreamer::set`] sends the new setpoint from the caller's thread at
/// once, and the task only fills the gaps at the fixed rate (and sends hovers when the
/// producer stalls). On a serial link, `set` wakes the task, which sends.
#[derive(Debug)]
pub struct SetpointStreamer {
    shared: Arc<Shared>,
    direct: Option<Arc<DirectSender>>,
    wake: Arc<Notify>,
    task: tokio::task::JoinHandle<()>,
}

impl SetpointStreamer {
    /// Starts streaming hover setpoints to `vehicle` at `rate_hz` (PX4 wants >= 2 Hz; 50 Hz
    /// is the default); a command older than `watchdog` is replaced by a hover.
    pub fn start(vehicle: &Vehicle, rate_hz: f64, watchdog: Duration) -> Self {
        let rate_hz = if rate_hz.is_finite() {
            rate_hz.clamp(2.0, 500.0)
        } else {
            50.0
        };
        let period = Duration::from_secs_f64(1.0 / rate_hz);
        let shared = Arc::new(Shared {
            command: CommandSlot::default(),
            started: std::time::Instant::now(),
            target_system: AtomicU8::new(vehicle.target_system()),
            last_sent_ns: AtomicU64::new(u64::MAX),
            sent: AtomicU64::new(0),
            hovers: AtomicU64::new(0),
            stalls: AtomicU64::new(0),
            stalled: AtomicBool::new(false),
            since: OnceLock::new(),
        });
        let direct = vehicle.link().direct();
        let wake = Arc::new(Notify::new());
        let link = vehicle.link().clone();
        let vehicle = vehicle.clone();
        let task_shared = shared.clone();
        let task_wake = wake.clone();
        let task = tokio::spawn(async move {
            let shared = task_shared;
            let period_ns = period.as_nanos() as u64;
            let watchdog_ns = watchdog.as_nanos() as u64;
            let mut next = tokio::time::Instant::now() + period;
            loop {
                // Send at the fixed rate, and at once when woken for a fresh command (serial
                // links), so the latency from decision to wire is not a tick period.
                tokio::select! {
                    _ = tokio::time::sleep_until(next) => {}
                    _ = task_wake.notified() => {}
                }
                next = tokio::time::Instant::now() + period;
                shared
                    .target_system
                    .store(vehicle.target_system(), Ordering::Relaxed);
                let now_ns = shared.now_ns();
                // A setpoint sent within the period (directly, by the producer) stands for
                // this tick: the stream keeps its rate rather than doubling it. While the
                // producer sends, look again only every few periods: each look wakes the
                // runtime's thread, and a producer that stops leaves a gap of at most
                // `LOOK_PERIODS` periods before the stream is filled again (PX4 leaves
                // OFFBOARD after COM_OF_LOSS_T, 1 s).
                let last = shared.last_sent_ns.load(Ordering::Relaxed);
                if last != u64::MAX && now_ns.saturating_sub(last) < period_ns * 9 / 10 {
                    next = tokio::time::Instant::now() + period * LOOK_PERIODS;
                    continue;
                }
                let (stale, sp) = match shared.command.read() {
                    None => (false, VelocitySetpoint::HOVER),
                    Some((at, _)) if now_ns.saturating_sub(at) > watchdog_ns => {
                        (true, VelocitySetpoint::HOVER)
                    }
                    Some((_, sp)) => (false, sp),
                };
                if link.send(shared.message(&sp, now_ns)).await.is_err() {
                    return;
                }
                shared.count_sent(now_ns, stale);
            }
        });
        Self {
            shared,
            direct,
            wake,
            task,
        }
    }

    /// Replaces the command being streamed and sends it now; returns false and keeps the old
    /// one for a non-finite command (which keeps ageing, so the watchdog still takes over).
    pub fn set(&self, sp: VelocitySetpoint) -> bool {
        if !sp.is_finite() {
            return false;
        }
        let now_ns = self.shared.now_ns();
        self.shared.command.write(&sp, now_ns);
        match &self.direct {
            Some(direct) => {
                // Nothing to send to yet (no first datagram from a udpin peer): the task's
                // ticks keep trying.
                if direct.send(&self.shared.message(&sp, now_ns)) {
                    self.shared.count_sent(now_ns, false);
                }
            }
            None => self.wake.notify_one(),
        }
        true
    }

    /// What the streamer has done so far.
    pub fn status(&self) -> StreamerStatus {
        let s = &self.shared;
        StreamerStatus {
            sent: s.sent.load(Ordering::Relaxed),
            hovers: s.hovers.load(Ordering::Relaxed),
            stalled: s.stalled.load(Ordering::Relaxed),
            stalls: s.stalls.load(Ordering::Relaxed),
            since: s.since.get().copied(),
        }
    }

    /// Stops streaming (PX4 will take its offboard-loss failsafe).
    pub fn stop(self) {
        drop(self);
    }
}

impl Drop for SetpointStreamer {
    /// The stream ends with its handle, so that a producer that goes away leaves PX4 to its
    /// offboard-loss failsafe instead of hovering it for ever.
    fn drop(&mut self) {
        self.task.abort();
    }
}

impl Vehicle {
    /// Switches to OFFBOARD the way PX4 requires: waits until `streamer` has streamed for
    /// `pre_stream`, then sets the mode and confirms it from HEARTBEAT.
    ///
    /// # Errors
    /// As [`Vehicle::set_mode`].
    pub async fn start_offboard(
        &self,
        streamer: &SetpointStreamer,
        pre_stream: Duration,
    ) -> Result<(), CommandError> {
        let since = loop {
            if let Some(since) = streamer.status().since {
                break since;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        };
        let ready_at = since + pre_stream;
        tokio::time::sleep_until(ready_at).await;
        self.set_mode(Px4Mode::Offboard).await
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codec::{decode_datagram, DecodeStats};
    use crate::BridgeConfig;

    /// Receives datagrams until one carries a setpoint; returns its sequence and velocity.
    fn recv_setpoint(px4: &std::net::UdpSocket) -> Option<(u8, [f32; 3])> {
        let mut buf = [0u8; 512];
        loop {
            let n = px4.recv(&mut buf).ok()?;
            let mut got = None;
            decode_datagram(&buf[..n], &mut DecodeStats::default(), |f| {
                if let MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) = &f.msg {
                    got = Some((f.header.sequence, [d.vx, d.vy, d.vz]));
                }
            });
            if got.is_some() {
                return got;
            }
        }
    }

    #[tokio::test(flavor = "current_thread")]
    async fn set_sends_from_the_callers_thread_and_shares_the_sequence() {
        let px4 = std::net::UdpSocket::bind("127.0.0.1:0").expect("bind");
        px4.set_read_timeout(Some(Duration::from_secs(2)))
            .expect("timeout");
        let addr = px4.local_addr().expect("addr");
        let v = Vehicle::connect(&format!("udpout:{addr}"), BridgeConfig::default())
            .await
            .expect("link");
        let s = SetpointStreamer::start(&v, 50.0, Duration::from_millis(500));
        // Let the task stream a few hovers.
        tokio::time::sleep(Duration::from_millis(100)).await;
        px4.set_nonblocking(true).expect("nb");
        let mut last_seq = None;
        while let Some((seq, _)) = recv_setpoint(&px4) {
            last_seq = Some(seq);
        }
        let last_seq = last_seq.expect("the task streamed hovers");
        px4.set_nonblocking(false).expect("blocking");
        // No await between set and recv: on a current-thread runtime the task cannot run, so
        // the datagram can only have come from set() itself.
        assert!(s.set(VelocitySetpoint {
            frame: SetpointFrame::BodyNed,
            vel_m_s: [1.5, -0.5, 0.25],
            yaw_rate_rad_s: 0.1,
        }));
        let (seq, vel) = recv_setpoint(&px4).expect("direct setpoint");
        assert_eq!(vel, [1.5, -0.5, 0.25]);
        assert_eq!(
            seq,
            last_seq.wrapping_add(1),
            "one sequence for task and direct sends"
        );
        // A non-finite command is refused and nothing is sent for it.
        assert!(!s.set(VelocitySetpoint {
            vel_m_s: [f32::NAN, 0.0, 0.0],
            ..VelocitySetpoint::HOVER
        }));
        // The task keeps streaming the last good command, then hovers once it is stale.
        tokio::time::sleep(Duration::from_millis(100)).await;
        px4.set_nonblocking(true).expect("nb");
        let (_, vel) = recv_setpoint(&px4).expect("resend");
        assert_eq!(vel, [1.5, -0.5, 0.25]);
        tokio::time::sleep(Duration::from_millis(700)).await;
        let mut newest = None;
        while let Some((_, vel)) = recv_setpoint(&px4) {
            newest = Some(vel);
        }
        assert_eq!(newest, Some([0.0; 3]), "stale command replaced by a hover");
        let st = s.status();
        assert!(st.stalled && st.stalls == 1 && st.hovers > 0, "{st:?}");
        s.stop();
    }

    #[test]
    fn command_slot_reads_what_was_written() {
        let slot = CommandSlot::default();
        assert!(slot.read().is_none(), "no command yet");
        let sp = VelocitySetpoint {
            frame: SetpointFrame::LocalNed,
            vel_m_s: [0.5, 2.0, -1.0],
            yaw_rate_rad_s: -0.3,
        };
        slot.write(&sp, 42);
        assert_eq!(slot.read(), Some((42, sp)));
    }
}
