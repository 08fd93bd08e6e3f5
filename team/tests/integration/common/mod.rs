//! Shared by the tests that run real clients against the server.

#![allow(dead_code)]

use std::net::SocketAddr;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use team::alloc::Planned;
use team::dispatch::Dispatcher;
use team::server::{serve, ServerConfig, ServerError, ServerEvent};
use team_link::graph::{GraphConfig, WaypointGraph};
use tokio::net::UdpSocket;

/// What the server recorded, in order.
pub type Events = Arc<Mutex<Vec<ServerEvent>>>;

/// Starts the server on the demonstration layout (vehicles 1 and 2, the exact plan,
/// synchronised landing) on a loopback port, recording its events; `signing` as given.
pub async fn demonstration_server(
    signing: Option<mavlink_bridge::signing::SigningKey>,
) -> (
    SocketAddr,
    Events,
    tokio::task::JoinHandle<Result<Dispatcher, ServerError>>,
) {
    let w = world::World::from_file(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("layouts/demonstration.toml"),
    )
    .expect("layout");
    let g = WaypointGraph::from_world(&w, &GraphConfig::default(), 1.5).expect("graph");
    let starts = g.starts();
    let plan = Planned::new(&g, &starts, &g.tasks()).expect("plan");
    let d = Dispatcher::new(g, starts, Box::new(plan), 1.0).with_sync_landing(true);
    let sock = UdpSocket::bind("127.0.0.1:0").await.expect("bind");
    let addr = sock.local_addr().expect("addr");
    let events: Events = Arc::new(Mutex::new(Vec::new()));
    let ev = events.clone();
    let server = tokio::spawn(serve(
        sock,
        d,
        ServerConfig {
            vehicles: vec![1, 2],
            silence_timeout: Duration::from_secs(3),
            startup_grace: Duration::from_secs(30),
            signing,
        },
        move |e| {
            if let Ok(mut v) = ev.lock() {
                v.push(e);
            }
        },
    ));
    (addr, events, server)
}
