//! `flight doctor`: what a person checks before the first flight, asked of the machine. The
//! link to the autopilot (heartbeat, the parameters OFFBOARD depends on), every sensor service
//! (rate, freshness, layout, wake-up signals) and the log directory's free space; each finding
//! in plain words.
//!
//! It only reads: it arms nothing, sets no parameter and publishes nothing. It opens the same
//! MAVLink URL as `flight run`, so it runs before the flight process starts, not beside it.

use crate::config::Config;
use crate::gravity::{self, GravityCheck};
use mavlink_bridge::{BridgeConfig, Vehicle};
use perception::samples::{DepthImage, ImuSample, LidarScan, SlamPose};
use perception::time::monotonic_now_ns;
use perception::transport::{
    Freshness, SensorNode, SensorPayload, SensorSubscriber, Stream, WakeListener,
};
use std::fmt::Write;
use std::path::Path;
use std::time::{Duration, Instant};

/// How a finding bears on flying.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Verdict {
    /// As it should be.
    Ok,
    /// Flies, but look at it.
    Warn,
    /// Do not fly until it is fixed.
    Fail,
}

/// One finding.
#[derive(Debug, Clone)]
pub struct Finding {
    /// What was checked (`link`, `imu`, a parameter name, ...).
    pub subject: String,
    /// The verdict.
    pub verdict: Verdict,
    /// What was seen, and what to do about it.
    pub detail: String,
}

/// Every finding of one run.
#[derive(Debug, Clone, Default)]
pub struct Report {
    /// In the order they were made.
    pub findings: Vec<Finding>,
}

impl Report {
    fn add(&mut self, subject: &str, verdict: Verdict, detail: impl Into<String>) {
        self.findings.push(Finding {
            subject: subject.to_string(),
            verdict,
            detail: detail.into(),
        });
    }

    /// The worst verdict (Ok for an empty report).
    pub fn worst(&self) -> Verdict {
        self.findings
            .iter()
            .map(|f| f.verdict)
            .max()
            .unwrap_or(Verdict::Ok)
    }

    /// The report as a person reads it.
    pub fn render(&self) -> String {
        let mut out = String::new();
        for f in &self.findings {
            let tag = match f.verdict {
                Verdict::Ok => "ok  ",
                Verdict::Warn => "WARN",
                Verdict::Fail => "FAIL",
            };
            let _ = writeln!(out, "  {tag}  {:<15} {}", f.subject, f.detail);
        }
        let count = |v| self.findings.iter().filter(|f| f.verdict == v).count();
        let _ = match self.worst() {
            Verdict::Ok => writeln!(out, "ready: nothing wrong found"),
            Verdict::Warn => writeln!(out, "flyable, with {} warning(s)", count(Verdict::Warn)),
            Verdict::Fail => writeln!(
                out,
                "NOT READY: {} problem(s), {} warning(s)",
                count(Verdict::Fail),
                count(Verdict::Warn)
            ),
        };
        out
    }
}

/// What `doctor` needs besides the configuration.
#[derive(Debug, Clone, Copy)]
pub struct DoctorOptions {
    /// How long to wait for the first HEARTBEAT.
    pub heartbeat_timeout: Duration,
    /// How long to watch the sensor streams.
    pub sensor_watch: Duration,
}

impl Default for DoctorOptions {
    fn default() -> Self {
        Self {
            heartbeat_timeout: Duration::from_secs(5),
            sensor_watch: Duration::from_secs(2),
        }
    }
}

/// Runs every check for `config` and returns the findings.
pub async fn run(config: &Config, options: DoctorOptions) -> Report {
    let mut report = Report::default();
    link(config, options, &mut report).await;
    let system_id = config.system_id;
    let watch = options.sensor_watch;
    // The sensor watch polls for seconds: off the async workers.
    match tokio::task::spawn_blocking(move || sensors(system_id, watch)).await {
        Ok(r) => report.findings.extend(r.findings),
        Err(e) => report.add(
            "sensors",
            Verdict::Fail,
            format!("sensor check failed: {e}"),
        ),
    }
    log_dir(&config.log_dir, &mut report);
    report
}

