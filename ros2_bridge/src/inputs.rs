//! What the bridge does with a ROS 2 message of one of its streams, wherever it came from
//! (DDS, [`crate::bridge`]; a recording, [`crate::play`]): its stamp onto our clock, in order
//! for its stream ([`crate::clock`]), the conversion ([`crate::convert`]), the publish on the
//! vehicle's iceoryx2 service, every outcome counted.

use crate::clock::{ClockMap, Order, StampError};
use crate::config::Config;
use crate::convert::{self, Refusal};
use crate::frames::{MapFrame, Mount};
use crate::msg;
use perception::samples::{DepthImage, ImuSample, LidarScan, SlamPose};
use perception::time::monotonic_now_ns;
use perception::transport::{SensorNode, SensorPayload, SensorPublisher, Stream, TransportError};
use serde::Serialize;
use std::collections::BTreeMap;

/// One stream's counts.
#[derive(Debug, Clone, Default, Serialize)]
pub struct StreamCounts {
    /// Messages taken in.
    pub received: u64,
    /// Samples published on iceoryx2.
    pub published: u64,
    /// Refusals by reason.
    pub refused: BTreeMap<String, u64>,
    /// Messages that could not be decoded (a type that does not match).
    pub undecodable: u64,
    /// Scans: beams read as REP 117 says (no return, too close, erroneous).
    pub special_ranges: [u64; 3],
    /// Arrival to publish, microseconds (the bridge's own time per message), kept up to a
    /// million messages.
    #[serde(skip)]
    pub handling_us: Vec<u32>,
    /// Mapped stamp to publish: the sample's age when the flight process can take it.
    #[serde(skip)]
    pub age_us: Vec<u32>,
}

impl StreamCounts {
    fn refuse(&mut self, why: impl std::fmt::Display) {
        *self.refused.entry(why.to_string()).or_default() += 1;
    }

    fn timed(&mut self, arrival_ns: u64, stamp_ns: u64) {
        if self.handling_us.len() < 1_000_000 {
            let now = monotonic_now_ns();
            let us = |d: u64| u32::try_from(d / 1000).unwrap_or(u32::MAX);
            self.handling_us.push(us(now.saturating_sub(arrival_ns)));
            self.age_us.push(us(now.saturating_sub(stamp_ns)));
        }
    }

    /// The median and 99th percentile of `v`, microseconds.
    pub fn quantiles(v: &[u32]) -> Option<(u32, u32)> {
        if v.is_empty() {
            return None;
        }
        let mut s = v.to_vec();
        s.sort_unstable();
        let at = |q: f64| s[((q * (s.len() - 1) as f64).round() as usize).min(s.len() - 1)];
        Some((at(0.5), at(0.99)))
    }
}

/// Counts of every stream, by our stream's name, and the clock offset.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Counts {
    /// By stream (`imu`, `scan`, `depth_forward`, `depth_down`, `slam_pose`).
    pub streams: BTreeMap<&'static str, StreamCounts>,
    /// CLOCK_MONOTONIC minus ROS time, ns, as last estimated.
    pub clock_offset_ns: Option<i64>,
    /// Statuses sent out as ROS 2 topics.
    pub state_out: u64,
    /// Sensor samples sent out as ROS 2 messages (`[sensors_out]`).
    pub sensors_out: u64,
}

/// The two depth cameras, by index.
pub const FORWARD: usize = 0;
/// The downward camera.
pub const DOWN: usize = 1;
const CAMERA_NAMES: [&str; 2] = ["depth_forward", "depth_down"];

/// One camera's publisher and its last camera info.
struct CameraOut {
    out: SensorPublisher<DepthImage>,
    last_info: Option<msg::CameraInfo>,
    order: Order,
}

/// The vehicle's sensor side of the bridge.
pub struct Inputs {
    _node: SensorNode,
    clock: ClockMap,
    imu: Option<(Mount, SensorPublisher<ImuSample>, Order)>,
    scan: Option<(Mount, SensorPublisher<LidarScan>, Order)>,
    cameras: [Option<CameraOut>; 2],
    pose: Option<(MapFrame, SensorPublisher<SlamPose>, Order)>,
    /// What happened to every message.
    pub counts: Counts,
}

