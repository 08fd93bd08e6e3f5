//! The world model, shared by the simulator (`sitl`), the team layer, training and the flight
//! log's scene: one map format and one geometry, so that what the sensors see, what the planner
//! plans around and what the log draws are the same boxes.
//!
//! - [`map`]: maps (floor, boxes, goals, start poses) from TOML, collision queries, ground
//!   height, ray casts.
//! - [`rng`]: a small seeded random source (sensor noise, training, arena generation).
//! - [`arena`]: seeded arenas of corridors, offset walls, pillars, barriers, platforms and
//!   crates, for training and for validation on maps nobody picked.
//!
//! ```
//! use nalgebra::Vector3;
//! let w = world::World::default_arena();
//! let down = world::raycast(&w, &Vector3::new(1.1, 1.1, -1.0), &Vector3::new(0.0, 0.0, 1.0));
//! assert!((down.unwrap() - 1.0).abs() < 1e-9);
//! ```

pub mod arena;
pub mod map;
pub mod rng;

pub use map::{
    raycast, BoxKind, Contact, Goal, MapBox, MapError, StartPose, World, DEFAULT_ARENA_TOML,
    TEAM_MATE_HALF_WIDTH_M, TEAM_MATE_HEIGHT_M,
};