/// A parameter OFFBOARD flight depends on, and how to judge its value.
struct ParamRule {
    name: &'static str,
    /// Fail when the autopilot does not report it (only PX4's core offboard parameters).
    required: bool,
    judge: fn(f64) -> (Verdict, String),
}

fn offboard_loss_timeout(v: f64) -> (Verdict, String) {
    if v > 2.0 {
        (
            Verdict::Warn,
            format!("{v:.1} s: PX4 flies on that long after the last setpoint; 0.5-1 s is usual"),
        )
    } else {
        (
            Verdict::Ok,
            format!("{v:.1} s: PX4 leaves OFFBOARD that long after the last setpoint"),
        )
    }
}

fn offboard_loss_action(v: f64) -> (Verdict, String) {
    // PX4 v1.16 COM_OBL_RC_ACT.
    let action = match v as i64 {
        0 => "Position mode",
        1 => "Altitude mode",
        2 => "Stabilized",
        3 => "Return",
        4 => "Land",
        5 => "Hold",
        6 => "Terminate",
        7 => "Disarm",
        _ => "an unknown action",
    };
    match v as i64 {
        4 | 5 | 0 => (
            Verdict::Ok,
            format!("{action} when the setpoints stop (and no RC)"),
        ),
        3 => (
            Verdict::Warn,
            format!("{action} when the setpoints stop: indoors, Return climbs and flies home through the arena; Land (4) or Hold (5) is safer"),
        ),
        _ => (
            Verdict::Warn,
            format!("{action} ({v}) when the setpoints stop: Land (4) or Hold (5) is what this stack expects"),
        ),
    }
}

fn datalink_loss_action(v: f64) -> (Verdict, String) {
    if v as i64 == 0 {
        (
            Verdict::Ok,
            "no action on ground-station link loss (this process is not a ground station)".into(),
        )
    } else {
        (
            Verdict::Warn,
            format!("action {v} on ground-station link loss: without a ground station connected PX4 will take it mid-mission"),
        )
    }
}

fn ev_control(v: f64) -> (Verdict, String) {
    let bits = v as i64;
    if bits & 1 == 0 {
        (
            Verdict::Fail,
            format!("{bits}: EKF2 ignores the vision position this process sends (set bit 0, horizontal position)"),
        )
    } else {
        (Verdict::Ok, format!("{bits}: EKF2 fuses the vision pose"))
    }
}

const OFFBOARD_PARAMS: [ParamRule; 3] = [
    ParamRule {
        name: "COM_OF_LOSS_T",
        required: true,
        judge: offboard_loss_timeout,
    },
    ParamRule {
        name: "COM_OBL_RC_ACT",
        required: true,
        judge: offboard_loss_action,
    },
    ParamRule {
        name: "NAV_DLL_ACT",
        required: false,
        judge: datalink_loss_action,
    },
];

const VISION_PARAMS: [ParamRule; 1] = [ParamRule {
    name: "EKF2_EV_CTRL",
    // The stand-in does not model EKF2; on PX4 a missing answer is a warning too.
    required: false,
    judge: ev_control,
}];

