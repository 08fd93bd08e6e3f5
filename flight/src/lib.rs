//! The onboard flight process: reads sensors over iceoryx2, estimates the state, runs guidance
//! (APF or a learned policy) under the safety layer, commands PX4 over MAVLink, and logs the
//! flight to MCAP. Nothing here links the simulator or the trainer.
//!
//! - [`config`]: the TOML configuration, checked into typed values.
//! - [`estimator`], [`safety`], [`mission`]: plain structs stepped by the loop.
//! - [`altitude`]: depth + IMU altitude with floor-change detection; [`velocity`]: the IMU's
//!   acceleration held to the SLAM pose, the horizontal velocity.
//! - [`gravity`]: the IMU's gravity against the body's down (its mounting), for the loop's
//!   pre-flight refusal and `flight doctor`.
//! - [`control`]: the sample-driven control loop thread.
//! - [`supervisor`]: the mission's phases and transitions, one pure `step` (no I/O).
//! - [`onboard`]: the supervisor's driver: connects, starts the loop, carries out the actions.
//! - [`log`], [`summary`]: MCAP flight logs and their summary. The flight draws nothing: the
//!   desk side (`sar`, crate `plots`) plots the track it records (`LoopStats::track_ned_m`).
//! - [`doctor`]: pre-flight checks of the link, the sensors and the log directory.
//! - [`vocab`]: what the loop, the decision, the log and replay share (no module cycles).

pub mod altitude;
pub mod cli;
pub mod config;
pub mod control;
pub mod decision;
pub mod doctor;
pub mod estimator;
pub mod gravity;
pub mod log;
pub mod mission;
pub mod onboard;
pub mod realtime;
pub mod replay;
pub mod safety;
pub mod summary;
pub mod supervisor;
pub mod velocity;
pub mod vocab;
