//! ROS 2 sensor topics into the vehicle's iceoryx2 sensor services, so that the flight process
//! flies on the drivers people already run (`realsense2_camera`, `rplidar_ros`, an IMU node,
//! slam_toolbox, ...), unchanged and without DDS in it (issue 28).
//!
//! - [`msg`]: the ROS 2 messages as their CDR layout is on the wire, ROS 2's DDS names;
//! - [`frames`]: ROS's ENU/FLU frames to our NED/FRD, in one place;
//! - [`clock`]: ROS stamps onto CLOCK_MONOTONIC, stamps that jump or run back refused;
//! - [`convert`]: messages to samples (units, encodings, sizes), or the reason not;
//! - [`config`]: topics, QoS, mountings, the map's frame, the state topics;
//! - [`inputs`]: what becomes of one message of a stream, from DDS or a recording;
//! - [`play`]: a rosbag2 recording (MCAP, CDR) played into the services as its drivers would;
//! - [`out`]: our samples as ROS 2 messages, for a simulator that stands in for the drivers;
//! - [`bridge`]: the thread that reads DDS, publishes iceoryx2, and sends the state (and,
//!   with `[sensors_out]`, a simulator's sensors) out.
//!
//! DDS/RTPS is RustDDS's (pure Rust, ROS 2's default wire protocol, no ROS installation);
//! the messages are typed here with serde rather than through `ros2-client`, whose node and
//! graph layer the bridge does not need (it reads and writes plain topics).

pub mod bridge;
pub mod clock;
pub mod config;
pub mod convert;
pub mod frames;
pub mod inputs;
pub mod msg;
pub mod out;
pub mod play;