async fn link(config: &Config, options: DoctorOptions, report: &mut Report) {
    let url = &config.mavlink_url;
    let key = match crate::config::signing_key(config.signing_key_file.as_deref()) {
        Ok(k) => k,
        Err(e) => {
            report.add("link", Verdict::Fail, format!("{e}"));
            return;
        }
    };
    let vehicle = match Vehicle::connect(
        url,
        BridgeConfig {
            system_id: config.system_id,
            signing_key: key,
            ..BridgeConfig::default()
        },
    )
    .await
    {
        Ok(v) => v,
        Err(e) => {
            report.add(
                "link",
                Verdict::Fail,
                format!("cannot open {url}: {e} (another process on the port? the serial device's permissions?)"),
            );
            return;
        }
    };
    let state = match vehicle.wait_connected(options.heartbeat_timeout).await {
        Ok(s) => s,
        Err(_) => {
            report.add(
                "link",
                Verdict::Fail,
                format!(
                    "no HEARTBEAT from system {} on {url} in {:.0} s: is PX4 running, on this port and baud rate, with a MAVLink instance on it (MAV_n_CONFIG)?",
                    config.system_id,
                    options.heartbeat_timeout.as_secs_f64()
                ),
            );
            return;
        }
    };
    let mode = state.mode.map_or("an unknown mode", |m| m.name());
    report.add(
        "link",
        Verdict::Ok,
        format!(
            "HEARTBEAT from system {} on {url}, {mode}, {}",
            config.system_id,
            if state.armed { "ARMED" } else { "disarmed" }
        ),
    );
    if state.armed {
        report.add(
            "armed",
            Verdict::Warn,
            "the vehicle is armed: `flight run` takes over a flying vehicle only by landing it",
        );
    }
    // Pre-arm health comes a few seconds after boot.
    let armable = vehicle.wait_armable(Duration::from_secs(2)).await.is_ok();
    report.add(
        "pre-arm",
        if armable { Verdict::Ok } else { Verdict::Warn },
        if armable {
            "the autopilot's pre-arm checks pass".to_string()
        } else {
            format!(
                "the autopilot's pre-arm checks do not pass yet{}",
                state
                    .last_statustext
                    .as_deref()
                    .map(|t| format!(" (last message: {t})"))
                    .unwrap_or_default()
            )
        },
    );
    let vision: &[ParamRule] = if config.vision.send_odometry {
        &VISION_PARAMS
    } else {
        &[]
    };
    for rule in OFFBOARD_PARAMS.iter().chain(vision) {
        match vehicle.read_param(rule.name).await {
            Ok(Some(v)) => {
                let (verdict, text) = (rule.judge)(v);
                report.add(rule.name, verdict, text);
            }
            Ok(None) => report.add(
                rule.name,
                if rule.required {
                    Verdict::Fail
                } else {
                    Verdict::Warn
                },
                "not reported by the autopilot (not PX4, or another version?)",
            ),
            Err(e) => report.add(rule.name, Verdict::Fail, format!("cannot ask for it: {e}")),
        }
    }
}

/// A stream under watch, whatever its sample type.
trait Watch {
    /// Takes what arrived since the last call.
    fn poll(&mut self, now_ns: u64);
    /// Adds the finding about the stream.
    fn judge(&self, system_id: u8, watched: Duration, report: &mut Report);
}

/// What the doctor checks in a stream's samples themselves, beyond their arrival.
trait Inspect: SensorPayload {
    /// What it gathers over the watch.
    type Seen: Default;
    /// Takes one sample in.
    fn inspect(_seen: &mut Self::Seen, _sample: &Self) {}
    /// Adds its findings, if any.
    fn judge_content(_seen: &Self::Seen, _report: &mut Report) {}
}

impl Inspect for LidarScan {
    type Seen = ();
}
impl Inspect for DepthImage {
    type Seen = ();
}
impl Inspect for SlamPose {
    type Seen = ();
}

impl Inspect for ImuSample {
    type Seen = GravityCheck;

    fn inspect(seen: &mut GravityCheck, s: &ImuSample) {
        seen.take(s);
    }

