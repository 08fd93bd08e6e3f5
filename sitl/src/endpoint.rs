//! The PX4-compatible MAVLink endpoint, independent of sockets and clocks.
//!
//! [`Endpoint::receive`] handles a datagram from one link against the simulation,
//! [`Endpoint::tick`] turns simulation events into STATUSTEXT and schedules telemetry, and
//! [`Endpoint::take_outgoing`] yields the encoded frames per link. The real-time runner and
//! lockstep tests drive the same code.

// PX4 and its clients still use BODY_NED, SET_MODE, PING and REQUEST_AUTOPILOT_CAPABILITIES,
// which the MAVLink XML marks as superseded.
#![allow(deprecated)]

use crate::commander::{CommanderEvent, FlightMode, LandedState, Refusal, Setpoint};
use crate::params::{ParamValue, Params, PARAM_NAMES};
use crate::sim::Sim;
use mavlink::dialects::common::*;
use mavlink::types::CharArray;
use mavlink::MessageData;
use mavlink_bridge::codec::{decode_checked, DecodeStats, Encoder, Frame};
use mavlink_bridge::px4::Px4Mode;
use mavlink_bridge::signing::{Signer, SigningKey, Verifier, VerifyStats};

/// MAV_COMP_ID_AUTOPILOT1.
const AUTOPILOT_COMPONENT: u8 = 1;
/// Magic param2 of MAV_CMD_COMPONENT_ARM_DISARM that forces the action.
const FORCE_MAGIC: f32 = 21196.0;
/// PX4 v1.16.0, official release, as AUTOPILOT_VERSION encodes it.
const FLIGHT_SW_VERSION: u32 = (1 << 24) | (16 << 16) | 0xFF;

/// Which PX4 link a socket plays; it sets the default telemetry rates.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinkKind {
    /// The offboard/API link (PX4 "onboard" mode, port 14580 in, 14540 out).
    Onboard,
    /// The ground-control link (PX4 "normal" mode, port 18570 in, 14550 out).
    Gcs,
    /// PX4 SIH's display link (port 19450 in, 19410 out): HEARTBEAT and the ground truth as
    /// HIL_STATE_QUATERNION, which a follower ([`crate::follow`]) renders sensors from.
    Display,
}

/// Counters a link keeps about what it received.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct LinkStats {
    /// Frame-level counters (bad CRC, truncated, garbage...).
    pub decode: DecodeStats,
    /// Messages addressed to another system or component, ignored.
    pub wrong_target: u64,
    /// Setpoints refused (unsupported frame or type_mask).
    pub rejected_setpoints: u64,
    /// Setpoints accepted.
    pub setpoints: u64,
    /// Commands answered.
    pub commands: u64,
    /// ODOMETRY messages (vision pose) taken.
    pub odometry: u64,
    /// Signature checks, once a signing key is set.
    pub signing: VerifyStats,
}

/// Telemetry streams, with PX4-like default intervals per link kind (seconds; `None`: off
/// until SET_MESSAGE_INTERVAL asks for it).
const STREAMS: [(u32, [Option<f64>; 3]); 9] = [
    // (message id, [onboard, gcs, display])
    (HEARTBEAT_DATA::ID, [Some(1.0), Some(1.0), Some(1.0)]),
    (SYS_STATUS_DATA::ID, [Some(0.2), Some(1.0), None]),
    (EXTENDED_SYS_STATE_DATA::ID, [Some(0.2), Some(1.0), None]),
    (ATTITUDE_DATA::ID, [Some(0.01), Some(1.0 / 15.0), None]),
    (ATTITUDE_QUATERNION_DATA::ID, [Some(0.02), Some(0.1), None]),
    (
        LOCAL_POSITION_NED_DATA::ID,
        [Some(1.0 / 30.0), Some(0.2), None],
    ),
    (HOME_POSITION_DATA::ID, [Some(2.0), Some(2.0), None]),
    (BATTERY_STATUS_DATA::ID, [Some(2.0), Some(2.0), None]),
    // PX4 SIH: 25 Hz on the display link (`px4-mavlink stream` raises it).
    (HIL_STATE_QUATERNION_DATA::ID, [None, None, Some(0.04)]),
];

#[derive(Debug, Clone)]
struct Stream {
    msgid: u32,
    /// What an interval of 0 (default) restores; `None`: off by default.
    default_interval_s: Option<f64>,
    /// `None` when disabled.
    interval_s: Option<f64>,
    next_due_s: f64,
}

