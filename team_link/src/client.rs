//! The vehicle's side of the allocation server's protocol (`docs/team.md`): one tokio task
//! that keeps a heartbeat going, asks for legs, downloads them with the mission protocol,
//! reports them done, and takes re-taskings the server pushes.

use crate::mates::TeamMates;
use crate::SERVER_SYSTEM_ID;
use mavlink::dialects::common::{
    MavAutopilot, MavCmd, MavMessage, MavMissionResult, MavMissionType, MavModeFlag, MavResult,
    MavState, MavType, COMMAND_ACK_DATA, HEARTBEAT_DATA, LOCAL_POSITION_NED_DATA, MISSION_ACK_DATA,
    MISSION_ITEM_INT_DATA, MISSION_ITEM_REACHED_DATA, MISSION_REQUEST_INT_DATA,
    MISSION_REQUEST_LIST_DATA,
};
use mavlink_bridge::codec::{decode_checked, DecodeStats, Encoder};
use mavlink_bridge::signing::{Refusal, Signer, SigningKey, Verifier};
use policy::obs::MoverNed;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::net::UdpSocket;
use tokio::sync::mpsc;

/// A leg, as the vehicle flies it.
#[derive(Debug, Clone, PartialEq)]
pub struct ClientLeg {
    /// The server's id of the leg (a replaced leg's completion must not count for this one).
    pub id: u32,
    /// Waypoints, local NED, metres; the target last.
    pub waypoints_ned_m: Vec<[f32; 3]>,
    /// The leg ends with a landing (the way home).
    pub land_at_end: bool,
    /// The leg ends hovering until the server commands the landing (synchronised delivery).
    pub hold_at_end: bool,
}

/// What the server tells the vehicle.
#[derive(Debug, Clone, PartialEq)]
pub enum Instruction {
    /// Fly this leg (it replaces the one being flown).
    Fly(ClientLeg),
    /// Land now (synchronised delivery: every vehicle is at its delivery point).
    Land,
    /// The server has been silent for [`SERVER_SILENT`] with no leg left to fly: land where
    /// you are.
    ServerLost,
}

/// Silence from the server (no frame that verifies) after which a vehicle with nothing to fly
/// gives up on it. The server sends a HEARTBEAT every second.
pub const SERVER_SILENT: Duration = Duration::from_secs(5);

/// The running client: instructions come out of `instructions`; send `()` on `reached` when
/// the current leg is flown; keep `position` up to date (the server re-tasks from it).
#[derive(Debug)]
pub struct TeamClient {
    /// Legs and landing orders from the server, in order.
    pub instructions: mpsc::UnboundedReceiver<Instruction>,
    /// Tell the client leg `id` is done (a replaced leg's completion is ignored).
    pub reached: mpsc::UnboundedSender<u32>,
    /// The vehicle's position and velocity, local NED (shared: whoever knows it may set it);
    /// sent at 10 Hz: the server re-tasks from it and relays it to the team-mates.
    pub position: std::sync::Arc<tokio::sync::watch::Sender<Option<MoverNed>>>,
    /// The team-mates' states the server relays (their own reports, under their system ids).
    pub mates: Arc<TeamMates>,
    /// Frames from the server's address that were refused (signed links only).
    pub refused: Arc<RefusedCounts>,
    task: tokio::task::JoinHandle<()>,
}

/// Frames a signed link refused, by reason.
#[derive(Debug, Default)]
pub struct RefusedCounts {
    /// Unsigned frames.
    pub unsigned: AtomicU64,
    /// Frames whose signature did not match the key.
    pub bad_signature: AtomicU64,
    /// Replayed or stale frames.
    pub replayed: AtomicU64,
}

impl RefusedCounts {
    /// Counts one refusal.
    pub fn count(&self, r: Refusal) {
        let c = match r {
            Refusal::Unsigned => &self.unsigned,
            Refusal::BadSignature => &self.bad_signature,
            Refusal::Replayed => &self.replayed,
        };
        c.fetch_add(1, Ordering::Relaxed);
    }

    /// (unsigned, bad signature, replayed).
    pub fn get(&self) -> (u64, u64, u64) {
        (
            self.unsigned.load(Ordering::Relaxed),
            self.bad_signature.load(Ordering::Relaxed),
            self.replayed.load(Ordering::Relaxed),
        )
    }
}

impl Drop for TeamClient {
    fn drop(&mut self) {
        self.task.abort();
    }
}

