//! The control loop honours a policy's decision rate (the manifest's `decision_hz`): it asks
//! the policy for a new action that often and holds it in between, while the loop itself (and
//! the safety layer, and the setpoints) keep their 50 Hz. Real iceoryx2 services and a real
//! UDP link, as in flight.

use flight::config::Config;
use flight::control::{ControlLoop, PhaseCell, Subscribers};
use flight::log::FlightLog;
use flight::mission::Mission;
use flight::vocab::Phase;
use mavlink_bridge::{BridgeConfig, SetpointStreamer, Vehicle};
use perception::samples::{ImuSample, LidarScan, SampleHeader, SlamPose};
use perception::time::monotonic_now_ns;
use perception::transport::{SensorNode, Stream};
use policy::obs::Observation;
use policy::{Action, Guidance};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;
use world::World;

/// Counts its decisions; flies straight ahead.
struct Counting {
    hz: Option<f32>,
    calls: Arc<AtomicU64>,
}

impl Guidance for Counting {
    fn decide(&mut self, _obs: &Observation) -> Action {
        self.calls.fetch_add(1, Ordering::Relaxed);
        Action {
            vx: 0.2,
            ..Action::default()
        }
    }
    fn name(&self) -> &str {
        "counting"
    }
    fn decision_hz(&self) -> Option<f32> {
        self.hz
    }
}

/// What one flight of the loop did.
struct Flown {
    /// Policy calls.
    calls: u64,
    /// Loop decisions.
    decisions: u64,
    /// IMU samples published and taken by the loop.
    published: u64,
    taken: u64,
    /// The control thread's voluntary context switches (its sleeps and waits) while it ran.
    sleeps: u64,
}

/// The calling thread's voluntary context switches so far.
fn voluntary_switches() -> u64 {
    std::fs::read_to_string("/proc/thread-self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("voluntary_ctxt_switches:"))
                .and_then(|v| v.trim().parse().ok())
        })
        .unwrap_or(0)
}