#[derive(Debug)]
struct Link {
    encoder: Encoder,
    streams: Vec<Stream>,
    outbox: Vec<MavMessage>,
    stats: LinkStats,
    /// Set with a signing key: frames must be signed with it.
    verifier: Option<Verifier>,
}

/// The vehicle side of every MAVLink link of one simulated PX4.
#[derive(Debug)]
pub struct Endpoint {
    system_id: u8,
    links: Vec<Link>,
    events: Vec<CommanderEvent>,
    last_mode: FlightMode,
    /// Frames of the datagram being handled, kept to avoid an allocation per datagram.
    frames: Vec<Frame>,
    /// The last vision pose received (ODOMETRY x, y, z), as PX4's EKF2 would take it.
    last_odometry: Option<[f32; 3]>,
}

fn text50(s: &str) -> CharArray<50> {
    let mut b = [0u8; 50];
    let n = s.len().min(50);
    b[..n].copy_from_slice(&s.as_bytes()[..n]);
    CharArray::from(b)
}

fn param_id(name: &str) -> CharArray<16> {
    let mut b = [0u8; 16];
    let n = name.len().min(16);
    b[..n].copy_from_slice(&name.as_bytes()[..n]);
    CharArray::from(b)
}

fn param_name(id: &CharArray<16>) -> String {
    let bytes: &[u8] = &id[..];
    let end = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
    String::from_utf8_lossy(&bytes[..end]).into_owned()
}

fn quaternion_from_euler(roll: f64, pitch: f64, yaw: f64) -> [f32; 4] {
    let (sr, cr) = (roll * 0.5).sin_cos();
    let (sp, cp) = (pitch * 0.5).sin_cos();
    let (sy, cy) = (yaw * 0.5).sin_cos();
    [
        (cr * cp * cy + sr * sp * sy) as f32,
        (sr * cp * cy - cr * sp * sy) as f32,
        (cr * sp * cy + sr * cp * sy) as f32,
        (cr * cp * sy - sr * sp * cy) as f32,
    ]
}

impl Endpoint {
    /// An endpoint with one link per entry of `kinds`, sending as `system_id`.
    pub fn new(system_id: u8, kinds: &[LinkKind], initial_mode: FlightMode) -> Self {
        let links = kinds
            .iter()
            .map(|kind| Link {
                encoder: Encoder::new(system_id, AUTOPILOT_COMPONENT),
                streams: STREAMS
                    .iter()
                    .map(|&(msgid, intervals)| {
                        let d = match kind {
                            LinkKind::Onboard => intervals[0],
                            LinkKind::Gcs => intervals[1],
                            LinkKind::Display => intervals[2],
                        };
                        Stream {
                            msgid,
                            default_interval_s: d,
                            interval_s: d,
                            next_due_s: 0.0,
                        }
                    })
                    .collect(),
                outbox: Vec::with_capacity(64),
                stats: LinkStats::default(),
                verifier: None,
            })
            .collect();
        Self {
            system_id,
            links,
            events: Vec::with_capacity(16),
            last_mode: initial_mode,
            frames: Vec::with_capacity(8),
            last_odometry: None,
        }
    }

    /// The system id it sends as.
    pub fn system_id(&self) -> u8 {
        self.system_id
    }

    /// The position of the last ODOMETRY received, in the sender's frame.
    pub fn last_odometry(&self) -> Option<[f32; 3]> {
        self.last_odometry
    }

    /// Counters of link `link`.
    pub fn stats(&self, link: usize) -> LinkStats {
        self.links
            .get(link)
            .map(|l| LinkStats {
                signing: l.verifier.as_ref().map(|v| v.stats).unwrap_or_default(),
                ..l.stats
            })
            .unwrap_or_default()
    }

    /// Requires MAVLink 2 signing with `key` on every link, as an autopilot that enforces
    /// signing does (ArduPilot; PX4 v1.16 does not: `scripts/signing_probe.py`): what the
    /// vehicle sends is signed (link id = the link's index), and frames that are unsigned,
    /// wrongly signed or replayed are dropped and counted. `None` goes back to unsigned links
    /// that accept everything. Once signing is on, a signed SETUP_SIGNING changes the key.
    pub fn set_signing_key(&mut self, key: Option<SigningKey>) {
        for (i, l) in self.links.iter_mut().enumerate() {
            let enc = Encoder::new(self.system_id, AUTOPILOT_COMPONENT);
            l.encoder = match &key {
                Some(k) => enc.signed(std::sync::Arc::new(Signer::new(k.clone(), i as u8))),
                None => enc,
            };
            l.verifier = key.clone().map(|k| Verifier::new(k, false));
        }
    }

