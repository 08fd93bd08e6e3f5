//! The team layer's ground side (REFERENCE.md section 7): on the waypoint graph built from
//! the map (`team_link::graph`), task allocators behind one interface with an exact solver as the reference and a classical
//! planner where it cannot run, the learned graph-attention allocator (`gat`), generated
//! layouts, and the metrics that compare them.

pub mod alloc;
pub mod compare;
pub mod dispatch;
pub mod gat;
pub mod heuristic;
pub mod layout;
pub mod server;

// The vehicle's side lives in `team_link` (the onboard binary links only that); the ground
// plans on the same graph and tests its server against the same client.
pub use team_link::{client, graph, mates};
