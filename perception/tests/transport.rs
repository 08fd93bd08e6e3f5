//! The iceoryx2 transport on real shared memory: delivery, validation, freshness.

use perception::samples::{LidarScan, SampleHeader};
use perception::time::monotonic_now_ns;
use perception::transport::{Freshness, SensorNode, Stream};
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
