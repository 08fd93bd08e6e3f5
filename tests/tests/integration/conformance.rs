//! One conformance suite, two backends: the same client sequences, with the same tolerances,
//! fly our stand-in (always) and PX4 v1.16 SIH (when `PX4_SIH` names a PX4 build directory,
//! `../shared/px4/README.md`; started by `scripts/px4_sih.sh`). Without `PX4_SIH` every PX4
//! case prints a loud SKIPPED line and passes: CI cannot build PX4.
//!
//! The sequences are what clients ship: MAVSDK's standard offboard sequence
//! (`tests/py/mavsdk_sequence.py`), a pymavlink ground station (`tests/py/gcs_sequence.py`), and
//! our bridge's own helpers with the PX4 rules a client meets on the way (arming refused
//! during boot, OFFBOARD refused without a setpoint, offboard loss, landing and auto-disarm).
//!
//! Every case prints one `MEASURE <case> key=value ...` line of what it measured (heights by the
//! estimate and by the ground truth, corner errors, mode-change delays): `scripts/px4_conformance.sh N`
//! runs the PX4 cases N times on fresh PX4 starts and reports each case's pass rate and the
//! spread of each quantity. The PX4 cases take PX4 instances of their own (the ground station
//! 0: PX4's GCS link sends to 14550 whatever its instance; the others 2 and 3), so they can
//! run at once.
//!
//! Needs Python 3 with pymavlink and mavsdk (`.ci/run` installs both).

use crate::util::{start_sitl_with, OPEN_FLOOR};
use mavlink::dialects::common::MavResult;
use mavlink_bridge::{
    BridgeConfig, CommandError, Px4Mode, SetpointFrame, SetpointStreamer, Vehicle, VelocitySetpoint,
};
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// A running PX4 SIH, stopped when dropped.
struct Px4 {
    script: PathBuf,
    instance: u8,
}

impl Px4 {
    /// Starts PX4 SIH from `PX4_SIH`, or says loudly why not and returns None.
    fn start(case: &str, instance: u8) -> Option<Self> {
        let Some(build) = std::env::var_os("PX4_SIH") else {
            eprintln!(
                "SKIPPED (loudly): conformance case `{case}` against PX4 needs PX4_SIH=<PX4 v1.16 \
                 build/px4_sitl_default>; see ../shared/px4/README.md. It ran against the stand-in only."
            );
            return None;
        };
        let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../scripts/px4_sih.sh");
        let run_dir = std::env::temp_dir().join(format!("px4-conformance-{}", std::process::id()));
        let out = std::process::Command::new("bash")
            .arg(&script)
            .args(["start", "--fresh", "-i", &instance.to_string()])
            .env("PX4_SIH", build)
            .env("PX4_RUN_DIR", &run_dir)
            .output()
            .expect("bash runs");
        assert!(
            out.status.success(),
            "PX4 did not start:\n{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        std::env::set_var("PX4_RUN_DIR", &run_dir);
        Some(Self { script, instance })
    }
}

impl Drop for Px4 {
    fn drop(&mut self) {
        let _ = std::process::Command::new("bash")
            .arg(&self.script)
            .args(["stop", "-i", &self.instance.to_string()])
            .output();
    }
}

/// Runs a script from `tests/py` and returns its stdout; panics with its output on failure.
async fn run_script(name: &str, args: &[String]) -> String {
    let script = format!("{}/py/{name}", env!("CARGO_MANIFEST_DIR"));
    let python = std::env::var("PYTHON").unwrap_or_else(|_| "python3".into());
    let args = args.to_vec();
    let out = tokio::task::spawn_blocking(move || {
        std::process::Command::new(python)
            .arg(script)
            .args(args)
            .output()
    })
    .await
    .expect("join")
    .expect("python3 runs");
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success() && stdout.lines().any(|l| l == "OK"),
        "{name} failed ({}):\n{stdout}\n{stderr}",
        out.status
    );
    stdout
}

