//! The allocation server on MAVLink over UDP: the [`Dispatcher`] behind the MAVLink mission
//! protocol, so any MAVLink node (a flight process, pymavlink, a ground station) can be a
//! vehicle of the team. Messages (all MAVLink 2, common dialect) are listed in `docs/team.md`.
//!
//! One tokio task owns the socket and the dispatcher; nothing is shared or locked. It works
//! across machines: it answers whatever address a vehicle's datagrams come from.

use crate::dispatch::{Answer, Dispatcher, Leg};
use mavlink::dialects::common::{
    MavAutopilot, MavCmd, MavFrame, MavMessage, MavMissionResult, MavMissionType, MavModeFlag,
    MavState, MavType, COMMAND_LONG_DATA, HEARTBEAT_DATA, MISSION_ACK_DATA, MISSION_COUNT_DATA,
    MISSION_ITEM_INT_DATA,
};
use mavlink_bridge::codec::{decode_checked, DecodeStats, Encoder};
use mavlink_bridge::signing::{Refusal, Signer, SigningKey, Verifier};
use std::collections::HashMap;
use std::net::SocketAddr;
use std::time::{Duration, Instant};
use team_link::graph::Point;
use tokio::net::UdpSocket;

pub use team_link::SERVER_SYSTEM_ID;

/// How long the server stays after the mission is finished, answering repeats.
const LINGER: Duration = Duration::from_secs(2);

/// Server settings.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    /// System ids of the vehicles, in the order of the dispatcher's vehicles (start poses).
    pub vehicles: Vec<u8>,
    /// A vehicle silent this long has failed.
    pub silence_timeout: Duration,
    /// A vehicle never heard within this long after the server started has failed.
    pub startup_grace: Duration,
    /// With a key, the server signs what it sends and refuses every frame that is unsigned,
    /// signed with another key, or replayed ([`ServerEvent::Refused`]).
    pub signing: Option<SigningKey>,
}

/// What happened, for logs and tests.
#[derive(Debug, Clone, PartialEq)]
pub enum ServerEvent {
    /// A vehicle was sent a leg (system id, task node or `None` for home, waypoints).
    Leg(u8, Option<usize>, usize),
    /// A vehicle reported the end of its leg.
    Reached(u8),
    /// A vehicle failed (system id, why).
    Failed(u8, &'static str),
    /// A vehicle was re-tasked after a failure (system id, new task).
    Retasked(u8, usize),
    /// A vehicle stuck on its leg was sent it again, from where it is (system id,
    /// waypoints).
    Rerouted(u8, usize),
    /// Synchronised delivery: every live vehicle is ready, this one is commanded to land.
    Land(u8),
    /// Every task done and every live vehicle home.
    Finished,
    /// A frame was refused on a signed link (claimed system id, why).
    Refused(u32, Refusal),
}

/// Why the server stopped.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ServerError {
    /// Socket error.
    #[error("allocation server socket: {0}")]
    Io(#[from] std::io::Error),
}

/// One vehicle as the server sees it.
struct Peer {
    /// Where its datagrams come from (None until heard).
    addr: Option<SocketAddr>,
    last_seen: Instant,
    /// Items of its current leg.
    items: Vec<MISSION_ITEM_INT_DATA>,
    /// Id of its current leg (`opaque_id` of MISSION_COUNT), 0 for none.
    leg_id: u32,
    /// The leg id it acknowledged downloading.
    acked_leg: u32,
    /// The last leg it completed (to answer a repeated report).
    completed_leg: u32,
    /// A pushed leg (re-tasking) not yet acknowledged: when it was last offered.
    pushed_at: Option<Instant>,
}

/// Offers `leg` to vehicle `sys` unprompted (a re-tasking); offered again on the tick until
/// the vehicle acknowledges it.
fn push_leg(
    peer: &mut Peer,
    sys: u8,
    leg: &Leg,
    next_leg_id: &mut u32,
    mut send: impl FnMut(SocketAddr, MavMessage),
) {
    peer.items = items_of(leg, sys);
    peer.leg_id = *next_leg_id;
    *next_leg_id += 1;
    peer.pushed_at = Some(Instant::now());
    if let Some(addr) = peer.addr {
        send(addr, count_msg(sys, peer.items.len() as u16, peer.leg_id));
    }
}

fn items_of(leg: &Leg, target: u8) -> Vec<MISSION_ITEM_INT_DATA> {
    let n = leg.waypoints.len();
    leg.waypoints
        .iter()
        .enumerate()
        .map(|(i, p)| MISSION_ITEM_INT_DATA {
            // Local frames carry metres * 1e4 in x and y.
            x: (p.north_m * 1e4).round() as i32,
            y: (p.east_m * 1e4).round() as i32,
            z: -(leg.height_m as f32),
            seq: i as u16,
            command: match (i + 1 == n, leg.land_at_end, leg.hold_at_end) {
                (true, true, _) => MavCmd::MAV_CMD_NAV_LAND,
                (true, _, true) => MavCmd::MAV_CMD_NAV_LOITER_UNLIM,
                _ => MavCmd::MAV_CMD_NAV_WAYPOINT,
            },
            target_system: target,
            target_component: 1,
            frame: MavFrame::MAV_FRAME_LOCAL_NED,
            current: u8::from(i == 0),
            autocontinue: 1,
            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
            ..MISSION_ITEM_INT_DATA::default()
        })
        .collect()
}

fn count_msg(sys: u8, count: u16, leg_id: u32) -> MavMessage {
    MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
        count,
        target_system: sys,
        target_component: 1,
        mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
        opaque_id: leg_id,
    })
}

