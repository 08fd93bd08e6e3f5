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

/// A message for the driver to send: to whom, and under which system id.
#[derive(Debug, Clone, PartialEq)]
pub struct Outgoing {
    /// Where it goes.
    pub to: SocketAddr,
    /// `None`: from the server itself; `Some(sys)`: a vehicle's position relayed under its
    /// own system id, as a MAVLink router forwards a frame.
    pub relayed_from: Option<u8>,
    /// The message.
    pub msg: MavMessage,
}

/// The server's side of the mission protocol, with no I/O: frames and ticks in, messages to
/// send and [`ServerEvent`]s out, at the time the caller gives. [`serve`] drives it on a
/// socket; tests step it in time.
pub struct Session {
    dispatcher: Dispatcher,
    vehicles: Vec<u8>,
    silence_timeout: Duration,
    startup_grace: Duration,
    /// Every configured vehicle from the start: one that is never heard fails too.
    peers: HashMap<u8, Peer>,
    next_leg_id: u32,
    started: Instant,
    finished_at: Option<Instant>,
    last_heartbeat: Option<Instant>,
    /// Land commands not yet acknowledged, by system id: when each was last sent.
    landing: HashMap<u8, Instant>,
}

impl Session {
    /// A session for `dispatcher`'s vehicles (`config.vehicles`), started at `now`.
    pub fn new(dispatcher: Dispatcher, config: &ServerConfig, now: Instant) -> Self {
        let peers = config
            .vehicles
            .iter()
            .map(|&sys| {
                let peer = Peer {
                    addr: None,
                    last_seen: now,
                    items: Vec::new(),
                    leg_id: 0,
                    acked_leg: 0,
                    completed_leg: 0,
                    pushed_at: None,
                };
                (sys, peer)
            })
            .collect();
        Self {
            dispatcher,
            vehicles: config.vehicles.clone(),
            silence_timeout: config.silence_timeout,
            startup_grace: config.startup_grace,
            peers,
            next_leg_id: 1,
            started: now,
            finished_at: None,
            last_heartbeat: None,
            landing: HashMap::new(),
        }
    }

    /// The dispatcher, as the session has left it.
    pub fn into_dispatcher(self) -> Dispatcher {
        self.dispatcher
    }

    fn index_of(&self, sys: u8) -> Option<usize> {
        self.vehicles.iter().position(|&v| v == sys)
    }

