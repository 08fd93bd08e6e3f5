//! Sensor faults injected on purpose (`sitl --kill-sensors-at`, `--restart-sensors-after`,
//! `--stall`), for the fault matrix (`scripts/fault_matrix.py`) and the e2e tests. Times are
//! the simulation's.

use crate::sensors::{Camera, SensorSink};
use perception::samples::{DepthImage, ImuSample, LidarScan, SlamPose};
use perception::stream::Stream;

/// The streams in the order [`Gate`] keeps them.
const STREAMS: [Stream; 6] = [
    Stream::Imu,
    Stream::Scan,
    Stream::DepthForward,
    Stream::DepthDown,
    Stream::Pose,
    Stream::DepthUp,
];

/// One stream publishing nothing for a while.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stall {
    /// The stream.
    pub stream: Stream,
    /// From this simulated time, seconds.
    pub from_s: f64,
    /// For this long, seconds.
    pub for_s: f64,
}

impl std::str::FromStr for Stall {
    type Err = String;

    /// `STREAM:FROM:FOR`, e.g. `scan:25:0.5` (stream names as the services': imu, scan,
    /// depth_forward, depth_down, slam_pose, depth_up).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let mut parts = s.split(':');
        let (Some(name), Some(from), Some(dur), None) =
            (parts.next(), parts.next(), parts.next(), parts.next())
        else {
            return Err(format!("`{s}` is not STREAM:FROM_S:FOR_S"));
        };
        let stream = STREAMS
            .into_iter()
            .find(|k| k.name() == name)
            .ok_or_else(|| {
                format!(
                    "unknown stream `{name}` (one of: {})",
                    STREAMS.map(Stream::name).join(", ")
                )
            })?;
        let seconds = |v: &str| match v.parse::<f64>() {
            Ok(x) if x.is_finite() && x >= 0.0 => Ok(x),
            _ => Err(format!("`{v}` is not a time in seconds")),
        };
        Ok(Self {
            stream,
            from_s: seconds(from)?,
            for_s: seconds(dur)?,
        })
    }
}

/// Every sensor fault of one run.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SensorFaults {
    /// The publishers (and their node) die at this time, seconds.
    pub kill_at_s: Option<f64>,
    /// ... and come back this long after, as a restarted driver, seconds.
    pub restart_after_s: Option<f64>,
    /// Streams that stall.
    pub stalls: Vec<Stall>,
}

impl SensorFaults {
    /// Whether the publishers exist at `t_s`.
    pub fn publishers_alive(&self, t_s: f64) -> bool {
        match (self.kill_at_s, self.restart_after_s) {
            (None, _) => true,
            (Some(k), None) => t_s < k,
            (Some(k), Some(r)) => t_s < k || t_s >= k + r,
        }
    }

    /// Which streams are stalled at `t_s`, in [`Gate`]'s order.
    pub fn stalled(&self, t_s: f64) -> [bool; 6] {
        STREAMS.map(|k| {
            self.stalls
                .iter()
                .any(|s| s.stream == k && (s.from_s..s.from_s + s.for_s).contains(&t_s))
        })
    }
}

/// A sink that passes samples on unless their stream is stalled, or the publishers are gone.
pub(crate) struct Gate<'a, S> {
    /// Where samples go; None while the publishers are dead.
    pub inner: Option<&'a mut S>,
    /// Stalled streams, in [`STREAMS`] order.
    pub blocked: [bool; 6],
}

impl<S: SensorSink> Gate<'_, S> {
    fn open(&mut self, k: Stream) -> Option<&mut S> {
        let i = STREAMS.iter().position(|s| *s == k).unwrap_or(0);
        if self.blocked[i] {
            None
        } else {
            self.inner.as_deref_mut()
        }
    }
}

impl<S: SensorSink> SensorSink for Gate<'_, S> {
    fn imu(&mut self, s: &ImuSample) {
        if let Some(o) = self.open(Stream::Imu) {
            o.imu(s);
        }
    }
    fn scan(&mut self, s: &LidarScan) {
        if let Some(o) = self.open(Stream::Scan) {
            o.scan(s);
        }
    }
    fn depth(&mut self, camera: Camera, s: &DepthImage) {
        let k = match camera {
            Camera::Forward => Stream::DepthForward,
            Camera::Down => Stream::DepthDown,
            Camera::Up => Stream::DepthUp,
        };
        if let Some(o) = self.open(k) {
            o.depth(camera, s);
        }
    }
    fn pose(&mut self, s: &SlamPose) {
        if let Some(o) = self.open(Stream::Pose) {
            o.pose(s);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stalls_parse_and_cover_their_window() {
        let s: Stall = "scan:25:0.5".parse().expect("parses");
        assert_eq!(s.stream, Stream::Scan);
        let f = SensorFaults {
            stalls: vec![s],
            ..Default::default()
        };
        assert_eq!(f.stalled(24.9), [false; 6]);
        assert_eq!(f.stalled(25.2), [false, true, false, false, false, false]);
        assert_eq!(f.stalled(25.5), [false; 6]);
        for bad in ["scan:25", "lidar:1:1", "imu:-1:1", "imu:1:nan", "imu:1:1:1"] {
            assert!(bad.parse::<Stall>().is_err(), "{bad}");
        }
    }

    #[test]
    fn killed_publishers_come_back_only_when_restarted() {
        let mut f = SensorFaults {
            kill_at_s: Some(10.0),
            ..Default::default()
        };
        assert!(f.publishers_alive(9.9) && !f.publishers_alive(30.0));
        f.restart_after_s = Some(2.0);
        assert!(!f.publishers_alive(11.9) && f.publishers_alive(12.0));
    }
}
