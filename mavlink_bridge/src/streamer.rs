//! Fixed-rate offboard setpoint streaming with a watchdog.
//!
//! PX4 leaves OFFBOARD when setpoints stop; a stalled producer must therefore never silence
//! the stream. If no fresh command arrives within the watchdog period, the streamer sends a
//! hover (zero velocity, zero yaw rate) and reports the stall.

use crate::px4::Px4Mode;
use crate::vehicle::{CommandError, Vehicle};
use mavlink::dialects::common::*;
use std::time::Duration;
use tokio::sync::watch;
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

/// Handle to a running setpoint stream.
#[derive(Debug)]
pub struct SetpointStreamer {
    command: watch::Sender<Option<(Instant, VelocitySetpoint)>>,
    status: watch::Receiver<StreamerStatus>,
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
        // No command yet means hover without a stall: the producer has not started.
        let (cmd_tx, cmd_rx) = watch::channel(None);
        let (status_tx, status_rx) = watch::channel(StreamerStatus::default());
        let link = vehicle.link().clone();
        let vehicle = vehicle.clone();
        let task = tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / rate_hz));
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
            let started = Instant::now();
            let mut cmd_rx = cmd_rx;
            loop {
                // Send at the fixed rate, and at once when a fresh command arrives, so the
                // latency from decision to wire is not a tick period.
                let now = tokio::select! {
                    t = tick.tick() => t,
                    changed = cmd_rx.changed() => {
                        if changed.is_err() {
                            return;
                        }
                        tick.reset();
                        Instant::now()
                    }
                };
                let latest = *cmd_rx.borrow_and_update();
                let (stale, sp) = match latest {
                    None => (false, VelocitySetpoint::HOVER),
                    Some((at, _)) if now.saturating_duration_since(at) > watchdog => {
                        (true, VelocitySetpoint::HOVER)
                    }
                    Some((_, sp)) => (false, sp),
                };
                let msg = setpoint_message(
                    &sp,
                    vehicle.target_system(),
                    now.duration_since(started).as_millis() as u32,
                );
                if link.send(msg).await.is_err() {
                    return;
                }
                status_tx.send_modify(|s| {
                    s.sent += 1;
                    s.since.get_or_insert(started);
                    if stale {
                        s.hovers += 1;
                        if !s.stalled {
                            s.stalls += 1;
                        }
                    }
                    s.stalled = stale;
                });
            }
        });
        Self {
            command: cmd_tx,
            status: status_rx,
            task,
        }
    }

    /// Replaces the command being streamed; returns false and keeps the old one for a
    /// non-finite command (which keeps ageing, so the watchdog still takes over).
    pub fn set(&self, sp: VelocitySetpoint) -> bool {
        if !sp.is_finite() {
            return false;
        }
        self.command.send_replace(Some((Instant::now(), sp)));
        true
    }

    /// What the streamer has done so far.
    pub fn status(&self) -> StreamerStatus {
        *self.status.borrow()
    }

    /// Stops streaming (PX4 will take its offboard-loss failsafe).
    pub fn stop(self) {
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