/// Why the client could not start.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ClientError {
    /// Socket error.
    #[error("team client socket: {0}")]
    Io(#[from] std::io::Error),
}

/// How a leg ends.
#[derive(Debug, Clone, Copy, PartialEq)]
struct LegEnd {
    count: u16,
    id: u32,
    land: bool,
    hold: bool,
}

enum Phase {
    Asking {
        last: Option<Instant>,
    },
    Downloading {
        count: u16,
        id: u32,
        items: Vec<MISSION_ITEM_INT_DATA>,
        last: Instant,
        retries: u32,
    },
    Flying(LegEnd),
    /// Reporting the leg done, until the server acknowledges it.
    Reporting {
        leg: LegEnd,
        last: Option<Instant>,
    },
    /// At the delivery point, waiting for the landing order.
    Ready,
    Finished,
}

/// Item requests without an answer before the download starts over.
const DOWNLOAD_RETRIES: u32 = 10;

/// Starts the client of vehicle `system_id` for the server at `server` (binds an ephemeral
/// UDP port on the matching local address).
///
/// # Errors
/// [`ClientError`] when the socket cannot be bound.
pub async fn spawn(server: SocketAddr, system_id: u8) -> Result<TeamClient, ClientError> {
    spawn_signed(server, system_id, None).await
}

/// As [`spawn`]; with a key, every frame the client sends is signed (link id = its system
/// id) and every frame it takes from the server must be signed with that key and not replayed.
/// Refusals are counted ([`TeamClient::refused`]) and logged to stderr.
///
/// # Errors
/// [`ClientError`] when the socket cannot be bound.
pub async fn spawn_signed(
    server: SocketAddr,
    system_id: u8,
    key: Option<SigningKey>,
) -> Result<TeamClient, ClientError> {
    let bind = if server.ip().is_loopback() {
        SocketAddr::new(server.ip(), 0)
    } else if server.is_ipv4() {
        ([0, 0, 0, 0], 0).into()
    } else {
        (std::net::Ipv6Addr::UNSPECIFIED, 0).into()
    };
    let sock = UdpSocket::bind(bind).await?;
    let (legs_tx, instructions) = mpsc::unbounded_channel();
    let (reached, reached_rx) = mpsc::unbounded_channel();
    let (position, position_rx) = tokio::sync::watch::channel(None);
    let refused = Arc::new(RefusedCounts::default());
    let mates = Arc::new(TeamMates::new());
    let task = tokio::spawn(run(
        sock,
        server,
        system_id,
        Link {
            legs: legs_tx,
            reached: reached_rx,
            position: position_rx,
            key,
            refused: refused.clone(),
            mates: mates.clone(),
        },
    ));
    Ok(TeamClient {
        instructions,
        reached,
        position: std::sync::Arc::new(position),
        mates,
        refused,
        task,
    })
}

/// The client task's ends of its channels, and its signing.
struct Link {
    legs: mpsc::UnboundedSender<Instruction>,
    reached: mpsc::UnboundedReceiver<u32>,
    position: tokio::sync::watch::Receiver<Option<MoverNed>>,
    key: Option<SigningKey>,
    refused: Arc<RefusedCounts>,
    mates: Arc<TeamMates>,
}

