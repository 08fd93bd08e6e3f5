//! Control-loop latency: from an IMU sample's publication on iceoryx2 to the setpoint datagram
//! arriving at a UDP socket that stands in for PX4, through the real control loop, safety
//! layer, setpoint streamer and MAVLink encoder. Also the compute-only cost of one decision.
//!
//! The end-to-end pass runs twice: at normal scheduling, then with the control thread in
//! SCHED_FIFO 50 as `deploy/jetson.toml` deploys it (needs the permission to). Beside it, in
//! the same pass, the bare pipeline on the same parts with no project code (issue 30): a
//! publisher puts an 8-byte stamp on iceoryx2 and signals the event, a listener woken by it
//! sends one UDP datagram on loopback, a receiver measures. The two take turns within every
//! 5 ms period (the stack's IMU sample, then 2.5 ms later the bare stamp), so both are
//! measured in the same moments of the VM: run one 20 s window after the other, the bare
//! pipeline's own median moved from 27 to 75 us between consecutive windows. The stack's
//! figures are also given as a ratio to the bare pipeline's, since this VM's wake-up cost
//! sets any absolute figure.
//!
//! Run: `cargo bench -p flight --bench control_latency`. Results go in docs/benchmarks.md.

use flight::config::Config;
use flight::control::{ControlLoop, PhaseCell, Subscribers};
use flight::log::FlightLog;
use flight::mission::Mission;
use flight::safety::SafetyLayer;
use flight::vocab::Phase;
use mavlink::dialects::common::MavMessage;
use mavlink_bridge::codec::{decode_datagram, DecodeStats};
use mavlink_bridge::{BridgeConfig, SetpointStreamer, Vehicle};
use perception::samples::{ImuSample, LidarScan, SampleHeader, SlamPose};
use perception::time::monotonic_now_ns;
use perception::transport::{SensorNode, Stream};
use policy::apf::ApfGuidance;
use policy::obs::{build, EstState, GuidanceRef, Observation};
use policy::{Action, Guidance};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::{Duration, Instant};
use world::World;

const SYSTEM_ID: u8 = 201;
const SECONDS: u64 = 20;

fn pct(v: &mut [u64], p: f64) -> f64 {
    v.sort_unstable();
    v[((v.len() as f64 - 1.0) * p).round() as usize] as f64 / 1000.0
}

fn scan() -> LidarScan {
    let mut s = LidarScan {
        angle_increment_rad: std::f32::consts::TAU / 72.0,
        range_min_m: 0.1,
        range_max_m: 12.0,
        count: 72,
        ..LidarScan::default()
    };
    s.ranges_m[..72].fill(5.0);
    s
}

fn compute_only() {
    let cfg = Config::bundled().expect("config");
    let mut safety = SafetyLayer::new(cfg.limits, cfg.safety);
    let mut g = ApfGuidance::default();
    let mut obs = Observation::default();
    let s = scan();
    let est = EstState {
        pos_ned_m: [1.0, 1.0, -1.5],
        yaw_rad: 0.3,
        ..EstState::default()
    };
    let r = GuidanceRef {
        goal_ned_m: [5.0, 3.0, -1.5],
    };
    let mut times = Vec::with_capacity(200_000);
    for i in 0..200_000u32 {
        let t0 = Instant::now();
        let mut e = est;
        e.yaw_rad += (i % 100) as f32 * 1e-3;
        build(&e, &r, Some(&s), None, Action::default(), &[], &mut obs);
        let a = g.decide(&obs);
        let out = safety.apply(a, &obs, None, &e);
        std::hint::black_box(out);
        times.push(t0.elapsed().as_nanos() as u64);
    }
    println!(
        "decision compute (obs build + APF + safety), {} runs: median {:.3} us, p99 {:.3} us",
        times.len(),
        pct(&mut times, 0.5),
        pct(&mut times, 0.99)
    );
}

