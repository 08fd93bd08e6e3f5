//! The allocation server over real loopback UDP, with vehicles that speak the MAVLink mission
//! protocol (our codec, not the server's code): a whole mission, and a vehicle that goes
//! silent.

use mavlink::dialects::common::*;
use mavlink_bridge::codec::{decode_datagram, DecodeStats, Encoder};
use std::net::{SocketAddr, UdpSocket};
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use team::alloc::Matching;
use team::dispatch::Dispatcher;
use team::server::{serve, ServerConfig, ServerEvent, SERVER_SYSTEM_ID};
use team_link::graph::{GraphConfig, WaypointGraph};

fn dispatcher() -> Dispatcher {
    dispatcher_with(Box::new(Matching))
}

fn dispatcher_with(alloc: Box<dyn team::alloc::Allocator + Send>) -> Dispatcher {
    let w = world::World::from_file(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("layouts/demonstration.toml"),
    )
    .expect("layout");
    let g = WaypointGraph::from_world(&w, &GraphConfig::default(), 1.5).expect("graph");
    let starts = g.starts();
    Dispatcher::new(g, starts, alloc, 1.0)
}

/// A vehicle of the team, as a flight process would be on the wire.
struct Client {
    sock: UdpSocket,
    server: SocketAddr,
    enc: Encoder,
    sys: u8,
    stats: DecodeStats,
}

impl Client {
    fn new(sys: u8, server: SocketAddr) -> Self {
        let sock = UdpSocket::bind("127.0.0.1:0").expect("bind");
        sock.set_read_timeout(Some(Duration::from_millis(200)))
            .expect("timeout");
        Self {
            sock,
            server,
            enc: Encoder::new(sys, 1),
            sys,
            stats: DecodeStats::default(),
        }
    }

    fn send(&mut self, msg: MavMessage) {
        let mut out = Vec::new();
        self.enc.encode(&msg, &mut out);
        self.sock.send_to(&out, self.server).expect("send");
    }

    fn heartbeat(&mut self) {
        self.send(MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        }));
    }

    /// The next message from the server that `pick` accepts, within `limit`.
    fn wait<T>(
        &mut self,
        limit: Duration,
        mut pick: impl FnMut(&MavMessage) -> Option<T>,
    ) -> Option<T> {
        let start = Instant::now();
        let mut buf = [0u8; 2048];
        while start.elapsed() < limit {
            self.heartbeat();
            let Ok(n) = self.sock.recv(&mut buf) else {
                continue;
            };
            let mut found = None;
            decode_datagram(&buf[..n], &mut self.stats, |f| {
                if found.is_none() {
                    found = pick(&f.msg);
                }
            });
            if found.is_some() {
                return found;
            }
        }
        None
    }

    /// Downloads leg `id` after a MISSION_COUNT of `count`: the items, in order.
    fn download(&mut self, count: u16, id: u32) -> Vec<MISSION_ITEM_INT_DATA> {
        let mut items = Vec::new();
        for seq in 0..count {
            self.send(MavMessage::MISSION_REQUEST_INT(MISSION_REQUEST_INT_DATA {
                seq,
                target_system: SERVER_SYSTEM_ID,
                target_component: 190,
                mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
            }));
            let item = self
                .wait(Duration::from_secs(2), |m| match m {
                    MavMessage::MISSION_ITEM_INT(i) if i.seq == seq => Some(i.clone()),
                    _ => None,
                })
                .expect("item");
            items.push(item);
        }
        self.send(MavMessage::MISSION_ACK(MISSION_ACK_DATA {
            target_system: SERVER_SYSTEM_ID,
            target_component: 190,
            mavtype: MavMissionResult::MAV_MISSION_ACCEPTED,
            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
            opaque_id: id,
        }));
        items
    }

    /// Asks for the next leg: its id and items, or none (wait).
    fn ask(&mut self) -> (u32, Vec<MISSION_ITEM_INT_DATA>) {
        self.send(MavMessage::MISSION_REQUEST_LIST(
            MISSION_REQUEST_LIST_DATA {
                target_system: SERVER_SYSTEM_ID,
                target_component: 190,
                mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
            },
        ));
        let sys = self.sys;
        let (count, id) = self
            .wait(Duration::from_secs(2), |m| match m {
                MavMessage::MISSION_COUNT(c) if c.target_system == sys => {
                    Some((c.count, c.opaque_id))
                }
                _ => None,
            })
            .expect("count");
        (id, self.download(count, id))
    }

    /// Reports leg `id` done (last item `seq`) until the server acknowledges it.
    fn reached(&mut self, seq: u16, id: u32) {
        let sys = self.sys;
        for _ in 0..10 {
            self.send(MavMessage::MISSION_ITEM_REACHED(
                MISSION_ITEM_REACHED_DATA { seq },
            ));
            let acked = self.wait(Duration::from_millis(300), |m| match m {
                MavMessage::MISSION_ACK(a) if a.target_system == sys && a.opaque_id == id => {
                    Some(())
                }
                _ => None,
            });
            if acked.is_some() {
                return;
            }
        }
        panic!("leg {id} done was never acknowledged");
    }
}

