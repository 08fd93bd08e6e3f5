//! The vehicle's side of the allocation server's protocol (`docs/team.md`): one tokio task
//! that keeps a heartbeat going, asks for legs, downloads them with the mission protocol,
//! reports them done, and takes re-taskings the server pushes.

use crate::server::SERVER_SYSTEM_ID;
use mavlink::dialects::common::{
    MavAutopilot, MavCmd, MavMessage, MavMissionResult, MavMissionType, MavModeFlag, MavResult,
    MavState, MavType, COMMAND_ACK_DATA, HEARTBEAT_DATA, MISSION_ACK_DATA, MISSION_ITEM_INT_DATA,
    MISSION_ITEM_REACHED_DATA, MISSION_REQUEST_INT_DATA, MISSION_REQUEST_LIST_DATA,
};
use mavlink_bridge::codec::{decode_datagram, DecodeStats, Encoder};
use std::net::SocketAddr;
use std::time::{Duration, Instant};
use tokio::net::UdpSocket;
use tokio::sync::mpsc;

/// A leg, as the vehicle flies it.
#[derive(Debug, Clone, PartialEq)]
pub struct ClientLeg {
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
}

/// The running client: instructions come out of `instructions`; send `()` on `reached` when
/// the current leg is flown.
#[derive(Debug)]
pub struct TeamClient {
    /// Legs and landing orders from the server, in order.
    pub instructions: mpsc::UnboundedReceiver<Instruction>,
    /// Tell the client the current leg is done.
    pub reached: mpsc::UnboundedSender<()>,
    task: tokio::task::JoinHandle<()>,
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

enum Phase {
    Asking {
        last: Option<Instant>,
    },
    Downloading {
        count: u16,
        items: Vec<MISSION_ITEM_INT_DATA>,
        last: Instant,
    },
    Flying {
        count: u16,
        land: bool,
        hold: bool,
    },
    /// At the delivery point, waiting for the landing order.
    Ready,
    Finished,
}

/// Starts the client of vehicle `system_id` for the server at `server` (binds an ephemeral
/// UDP port on the matching local address).
///
/// # Errors
/// [`ClientError`] when the socket cannot be bound.
pub async fn spawn(server: SocketAddr, system_id: u8) -> Result<TeamClient, ClientError> {
    let bind: SocketAddr = if server.is_ipv4() {
        ([0, 0, 0, 0], 0).into()
    } else {
        (std::net::Ipv6Addr::UNSPECIFIED, 0).into()
    };
    let bind = if server.ip().is_loopback() {
        SocketAddr::new(server.ip(), 0)
    } else {
        bind
    };
    let sock = UdpSocket::bind(bind).await?;
    let (legs_tx, instructions) = mpsc::unbounded_channel();
    let (reached, reached_rx) = mpsc::unbounded_channel();
    let task = tokio::spawn(run(sock, server, system_id, legs_tx, reached_rx));
    Ok(TeamClient {
        instructions,
        reached,
        task,
    })
}

async fn run(
    sock: UdpSocket,
    server: SocketAddr,
    sys: u8,
    legs: mpsc::UnboundedSender<Instruction>,
    mut reached: mpsc::UnboundedReceiver<()>,
) {
    let mut enc = Encoder::new(sys, 191); // MAV_COMP_ID_ONBOARD_COMPUTER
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
    let mut phase = Phase::Asking { last: None };
    let mut tick = tokio::time::interval(Duration::from_millis(100));
    let mut last_heartbeat: Option<Instant> = None;
    loop {
        tokio::select! {
            _ = tick.tick() => {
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
                match &mut phase {
                    Phase::Asking { last } if last.is_none_or(|t| t.elapsed() >= Duration::from_secs(1)) => {
                        *last = Some(Instant::now());
                        send(&mut enc, MavMessage::MISSION_REQUEST_LIST(MISSION_REQUEST_LIST_DATA {
                            target_system: SERVER_SYSTEM_ID,
                            target_component: 190,
                            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
                        }));
                    }
                    Phase::Downloading { items, last, .. } if last.elapsed() >= Duration::from_millis(500) => {
                        *last = Instant::now();
                        send(&mut enc, request_item(items.len() as u16));
                    }
                    _ => {}
                }
            }
            r = reached.recv() => {
                let Some(()) = r else { return };
                if let Phase::Flying { count, land, hold } = phase {
                    send(&mut enc, MavMessage::MISSION_ITEM_REACHED(MISSION_ITEM_REACHED_DATA {
                        seq: count.saturating_sub(1),
                    }));
                    phase = match (land, hold) {
                        (true, _) => Phase::Finished,
                        (_, true) => Phase::Ready,
                        _ => Phase::Asking { last: None },
                    };
                }
            }
            r = sock.recv_from(&mut buf) => {
                let Ok((n, from)) = r else { continue };
                if from != server {
                    continue;
                }
                let mut frames = Vec::new();
                decode_datagram(&buf[..n], &mut stats, |f| frames.push(f.msg));
                for msg in frames {
                    match msg {
                        MavMessage::MISSION_COUNT(c) if c.target_system == sys => {
                            if c.count == 0 {
                                continue; // nothing now: the Asking timer asks again
                            }
                            if matches!(phase, Phase::Finished) {
                                continue;
                            }
                            phase = Phase::Downloading { count: c.count, items: Vec::new(), last: Instant::now() };
                            send(&mut enc, request_item(0));
                        }
                        MavMessage::MISSION_ITEM_INT(item) if item.target_system == sys => {
                            let Phase::Downloading { count, items, last } = &mut phase else { continue };
                            if usize::from(item.seq) != items.len() {
                                continue;
                            }
                            items.push(item);
                            *last = Instant::now();
                            if items.len() < usize::from(*count) {
                                let next = items.len() as u16;
                                send(&mut enc, request_item(next));
                                continue;
                            }
                            send(&mut enc, MavMessage::MISSION_ACK(MISSION_ACK_DATA {
                                target_system: SERVER_SYSTEM_ID,
                                target_component: 190,
                                mavtype: MavMissionResult::MAV_MISSION_ACCEPTED,
                                mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
                                opaque_id: 0,
                            }));
                            let last = items.last().map(|i| i.command);
                            let land = last == Some(MavCmd::MAV_CMD_NAV_LAND);
                            let hold = last == Some(MavCmd::MAV_CMD_NAV_LOITER_UNLIM);
                            let leg = ClientLeg {
                                waypoints_ned_m: items
                                    .iter()
                                    .map(|i| [i.x as f32 * 1e-4, i.y as f32 * 1e-4, i.z])
                                    .collect(),
                                land_at_end: land,
                                hold_at_end: hold,
                            };
                            let count = *count;
                            phase = Phase::Flying { count, land, hold };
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
                            // Repeated orders (a lost ACK) are acknowledged, passed on once.
                            if matches!(phase, Phase::Ready) {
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