fn main() {
    compute_only();
    // As deployed (deploy/jetson.toml) second: the control thread (and the bare listener) in
    // SCHED_FIFO, so the runtime thread it wakes cannot preempt it. Needs root, RLIMIT_RTPRIO
    // or CAP_SYS_NICE.
    for (system_id, priority) in [(SYSTEM_ID, 0), (SYSTEM_ID + 1, 50)] {
        let (mut stack, mut bare) = end_to_end(system_id, priority);
        let (b50, b99) = (pct(&mut bare, 0.5), pct(&mut bare, 0.99));
        let (s50, s99) = (pct(&mut stack, 0.5), pct(&mut stack, 0.99));
        println!(
            "[priority {priority}] stack / bare pipeline: median {:.2}x ({s50:.1} / {b50:.1} us), p99 {:.2}x ({s99:.1} / {b99:.1} us)",
            s50 / b50,
            s99 / b99
        );
    }
}

/// One side's iceoryx2 node with the bare pipeline's two services: an 8-byte stamp and its
/// wake-up event, under one name (as the sensor services are).
fn bare_services(
    name: &str,
) -> (
    iceoryx2::node::Node<iceoryx2::prelude::ipc::Service>,
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<
        iceoryx2::prelude::ipc::Service,
        u64,
        (),
    >,
    iceoryx2::service::port_factory::event::PortFactory<iceoryx2::prelude::ipc::Service>,
) {
    use iceoryx2::prelude::*;
    let node = NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .expect("node");
    let service_name = ServiceName::new(name).expect("name");
    let samples = node
        .service_builder(&service_name)
        .publish_subscribe::<u64>()
        .open_or_create()
        .expect("service");
    let event = node
        .service_builder(&service_name)
        .event()
        .open_or_create()
        .expect("event");
    (node, samples, event)
}

/// The bare pipeline on the same parts, with no project code: one stamp through it per call
/// of the first closure (its latency, ns, once past the warm-up), the second stops it.
fn bare_pipeline(priority: u8) -> (impl FnMut() -> Option<u64>, impl FnOnce()) {
    let name = format!("bench/bare/{}/{priority}", std::process::id());
    let rx = std::net::UdpSocket::bind("127.0.0.1:0").expect("bind");
    let rx_addr = rx.local_addr().expect("addr");
    rx.set_read_timeout(Some(Duration::from_millis(4)))
        .expect("timeout");
    let stop = Arc::new(AtomicBool::new(false));
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let listener_thread = {
        let (name, stop) = (name.clone(), stop.clone());
        std::thread::spawn(move || {
            if priority > 0 {
                if let Err(e) = flight::realtime::make_current_thread_fifo(priority) {
                    println!("{e}: the bare listener runs at normal priority");
                }
            }
            let (_node, samples, event) = bare_services(&name);
            let subscriber = samples.subscriber_builder().create().expect("subscriber");
            let listener = event.listener_builder().create().expect("listener");
            let tx = std::net::UdpSocket::bind("127.0.0.1:0").expect("bind");
            ready_tx.send(()).expect("ready");
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                let Ok(n) = listener.timed_wait(|_| {}, Duration::from_millis(20)) else {
                    continue;
                };
                if n == 0 {
                    continue;
                }
                let mut newest = None;
                while let Ok(Some(s)) = subscriber.receive() {
                    newest = Some(*s.payload());
                }
                if let Some(stamp) = newest {
                    let _ = tx.send_to(&stamp.to_le_bytes(), rx_addr);
                }
            }
        })
    };
    ready_rx.recv().expect("listener ready");
    let (node, samples, event) = bare_services(&name);
    let publisher = samples.publisher_builder().create().expect("publisher");
    let notifier = event.notifier_builder().create().expect("notifier");
    let mut buf = [0u8; 64];
    let mut k = 0u64;
    let once = move || {
        let _keep = &node;
        // Nothing late in the socket: the next datagram is this stamp's.
        rx.set_nonblocking(true).expect("nonblocking");
        while rx.recv(&mut buf).is_ok() {}
        rx.set_nonblocking(false).expect("blocking");
        rx.set_read_timeout(Some(Duration::from_millis(2)))
            .expect("timeout");
        let t = monotonic_now_ns();
        let loan = publisher.loan_uninit().expect("loan");
        loan.write_payload(t).send().expect("send");
        let _ = notifier.notify();
        k += 1;
        // The warm-up the stack's pass skips too.
        if k <= 40 {
            let _ = rx.recv(&mut buf);
            return None;
        }
        match rx.recv(&mut buf) {
            Ok(8) => {
                let mut b = [0u8; 8];
                b.copy_from_slice(&buf[..8]);
                (u64::from_le_bytes(b) == t).then(|| monotonic_now_ns().saturating_sub(t))
            }
            _ => None,
        }
    };
    let finish = move || {
        stop.store(true, std::sync::atomic::Ordering::Relaxed);
        listener_thread.join().expect("listener");
    };
    (once, finish)
}

