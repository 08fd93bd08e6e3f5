//! The companion bridge against the stand-in vehicle, over real UDP on loopback.
//!
//! Each test uses its own PX4 instance number, so the suites can run in parallel.

use crate::util::{connect, dist_xy, start_sitl, ONE_WALL, OPEN_FLOOR};
use mavlink::dialects::common::{MavLandedState, MavResult};
use mavlink_bridge::{
    BridgeConfig, CommandError, Px4Mode, SetpointFrame, SetpointStreamer, Vehicle, VelocitySetpoint,
};
use std::time::Duration;
use tokio::time::Instant;

const STREAM_HZ: f64 = 50.0;

/// Flies to `target` (NED, metres) with a proportional velocity loop on telemetry.
async fn fly_to(v: &Vehicle, streamer: &SetpointStreamer, target: [f32; 3], timeout: Duration) {
    let deadline = Instant::now() + timeout;
    let mut tick = tokio::time::interval(Duration::from_millis(20));
    loop {
        tick.tick().await;
        let s = v.state();
        let p = s.pos_ned_m.expect("position");
        let e = [target[0] - p[0], target[1] - p[1], target[2] - p[2]];
        let dist = (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt();
        let speed = s
            .vel_ned_m_s
            .map_or(0.0, |u| (u[0] * u[0] + u[1] * u[1]).sqrt());
        if dist < 0.1 && speed < 0.15 {
            return;
        }
        assert!(
            Instant::now() < deadline,
            "did not reach {target:?}, at {p:?}"
        );
        let k = 1.0;
        let mut vel = [k * e[0], k * e[1], k * e[2]];
        let n = (vel[0] * vel[0] + vel[1] * vel[1]).sqrt();
        if n > 1.0 {
            vel[0] /= n;
            vel[1] /= n;
        }
        vel[2] = vel[2].clamp(-0.5, 0.5);
        streamer.set(VelocitySetpoint {
            frame: SetpointFrame::LocalNed,
            vel_m_s: vel,
            yaw_rate_rad_s: 0.0,
        });
    }
}

/// Arms, takes off to 1.5 m and enters OFFBOARD with a 50 Hz stream (200 ms watchdog).
async fn airborne_in_offboard(v: &Vehicle) -> SetpointStreamer {
    v.arm().await.expect("arm");
    v.takeoff(1.5).await.expect("take off");
    let streamer = SetpointStreamer::start(v, STREAM_HZ, Duration::from_millis(200));
    v.start_offboard(&streamer, Duration::from_millis(1200))
        .await
        .expect("offboard");
    streamer
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bridge_flies_a_square_and_lands() {
    let sitl = start_sitl(11, OPEN_FLOOR).await;
    let v = connect(&sitl).await;
    v.arm().await.expect("arm");
    v.takeoff(1.5).await.expect("take off");
    let p0 = v.state().pos_ned_m.expect("position");
    assert!((p0[2] + 1.5).abs() < 0.2, "take-off height {p0:?}");

    let streamer = SetpointStreamer::start(&v, STREAM_HZ, Duration::from_millis(200));
    v.start_offboard(&streamer, Duration::from_millis(1200))
        .await
        .expect("offboard");
    assert_eq!(v.state().mode, Some(Px4Mode::Offboard));

    let corners = [
        [p0[0] + 2.0, p0[1], -1.5],
        [p0[0] + 2.0, p0[1] + 2.0, -1.5],
        [p0[0], p0[1] + 2.0, -1.5],
        [p0[0], p0[1], -1.5],
    ];
    for c in corners {
        fly_to(&v, &streamer, c, Duration::from_secs(15)).await;
        // The vehicle's own truth must agree with what telemetry told the bridge.
        let t = sitl.truth();
        let truth = [
            t.pos_ned_m.x as f32,
            t.pos_ned_m.y as f32,
            t.pos_ned_m.z as f32,
        ];
        assert!(dist_xy(truth, c) < 0.25, "corner {c:?}: truth {truth:?}");
        assert!((truth[2] - c[2]).abs() < 0.2, "height at {c:?}: {truth:?}");
    }
    assert_eq!(streamer.status().stalls, 0, "the producer never stalled");
    assert!(streamer.status().sent > 100);

    v.land(Duration::from_secs(10)).await.expect("land");
    streamer.stop();
    // Disarm right away (auto-disarm would also do it after COM_DISARM_LAND).
    match v.disarm().await {
        Ok(()) => {}
        Err(e) => panic!("disarm: {e}"),
    }
    v.wait_for("disarmed", Duration::from_secs(3), |s| !s.armed)
        .await
        .expect("disarmed");
    let t = sitl.truth();
    assert!(t.crashes.is_empty(), "{:?}", t.crashes);
    assert!(!t.armed);
    assert!(t.pos_ned_m.z.abs() < 0.01, "on the floor");
    assert!(dist_xy([t.pos_ned_m.x as f32, t.pos_ned_m.y as f32, 0.0], p0) < 0.3);
    assert_eq!(t.onboard_link.decode.bad_crc, 0);
    sitl.stop().await.expect("stop");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn offboard_without_stream_is_temporarily_rejected() {
    let sitl = start_sitl(12, OPEN_FLOOR).await;
    let v = connect(&sitl).await;
    v.arm().await.expect("arm");
    let err = v.set_mode(Px4Mode::Offboard).await.expect_err("no stream");
    assert_eq!(
        err,
        CommandError::Denied {
            command: mavlink::dialects::common::MavCmd::MAV_CMD_DO_SET_MODE,
            result: MavResult::MAV_RESULT_TEMPORARILY_REJECTED
        }
    );
    assert_ne!(v.state().mode, Some(Px4Mode::Offboard));
    // Unknown commands are UNSUPPORTED, as PX4 answers them.
    let err = v
        .command(
            mavlink::dialects::common::MavCmd::MAV_CMD_DO_SET_ROI_NONE,
            [0.0; 7],
        )
        .await
        .expect_err("unsupported");
    assert!(matches!(
        err,
        CommandError::Denied {
            result: MavResult::MAV_RESULT_UNSUPPORTED,
            ..
        }
    ));
    sitl.stop().await.expect("stop");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stopping_the_stream_triggers_the_failsafe() {
    let sitl = start_sitl(13, OPEN_FLOOR).await;
    let v = connect(&sitl).await;
    let loss_t = 0.5_f32;
    v.set_param_f32("COM_OF_LOSS_T", loss_t)
        .await
        .expect("param");
    v.set_param_f32("COM_FAIL_ACT_T", 1.0).await.expect("param");
    let streamer = airborne_in_offboard(&v).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let period_s = 1.0 / STREAM_HZ as f32;
    let mut truth_rx = sitl.watch();
    streamer.stop();
    let stopped = Instant::now();
    // Ground truth flips mode as soon as PX4's rule fires.
    let left = tokio::time::timeout(Duration::from_secs(5), async {
        loop {
            if truth_rx.borrow_and_update().mode != sitl::commander::FlightMode::Offboard {
                return Instant::now();
            }
            truth_rx.changed().await.expect("sitl alive");
        }
    })
    .await
    .expect("left offboard");
    let after_s = (left - stopped).as_secs_f32();
    assert!(
        after_s <= loss_t + period_s + 0.1,
        "left offboard {after_s:.3} s after the stream stopped (COM_OF_LOSS_T {loss_t})"
    );
    assert!(after_s >= loss_t - 0.05, "left too early: {after_s:.3} s");
    // The bridge sees it too, from HEARTBEAT (1 Hz) and STATUSTEXT.
    v.wait_for("hold", Duration::from_secs(2), |s| {
        s.mode == Some(Px4Mode::Hold)
    })
    .await
    .expect("hold seen");
    // Hold for COM_FAIL_ACT_T, then the COM_OBL_RC_ACT action (land) and auto-disarm.
    v.wait_for("land", Duration::from_secs(3), |s| {
        s.mode == Some(Px4Mode::Land)
    })
    .await
    .expect("land");
    v.wait_for("landed and disarmed", Duration::from_secs(10), |s| {
        s.landed == Some(MavLandedState::MAV_LANDED_STATE_ON_GROUND) && !s.armed
    })
    .await
    .expect("landed");
    assert!(sitl.truth().crashes.is_empty());
    sitl.stop().await.expect("stop");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn flying_into_a_wall_is_a_crash_reported_on_mavlink() {
    let sitl = start_sitl(14, ONE_WALL).await;
    let v = connect(&sitl).await;
    let streamer = airborne_in_offboard(&v).await;
    let mut frames = v.link().subscribe();
    let east = VelocitySetpoint {
        frame: SetpointFrame::BodyNed,
        vel_m_s: [0.0, 1.0, 0.0],
        yaw_rate_rad_s: 0.0,
    };
    streamer.set(east);
    let crash_text = tokio::time::timeout(Duration::from_secs(10), async {
        loop {
            let f = frames.recv().await.expect("link open");
            streamer.set(east);
            if let mavlink::dialects::common::MavMessage::STATUSTEXT(t) = f.msg {
                let text = mavlink_bridge::vehicle::statustext(&t);
                if text.starts_with("Crash") {
                    return text;
                }
            }
        }
    })
    .await
    .expect("crash reported");
    assert!(crash_text.contains("east_wall"), "{crash_text}");
    // Ground truth is published every 20 ms of simulated time: wait for the next one.
    let mut truth_rx = sitl.watch();
    let t = tokio::time::timeout(Duration::from_secs(2), async {
        loop {
            let t = truth_rx.borrow_and_update().clone();
            if !t.crashes.is_empty() {
                return t;
            }
            truth_rx.changed().await.expect("sitl alive");
        }
    })
    .await
    .expect("crash in ground truth");
    assert_eq!(t.crashes.len(), 1);
    assert!(!t.armed, "a crash disarms");
    // A crashed vehicle refuses to arm again.
    streamer.stop();
    v.wait_for("disarmed", Duration::from_secs(3), |s| !s.armed)
        .await
        .expect("disarmed seen");
    let err = v.arm().await.expect_err("arming after crash");
    assert!(matches!(err, CommandError::Denied { .. }), "{err}");
    sitl.stop().await.expect("stop");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn garbage_bad_crc_truncated_and_wrong_target_are_survived() {
    use mavlink::dialects::common::*;
    use mavlink_bridge::codec::Encoder;
    let sitl = start_sitl(15, OPEN_FLOOR).await;
    let sock = tokio::net::UdpSocket::bind("127.0.0.1:0")
        .await
        .expect("bind");
    let to = format!("127.0.0.1:{}", sitl.ports.onboard_listen);
    let mut enc = Encoder::new(200, 190);
    let cmd = |target: u8| {
        MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            command: MavCmd::MAV_CMD_REQUEST_MESSAGE,
            param1: 148.0,
            target_system: target,
            target_component: 1,
            ..Default::default()
        })
    };
    // Pseudo-random garbage datagrams.
    let mut x: u32 = 0x1234_5678;
    for _ in 0..200 {
        let len = 1 + (x % 300) as usize;
        let d: Vec<u8> = (0..len)
            .map(|_| {
                x = x.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                (x >> 24) as u8
            })
            .collect();
        sock.send_to(&d, &to).await.expect("send");
        // Paced, so the SITL's socket buffer never overflows: we test parsing, not UDP loss.
        tokio::time::sleep(Duration::from_micros(500)).await;
    }
    // Bad CRCs.
    for _ in 0..20 {
        let mut b = Vec::new();
        enc.encode(&cmd(1), &mut b);
        let n = b.len();
        b[n - 2] ^= 0x5A;
        sock.send_to(&b, &to).await.expect("send");
    }
    // Truncated frames.
    for cut in [3usize, 10, 20] {
        let mut b = Vec::new();
        enc.encode(&cmd(1), &mut b);
        sock.send_to(&b[..cut.min(b.len() - 1)], &to)
            .await
            .expect("send");
    }
    // Wrong target system: must be ignored, not answered.
    let mut b = Vec::new();
    enc.encode(&cmd(77), &mut b);
    sock.send_to(&b, &to).await.expect("send");
    // A valid request still gets its answer. Telemetry has been filling our receive buffer
    // meanwhile (a full buffer drops datagrams, ACKs included), so retry as a GCS would.
    let mut b = Vec::new();
    enc.encode(&cmd(sitl.system_id), &mut b);
    let mut buf = vec![0u8; 2048];
    let mut got_ack = None;
    for _ in 0..6 {
        sock.send_to(&b, &to).await.expect("send");
        got_ack = tokio::time::timeout(Duration::from_millis(500), async {
            loop {
                let (n, _) = sock.recv_from(&mut buf).await.expect("recv");
                let mut stats = mavlink_bridge::codec::DecodeStats::default();
                let mut ack = None;
                mavlink_bridge::codec::decode_datagram(&buf[..n], &mut stats, |f| {
                    if let MavMessage::COMMAND_ACK(a) = f.msg {
                        ack = Some(a);
                    }
                });
                if let Some(a) = ack {
                    return a;
                }
            }
        })
        .await
        .ok();
        if got_ack.is_some() {
            break;
        }
    }
    let got_ack = got_ack.expect("ack after garbage");
    assert_eq!(got_ack.result, MavResult::MAV_RESULT_ACCEPTED);
    assert_eq!(got_ack.target_system, 200);
    tokio::time::sleep(Duration::from_millis(100)).await;
    let s = sitl.truth().onboard_link;
    assert!(s.decode.bad_crc >= 20, "{s:?}");
    assert!(s.decode.truncated >= 3, "{s:?}");
    assert!(s.decode.garbage_bytes > 1000, "{s:?}");
    assert_eq!(s.wrong_target, 1, "{s:?}");
    assert!(
        (1..=6).contains(&s.commands),
        "only the valid command (and its retries) was handled: {s:?}"
    );
    sitl.stop().await.expect("stop");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stalled_producer_gets_a_hover_not_silence() {
    let sitl = start_sitl(19, OPEN_FLOOR).await;
    let v = connect(&sitl).await;
    let streamer = airborne_in_offboard(&v).await;
    // One command, then the producer goes quiet.
    streamer.set(VelocitySetpoint {
        frame: SetpointFrame::LocalNed,
        vel_m_s: [1.0, 0.0, 0.0],
        yaw_rate_rad_s: 0.0,
    });
    assert!(
        !streamer.set(VelocitySetpoint {
            frame: SetpointFrame::LocalNed,
            vel_m_s: [f32::NAN, 0.0, 0.0],
            yaw_rate_rad_s: 0.0,
        }),
        "a NaN command is refused"
    );
    tokio::time::sleep(Duration::from_millis(2500)).await;
    let st = streamer.status();
    assert!(st.stalled, "{st:?}");
    assert_eq!(st.stalls, 1);
    assert!(st.hovers > 50, "{st:?}");
    let t = sitl.truth();
    // Still in OFFBOARD (the stream never stopped), and the hover has stopped the vehicle.
    assert_eq!(t.mode, sitl::commander::FlightMode::Offboard);
    assert!(t.vel_ned_m_s.norm() < 0.1, "{:?}", t.vel_ned_m_s);
    assert!(
        t.pos_ned_m.x > 0.1 && t.pos_ned_m.x < 1.0,
        "moved a little: {}",
        t.pos_ned_m.x
    );
    streamer.stop();
    sitl.stop().await.expect("stop");
}

/// A stand-in that requires signing, as an autopilot that enforces it does: a bridge with the
/// key arms and takes off; a bridge without it hears the vehicle (its telemetry is signed, and
/// an unsigned bridge accepts anything) but every command it sends is refused.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_signing_stand_in_flies_a_signed_bridge_and_refuses_an_unsigned_one() {
    use mavlink_bridge::signing::SigningKey;
    let key = SigningKey::from_bytes(core::array::from_fn(|i| 0xA0 ^ i as u8));
    let signing_sitl = |instance| {
        let key = key.clone();
        async move {
            sitl::runner::start(
                world::World::from_toml(OPEN_FLOOR).expect("map"),
                sitl::runner::SitlOptions {
                    instance,
                    signing_key: Some(key),
                    ..sitl::runner::SitlOptions::default()
                },
            )
            .await
            .expect("sitl starts")
        }
    };
    {
        let sitl = signing_sitl(16).await;
        let url = format!("udpin:127.0.0.1:{}", sitl.ports.onboard_remote);
        let unsigned = Vehicle::connect(
            &url,
            BridgeConfig {
                system_id: sitl.system_id,
                ack_timeout: Duration::from_millis(300),
                ..BridgeConfig::default()
            },
        )
        .await
        .expect("link");
        unsigned
            .wait_connected(Duration::from_secs(5))
            .await
            .expect("the signed heartbeat is heard");
        tokio::time::sleep(Duration::from_secs(4)).await; // past the boot-time checks
        assert!(
            unsigned.arm().await.is_err(),
            "an unsigned ARM must be refused"
        );
        assert!(!sitl.truth().armed);
        let refused = sitl.truth().onboard_link.signing.unsigned;
        assert!(refused > 0, "the stand-in counted the unsigned frames");
    }
    let sitl = signing_sitl(17).await;
    let signed = Vehicle::connect(
        &format!("udpin:127.0.0.1:{}", sitl.ports.onboard_remote),
        BridgeConfig {
            system_id: sitl.system_id,
            signing_key: Some(key),
            ..BridgeConfig::default()
        },
    )
    .await
    .expect("signed link");
    signed
        .wait_connected(Duration::from_secs(5))
        .await
        .expect("vehicle seen");
    signed
        .wait_armable(Duration::from_secs(10))
        .await
        .expect("armable");
    signed.arm().await.expect("a signed ARM is taken");
    signed.takeoff(1.5).await.expect("take off");
    assert!(sitl.truth().armed);
    let s = sitl.truth().onboard_link.signing;
    assert!(s.accepted > 3 && s.refused() == 0, "{s:?}");
    assert_eq!(
        signed
            .link()
            .counters
            .refused_in
            .load(std::sync::atomic::Ordering::Relaxed),
        0,
        "the vehicle's signed telemetry passes the bridge's check"
    );
    signed.land(Duration::from_secs(10)).await.expect("land");
}
