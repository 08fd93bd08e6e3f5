//! Wake-up latency of the sensor transport: a driver thread publishes an IMU sample and
//! signals its event every 5 ms; a consumer thread sleeps on the event (as the control loop
//! does), takes the sample and notes how long after its stamp it had it. Beside it, the same
//! with a plain poll every 100 us (the loop before events), for comparison on the same machine.
//!
//! Run: `cargo bench -p perception --bench wake`. Results go in docs/benchmarks.md.

use perception::samples::{ImuSample, SampleHeader};
use perception::time::monotonic_now_ns;
use perception::transport::{SensorNode, Stream};
use std::time::Duration;

const SAMPLES: usize = 2000;

fn pct(v: &mut [u64], p: f64) -> f64 {
    v.sort_unstable();
    v[((v.len() as f64 - 1.0) * p).round() as usize] as f64 / 1000.0
}

fn run(system_id: u8, by_event: bool) -> Vec<u64> {
    let consumer = std::thread::spawn(move || {
        let node = SensorNode::new(&format!("wake-rx-{system_id}"), system_id).expect("node");
        let mut sub = node.subscriber::<ImuSample>(Stream::Imu).expect("sub");
        let wake = node.wake_listener(Stream::Imu).expect("listener");
        let mut lat = Vec::with_capacity(SAMPLES);
        while lat.len() < SAMPLES {
            if by_event {
                let _ = wake.wait(Duration::from_millis(50));
            } else {
                std::thread::sleep(Duration::from_micros(100));
            }
            if let Some(s) = sub.poll(monotonic_now_ns()) {
                lat.push(monotonic_now_ns().saturating_sub(s.header.stamp_ns));
            }
        }
        lat
    });
    let node = SensorNode::new(&format!("wake-tx-{system_id}"), system_id).expect("node");
    let mut publisher = node.publisher::<ImuSample>(Stream::Imu).expect("pub");
    std::thread::sleep(Duration::from_millis(200));
    while !consumer.is_finished() {
        let s = ImuSample {
            header: SampleHeader {
                stamp_ns: monotonic_now_ns(),
                seq: 0,
            },
            accel_body_m_s2: [0.0, 0.0, -9.81],
            gyro_body_rad_s: [0.0; 3],
        };
        let _ = publisher.publish(&s);
        std::thread::sleep(Duration::from_millis(5));
    }
    consumer.join().expect("consumer")
}

fn main() {
    for (label, by_event, id) in [
        ("event wait", true, 211u8),
        ("poll every 100 us", false, 212),
    ] {
        let mut lat = run(id, by_event);
        println!(
            "{label:<18} {SAMPLES} samples: published -> taken median {:.1} us, p99 {:.1} us",
            pct(&mut lat, 0.5),
            pct(&mut lat, 0.99)
        );
    }
}