    // Why: crate::gravity (an IMU in its own mounting frame reads as a vehicle falling at 1 g
    // that never turns).
    fn judge_content(seen: &GravityCheck, report: &mut Report) {
        let (Some(m), Some((off_deg, g))) = (seen.mean_m_s2(), seen.off_deg_and_g()) else {
            return;
        };
        let mean = format!(
            "mean specific force [{:.2}, {:.2}, {:.2}] m/s^2 (FRD)",
            m[0], m[1], m[2]
        );
        let (verdict, detail) = if off_deg > gravity::OFF_FAIL_DEG {
            (
                Verdict::Fail,
                format!(
                    "gravity reads {off_deg:.0} degrees from the body's down, {mean}: the samples are in the IMU's own mounting, not the body's (ros2-bridge: set [imu] rotation_deg; a driver: its frame), or the vehicle is not upright"
                ),
            )
        } else if off_deg > gravity::OFF_WARN_DEG {
            (
                Verdict::Warn,
                format!("gravity reads {off_deg:.0} degrees from the body's down, {mean}: stand the vehicle level, or check the IMU's mounting rotation"),
            )
        } else {
            (
                Verdict::Ok,
                format!("gravity {off_deg:.1} degrees from the body's down, {g:.2} m/s^2"),
            )
        };
        report.add("gravity", verdict, detail);
        if (g - 9.81).abs() > 1.5 {
            report.add(
                "accel scale",
                Verdict::Warn,
                format!("the mean specific force is {g:.2} m/s^2, not about 9.81: the units (g rather than m/s^2?) or a vehicle moving during the watch"),
            );
        }
    }
}

/// One stream under watch.
struct Watched<T: Inspect> {
    stream: Stream,
    sub: SensorSubscriber<T>,
    wake: Option<WakeListener>,
    signals: u64,
    seen: T::Seen,
}

impl<T: Inspect> Watched<T> {
    fn open(node: &SensorNode, stream: Stream, report: &mut Report) -> Option<Box<dyn Watch>> {
        match node.subscriber::<T>(stream) {
            Ok(sub) => Some(Box::new(Self {
                stream,
                sub,
                wake: node.wake_listener(stream).ok(),
                signals: 0,
                seen: T::Seen::default(),
            })),
            Err(e) => {
                report.add(
                    stream.name(),
                    Verdict::Fail,
                    format!(
                        "cannot open {}: {e}. A driver whose sample layout differs (type name, size or alignment, perception/LAYOUT.md) makes this",
                        stream.service_name(node.system_id())
                    ),
                );
                None
            }
        }
    }
}

impl<T: Inspect> Watch for Watched<T> {
    fn poll(&mut self, now_ns: u64) {
        if let Some(s) = self.sub.poll(now_ns) {
            T::inspect(&mut self.seen, &s);
        }
        if let Some(w) = &self.wake {
            self.signals += w.take().unwrap_or(0);
        }
    }

    fn judge(&self, system_id: u8, watched: Duration, report: &mut Report) {
        let stats = self.sub.stats();
        let name = self.stream.name();
        let service = self.stream.service_name(system_id);
        let nominal_hz = 1.0 / self.stream.period().as_secs_f64();
        let rate_hz = stats.received as f64 / watched.as_secs_f64();
        if stats.received == 0 {
            let detail = if stats.rejected > 0 {
                format!(
                    "{} samples on {service}, every one rejected by validation (NaN, out of range, wrong sizes): the driver writes bad data",
                    stats.rejected
                )
            } else {
                format!(
                    "no samples on {service} in {:.1} s: is its driver running, for system id {system_id}?",
                    watched.as_secs_f64()
                )
            };
            // A vehicle without an upward ranger flies; the filter then climbs only into space
            // the forward camera saw (docs/safety.md).
            if self.stream == Stream::DepthUp && stats.rejected == 0 {
                report.add(
                    name,
                    Verdict::Warn,
                    format!("{detail} (optional: without an upward ranger a climb goes only into space the forward camera saw)"),
                );
            } else {
                report.add(name, Verdict::Fail, detail);
            }
            return;
        }
        let fresh = self.sub.freshness(monotonic_now_ns());
        let mut problems = Vec::new();
        if rate_hz < 0.5 * nominal_hz {
            problems.push(format!("slow (nominal {nominal_hz:.0} Hz)"));
        }
        if fresh != Freshness::Fresh {
            problems.push(format!("{fresh:?} at the end of the watch"));
        }
        if stats.rejected > 0 {
            problems.push(format!("{} samples rejected by validation", stats.rejected));
        }
        if self.wake.is_none() {
            problems.push("its wake-up event could not be opened".into());
        } else if self.signals == 0 {
            problems.push(
                "publishes without signalling its event: the loop falls back to polling (perception/LAYOUT.md)".into(),
            );
        }
        let verdict = if problems.is_empty() {
            Verdict::Ok
        } else {
            Verdict::Warn
        };
        let mut detail = format!(
            "{rate_hz:.0} Hz (nominal {nominal_hz:.0}), {} gap(s)",
            stats.gaps
        );
        if problems.is_empty() {
            detail.push_str(", fresh, signals its event");
        } else {
            detail.push_str(": ");
            detail.push_str(&problems.join("; "));
        }
        report.add(name, verdict, detail);
        T::judge_content(&self.seen, report);
    }
}

