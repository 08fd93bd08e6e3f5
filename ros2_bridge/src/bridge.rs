//! The bridge's one thread: DDS readers of the configured ROS 2 topics, each message mapped
//! onto our clock ([`crate::clock`]), converted ([`crate::convert`]) and published on the
//! vehicle's iceoryx2 service of its stream; and, with `[state]`, the flight process's status
//! (`sar/vN/status`) out as ROS 2 topics. Every refusal is counted by stream and reason.
//!
//! DDS hands each message over as an owned value (its vectors allocated by the decoder): this
//! process allocates per message, the flight process does not.

use crate::clock::{ClockMap, Order, StampError};
use crate::config::{CameraTopics, Config, PoseType, Reliability};
use crate::convert::{self, Refusal};
use crate::frames::{heading_map, position_map, MapFrame};
use crate::msg::{self, dds_topic, RosMessage};
use perception::samples::{DepthImage, ImuSample, LidarScan, SlamPose, VehicleStatus};
use perception::time::monotonic_now_ns;
use perception::transport::{SensorNode, SensorPublisher, SensorSubscriber, Stream};
use rustdds::no_key::{DataReader, DataWriter};
use rustdds::policy::{History, Reliability as DdsReliability};
use rustdds::{
    CDRDeserializerAdapter, CDRSerializerAdapter, DomainParticipant, DomainParticipantBuilder,
    QosPolicies, QosPolicyBuilder, TopicKind,
};
use serde::Serialize;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// How long the loop sleeps when no reader had anything.
const IDLE: Duration = Duration::from_millis(1);

/// Errors that stop the bridge.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum BridgeError {
    /// DDS refused (participant, topic, reader, writer).
    #[error("dds: {0}")]
    Dds(String),
    /// iceoryx2 refused.
    #[error(transparent)]
    Transport(#[from] perception::transport::TransportError),
}

fn dds<E: std::fmt::Debug>(what: &str) -> impl FnOnce(E) -> BridgeError + '_ {
    move |e| BridgeError::Dds(format!("{what}: {e:?}"))
}

/// One stream's counts.
#[derive(Debug, Clone, Default, Serialize)]
pub struct StreamCounts {
    /// Messages taken off DDS.
    pub received: u64,
    /// Samples published on iceoryx2.
    pub published: u64,
    /// Refusals by reason.
    pub refused: BTreeMap<String, u64>,
    /// Messages DDS could not decode (a type that does not match).
    pub undecodable: u64,
    /// Scans: beams read as REP 117 says (no return, too close, erroneous).
    pub special_ranges: [u64; 3],
    /// Arrival to publish, microseconds (the bridge's own time per message), kept up to a
    /// million messages.
    #[serde(skip)]
    pub handling_us: Vec<u32>,
    /// Mapped stamp to publish: what the sample's age is when the flight process can take it.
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
    /// By stream (`imu`, `scan`, `depth_forward`, `depth_down`, `slam_pose`, `state`).
    pub streams: BTreeMap<&'static str, StreamCounts>,
    /// CLOCK_MONOTONIC minus ROS time, ns, as last estimated.
    pub clock_offset_ns: Option<i64>,
    /// Statuses sent out as ROS 2 topics.
    pub state_out: u64,
    /// Sensor samples sent out as ROS 2 messages (`[sensors_out]`).
    pub sensors_out: u64,
}

fn qos(r: Reliability) -> QosPolicies {
    let b = QosPolicyBuilder::new().history(History::KeepLast { depth: 10 });
    match r {
        Reliability::BestEffort => b.reliability(DdsReliability::BestEffort),
        Reliability::Reliable => b.reliability(DdsReliability::Reliable {
            max_blocking_time: rustdds::Duration::from_millis(100),
        }),
    }
    .build()
}

type Reader<T> = DataReader<T, CDRDeserializerAdapter<T>>;
type Writer<T> = DataWriter<T, CDRSerializerAdapter<T>>;

/// The DDS topic of ROS 2 topic `name` carrying `T`.
fn topic<T: RosMessage>(
    dp: &DomainParticipant,
    name: &str,
    q: &QosPolicies,
) -> Result<rustdds::Topic, BridgeError> {
    dp.create_topic(
        dds_topic(name),
        T::TYPE_NAME.to_string(),
        q,
        TopicKind::NoKey,
    )
    .map_err(dds(name))
}