    /// Handles one datagram received on `link`. Never panics on any input.
    pub fn receive(&mut self, link: usize, datagram: &[u8], sim: &mut Sim) {
        let Some(l) = self.links.get_mut(link) else {
            return;
        };
        let mut frames = std::mem::take(&mut self.frames);
        // Refusals are counted by the verifier (LinkStats::signing).
        decode_checked(
            datagram,
            &mut l.stats.decode,
            l.verifier.as_mut(),
            |f| frames.push(f),
            |_, _| {},
        );
        for frame in frames.drain(..) {
            self.handle(link, &frame, sim);
        }
        self.frames = frames;
    }

    fn targets_us(&self, system: u8, component: u8) -> bool {
        (system == 0 || system == self.system_id)
            && (component == 0 || component == AUTOPILOT_COMPONENT)
    }

    fn handle(&mut self, link: usize, frame: &Frame, sim: &mut Sim) {
        // Decoded from one byte, so the cast is lossless.
        let sender = (frame.header.system_id as u8, frame.header.component_id);
        match &frame.msg {
            MavMessage::SETUP_SIGNING(d) if d.target_system == self.system_id => {
                // Without a key this is PX4 v1.16, which ignores SETUP_SIGNING (measured on
                // SIH: unsigned, wrongly signed and replayed frames are all still answered).
                // With signing on, this frame passed the signature check: only a holder of
                // the key can change or clear it.
                if self.links.iter().all(|l| l.verifier.is_none()) {
                    return;
                }
                if d.secret_key.iter().all(|&b| b == 0) && d.initial_timestamp == 0 {
                    self.set_signing_key(None);
                } else {
                    self.set_signing_key(Some(SigningKey::from_bytes(d.secret_key)));
                }
            }
            MavMessage::COMMAND_LONG(c) => {
                if !self.targets_us(c.target_system, c.target_component) {
                    self.links[link].stats.wrong_target += 1;
                    return;
                }
                let params = [
                    c.param1, c.param2, c.param3, c.param4, c.param5, c.param6, c.param7,
                ];
                self.command(link, sender, c.command, params, sim);
            }
            MavMessage::COMMAND_INT(c) => {
                if !self.targets_us(c.target_system, c.target_component) {
                    self.links[link].stats.wrong_target += 1;
                    return;
                }
                let params = [
                    c.param1, c.param2, c.param3, c.param4, c.x as f32, c.y as f32, c.z,
                ];
                self.command(link, sender, c.command, params, sim);
            }
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(sp) => {
                if !self.targets_us(sp.target_system, sp.target_component) {
                    self.links[link].stats.wrong_target += 1;
                    return;
                }
                self.setpoint(link, sp, sim);
            }
            MavMessage::SET_MODE(m) => {
                if m.target_system != self.system_id {
                    self.links[link].stats.wrong_target += 1;
                    return;
                }
                if let Some(mode) = FlightMode::from_custom_mode(m.custom_mode) {
                    let now_s = sim.now_s();
                    let (cmd, vehicle, events, _) = sim.parts_mut();
                    if let Err(r) = cmd.set_mode(mode, now_s, vehicle, events) {
                        self.statustext(MavSeverity::MAV_SEVERITY_CRITICAL, &r.text);
                    }
                }
            }
            MavMessage::PARAM_SET(p) => {
                if !self.targets_us(p.target_system, p.target_component) {
                    self.links[link].stats.wrong_target += 1;
                    return;
                }
                let name = param_name(&p.param_id);
                let value = mavlink_bridge::vehicle::decode_param(p.param_value, p.param_type);
                match sim.commander.params.set(&name, value) {
                    Ok(index) => {
                        let msg = param_value_msg(&sim.commander.params, index);
                        self.broadcast(msg);
                    }
                    Err(e) => {
                        self.links[link].outbox.push(statustext_msg(
                            MavSeverity::MAV_SEVERITY_WARNING,
                            &format!("PARAM_SET refused: {e}"),
                        ));
                        // PX4 answers an unchangeable parameter with its current value.
                        if let Some(index) = Params::index_of(&name) {
                            let msg = param_value_msg(&sim.commander.params, index);
                            self.links[link].outbox.push(msg);
                        }
                    }
                }
            }
            MavMessage::PARAM_REQUEST_READ(p) => {
                if !self.targets_us(p.target_system, p.target_component) {
                    self.links[link].stats.wrong_target += 1;
                    return;
                }
                let index = if p.param_index >= 0 {
                    Some(p.param_index as usize).filter(|&i| i < PARAM_NAMES.len())
                } else {
                    Params::index_of(&param_name(&p.param_id))
                };
                if let Some(index) = index {
                    let msg = param_value_msg(&sim.commander.params, index);
                    self.links[link].outbox.push(msg);
                }
            }
            MavMessage::PARAM_REQUEST_LIST(p) => {
                if !self.targets_us(p.target_system, p.target_component) {
                    self.links[link].stats.wrong_target += 1;
                    return;
                }
                for index in 0..PARAM_NAMES.len() {
                    let msg = param_value_msg(&sim.commander.params, index);
                    self.links[link].outbox.push(msg);
                }
            }
            // The estimator origin: the stand-in needs none, but echoes it as PX4 does.
            MavMessage::SET_GPS_GLOBAL_ORIGIN(o) => {
                if o.target_system != 0 && o.target_system != self.system_id {
                    self.links[link].stats.wrong_target += 1;
                    return;
                }
                self.broadcast(MavMessage::GPS_GLOBAL_ORIGIN(GPS_GLOBAL_ORIGIN_DATA {
                    latitude: o.latitude,
                    longitude: o.longitude,
                    altitude: o.altitude,
                    time_usec: (sim.now_s() * 1e6) as u64,
                }));
            }
            // External vision, as PX4's EKF2 takes it when EKF2_EV_CTRL is set: counted and
            // kept for the report; the stand-in's own state does not depend on it.
            MavMessage::ODOMETRY(o) => {
                let p = [o.x, o.y, o.z];
                if p.iter().all(|v| v.is_finite()) {
                    self.links[link].stats.odometry += 1;
                    self.last_odometry = Some(p);
                }
            }
            // A request has target 0/0; answer it back to the sender.
            MavMessage::PING(p) if p.target_system == 0 && p.target_component == 0 => {
                self.links[link].outbox.push(MavMessage::PING(PING_DATA {
                    time_usec: p.time_usec,
                    seq: p.seq,
                    target_system: sender.0,
                    target_component: sender.1,
                }));
            }
            _ => {}
        }
    }