    /// A frame from `from`, claiming system id `system_id`.
    pub fn on_frame(
        &mut self,
        system_id: u32,
        from: SocketAddr,
        msg: MavMessage,
        now: Instant,
        out: &mut Vec<Outgoing>,
        events: &mut impl FnMut(ServerEvent),
    ) {
        let Ok(sys) = u8::try_from(system_id) else {
            return;
        };
        let Some(v) = self.index_of(sys) else { return };
        if self.dispatcher.is_failed(v) {
            return; // declared failed: it does not come back into the plan
        }
        let Some(peer) = self.peers.get_mut(&sys) else {
            return;
        };
        peer.addr = Some(from);
        peer.last_seen = now;
        let send = |out: &mut Vec<Outgoing>, msg| {
            out.push(Outgoing {
                to: from,
                relayed_from: None,
                msg,
            });
        };
        match msg {
            MavMessage::HEARTBEAT(h) => {
                if matches!(
                    h.system_status,
                    MavState::MAV_STATE_EMERGENCY | MavState::MAV_STATE_FLIGHT_TERMINATION
                ) {
                    self.fail(v, "emergency", now, out, events);
                }
            }
            MavMessage::LOCAL_POSITION_NED(p) => {
                self.dispatcher
                    .position(v, Point::new(f64::from(p.x), f64::from(p.y)));
                for (&w, q) in &self.peers {
                    let live = self
                        .index_of(w)
                        .is_some_and(|i| !self.dispatcher.is_failed(i));
                    if let (true, true, Some(to)) = (w != sys, live, q.addr) {
                        let msg = MavMessage::LOCAL_POSITION_NED(p.clone());
                        out.push(Outgoing {
                            to,
                            relayed_from: Some(sys),
                            msg,
                        });
                    }
                }
            }
            MavMessage::MISSION_REQUEST_LIST(r) if r.target_system == SERVER_SYSTEM_ID => {
                let (items, task) = match self.dispatcher.request(v) {
                    Answer::Fly(leg) => (items_of(&leg, sys), Some(leg)),
                    Answer::Wait | Answer::Done => (Vec::new(), None),
                };
                // A repeated request while flying gets the same leg and id.
                let same = !peer.items.is_empty() && peer.items == items;
                if !same {
                    if let Some(leg) = &task {
                        events(ServerEvent::Leg(sys, leg.task, leg.waypoints.len()));
                    }
                    peer.leg_id = if items.is_empty() {
                        0
                    } else {
                        self.next_leg_id
                    };
                    if !items.is_empty() {
                        self.next_leg_id += 1;
                    }
                    peer.items = items;
                }
                send(out, count_msg(sys, peer.items.len() as u16, peer.leg_id));
            }
            MavMessage::MISSION_REQUEST_INT(r) if r.target_system == SERVER_SYSTEM_ID => {
                let msg = match peer.items.get(usize::from(r.seq)) {
                    Some(item) => MavMessage::MISSION_ITEM_INT(item.clone()),
                    None => ack_msg(
                        sys,
                        MavMissionResult::MAV_MISSION_INVALID_SEQUENCE,
                        peer.leg_id,
                    ),
                };
                send(out, msg);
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
                    self.dispatcher.reached(v);
                    peer.completed_leg = peer.leg_id;
                    peer.items.clear();
                    peer.leg_id = 0;
                    events(ServerEvent::Reached(sys));
                }
                if peer.completed_leg != 0 && (current || peer.leg_id == 0) {
                    // Acknowledge the completed leg, also when the report repeats (a lost
                    // acknowledgement).
                    let result = MavMissionResult::MAV_MISSION_ACCEPTED;
                    send(out, ack_msg(sys, result, peer.completed_leg));
                } else if peer.leg_id != 0 && peer.acked_leg != peer.leg_id {
                    // A report for a leg that was replaced: the vehicle missed the new one, so
                    // offer it again.
                    send(out, count_msg(sys, peer.items.len() as u16, peer.leg_id));
                }
            }
            MavMessage::COMMAND_ACK(a) if a.command == MavCmd::MAV_CMD_NAV_LAND => {
                self.landing.remove(&sys);
            }
            _ => {}
        }
    }

    /// The server's tick (every 200 ms in [`serve`]): offers again, re-taskings, reroutes,
    /// land commands, silent vehicles, the heartbeat.
    pub fn on_tick(
        &mut self,
        now: Instant,
        out: &mut Vec<Outgoing>,
        events: &mut impl FnMut(ServerEvent),
    ) {
        // Re-taskings not yet taken up are offered again.
        for (&wsys, p) in self.peers.iter_mut() {
            if let (Some(at), Some(to)) = (p.pushed_at, p.addr) {
                if now.duration_since(at) >= Duration::from_secs(1) && p.acked_leg != p.leg_id {
                    p.pushed_at = Some(now);
                    let msg = count_msg(wsys, p.items.len() as u16, p.leg_id);
                    out.push(Outgoing {
                        to,
                        relayed_from: None,
                        msg,
                    });
                }
            }
        }
        // Tasks nobody will ask for go to a vehicle on its way home.
        if let Some((w, leg)) = self.dispatcher.rescue_open_tasks() {
            if let Some(task) = leg.task {
                if self.push_leg(w, &leg, now, out) {
                    events(ServerEvent::Retasked(self.vehicles[w], task));
                }
            }
        }
        // A vehicle that makes no headway on its leg gets it again, from where it is.
        let elapsed_s = now.duration_since(self.started).as_secs_f64();
        for (w, leg) in self.dispatcher.reroute_stuck(elapsed_s) {
            if self.push_leg(w, &leg, now, out) {
                events(ServerEvent::Rerouted(self.vehicles[w], leg.waypoints.len()));
            }
        }
        for (&wsys, last) in self.landing.iter_mut() {
            if now.duration_since(*last) < Duration::from_millis(300) {
                continue;
            }
            *last = now;
            if let Some(to) = self.peers.get(&wsys).and_then(|p| p.addr) {
                let msg = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                    target_system: wsys,
                    target_component: 1,
                    command: MavCmd::MAV_CMD_NAV_LAND,
                    ..COMMAND_LONG_DATA::default()
                });
                out.push(Outgoing {
                    to,
                    relayed_from: None,
                    msg,
                });
            }
        }
        let silent: Vec<u8> = self
            .peers
            .iter()
            .filter(|(_, p)| match p.addr {
                Some(_) => now.duration_since(p.last_seen) > self.silence_timeout,
                None => now.duration_since(self.started) > self.startup_grace,
            })
            .map(|(&s, _)| s)
            .collect();
        for sys in silent {
            self.landing.remove(&sys);
            if let Some(v) = self.index_of(sys) {
                let heard = self.peers.get(&sys).is_some_and(|p| p.addr.is_some());
                let why = if heard { "silent" } else { "never heard" };
                self.fail(v, why, now, out, events);
            }
            self.peers.remove(&sys);
        }
        if self
            .last_heartbeat
            .is_none_or(|t| now.duration_since(t) >= Duration::from_secs(1))
        {
            self.last_heartbeat = Some(now);
            for to in self.peers.values().filter_map(|p| p.addr) {
                let msg = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                    custom_mode: 0,
                    mavtype: MavType::MAV_TYPE_GCS,
                    autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
                    base_mode: MavModeFlag::empty(),
                    system_status: MavState::MAV_STATE_ACTIVE,
                    mavlink_version: 3,
                });
                out.push(Outgoing {
                    to,
                    relayed_from: None,
                    msg,
                });
            }
        }
    }

    /// After each frame or tick: lands everyone together once all are ready, and says whether
    /// the session is over (every task done, every live vehicle landed, the linger past).
    pub fn settle(&mut self, now: Instant, events: &mut impl FnMut(ServerEvent)) -> bool {
        for w in self.dispatcher.landing_due() {
            let wsys = self.vehicles[w];
            events(ServerEvent::Land(wsys));
            // Sent on the next tick, and again until acknowledged.
            self.landing
                .insert(wsys, now.checked_sub(Duration::from_secs(1)).unwrap_or(now));
        }
        if !(self.dispatcher.finished() && self.landing.is_empty()) {
            return false;
        }
        match self.finished_at {
            None => {
                events(ServerEvent::Finished);
                self.finished_at = Some(now);
                false
            }
            // Linger a moment to acknowledge repeated reports (a lost acknowledgement).
            Some(t) => now.duration_since(t) >= LINGER,
        }
    }

    /// Offers `leg` to vehicle `w` unprompted (a re-tasking); offered again on the tick until
    /// the vehicle acknowledges it. False when `w` is no longer a peer.
    fn push_leg(&mut self, w: usize, leg: &Leg, now: Instant, out: &mut Vec<Outgoing>) -> bool {
        let sys = self.vehicles[w];
        let Some(peer) = self.peers.get_mut(&sys) else {
            return false;
        };
        peer.items = items_of(leg, sys);
        peer.leg_id = self.next_leg_id;
        self.next_leg_id += 1;
        peer.pushed_at = Some(now);
        if let Some(to) = peer.addr {
            let msg = count_msg(sys, peer.items.len() as u16, peer.leg_id);
            out.push(Outgoing {
                to,
                relayed_from: None,
                msg,
            });
        }
        true
    }

    /// Marks vehicle `v` failed; a re-tasked vehicle gets its new leg pushed (MISSION_COUNT
    /// with a new leg id, as a ground station starts a mission upload).
    fn fail(
        &mut self,
        v: usize,
        why: &'static str,
        now: Instant,
        out: &mut Vec<Outgoing>,
        events: &mut impl FnMut(ServerEvent),
    ) {
        if self.dispatcher.is_failed(v) || self.dispatcher.is_finished(v) {
            return;
        }
        events(ServerEvent::Failed(self.vehicles[v], why));
        if let Some((w, leg)) = self.dispatcher.failed(v) {
            if let Some(task) = leg.task {
                if self.push_leg(w, &leg, now, out) {
                    events(ServerEvent::Retasked(self.vehicles[w], task));
                }
            }
        }
    }
}