/// Flies legs until a leg ends in a landing; `stop_after` legs then goes silent, if given.
/// Returns each leg's items.
fn fly(
    mut c: Client,
    stop_after: Option<usize>,
    duplicate_reports: bool,
) -> Vec<Vec<MISSION_ITEM_INT_DATA>> {
    let mut legs = Vec::new();
    let start = Instant::now();
    while start.elapsed() < Duration::from_secs(30) {
        let (id, items) = c.ask();
        if items.is_empty() {
            std::thread::sleep(Duration::from_millis(100));
            continue;
        }
        let land = items
            .last()
            .is_some_and(|i| i.command == MavCmd::MAV_CMD_NAV_LAND);
        legs.push(items.clone());
        if stop_after == Some(legs.len()) {
            return legs; // silent from here on
        }
        // "Fly" the leg; a pushed re-tasking during the flight replaces it.
        let pushed = c.wait(Duration::from_millis(150), |m| match m {
            MavMessage::MISSION_COUNT(n) if n.count > 0 && n.opaque_id != id => {
                Some((n.count, n.opaque_id))
            }
            _ => None,
        });
        let (id, items) = match pushed {
            Some((n, new_id)) => {
                let new = c.download(n, new_id);
                legs.push(new.clone());
                (new_id, new)
            }
            None => (id, items),
        };
        c.reached(items.len() as u16 - 1, id);
        if duplicate_reports {
            // A repeated report (as after a lost acknowledgement) must not count twice.
            c.reached(items.len() as u16 - 1, id);
        }
        if land && pushed.is_none() {
            return legs;
        }
    }
    legs
}

fn run_server(
    config: ServerConfig,
) -> (
    SocketAddr,
    std::thread::JoinHandle<(Dispatcher, Vec<ServerEvent>)>,
) {
    run_server_with(config, dispatcher())
}

fn run_server_with(
    config: ServerConfig,
    dispatcher: Dispatcher,
) -> (
    SocketAddr,
    std::thread::JoinHandle<(Dispatcher, Vec<ServerEvent>)>,
) {
    let std_sock = UdpSocket::bind("127.0.0.1:0").expect("bind");
    std_sock.set_nonblocking(true).expect("nonblocking");
    let addr = std_sock.local_addr().expect("addr");
    let events = Arc::new(Mutex::new(Vec::new()));
    let handle = std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .expect("runtime");
        let d = rt
            .block_on(async {
                let sock = tokio::net::UdpSocket::from_std(std_sock).expect("tokio socket");
                let ev = events.clone();
                tokio::time::timeout(
                    Duration::from_secs(40),
                    serve(sock, dispatcher, config, move |e| {
                        if let Ok(mut v) = ev.lock() {
                            v.push(e);
                        }
                    }),
                )
                .await
            })
            .expect("server finished in time")
            .expect("server ok");
        let ev = events.lock().map(|v| v.clone()).unwrap_or_default();
        (d, ev)
    });
    (addr, handle)
}

