//! The relay: a vehicle's services (`sar/v{id}/...`) carried between iceoryx2 on one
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
//! The same relay carries the other way what a ground station watches: the flight process's
//! status (`sar/v{id}/status`, 10 Hz), from the vehicle to the desk (`--back status`).
//!
//! Its own binary, so the flight binary links no Zenoh (issue 29).

pub mod inbound;
pub mod link;
pub mod outbound;
pub mod stats;

use perception::stream::Stream;

/// Every stream a relay can carry, in the order its counts are reported: the sensors, then
/// the flight process's status (what the vehicle sends a ground station).
pub const STREAMS: [Stream; 7] = [
    Stream::Imu,
    Stream::Scan,
    Stream::DepthForward,
    Stream::DepthDown,
    Stream::DepthUp,
    Stream::Pose,
    Stream::Status,
];

/// A vehicle's sensor streams, what the desk sends the vehicle (the upward ranger is
/// optional: absent, it carries nothing): all of [`STREAMS`] but the status.
pub const SENSORS: &[Stream] = STREAMS.as_slice().split_at(6).0;

/// The streams one direction of a relay carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StreamSet(u8);

impl StreamSet {
    /// Nothing.
    pub const NONE: Self = Self(0);

    /// The six sensor streams.
    pub fn sensors() -> Self {
        SENSORS.iter().copied().fold(Self::NONE, Self::with)
    }

    /// This set and `s`.
    pub fn with(self, s: Stream) -> Self {
        Self(self.0 | Self::bit(s))
    }

    /// Whether `s` is in it.
    pub fn contains(self, s: Stream) -> bool {
        self.0 & Self::bit(s) != 0
    }

    /// Whether it is empty.
    pub fn is_empty(self) -> bool {
        self.0 == 0
    }

    /// Its streams, in the order of [`STREAMS`].
    pub fn iter(self) -> impl Iterator<Item = Stream> {
        STREAMS.into_iter().filter(move |&s| self.contains(s))
    }

    fn bit(s: Stream) -> u8 {
        let i = STREAMS.iter().position(|&t| t == s).unwrap_or(0);
        1 << i
    }

    /// From the command line: `sensors`, `status`, `none`, or stream names (`imu,scan`),
    /// comma-separated.
    ///
    /// # Errors
    /// [`RelayError::Streams`] naming what is not a stream.
    pub fn parse(text: &str) -> Result<Self, RelayError> {
        let mut set = Self::NONE;
        for word in text.split(',').map(str::trim) {
            set = match word {
                "sensors" => Self(set.0 | Self::sensors().0),
                "none" => set,
                w => match STREAMS.into_iter().find(|s| s.name() == w) {
                    Some(s) => set.with(s),
                    None => return Err(RelayError::Streams(w.to_string())),
                },
            };
        }
        Ok(set)
    }
}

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
    /// A stream name that is none of [`STREAMS`].
    #[error("stream {0:?}: expected sensors, status, none or a stream name ({names})", names = STREAMS.map(|s| s.name()).join(", "))]
    Streams(String),
    /// An endpoint is not one the relay speaks (`tcp/ADDRESS:PORT`).
    #[error("endpoint {0}: expected tcp/ADDRESS:PORT")]
    Endpoint(String),
}

/// Something that counts one stream (either direction's leg).
trait Counted {
    fn counts(&self) -> &stats::StreamCounts;
}

/// One leg per stream, of either direction, each present when the direction carries it:
/// `I` the IMU's, `S` the scan's, `D` each depth image's, `P` the pose's, `V` the status's.
struct Legs<I, S, D, P, V> {
    imu: Option<I>,
    scan: Option<S>,
    depth_forward: Option<D>,
    depth_down: Option<D>,
    depth_up: Option<D>,
    pose: Option<P>,
    status: Option<V>,
}

impl<I: Counted, S: Counted, D: Counted, P: Counted, V: Counted> Legs<I, S, D, P, V> {
    /// The counts of each stream carried, in the order of [`STREAMS`].
    fn counts(&self) -> Vec<stats::StreamCounts> {
        fn c<T: Counted>(l: &Option<T>) -> Option<stats::StreamCounts> {
            l.as_ref().map(|l| l.counts().clone())
        }
        [
            c(&self.imu),
            c(&self.scan),
            c(&self.depth_forward),
            c(&self.depth_down),
            c(&self.depth_up),
            c(&self.pose),
            c(&self.status),
        ]
        .into_iter()
        .flatten()
        .collect()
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
        assert_eq!(key_of(1, Stream::Status), "sar/v1/status");
        for s in STREAMS {
            assert_eq!(stream_of(2, &key_of(2, s)), Some(s));
            assert_eq!(stream_of(1, &key_of(2, s)), None, "another vehicle's");
        }
        assert_eq!(stream_of(1, "sar/v1/imu/extra"), None);
    }

    #[test]
    fn stream_sets_parse_from_the_command_line() {
        let sensors = StreamSet::parse("sensors").expect("sensors");
        assert_eq!(sensors.iter().collect::<Vec<_>>(), SENSORS);
        assert!(!sensors.contains(Stream::Status));
        let status = StreamSet::parse("status").expect("status");
        assert_eq!(status.iter().collect::<Vec<_>>(), [Stream::Status]);
        assert!(StreamSet::parse("none").expect("none").is_empty());
        let two = StreamSet::parse("imu, slam_pose").expect("two");
        assert_eq!(two.iter().collect::<Vec<_>>(), [Stream::Imu, Stream::Pose]);
        let e = StreamSet::parse("imu,lidar").expect_err("lidar");
        assert!(e.to_string().contains("\"lidar\""), "{e}");
    }
}
