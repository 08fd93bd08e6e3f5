//! The team layer's ground side (REFERENCE.md section 7): on the waypoint graph built from
//! the map (`team_link::graph`), task allocators behind one interface with an exact solver as the reference and a classical
//! planner where it cannot run, the learned graph-attention allocator (`gat`), generated
//! layouts, and the metrics that compare them. The vehicle's side (the graph, the client,
//! the team-mates' states) is `team_link`'s, under that path only: the onboard binary links
//! only that crate.

pub mod alloc;
pub mod compare;
pub mod dispatch;
pub mod gat;
pub mod heuristic;
pub mod layout;
pub mod server;