/// Serves `dispatcher` on `socket` until every task is done and every live vehicle is home.
/// `events` sees what happened.
///
/// # Errors
/// [`ServerError`] when the socket fails.
pub async fn serve(
    socket: UdpSocket,
    dispatcher: Dispatcher,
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
    // Relayed positions are re-encoded under the vehicle's id (signed with the server's key
    // on a signed link).
    let mut relay: HashMap<u8, Encoder> = config
        .vehicles
        .iter()
        .map(|&sys| (sys, Encoder::new(sys, 191).share_signed_by(signer.clone())))
        .collect();
    let mut session = Session::new(dispatcher, &config, Instant::now());
    let mut stats = DecodeStats::default();
    let mut buf = vec![0u8; 2048];
    let mut bytes = Vec::with_capacity(512);
    let mut frames = Vec::new();
    let mut out = Vec::new();
    let mut tick = tokio::time::interval(Duration::from_millis(200));
    loop {
        tokio::select! {
            r = socket.recv_from(&mut buf) => {
                let (n, from) = match r {
                    Ok(x) => x,
                    Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => continue,
                    Err(e) => return Err(e.into()),
                };
                decode_checked(&buf[..n], &mut stats, verifier.as_mut(), |f| frames.push(f), |f, r| {
                    events(ServerEvent::Refused(f.header.system_id, r));
                });
                for f in frames.drain(..) {
                    session.on_frame(f.header.system_id, from, f.msg, Instant::now(), &mut out, &mut events);
                }
            }
            _ = tick.tick() => session.on_tick(Instant::now(), &mut out, &mut events),
        }
        for o in out.drain(..) {
            // A relayed position goes out under its vehicle's id or not at all: under the
            // server's id it would read as the server's own position.
            let e = match o.relayed_from {
                Some(sys) => match relay.get_mut(&sys) {
                    Some(e) => e,
                    None => continue,
                },
                None => &mut enc,
            };
            bytes.clear();
            e.encode(&o.msg, &mut bytes);
            // Best effort, as MAVLink over UDP is: every exchange is repeated until answered.
            let _ = socket.try_send_to(&bytes, o.to);
        }
        if session.settle(Instant::now(), &mut events) {
            return Ok(session.into_dispatcher());
        }
    }
}

