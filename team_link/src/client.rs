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
    let mut send = |enc: &mut Encoder, msg: MavMessage| {
        out.clear();
        enc.encode(&msg, &mut out);
        // Best effort over UDP: every step is retried on a timer.
        let _ = sock.try_send_to(&out, server);
    };
    let request_item = |seq: u16| {
        MavMessage::MISSION_REQUEST_INT(MISSION_REQUEST_INT_DATA {
            seq,
            target_system: SERVER_SYSTEM_ID,
            target_component: 190,
            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
        })
    };
    // "Leg `id` downloaded", to the server.
    let accepted = |id: u32| {
        MavMessage::MISSION_ACK(MISSION_ACK_DATA {
            target_system: SERVER_SYSTEM_ID,
            target_component: 190,
            mavtype: MavMissionResult::MAV_MISSION_ACCEPTED,
            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
            opaque_id: id,
        })
    };
    let started = Instant::now();
    let mut phase = Phase::Asking { last: None };
    let mut tick = tokio::time::interval(Duration::from_millis(100));
    let mut last_heartbeat: Option<Instant> = None;
    let mut last_heard = Instant::now();
    loop {
        tokio::select! {
            _ = tick.tick() => {
                let idle = !matches!(phase, Phase::Flying(_) | Phase::Finished);
                if idle && last_heard.elapsed() >= SERVER_SILENT {
                    phase = Phase::Finished;
                    if legs.send(Instruction::ServerLost).is_err() {
                        return;
                    }
                }
                if last_heartbeat.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) {
                    last_heartbeat = Some(Instant::now());
                    send(&mut enc, MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                        custom_mode: 0,
                        mavtype: MavType::MAV_TYPE_QUADROTOR,
                        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
                        base_mode: MavModeFlag::empty(),
                        system_status: MavState::MAV_STATE_ACTIVE,
                        mavlink_version: 3,
                    }));
                }
                // Every tick (10 Hz): team-mates avoid each other from these.
                let p = *position.borrow();
                if let Some(p) = p {
                    send(&mut enc, MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                        time_boot_ms: started.elapsed().as_millis() as u32,
                        x: p.pos_ned_m[0],
                        y: p.pos_ned_m[1],
                        z: p.pos_ned_m[2],
                        vx: p.vel_ned_m_s[0],
                        vy: p.vel_ned_m_s[1],
                        vz: p.vel_ned_m_s[2],
                    }));
                }
                match &mut phase {
                    Phase::Asking { last } if last.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) => {
                        *last = Some(Instant::now());
                        send(&mut enc, MavMessage::MISSION_REQUEST_LIST(MISSION_REQUEST_LIST_DATA {
                            target_system: SERVER_SYSTEM_ID,
                            target_component: 190,
                            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
                        }));
                    }
                    Phase::Downloading { items, last, retries, .. } if last.elapsed() >= Duration::from_millis(500) => {
                        *last = Instant::now();
                        *retries += 1;
                        if *retries > DOWNLOAD_RETRIES {
                            phase = Phase::Asking { last: None };
                        } else {
                            send(&mut enc, request_item(items.len() as u16));
                        }
                    }
                    Phase::Reporting { leg, last } if last.is_none_or(|t| t.elapsed() >= Duration::from_millis(300)) => {
                        *last = Some(Instant::now());
                        send(&mut enc, MavMessage::MISSION_ITEM_REACHED(MISSION_ITEM_REACHED_DATA {
                            seq: leg.count.saturating_sub(1),
                        }));
                    }
                    _ => {}
                }
            }
            r = reached.recv() => {
                let Some(done) = r else { return };
                if let Phase::Flying(leg) = phase {
                    if leg.id == done {
                        phase = Phase::Reporting { leg, last: None };
                    }
                }
            }
            r = sock.recv_from(&mut buf) => {
                let Ok((n, from)) = r else { continue };
                if from != server {
                    continue;
                }
                let mut frames = Vec::new();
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
                if !frames.is_empty() {
                    last_heard = Instant::now();
                }
                for (from_sys, msg) in frames {
                    match msg {
                        // A team-mate's own report, relayed by the server under its id.
                        MavMessage::LOCAL_POSITION_NED(p) => {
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
                        MavMessage::MISSION_COUNT(c) if c.target_system == sys => {
                            // Nothing now (the Asking timer asks again), or done for good. A
                            // vehicle hovering ready still takes a re-tasking.
                            if c.count == 0 || matches!(phase, Phase::Finished) {
                                continue;
                            }
                            match &phase {
                                Phase::Downloading { id, .. } if *id == c.opaque_id => continue,
                                Phase::Flying(l) | Phase::Reporting { leg: l, .. } if l.id == c.opaque_id => {
                                    // Offered again: our acknowledgement was lost.
                                    send(&mut enc, accepted(l.id));
                                    continue;
                                }
                                _ => {}
                            }
                            phase = Phase::Downloading {
                                count: c.count,
                                id: c.opaque_id,
                                items: Vec::new(),
                                last: Instant::now(),
                                retries: 0,
                            };
                            send(&mut enc, request_item(0));
                        }
                        MavMessage::MISSION_ACK(a) if a.target_system == sys => {
                            match &phase {
                                Phase::Reporting { leg, .. } if a.opaque_id == leg.id
                                    && a.mavtype == MavMissionResult::MAV_MISSION_ACCEPTED => {
                                    phase = match (leg.land, leg.hold) {
                                        (true, _) => Phase::Finished,
                                        (_, true) => Phase::Ready,
                                        _ => Phase::Asking { last: None },
                                    };
                                }
                                Phase::Downloading { .. } if a.mavtype != MavMissionResult::MAV_MISSION_ACCEPTED => {
                                    // The server no longer has that leg: ask afresh.
                                    phase = Phase::Asking { last: None };
                                }
                                _ => {}
                            }
                        }
                        MavMessage::MISSION_ITEM_INT(item) if item.target_system == sys => {
                            let Phase::Downloading { count, id, items, last, retries } = &mut phase else { continue };
                            if usize::from(item.seq) != items.len() {
                                continue;
                            }
                            items.push(item);
                            *last = Instant::now();
                            *retries = 0;
                            if items.len() < usize::from(*count) {
                                let next = items.len() as u16;
                                send(&mut enc, request_item(next));
                                continue;
                            }
                            send(&mut enc, accepted(*id));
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
                            phase = Phase::Flying(LegEnd { count: *count, id: *id, land, hold });
                            if legs.send(Instruction::Fly(leg)).is_err() {
                                return;
                            }
                        }
                        MavMessage::COMMAND_LONG(c)
                            if c.target_system == sys && c.command == MavCmd::MAV_CMD_NAV_LAND =>
                        {
                            send(&mut enc, MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                                command: MavCmd::MAV_CMD_NAV_LAND,
                                result: MavResult::MAV_RESULT_ACCEPTED,
                                target_system: SERVER_SYSTEM_ID,
                                target_component: 190,
                                ..COMMAND_ACK_DATA::default()
                            }));
                            // Repeated orders (a lost ACK) are acknowledged, passed on once;
                            // an order that overtakes the acknowledgement of our hover report
                            // is as good as that acknowledgement.
                            let holding = matches!(phase, Phase::Ready)
                                || matches!(phase, Phase::Reporting { leg, .. } if leg.hold);
                            if holding {
                                phase = Phase::Finished;
                                if legs.send(Instruction::Land).is_err() {
                                    return;
                                }
                            }
                        }
                        _ => {}
                    }
                }
            }
        }
    }
}
