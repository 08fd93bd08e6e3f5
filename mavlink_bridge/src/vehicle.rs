//! A connection to one PX4 vehicle: state from telemetry, commands with ACK, mode helpers.

use crate::link::{Link, LinkError};
use crate::px4::Px4Mode;
use mavlink::dialects::common::*;
use std::time::Duration;
use tokio::sync::{broadcast, watch};
use tokio::time::Instant;

/// MAV_COMP_ID_ONBOARD_COMPUTER.
pub const ONBOARD_COMPUTER_COMPONENT: u8 = 191;
/// MAV_COMP_ID_AUTOPILOT1.
const AUTOPILOT_COMPONENT: u8 = 1;

/// How the bridge identifies itself and how patient it is.
#[derive(Debug, Clone)]
pub struct BridgeConfig {
    /// Our MAVLink system id (a companion shares its vehicle's id on a real drone).
    pub system_id: u8,
    /// Our component id.
    pub component_id: u8,
    /// Time to wait for one COMMAND_ACK.
    pub ack_timeout: Duration,
    /// Sends of a command before giving up.
    pub command_attempts: u32,
    /// Without a HEARTBEAT for this long, the link counts as lost.
    pub link_timeout: Duration,
    /// Time for HEARTBEAT to confirm a mode change.
    pub mode_confirm_timeout: Duration,
    /// MAVLink 2 signing of the link to the autopilot (README "Signing"): sign what is sent,
    /// refuse what is not signed with this key. None: unsigned, everything accepted.
    pub signing_key: Option<crate::signing::SigningKey>,
}

impl Default for BridgeConfig {
    fn default() -> Self {
        Self {
            system_id: 1,
            component_id: ONBOARD_COMPUTER_COMPONENT,
            ack_timeout: Duration::from_millis(500),
            command_attempts: 3,
            link_timeout: Duration::from_secs(3),
            mode_confirm_timeout: Duration::from_secs(3),
            signing_key: None,
        }
    }
}

/// What the bridge knows about the vehicle, from its telemetry.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct VehicleState {
    /// A HEARTBEAT arrived within the link timeout.
    pub link_alive: bool,
    /// The vehicle's system id, from its first autopilot HEARTBEAT.
    pub system_id: Option<u8>,
    /// Armed, from HEARTBEAT base_mode.
    pub armed: bool,
    /// Flight mode from HEARTBEAT (None for modes PX4 does not define).
    pub mode: Option<Px4Mode>,
    /// Landed state from EXTENDED_SYS_STATE.
    pub landed: Option<MavLandedState>,
    /// Position, local NED, metres.
    pub pos_ned_m: Option<[f32; 3]>,
    /// Velocity, local NED, m/s.
    pub vel_ned_m_s: Option<[f32; 3]>,
    /// Roll, pitch, yaw, radians.
    pub attitude_rad: Option<[f32; 3]>,
    /// Home position, local NED, metres.
    pub home_ned_m: Option<[f32; 3]>,
    /// SYS_STATUS says the pre-arm checks pass (PX4 takes a few seconds after boot).
    pub armable: bool,
    /// HEARTBEATs received.
    pub heartbeats: u64,
    /// The last STATUSTEXT received.
    pub last_statustext: Option<String>,
}

/// A parameter name as MAVLink's 16-byte, NUL-padded `param_id` (longer names are cut).
fn param_id(name: &str) -> [u8; 16] {
    let mut id = [0u8; 16];
    let n = name.len().min(16);
    id[..n].copy_from_slice(&name.as_bytes()[..n]);
    id
}

/// A PARAM_VALUE's value by its declared type: integers travel byte-wise in the float.
pub fn decode_param(value: f32, ty: MavParamType) -> f64 {
    match ty {
        MavParamType::MAV_PARAM_TYPE_INT32
        | MavParamType::MAV_PARAM_TYPE_UINT32
        | MavParamType::MAV_PARAM_TYPE_INT16
        | MavParamType::MAV_PARAM_TYPE_UINT16
        | MavParamType::MAV_PARAM_TYPE_INT8
        | MavParamType::MAV_PARAM_TYPE_UINT8 => f64::from(i32::from_le_bytes(value.to_le_bytes())),
        _ => f64::from(value),
    }
}

