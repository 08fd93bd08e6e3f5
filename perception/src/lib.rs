//! Sensor samples and their transport.
//!
//! - [`samples`]: `#[repr(C)]` IMU, planar LiDAR scan, depth image and SLAM pose samples, each
//!   with a monotonic timestamp and a sequence number, and their validation.
//! - [`transport`] (feature `iceoryx`): iceoryx2 publishers and subscribers that tell fresh,
//!   stale and dead streams apart, and clean up after crashed processes.
//! - [`stream`]: what a consumer knows of a stream (newest sample, freshness), without transport.
//! - [`time`]: the CLOCK_MONOTONIC time base.
//! - [`wire`]: the samples as bytes in the documented layout (for relays and files).

pub mod samples;
pub mod stream;
pub mod time;
#[cfg(feature = "iceoryx")]
pub mod transport;
pub mod wire;