    fn command(
        &mut self,
        link: usize,
        sender: (u8, u8),
        command: MavCmd,
        p: [f32; 7],
        sim: &mut Sim,
    ) {
        self.links[link].stats.commands += 1;
        let now_s = sim.now_s();
        let result: Result<(), Refusal> = {
            let (cmd, v, events, battery) = sim.parts_mut();
            match command {
                MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => {
                    if !p[0].is_finite() {
                        Err(bad_param())
                    } else if p[0] > 0.5 {
                        cmd.arm(now_s, v, battery, events)
                    } else {
                        cmd.disarm(p[1] == FORCE_MAGIC, v, events)
                    }
                }
                MavCmd::MAV_CMD_NAV_TAKEOFF => {
                    let height = p[6].is_finite().then_some(f64::from(p[6]));
                    cmd.takeoff(height, now_s, v, events)
                }
                MavCmd::MAV_CMD_NAV_LAND => cmd.set_mode(FlightMode::Land, now_s, v, events),
                MavCmd::MAV_CMD_DO_SET_MODE => {
                    let base = p[0];
                    let custom_enabled = base.is_finite()
                        && (base as u32)
                            & MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits() as u32
                            != 0;
                    if !custom_enabled || !p[1].is_finite() || !p[2].is_finite() {
                        Err(refuse_denied(
                            "Mode change denied: only PX4 custom modes are supported",
                        ))
                    } else {
                        let px4 = Px4Mode::from_main_sub(p[1] as u8, p[2] as u8);
                        match px4.and_then(FlightMode::from_px4) {
                            Some(mode) => cmd.set_mode(mode, now_s, v, events),
                            None => Err(refuse_denied("Mode change denied: mode not available")),
                        }
                    }
                }
                // Link-level commands, answered below once the vehicle is no longer borrowed.
                MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL
                | MavCmd::MAV_CMD_REQUEST_MESSAGE
                | MavCmd::MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES => Ok(()),
                _ => Err(Refusal {
                    result: MavResult::MAV_RESULT_UNSUPPORTED,
                    text: String::new(),
                }),
            }
        };
        // Commands that act on the link, not the vehicle.
        let result = match (command, result) {
            (MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, Ok(())) => self.set_interval(link, p, now_s),
            (MavCmd::MAV_CMD_REQUEST_MESSAGE, Ok(())) => {
                if p[0].is_finite() && p[0] >= 0.0 {
                    self.request_message(link, p[0] as u32, sim)
                } else {
                    Err(bad_param())
                }
            }
            (MavCmd::MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, Ok(())) => {
                self.request_message(link, AUTOPILOT_VERSION_DATA::ID, sim)
            }
            (_, r) => r,
        };
        let mav_result = match &result {
            Ok(()) => MavResult::MAV_RESULT_ACCEPTED,
            Err(r) => {
                if !r.text.is_empty() {
                    self.statustext(MavSeverity::MAV_SEVERITY_CRITICAL, &r.text);
                }
                r.result
            }
        };
        let ack = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command,
            result: mav_result,
            progress: 0,
            result_param2: 0,
            target_system: sender.0,
            target_component: sender.1,
        });
        if command == MavCmd::MAV_CMD_DO_SET_MODE {
            // PX4 v1.16 answers DO_SET_MODE twice: ACCEPTED at once, then the commander's own
            // result (measured: [ACCEPTED, ACCEPTED] and, for OFFBOARD without setpoints,
            // [ACCEPTED, TEMPORARILY_REJECTED]). Clients must wait for the second.
            let mut first = ack.clone();
            if let MavMessage::COMMAND_ACK(a) = &mut first {
                a.result = MavResult::MAV_RESULT_ACCEPTED;
            }
            self.links[link].outbox.push(first);
        }
        self.links[link].outbox.push(ack);
    }

    fn set_interval(&mut self, link: usize, p: [f32; 7], now_s: f64) -> Result<(), Refusal> {
        if !p[0].is_finite() || !p[1].is_finite() {
            return Err(bad_param());
        }
        let msgid = p[0] as u32;
        let interval_us = p[1];
        let Some(stream) = self.links[link]
            .streams
            .iter_mut()
            .find(|s| s.msgid == msgid)
        else {
            return Err(refuse_denied("SET_MESSAGE_INTERVAL: message not streamed"));
        };
        stream.interval_s = if interval_us < 0.0 {
            None
        } else if interval_us == 0.0 {
            stream.default_interval_s
        } else {
            // PX4 caps rates at the link's capacity; 1 kHz is plenty here.
            Some((f64::from(interval_us) * 1e-6).max(0.001))
        };
        stream.next_due_s = now_s;
        Ok(())
    }

    fn request_message(&mut self, link: usize, msgid: u32, sim: &Sim) -> Result<(), Refusal> {
        let msg = if msgid == AUTOPILOT_VERSION_DATA::ID {
            Some(self.autopilot_version())
        } else {
            build_stream_message(msgid, sim)
        };
        match msg {
            Some(m) => {
                self.links[link].outbox.push(m);
                Ok(())
            }
            None => Err(refuse_denied("REQUEST_MESSAGE: message not available")),
        }
    }

    fn autopilot_version(&self) -> MavMessage {
        MavMessage::AUTOPILOT_VERSION(AUTOPILOT_VERSION_DATA {
            capabilities: MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED,
            uid: 0x5349_544C_0000_0000 | u64::from(self.system_id),
            flight_sw_version: FLIGHT_SW_VERSION,
            ..Default::default()
        })
    }

    fn setpoint(&mut self, link: usize, sp: &SET_POSITION_TARGET_LOCAL_NED_DATA, sim: &mut Sim) {
        match decode_setpoint(sp, sim.vehicle.state.yaw_rad) {
            Ok(setpoint) => {
                self.links[link].stats.setpoints += 1;
                let now_s = sim.now_s();
                sim.commander.offboard_setpoint(now_s, setpoint);
            }
            Err(reason) => {
                let l = &mut self.links[link];
                l.stats.rejected_setpoints += 1;
                // One warning per 50 refusals keeps a bad stream from flooding the link.
                if l.stats.rejected_setpoints % 50 == 1 {
                    l.outbox.push(statustext_msg(
                        MavSeverity::MAV_SEVERITY_WARNING,
                        &format!("Offboard setpoint refused: {reason}"),
                    ));
                }
            }
        }
    }

    fn statustext(&mut self, severity: MavSeverity, text: &str) {
        self.broadcast(statustext_msg(severity, text));
    }

    fn broadcast(&mut self, msg: MavMessage) {
        for l in &mut self.links {
            l.outbox.push(msg.clone());
        }
    }

    /// Reports simulation events and queues the telemetry due at the simulation's time.
    pub fn tick(&mut self, sim: &mut Sim) {
        sim.drain_events(&mut self.events);
        let mut events = std::mem::take(&mut self.events);
        for e in events.drain(..) {
            let (severity, text) = match &e {
                CommanderEvent::ModeChanged(m) => {
                    self.last_mode = *m;
                    (
                        MavSeverity::MAV_SEVERITY_INFO,
                        format!("Mode: {}", m.name()),
                    )
                }
                CommanderEvent::Armed => (MavSeverity::MAV_SEVERITY_INFO, "Armed".to_string()),
                CommanderEvent::Disarmed(why) => {
                    (MavSeverity::MAV_SEVERITY_INFO, format!("Disarmed: {why}"))
                }
                CommanderEvent::Crashed(cause) => (
                    MavSeverity::MAV_SEVERITY_EMERGENCY,
                    format!("Crash detected: {cause}"),
                ),
                CommanderEvent::OffboardLost => (
                    MavSeverity::MAV_SEVERITY_WARNING,
                    "Failsafe: offboard signal lost, holding".to_string(),
                ),
                CommanderEvent::FailsafeAction(a) => (
                    MavSeverity::MAV_SEVERITY_WARNING,
                    format!("Failsafe action: {a:?}"),
                ),
                CommanderEvent::HomeSet => {
                    if let Some(home) = build_stream_message(HOME_POSITION_DATA::ID, sim) {
                        self.broadcast(home);
                    }
                    continue;
                }
            };
            self.statustext(severity, &text);
        }
        self.events = events;
        let now = sim.now_s();
        for li in 0..self.links.len() {
            for si in 0..self.links[li].streams.len() {
                let s = &self.links[li].streams[si];
                let Some(interval) = s.interval_s else {
                    continue;
                };
                if now + 1e-9 < s.next_due_s {
                    continue;
                }
                let msgid = s.msgid;
                // Keep the phase but never fall behind by more than one interval.
                let next = (s.next_due_s + interval).max(now);
                self.links[li].streams[si].next_due_s = next;
                if let Some(m) = build_stream_message(msgid, sim) {
                    self.links[li].outbox.push(m);
                }
            }
        }
    }

    /// Encodes everything queued for `link` into `out`, one frame per call of `on_frame`.
    pub fn take_outgoing(
        &mut self,
        link: usize,
        buf: &mut Vec<u8>,
        mut on_frame: impl FnMut(&[u8]),
    ) {
        let Some(l) = self.links.get_mut(link) else {
            return;
        };
        for msg in l.outbox.drain(..) {
            buf.clear();
            l.encoder.encode(&msg, buf);
            on_frame(buf);
        }
    }
}

