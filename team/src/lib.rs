//! The team layer (REFERENCE.md section 7): a waypoint graph built from the map, task
//! allocators behind one interface with an exact solver as the reference and a classical
//! planner where it cannot run, the learned graph-attention allocator (`gat`), generated
//! layouts, and the metrics that compare them.

pub mod alloc;
pub mod client;
pub mod compare;
pub mod dispatch;
pub mod gat;
pub mod graph;
pub mod heuristic;
pub mod layout;
pub mod mates;
pub mod server;
