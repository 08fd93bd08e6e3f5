//! A signed team mission under attack. The server and two real clients share a key; each
//! client talks to the server through a relay that also plays an attacker on the path (its
//! datagrams arrive from the server's address, as a spoofed source would). Through the whole
//! mission it injects, towards the vehicle:
//! - the server's own signed datagrams of the first leg, replayed;
//! - a forged NAV_LAND, signed with another key;
//! - an unsigned re-task (MISSION_COUNT and MISSION_ITEM_INT of a leg the server never made);
//!
//! and towards the server an unsigned "leg done" report in the vehicle's name. Every one must
//! be refused and counted, and the mission must carry on to every task done once and both
//! vehicles landed together.

use mavlink::dialects::common::{
    MavCmd, MavFrame, MavMessage, MavMissionType, COMMAND_LONG_DATA, MISSION_COUNT_DATA,
    MISSION_ITEM_INT_DATA, MISSION_ITEM_REACHED_DATA,
};
use mavlink_bridge::codec::Encoder;
use mavlink_bridge::signing::{Refusal, Signer, SigningKey};
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use team::server::{ServerEvent, SERVER_SYSTEM_ID};
use team_link::client::{spawn_signed, Instruction};
use tokio::net::UdpSocket;

const FORGED_LEG: u32 = 0xBAD;

/// Each client's refusal counts at the end: (system id, (unsigned, bad signature, replayed)).
type Refusals = Arc<Mutex<Vec<(u8, (u64, u64, u64))>>>;

fn key() -> SigningKey {
    SigningKey::from_bytes(core::array::from_fn(|i| i as u8 ^ 0xC3))
}

/// Frames the attacker sends: as the server (unsigned, or signed with the wrong key).
fn forged(sys: u8) -> Vec<Vec<u8>> {
    let mut unsigned = Encoder::new(SERVER_SYSTEM_ID, 190);
    let wrong = Encoder::new(SERVER_SYSTEM_ID, 190)
        .signed(Arc::new(Signer::new(SigningKey::from_bytes([0x11; 32]), 0)));
    let land = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        command: MavCmd::MAV_CMD_NAV_LAND,
        target_system: sys,
        target_component: 191,
        ..COMMAND_LONG_DATA::default()
    });
    let count = MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
        count: 1,
        target_system: sys,
        target_component: 191,
        mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
        opaque_id: FORGED_LEG,
    });
    let item = MavMessage::MISSION_ITEM_INT(MISSION_ITEM_INT_DATA {
        seq: 0,
        x: 900_000,
        y: 900_000,
        z: -1.5,
        command: MavCmd::MAV_CMD_NAV_WAYPOINT,
        frame: MavFrame::MAV_FRAME_LOCAL_NED,
        target_system: sys,
        target_component: 191,
        mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
        ..MISSION_ITEM_INT_DATA::default()
    });
    let mut out = Vec::new();
    let mut buf = Vec::new();
    for (enc, msg) in [(&wrong, &land), (&unsigned, &count), (&unsigned, &item)] {
        let mut b = [0u8; mavlink_bridge::codec::MAX_FRAME_LEN];
        if let Some(n) = enc.encode_into(msg, &mut b) {
            out.push(b[..n].to_vec());
        }
    }
    // Also an unsigned copy of the forged landing.
    unsigned.encode(&land, &mut buf);
    out.push(buf);
    out
}

/// Relays between one client (on `front`) and the server, recording what the server sends and
/// injecting forgeries and replays every 200 ms once the first leg has gone down.
async fn attacking_relay(front: UdpSocket, server: SocketAddr, sys: u8, injected: Arc<AtomicU64>) {
    let Ok(back) = UdpSocket::bind("127.0.0.1:0").await else {
        return;
    };
    let mut client: Option<SocketAddr> = None;
    let (mut a, mut b) = (vec![0u8; 2048], vec![0u8; 2048]);
    let mut recorded: Vec<Vec<u8>> = Vec::new();
    let mut tick = tokio::time::interval(Duration::from_millis(200));
    let forgeries = forged(sys);
    let mut fake_report = Vec::new();
    Encoder::new(sys, 191).encode(
        &MavMessage::MISSION_ITEM_REACHED(MISSION_ITEM_REACHED_DATA { seq: 0 }),
        &mut fake_report,
    );
    loop {
        tokio::select! {
            r = front.recv_from(&mut a) => {
                let Ok((n, from)) = r else { continue };
                client = Some(from);
                let _ = back.send_to(&a[..n], server).await;
            }
            r = back.recv_from(&mut b) => {
                let Ok((n, _)) = r else { continue };
                // The first leg's download, signed by the server: material for replays.
                if recorded.len() < 12 {
                    recorded.push(b[..n].to_vec());
                }
                if let Some(c) = client {
                    let _ = front.send_to(&b[..n], c).await;
                }
            }
            _ = tick.tick() => {
                let Some(c) = client else { continue };
                if recorded.len() < 4 {
                    continue;
                }
                for d in recorded.iter().chain(&forgeries) {
                    let _ = front.send_to(d, c).await;
                    injected.fetch_add(1, Ordering::Relaxed);
                }
                let _ = back.send_to(&fake_report, server).await;
            }
        }
    }
}

