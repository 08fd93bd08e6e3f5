//! The iceoryx2 transport on real shared memory: delivery, validation, freshness.

use perception::samples::{ImuSample, LidarScan, SampleHeader};
use perception::time::monotonic_now_ns;
use perception::transport::{Freshness, SensorNode, Stream, IMU_BUFFER};
use std::time::Duration;

fn scan(stamp_ns: u64) -> LidarScan {
    let mut s = LidarScan {
        header: SampleHeader { stamp_ns, seq: 0 },
        angle_increment_rad: std::f32::consts::TAU / 72.0,
        range_min_m: 0.1,
        range_max_m: 12.0,
        count: 72,
        ..LidarScan::default()
    };
    s.ranges_m[..72].fill(2.5);
    s
}

#[test]
fn fresh_stale_dead_and_rejected() {
    let system_id = 240;
    let driver = SensorNode::new("transport-test-driver", system_id).expect("node");
    let reader = SensorNode::new("transport-test-reader", system_id).expect("node");
    let mut sub = reader.subscriber::<LidarScan>(Stream::Scan).expect("sub");
    assert_eq!(sub.freshness(monotonic_now_ns()), Freshness::NeverSeen);
    let mut publisher = driver.publisher::<LidarScan>(Stream::Scan).expect("pub");
    publisher.publish(&scan(monotonic_now_ns())).expect("send");
    assert_eq!(sub.poll(monotonic_now_ns()).map(|s| s.header.seq), Some(0));
    let mut bad = scan(monotonic_now_ns());
    bad.ranges_m[3] = f32::INFINITY;
    publisher.publish(&bad).expect("send");
    publisher.publish(&scan(monotonic_now_ns())).expect("send");
    let now = monotonic_now_ns();
    let got = sub.poll(now).expect("a valid scan");
    assert_eq!(
        got.header.seq, 2,
        "publisher numbers samples; newest valid wins"
    );
    assert_eq!(sub.stats().received, 2);
    assert_eq!(sub.stats().rejected, 1);
    assert_eq!(sub.freshness(now), Freshness::Fresh);
    // Three scan periods (100 ms) later the stream is stale.
    std::thread::sleep(Duration::from_millis(350));
    assert_eq!(sub.freshness(monotonic_now_ns()), Freshness::Stale);
    // No publisher left: dead.
    drop(publisher);
    assert_eq!(sub.freshness(monotonic_now_ns()), Freshness::Dead);
}

#[test]
fn a_sub_microsecond_wait_on_a_dead_publisher_times_out() {
    // iceoryx2 rounds the timeout down to whole microseconds, where zero means "block until a
    // signal": with the publisher gone, a wait of a few ns slept forever (CI, stop 25).
    let (done_tx, done_rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let system_id = 241;
        let driver = SensorNode::new("transport-test-wake-driver", system_id).expect("node");
        let reader = SensorNode::new("transport-test-wake-reader", system_id).expect("node");
        let wake = reader.wake_listener(Stream::Imu).expect("listener");
        let mut publisher = driver.publisher::<ImuSample>(Stream::Imu).expect("pub");
        publisher.publish(&ImuSample::default()).expect("send");
        assert_eq!(
            wake.wait(Duration::from_nanos(1)).expect("wait"),
            1,
            "the signal is taken"
        );
        drop(publisher);
        drop(driver);
        let got: Vec<u64> = [0, 1, 999, 1_001]
            .into_iter()
            .map(|ns| wake.wait(Duration::from_nanos(ns)).expect("wait"))
            .collect();
        let _ = done_tx.send(got);
    });
    // Generous: this checks that the waits return at all, not how fast.
    let got = done_rx
        .recv_timeout(Duration::from_secs(30))
        .expect("every short wait returned");
    assert_eq!(
        got,
        vec![0, 0, 0, 0],
        "nothing signalled after the publisher died"
    );
}

fn imu(seq: u64) -> ImuSample {
    ImuSample {
        header: SampleHeader {
            stamp_ns: monotonic_now_ns(),
            seq,
        },
        accel_body_m_s2: [0.0, 0.0, -9.81],
        gyro_body_rad_s: [0.0; 3],
    }
}

#[test]
fn an_imu_subscriber_queues_a_decisions_samples_and_hands_them_over_in_order() {
    let system_id = 238;
    let driver = SensorNode::new("transport-test-queue-driver", system_id).expect("node");
    let reader = SensorNode::new("transport-test-queue-reader", system_id).expect("node");
    let mut sub = reader.subscriber::<ImuSample>(Stream::Imu).expect("sub");
    assert_eq!(sub.buffer_size(), IMU_BUFFER);
    let mut publisher = driver.publisher::<ImuSample>(Stream::Imu).expect("pub");
    // What the flight loop sleeps through between two decisions, and one more.
    for k in 0..5 {
        publisher.publish(&imu(k)).expect("send");
    }
    let seqs: Vec<u64> = std::iter::from_fn(|| sub.take_oldest())
        .map(|s| s.header.seq)
        .collect();
    assert_eq!(seqs, [0, 1, 2, 3, 4]);
    assert_eq!(sub.stats().received, 5);
    assert_eq!(sub.stats().gaps, 0);
}

#[test]
fn an_imu_service_a_driver_made_with_iceoryx2s_defaults_still_opens() {
    use iceoryx2::prelude::*;
    let system_id = 237;
    // A driver of our layout that knows nothing of the queue (iceoryx2's default: 2).
    let node = NodeBuilder::new()
        .create::<ipc::Service>()
        .expect("driver node");
    let name = Stream::Imu.service_name(system_id);
    let service_name: ServiceName = name.as_str().try_into().expect("name");
    let service = node
        .service_builder(&service_name)
        .publish_subscribe::<ImuSample>()
        .open_or_create()
        .expect("driver's service");
    let publisher = service.publisher_builder().create().expect("publisher");
    let reader = SensorNode::new("transport-test-default-reader", system_id).expect("node");
    let mut sub = reader
        .subscriber::<ImuSample>(Stream::Imu)
        .expect("opened as the driver made it");
    // The loop then wakes for every sample (flight::control's cadence needs a longer queue).
    assert_eq!(sub.buffer_size(), 2);
    publisher.send_copy(imu(0)).expect("send");
    assert_eq!(sub.take_oldest().map(|s| s.header.seq), Some(0));
}