fn bad_param() -> Refusal {
    Refusal {
        result: MavResult::MAV_RESULT_DENIED,
        text: "Command denied: invalid parameter".into(),
    }
}

fn refuse_denied(text: &str) -> Refusal {
    Refusal {
        result: MavResult::MAV_RESULT_DENIED,
        text: text.into(),
    }
}

fn statustext_msg(severity: MavSeverity, text: &str) -> MavMessage {
    MavMessage::STATUSTEXT(STATUSTEXT_DATA {
        severity,
        text: text50(text),
        ..Default::default()
    })
}

fn param_value_msg(params: &Params, index: usize) -> MavMessage {
    let (value, ty) = match params.get(index) {
        Some(ParamValue::Real(v)) => (v, MavParamType::MAV_PARAM_TYPE_REAL32),
        Some(ParamValue::Int(i)) => (
            f32::from_le_bytes(i.to_le_bytes()),
            MavParamType::MAV_PARAM_TYPE_INT32,
        ),
        None => (0.0, MavParamType::MAV_PARAM_TYPE_REAL32),
    };
    MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
        param_value: value,
        param_count: PARAM_NAMES.len() as u16,
        param_index: index as u16,
        param_id: param_id(PARAM_NAMES.get(index).copied().unwrap_or("")),
        param_type: ty,
    })
}