/// Why a command did not succeed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum CommandError {
    /// The vehicle answered with a result other than ACCEPTED.
    #[error("{command:?} denied: {result:?}")]
    Denied {
        /// The command.
        command: MavCmd,
        /// The vehicle's answer.
        result: MavResult,
    },
    /// No answer after every attempt.
    #[error("{command:?} timed out after {attempts} attempts")]
    TimedOut {
        /// The command.
        command: MavCmd,
        /// Attempts made.
        attempts: u32,
    },
    /// The link is down or closed.
    #[error("link lost")]
    LinkLost,
    /// The vehicle accepted a mode change but HEARTBEAT never showed it.
    #[error("mode {0} not confirmed by HEARTBEAT")]
    ModeNotConfirmed(&'static str),
    /// A condition waited for did not come in time.
    #[error("timed out waiting for {0}")]
    WaitTimedOut(&'static str),
    /// A parameter write was not echoed back.
    #[error("parameter {0} not confirmed")]
    ParamNotConfirmed(String),
}

impl From<LinkError> for CommandError {
    fn from(_: LinkError) -> Self {
        CommandError::LinkLost
    }
}

/// A connection to one vehicle.
#[derive(Debug, Clone)]
pub struct Vehicle {
    link: Link,
    config: BridgeConfig,
    state: watch::Receiver<VehicleState>,
}

/// The text of a STATUSTEXT, up to its first NUL.
pub fn statustext(s: &STATUSTEXT_DATA) -> String {
    let bytes: &[u8] = &s.text[..];
    let end = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
    String::from_utf8_lossy(&bytes[..end]).into_owned()
}

fn apply(state: &mut VehicleState, msg: &MavMessage, from_system: u8, from_component: u8) {
    match msg {
        MavMessage::HEARTBEAT(h) => {
            if from_component != AUTOPILOT_COMPONENT
                || h.autopilot == MavAutopilot::MAV_AUTOPILOT_INVALID
            {
                return;
            }
            state.system_id.get_or_insert(from_system);
            state.link_alive = true;
            state.heartbeats += 1;
            state.armed = h
                .base_mode
                .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
            state.mode = Px4Mode::from_custom_mode(h.custom_mode);
        }
        MavMessage::EXTENDED_SYS_STATE(e) => state.landed = Some(e.landed_state),
        MavMessage::SYS_STATUS(s) if from_component == AUTOPILOT_COMPONENT => {
            state.armable = s
                .onboard_control_sensors_health
                .contains(MavSysStatusSensor::MAV_SYS_STATUS_PREARM_CHECK);
        }
        MavMessage::LOCAL_POSITION_NED(p) => {
            state.pos_ned_m = Some([p.x, p.y, p.z]);
            state.vel_ned_m_s = Some([p.vx, p.vy, p.vz]);
        }
        MavMessage::ATTITUDE(a) => state.attitude_rad = Some([a.roll, a.pitch, a.yaw]),
        MavMessage::HOME_POSITION(h) => state.home_ned_m = Some([h.x, h.y, h.z]),
        MavMessage::STATUSTEXT(s) => state.last_statustext = Some(statustext(s)),
        _ => {}
    }
}

impl Vehicle {
    /// Opens a link by URL, starts the 1 Hz HEARTBEAT and the state tracker.
    ///
    /// # Errors
    /// [`LinkError`] when the URL is bad or the socket cannot be opened.
    pub async fn connect(url: &str, config: BridgeConfig) -> Result<Self, LinkError> {
        let link = Link::open_signed(
            url,
            config.system_id,
            config.component_id,
            config.signing_key.clone(),
        )
        .await?;
        let (state_tx, state_rx) = watch::channel(VehicleState::default());
        let mut frames = link.subscribe();
        let timeout = config.link_timeout;
        // State tracker: applies telemetry and ages the link.
        tokio::spawn(async move {
            let mut last_heartbeat: Option<Instant> = None;
            let mut check = tokio::time::interval(Duration::from_millis(100));
            loop {
                tokio::select! {
                    f = frames.recv() => match f {
                        Ok(f) => {
                            let sys = f.header.system_id as u8;
                            let known = state_tx.borrow().system_id;
                            if known.is_some_and(|k| k != sys) {
                                continue;
                            }
                            if matches!(f.msg, MavMessage::HEARTBEAT(_)) && f.header.component_id == AUTOPILOT_COMPONENT {
                                last_heartbeat = Some(Instant::now());
                            }
                            state_tx.send_modify(|s| apply(s, &f.msg, sys, f.header.component_id));
                        }
                        Err(broadcast::error::RecvError::Lagged(_)) => {}
                        Err(broadcast::error::RecvError::Closed) => return,
                    },
                    _ = check.tick() => {
                        let alive = last_heartbeat.is_some_and(|t| t.elapsed() < timeout);
                        if state_tx.borrow().link_alive != alive {
                            state_tx.send_modify(|s| s.link_alive = alive);
                        }
                    }
                }
            }
        });
        let hb_link = link.clone();
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_secs(1));
            loop {
                tick.tick().await;
                let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                    custom_mode: 0,
                    mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
                    autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
                    base_mode: MavModeFlag::empty(),
                    system_status: MavState::MAV_STATE_ACTIVE,
                    mavlink_version: 3,
                });
                if hb_link.send(hb).await.is_err() {
                    return;
                }
            }
        });
        Ok(Self {
            link,
            config,
            state: state_rx,
        })
    }

    /// The latest vehicle state.
    pub fn state(&self) -> VehicleState {
        self.state.borrow().clone()
    }

    /// A receiver that sees every state update.
    pub fn watch_state(&self) -> watch::Receiver<VehicleState> {
        self.state.clone()
    }

    /// The underlying link (for raw messages and counters).
    pub fn link(&self) -> &Link {
        &self.link
    }

    /// The vehicle's system id, or 0 (broadcast) before its first HEARTBEAT.
    pub fn target_system(&self) -> u8 {
        self.state.borrow().system_id.unwrap_or(0)
    }

    /// Waits until `pred` holds for the state, or `timeout` passes.
    ///
    /// # Errors
    /// [`CommandError::WaitTimedOut`] with `what`.
    pub async fn wait_for(
        &self,
        what: &'static str,
        timeout: Duration,
        mut pred: impl FnMut(&VehicleState) -> bool,
    ) -> Result<VehicleState, CommandError> {
        let mut rx = self.state.clone();
        let fut = async {
            loop {
                {
                    let s = rx.borrow_and_update();
                    if pred(&s) {
                        return Ok(s.clone());
                    }
                }
                if rx.changed().await.is_err() {
                    return Err(CommandError::LinkLost);
                }
            }
        };
        tokio::time::timeout(timeout, fut)
            .await
            .map_err(|_| CommandError::WaitTimedOut(what))?
    }

    /// Waits for the vehicle's first HEARTBEAT and its local position.
    ///
    /// # Errors
    /// [`CommandError::WaitTimedOut`].
    pub async fn wait_connected(&self, timeout: Duration) -> Result<VehicleState, CommandError> {
        self.wait_for("connection", timeout, |s| {
            s.link_alive && s.pos_ned_m.is_some()
        })
        .await
    }

    /// Waits until connected and the pre-arm checks pass: PX4 reports them failing for a few
    /// seconds after boot and refuses to arm meanwhile.
    ///
    /// # Errors
    /// [`CommandError::WaitTimedOut`].
    pub async fn wait_armable(&self, timeout: Duration) -> Result<VehicleState, CommandError> {
        self.wait_for("pre-arm checks", timeout, |s| {
            s.link_alive && s.pos_ned_m.is_some() && s.armable
        })
        .await
    }

    /// Asks for message `msg_id` every `interval` on this link (MAV_CMD_SET_MESSAGE_INTERVAL);
    /// `None` stops it.
    ///
    /// # Errors
    /// As [`Vehicle::command`].
    pub async fn set_message_interval(
        &self,
        msg_id: u32,
        interval: Option<Duration>,
    ) -> Result<(), CommandError> {
        let us = interval.map_or(-1.0, |d| d.as_micros() as f32);
        self.command(
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            [msg_id as f32, us, 0.0, 0.0, 0.0, 0.0, 0.0],
        )
        .await
    }

    /// Sends COMMAND_LONG and waits for its COMMAND_ACK, retrying on silence.
    ///
    /// # Errors
    /// [`CommandError::Denied`] with the vehicle's result, [`CommandError::TimedOut`] after
    /// every attempt, [`CommandError::LinkLost`] when the link is closed.
    pub async fn command(&self, command: MavCmd, params: [f32; 7]) -> Result<(), CommandError> {
        let mut frames = self.link.subscribe();
        let target = self.target_system();
        for attempt in 0..self.config.command_attempts {
            let msg = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                param1: params[0],
                param2: params[1],
                param3: params[2],
                param4: params[3],
                param5: params[4],
                param6: params[5],
                param7: params[6],
                command,
                target_system: target,
                target_component: AUTOPILOT_COMPONENT,
                confirmation: attempt.min(255) as u8,
            });
            self.link.send(msg).await?;
            let deadline = Instant::now() + self.config.ack_timeout;
            loop {
                let remaining = deadline.saturating_duration_since(Instant::now());
                let got = tokio::time::timeout(remaining, frames.recv()).await;
                let frame = match got {
                    Err(_) => break, // this attempt timed out
                    Ok(Err(broadcast::error::RecvError::Lagged(_))) => continue,
                    Ok(Err(broadcast::error::RecvError::Closed)) => {
                        return Err(CommandError::LinkLost)
                    }
                    Ok(Ok(f)) => f,
                };
                if let MavMessage::COMMAND_ACK(ack) = &frame.msg {
                    if ack.command != command {
                        continue;
                    }
                    match ack.result {
                        MavResult::MAV_RESULT_ACCEPTED => return Ok(()),
                        MavResult::MAV_RESULT_IN_PROGRESS => continue,
                        result => return Err(CommandError::Denied { command, result }),
                    }
                }
            }
        }
        Err(CommandError::TimedOut {
            command,
            attempts: self.config.command_attempts,
        })
    }

    /// Arms.
    ///
    /// # Errors
    /// As [`Vehicle::command`].
    pub async fn arm(&self) -> Result<(), CommandError> {
        self.command(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        )
        .await
    }

    /// Disarms (refused by PX4 in the air).
    ///
    /// # Errors
    /// As [`Vehicle::command`].
    pub async fn disarm(&self) -> Result<(), CommandError> {
        self.command(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, [0.0; 7])
            .await
    }

    /// Switches mode with MAV_CMD_DO_SET_MODE and waits until HEARTBEAT shows it.
    ///
    /// # Errors
    /// As [`Vehicle::command`], or [`CommandError::ModeNotConfirmed`].
    pub async fn set_mode(&self, mode: Px4Mode) -> Result<(), CommandError> {
        let (main, sub) = mode.main_sub();
        let mut base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits();
        if self.state().armed {
            base |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED.bits();
        }
        // PX4 v1.16 answers DO_SET_MODE twice: ACCEPTED at once, then the commander's own
        // result, which may refuse (measured: OFFBOARD without setpoints gives ACCEPTED, then
        // TEMPORARILY_REJECTED). Listen from before the send so the second one is not missed.
        let mut frames = self.link.subscribe();
        self.command(
            MavCmd::MAV_CMD_DO_SET_MODE,
            [
                f32::from(base),
                f32::from(main),
                f32::from(sub),
                0.0,
                0.0,
                0.0,
                0.0,
            ],
        )
        .await?;
        let refused = async {
            loop {
                match frames.recv().await {
                    Ok(f) => {
                        if let MavMessage::COMMAND_ACK(a) = &f.msg {
                            if a.command == MavCmd::MAV_CMD_DO_SET_MODE
                                && !matches!(
                                    a.result,
                                    MavResult::MAV_RESULT_ACCEPTED
                                        | MavResult::MAV_RESULT_IN_PROGRESS
                                )
                            {
                                return a.result;
                            }
                        }
                    }
                    Err(broadcast::error::RecvError::Lagged(_)) => continue,
                    // The link closed: let the mode wait report it.
                    Err(broadcast::error::RecvError::Closed) => std::future::pending().await,
                }
            }
        };
        let confirmed = self.wait_for("mode", self.config.mode_confirm_timeout, |s| {
            s.mode == Some(mode)
        });
        tokio::select! {
            r = confirmed => r
                .map(|_| ())
                .map_err(|_| CommandError::ModeNotConfirmed(mode.name())),
            result = refused => Err(CommandError::Denied {
                command: MavCmd::MAV_CMD_DO_SET_MODE,
                result,
            }),
        }
    }

    /// Writes a REAL32 parameter and waits for PARAM_VALUE to echo it.
    ///
    /// # Errors
    /// [`CommandError::ParamNotConfirmed`] when no matching echo arrives.
    pub async fn set_param_f32(&self, name: &str, value: f32) -> Result<(), CommandError> {
        let id = param_id(name);
        let msg = MavMessage::PARAM_SET(PARAM_SET_DATA {
            param_value: value,
            target_system: self.target_system(),
            target_component: AUTOPILOT_COMPONENT,
            param_id: id.into(),
            param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
        });
        let echo = self
            .send_until_echo(msg, |m| match m {
                MavMessage::PARAM_VALUE(p) if p.param_id[..] == id[..] => {
                    Some((p.param_value - value).abs() <= 1e-4 * value.abs().max(1.0))
                }
                _ => None,
            })
            .await?;
        match echo {
            Some(true) => Ok(()),
            _ => Err(CommandError::ParamNotConfirmed(name.to_string())),
        }
    }

    /// Reads a parameter (PARAM_REQUEST_READ by name); `None` when the autopilot does not
    /// answer for it (PX4 stays silent for names it does not have). Integer parameters are
    /// decoded byte-wise, as PX4 sends them.
    ///
    /// # Errors
    /// [`CommandError`] when the request cannot be sent.
    pub async fn read_param(&self, name: &str) -> Result<Option<f64>, CommandError> {
        let id = param_id(name);
        let msg = MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
            param_index: -1,
            target_system: self.target_system(),
            target_component: AUTOPILOT_COMPONENT,
            param_id: id.into(),
        });
        let mut value = None;
        self.send_until_echo(msg, |m| match m {
            MavMessage::PARAM_VALUE(p) if p.param_id[..] == id[..] => {
                value = Some(decode_param(p.param_value, p.param_type));
                Some(true)
            }
            _ => None,
        })
        .await?;
        Ok(value)
    }

    /// Sends `msg` up to `command_attempts` times, each time waiting `ack_timeout` for a
    /// message that `echo` recognises (`Some(matches)`); `None` when none came.
    async fn send_until_echo(
        &self,
        msg: MavMessage,
        mut echo: impl FnMut(&MavMessage) -> Option<bool>,
    ) -> Result<Option<bool>, CommandError> {
        let mut frames = self.link.subscribe();
        for _ in 0..self.config.command_attempts {
            self.link.send(msg.clone()).await?;
            let deadline = Instant::now() + self.config.ack_timeout;
            while let Ok(Ok(f)) = tokio::time::timeout(
                deadline.saturating_duration_since(Instant::now()),
                frames.recv(),
            )
            .await
            {
                if let Some(matches) = echo(&f.msg) {
                    return Ok(Some(matches));
                }
            }
        }
        Ok(None)
    }

    /// Sets the estimator's origin (SET_GPS_GLOBAL_ORIGIN) and waits for PX4 to echo it in
    /// GPS_GLOBAL_ORIGIN: without GNSS, EKF2 has no global position, and PX4's AUTO modes
    /// (take-off, hold, land) refuse to run, until it has one.
    ///
    /// # Errors
    /// [`CommandError::WaitTimedOut`] when no matching echo comes after every attempt.
    // PX4 v1.16 takes SET_GPS_GLOBAL_ORIGIN (measured); MAVLink marks it superseded by
    // MAV_CMD_DO_SET_GLOBAL_ORIGIN, which was not tried against that release.
    #[allow(deprecated)]
    pub async fn set_global_origin(
        &self,
        lat_deg: f64,
        lon_deg: f64,
        alt_m: f64,
    ) -> Result<(), CommandError> {
        let lat = (lat_deg * 1e7).round() as i32;
        let lon = (lon_deg * 1e7).round() as i32;
        let alt = (alt_m * 1e3).round() as i32;
        let msg = MavMessage::SET_GPS_GLOBAL_ORIGIN(SET_GPS_GLOBAL_ORIGIN_DATA {
            latitude: lat,
            longitude: lon,
            altitude: alt,
            target_system: self.target_system(),
            time_usec: 0,
        });
        let echo = self
            .send_until_echo(msg, |m| match m {
                // 1e-7 degrees of rounding on the way back.
                MavMessage::GPS_GLOBAL_ORIGIN(o) => {
                    Some((o.latitude - lat).abs() <= 1 && (o.longitude - lon).abs() <= 1)
                }
                _ => None,
            })
            .await?;
        match echo {
            Some(true) => Ok(()),
            _ => Err(CommandError::WaitTimedOut("GPS_GLOBAL_ORIGIN echo")),
        }
    }

    /// Takes off to `height_m` above home (via MIS_TAKEOFF_ALT, which works on real PX4 without
    /// a global position) and waits until the autopilot says the take-off is done.
    ///
    /// Done is PX4's own word: it leaves AUTO.TAKEOFF for HOLD in the air. The height is only
    /// checked loosely (at least half the target) because PX4 SIH settles 0.05-0.3 m short of
    /// it by its own estimate and wanders; a stand-in that holds height exactly hid this.
    ///
    /// # Errors
    /// As [`Vehicle::command`], or [`CommandError::WaitTimedOut`] if it never gets there.
    pub async fn takeoff(&self, height_m: f32) -> Result<(), CommandError> {
        self.set_param_f32("MIS_TAKEOFF_ALT", height_m).await?;
        let nan = f32::NAN;
        self.command(
            MavCmd::MAV_CMD_NAV_TAKEOFF,
            [nan, 0.0, 0.0, nan, nan, nan, nan],
        )
        .await?;
        let home_z = self.state().home_ned_m.map_or(0.0, |h| h[2]);
        let timeout = Duration::from_secs_f32(5.0 + 2.0 * height_m);
        // HOLD before the switch to AUTO.TAKEOFF shows must not count: wait to leave the ground.
        self.wait_for("lift-off", timeout, |s| {
            s.mode == Some(Px4Mode::Takeoff)
                || s.landed
                    .is_some_and(|l| l != MavLandedState::MAV_LANDED_STATE_ON_GROUND)
        })
        .await?;
        self.wait_for("take-off height", timeout, |s| {
            s.mode == Some(Px4Mode::Hold)
                && s.landed == Some(MavLandedState::MAV_LANDED_STATE_IN_AIR)
                && s.pos_ned_m.is_some_and(|p| home_z - p[2] >= 0.5 * height_m)
        })
        .await
        .map(|_| ())
    }

    /// Lands and waits until the vehicle reports itself on the ground.
    ///
    /// # Errors
    /// As [`Vehicle::command`], or [`CommandError::WaitTimedOut`].
    pub async fn land(&self, timeout: Duration) -> Result<(), CommandError> {
        self.command(
            MavCmd::MAV_CMD_NAV_LAND,
            [0.0, 0.0, 0.0, f32::NAN, f32::NAN, f32::NAN, f32::NAN],
        )
        .await?;
        self.wait_for("touch-down", timeout, |s| {
            s.landed == Some(MavLandedState::MAV_LANDED_STATE_ON_GROUND)
        })
        .await
        .map(|_| ())
    }
}
