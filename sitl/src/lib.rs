//! Kinematic multicopter stand-in that speaks MAVLink the way PX4 SITL does. Its world (maps,
//! boxes, ray casts) is the `world` crate's.
//!
//! - [`vehicle`]: the kinematic model (first-order velocity lag, acceleration limits, ground).
//! - [`commander`]: PX4's arming, flight modes, offboard rules and failsafes.
//! - [`estimate`]: what the autopilot believes (its estimate, off the truth as PX4 SIH's is).
//! - [`sim`]: the lockstep simulation ([`sim::Sim::step`] advances the world; nothing else does).
//! - [`endpoint`]: the MAVLink endpoint, free of sockets and clocks.
//! - [`runner`]: the real-time runner on PX4 SITL's UDP ports.
//! - [`faults`]: sensor faults injected on purpose (killed, restarted, stalled publishers).
//! - [`follow`]: follow mode, the sensors rendered from an autopilot's ground truth (PX4 SIH).
//!
//! ```
//! use sitl::sim::{Sim, SimConfig};
//! use world::World;
//! let mut sim = Sim::new(World::default_arena(), SimConfig::default()).unwrap();
//! sim.run_for(1.0);
//! assert!((sim.now_s() - 1.0).abs() < 1e-9);
//! ```

pub mod cli;
pub mod commander;
pub mod endpoint;
pub mod estimate;
pub mod faults;
pub mod follow;
pub mod geo;
pub mod params;
pub mod runner;
pub mod sensors;
pub mod sim;
pub mod slam_drift;
pub mod truth_log;
pub mod vehicle;