impl Inputs {
    /// The publishers of every stream `config` names, on vehicle `config.system_id`.
    ///
    /// # Errors
    /// [`TransportError`] when iceoryx2 refuses a node or a port.
    pub fn open(config: &Config) -> Result<Self, TransportError> {
        let node = SensorNode::new(
            &format!("ros2-bridge-v{}", config.system_id),
            config.system_id,
        )?;
        let camera = |on: bool, s: Stream| -> Result<Option<CameraOut>, TransportError> {
            on.then(|| {
                Ok(CameraOut {
                    out: node.publisher(s)?,
                    last_info: None,
                    order: Order::default(),
                })
            })
            .transpose()
        };
        Ok(Self {
            clock: ClockMap::default(),
            imu: config
                .imu
                .as_ref()
                .map(|(_, m)| {
                    Ok::<_, TransportError>((*m, node.publisher(Stream::Imu)?, Order::default()))
                })
                .transpose()?,
            scan: config
                .scan
                .as_ref()
                .map(|(_, m)| {
                    Ok::<_, TransportError>((*m, node.publisher(Stream::Scan)?, Order::default()))
                })
                .transpose()?,
            cameras: [
                camera(config.depth_forward.is_some(), Stream::DepthForward)?,
                camera(config.depth_down.is_some(), Stream::DepthDown)?,
            ],
            pose: config
                .pose
                .as_ref()
                .map(|p| {
                    Ok::<_, TransportError>((
                        p.map_frame,
                        node.publisher(Stream::Pose)?,
                        Order::default(),
                    ))
                })
                .transpose()?,
            counts: Counts::default(),
            _node: node,
        })
    }

    /// The clock's offset in use (ROS time to ours).
    pub fn clock(&self) -> &ClockMap {
        &self.clock
    }

    fn stream(&mut self, name: &'static str) -> &mut StreamCounts {
        self.counts.streams.entry(name).or_default()
    }

    /// A message of `name` that could not be decoded.
    pub fn undecodable(&mut self, name: &'static str) {
        self.stream(name).undecodable += 1;
    }

    /// An IMU message that arrived at `at` (CLOCK_MONOTONIC ns).
    pub fn imu(&mut self, m: &msg::Imu, at: u64) {
        let Some((mount, out, order)) = &mut self.imu else {
            return;
        };
        let c = self.counts.streams.entry("imu").or_default();
        c.received += 1;
        let s = stamp_of(&mut self.clock, order, &m.header, at)
            .map_err(Refusal::from)
            .and_then(|t| convert::imu(m, mount, t));
        publish(c, at, s, out, order);
    }

    /// A scan.
    pub fn scan(&mut self, m: &msg::LaserScan, at: u64) {
        let Some((mount, out, order)) = &mut self.scan else {
            return;
        };
        let c = self.counts.streams.entry("scan").or_default();
        c.received += 1;
        let s = stamp_of(&mut self.clock, order, &m.header, at)
            .map_err(Refusal::from)
            .and_then(|t| convert::scan(m, mount, t))
            .map(|(s, notes)| {
                c.special_ranges[0] += u64::from(notes.no_return);
                c.special_ranges[1] += u64::from(notes.too_close);
                c.special_ranges[2] += u64::from(notes.erroneous);
                s
            });
        publish(c, at, s, out, order);
    }

    /// A camera info of camera `cam` ([`FORWARD`] or [`DOWN`]): kept for its images.
    pub fn camera_info(&mut self, cam: usize, m: msg::CameraInfo) {
        if let Some(Some(c)) = self.cameras.get_mut(cam) {
            c.last_info = Some(m);
        }
    }

    /// A depth image of camera `cam`.
    pub fn image(&mut self, cam: usize, m: &msg::Image, at: u64) {
        let Some(Some(cam_out)) = self.cameras.get_mut(cam) else {
            return;
        };
        let name = CAMERA_NAMES[cam.min(1)];
        let c = self.counts.streams.entry(name).or_default();
        c.received += 1;
        let d = stamp_of(&mut self.clock, &cam_out.order, &m.header, at)
            .map_err(Refusal::from)
            .and_then(|t| convert::depth(m, cam_out.last_info.as_ref(), t, name));
        publish(c, at, d, &mut cam_out.out, &mut cam_out.order);
    }