fn reader<T: RosMessage>(
    dp: &DomainParticipant,
    sub: &rustdds::Subscriber,
    name: &str,
    r: Reliability,
) -> Result<Reader<T>, BridgeError> {
    let q = qos(r);
    sub.create_datareader_no_key_cdr::<T>(&topic::<T>(dp, name, &q)?, Some(q))
        .map_err(dds(name))
}

fn writer<T: RosMessage>(
    dp: &DomainParticipant,
    publ: &rustdds::Publisher,
    name: &str,
    r: Reliability,
) -> Result<Writer<T>, BridgeError> {
    let q = qos(r);
    publ.create_datawriter_no_key_cdr::<T>(&topic::<T>(dp, name, &q)?, Some(q))
        .map_err(dds(name))
}

/// Takes every waiting message of `r`; `each` gets it with its arrival time.
fn drain<T: RosMessage>(
    r: &mut Reader<T>,
    counts: &mut StreamCounts,
    mut each: impl FnMut(T, u64, &mut StreamCounts),
) -> bool {
    let mut any = false;
    loop {
        match r.take_next_sample() {
            Ok(Some(s)) => {
                any = true;
                counts.received += 1;
                each(s.into_value(), monotonic_now_ns(), counts);
            }
            Ok(None) => return any,
            Err(_) => {
                any = true;
                counts.undecodable += 1;
            }
        }
    }
}

/// A camera: its image and info readers, the last info, its publisher.
struct Camera {
    image: Reader<msg::Image>,
    info: Reader<msg::CameraInfo>,
    last_info: Option<msg::CameraInfo>,
    out: SensorPublisher<DepthImage>,
    order: Order,
    name: &'static str,
}

/// The state out: our status in, three ROS 2 writers.
struct StateOut {
    status: SensorSubscriber<VehicleStatus>,
    odometry: Writer<msg::Odometry>,
    setpoint: Writer<msg::TwistStamped>,
    diagnostics: Writer<msg::DiagnosticArray>,
    frame_id: String,
    child_frame_id: String,
    map: MapFrame,
    system_id: u8,
}

/// Our sensors out as ROS 2 topics.
struct SensorsOut {
    _node: SensorNode,
    clock: crate::out::RosClock,
    map: MapFrame,
    imu: (SensorSubscriber<ImuSample>, Writer<msg::Imu>),
    scan: (SensorSubscriber<LidarScan>, Writer<msg::LaserScan>),
    fwd: (
        SensorSubscriber<DepthImage>,
        Writer<msg::Image>,
        Writer<msg::CameraInfo>,
    ),
    down: (
        SensorSubscriber<DepthImage>,
        Writer<msg::Image>,
        Writer<msg::CameraInfo>,
    ),
    pose: (SensorSubscriber<SlamPose>, Writer<msg::PoseStamped>),
}

impl SensorsOut {
    fn open(dp: &DomainParticipant, o: &crate::config::SensorsOut) -> Result<Self, BridgeError> {
        let node = SensorNode::new(&format!("ros2-bridge-out-v{}", o.system_id), o.system_id)?;
        // Sensor data as ROS 2 drivers send it: best effort.
        let publ = dp
            .create_publisher(&qos(Reliability::BestEffort))
            .map_err(dds("publisher"))?;
        let w = |t: &str| format!("{}/{t}", o.prefix.trim_end_matches('/'));
        const BE: Reliability = Reliability::BestEffort;
        Ok(Self {
            clock: crate::out::RosClock::now(),
            map: o.map_frame,
            imu: (
                node.subscriber(Stream::Imu)?,
                writer(dp, &publ, &w("imu"), BE)?,
            ),
            scan: (
                node.subscriber(Stream::Scan)?,
                writer(dp, &publ, &w("scan"), BE)?,
            ),
            fwd: (
                node.subscriber(Stream::DepthForward)?,
                writer(dp, &publ, &w("camera/depth/image_rect_raw"), BE)?,
                writer(dp, &publ, &w("camera/depth/camera_info"), BE)?,
            ),
            down: (
                node.subscriber(Stream::DepthDown)?,
                writer(dp, &publ, &w("down/depth/image_rect_raw"), BE)?,
                writer(dp, &publ, &w("down/depth/camera_info"), BE)?,
            ),
            pose: (
                node.subscriber(Stream::Pose)?,
                writer(dp, &publ, &w("pose"), BE)?,
            ),
            _node: node,
        })
    }