/// Why a SET_POSITION_TARGET_LOCAL_NED was refused.
fn decode_setpoint(
    sp: &SET_POSITION_TARGET_LOCAL_NED_DATA,
    vehicle_yaw_rad: f64,
) -> Result<Setpoint, &'static str> {
    let m = sp.type_mask.bits();
    let ignore = |bit: u16| m & bit != 0;
    // The FORCE bit (512) only changes how the acceleration fields are read.
    if !(ignore(64) && ignore(128) && ignore(256)) {
        return Err("acceleration and force setpoints are not supported");
    }
    let body = match sp.coordinate_frame {
        MavFrame::MAV_FRAME_LOCAL_NED => false,
        MavFrame::MAV_FRAME_BODY_NED => true,
        _ => return Err("unsupported frame (use LOCAL_NED or BODY_NED)"),
    };
    let f = |x: f32, bit: u16| -> Result<Option<f64>, &'static str> {
        if ignore(bit) {
            Ok(None)
        } else if x.is_finite() {
            Ok(Some(f64::from(x)))
        } else {
            Err("non-finite value in a used field")
        }
    };
    let pos = [f(sp.x, 1)?, f(sp.y, 2)?, f(sp.z, 4)?];
    let mut vel = [f(sp.vx, 8)?, f(sp.vy, 16)?, f(sp.vz, 32)?];
    let yaw = f(sp.yaw, 1024)?;
    let yaw_rate = f(sp.yaw_rate, 2048)?;
    if pos[0].is_some() != pos[1].is_some() || vel[0].is_some() != vel[1].is_some() {
        return Err("x and y must be set together");
    }
    for k in 0..3 {
        if pos[k].is_none() && vel[k].is_none() {
            return Err("every axis needs a position or a velocity");
        }
    }
    if body {
        if pos.iter().any(Option::is_some) {
            return Err("positions in BODY_NED are not supported");
        }
        if let (Some(vx), Some(vy)) = (vel[0], vel[1]) {
            // BODY_NED velocities are heading-aligned: rotate by yaw only, as PX4 does.
            let (s, c) = vehicle_yaw_rad.sin_cos();
            vel[0] = Some(c * vx - s * vy);
            vel[1] = Some(s * vx + c * vy);
        }
    }
    Ok(Setpoint {
        pos_ned_m: pos,
        vel_ned_m_s: vel,
        yaw_rad: yaw,
        yaw_rate_rad_s: yaw_rate,
    })
}