/// The pymavlink ground station: health after boot, parameters, arm, take-off (its height on
/// the ground truth), an offboard square by closed-loop velocity, land, auto-disarm. Returns
/// what it measured (`key=value` pairs: corner errors in metres by the estimate and the
/// ground truth, heights, mode-change delays).
async fn gcs_sequence(instance: u8) -> String {
    let stdout = run_script(
        "gcs_sequence.py",
        &["--instance".into(), instance.to_string()],
    )
    .await;
    let corners = stdout
        .lines()
        .find_map(|l| l.strip_prefix("CORNERS "))
        .expect("corner errors printed")
        .split_whitespace()
        .map(|x| x.parse::<f64>())
        .collect::<Result<Vec<_>, _>>()
        .expect("numbers");
    assert_eq!(corners.len(), 4, "{stdout}");
    measured(&stdout)
}

/// The `MEASURE` line of a script's output, without its prefix.
fn measured(stdout: &str) -> String {
    stdout
        .lines()
        .find_map(|l| l.strip_prefix("MEASURE "))
        .expect("measured quantities printed")
        .to_string()
}

/// MAVSDK's standard sequence, as it ships: one setpoint, then `offboard.start()`.
async fn mavsdk_sequence(instance: u8) -> String {
    let stdout = run_script("mavsdk_sequence.py", &[instance.to_string()]).await;
    assert!(stdout.contains("Autopilot.PX4"), "{stdout}");
    assert!(stdout.contains("is_armable=True"), "{stdout}");
    measured(&stdout)
}