fn ack_msg(sys: u8, result: MavMissionResult, leg_id: u32) -> MavMessage {
    MavMessage::MISSION_ACK(MISSION_ACK_DATA {
        target_system: sys,
        target_component: 1,
        mavtype: result,
        mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
        opaque_id: leg_id,
    })
}

/// Serves `dispatcher` on `socket` until every task is done and every live vehicle is home.
/// `events` sees what happened.
///
/// # Errors
/// [`ServerError`] when the socket fails.
pub async fn serve(
    socket: UdpSocket,
    mut dispatcher: Dispatcher,
    config: ServerConfig,
    mut events: impl FnMut(ServerEvent),
) -> Result<Dispatcher, ServerError> {
    // Without a key nothing is checked, signed frames included.
    let signer = config
        .signing
        .as_ref()
        .map(|k| std::sync::Arc::new(Signer::new(k.clone(), 0)));
    let mut enc = Encoder::new(SERVER_SYSTEM_ID, 190).share_signed_by(signer.clone()); // MAV_COMP_ID_MISSIONPLANNER
    let mut verifier = config
        .signing
        .as_ref()
        .map(|k| Verifier::new(k.clone(), false));
    // Each vehicle's position is relayed to the others under its own system id, as a MAVLink
    // router forwards a frame (re-encoded: signed with the server's key on a signed link).
    let mut relay: HashMap<u8, Encoder> = config
        .vehicles
        .iter()
        .map(|&sys| (sys, Encoder::new(sys, 191).share_signed_by(signer.clone())))
        .collect();
    let mut stats = DecodeStats::default();
    let started = Instant::now();
    // Every configured vehicle from the start: one that is never heard fails too.
    let mut peers: HashMap<u8, Peer> = config
        .vehicles
        .iter()
        .map(|&sys| {
            (
                sys,
                Peer {
                    addr: None,
                    last_seen: started,
                    items: Vec::new(),
                    leg_id: 0,
                    acked_leg: 0,
                    completed_leg: 0,
                    pushed_at: None,
                },
            )
        })
        .collect();
    let mut next_leg_id = 1u32;
    let mut finished_at: Option<Instant> = None;
    let mut buf = vec![0u8; 2048];
    let mut out = Vec::with_capacity(512);
    let mut tick = tokio::time::interval(Duration::from_millis(200));
    let mut last_heartbeat = Instant::now() - Duration::from_secs(2);
    let index_of = |sys: u8| config.vehicles.iter().position(|&v| v == sys);
    // Land commands not yet acknowledged, by system id.
    let mut landing: HashMap<u8, Instant> = HashMap::new();
    let mut send = |socket: &UdpSocket, enc: &mut Encoder, msg: MavMessage, to: SocketAddr| {
        out.clear();
        enc.encode(&msg, &mut out);
        // Best effort, as MAVLink over UDP is: every exchange is repeated until answered.
        let _ = socket.try_send_to(&out, to);
    };
    loop {
        tokio::select! {
            r = socket.recv_from(&mut buf) => {
                let (n, from) = match r {
                    Ok(x) => x,
                    Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => continue,
                    Err(e) => return Err(e.into()),
                };
                let mut frames = Vec::new();
                decode_checked(&buf[..n], &mut stats, verifier.as_mut(), |f| frames.push(f), |f, r| {
                    events(ServerEvent::Refused(f.header.system_id, r));
                });
                for f in frames {
                    let Ok(sys) = u8::try_from(f.header.system_id) else { continue };
                    let Some(v) = index_of(sys) else { continue };
                    if dispatcher.is_failed(v) {
                        continue; // declared failed: it does not come back into the plan
                    }
                    let Some(peer) = peers.get_mut(&sys) else { continue };
                    peer.addr = Some(from);
                    peer.last_seen = Instant::now();
                    match f.msg {
                        MavMessage::HEARTBEAT(h) => {
                            if matches!(h.system_status, MavState::MAV_STATE_EMERGENCY | MavState::MAV_STATE_FLIGHT_TERMINATION) {
                                fail(&mut dispatcher, &config, v, "emergency", &mut peers, &mut next_leg_id, &mut events, |to, m| send(&socket, &mut enc, m, to));
                            }
                        }
                        MavMessage::LOCAL_POSITION_NED(p) => {
                            dispatcher.position(v, Point::new(f64::from(p.x), f64::from(p.y)));
                            let to: Vec<SocketAddr> = peers
                                .iter()
                                .filter(|(&w, _)| w != sys && index_of(w).is_some_and(|i| !dispatcher.is_failed(i)))
                                .filter_map(|(_, q)| q.addr)
                                .collect();
                            if let Some(e) = relay.get_mut(&sys) {
                                for addr in to {
                                    send(&socket, e, MavMessage::LOCAL_POSITION_NED(p.clone()), addr);
                                }
                            }
                        }
                        MavMessage::MISSION_REQUEST_LIST(r) if r.target_system == SERVER_SYSTEM_ID => {
                            let (items, task) = match dispatcher.request(v) {
                                Answer::Fly(leg) => (items_of(&leg, sys), Some(leg)),
                                Answer::Wait | Answer::Done => (Vec::new(), None),
                            };
                            // A repeated request while flying gets the same leg and id.
                            let same = !peer.items.is_empty() && peer.items == items;
                            if !same {
                                if let Some(leg) = &task {
                                    events(ServerEvent::Leg(sys, leg.task, leg.waypoints.len()));
                                }
                                peer.leg_id = if items.is_empty() { 0 } else { next_leg_id };
                                if !items.is_empty() {
                                    next_leg_id += 1;
                                }
                                peer.items = items;
                            }
                            let msg = count_msg(sys, peer.items.len() as u16, peer.leg_id);
                            send(&socket, &mut enc, msg, from);
                        }
                        MavMessage::MISSION_REQUEST_INT(r) if r.target_system == SERVER_SYSTEM_ID => {
                            let msg = match peer.items.get(usize::from(r.seq)) {
                                Some(item) => MavMessage::MISSION_ITEM_INT(item.clone()),
                                None => ack_msg(sys, MavMissionResult::MAV_MISSION_INVALID_SEQUENCE, peer.leg_id),
                            };
                            send(&socket, &mut enc, msg, from);
                        }
                        MavMessage::MISSION_ACK(a)
                            if a.target_system == SERVER_SYSTEM_ID
                                && a.mavtype == MavMissionResult::MAV_MISSION_ACCEPTED
                                && a.opaque_id == peer.leg_id =>
                        {
                            peer.acked_leg = a.opaque_id;
                            peer.pushed_at = None;
                        }
                        MavMessage::MISSION_ITEM_REACHED(r) => {
                            let last = peer.items.len().saturating_sub(1);
                            let current = peer.leg_id != 0 && peer.acked_leg == peer.leg_id;
                            if current && usize::from(r.seq) == last {
                                dispatcher.reached(v);
                                peer.completed_leg = peer.leg_id;
                                peer.items.clear();
                                peer.leg_id = 0;
                                events(ServerEvent::Reached(sys));
                            }
                            if peer.completed_leg != 0 && (current || peer.leg_id == 0) {
                                // Acknowledge the completed leg, also when the report repeats
                                // (a lost acknowledgement).
                                let msg = ack_msg(sys, MavMissionResult::MAV_MISSION_ACCEPTED, peer.completed_leg);
                                send(&socket, &mut enc, msg, from);
                            } else if peer.leg_id != 0 && peer.acked_leg != peer.leg_id {
                                // A report for a leg that was replaced: the vehicle missed the
                                // new one, so offer it again.
                                let msg = count_msg(sys, peer.items.len() as u16, peer.leg_id);
                                send(&socket, &mut enc, msg, from);
                            }
                        }
                        MavMessage::COMMAND_ACK(a) if a.command == MavCmd::MAV_CMD_NAV_LAND => {
                            landing.remove(&sys);
                        }
                        _ => {}
                    }
                }
            }
            _ = tick.tick() => {
                // Re-taskings not yet taken up are offered again.
                for (&wsys, p) in peers.iter_mut() {
                    if let (Some(at), Some(addr)) = (p.pushed_at, p.addr) {
                        if at.elapsed() >= Duration::from_secs(1) && p.acked_leg != p.leg_id {
                            p.pushed_at = Some(Instant::now());
                            send(&socket, &mut enc, count_msg(wsys, p.items.len() as u16, p.leg_id), addr);
                        }
                    }
                }
                // Tasks nobody will ask for go to a vehicle on its way home.
                if let Some((w, leg)) = dispatcher.rescue_open_tasks() {
                    let wsys = config.vehicles[w];
                    if let (Some(task), Some(p)) = (leg.task, peers.get_mut(&wsys)) {
                        events(ServerEvent::Retasked(wsys, task));
                        push_leg(p, wsys, &leg, &mut next_leg_id, |to, m| send(&socket, &mut enc, m, to));
                    }
                }
                // A vehicle that makes no headway on its leg gets it again, from where it is.
                for (w, leg) in dispatcher.reroute_stuck(started.elapsed().as_secs_f64()) {
                    let wsys = config.vehicles[w];
                    if let Some(p) = peers.get_mut(&wsys) {
                        events(ServerEvent::Rerouted(wsys, leg.waypoints.len()));
                        push_leg(p, wsys, &leg, &mut next_leg_id, |to, m| send(&socket, &mut enc, m, to));
                    }
                }
                for (&wsys, last) in landing.iter_mut() {
                    if last.elapsed() < Duration::from_millis(300) {
                        continue;
                    }
                    *last = Instant::now();
                    if let Some(addr) = peers.get(&wsys).and_then(|p| p.addr) {
                        send(&socket, &mut enc, MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                            target_system: wsys,
                            target_component: 1,
                            command: MavCmd::MAV_CMD_NAV_LAND,
                            ..COMMAND_LONG_DATA::default()
                        }), addr);
                    }
                }
                let silent: Vec<u8> = peers
                    .iter()
                    .filter(|(_, p)| match p.addr {
                        Some(_) => p.last_seen.elapsed() > config.silence_timeout,
                        None => started.elapsed() > config.startup_grace,
                    })
                    .map(|(&s, _)| s)
                    .collect();
                for sys in silent {
                    landing.remove(&sys);
                    if let Some(v) = index_of(sys) {
                        let why = if peers.get(&sys).is_some_and(|p| p.addr.is_some()) { "silent" } else { "never heard" };
                        fail(&mut dispatcher, &config, v, why, &mut peers, &mut next_leg_id, &mut events, |to, m| send(&socket, &mut enc, m, to));
                    }
                    peers.remove(&sys);
                }
                if last_heartbeat.elapsed() >= Duration::from_secs(1) {
                    last_heartbeat = Instant::now();
                    let addrs: Vec<SocketAddr> = peers.values().filter_map(|p| p.addr).collect();
                    for a in addrs {
                        send(&socket, &mut enc, MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                            custom_mode: 0,
                            mavtype: MavType::MAV_TYPE_GCS,
                            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
                            base_mode: MavModeFlag::empty(),
                            system_status: MavState::MAV_STATE_ACTIVE,
                            mavlink_version: 3,
                        }), a);
                    }
                }
            }
        }
        // After a leg's end or a failure: land everyone together once all are ready.
        for w in dispatcher.landing_due() {
            let wsys = config.vehicles[w];
            events(ServerEvent::Land(wsys));
            // Sent on the next tick, and again until acknowledged.
            landing.insert(wsys, Instant::now() - Duration::from_secs(1));
        }
        if dispatcher.finished() && landing.is_empty() {
            match finished_at {
                None => {
                    events(ServerEvent::Finished);
                    finished_at = Some(Instant::now());
                }
                // Linger a moment to acknowledge repeated reports (a lost acknowledgement).
                Some(t) if t.elapsed() >= LINGER => return Ok(dispatcher),
                Some(_) => {}
            }
        }
    }
}

/// Marks vehicle `v` failed; a re-tasked vehicle gets its new leg pushed (MISSION_COUNT with a
/// new leg id, as a ground station starts a mission upload).
#[allow(clippy::too_many_arguments)] // one call site pattern, all state of the serve loop
fn fail(
    dispatcher: &mut Dispatcher,
    config: &ServerConfig,
    v: usize,
    why: &'static str,
    peers: &mut HashMap<u8, Peer>,
    next_leg_id: &mut u32,
    events: &mut impl FnMut(ServerEvent),
    mut send: impl FnMut(SocketAddr, MavMessage),
) {
    let sys = config.vehicles[v];
    if dispatcher.is_failed(v) || dispatcher.is_finished(v) {
        return;
    }
    events(ServerEvent::Failed(sys, why));
    if let Some((w, leg)) = dispatcher.failed(v) {
        let wsys = config.vehicles[w];
        if let (Some(task), Some(p)) = (leg.task, peers.get_mut(&wsys)) {
            events(ServerEvent::Retasked(wsys, task));
            push_leg(p, wsys, &leg, next_leg_id, &mut send);
        }
    }
}
