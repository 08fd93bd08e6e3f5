//! The bridge's one thread: DDS readers of the configured ROS 2 topics, each message mapped
//! onto our clock ([`crate::clock`]), converted ([`crate::convert`]) and published on the
//! vehicle's iceoryx2 service of its stream; and, with `[state]`, the flight process's status
//! (`sar/vN/status`) out as ROS 2 topics. Every refusal is counted by stream and reason.
//!
//! The loop sleeps until a reader has a message (mio readiness); with `[sensors_out]` it also
//! polls our iceoryx2 services every millisecond.
//!
//! DDS hands each message over as an owned value (its vectors allocated by the decoder): this
//! process allocates per message, the flight process does not.

use crate::clock::ClockMap;
use crate::config::{CameraTopics, Config, PoseType, Reliability};
use crate::frames::{heading_map, position_map, MapFrame};
use crate::inputs::{position_variance, Counts, Inputs, DOWN, FORWARD};
use crate::msg::{self, dds_topic, RosMessage};
use perception::samples::{DepthImage, ImuSample, LidarScan, SlamPose, VehicleStatus};
use perception::time::monotonic_now_ns;
use perception::transport::{SensorNode, SensorSubscriber, Stream};
use rustdds::no_key::{DataReader, DataWriter};
use rustdds::policy::{History, Reliability as DdsReliability};
use rustdds::{
    CDRDeserializerAdapter, CDRSerializerAdapter, DomainParticipant, DomainParticipantBuilder,
    QosPolicies, QosPolicyBuilder, TopicKind,
};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// How long the loop sleeps when nothing came, with sensors out (our iceoryx2 services are
/// polled at this rate).
const IDLE: Duration = Duration::from_millis(1);
/// How long the loop waits for a DDS reader to wake it before it looks at the status and its
/// stop flag anyway.
const EVENT_WAIT: Duration = Duration::from_millis(10);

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

/// Takes every waiting message of `r` into `each` with its arrival time; `bad` for one that
/// does not decode. True when there was any.
fn drain<T: RosMessage>(
    r: &mut Reader<T>,
    mut each: impl FnMut(T, u64),
    mut bad: impl FnMut(),
) -> bool {
    let mut any = false;
    loop {
        match r.take_next_sample() {
            Ok(Some(s)) => {
                any = true;
                each(s.into_value(), monotonic_now_ns());
            }
            Ok(None) => return any,
            Err(_) => {
                any = true;
                bad();
            }
        }
    }
}

/// A camera's readers: its images and its infos.
struct Camera {
    image: Reader<msg::Image>,
    info: Reader<msg::CameraInfo>,
    index: usize,
    name: &'static str,
}