    /// Sends every waiting sample; how many.
    fn pump(&mut self) -> u64 {
        let mut n = 0;
        let c = self.clock;
        while let Some(s) = self.imu.0.receive() {
            n += u64::from(self.imu.1.write(crate::out::imu(&s, &c), None).is_ok());
        }
        while let Some(s) = self.scan.0.receive() {
            n += u64::from(self.scan.1.write(crate::out::scan(&s, &c), None).is_ok());
        }
        for (sub, img, info, frame) in [
            (
                &mut self.fwd.0,
                &self.fwd.1,
                &self.fwd.2,
                "camera_depth_optical_frame",
            ),
            (
                &mut self.down.0,
                &self.down.1,
                &self.down.2,
                "down_depth_optical_frame",
            ),
        ] {
            while let Some(d) = sub.receive() {
                let (m, i) = crate::out::depth(&d, &c, frame);
                // The info first: a reader takes it for the image after it.
                let _ = info.write(i, None);
                n += u64::from(img.write(m, None).is_ok());
            }
        }
        while let Some(p) = self.pose.0.receive() {
            n += u64::from(
                self.pose
                    .1
                    .write(crate::out::pose(&p, &c, self.map), None)
                    .is_ok(),
            );
        }
        n
    }
}

/// Runs the bridge until `stop` is set; returns the counts.
///
/// # Errors
/// [`BridgeError`] when DDS or iceoryx2 cannot be set up.
pub fn run(config: &Config, stop: &AtomicBool) -> Result<Counts, BridgeError> {
    let mut b = DomainParticipantBuilder::new(config.domain_id);
    if !config.interfaces.is_empty() {
        b = b.with_only_networks(config.interfaces.iter().copied());
    }
    let dp = b.build().map_err(dds("participant"))?;
    let sub = dp
        .create_subscriber(&qos(Reliability::BestEffort))
        .map_err(dds("subscriber"))?;
    let node = SensorNode::new(
        &format!("ros2-bridge-v{}", config.system_id),
        config.system_id,
    )?;
    let mut counts = Counts::default();
    let mut clock = ClockMap::default();

    let mut imu = match &config.imu {
        Some((t, m)) => Some((
            reader::<msg::Imu>(&dp, &sub, &t.topic, t.reliability)?,
            *m,
            node.publisher::<ImuSample>(Stream::Imu)?,
            Order::default(),
        )),
        None => None,
    };
    let mut scan = match &config.scan {
        Some((t, m)) => Some((
            reader::<msg::LaserScan>(&dp, &sub, &t.topic, t.reliability)?,
            *m,
            node.publisher::<LidarScan>(Stream::Scan)?,
            Order::default(),
        )),
        None => None,
    };
    let camera = |c: &CameraTopics, stream: Stream, name| -> Result<Camera, BridgeError> {
        Ok(Camera {
            image: reader(&dp, &sub, &c.image, c.reliability)?,
            info: reader(&dp, &sub, &c.info, c.reliability)?,
            last_info: None,
            out: node.publisher(stream)?,
            order: Order::default(),
            name,
        })
    };
    let mut cameras: Vec<Camera> = Vec::new();
    if let Some(c) = &config.depth_forward {
        cameras.push(camera(c, Stream::DepthForward, "depth_forward")?);
    }
    if let Some(c) = &config.depth_down {
        cameras.push(camera(c, Stream::DepthDown, "depth_down")?);
    }
    enum PoseReader {
        Stamped(Reader<msg::PoseStamped>),
        Covariance(Reader<msg::PoseWithCovarianceStamped>),
        Odometry(Reader<msg::Odometry>),
    }
    let mut pose = match &config.pose {
        Some(p) => Some((
            match p.kind {
                PoseType::PoseStamped => {
                    PoseReader::Stamped(reader(&dp, &sub, &p.topic, p.reliability)?)
                }
                PoseType::PoseWithCovarianceStamped => {
                    PoseReader::Covariance(reader(&dp, &sub, &p.topic, p.reliability)?)
                }
                PoseType::Odometry => {
                    PoseReader::Odometry(reader(&dp, &sub, &p.topic, p.reliability)?)
                }
            },
            p.map_frame,
            node.publisher::<SlamPose>(Stream::Pose)?,
            Order::default(),
        )),
        None => None,
    };
    let mut state = match &config.state {
        Some(s) => {
            let publ = dp
                .create_publisher(&qos(Reliability::Reliable))
                .map_err(dds("publisher"))?;
            Some(StateOut {
                status: node.subscriber(Stream::Status)?,
                odometry: writer(&dp, &publ, &s.odometry, Reliability::Reliable)?,
                setpoint: writer(&dp, &publ, &s.setpoint, Reliability::Reliable)?,
                diagnostics: writer(&dp, &publ, &s.status, Reliability::Reliable)?,
                frame_id: s.frame_id.clone(),
                child_frame_id: s.child_frame_id.clone(),
                map: config.pose.as_ref().map_or(MapFrame::Enu, |p| p.map_frame),
                system_id: config.system_id,
            })
        }
        None => None,
    };

    let mut sensors_out = config
        .sensors_out
        .as_ref()
        .map(|o| SensorsOut::open(&dp, o))
        .transpose()?;

    while !stop.load(Ordering::Relaxed) {
        let mut busy = false;
        if let Some(o) = &mut sensors_out {
            let n = o.pump();
            counts.sensors_out += n;
            busy |= n > 0;
        }
        if let Some((r, mount, out, order)) = &mut imu {
            let c = counts.streams.entry("imu").or_default();
            busy |= drain(r, c, |m, at, c| {
                let stamped = stamp_of(&mut clock, order, &m.header, at);
                publish(
                    c,
                    at,
                    stamped
                        .map_err(Refusal::from)
                        .and_then(|t| convert::imu(&m, mount, t)),
                    out,
                );
            });
        }
        if let Some((r, mount, out, order)) = &mut scan {
            let c = counts.streams.entry("scan").or_default();
            busy |= drain(r, c, |m, at, c| {
                let s = stamp_of(&mut clock, order, &m.header, at)
                    .map_err(Refusal::from)
                    .and_then(|t| convert::scan(&m, mount, t));
                let s = s.map(|(s, notes)| {
                    c.special_ranges[0] += u64::from(notes.no_return);
                    c.special_ranges[1] += u64::from(notes.too_close);
                    c.special_ranges[2] += u64::from(notes.erroneous);
                    s
                });
                publish(c, at, s, out);
            });
        }
        for cam in &mut cameras {
            let c = counts.streams.entry(cam.name).or_default();
            let Camera {
                image,
                info,
                last_info,
                out,
                order,
                name,
            } = cam;
            // Infos first: an image and its info usually arrive together.
            let mut infos = StreamCounts::default();
            drain(info, &mut infos, |m, _, _| *last_info = Some(m));
            busy |= drain(image, c, |m, at, c| {
                let d = stamp_of(&mut clock, order, &m.header, at)
                    .map_err(Refusal::from)
                    .and_then(|t| convert::depth(&m, last_info.as_ref(), t, name));
                publish(c, at, d, out);
            });
        }
        if let Some((r, map, out, order)) = &mut pose {
            let c = counts.streams.entry("slam_pose").or_default();
            let map = *map;
            let mut one = |h: &msg::Header,
                           p: &msg::Pose,
                           var: Option<f64>,
                           at: u64,
                           c: &mut StreamCounts| {
                let s = stamp_of(&mut clock, order, h, at)
                    .map_err(Refusal::from)
                    .and_then(|t| {
                        let q = match var {
                            None => 1.0,
                            Some(v) => convert::quality_of(v)
                                .ok_or(Refusal::NonFinite("pose covariance"))?,
                        };
                        convert::pose(p, map, q, t)
                    });
                publish(c, at, s, out);
            };
            let var = |cov: &msg::Fixed<36>| cov.0[0].max(cov.0[7]).max(cov.0[14]);
            busy |= match r {
                PoseReader::Stamped(r) => {
                    drain(r, c, |m, at, c| one(&m.header, &m.pose, None, at, c))
                }
                PoseReader::Covariance(r) => drain(r, c, |m, at, c| {
                    one(
                        &m.header,
                        &m.pose.pose,
                        Some(var(&m.pose.covariance)),
                        at,
                        c,
                    )
                }),
                PoseReader::Odometry(r) => drain(r, c, |m, at, c| {
                    one(
                        &m.header,
                        &m.pose.pose,
                        Some(var(&m.pose.covariance)),
                        at,
                        c,
                    )
                }),
            };
        }
        if let Some(s) = &mut state {
            while let Some(st) = s.status.receive() {
                busy = true;
                if send_state(s, &st, &clock).is_ok() {
                    counts.state_out += 1;
                }
            }
        }
        if !busy {
            std::thread::sleep(IDLE);
        }
    }
    counts.clock_offset_ns = clock.offset_ns().and_then(|o| i64::try_from(o).ok());
    Ok(counts)
}

