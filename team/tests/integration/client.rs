//! The real team client (`team_link::client`) against the server over loopback UDP, through a
//! relay that drops every fourth datagram each way: the protocol's repeats and
//! acknowledgements must still get every task done once and both vehicles landed together.

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use team::server::ServerEvent;
use team_link::client::{spawn, Instruction};
use tokio::net::UdpSocket;

/// Forwards between a client (on `front`) and the server, dropping every `drop_every`-th
/// datagram in each direction.
async fn lossy_relay(front: UdpSocket, server: SocketAddr, drop_every: u64) {
    let Ok(back) = UdpSocket::bind("127.0.0.1:0").await else {
        return;
    };
    let mut client: Option<SocketAddr> = None;
    let (mut a, mut b) = (vec![0u8; 2048], vec![0u8; 2048]);
    let (mut up, mut down) = (0u64, 0u64);
    loop {
        tokio::select! {
            r = front.recv_from(&mut a) => {
                let Ok((n, from)) = r else { continue };
                client = Some(from);
                up += 1;
                if up % drop_every != 0 {
                    let _ = back.send_to(&a[..n], server).await;
                }
            }
            r = back.recv_from(&mut b) => {
                let Ok((n, _)) = r else { continue };
                down += 1;
                if let (Some(c), true) = (client, down % drop_every != 0) {
                    let _ = front.send_to(&b[..n], c).await;
                }
            }
        }
    }
}

/// A vehicle that flies every leg at once: reports it done 50 ms after it arrives.
async fn vehicle(server: SocketAddr, sys: u8, landed: Arc<Mutex<Vec<u8>>>) {
    let Ok(mut c) = spawn(server, sys).await else {
        return;
    };
    while let Some(ins) = c.instructions.recv().await {
        match ins {
            Instruction::Fly(leg) => {
                tokio::time::sleep(Duration::from_millis(50)).await;
                if let Some(p) = leg.waypoints_ned_m.last() {
                    c.position.send_replace(Some(policy::obs::MoverNed {
                        pos_ned_m: *p,
                        vel_ned_m_s: [0.0; 3],
                    }));
                }
                let _ = c.reached.send(leg.id);
            }
            Instruction::Land => {
                if let Ok(mut l) = landed.lock() {
                    l.push(sys);
                }
                // Stay a little, as a landing vehicle keeps its link up.
                tokio::time::sleep(Duration::from_secs(3)).await;
                return;
            }
            Instruction::ServerLost => return,
        }
    }
}

#[test]
fn the_real_client_completes_a_mission_through_a_lossy_link() {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime");
    rt.block_on(async {
        let (server_addr, events, server) = crate::common::demonstration_server(None).await;
        let landed = Arc::new(Mutex::new(Vec::new()));
        for sys in [1u8, 2] {
            let front = UdpSocket::bind("127.0.0.1:0").await.expect("bind");
            let relay = front.local_addr().expect("addr");
            tokio::spawn(lossy_relay(front, server_addr, 4));
            tokio::spawn(vehicle(relay, sys, landed.clone()));
        }
        let d = tokio::time::timeout(Duration::from_secs(60), server)
            .await
            .expect("the server finishes despite the losses")
            .expect("server task")
            .expect("server ok");
        let mut done = d.done().to_vec();
        done.sort_unstable();
        assert_eq!(done, d.graph().tasks(), "every task once");
        let ev = events.lock().map(|v| v.clone()).unwrap_or_default();
        assert!(ev.contains(&ServerEvent::Land(1)) && ev.contains(&ServerEvent::Land(2)));
        tokio::time::sleep(Duration::from_millis(500)).await;
        let mut l = landed.lock().map(|v| v.clone()).unwrap_or_default();
        l.sort_unstable();
        assert_eq!(l, vec![1, 2], "both vehicles got the landing order");
    });
}

#[test]
fn a_silent_server_is_given_up_on_after_five_seconds() {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("runtime");
    rt.block_on(async {
        // A socket that takes the client's requests and never answers: a killed server.
        let dead = UdpSocket::bind("127.0.0.1:0").await.expect("bind");
        let addr = dead.local_addr().expect("addr");
        let mut c = spawn(addr, 7).await.expect("client");
        let started = std::time::Instant::now();
        let first = tokio::time::timeout(Duration::from_secs(10), c.instructions.recv())
            .await
            .expect("an instruction within 10 s");
        assert_eq!(first, Some(Instruction::ServerLost));
        let waited = started.elapsed();
        assert!(
            waited >= team_link::client::SERVER_SILENT,
            "given up after {waited:?}, before the silence limit"
        );
    });
}

/// Each vehicle's LOCAL_POSITION_NED reaches its team-mates through the server, under its own
/// system id, with its velocity: what the flight process's observation takes them from.
#[test]
fn positions_are_relayed_to_team_mates() {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("runtime");
    rt.block_on(async {
        let (server_addr, _events, _server) = crate::common::demonstration_server(None).await;
        let a = spawn(server_addr, 1).await.expect("client 1");
        let b = spawn(server_addr, 2).await.expect("client 2");
        let state = policy::obs::MoverNed {
            pos_ned_m: [1.25, -0.5, -1.5],
            vel_ned_m_s: [0.3, 0.1, -0.05],
        };
        a.position.send_replace(Some(state));
        let mut out = [policy::obs::MoverNed::default(); team_link::mates::MAX_MATES];
        let deadline = std::time::Instant::now() + Duration::from_secs(5);
        let mut heard = 0;
        while std::time::Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(100)).await;
            let now = perception::time::monotonic_now_ns();
            heard = b.mates.snapshot(now, 1_000_000_000, &mut out);
            if heard > 0 {
                break;
            }
        }
        assert_eq!(heard, 1, "vehicle 2 hears vehicle 1");
        assert_eq!(out[0], state);
        // Vehicle 1 reported nothing from 2 (no position yet), and never hears itself.
        let now = perception::time::monotonic_now_ns();
        assert_eq!(a.mates.snapshot(now, 1_000_000_000, &mut out), 0);
    });
}