/// One pass of the end-to-end measurement, with the bare pipeline's turns between the stack's
/// samples; `priority` > 0 puts the control thread (and the bare listener) in SCHED_FIFO at
/// that priority. Returns the stack's latencies on the wire and the bare pipeline's, ns.
fn end_to_end(system_id: u8, priority: u8) -> (Vec<u64>, Vec<u64>) {
    let label = if priority > 0 {
        format!("control thread SCHED_FIFO {priority}")
    } else {
        "normal scheduling".to_string()
    };
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .expect("rt");
    // The PX4 stand-in for this bench: a UDP socket that records when setpoints arrive.
    let px4 = std::net::UdpSocket::bind("127.0.0.1:0").expect("bind");
    px4.set_read_timeout(Some(Duration::from_millis(50)))
        .expect("timeout");
    let px4_addr = px4.local_addr().expect("addr");
    let (vehicle, streamer) = rt.block_on(async {
        let v = Vehicle::connect(
            &format!("udpout:{px4_addr}"),
            BridgeConfig {
                system_id,
                ..BridgeConfig::default()
            },
        )
        .await
        .expect("link");
        // 2 Hz: the periodic resend then never fires between decisions (every 20 ms, each
        // restarting the period), so every setpoint on the wire is a decision's.
        let s = SetpointStreamer::start(&v, 2.0, Duration::from_millis(200));
        (v, Arc::new(s))
    });
    let world = World::from_toml(
        "name = \"b\"\nfloor_height_m = 0.0\n[[goals]]\nname = \"far\"\npos_m = [500.0, 0.0, 1.5]\n[[starts]]\nname = \"s\"\npos_m = [0.0, 0.0]\n",
    )
    .expect("map");
    let cfg = Config::bundled().expect("config");
    let dir = std::env::temp_dir().join("flight-bench-log");
    let mission = Mission::from_world(&world, 0, 1.5, 0.3, 0.25);
    let setup = flight::vocab::Setup::of(&cfg, &mission, false, "apf");
    let log = Arc::new(FlightLog::create(&dir, &world, monotonic_now_ns(), &setup).expect("log"));
    let phase = Arc::new(PhaseCell::default());
    phase.set(Phase::Guiding);
    let stop = Arc::new(AtomicBool::new(false));
    let (ev_tx, _ev_rx) = std::sync::mpsc::channel();
    let control = ControlLoop {
        mission,
        config: cfg,
        guidance: Box::new(ApfGuidance::default()),
        streamer: streamer.clone(),
        odometry: None,
        phase: phase.clone(),
        events: ev_tx,
        log,
        stop: stop.clone(),
        legs: None,
        decisions: Default::default(),
        mates: None,
    };
    let loop_thread = std::thread::spawn(move || {
        if priority > 0 {
            if let Err(e) = flight::realtime::make_current_thread_fifo(priority) {
                println!("{e}: this pass runs at normal priority");
            }
        }
        let node = SensorNode::new("bench-flight", system_id).expect("node");
        let subs = Subscribers::open(&node).expect("subs");
        control.run(subs)
    });
    // The driver side, publishing as real sensor drivers would.
    let node = SensorNode::new("bench-driver", system_id).expect("node");
    let mut imu_pub = node.publisher::<ImuSample>(Stream::Imu).expect("imu");
    let mut pose_pub = node.publisher::<SlamPose>(Stream::Pose).expect("pose");
    let mut scan_pub = node.publisher::<LidarScan>(Stream::Scan).expect("scan");
    let (mut bare_once, bare_finish) = bare_pipeline(priority);
    let mut bare = Vec::new();
    std::thread::sleep(Duration::from_millis(300));
    let mut latencies = Vec::new();
    let mut buf = [0u8; 512];
    let start = Instant::now();
    let mut k = 0u64;
    let s = scan();
    // Drain what the streamer sent before the loop decided anything (it keeps sending at
    // 50 Hz, so drain for a bounded time, not until silence).
    px4.set_read_timeout(Some(Duration::from_millis(1)))
        .expect("timeout");
    let drain_until = Instant::now() + Duration::from_millis(100);
    while Instant::now() < drain_until {
        let _ = px4.recv(&mut buf);
    }
    while start.elapsed() < Duration::from_secs(SECONDS) {
        // Measure after every sample: only the loop knows which fourth sample it decides on.
        let trigger = k > 40;
        if trigger {
            // Nothing stale in the socket: the next setpoint is this sample's decision.
            px4.set_nonblocking(true).expect("nonblocking");
            while px4.recv(&mut buf).is_ok() {}
            px4.set_nonblocking(false).expect("blocking");
            px4.set_read_timeout(Some(Duration::from_millis(2)))
                .expect("timeout");
        }
        let t = monotonic_now_ns();
        let header = SampleHeader {
            stamp_ns: t,
            seq: 0,
        };
        if k.is_multiple_of(7) {
            let _ = pose_pub.publish(&SlamPose {
                header,
                pos_ned_m: [0.0, 0.0, -1.5],
                q_ned_from_body: [1.0, 0.0, 0.0, 0.0],
                quality: 1.0,
            });
        }
        if k.is_multiple_of(20) {
            let _ = scan_pub.publish(&LidarScan { header, ..s });
        }
        let _ = imu_pub.publish(&ImuSample {
            header,
            accel_body_m_s2: [0.0, 0.0, -9.81],
            gyro_body_rad_s: [0.0; 3],
        });
        k += 1;
        // A sample that triggered a decision: time until its setpoint is on the wire.
        if trigger {
            let deadline = Instant::now() + Duration::from_millis(2);
            while Instant::now() < deadline {
                let Ok(n) = px4.recv(&mut buf) else { break };
                let mut got = false;
                decode_datagram(&buf[..n], &mut DecodeStats::default(), |f| {
                    got |= matches!(f.msg, MavMessage::SET_POSITION_TARGET_LOCAL_NED(_));
                });
                if got {
                    latencies.push(monotonic_now_ns().saturating_sub(t));
                    break;
                }
            }
        }
        // The bare pipeline's turn, half a period later (the stack's p99 is well under
        // 2 ms, so the two never overlap).
        let half = t + 2_500_000;
        while monotonic_now_ns() < half {
            std::thread::sleep(Duration::from_micros(100));
        }
        bare.extend(bare_once());
        // 200 Hz IMU.
        let next = t + 5_000_000;
        while monotonic_now_ns() < next {
            std::thread::sleep(Duration::from_micros(100));
        }
    }
    bare_finish();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let stats = loop_thread.join().expect("loop");
    let mut inner = stats.latencies_ns.clone();
    drop(vehicle);
    let mut wire = latencies.clone();
    println!(
        "[{label}] sample -> setpoint on the wire (iceoryx2 in, loop, streamer, UDP out), {} decisions: median {:.1} us, p99 {:.1} us",
        wire.len(),
        pct(&mut wire, 0.5),
        pct(&mut wire, 0.99)
    );
    println!(
        "[{label}] sample stamp -> setpoint handed to the streamer (inside the loop), {} decisions: median {:.1} us, p99 {:.1} us",
        inner.len(),
        pct(&mut inner, 0.5),
        pct(&mut inner, 0.99)
    );
    let mut b = bare.clone();
    println!(
        "[bare pipeline, priority {priority}] stamp on iceoryx2 -> woken listener -> UDP datagram received, {} samples: median {:.1} us, p99 {:.1} us",
        b.len(),
        pct(&mut b, 0.5),
        pct(&mut b, 0.99)
    );
    (latencies, bare)
}