/// The driver: the timer, the vehicle's "leg done" and the server's frames into the
/// [`Protocol`], what it hands out onto the socket and the instruction channel.
async fn run(sock: UdpSocket, server: SocketAddr, sys: u8, link: Link) {
    let Link {
        legs,
        mut reached,
        position,
        key,
        refused,
        mates,
    } = link;
    let mut enc = Encoder::new(sys, 191); // MAV_COMP_ID_ONBOARD_COMPUTER
                                          // Without a key nothing is checked, signed frames included (as a receiver without
                                          // signing should).
    let mut verifier = key.map(|k| {
        enc = enc.share_signed_by(Some(Arc::new(Signer::new(k.clone(), sys))));
        Verifier::new(k, false)
    });
    let mut stats = DecodeStats::default();
    let mut out = Vec::with_capacity(300);
    let mut buf = vec![0u8; 2048];
    let mut frames = Vec::new();
    let mut send = |msg: MavMessage| {
        out.clear();
        enc.encode(&msg, &mut out);
        // Best effort over UDP: every step is retried on a timer.
        let _ = sock.try_send_to(&out, server);
    };
    let mut proto = Protocol::new(sys, Instant::now());
    let mut tick = tokio::time::interval(Duration::from_millis(100));
    loop {
        tokio::select! {
            _ = tick.tick() => {
                let p = *position.borrow();
                if let Some(i) = proto.on_tick(Instant::now(), p, &mut send) {
                    if legs.send(i).is_err() {
                        return;
                    }
                }
            }
            r = reached.recv() => {
                let Some(done) = r else { return };
                proto.on_reached(done);
            }
            r = sock.recv_from(&mut buf) => {
                let Ok((n, from)) = r else { continue };
                if from != server {
                    continue;
                }
                frames.clear();
                decode_checked(&buf[..n], &mut stats, verifier.as_mut(), |f| frames.push((f.header.system_id, f.msg)), |f, r| {
                    refused.count(r);
                    let (u, b, p) = refused.get();
                    // Every refusal is counted; the first ten and then every hundredth logged.
                    let total = u + b + p;
                    if total <= 10 || total % 100 == 0 {
                        eprintln!(
                            "team client {sys}: refused {} from system {} ({r:?}; so far {u} unsigned, {b} bad signature, {p} replayed)",
                            mavlink::Message::message_name(&f.msg), f.header.system_id
                        );
                    }
                });
                let now = Instant::now();
                for (from_sys, msg) in frames.drain(..) {
                    if let MavMessage::LOCAL_POSITION_NED(p) = &msg {
                        // A team-mate's own report, relayed by the server under its id.
                        if let Ok(id) = u8::try_from(from_sys) {
                            if id != sys && id != SERVER_SYSTEM_ID {
                                let state = MoverNed {
                                    pos_ned_m: [p.x, p.y, p.z],
                                    vel_ned_m_s: [p.vx, p.vy, p.vz],
                                };
                                mates.update(id, state, perception::time::monotonic_now_ns());
                            }
                        }
                    }
                    if let Some(i) = proto.on_frame(msg, now, &mut send) {
                        if legs.send(i).is_err() {
                            return;
                        }
                    }
                }
            }
        }
    }
}

/// The vehicle's side of the protocol as a state machine, without I/O: each event moves the
/// phase on, hands out the frames to send, and may give the vehicle an instruction.
struct Protocol {
    sys: u8,
    phase: Phase,
    started: Instant,
    last_heartbeat: Option<Instant>,
    /// The last frame from the server that verified.
    last_heard: Instant,
}

impl Protocol {
    /// Vehicle `sys`'s client, started at `now`: it asks for a leg.
    fn new(sys: u8, now: Instant) -> Self {
        Self {
            sys,
            phase: Phase::Asking { last: None },
            started: now,
            last_heartbeat: None,
            last_heard: now,
        }
    }

