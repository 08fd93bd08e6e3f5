//! Companion-side MAVLink for PX4: frame codec, links by URL, vehicle state, commands with
//! acknowledgement, and a watchdog-guarded setpoint streamer.

pub mod codec;
pub mod link;
pub mod odometry;
pub mod px4;
pub mod serial;
pub mod signing;
pub mod streamer;
pub mod vehicle;

pub use link::{Link, LinkError, LinkUrl};
pub use odometry::{OdometrySender, VisionFrame, VisionPose};
pub use px4::Px4Mode;
pub use streamer::{SetpointFrame, SetpointStreamer, StreamerStatus, VelocitySetpoint};
pub use vehicle::{BridgeConfig, CommandError, Vehicle, VehicleState};
