//! iceoryx2 to Zenoh: on the host whose drivers publish, every sample of the vehicle's
//! streams, as it is, put on the Zenoh key of the same name.

use crate::stats::StreamCounts;
use crate::{key_of, Counted, Legs, RelayError, StreamSet, STREAMS};
use perception::samples::{DepthImage, ImuSample, LidarScan, SlamPose, VehicleStatus};
use perception::stream::Stream;
use perception::time::monotonic_now_ns;
use perception::transport::{SensorNode, SensorPayload, SensorSubscriber};
use perception::wire::Wire;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::Wait;

/// How long the loop sleeps on the IMU's wake-up event before it looks at the other streams
/// anyway (they signal too, but one listener is watched: the others wait at most this).
const WAKE_EVERY: Duration = Duration::from_millis(1);
/// The same without the IMU (a vehicle sending its status): the status signals, and nothing
/// else it carries is as fast.
const WAKE_EVERY_SLOW: Duration = Duration::from_millis(10);

/// One stream's way out: its iceoryx2 subscriber and its Zenoh publisher.
struct Leg<T: SensorPayload + Wire> {
    sub: SensorSubscriber<T>,
    publisher: zenoh::pubsub::Publisher<'static>,
    counts: StreamCounts,
}

impl<T: SensorPayload + Wire> Leg<T> {
    fn new(
        node: &SensorNode,
        session: &zenoh::Session,
        stream: Stream,
    ) -> Result<Self, RelayError> {
        // The IMU first and unbatched: the estimator integrates it, and a sample held back
        // for a batch is a late sample. Images may wait behind it.
        let priority = match stream {
            Stream::Imu => Priority::RealTime,
            Stream::Pose | Stream::Status => Priority::InteractiveHigh,
            Stream::Scan => Priority::DataHigh,
            _ => Priority::Data,
        };
        let publisher = session
            .declare_publisher(key_of(node.system_id(), stream))
            .express(true)
            .priority(priority)
            // A link that cannot keep up drops the newest, rather than the relay blocking
            // behind it and every stream aging: the sequence numbers tell the far side.
            .congestion_control(CongestionControl::Drop)
            .wait()
            .map_err(|e| RelayError::Zenoh(e.to_string()))?;
        Ok(Self {
            sub: node.subscriber::<T>(stream)?,
            publisher,
            counts: StreamCounts::new(stream),
        })
    }

    /// Puts every sample that is waiting.
    fn pump(&mut self) {
        let (publisher, counts) = (&self.publisher, &mut self.counts);
        let before = self.sub.stats().rejected;
        self.sub.receive_each(|s| {
            let h = *s.header();
            // Zenoh takes the payload as owned bytes (it queues them): one buffer per sample.
            // The attachment is this hand-over's time, for the far side's link latency.
            let now = monotonic_now_ns();
            match publisher
                .put(s.to_bytes())
                .attachment(now.to_le_bytes().to_vec())
                .wait()
            {
                Ok(()) => counts.forwarded(h.seq, h.stamp_ns, now),
                Err(_) => counts.failed += 1,
            }
        });
        self.counts.refused += self.sub.stats().rejected - before;
    }
}

impl<T: SensorPayload + Wire> Counted for Leg<T> {
    fn counts(&self) -> &StreamCounts {
        &self.counts
    }
}

impl Legs<Leg<ImuSample>, Leg<LidarScan>, Leg<DepthImage>, Leg<SlamPose>, Leg<VehicleStatus>> {
    fn pump(&mut self) {
        fn p<T: SensorPayload + Wire>(l: &mut Option<Leg<T>>) {
            if let Some(l) = l {
                l.pump();
            }
        }
        p(&mut self.imu);
        p(&mut self.pose);
        p(&mut self.scan);
        p(&mut self.depth_forward);
        p(&mut self.depth_down);
        p(&mut self.depth_up);
        p(&mut self.status);
    }
}

/// Relays the streams `which` of vehicle `system_id` from iceoryx2 onto `session` until
/// `stop` is set; returns each stream's counts (in the order of [`STREAMS`]).
///
/// # Errors
/// [`RelayError`] when a service, port or publisher cannot be made, or the wait fails.
pub fn run(
    system_id: u8,
    which: StreamSet,
    session: &zenoh::Session,
    stop: &AtomicBool,
) -> Result<Vec<StreamCounts>, RelayError> {
    let node = SensorNode::new(&format!("relay_out_v{system_id}"), system_id)?;
    let leg = |s: Stream| which.contains(s);
    let mut legs = Legs {
        imu: leg(Stream::Imu)
            .then(|| Leg::new(&node, session, Stream::Imu))
            .transpose()?,
        scan: leg(Stream::Scan)
            .then(|| Leg::new(&node, session, Stream::Scan))
            .transpose()?,
        depth_forward: leg(Stream::DepthForward)
            .then(|| Leg::new(&node, session, Stream::DepthForward))
            .transpose()?,
        depth_down: leg(Stream::DepthDown)
            .then(|| Leg::new(&node, session, Stream::DepthDown))
            .transpose()?,
        depth_up: leg(Stream::DepthUp)
            .then(|| Leg::new(&node, session, Stream::DepthUp))
            .transpose()?,
        pose: leg(Stream::Pose)
            .then(|| Leg::new(&node, session, Stream::Pose))
            .transpose()?,
        status: leg(Stream::Status)
            .then(|| Leg::new(&node, session, Stream::Status))
            .transpose()?,
    };
    // Woken by the fastest stream carried: the IMU's event, else the first one's.
    let Some(first) = which.iter().next() else {
        return Ok(Vec::new());
    };
    let (woken_by, every) = if leg(Stream::Imu) {
        (Stream::Imu, WAKE_EVERY)
    } else {
        (first, WAKE_EVERY_SLOW)
    };
    debug_assert_eq!(STREAMS[0], Stream::Imu);
    let wake = node.wake_listener(woken_by)?;
    while !stop.load(Ordering::Relaxed) {
        wake.wait(every)?;
        legs.pump();
    }
    Ok(legs.counts())
}
