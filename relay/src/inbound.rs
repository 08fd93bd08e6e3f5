//! Zenoh to iceoryx2: on the host where the flight process runs, each sample off the link,
//! checked, and published on the local service of its name as it came (sequence number and
//! stamp kept), its wake-up event signalled.

use crate::stats::StreamCounts;
use crate::{key_of, stream_of, Counted, Legs, RelayError, StreamSet, STREAMS};
use perception::samples::{DepthImage, ImuSample, LidarScan, SlamPose, VehicleStatus};
use perception::stream::Stream;
use perception::time::monotonic_now_ns;
use perception::transport::{SensorNode, SensorPayload, SensorPublisher};
use perception::wire::Wire;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;
use zenoh::sample::Locality;
use zenoh::Wait;

/// How long a receive waits before it looks at `stop` again.
const POLL: Duration = Duration::from_millis(50);

/// One stream's way in.
struct Leg<T: SensorPayload + Wire> {
    publisher: SensorPublisher<T>,
    counts: StreamCounts,
}

impl<T: SensorPayload + Wire> Leg<T> {
    fn new(node: &SensorNode, stream: Stream) -> Result<Self, RelayError> {
        Ok(Self {
            publisher: node.publisher::<T>(stream)?,
            counts: StreamCounts::new(stream),
        })
    }

    /// Publishes `bytes` if they are one valid sample; counts a refusal otherwise. `sent_ns`
    /// is when the far relay handed it on, if it said.
    fn hand_over(&mut self, bytes: &[u8], sent_ns: Option<u64>) {
        let Ok(s) = T::from_bytes(bytes) else {
            self.counts.refused += 1;
            return;
        };
        if s.validate().is_err() {
            self.counts.refused += 1;
            return;
        }
        let h = *s.header();
        match self.publisher.forward(&s) {
            Ok(()) => {
                let now = monotonic_now_ns();
                self.counts.forwarded(h.seq, h.stamp_ns, now);
                if let Some(sent) = sent_ns {
                    self.counts.crossed(sent, now);
                }
            }
            Err(_) => self.counts.failed += 1,
        }
    }
}

impl<T: SensorPayload + Wire> Counted for Leg<T> {
    fn counts(&self) -> &StreamCounts {
        &self.counts
    }
}

impl Legs<Leg<ImuSample>, Leg<LidarScan>, Leg<DepthImage>, Leg<SlamPose>, Leg<VehicleStatus>> {
    /// Hands a sample of `stream` over; false when this direction does not carry `stream`.
    fn hand_over(&mut self, stream: Stream, bytes: &[u8], sent_ns: Option<u64>) -> bool {
        fn h<T: SensorPayload + Wire>(l: &mut Option<Leg<T>>, b: &[u8], t: Option<u64>) -> bool {
            l.as_mut().map(|l| l.hand_over(b, t)).is_some()
        }
        match stream {
            Stream::Imu => h(&mut self.imu, bytes, sent_ns),
            Stream::Scan => h(&mut self.scan, bytes, sent_ns),
            Stream::DepthForward => h(&mut self.depth_forward, bytes, sent_ns),
            Stream::DepthDown => h(&mut self.depth_down, bytes, sent_ns),
            Stream::DepthUp => h(&mut self.depth_up, bytes, sent_ns),
            Stream::Pose => h(&mut self.pose, bytes, sent_ns),
            Stream::Status => h(&mut self.status, bytes, sent_ns),
        }
    }

    /// Counts a refusal of `stream`; false when this direction does not carry `stream`.
    fn refuse(&mut self, stream: Stream) -> bool {
        fn r<T: SensorPayload + Wire>(l: &mut Option<Leg<T>>) -> bool {
            l.as_mut().map(|l| l.counts.refused += 1).is_some()
        }
        match stream {
            Stream::Imu => r(&mut self.imu),
            Stream::Scan => r(&mut self.scan),
            Stream::DepthForward => r(&mut self.depth_forward),
            Stream::DepthDown => r(&mut self.depth_down),
            Stream::DepthUp => r(&mut self.depth_up),
            Stream::Pose => r(&mut self.pose),
            Stream::Status => r(&mut self.status),
        }
    }
}

/// Relays the streams `which` of vehicle `system_id` from `session` into iceoryx2 until
/// `stop` is set; returns each stream's counts (in the order of [`STREAMS`]) and how many
/// samples came on keys that are none of the streams it carries.
///
/// # Errors
/// [`RelayError`] when a service, port or the subscriber cannot be made.
pub fn run(
    system_id: u8,
    which: StreamSet,
    session: &zenoh::Session,
    stop: &AtomicBool,
) -> Result<(Vec<StreamCounts>, u64), RelayError> {
    let node = SensorNode::new(&format!("relay_in_v{system_id}"), system_id)?;
    debug_assert_eq!(STREAMS.len(), 7);
    let leg = |s: Stream| which.contains(s);
    let mut legs = Legs {
        imu: leg(Stream::Imu)
            .then(|| Leg::new(&node, Stream::Imu))
            .transpose()?,
        scan: leg(Stream::Scan)
            .then(|| Leg::new(&node, Stream::Scan))
            .transpose()?,
        depth_forward: leg(Stream::DepthForward)
            .then(|| Leg::new(&node, Stream::DepthForward))
            .transpose()?,
        depth_down: leg(Stream::DepthDown)
            .then(|| Leg::new(&node, Stream::DepthDown))
            .transpose()?,
        depth_up: leg(Stream::DepthUp)
            .then(|| Leg::new(&node, Stream::DepthUp))
            .transpose()?,
        pose: leg(Stream::Pose)
            .then(|| Leg::new(&node, Stream::Pose))
            .transpose()?,
        status: leg(Stream::Status)
            .then(|| Leg::new(&node, Stream::Status))
            .transpose()?,
    };
    // One subscriber for the vehicle's keys, one thread: the publishers stay on it. Remote
    // samples only: a relay that also sends (`--back`) must not take its own puts back in.
    let prefix = key_of(system_id, Stream::Imu);
    let prefix = prefix.trim_end_matches(Stream::Imu.name());
    let sub = session
        .declare_subscriber(format!("{prefix}*"))
        .allowed_origin(Locality::Remote)
        .wait()
        .map_err(|e| RelayError::Zenoh(e.to_string()))?;
    let mut stray = 0u64;
    let mut buf = Vec::with_capacity(DepthImage::SIZE);
    while !stop.load(Ordering::Relaxed) {
        let sample = match sub.recv_timeout(POLL) {
            Ok(Some(s)) => s,
            Ok(None) => continue,
            // The session closed under us: nothing more will come.
            Err(e) => return Err(RelayError::Zenoh(e.to_string())),
        };
        let Some(stream) = stream_of(system_id, sample.key_expr().as_str()) else {
            stray += 1;
            continue;
        };
        // Larger than any sample: refused before a byte is copied.
        if sample.payload().len() > DepthImage::SIZE {
            if !legs.refuse(stream) {
                stray += 1;
            }
            continue;
        }
        // Contiguous for the decoder (a payload may arrive in fragments); the buffer is kept.
        buf.clear();
        for slice in sample.payload().slices() {
            buf.extend_from_slice(slice);
        }
        let sent_ns = sample.attachment().and_then(|a| {
            let b: [u8; 8] = a.to_bytes().as_ref().try_into().ok()?;
            Some(u64::from_le_bytes(b))
        });
        if !legs.hand_over(stream, &buf, sent_ns) {
            stray += 1;
        }
    }
    Ok((legs.counts(), stray))
}