fn build_stream_message(msgid: u32, sim: &Sim) -> Option<MavMessage> {
    // What PX4 reports is its estimate; only the display link's HIL_STATE_QUATERNION is truth.
    let v = sim.believed();
    let cmd = &sim.commander;
    let time_boot_ms = (sim.now_s() * 1000.0) as u32;
    Some(match msgid {
        HEARTBEAT_DATA::ID => {
            let mut base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                | MavModeFlag::MAV_MODE_FLAG_STABILIZE_ENABLED
                | MavModeFlag::MAV_MODE_FLAG_GUIDED_ENABLED;
            let mode = cmd.mode();
            if matches!(
                mode,
                FlightMode::Hold | FlightMode::Takeoff | FlightMode::Land
            ) {
                base |= MavModeFlag::MAV_MODE_FLAG_AUTO_ENABLED;
            }
            if cmd.armed() {
                base |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
            }
            let status = if cmd.crashed().is_some() {
                MavState::MAV_STATE_EMERGENCY
            } else if cmd.armed() {
                MavState::MAV_STATE_ACTIVE
            } else {
                MavState::MAV_STATE_STANDBY
            };
            MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: mode.custom_mode(),
                mavtype: MavType::MAV_TYPE_QUADROTOR,
                autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
                base_mode: base,
                system_status: status,
                mavlink_version: 3,
            })
        }
        SYS_STATUS_DATA::ID => {
            let sensors = MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_GYRO
                | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_ACCEL
                | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_MAG
                | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_GPS
                | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_VISION_POSITION
                | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
                | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
                | MavSysStatusSensor::MAV_SYS_STATUS_PREARM_CHECK;
            let mut health = sensors;
            if cmd.crashed().is_some() || sim.battery() < 0.15 {
                health.remove(MavSysStatusSensor::MAV_SYS_STATUS_PREARM_CHECK);
            }
            if !cmd.booted(sim.now_s()) {
                // As PX4 SIH right after boot: no position yet, pre-arm checks failing.
                health.remove(
                    MavSysStatusSensor::MAV_SYS_STATUS_PREARM_CHECK
                        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_GPS
                        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_VISION_POSITION,
                );
            }
            MavMessage::SYS_STATUS(SYS_STATUS_DATA {
                onboard_control_sensors_present: sensors,
                onboard_control_sensors_enabled: sensors,
                onboard_control_sensors_health: health,
                load: 200,
                voltage_battery: (battery_voltage(sim.battery()) * 1000.0) as u16,
                current_battery: if cmd.armed() { 1500 } else { 50 },
                battery_remaining: (sim.battery() * 100.0).round() as i8,
                ..Default::default()
            })
        }
        EXTENDED_SYS_STATE_DATA::ID => MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
            vtol_state: MavVtolState::MAV_VTOL_STATE_UNDEFINED,
            landed_state: match cmd.landed_state(v) {
                LandedState::OnGround => MavLandedState::MAV_LANDED_STATE_ON_GROUND,
                LandedState::Takeoff => MavLandedState::MAV_LANDED_STATE_TAKEOFF,
                LandedState::InAir => MavLandedState::MAV_LANDED_STATE_IN_AIR,
                LandedState::Landing => MavLandedState::MAV_LANDED_STATE_LANDING,
            },
        }),
        ATTITUDE_DATA::ID => {
            let (roll, pitch) = sim.vehicle.tilt_rad();
            MavMessage::ATTITUDE(ATTITUDE_DATA {
                time_boot_ms,
                roll: roll as f32,
                pitch: pitch as f32,
                yaw: v.yaw_rad as f32,
                rollspeed: 0.0,
                pitchspeed: 0.0,
                yawspeed: v.yaw_rate_rad_s as f32,
            })
        }
        ATTITUDE_QUATERNION_DATA::ID => {
            let (roll, pitch) = sim.vehicle.tilt_rad();
            let q = quaternion_from_euler(roll, pitch, v.yaw_rad);
            MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
                time_boot_ms,
                q1: q[0],
                q2: q[1],
                q3: q[2],
                q4: q[3],
                yawspeed: v.yaw_rate_rad_s as f32,
                ..Default::default()
            })
        }
        LOCAL_POSITION_NED_DATA::ID => MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
            time_boot_ms,
            x: v.pos_ned_m.x as f32,
            y: v.pos_ned_m.y as f32,
            z: v.pos_ned_m.z as f32,
            vx: v.vel_ned_m_s.x as f32,
            vy: v.vel_ned_m_s.y as f32,
            vz: v.vel_ned_m_s.z as f32,
        }),
        HOME_POSITION_DATA::ID => {
            let (home, yaw) = cmd.home();
            MavMessage::HOME_POSITION(HOME_POSITION_DATA {
                x: home.x as f32,
                y: home.y as f32,
                z: home.z as f32,
                q: quaternion_from_euler(0.0, 0.0, yaw),
                ..Default::default()
            })
        }
        HIL_STATE_QUATERNION_DATA::ID => hil_state_quaternion(sim),
        BATTERY_STATUS_DATA::ID => {
            let mut voltages = [u16::MAX; 10];
            let cell_mv = (battery_voltage(sim.battery()) / 4.0 * 1000.0) as u16;
            voltages[..4].fill(cell_mv);
            MavMessage::BATTERY_STATUS(BATTERY_STATUS_DATA {
                voltages,
                current_battery: if cmd.armed() { 1500 } else { 50 },
                battery_function: MavBatteryFunction::MAV_BATTERY_FUNCTION_ALL,
                mavtype: MavBatteryType::MAV_BATTERY_TYPE_LIPO,
                battery_remaining: (sim.battery() * 100.0).round() as i8,
                temperature: i16::MAX,
                current_consumed: -1,
                energy_consumed: -1,
                time_remaining: 0,
                ..Default::default()
            })
        }
        _ => return None,
    })
}