fn target_of(leg: &[MISSION_ITEM_INT_DATA]) -> (f64, f64) {
    let last = leg.last().expect("items");
    (f64::from(last.x) / 1e4, f64::from(last.y) / 1e4)
}

#[test]
fn two_vehicles_do_every_task_once_and_fly_home() {
    whole_mission(dispatcher());
}

#[test]
fn the_learned_allocator_serves_a_whole_mission_the_same_way() {
    let gat = team::gat::Gat::bundled().expect("bundled learned allocator");
    whole_mission(dispatcher_with(Box::new(gat)));
}

/// Two vehicles fly a whole mission from `dispatcher`'s server: every task once, each home.
fn whole_mission(dispatcher: Dispatcher) {
    let (addr, server) = run_server_with(
        ServerConfig {
            vehicles: vec![1, 2],
            silence_timeout: Duration::from_secs(3),
            startup_grace: Duration::from_secs(30),
            signing: None,
        },
        dispatcher,
    );
    // Vehicle 2 reports every leg twice, as after a lost acknowledgement.
    let a = std::thread::spawn(move || fly(Client::new(1, addr), None, false));
    let b = std::thread::spawn(move || fly(Client::new(2, addr), None, true));
    let (la, lb) = (a.join().expect("a"), b.join().expect("b"));
    let (d, events) = server.join().expect("server");
    assert!(events.contains(&ServerEvent::Finished), "{events:?}");
    let mut done = d.done().to_vec();
    done.sort_unstable();
    assert_eq!(done, d.graph().tasks(), "every task once");
    // Each vehicle's last leg lands at its own start; every other leg ends at a task node.
    let g = d.graph();
    for (legs, start) in [(&la, g.starts()[0]), (&lb, g.starts()[1])] {
        let home = g.nodes()[start].pos;
        let end = target_of(legs.last().expect("legs"));
        assert!((end.0 - home.north_m).abs() < 1e-3 && (end.1 - home.east_m).abs() < 1e-3);
        for leg in &legs[..legs.len() - 1] {
            let (n, e) = target_of(leg);
            assert!(g
                .tasks()
                .iter()
                .any(|&t| g.nodes()[t].pos.dist(&team_link::graph::Point::new(n, e)) < 1e-3));
        }
    }
    assert_eq!(la.len() + lb.len(), 7 + 2);
    assert_eq!(d.done().len(), 7, "no task counted twice");
}

#[test]
fn a_vehicle_never_heard_from_is_declared_failed_and_the_other_does_everything() {
    let (addr, server) = run_server(ServerConfig {
        vehicles: vec![1, 2],
        silence_timeout: Duration::from_secs(1),
        startup_grace: Duration::from_secs(2),
        signing: None,
    });
    let a = std::thread::spawn(move || fly(Client::new(1, addr), None, false));
    let la = a.join().expect("a");
    let (d, events) = server.join().expect("server");
    assert!(
        events.contains(&ServerEvent::Failed(2, "never heard")),
        "{events:?}"
    );
    assert_eq!(d.done().len(), 7);
    assert_eq!(la.len(), 7 + 1);
}

#[test]
fn a_silent_vehicles_task_goes_to_the_other() {
    let (addr, server) = run_server(ServerConfig {
        vehicles: vec![1, 2],
        silence_timeout: Duration::from_secs(1),
        startup_grace: Duration::from_secs(30),
        signing: None,
    });
    let b = std::thread::spawn(move || fly(Client::new(2, addr), Some(1), false));
    let lb = b.join().expect("b");
    let a = std::thread::spawn(move || fly(Client::new(1, addr), None, false));
    let la = a.join().expect("a");
    let (d, events) = server.join().expect("server");
    assert!(
        events.contains(&ServerEvent::Failed(2, "silent")),
        "{events:?}"
    );
    let mut done = d.done().to_vec();
    done.sort_unstable();
    assert_eq!(
        done,
        d.graph().tasks(),
        "the survivor did every task, the lost one too"
    );
    // The task vehicle 2 held when it went silent was flown by vehicle 1.
    let lost = target_of(&lb[0]);
    assert!(la.iter().any(|leg| target_of(leg) == lost), "{la:?}");
}