/// Watches the sensor streams of `system_id` for `watch` (the upward ranger's is optional).
pub fn sensors(system_id: u8, watch: Duration) -> Report {
    let mut report = Report::default();
    let node = match SensorNode::new(&format!("flight-doctor-{}", std::process::id()), system_id) {
        Ok(n) => n,
        Err(e) => {
            report.add(
                "sensors",
                Verdict::Fail,
                format!("cannot start iceoryx2: {e} (is /dev/shm writable?)"),
            );
            return report;
        }
    };
    let mut watched: Vec<Box<dyn Watch>> = [
        Watched::<ImuSample>::open(&node, Stream::Imu, &mut report),
        Watched::<LidarScan>::open(&node, Stream::Scan, &mut report),
        Watched::<DepthImage>::open(&node, Stream::DepthForward, &mut report),
        Watched::<DepthImage>::open(&node, Stream::DepthDown, &mut report),
        Watched::<SlamPose>::open(&node, Stream::Pose, &mut report),
        Watched::<DepthImage>::open(&node, Stream::DepthUp, &mut report),
    ]
    .into_iter()
    .flatten()
    .collect();
    let start = Instant::now();
    while start.elapsed() < watch {
        let now = monotonic_now_ns();
        // Queues hold a few samples: 1 ms keeps up with the 200 Hz IMU.
        for w in &mut watched {
            w.poll(now);
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let elapsed = start.elapsed();
    for w in &watched {
        w.judge(system_id, elapsed, &mut report);
    }
    report
}

/// Free space below which logging may stop mid-flight, bytes (a mission writes ~5 MB/min).
const LOG_FREE_FAIL: u64 = 100 << 20;
/// Free space below which a few hours of logs no longer fit, bytes.
const LOG_FREE_WARN: u64 = 1 << 30;

fn log_dir(dir: &Path, report: &mut Report) {
    if let Err(e) = std::fs::create_dir_all(dir) {
        report.add(
            "log dir",
            Verdict::Fail,
            format!("cannot create {}: {e}", dir.display()),
        );
        return;
    }
    let probe = dir.join(format!(".doctor-{}", std::process::id()));
    if let Err(e) = std::fs::write(&probe, b"probe") {
        report.add(
            "log dir",
            Verdict::Fail,
            format!("cannot write in {}: {e}", dir.display()),
        );
        return;
    }
    let _ = std::fs::remove_file(&probe);
    match free_bytes(dir) {
        Some(free) => {
            let mb = free >> 20;
            let (verdict, hint) = if free < LOG_FREE_FAIL {
                (Verdict::Fail, ": logging will stop mid-flight; free space")
            } else if free < LOG_FREE_WARN {
                (
                    Verdict::Warn,
                    ": a few flights' worth (about 5 MB a minute)",
                )
            } else {
                (Verdict::Ok, "")
            };
            report.add(
                "log dir",
                verdict,
                format!("{}: {mb} MB free{hint}", dir.display()),
            );
        }
        None => report.add(
            "log dir",
            Verdict::Warn,
            format!("{}: writable, free space unknown", dir.display()),
        ),
    }
}

fn free_bytes(dir: &Path) -> Option<u64> {
    use std::os::unix::ffi::OsStrExt;
    let path = std::ffi::CString::new(dir.as_os_str().as_bytes()).ok()?;
    let mut st = std::mem::MaybeUninit::<libc::statvfs>::zeroed();
    // SAFETY: `path` is a NUL-terminated string and `st` a buffer of the right type that
    // statvfs fills on success; it is read only then.
    let rc = unsafe { libc::statvfs(path.as_ptr(), st.as_mut_ptr()) };
    if rc != 0 {
        return None;
    }
    // SAFETY: statvfs returned 0, so it initialised `st`.
    let st = unsafe { st.assume_init() };
    // Both are u64 on 64-bit Linux, narrower on some 32-bit targets.
    #[allow(clippy::useless_conversion)]
    Some(u64::from(st.f_bavail).saturating_mul(u64::from(st.f_frsize)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn judged(accel: [f32; 3]) -> Report {
        let mut seen = GravityCheck::default();
        for _ in 0..100 {
            let s = ImuSample {
                accel_body_m_s2: accel,
                ..ImuSample::default()
            };
            ImuSample::inspect(&mut seen, &s);
        }
        let mut r = Report::default();
        ImuSample::judge_content(&seen, &mut r);
        r
    }

    #[test]
    fn the_imu_check_finds_a_mounting_the_samples_were_not_turned_by() {
        // Level: gravity's reaction up, -z in FRD.
        let r = judged([0.0, 0.0, -9.81]);
        assert_eq!(r.worst(), Verdict::Ok, "{}", r.render());
        // The real recording's IMU (docs: "Real sensors (ROS 2)"): its y axis up.
        let r = judged([0.86, -9.62, 0.01]);
        assert_eq!(r.worst(), Verdict::Fail, "{}", r.render());
        assert!(r.render().contains("rotation_deg"), "{}", r.render());
        // Upside down is a mounting too.
        assert_eq!(judged([0.0, 0.0, 9.81]).worst(), Verdict::Fail);
        // 15 degrees of tilt: look at it.
        let t = 15f32.to_radians();
        let r = judged([9.81 * t.sin(), 0.0, -9.81 * t.cos()]);
        assert_eq!(r.worst(), Verdict::Warn, "{}", r.render());
        // In g, not m/s^2.
        let r = judged([0.0, 0.0, -1.0]);
        assert!(
            r.findings
                .iter()
                .any(|f| f.subject == "accel scale" && f.verdict == Verdict::Warn),
            "{}",
            r.render()
        );
        // Too few samples to say: nothing.
        let mut r = Report::default();
        ImuSample::judge_content(&GravityCheck::default(), &mut r);
        assert!(r.findings.is_empty());
    }

    #[test]
    fn judgements_of_the_offboard_parameters() {
        assert_eq!(offboard_loss_timeout(1.0).0, Verdict::Ok);
        assert_eq!(offboard_loss_timeout(5.0).0, Verdict::Warn);
        assert_eq!(offboard_loss_action(4.0).0, Verdict::Ok);
        assert_eq!(offboard_loss_action(3.0).0, Verdict::Warn);
        assert_eq!(datalink_loss_action(0.0).0, Verdict::Ok);
        assert_eq!(datalink_loss_action(2.0).0, Verdict::Warn);
        assert_eq!(ev_control(0.0).0, Verdict::Fail);
        assert_eq!(ev_control(15.0).0, Verdict::Ok);
    }

    #[test]
    fn a_writable_directory_has_free_space_and_a_missing_parent_fails() {
        let mut r = Report::default();
        log_dir(&std::env::temp_dir(), &mut r);
        assert_ne!(r.worst(), Verdict::Fail, "{}", r.render());
        let mut r = Report::default();
        log_dir(Path::new("/proc/no-such-dir/logs"), &mut r);
        assert_eq!(r.worst(), Verdict::Fail, "{}", r.render());
        assert!(r.render().contains("NOT READY"));
    }
}