/// A vehicle that flies every leg at once; records every instruction it gets.
async fn vehicle(
    server: SocketAddr,
    sys: u8,
    log: Arc<Mutex<Vec<(u8, Instruction)>>>,
    refused: Refusals,
) {
    let Ok(mut c) = spawn_signed(server, sys, Some(key())).await else {
        return;
    };
    while let Some(ins) = c.instructions.recv().await {
        if let Ok(mut l) = log.lock() {
            l.push((sys, ins.clone()));
        }
        match ins {
            Instruction::Fly(leg) => {
                tokio::time::sleep(Duration::from_millis(100)).await;
                if let Some(p) = leg.waypoints_ned_m.last() {
                    c.position.send_replace(Some(policy::obs::MoverNed {
                        pos_ned_m: *p,
                        vel_ned_m_s: [0.0; 3],
                    }));
                }
                let _ = c.reached.send(leg.id);
            }
            Instruction::Land => {
                tokio::time::sleep(Duration::from_secs(2)).await;
                break;
            }
            Instruction::ServerLost => break,
        }
    }
    if let Ok(mut r) = refused.lock() {
        r.push((sys, c.refused.get()));
    }
}

#[test]
fn forged_unsigned_and_replayed_commands_are_refused_and_the_mission_carries_on() {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime");
    rt.block_on(async {
        let (server_addr, events, server) = crate::common::demonstration_server(Some(key())).await;
        let log = Arc::new(Mutex::new(Vec::new()));
        let refused = Arc::new(Mutex::new(Vec::new()));
        let injected = Arc::new(AtomicU64::new(0));
        let mut vehicles = Vec::new();
        for sys in [1u8, 2] {
            let front = UdpSocket::bind("127.0.0.1:0").await.expect("bind");
            let relay = front.local_addr().expect("addr");
            tokio::spawn(attacking_relay(front, server_addr, sys, injected.clone()));
            vehicles.push(tokio::spawn(vehicle(
                relay,
                sys,
                log.clone(),
                refused.clone(),
            )));
        }
        let d = tokio::time::timeout(Duration::from_secs(90), server)
            .await
            .expect("the server finishes under attack")
            .expect("server task")
            .expect("server ok");
        for v in vehicles {
            let _ = tokio::time::timeout(Duration::from_secs(10), v).await;
        }
        let mut done = d.done().to_vec();
        done.sort_unstable();
        assert_eq!(done, d.graph().tasks(), "every task once");
        let ev = events.lock().map(|v| v.clone()).unwrap_or_default();
        let log = log.lock().map(|v| v.clone()).unwrap_or_default();
        assert!(injected.load(Ordering::Relaxed) > 20, "the attack ran");
        for sys in [1u8, 2] {
            let legs_sent = ev
                .iter()
                .filter(|e| matches!(e, ServerEvent::Leg(s, ..) if *s == sys))
                .count();
            let flown: Vec<u32> = log
                .iter()
                .filter_map(|(s, i)| match i {
                    Instruction::Fly(l) if *s == sys => Some(l.id),
                    _ => None,
                })
                .collect();
            assert!(
                !flown.contains(&FORGED_LEG),
                "vehicle {sys} took the forged leg"
            );
            assert_eq!(
                flown.len(),
                legs_sent,
                "vehicle {sys} flew exactly the legs the server sent (replays refused): {flown:?}"
            );
            let lands = log
                .iter()
                .filter(|(s, i)| *s == sys && *i == Instruction::Land)
                .count();
            assert_eq!(
                lands, 1,
                "vehicle {sys} landed once, when the server said so"
            );
            assert!(ev.contains(&ServerEvent::Land(sys)));
        }
        let refused = refused.lock().map(|v| v.clone()).unwrap_or_default();
        assert_eq!(refused.len(), 2, "both clients reported");
        for (sys, (unsigned, bad, replayed)) in refused {
            assert!(unsigned > 0, "vehicle {sys}: unsigned re-task refused");
            assert!(bad > 0, "vehicle {sys}: forged NAV_LAND refused");
            assert!(replayed > 0, "vehicle {sys}: replayed leg refused");
        }
        let server_refused = ev
            .iter()
            .filter(|e| matches!(e, ServerEvent::Refused(_, Refusal::Unsigned)))
            .count();
        assert!(
            server_refused > 0,
            "the server refused the unsigned reports"
        );
    });
}
