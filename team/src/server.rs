//! The allocation server on MAVLink over UDP: the [`Dispatcher`] behind the MAVLink mission
//! protocol, so any MAVLink node (a flight process, pymavlink, a ground station) can be a
//! vehicle of the team. Messages (all MAVLink 2, common dialect) are listed in `docs/team.md`.
//!
//! One tokio task owns the socket and the dispatcher; nothing is shared or locked. It works
//! across machines: it answers whatever address a vehicle's datagrams come from.

use crate::dispatch::{Answer, Dispatcher, Leg};
use mavlink::dialects::common::{
    MavAutopilot, MavCmd, MavFrame, MavMessage, MavMissionResult, MavMissionType, MavModeFlag,
    MavState, MavType, HEARTBEAT_DATA, MISSION_COUNT_DATA, MISSION_ITEM_INT_DATA,
};
use mavlink_bridge::codec::{decode_datagram, DecodeStats, Encoder};
use std::collections::HashMap;
use std::net::SocketAddr;
use std::time::{Duration, Instant};
use tokio::net::UdpSocket;

/// MAVLink system id of the server (a ground station's range).
pub const SERVER_SYSTEM_ID: u8 = 250;

/// Server settings.
#[derive(Debug, Clone)]
pub struct ServerConfig {
    /// System ids of the vehicles, in the order of the dispatcher's vehicles (start poses).
    pub vehicles: Vec<u8>,
    /// A vehicle silent this long has failed.
    pub silence_timeout: Duration,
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
    /// Synchronised delivery: every live vehicle is ready, this one is commanded to land.
    Land(u8),
    /// Every task done and every live vehicle home.
    Finished,
}

/// Why the server stopped.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ServerError {
    /// Socket error.
    #[error("allocation server socket: {0}")]
    Io(#[from] std::io::Error),
}

struct Peer {
    addr: SocketAddr,
    last_seen: Instant,
    /// Items of the leg being handed over.
    items: Vec<MISSION_ITEM_INT_DATA>,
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
    let mut enc = Encoder::new(SERVER_SYSTEM_ID, 190); // MAV_COMP_ID_MISSIONPLANNER
    let mut stats = DecodeStats::default();
    let mut peers: HashMap<u8, Peer> = HashMap::new();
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
        // Best effort, as MAVLink over UDP is: a lost answer makes the vehicle ask again.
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
                decode_datagram(&buf[..n], &mut stats, |f| frames.push(f));
                for f in frames {
                    let Ok(sys) = u8::try_from(f.header.system_id) else { continue };
                    let Some(v) = index_of(sys) else { continue };
                    let peer = peers.entry(sys).or_insert_with(|| Peer {
                        addr: from,
                        last_seen: Instant::now(),
                        items: Vec::new(),
                    });
                    peer.addr = from;
                    peer.last_seen = Instant::now();
                    match f.msg {
                        MavMessage::HEARTBEAT(h) => {
                            if matches!(h.system_status, MavState::MAV_STATE_EMERGENCY | MavState::MAV_STATE_FLIGHT_TERMINATION) {
                                fail(&mut dispatcher, &config, v, "emergency", &mut peers, &mut events, |to, m| send(&socket, &mut enc, m, to));
                            }
                        }
                        MavMessage::MISSION_REQUEST_LIST(r) if r.target_system == SERVER_SYSTEM_ID => {
                            let items = match dispatcher.request(v) {
                                Answer::Fly(leg) => {
                                    events(ServerEvent::Leg(sys, leg.task, leg.waypoints.len()));
                                    items_of(&leg, sys)
                                }
                                Answer::Wait | Answer::Done => Vec::new(),
                            };
                            let count = items.len() as u16;
                            if let Some(p) = peers.get_mut(&sys) {
                                p.items = items;
                            }
                            send(&socket, &mut enc, MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
                                count,
                                target_system: sys,
                                target_component: 1,
                                mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
                                ..MISSION_COUNT_DATA::default()
                            }), from);
                        }
                        MavMessage::MISSION_REQUEST_INT(r) if r.target_system == SERVER_SYSTEM_ID => {
                            if let Some(item) = peers.get(&sys).and_then(|p| p.items.get(usize::from(r.seq))) {
                                send(&socket, &mut enc, MavMessage::MISSION_ITEM_INT(item.clone()), from);
                            } else {
                                send(&socket, &mut enc, MavMessage::MISSION_ACK(mavlink::dialects::common::MISSION_ACK_DATA {
                                    target_system: sys,
                                    target_component: 1,
                                    mavtype: MavMissionResult::MAV_MISSION_INVALID_SEQUENCE,
                                    mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
                                    ..mavlink::dialects::common::MISSION_ACK_DATA::default()
                                }), from);
                            }
                        }
                        MavMessage::MISSION_ITEM_REACHED(r) => {
                            let last = peers.get(&sys).map_or(0, |p| p.items.len().saturating_sub(1));
                            if usize::from(r.seq) == last && peers.get(&sys).is_some_and(|p| !p.items.is_empty()) {
                                dispatcher.reached(v);
                                if let Some(p) = peers.get_mut(&sys) {
                                    p.items.clear();
                                }
                                events(ServerEvent::Reached(sys));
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
                for (&wsys, last) in landing.iter_mut() {
                    if last.elapsed() < Duration::from_millis(300) {
                        continue;
                    }
                    *last = Instant::now();
                    if let Some(p) = peers.get(&wsys) {
                        send(&socket, &mut enc, MavMessage::COMMAND_LONG(mavlink::dialects::common::COMMAND_LONG_DATA {
                            target_system: wsys,
                            target_component: 1,
                            command: MavCmd::MAV_CMD_NAV_LAND,
                            ..mavlink::dialects::common::COMMAND_LONG_DATA::default()
                        }), p.addr);
                    }
                }
                let silent: Vec<u8> = peers
                    .iter()
                    .filter(|(_, p)| p.last_seen.elapsed() > config.silence_timeout)
                    .map(|(&s, _)| s)
                    .collect();
                for sys in silent {
                    landing.remove(&sys);
                    if let Some(v) = index_of(sys) {
                        fail(&mut dispatcher, &config, v, "silent", &mut peers, &mut events, |to, m| send(&socket, &mut enc, m, to));
                    }
                    peers.remove(&sys);
                }
                if last_heartbeat.elapsed() >= Duration::from_secs(1) {
                    last_heartbeat = Instant::now();
                    let addrs: Vec<SocketAddr> = peers.values().map(|p| p.addr).collect();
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
            events(ServerEvent::Finished);
            return Ok(dispatcher);
        }
    }
}

/// Marks vehicle `v` failed; a re-tasked vehicle gets its new leg pushed (MISSION_COUNT, as
/// a ground station starts a mission upload).
fn fail(
    dispatcher: &mut Dispatcher,
    config: &ServerConfig,
    v: usize,
    why: &'static str,
    peers: &mut HashMap<u8, Peer>,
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
            p.items = items_of(&leg, wsys);
            events(ServerEvent::Retasked(wsys, task));
            send(
                p.addr,
                MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
                    count: p.items.len() as u16,
                    target_system: wsys,
                    target_component: 1,
                    mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
                    ..MISSION_COUNT_DATA::default()
                }),
            );
        }
    }
}