    /// A SLAM pose with its position variance (the largest of x, y, z; None: none given).
    pub fn pose(&mut self, h: &msg::Header, p: &msg::Pose, variance_m2: Option<f64>, at: u64) {
        let Some((map, out, order)) = &mut self.pose else {
            return;
        };
        let c = self.counts.streams.entry("slam_pose").or_default();
        c.received += 1;
        let map = *map;
        let s = stamp_of(&mut self.clock, order, h, at)
            .map_err(Refusal::from)
            .and_then(|t| {
                let q = match variance_m2 {
                    None => 1.0,
                    Some(v) => {
                        convert::quality_of(v).ok_or(Refusal::NonFinite("pose covariance"))?
                    }
                };
                convert::pose(p, map, q, t)
            });
        publish(c, at, s, out, order);
    }

    /// The counts, with the clock's offset.
    pub fn finish(mut self) -> Counts {
        self.counts.clock_offset_ns = self.clock.offset_ns().and_then(|o| i64::try_from(o).ok());
        self.counts
    }
}

/// The largest position variance of a 6 x 6 pose covariance, m^2.
pub fn position_variance(cov: &msg::Fixed<36>) -> f64 {
    let c = &cov.0;
    if [c[0], c[7], c[14]].iter().any(|v| v.is_nan()) {
        return f64::NAN;
    }
    c[0].max(c[7]).max(c[14])
}

/// The message's stamp on our clock, checked to be in order for its stream (kept as its
/// order only once the sample is published: [`publish`]).
fn stamp_of(
    clock: &mut ClockMap,
    order: &Order,
    h: &msg::Header,
    arrival_ns: u64,
) -> Result<u64, StampError> {
    let t = clock.map(h.stamp, arrival_ns)?;
    order.check(t)?;
    Ok(t)
}

fn publish<T: SensorPayload>(
    c: &mut StreamCounts,
    arrival_ns: u64,
    sample: Result<T, Refusal>,
    out: &mut SensorPublisher<T>,
    order: &mut Order,
) {
    match sample {
        Ok(s) => match out.publish(&s) {
            Ok(()) => {
                let stamp_ns = perception::stream::Stamped::header(&s).stamp_ns;
                order.keep(stamp_ns);
                c.published += 1;
                c.timed(arrival_ns, stamp_ns);
            }
            Err(e) => c.refuse(format!("publish: {e}")),
        },
        Err(r) => c.refuse(reason(&r)),
    }
}

/// A refusal's kind, for counting (the reason without the values that vary).
fn reason(r: &Refusal) -> String {
    match r {
        Refusal::Stamp(StampError::Jump(_)) => "stamp far from its arrival".into(),
        Refusal::Size(_) => "image size disagrees".into(),
        Refusal::TooLarge(_) => "image far too large".into(),
        _ => r.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scan_at(stamp_s: f64, beams: usize) -> msg::LaserScan {
        let inc = std::f32::consts::TAU / 360.0;
        msg::LaserScan {
            header: msg::Header {
                stamp: msg::Time {
                    sec: stamp_s as i32,
                    nanosec: ((stamp_s.fract()) * 1e9) as u32,
                },
                ..msg::Header::default()
            },
            angle_min: -std::f32::consts::PI,
            angle_max: std::f32::consts::PI - inc,
            angle_increment: inc,
            range_min: 0.15,
            range_max: 12.0,
            ranges: vec![5.0; beams],
            ..msg::LaserScan::default()
        }
    }

    /// A bad message stamped after good ones still on their way (a driver's bad frame, sent
    /// while the relay is behind) costs itself only: the good ones behind it are published.
    #[test]
    fn a_refused_message_does_not_move_its_streams_order_on() {
        let config =
            Config::from_toml("domain_id = 0\nsystem_id = 233\n[scan]\ntopic = \"/scan\"\n")
                .expect("config");
        let mut inputs = Inputs::open(&config).expect("iceoryx2");
        let now = monotonic_now_ns();
        let ros0 = 1_000.0;
        inputs.scan(&scan_at(ros0, 360), now);
        inputs.scan(&scan_at(ros0 + 0.030, 0), now + 31_000_000);
        inputs.scan(&scan_at(ros0 + 0.020, 360), now + 32_000_000);
        inputs.scan(&scan_at(ros0 + 0.010, 360), now + 33_000_000);
        let counts = inputs.finish();
        let c = &counts.streams["scan"];
        assert_eq!(c.received, 4);
        assert_eq!(c.published, 2, "{:?}", c.refused);
        assert_eq!(c.refused.get("scan: no beams"), Some(&1), "{:?}", c.refused);
        assert_eq!(
            c.refused.get("stamp: stamp runs backwards"),
            Some(&1),
            "{:?}",
            c.refused
        );
    }
}