/// The bridge's helpers and the rules a client meets; returns what it measured (the height by
/// the estimate, metres moved in 2 s at 1 m/s, seconds to leave OFFBOARD after the stream
/// stopped).
async fn bridge_sequence(instance: u8) -> String {
    let v = Vehicle::connect(
        &format!("udpin:127.0.0.1:{}", 14540 + u16::from(instance)),
        BridgeConfig {
            system_id: instance + 1,
            ..BridgeConfig::default()
        },
    )
    .await
    .expect("bridge");
    v.wait_connected(Duration::from_secs(15))
        .await
        .expect("connected");
    // Boot: the pre-arm checks fail for a few seconds, and arming is refused meanwhile.
    if !v.state().armable {
        assert_eq!(
            v.arm().await,
            Err(CommandError::Denied {
                command: mavlink::dialects::common::MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                result: MavResult::MAV_RESULT_TEMPORARILY_REJECTED
            }),
            "arming during boot"
        );
    }
    v.wait_armable(Duration::from_secs(30))
        .await
        .expect("pre-arm checks pass");
    v.set_param_f32("COM_OF_LOSS_T", 1.0).await.expect("param");
    let ground_z = v.state().pos_ned_m.expect("position")[2];
    v.arm().await.expect("arm");
    v.takeoff(1.5)
        .await
        .expect("take-off done on the autopilot's word");
    let up = ground_z - v.state().pos_ned_m.expect("position")[2];
    // By the autopilot's own estimate, which wanders 0.1-0.5 m in height on PX4 SIH.
    assert!((0.7..=2.2).contains(&up), "took off to {up:.2} m");
    // OFFBOARD without a setpoint: the second DO_SET_MODE ACK refuses it.
    match v.set_mode(Px4Mode::Offboard).await {
        Err(CommandError::Denied { result, .. }) => {
            assert_eq!(result, MavResult::MAV_RESULT_TEMPORARILY_REJECTED)
        }
        other => panic!("OFFBOARD without setpoints: {other:?}"),
    }
    // MAVSDK's timing: half a second of stream, then the switch.
    let streamer = SetpointStreamer::start(&v, 20.0, Duration::from_millis(300));
    v.start_offboard(&streamer, Duration::from_millis(500))
        .await
        .expect("offboard");
    let x0 = v.state().pos_ned_m.expect("position");
    let fwd = VelocitySetpoint {
        frame: SetpointFrame::LocalNed,
        vel_m_s: [1.0, 0.0, 0.0],
        yaw_rate_rad_s: 0.0,
    };
    let t = Instant::now();
    while t.elapsed() < Duration::from_secs(2) {
        streamer.set(fwd);
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    // The reported velocity at the end of the command: the autopilot's loop closes on its
    // estimate, so it meets the command on both backends whatever the drift (mavsdk_sequence.py).
    let speed = v.state().vel_ned_m_s.map_or(f32::NAN, |u| u[0].hypot(u[1]));
    assert!(
        (0.5..1.5).contains(&speed),
        "reported {speed:.2} m/s after 2 s at 1 m/s"
    );
    let t = Instant::now();
    while t.elapsed() < Duration::from_secs(2) {
        streamer.set(VelocitySetpoint::HOVER);
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let x1 = v.state().pos_ned_m.expect("position");
    let moved = x1[0] - x0[0];
    // As in mavsdk_sequence.py: PX4 SIH 1.3-1.8 m, the stand-in's drawn velocity error
    // about 1 m either way over these 4 s; the bound catches a command that did nothing, went
    // the wrong way or ran away.
    assert!(
        (0.2..4.5).contains(&moved),
        "2 s at 1 m/s north moved {moved:.2} m"
    );
    // Offboard loss: the stream stops; the autopilot leaves OFFBOARD after COM_OF_LOSS_T.
    streamer.stop();
    let stopped = Instant::now();
    v.wait_for("leave OFFBOARD", Duration::from_secs(4), |s| {
        s.mode.is_some() && s.mode != Some(Px4Mode::Offboard)
    })
    .await
    .expect("failsafe left OFFBOARD");
    let loss_s = stopped.elapsed().as_secs_f32();
    // HEARTBEAT comes at 1 Hz: the mode shows up to a second late.
    assert!(
        (0.9..=3.2).contains(&loss_s),
        "left OFFBOARD {loss_s:.2} s after the stream stopped"
    );
    v.land(Duration::from_secs(25)).await.expect("landed");
    v.wait_for("auto-disarm", Duration::from_secs(8), |s| !s.armed)
        .await
        .expect("auto-disarm after landing");
    format!(
        "takeoff_est_m={up:.3} moved_m={moved:.3} speed_m_s={speed:.3} offboard_loss_s={loss_s:.3}"
    )
}

/// The stand-in on the open floor, its estimate's errors seeded by `SITL_SEED` (default 1):
/// `scripts/px4_conformance.sh --stand-in N` draws N seeds, as it draws N PX4 starts.
async fn start_seeded(instance: u8) -> sitl::runner::SitlHandle {
    let seed = match std::env::var("SITL_SEED") {
        Ok(s) => s.parse().expect("SITL_SEED is a whole number"),
        Err(_) => 1,
    };
    start_sitl_with(
        instance,
        OPEN_FLOOR,
        sitl::sim::SimConfig::px4_sih_estimate(seed),
    )
    .await
}

macro_rules! both_backends {
    ($sitl:ident, $px4:ident, $instance:expr, $px4_instance:expr, $body:expr) => {
        #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
        async fn $sitl() {
            let sitl = start_seeded($instance).await;
            let r = $body($instance).await;
            eprintln!("MEASURE {} {r}", stringify!($sitl));
            let t = sitl.truth();
            assert!(t.crashes.is_empty(), "{:?}", t.crashes);
            sitl.stop().await.expect("stop");
        }

        #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
        async fn $px4() {
            let Some(px4) = Px4::start(stringify!($px4), $px4_instance) else {
                return;
            };
            let r = $body($px4_instance).await;
            eprintln!("MEASURE {} {r}", stringify!($px4));
            drop(px4);
        }
    };
}

// The stand-in's instances: none 10, 30 or 40 from another of this binary's SITLs (11-19 in
// bridge_sitl.rs), since instance i's GCS link sends to 14550 + i, where instance i + 10's
// flight link listens, and 14550 + i and 14540 + i are instances i - 30's and i - 40's SITL
// ports. At 21 and 22, MAVSDK heard instance 11's SITL on 14561 beside its own and took it
// (CI, five tests at a time); at 16 the ground station shared a signing test's instance.
both_backends!(
    gcs_sequence_on_the_stand_in,
    gcs_sequence_on_px4,
    50,
    0,
    gcs_sequence
);
both_backends!(
    mavsdk_sequence_on_the_stand_in,
    mavsdk_sequence_on_px4,
    58,
    2,
    mavsdk_sequence
);
both_backends!(
    bridge_sequence_on_the_stand_in,
    bridge_sequence_on_px4,
    64,
    3,
    bridge_sequence
);