/// The state out: our status in, three ROS 2 writers.
struct StateOut {
    _node: SensorNode,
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
    let mut inputs = Inputs::open(config)?;
    let mut imu = match &config.imu {
        Some((t, _)) => Some(reader::<msg::Imu>(&dp, &sub, &t.topic, t.reliability)?),
        None => None,
    };
    let mut scan = match &config.scan {
        Some((t, _)) => Some(reader::<msg::LaserScan>(
            &dp,
            &sub,
            &t.topic,
            t.reliability,
        )?),
        None => None,
    };
    let camera = |c: &CameraTopics, index, name| -> Result<Camera, BridgeError> {
        Ok(Camera {
            image: reader(&dp, &sub, &c.image, c.reliability)?,
            info: reader(&dp, &sub, &c.info, c.reliability)?,
            index,
            name,
        })
    };
    let mut cameras: Vec<Camera> = Vec::new();
    if let Some(c) = &config.depth_forward {
        cameras.push(camera(c, FORWARD, "depth_forward")?);
    }
    if let Some(c) = &config.depth_down {
        cameras.push(camera(c, DOWN, "depth_down")?);
    }
    enum PoseReader {
        Stamped(Reader<msg::PoseStamped>),
        Covariance(Reader<msg::PoseWithCovarianceStamped>),
        Odometry(Reader<msg::Odometry>),
    }
    let mut pose = match &config.pose {
        Some(p) => Some(match p.kind {
            PoseType::PoseStamped => {
                PoseReader::Stamped(reader(&dp, &sub, &p.topic, p.reliability)?)
            }
            PoseType::PoseWithCovarianceStamped => {
                PoseReader::Covariance(reader(&dp, &sub, &p.topic, p.reliability)?)
            }
            PoseType::Odometry => PoseReader::Odometry(reader(&dp, &sub, &p.topic, p.reliability)?),
        }),
        None => None,
    };
    let mut state = match &config.state {
        Some(s) => {
            let publ = dp
                .create_publisher(&qos(Reliability::Reliable))
                .map_err(dds("publisher"))?;
            let node = SensorNode::new(
                &format!("ros2-bridge-state-v{}", config.system_id),
                config.system_id,
            )?;
            Some(StateOut {
                status: node.subscriber(Stream::Status)?,
                _node: node,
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

    // The readers wake the loop when a message arrives (mio readiness), so a message does not
    // wait for a poll; every reader is drained on each wake-up.
    let mut poll = rustdds::mio1::Poll::new().map_err(dds("poll"))?;
    {
        use rustdds::mio1::{Interest, Token};
        let reg = poll.registry();
        let mut token = 0;
        let mut add = |src: &mut dyn rustdds::mio1::event::Source| -> Result<(), BridgeError> {
            token += 1;
            src.register(reg, Token(token), Interest::READABLE)
                .map_err(dds("register a reader"))
        };
        if let Some(r) = &mut imu {
            add(r)?;
        }
        if let Some(r) = &mut scan {
            add(r)?;
        }
        for c in &mut cameras {
            add(&mut c.image)?;
            add(&mut c.info)?;
        }
        match &mut pose {
            Some(PoseReader::Stamped(r)) => add(r)?,
            Some(PoseReader::Covariance(r)) => add(r)?,
            Some(PoseReader::Odometry(r)) => add(r)?,
            None => {}
        }
    }
    let mut events = rustdds::mio1::Events::with_capacity(64);

    while !stop.load(Ordering::Relaxed) {
        let mut busy = false;
        if let Some(o) = &mut sensors_out {
            let n = o.pump();
            inputs.counts.sensors_out += n;
            busy |= n > 0;
        }
        // One handle on the inputs for both closures of each drain.
        let cell = std::cell::RefCell::new(&mut inputs);
        if let Some(r) = &mut imu {
            busy |= drain(
                r,
                |m, at| cell.borrow_mut().imu(&m, at),
                || cell.borrow_mut().undecodable("imu"),
            );
        }
        if let Some(r) = &mut scan {
            busy |= drain(
                r,
                |m, at| cell.borrow_mut().scan(&m, at),
                || cell.borrow_mut().undecodable("scan"),
            );
        }
        for cam in &mut cameras {
            let (index, name) = (cam.index, cam.name);
            // Infos first: an image and its info usually arrive together.
            drain(
                &mut cam.info,
                |m, _| cell.borrow_mut().camera_info(index, m),
                || (),
            );
            busy |= drain(
                &mut cam.image,
                |m, at| cell.borrow_mut().image(index, &m, at),
                || cell.borrow_mut().undecodable(name),
            );
        }
        if let Some(r) = &mut pose {
            let bad = || cell.borrow_mut().undecodable("slam_pose");
            busy |= match r {
                PoseReader::Stamped(r) => drain(
                    r,
                    |m, at| cell.borrow_mut().pose(&m.header, &m.pose, None, at),
                    bad,
                ),
                PoseReader::Covariance(r) => drain(
                    r,
                    |m, at| {
                        let v = position_variance(&m.pose.covariance);
                        cell.borrow_mut().pose(&m.header, &m.pose.pose, Some(v), at)
                    },
                    bad,
                ),
                PoseReader::Odometry(r) => drain(
                    r,
                    |m, at| {
                        let v = position_variance(&m.pose.covariance);
                        cell.borrow_mut().pose(&m.header, &m.pose.pose, Some(v), at)
                    },
                    bad,
                ),
            };
        }
        if let Some(s) = &mut state {
            while let Some(st) = s.status.receive() {
                busy = true;
                if send_state(s, &st, inputs.clock()).is_ok() {
                    inputs.counts.state_out += 1;
                }
            }
        }
        if !busy {
            let wait = if sensors_out.is_some() {
                IDLE
            } else {
                EVENT_WAIT
            };
            if poll.poll(&mut events, Some(wait)).is_err() {
                std::thread::sleep(IDLE);
            }
        }
    }
    Ok(inputs.finish())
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
