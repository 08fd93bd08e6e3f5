//! The onboard flight process: reads sensors over iceoryx2, estimates the state, runs guidance
//! (APF now, the learned policy later) under the safety layer, commands PX4 over MAVLink, and
//! logs the flight to MCAP.
//!
//! - [`config`]: the TOML configuration, checked into typed values.
//! - [`estimator`], [`safety`], [`mission`]: plain structs stepped by the loop.
//! - [`altitude`]: depth + IMU altitude with floor-change detection (not wired in yet).
//! - [`control`]: the sample-driven control loop thread.
//! - [`onboard`]: the supervisor that connects, arms, takes off, hands over to the loop, lands.
//! - [`log`], [`summary`], [`plot`]: MCAP flight logs, their summary, a plan-view plot.
//! - [`launch`]: the main job, starting the bundled SITL as a second process.

pub mod altitude;
pub mod altitude_eval;
pub mod config;
pub mod control;
pub mod estimator;
pub mod launch;
pub mod log;
pub mod mission;
pub mod onboard;
pub mod plot;
pub mod safety;
pub mod summary;
pub mod train;
