//! The vehicle's side of the team layer (REFERENCE.md section 7, docs/team.md): the client of
//! the allocation server's leg protocol, the team-mates' states it relays, and the waypoint
//! graph that both a vehicle's mission and the ground's allocators route on. The ground side
//! (allocators, the exact solver, the GAT network, the server) is the `team` crate, which the
//! onboard binary does not link.

pub mod client;
pub mod graph;
pub mod mates;

/// MAVLink system id of the allocation server (a ground station's range).
pub const SERVER_SYSTEM_ID: u8 = 250;