#[cfg(test)]
mod tests {
    //! The session stepped in time: frames and ticks at instants the test chooses, no socket.
    use super::*;
    use crate::alloc::Matching;
    use mavlink::dialects::common::{
        LOCAL_POSITION_NED_DATA, MISSION_ITEM_REACHED_DATA, MISSION_REQUEST_INT_DATA,
        MISSION_REQUEST_LIST_DATA,
    };
    use team_link::graph::{GraphConfig, WaypointGraph};

    const A: u8 = 1;
    const B: u8 = 2;

    fn addr(sys: u8) -> SocketAddr {
        SocketAddr::from(([127, 0, 0, 1], 20_000 + u16::from(sys)))
    }

    fn session(t0: Instant) -> Session {
        let w = world::World::from_file(
            &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("layouts/demonstration.toml"),
        )
        .expect("layout");
        let g = WaypointGraph::from_world(&w, &GraphConfig::default(), 1.5).expect("graph");
        let starts = g.starts();
        let d = Dispatcher::new(g, starts, Box::new(Matching), 1.0);
        let config = ServerConfig {
            vehicles: vec![A, B],
            silence_timeout: Duration::from_secs(3),
            startup_grace: Duration::from_secs(10),
            signing: None,
        };
        Session::new(d, &config, t0)
    }

    /// Feeds one frame from `sys`; returns what the session sends and the events.
    fn frame(
        s: &mut Session,
        sys: u8,
        msg: MavMessage,
        now: Instant,
    ) -> (Vec<Outgoing>, Vec<ServerEvent>) {
        let (mut out, mut ev) = (Vec::new(), Vec::new());
        s.on_frame(u32::from(sys), addr(sys), msg, now, &mut out, &mut |e| {
            ev.push(e)
        });
        (out, ev)
    }