/// Flies the loop for `seconds` of 200 Hz IMU.
fn fly(system_id: u8, hz: Option<f32>, seconds: f64) -> Flown {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .expect("runtime");
    let px4 = std::net::UdpSocket::bind("127.0.0.1:0").expect("bind");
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
        let s = SetpointStreamer::start(&v, 20.0, Duration::from_millis(500));
        (v, Arc::new(s))
    });
    let world = World::from_toml(
        "name = \"r\"\nfloor_height_m = 0.0\n[[goals]]\nname = \"far\"\npos_m = [500.0, 0.0, 1.5]\n[[starts]]\nname = \"s\"\npos_m = [0.0, 0.0]\n",
    )
    .expect("map");
    let dir = std::env::temp_dir().join(format!("flight-rate-{system_id}-{}", std::process::id()));
    let config = Config::bundled().expect("config");
    let mission = Mission::from_world(&world, 0, 1.5, 0.3, 0.25);
    let setup = flight::vocab::Setup::of(&config, &mission, false, "counting");
    let log = Arc::new(FlightLog::create(&dir, &world, monotonic_now_ns(), &setup).expect("log"));
    let phase = Arc::new(PhaseCell::default());
    phase.set(Phase::Guiding);
    let stop = Arc::new(AtomicBool::new(false));
    let calls = Arc::new(AtomicU64::new(0));
    let (ev_tx, _ev_rx) = std::sync::mpsc::channel();
    let control = ControlLoop {
        mission,
        config,
        guidance: Box::new(Counting {
            hz,
            calls: calls.clone(),
        }),
        streamer,
        odometry: None,
        phase,
        events: ev_tx,
        log,
        stop: stop.clone(),
        legs: None,
        decisions: Default::default(),
        mates: None,
    };
    // iceoryx2 ports stay on the thread that opened them.
    let loop_thread = std::thread::spawn(move || {
        let node = SensorNode::new(&format!("rate-flight-{system_id}"), system_id).expect("node");
        let subs = Subscribers::open(&node).expect("subscribers");
        let before = voluntary_switches();
        let stats = control.run(subs);
        (stats, voluntary_switches() - before)
    });
    let node = SensorNode::new(&format!("rate-driver-{system_id}"), system_id).expect("node");
    let mut imu = node.publisher::<ImuSample>(Stream::Imu).expect("imu");
    let mut pose = node.publisher::<SlamPose>(Stream::Pose).expect("pose");
    let mut scan = node.publisher::<LidarScan>(Stream::Scan).expect("scan");
    let mut s = LidarScan {
        angle_increment_rad: std::f32::consts::TAU / 72.0,
        range_min_m: 0.1,
        range_max_m: 12.0,
        count: 72,
        ..LidarScan::default()
    };
    s.ranges_m[..72].fill(5.0);
    std::thread::sleep(Duration::from_millis(300));
    let samples = (seconds * 200.0) as u64;
    let start = monotonic_now_ns();
    for k in 0..samples {
        let header = SampleHeader {
            stamp_ns: monotonic_now_ns(),
            seq: k,
        };
        // Pose and scan at 40 Hz: fresh at every decision.
        if k % 5 == 0 {
            pose.publish(&SlamPose {
                header,
                pos_ned_m: [0.0, 0.0, -1.5],
                q_ned_from_body: [1.0, 0.0, 0.0, 0.0],
                quality: 1.0,
            })
            .expect("pose");
            scan.publish(&LidarScan { header, ..s }).expect("scan");
        }
        imu.publish(&ImuSample {
            header,
            accel_body_m_s2: [0.0, 0.0, -9.81],
            gyro_body_rad_s: [0.0; 3],
        })
        .expect("imu");
        let next = start + (k + 1) * 5_000_000;
        while monotonic_now_ns() < next {
            std::thread::sleep(Duration::from_micros(500));
        }
    }
    stop.store(true, Ordering::Relaxed);
    let (stats, sleeps) = loop_thread.join().expect("loop");
    drop(vehicle);
    let _ = std::fs::remove_dir_all(&dir);
    Flown {
        calls: calls.load(Ordering::Relaxed),
        decisions: stats.decisions,
        published: samples,
        taken: stats.received[0],
        sleeps,
    }
}

#[test]
fn a_policy_trained_at_10_hz_decides_at_10_hz_in_a_50_hz_loop() {
    let Flown {
        calls, decisions, ..
    } = fly(241, Some(10.0), 3.0);
    // The loop decides at 50 Hz (150 in 3 s, less the start-up); the policy a fifth as often.
    assert!(decisions > 100, "loop decisions {decisions}");
    let ratio = decisions as f64 / calls as f64;
    assert!(
        (4.0..=6.0).contains(&ratio),
        "{calls} policy calls in {decisions} loop decisions"
    );
}

#[test]
fn guidance_without_a_rate_decides_every_time() {
    let Flown {
        calls, decisions, ..
    } = fly(242, None, 2.0);
    assert!(decisions > 60, "loop decisions {decisions}");
    assert_eq!(calls, decisions);
}

#[test]
fn the_loop_takes_every_imu_sample_and_sleeps_through_those_that_start_no_decision() {
    let f = fly(243, None, 3.0);
    // Every sample reaches the estimator, in order, though the loop sleeps through three of
    // every four (the queue holds them).
    assert!(
        f.taken >= f.published - 2,
        "{} of {} IMU samples taken",
        f.taken,
        f.published
    );
    // Woken by every sample the loop would sleep four times a decision (200 Hz IMU, 50 Hz
    // decisions); sleeping through the three that start none, about twice.
    let per_decision = f.sleeps as f64 / f.decisions.max(1) as f64;
    eprintln!(
        "{} sleeps in {} decisions ({per_decision:.2} a decision), {} of {} IMU samples taken",
        f.sleeps, f.decisions, f.taken, f.published
    );
    assert!(f.decisions > 100, "loop decisions {}", f.decisions);
    assert!(
        per_decision < 3.2,
        "{} sleeps in {} decisions: {per_decision:.2} a decision",
        f.sleeps,
        f.decisions
    );
}