/// The ground truth as PX4 SIH sends it on its display link: attitude, body rates, geodetic
/// position about PX4 SIH's default home (the map origin there), NED velocity in cm/s. The
/// acceleration fields carry m/s^2 truncated to integers, as PX4 v1.16 fills them (the
/// MAVLink spec says mG); followers must not rely on them.
fn hil_state_quaternion(sim: &Sim) -> MavMessage {
    let v = &sim.vehicle.state;
    let (roll, pitch) = sim.vehicle.tilt_rad();
    let (lat, lon, alt) = crate::geo::Geodetic::PX4_SIH_HOME
        .offset(&v.pos_ned_m)
        .to_hil();
    let cm = |x: f64| (x * 100.0).round().clamp(-32767.0, 32767.0) as i16;
    let ms2 = |x: f64| x.trunc().clamp(-32767.0, 32767.0) as i16;
    MavMessage::HIL_STATE_QUATERNION(HIL_STATE_QUATERNION_DATA {
        time_usec: (sim.now_s() * 1e6) as u64,
        attitude_quaternion: quaternion_from_euler(roll, pitch, v.yaw_rad),
        rollspeed: 0.0,
        pitchspeed: 0.0,
        yawspeed: v.yaw_rate_rad_s as f32,
        lat,
        lon,
        alt,
        vx: cm(v.vel_ned_m_s.x),
        vy: cm(v.vel_ned_m_s.y),
        vz: cm(v.vel_ned_m_s.z),
        ind_airspeed: 0,
        true_airspeed: 0,
        xacc: ms2(v.accel_ned_m_s2.x),
        yacc: ms2(v.accel_ned_m_s2.y),
        zacc: ms2(v.accel_ned_m_s2.z),
    })
}

/// Pack voltage of a 4S LiPo at `remaining` charge, volts.
fn battery_voltage(remaining: f64) -> f64 {
    4.0 * (3.5 + 0.7 * remaining.clamp(0.0, 1.0))
}