/// The message's stamp on our clock, in order for its stream.
fn stamp_of(
    clock: &mut ClockMap,
    order: &mut Order,
    h: &msg::Header,
    arrival_ns: u64,
) -> Result<u64, StampError> {
    let t = clock.map(h.stamp, arrival_ns)?;
    order.check(t)?;
    Ok(t)
}

fn publish<T: perception::transport::SensorPayload>(
    c: &mut StreamCounts,
    arrival_ns: u64,
    sample: Result<T, Refusal>,
    out: &mut SensorPublisher<T>,
) {
    match sample {
        Ok(s) => match out.publish(&s) {
            Ok(()) => {
                c.published += 1;
                c.timed(arrival_ns, perception::stream::Stamped::header(&s).stamp_ns);
            }
            Err(e) => c.refuse(format!("publish: {e}")),
        },
        Err(r) => c.refuse(reason(&r)),
    }
}

/// A refusal's kind, for counting (the reason without the values that vary).
fn reason(r: &Refusal) -> String {
    let s = r.to_string();
    match r {
        Refusal::Stamp(StampError::Jump(_)) => "stamp far from its arrival".into(),
        Refusal::Size(_) => "image size disagrees".into(),
        Refusal::TooLarge(_) => "image far too large".into(),
        _ => s,
    }
}

