//! What a consumer knows about one sensor stream: the newest valid sample, when it arrived,
//! and whether the stream is fresh. No transport here, so the flight loop and its replay
//! (`flight replay`, which feeds logged samples) keep this state the same way.

use crate::samples::{DepthImage, ImuSample, LidarScan, SampleHeader, SlamPose, VehicleStatus};
use std::time::Duration;

/// A vehicle's streams and their nominal periods: its sensors', which the flight process
/// reads, and the flight process's own status, which it publishes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stream {
    /// IMU, 200 Hz.
    Imu,
    /// Planar LiDAR scan, 10 Hz.
    Scan,
    /// Forward depth camera, 30 Hz.
    DepthForward,
    /// Downward depth camera, 30 Hz.
    DepthDown,
    /// Upward multizone time-of-flight ranger (an 8 x 8 depth image), 15 Hz; optional: a
    /// vehicle without one flies on the other streams.
    DepthUp,
    /// SLAM pose, 30 Hz.
    Pose,
    /// The flight process's status ([`VehicleStatus`]), 10 Hz: for ground stations.
    Status,
}

impl Stream {
    /// Last segment of the service name.
    pub fn name(self) -> &'static str {
        match self {
            Stream::Imu => "imu",
            Stream::Scan => "scan",
            Stream::DepthForward => "depth_forward",
            Stream::DepthDown => "depth_down",
            Stream::DepthUp => "depth_up",
            Stream::Pose => "slam_pose",
            Stream::Status => "status",
        }
    }

    /// Nominal sample period.
    pub fn period(self) -> Duration {
        match self {
            Stream::Imu => Duration::from_millis(5),
            Stream::Scan | Stream::Status => Duration::from_millis(100),
            Stream::DepthUp => Duration::from_micros(66_667),
            Stream::DepthForward | Stream::DepthDown | Stream::Pose => {
                Duration::from_micros(33_333)
            }
        }
    }

    /// Full service name for vehicle `system_id`.
    pub fn service_name(self, system_id: u8) -> String {
        format!("sar/v{system_id}/{}", self.name())
    }
}

/// How recent a stream's data is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Freshness {
    /// The last sample arrived within three periods.
    Fresh,
    /// The last sample is older than three periods.
    Stale,
    /// No publisher is connected, or nothing arrived for twenty periods.
    Dead,
    /// Nothing has arrived yet.
    NeverSeen,
}

/// Counters of a subscriber.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StreamStats {
    /// Valid samples received.
    pub received: u64,
    /// Samples rejected by validation.
    pub rejected: u64,
    /// Gaps in the sequence numbers (samples lost or dropped).
    pub gaps: u64,
}

/// Sample types that carry a [`SampleHeader`].
pub trait Stamped {
    /// The header of the sample.
    fn header(&self) -> &SampleHeader;
}

macro_rules! stamped {
    ($t:ty) => {
        impl Stamped for $t {
            fn header(&self) -> &SampleHeader {
                &self.header
            }
        }
    };
}
stamped!(ImuSample);
stamped!(LidarScan);
stamped!(DepthImage);
stamped!(SlamPose);
stamped!(VehicleStatus);

/// The newest valid sample of one stream and its arrival time.
#[derive(Debug, Clone)]
pub struct StreamState<T> {
    period_ns: u64,
    last: Option<T>,
    last_arrival_ns: Option<u64>,
}

impl<T: Stamped + Copy> StreamState<T> {
    /// The state of `stream` (its nominal period sets the freshness limits), nothing seen yet.
    pub fn new(stream: Stream) -> Self {
        Self {
            period_ns: stream.period().as_nanos() as u64,
            last: None,
            last_arrival_ns: None,
        }
    }

    /// Takes a valid sample that arrived at `now_ns` (CLOCK_MONOTONIC); returns true when its
    /// sequence number skips some (samples lost on the way).
    pub fn accept(&mut self, sample: &T, now_ns: u64) -> bool {
        let gap = self
            .last
            .as_ref()
            .is_some_and(|p| sample.header().seq > p.header().seq + 1);
        self.last = Some(*sample);
        self.last_arrival_ns = Some(now_ns);
        gap
    }

    /// The newest valid sample ever taken.
    pub fn latest(&self) -> Option<&T> {
        self.last.as_ref()
    }

    /// Freshness at `now_ns`; `publisher_connected` is whether anyone still publishes it.
    pub fn freshness(&self, now_ns: u64, publisher_connected: bool) -> Freshness {
        let Some(at) = self.last_arrival_ns else {
            return Freshness::NeverSeen;
        };
        let age = now_ns.saturating_sub(at);
        if age > 20 * self.period_ns || !publisher_connected {
            Freshness::Dead
        } else if age > 3 * self.period_ns {
            Freshness::Stale
        } else {
            Freshness::Fresh
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn freshness_ages_and_a_lost_publisher_is_dead() {
        let mut s = StreamState::<ImuSample>::new(Stream::Imu);
        assert_eq!(s.freshness(0, true), Freshness::NeverSeen);
        let mut imu = ImuSample::default();
        assert!(!s.accept(&imu, 1_000_000));
        assert_eq!(s.freshness(10_000_000, true), Freshness::Fresh);
        assert_eq!(s.freshness(20_000_000, true), Freshness::Stale);
        assert_eq!(s.freshness(200_000_000, true), Freshness::Dead);
        assert_eq!(s.freshness(2_000_000, false), Freshness::Dead);
        imu.header.seq = 3;
        assert!(s.accept(&imu, 2_000_000), "seq 0 -> 3 skips two");
        assert_eq!(s.latest().map(|i| i.header.seq), Some(3));
    }
}