    fn tick(s: &mut Session, now: Instant) -> (Vec<Outgoing>, Vec<ServerEvent>) {
        let (mut out, mut ev) = (Vec::new(), Vec::new());
        s.on_tick(now, &mut out, &mut |e| ev.push(e));
        (out, ev)
    }

    fn ask() -> MavMessage {
        MavMessage::MISSION_REQUEST_LIST(MISSION_REQUEST_LIST_DATA {
            target_system: SERVER_SYSTEM_ID,
            ..MISSION_REQUEST_LIST_DATA::default()
        })
    }

    fn count_of(out: &[Outgoing]) -> (u16, u32) {
        match out.iter().map(|o| &o.msg).next() {
            Some(MavMessage::MISSION_COUNT(c)) => (c.count, c.opaque_id),
            other => panic!("expected MISSION_COUNT, got {other:?}"),
        }
    }

    fn reached(seq: u16) -> MavMessage {
        MavMessage::MISSION_ITEM_REACHED(MISSION_ITEM_REACHED_DATA { seq })
    }

    fn acked(out: &[Outgoing], leg: u32) -> bool {
        out.iter().any(|o| {
            matches!(&o.msg, MavMessage::MISSION_ACK(a)
                if a.opaque_id == leg && a.mavtype == MavMissionResult::MAV_MISSION_ACCEPTED)
        })
    }

    #[test]
    fn a_leg_is_offered_downloaded_acknowledged_and_its_end_acknowledged_again_on_a_repeat() {
        let t0 = Instant::now();
        let mut s = session(t0);
        let (out, ev) = frame(&mut s, A, ask(), t0);
        let (count, leg) = count_of(&out);
        assert!(count > 0 && leg == 1, "first leg: {count} items, id {leg}");
        assert!(matches!(ev[..], [ServerEvent::Leg(A, Some(_), n)] if n == usize::from(count)));
        // A repeated request while flying gets the same leg and id, and no new event.
        let (out, ev) = frame(&mut s, A, ask(), t0);
        assert_eq!(count_of(&out), (count, leg));
        assert!(ev.is_empty(), "{ev:?}");
        for seq in 0..count {
            let req = MavMessage::MISSION_REQUEST_INT(MISSION_REQUEST_INT_DATA {
                seq,
                target_system: SERVER_SYSTEM_ID,
                ..MISSION_REQUEST_INT_DATA::default()
            });
            let (out, _) = frame(&mut s, A, req, t0);
            assert!(matches!(&out[0].msg, MavMessage::MISSION_ITEM_INT(i) if i.seq == seq));
        }
        let ack = MavMessage::MISSION_ACK(MISSION_ACK_DATA {
            target_system: SERVER_SYSTEM_ID,
            mavtype: MavMissionResult::MAV_MISSION_ACCEPTED,
            opaque_id: leg,
            ..MISSION_ACK_DATA::default()
        });
        let (out, _) = frame(&mut s, A, ack, t0);
        assert!(out.is_empty());
        // Reaching an item before the last is not the leg's end.
        if count > 1 {
            let (out, ev) = frame(&mut s, A, reached(0), t0);
            assert!(out.is_empty() && ev.is_empty(), "{out:?} {ev:?}");
        }
        let (out, ev) = frame(&mut s, A, reached(count - 1), t0);
        assert_eq!(ev, vec![ServerEvent::Reached(A)]);
        assert!(acked(&out, leg));
        // The acknowledgement was lost: the repeated report gets it again, and no second end.
        let (out, ev) = frame(&mut s, A, reached(count - 1), t0);
        assert!(ev.is_empty(), "{ev:?}");
        assert!(acked(&out, leg));
    }