    /// The 10 Hz timer at `now` with the vehicle at `position`: the heartbeat (1 Hz), the
    /// position report, and the phase's retries. Some(ServerLost) when the server has been
    /// silent too long with nothing to fly.
    fn on_tick(
        &mut self,
        now: Instant,
        position: Option<MoverNed>,
        send: &mut impl FnMut(MavMessage),
    ) -> Option<Instruction> {
        let mut lost = None;
        let idle = !matches!(self.phase, Phase::Flying(_) | Phase::Finished);
        if idle && now.saturating_duration_since(self.last_heard) >= SERVER_SILENT {
            self.phase = Phase::Finished;
            lost = Some(Instruction::ServerLost);
        }
        let since = |t: Instant| now.saturating_duration_since(t);
        if self
            .last_heartbeat
            .is_none_or(|t| since(t) >= Duration::from_secs(1))
        {
            self.last_heartbeat = Some(now);
            send(MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: 0,
                mavtype: MavType::MAV_TYPE_QUADROTOR,
                autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
                base_mode: MavModeFlag::empty(),
                system_status: MavState::MAV_STATE_ACTIVE,
                mavlink_version: 3,
            }));
        }
        // Every tick (10 Hz): team-mates avoid each other from these.
        if let Some(p) = position {
            send(MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                time_boot_ms: since(self.started).as_millis() as u32,
                x: p.pos_ned_m[0],
                y: p.pos_ned_m[1],
                z: p.pos_ned_m[2],
                vx: p.vel_ned_m_s[0],
                vy: p.vel_ned_m_s[1],
                vz: p.vel_ned_m_s[2],
            }));
        }
        match &mut self.phase {
            Phase::Asking { last } if last.is_none_or(|t| since(t) >= Duration::from_secs(1)) => {
                *last = Some(now);
                send(MavMessage::MISSION_REQUEST_LIST(
                    MISSION_REQUEST_LIST_DATA {
                        target_system: SERVER_SYSTEM_ID,
                        target_component: 190,
                        mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
                    },
                ));
            }
            Phase::Downloading {
                items,
                last,
                retries,
                ..
            } if since(*last) >= Duration::from_millis(500) => {
                *last = now;
                *retries += 1;
                if *retries > DOWNLOAD_RETRIES {
                    self.phase = Phase::Asking { last: None };
                } else {
                    send(request_item(items.len() as u16));
                }
            }
            Phase::Reporting { leg, last }
                if last.is_none_or(|t| since(t) >= Duration::from_millis(300)) =>
            {
                *last = Some(now);
                send(MavMessage::MISSION_ITEM_REACHED(
                    MISSION_ITEM_REACHED_DATA {
                        seq: leg.count.saturating_sub(1),
                    },
                ));
            }
            _ => {}
        }
        lost
    }

    /// The vehicle flew leg `done` (a replaced leg's completion is ignored).
    fn on_reached(&mut self, done: u32) {
        if let Phase::Flying(leg) = self.phase {
            if leg.id == done {
                self.phase = Phase::Reporting { leg, last: None };
            }
        }
    }

    /// A frame from the server that verified, at `now`.
    fn on_frame(
        &mut self,
        msg: MavMessage,
        now: Instant,
        send: &mut impl FnMut(MavMessage),
    ) -> Option<Instruction> {
        self.last_heard = now;
        let sys = self.sys;
        match msg {
            MavMessage::MISSION_COUNT(c) if c.target_system == sys => {
                // Nothing now (the Asking timer asks again), or done for good. A vehicle
                // hovering ready still takes a re-tasking.
                if c.count == 0 || matches!(self.phase, Phase::Finished) {
                    return None;
                }
                match &self.phase {
                    Phase::Downloading { id, .. } if *id == c.opaque_id => return None,
                    Phase::Flying(l) | Phase::Reporting { leg: l, .. } if l.id == c.opaque_id => {
                        // Offered again: our acknowledgement was lost.
                        send(accepted(l.id));
                        return None;
                    }
                    _ => {}
                }
                self.phase = Phase::Downloading {
                    count: c.count,
                    id: c.opaque_id,
                    items: Vec::new(),
                    last: now,
                    retries: 0,
                };
                send(request_item(0));
                None
            }
            MavMessage::MISSION_ACK(a) if a.target_system == sys => {
                let ok = a.mavtype == MavMissionResult::MAV_MISSION_ACCEPTED;
                match &self.phase {
                    Phase::Reporting { leg, .. } if a.opaque_id == leg.id && ok => {
                        self.phase = match (leg.land, leg.hold) {
                            (true, _) => Phase::Finished,
                            (_, true) => Phase::Ready,
                            _ => Phase::Asking { last: None },
                        };
                    }
                    // The server no longer has that leg: ask afresh.
                    Phase::Downloading { .. } if !ok => self.phase = Phase::Asking { last: None },
                    _ => {}
                }
                None
            }
            MavMessage::MISSION_ITEM_INT(item) if item.target_system == sys => {
                let Phase::Downloading {
                    count,
                    id,
                    items,
                    last,
                    retries,
                } = &mut self.phase
                else {
                    return None;
                };
                if usize::from(item.seq) != items.len() {
                    return None;
                }
                items.push(item);
                *last = now;
                *retries = 0;
                if items.len() < usize::from(*count) {
                    send(request_item(items.len() as u16));
                    return None;
                }
                send(accepted(*id));
                let last_cmd = items.last().map(|i| i.command);
                let land = last_cmd == Some(MavCmd::MAV_CMD_NAV_LAND);
                let hold = last_cmd == Some(MavCmd::MAV_CMD_NAV_LOITER_UNLIM);
                let leg = ClientLeg {
                    id: *id,
                    waypoints_ned_m: items
                        .iter()
                        .map(|i| [i.x as f32 * 1e-4, i.y as f32 * 1e-4, i.z])
                        .collect(),
                    land_at_end: land,
                    hold_at_end: hold,
                };
                self.phase = Phase::Flying(LegEnd {
                    count: *count,
                    id: *id,
                    land,
                    hold,
                });
                Some(Instruction::Fly(leg))
            }
            MavMessage::COMMAND_LONG(c)
                if c.target_system == sys && c.command == MavCmd::MAV_CMD_NAV_LAND =>
            {
                send(MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                    command: MavCmd::MAV_CMD_NAV_LAND,
                    result: MavResult::MAV_RESULT_ACCEPTED,
                    target_system: SERVER_SYSTEM_ID,
                    target_component: 190,
                    ..COMMAND_ACK_DATA::default()
                }));
                // Repeated orders (a lost ACK) are acknowledged, passed on once; an order that
                // overtakes the acknowledgement of our hover report is as good as that
                // acknowledgement.
                let holding = matches!(self.phase, Phase::Ready)
                    || matches!(self.phase, Phase::Reporting { leg, .. } if leg.hold);
                if holding {
                    self.phase = Phase::Finished;
                    return Some(Instruction::Land);
                }
                None
            }
            _ => None,
        }
    }
}

