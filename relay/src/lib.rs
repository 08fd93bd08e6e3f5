//! The relay: one vehicle's sensor services (`sar/v{id}/...`) carried between iceoryx2 on one
//! host and Zenoh on the network, so that the simulator on the desk and the flight process on
//! the companion computer, two hosts, see the same streams.
//!
//! - [`outbound`]: on the host whose drivers (or SITL) publish: every sample of every stream,
//!   as it is, put on the Zenoh key of the same name (`sar/v1/imu`, ...), its bytes in the
//!   layout of `perception/LAYOUT.md`;
//! - [`inbound`]: on the host where the flight process runs: each sample taken off Zenoh,
//!   checked (size, validation), and published on the local iceoryx2 service of its name with
//!   its sequence number and stamp kept, its wake-up event signalled. The flight process is
//!   unchanged; when the relay or the link dies, its streams go stale and then dead, and the
//!   flight process's own failsafes act (hover, then land).
//! - [`link`]: the Zenoh session: explicit endpoints only (no multicast or gossip scouting:
//!   nothing is sent to addresses nobody named), with user/password authentication from a key
//!   file, so that a peer without the key is refused at the handshake and sees nothing.
//! - [`stats`]: per-stream counts and latencies (stamp to hand-over), with their median and
//!   p99, printed and written as JSON when the relay stops.
//!
//! Its own binary, so the flight binary links no Zenoh (issue 29).

pub mod inbound;
pub mod link;
pub mod outbound;
pub mod stats;

use perception::stream::Stream;

/// The streams a relay carries (the upward ranger is optional: absent, it carries nothing).
pub const STREAMS: [Stream; 6] = [
    Stream::Imu,
    Stream::Scan,
    Stream::DepthForward,
    Stream::DepthDown,
    Stream::DepthUp,
    Stream::Pose,
];

/// Errors of the relay.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RelayError {
    /// iceoryx2 refused (node, service or port).
    #[error(transparent)]
    Transport(#[from] perception::transport::TransportError),
    /// Zenoh refused (session, publisher, subscriber, a put).
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// The key file could not be read or is malformed.
    #[error("key file {path}: {reason}")]
    KeyFile {
        /// Its path.
        path: String,
        /// What is wrong.
        reason: String,
    },
    /// An endpoint is not one the relay speaks (`tcp/ADDRESS:PORT`).
    #[error("endpoint {0}: expected tcp/ADDRESS:PORT")]
    Endpoint(String),
}

/// Something that counts one stream (either direction's leg).
trait Counted {
    fn counts(&self) -> &stats::StreamCounts;
}

/// One leg per stream, of either direction: `I` the IMU's, `S` the scan's, `D` each depth
/// image's, `P` the pose's.
struct Legs<I, S, D, P> {
    imu: I,
    scan: S,
    depth_forward: D,
    depth_down: D,
    depth_up: D,
    pose: P,
}

impl<I: Counted, S: Counted, D: Counted, P: Counted> Legs<I, S, D, P> {
    /// Each stream's counts, in the order of [`STREAMS`].
    fn counts(&self) -> Vec<stats::StreamCounts> {
        vec![
            self.imu.counts().clone(),
            self.scan.counts().clone(),
            self.depth_forward.counts().clone(),
            self.depth_down.counts().clone(),
            self.depth_up.counts().clone(),
            self.pose.counts().clone(),
        ]
    }
}

/// The Zenoh key of `stream` for vehicle `system_id`: the iceoryx2 service's name.
pub fn key_of(system_id: u8, stream: Stream) -> String {
    stream.service_name(system_id)
}

/// The stream a key names for vehicle `system_id`, if it is one of [`STREAMS`].
pub fn stream_of(system_id: u8, key: &str) -> Option<Stream> {
    STREAMS
        .into_iter()
        .find(|&s| key == key_of(system_id, s).as_str())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_the_service_names_and_read_back() {
        assert_eq!(key_of(3, Stream::Imu), "sar/v3/imu");
        assert_eq!(key_of(1, Stream::Pose), "sar/v1/slam_pose");
        for s in STREAMS {
            assert_eq!(stream_of(2, &key_of(2, s)), Some(s));
            assert_eq!(stream_of(1, &key_of(2, s)), None, "another vehicle's");
        }
        assert_eq!(stream_of(1, "sar/v1/imu/extra"), None);
    }
}