    #[test]
    fn a_position_is_relayed_to_the_other_vehicles_under_its_own_id_only() {
        let t0 = Instant::now();
        let mut s = session(t0);
        frame(&mut s, B, ask(), t0);
        let pos = MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
            x: 1.0,
            y: 2.0,
            ..LOCAL_POSITION_NED_DATA::default()
        });
        let (out, _) = frame(&mut s, A, pos, t0);
        assert_eq!(out.len(), 1, "{out:?}");
        assert_eq!((out[0].to, out[0].relayed_from), (addr(B), Some(A)));
    }

    #[test]
    fn heartbeats_go_once_a_second_to_every_vehicle_heard() {
        let t0 = Instant::now();
        let mut s = session(t0);
        frame(&mut s, A, ask(), t0);
        let beats = |out: &[Outgoing]| {
            out.iter()
                .filter(|o| matches!(o.msg, MavMessage::HEARTBEAT(_)))
                .count()
        };
        let (out, _) = tick(&mut s, t0);
        assert_eq!(beats(&out), 1, "only A was heard");
        let (out, _) = tick(&mut s, t0 + Duration::from_millis(200));
        assert_eq!(beats(&out), 0);
        let (out, _) = tick(&mut s, t0 + Duration::from_millis(1000));
        assert_eq!(beats(&out), 1);
    }

    #[test]
    fn a_silent_vehicle_and_one_never_heard_fail_at_their_own_timeouts() {
        let t0 = Instant::now();
        let mut s = session(t0);
        frame(&mut s, A, ask(), t0);
        // B is never heard: nothing before the grace, "never heard" after it; A, heard at t0,
        // is silent past its 3 s by then.
        let (_, ev) = tick(&mut s, t0 + Duration::from_secs(2));
        assert!(
            !ev.iter().any(|e| matches!(e, ServerEvent::Failed(..))),
            "{ev:?}"
        );
        let (_, ev) = tick(&mut s, t0 + Duration::from_secs(4));
        assert!(ev.contains(&ServerEvent::Failed(A, "silent")), "{ev:?}");
        assert!(
            !ev.contains(&ServerEvent::Failed(B, "never heard")),
            "{ev:?}"
        );
        let (_, ev) = tick(&mut s, t0 + Duration::from_secs(11));
        assert!(
            ev.contains(&ServerEvent::Failed(B, "never heard")),
            "{ev:?}"
        );
        // A failed vehicle's frames are ignored: it does not come back into the plan.
        let (out, ev) = frame(&mut s, A, ask(), t0 + Duration::from_secs(12));
        assert!(out.is_empty() && ev.is_empty());
    }

    #[test]
    fn an_emergency_heartbeat_fails_the_vehicle_and_its_task_is_pushed_to_the_other() {
        let t0 = Instant::now();
        let mut s = session(t0);
        let task = |ev: &[ServerEvent]| match ev {
            [ServerEvent::Leg(_, Some(t), _)] => *t,
            other => panic!("expected a leg to a task, got {other:?}"),
        };
        let ta = task(&frame(&mut s, A, ask(), t0).1);
        let tb = task(&frame(&mut s, B, ask(), t0).1);
        assert_ne!(ta, tb);
        // The more urgent task (the lower index) is the one a failure moves to the other.
        let (lost, other, lost_task) = if ta < tb { (A, B, ta) } else { (B, A, tb) };
        // The re-tasking routes from where the other vehicle is: at its leg's first waypoint.
        let first = &s.peers[&other].items[0];
        let pos = MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
            x: first.x as f32 * 1e-4,
            y: first.y as f32 * 1e-4,
            ..LOCAL_POSITION_NED_DATA::default()
        });
        frame(&mut s, other, pos, t0);
        let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            system_status: MavState::MAV_STATE_EMERGENCY,
            ..HEARTBEAT_DATA::default()
        });
        let (out, ev) = frame(&mut s, lost, hb, t0);
        assert_eq!(
            ev,
            vec![
                ServerEvent::Failed(lost, "emergency"),
                ServerEvent::Retasked(other, lost_task)
            ]
        );
        // Pushed as a new leg (id 3, after the two asked for), offered again each second until
        // it is acknowledged.
        assert_eq!(out.len(), 1, "{out:?}");
        assert_eq!((out[0].to, count_of(&out).1), (addr(other), 3));
        let offered = |out: &[Outgoing]| {
            out.iter().any(|o| {
                o.to == addr(other)
                    && matches!(&o.msg, MavMessage::MISSION_COUNT(c) if c.opaque_id == 3)
            })
        };
        assert!(!offered(&tick(&mut s, t0 + Duration::from_millis(500)).0));
        assert!(offered(&tick(&mut s, t0 + Duration::from_millis(1100)).0));
    }
}