/// "Send item `seq` of the leg", to the server.
fn request_item(seq: u16) -> MavMessage {
    MavMessage::MISSION_REQUEST_INT(MISSION_REQUEST_INT_DATA {
        seq,
        target_system: SERVER_SYSTEM_ID,
        target_component: 190,
        mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
    })
}

/// "Leg `id` downloaded", to the server.
fn accepted(id: u32) -> MavMessage {
    MavMessage::MISSION_ACK(MISSION_ACK_DATA {
        target_system: SERVER_SYSTEM_ID,
        target_component: 190,
        mavtype: MavMissionResult::MAV_MISSION_ACCEPTED,
        mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
        opaque_id: id,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::{MavFrame, MISSION_COUNT_DATA};

    /// Steps a protocol in time and keeps what it sends.
    struct Stepped {
        p: Protocol,
        t0: Instant,
        sent: Vec<MavMessage>,
    }

    impl Stepped {
        fn new() -> Self {
            let t0 = Instant::now();
            Self {
                p: Protocol::new(3, t0),
                t0,
                sent: Vec::new(),
            }
        }
        fn at(&self, s: f64) -> Instant {
            self.t0 + Duration::from_secs_f64(s)
        }
        fn tick(&mut self, s: f64) -> Option<Instruction> {
            let now = self.at(s);
            let sent = &mut self.sent;
            self.p.on_tick(now, None, &mut |m| sent.push(m))
        }
        fn frame(&mut self, s: f64, msg: MavMessage) -> Option<Instruction> {
            let now = self.at(s);
            let sent = &mut self.sent;
            self.p.on_frame(msg, now, &mut |m| sent.push(m))
        }
        fn names(&mut self) -> Vec<&'static str> {
            let n = self
                .sent
                .iter()
                .map(mavlink::Message::message_name)
                .collect();
            self.sent.clear();
            n
        }
    }

    fn count(n: u16, id: u32) -> MavMessage {
        MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
            count: n,
            target_system: 3,
            target_component: 191,
            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
            opaque_id: id,
        })
    }

    fn item(seq: u16, command: MavCmd) -> MavMessage {
        MavMessage::MISSION_ITEM_INT(MISSION_ITEM_INT_DATA {
            seq,
            command,
            x: 10_000 * (i32::from(seq) + 1),
            y: 20_000,
            z: -1.5,
            target_system: 3,
            frame: MavFrame::MAV_FRAME_LOCAL_NED,
            ..MISSION_ITEM_INT_DATA::default()
        })
    }

    fn ack(id: u32, result: MavMissionResult) -> MavMessage {
        MavMessage::MISSION_ACK(MISSION_ACK_DATA {
            target_system: 3,
            target_component: 191,
            mavtype: result,
            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
            opaque_id: id,
        })
    }

    #[test]
    fn a_leg_is_asked_for_downloaded_flown_reported_and_the_next_asked_for() {
        let mut s = Stepped::new();
        assert_eq!(s.tick(0.0), None);
        assert_eq!(s.names(), ["HEARTBEAT", "MISSION_REQUEST_LIST"]);
        // Asked again each second, not each tick.
        s.tick(0.5);
        assert!(s.names().is_empty());
        s.tick(1.0);
        assert_eq!(s.names(), ["HEARTBEAT", "MISSION_REQUEST_LIST"]);
        assert_eq!(s.frame(1.1, count(2, 7)), None);
        assert_eq!(s.names(), ["MISSION_REQUEST_INT"]);
        let nav = MavCmd::MAV_CMD_NAV_WAYPOINT;
        assert_eq!(s.frame(1.2, item(0, nav)), None);
        assert_eq!(s.names(), ["MISSION_REQUEST_INT"]);
        // An item out of order is not taken.
        assert_eq!(s.frame(1.25, item(0, nav)), None);
        assert!(s.names().is_empty());
        let Some(Instruction::Fly(leg)) = s.frame(1.3, item(1, nav)) else {
            panic!("no leg");
        };
        assert_eq!(s.names(), ["MISSION_ACK"]);
        assert_eq!(leg.id, 7);
        assert_eq!(leg.waypoints_ned_m, [[1.0, 2.0, -1.5], [2.0, 2.0, -1.5]]);
        assert!(!leg.land_at_end && !leg.hold_at_end);
        // Flying: no asking; another leg's completion does not count.
        s.p.on_reached(6);
        s.tick(2.0);
        assert_eq!(s.names(), ["HEARTBEAT"]);
        s.p.on_reached(7);
        s.tick(2.1);
        assert_eq!(s.names(), ["MISSION_ITEM_REACHED"]);
        // Reported until acknowledged, then the next leg is asked for.
        s.tick(2.5);
        assert_eq!(s.names(), ["MISSION_ITEM_REACHED"]);
        s.frame(2.6, ack(7, MavMissionResult::MAV_MISSION_ACCEPTED));
        s.tick(3.0);
        assert_eq!(s.names(), ["HEARTBEAT", "MISSION_REQUEST_LIST"]);
    }

    #[test]
    fn a_silent_server_lands_an_idle_vehicle_but_not_one_flying_a_leg() {
        let mut s = Stepped::new();
        for k in 0..49 {
            assert_eq!(s.tick(f64::from(k) * 0.1), None);
        }
        assert_eq!(s.tick(5.0), Some(Instruction::ServerLost));
        assert_eq!(s.tick(5.1), None, "told once");
        // A vehicle flying a leg flies it on.
        let mut s = Stepped::new();
        s.frame(0.1, count(1, 9));
        let leg = s.frame(0.2, item(0, MavCmd::MAV_CMD_NAV_LAND));
        assert!(matches!(leg, Some(Instruction::Fly(l)) if l.land_at_end));
        for k in 0..100 {
            assert_eq!(s.tick(f64::from(k) * 0.1), None);
        }
    }

    #[test]
    fn a_stalled_download_starts_over_and_a_refused_one_is_asked_afresh() {
        let mut s = Stepped::new();
        s.frame(0.0, count(3, 4));
        s.names();
        // An item request every 0.5 s, DOWNLOAD_RETRIES of them, then the leg is asked for.
        let mut requests = 0;
        let mut t = 0.0;
        while requests <= DOWNLOAD_RETRIES {
            t += 0.1;
            s.frame(t, MavMessage::HEARTBEAT(HEARTBEAT_DATA::default()));
            s.tick(t);
            let names = s.names();
            requests += names
                .iter()
                .filter(|n| **n == "MISSION_REQUEST_INT")
                .count() as u32;
            if names.contains(&"MISSION_REQUEST_LIST") {
                break;
            }
        }
        assert_eq!(requests, DOWNLOAD_RETRIES);
        assert!(matches!(s.p.phase, Phase::Asking { .. }));
        s.frame(t + 0.1, count(3, 5));
        s.frame(
            t + 0.2,
            ack(5, MavMissionResult::MAV_MISSION_INVALID_SEQUENCE),
        );
        assert!(matches!(s.p.phase, Phase::Asking { .. }));
    }

    #[test]
    fn a_landing_order_is_taken_only_when_holding_and_is_acknowledged_each_time() {
        let land = MavMessage::COMMAND_LONG(mavlink::dialects::common::COMMAND_LONG_DATA {
            command: MavCmd::MAV_CMD_NAV_LAND,
            target_system: 3,
            ..Default::default()
        });
        let mut s = Stepped::new();
        // Asking: acknowledged, not passed on.
        assert_eq!(s.frame(0.0, land.clone()), None);
        assert_eq!(s.names(), ["COMMAND_ACK"]);
        s.frame(0.1, count(1, 2));
        let leg = s.frame(0.2, item(0, MavCmd::MAV_CMD_NAV_LOITER_UNLIM));
        assert!(matches!(leg, Some(Instruction::Fly(l)) if l.hold_at_end));
        s.p.on_reached(2);
        // The order overtaking the acknowledgement of the hover report.
        assert_eq!(s.frame(0.3, land.clone()), Some(Instruction::Land));
        assert_eq!(s.frame(0.4, land), None, "passed on once");
        assert!(matches!(s.p.phase, Phase::Finished));
    }
}