/// ROS time of a CLOCK_MONOTONIC stamp, with the clock's offset (none yet: the stamp as is).
fn ros_time(clock: &ClockMap, stamp_ns: u64) -> msg::Time {
    let t = i128::from(stamp_ns) - clock.offset_ns().unwrap_or(0);
    let t = t.max(0);
    msg::Time {
        sec: i32::try_from(t / 1_000_000_000).unwrap_or(i32::MAX),
        nanosec: (t % 1_000_000_000) as u32,
    }
}

fn send_state(s: &StateOut, st: &VehicleStatus, clock: &ClockMap) -> Result<(), BridgeError> {
    let stamp = ros_time(clock, st.header.stamp_ns);
    let header = |frame: &str| msg::Header {
        stamp,
        frame_id: frame.to_string(),
    };
    let p = position_map(s.map, st.pos_ned_m);
    let q = heading_map(s.map, st.yaw_rad);
    let v = position_map(s.map, st.vel_ned_m_s);
    let odom = msg::Odometry {
        header: header(&s.frame_id),
        child_frame_id: s.child_frame_id.clone(),
        pose: msg::PoseWithCovariance {
            pose: msg::Pose {
                position: msg::Vector3 {
                    x: p[0],
                    y: p[1],
                    z: p[2],
                },
                orientation: msg::Quaternion {
                    x: q[0],
                    y: q[1],
                    z: q[2],
                    w: q[3],
                },
            },
            covariance: msg::Fixed::default(),
        },
        // In the map frame here, not the child's: documented (README "Real sensors").
        twist: msg::TwistWithCovariance {
            twist: msg::Twist {
                linear: msg::Vector3 {
                    x: v[0],
                    y: v[1],
                    z: v[2],
                },
                angular: msg::Vector3::default(),
            },
            covariance: msg::Fixed::default(),
        },
    };
    s.odometry.write(odom, None).map_err(dds("odometry"))?;
    // Body FRD to FLU: y and z flip.
    let sp = st.setpoint_body_frd_m_s;
    let twist = msg::TwistStamped {
        header: header(&s.child_frame_id),
        twist: msg::Twist {
            linear: msg::Vector3 {
                x: f64::from(sp[0]),
                y: -f64::from(sp[1]),
                z: -f64::from(sp[2]),
            },
            angular: msg::Vector3::default(),
        },
    };
    s.setpoint.write(twist, None).map_err(dds("setpoint"))?;
    let degraded = st.flags & perception::samples::STATUS_DEGRADED != 0;
    let kv = |k: &str, v: String| msg::KeyValue {
        key: k.into(),
        value: v,
    };
    let diag = msg::DiagnosticArray {
        header: header(&s.frame_id),
        status: vec![msg::DiagnosticStatus {
            level: u8::from(degraded),
            name: "sar: flight".into(),
            message: if degraded {
                "degraded: hovering on stale sensors".into()
            } else {
                "ok".into()
            },
            hardware_id: format!("sar/v{}", s.system_id),
            values: vec![
                kv("phase", st.phase.to_string()),
                kv("goals_reached", st.goals_reached.to_string()),
                kv("goal_count", st.goal_count.to_string()),
                kv("leg_id", st.leg_id.to_string()),
            ],
        }],
    };
    s.diagnostics
        .write(diag, None)
        .map_err(dds("diagnostics"))?;
    Ok(())
}
