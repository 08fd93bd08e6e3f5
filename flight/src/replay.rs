//! `flight replay`: a logged flight run again through the estimator, the observation builder,
//! the guidance and the safety layer (the same [`Decider`] the control loop drives), with no
//! SITL and no MAVLink.
//!
//! The log holds every sample the loop took, at its arrival time, one `/loop/tick` per
//! decision (time, phase, which publishers were connected), the legs a team mission took and,
//! in its `flight_setup` metadata, the settings that shape a decision ([`Setup`]). With those
//! and the logged guidance, every setpoint comes out bit for bit as it was sent. With another
//! policy or configuration, the replay writes a new log with its setpoints on `/setpoint` and
//! the recorded ones on `/setpoint/recorded`, and reports where and how much they differ.

use crate::config::{Config, GuidanceKind};
use crate::decision::{Arrived, Decider, Outputs, Tick};
use crate::log::read::{self, ReadError};
use crate::log::{
    schema, FlightLog, LogError, LogRecord, SampleRecord, SetpointRecord as LoggedSetpoint,
};
use crate::mission::{Mission, Waypoint};
use crate::safety::{Interventions, SafeSetpoint};
use crate::vocab::Setup;
use crate::vocab::{Connected, LoopEvent, Phase, SetpointSource};
use perception::samples::{DepthImage, ImuSample, LidarScan, SampleHeader, SlamPose};
use perception::samples::{DEPTH_MAX_PIXELS, SCAN_MAX_SECTORS};
use policy::obs::MoverNed;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use team_link::mates::MAX_MATES;

/// Why a replay could not run.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ReplayError {
    /// The log could not be read.
    #[error(transparent)]
    Read(#[from] ReadError),
    /// The log has no setup record.
    #[error("{0}: no `flight_setup` metadata; the log was written before replay existed")]
    NoSetup(String),
    /// The guidance could not be loaded.
    #[error("guidance: {0:#}")]
    Guidance(anyhow::Error),
    /// The counterfactual log could not be written.
    #[error("new log: {0}")]
    Log(#[from] LogError),
}

/// What to replay with.
#[derive(Debug, Clone, Default)]
pub struct ReplayOptions {
    /// Guidance instead of the logged one.
    pub guidance: Option<GuidanceKind>,
    /// Configuration instead of the logged settings (its guidance too, unless `guidance`).
    pub config: Option<Config>,
    /// Write the replayed flight as a new log in this directory (always written when the
    /// guidance or configuration differ from the logged ones).
    pub out_dir: Option<PathBuf>,
}

/// One setpoint of the replay beside the one recorded at the same decision.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Difference {
    /// Decision time, ns.
    pub t_ns: u64,
    /// Largest velocity component difference, m/s.
    pub vel_m_s: f32,
    /// Yaw-rate difference, rad/s.
    pub yaw_rate_rad_s: f32,
}

/// The outcome of a replay.
#[derive(Debug, Clone, Default)]
pub struct ReplayReport {
    /// Guidance replayed.
    pub guidance: String,
    /// Decisions (ticks) replayed.
    pub ticks: u64,
    /// Tick numbers missing from the log (records dropped): the replay is not exact then.
    pub missing_ticks: u64,
    /// Setpoints recorded.
    pub recorded: usize,
    /// Setpoints the replay made.
    pub replayed: usize,
    /// Pairs equal bit for bit (time, source, velocity, yaw rate, interventions).
    pub identical: usize,
    /// The first pair that differs.
    pub first_difference: Option<Difference>,
    /// The largest differences, one per second of flight where any differs.
    pub differences: Vec<Difference>,
    /// Largest velocity difference, m/s.
    pub max_vel_diff_m_s: f32,
    /// Decisions where the replay's emergency override fired, and where the recorded did.
    pub emergencies: (usize, usize),
    /// Goals the replay reached.
    pub goals_reached: Vec<String>,
    /// The new log, if one was written.
    pub log_path: Option<PathBuf>,
    /// The log is truncated (the flight process was killed): replayed up to its end.
    pub truncated: bool,
    /// The log holds only some of the samples (`log.inputs = "display"`).
    pub partial_inputs: bool,
}

impl ReplayReport {
    /// True when every recorded setpoint came out again, bit for bit.
    pub fn exact(&self) -> bool {
        self.recorded == self.replayed && self.identical == self.recorded
    }

    /// Human-readable form.
    pub fn render(&self) -> String {
        let mut out = format!(
            "guidance:    {}\ndecisions:   {} ({} missing from the log)\nsetpoints:   {} recorded, {} replayed, {} identical bit for bit\n",
            self.guidance, self.ticks, self.missing_ticks, self.recorded, self.replayed, self.identical
        );
        out += &format!(
            "emergency overrides: {} replayed, {} recorded\ngoals reached: {}\n",
            self.emergencies.0,
            self.emergencies.1,
            if self.goals_reached.is_empty() {
                "none".to_string()
            } else {
                self.goals_reached.join(", ")
            }
        );
        if self.exact() {
            out += "result:      every setpoint equals the recorded one\n";
        } else {
            out += &format!(
                "result:      differs; largest velocity difference {:.3} m/s\n",
                self.max_vel_diff_m_s
            );
            if let Some(d) = self.first_difference {
                out += &format!(
                    "first difference at t = {:.3} s: velocity {:.3} m/s, yaw rate {:.3} rad/s\n",
                    d.t_ns as f64 * 1e-9,
                    d.vel_m_s,
                    d.yaw_rate_rad_s
                );
            }
            if !self.differences.is_empty() {
                out += "largest difference per second (t s: velocity m/s, yaw rate rad/s):\n";
                for d in self.differences.iter().take(40) {
                    out += &format!(
                        "  {:8.2}: {:.3}, {:.3}\n",
                        d.t_ns as f64 * 1e-9,
                        d.vel_m_s,
                        d.yaw_rate_rad_s
                    );
                }
            }
        }
        if self.partial_inputs {
            out += "note:        the flight logged only some samples (log.inputs = \"display\"): no exact replay\n";
        }
        if self.truncated {
            out += "note:        the log ends early (writer killed); replayed to its end\n";
        }
        if let Some(p) = &self.log_path {
            out += &format!("new log:     {}\n", p.display());
        }
        out
    }
}

/// The replay's outputs: what the decider made, and optionally a new log.
struct Collect<'a> {
    setpoints: Vec<LoggedSetpoint>,
    goals: Vec<String>,
    legs: &'a BTreeMap<u64, (u32, Vec<Waypoint>)>,
    /// The team-mates each decision knew, by decision.
    mates: &'a BTreeMap<u64, Vec<MoverNed>>,
    log: Option<&'a FlightLog>,
}

impl Collect<'_> {
    /// Logs a large sample in the new log, if there is one.
    fn sample(&self, rec: SampleRecord) {
        if let Some(log) = self.log {
            log.log_sample(rec);
        }
    }
}

impl Outputs for Collect<'_> {
    fn setpoint(
        &mut self,
        now_ns: u64,
        sp: SafeSetpoint,
        source: SetpointSource,
        iv: Interventions,
    ) -> u64 {
        let s = LoggedSetpoint::new(now_ns, &sp, source, iv);
        self.log(LogRecord::Setpoint(s));
        self.setpoints.push(s);
        now_ns
    }

    fn event(&mut self, e: LoopEvent) {
        if let LoopEvent::GoalReached(g) = e {
            self.goals.push(g);
        }
    }

    fn log(&mut self, rec: LogRecord) {
        if let Some(log) = self.log {
            log.log_blocking(rec);
        }
    }

    fn pose_estimate(&mut self, _: &SlamPose, _: &policy::obs::EstState) {}

    fn team_mates(
        &mut self,
        tick: u64,
        now_ns: u64,
        out: &mut [MoverNed; MAX_MATES],
    ) -> Option<usize> {
        let logged = self.mates.get(&tick)?;
        let n = logged.len().min(MAX_MATES);
        out[..n].copy_from_slice(&logged[..n]);
        self.sample(SampleRecord::TeamMates {
            tick,
            t_ns: now_ns,
            count: n as u8,
            mates: *out,
        });
        Some(n)
    }

    fn take_leg(&mut self, tick: u64, now_ns: u64) -> Option<(u32, Vec<Waypoint>)> {
        let leg = self.legs.get(&tick).cloned()?;
        self.log(LogRecord::Leg {
            tick,
            t_ns: now_ns,
            id: leg.0,
            waypoints: leg.1.clone(),
        });
        Some(leg)
    }
}

fn depth_from(img: &foxglove::schemas::RawImage) -> Option<DepthImage> {
    let n = (img.width as usize).checked_mul(img.height as usize)?;
    if img.encoding != "16UC1" || n == 0 || n > DEPTH_MAX_PIXELS || img.data.len() < n * 2 {
        return None;
    }
    let mut d = DepthImage {
        header: SampleHeader {
            stamp_ns: img.timestamp.map_or(0, |t| t.total_nanos()),
            seq: 0,
        },
        width: img.width,
        height: img.height,
        ..DepthImage::default()
    };
    for (px, b) in d.depth_mm.iter_mut().zip(img.data.chunks_exact(2)).take(n) {
        *px = u16::from_le_bytes([b[0], b[1]]);
    }
    Some(d)
}

/// The image with the intrinsics of its calibration; None when the calibration has no K.
fn calibrate(mut d: DepthImage, cal: &foxglove::schemas::CameraCalibration) -> Option<DepthImage> {
    let k = cal.k.get(..6)?;
    d.fx = k[0] as f32;
    d.cx = k[2] as f32;
    d.fy = k[4] as f32;
    d.cy = k[5] as f32;
    Some(d)
}

fn f32x<const N: usize>(v: &[f32]) -> Option<[f32; N]> {
    v.try_into().ok()
}

fn imu_from(m: &schema::Imu) -> Option<ImuSample> {
    Some(ImuSample {
        header: SampleHeader {
            stamp_ns: m.stamp_ns,
            seq: m.seq,
        },
        accel_body_m_s2: f32x(&m.accel_body_m_s2)?,
        gyro_body_rad_s: f32x(&m.gyro_body_rad_s)?,
    })
}

fn scan_from(m: &schema::ScanSample) -> Option<LidarScan> {
    if m.ranges_m.is_empty() || m.ranges_m.len() > SCAN_MAX_SECTORS {
        return None;
    }
    let mut s = LidarScan {
        header: SampleHeader {
            stamp_ns: m.stamp_ns,
            seq: m.seq,
        },
        angle_min_rad: m.angle_min_rad,
        angle_increment_rad: m.angle_increment_rad,
        range_min_m: m.range_min_m,
        range_max_m: m.range_max_m,
        count: m.ranges_m.len() as u32,
        ..LidarScan::default()
    };
    s.ranges_m[..m.ranges_m.len()].copy_from_slice(&m.ranges_m);
    Some(s)
}

fn pose_from(m: &schema::PoseSample) -> Option<SlamPose> {
    Some(SlamPose {
        header: SampleHeader {
            stamp_ns: m.stamp_ns,
            seq: m.seq,
        },
        pos_ned_m: f32x(&m.pos_ned_m)?,
        q_ned_from_body: f32x(&m.q_ned_from_body)?,
        quality: m.quality,
    })
}

fn leg_from(m: &schema::Leg) -> Option<(u32, Vec<Waypoint>)> {
    let n = m.names.len();
    if m.pos_ned_m.len() != 3 * n || m.is_goal.len() != n {
        return None;
    }
    let w = (0..n)
        .map(|i| Waypoint {
            name: m.names[i].clone(),
            pos_ned_m: [
                m.pos_ned_m[3 * i],
                m.pos_ned_m[3 * i + 1],
                m.pos_ned_m[3 * i + 2],
            ],
            is_goal: m.is_goal[i],
            // Logs from before pass-through corners have none.
            via: m.via.get(i).copied().unwrap_or(false),
        })
        .collect();
    Some((m.id, w))
}

/// One input of the decider, as logged.
enum Input {
    Imu(ImuSample),
    Pose(SlamPose),
    // Boxed: scans are 1.5 KiB and depth images 14 KiB, the other inputs a few dozen bytes.
    Scan(Box<LidarScan>),
    Fwd(Box<DepthImage>),
    Down(Box<DepthImage>),
    Up(Box<DepthImage>),
    Tick(schema::Tick),
}

impl Input {
    /// Order among inputs that arrived at the same time: the IMU sample that starts a
    /// decision, then the samples it takes, then the decision.
    fn rank(&self) -> u8 {
        match self {
            Self::Imu(_) => 0,
            Self::Tick(_) => 2,
            _ => 1,
        }
    }
}

/// The samples that arrived for the next decision.
#[derive(Default)]
struct Pending {
    pose: Option<SlamPose>,
    scan: Option<LidarScan>,
    fwd: Option<Box<DepthImage>>,
    down: Option<Box<DepthImage>>,
    up: Option<Box<DepthImage>>,
}

/// What a replay reads from a log, in one pass.
struct Logged {
    /// The decider's inputs in the order the loop took them: by arrival time (the messages'
    /// log time), then [`Input::rank`]. The logger writes from two queues, so file order is
    /// not it.
    inputs: Vec<(u64, Input)>,
    /// The legs a team mission took, by the decision that took them.
    legs: BTreeMap<u64, (u32, Vec<Waypoint>)>,
    /// The team-mates' states each decision of a team mission took.
    mates: BTreeMap<u64, Vec<MoverNed>>,
    /// The setpoints sent, in order.
    recorded: Vec<LoggedSetpoint>,
    /// The file ends early (the writer was killed).
    truncated: bool,
}

fn read_logged(buf: &[u8]) -> Result<Logged, ReadError> {
    let mut inputs: Vec<(u64, Input)> = Vec::new();
    let mut legs = BTreeMap::new();
    let mut mates = BTreeMap::new();
    let mut recorded = Vec::new();
    // The newest calibration of each camera: it holds for every image after it.
    let mut fwd_cal: Option<foxglove::schemas::CameraCalibration> = None;
    let mut down_cal: Option<foxglove::schemas::CameraCalibration> = None;
    let mut up_cal: Option<foxglove::schemas::CameraCalibration> = None;
    let truncated = read::for_each_message(buf, |m| {
        let t = m.log_time;
        let image = |cal: &Option<foxglove::schemas::CameraCalibration>| {
            let d = read::decode::<foxglove::schemas::RawImage>(m)
                .as_ref()
                .and_then(depth_from)?;
            calibrate(d, cal.as_ref()?).map(Box::new)
        };
        let input = match m.channel.topic.as_str() {
            "/imu" => read::decode::<schema::Imu>(m)
                .as_ref()
                .and_then(imu_from)
                .map(Input::Imu),
            "/sensors/pose" => read::decode::<schema::PoseSample>(m)
                .as_ref()
                .and_then(pose_from)
                .map(Input::Pose),
            "/sensors/scan" => read::decode::<schema::ScanSample>(m)
                .as_ref()
                .and_then(scan_from)
                .map(|s| Input::Scan(Box::new(s))),
            "/loop/tick" => read::decode::<schema::Tick>(m).map(Input::Tick),
            "/depth/forward" => image(&fwd_cal).map(Input::Fwd),
            "/depth/down" => image(&down_cal).map(Input::Down),
            "/depth/up" => image(&up_cal).map(Input::Up),
            "/depth/forward/calibration" => {
                fwd_cal = read::decode(m);
                None
            }
            "/depth/down/calibration" => {
                down_cal = read::decode(m);
                None
            }
            "/depth/up/calibration" => {
                up_cal = read::decode(m);
                None
            }
            "/mission/leg" => {
                if let Some((tick, leg)) = read::decode::<schema::Leg>(m)
                    .and_then(|l| leg_from(&l).map(|leg| (l.tick, leg)))
                {
                    legs.insert(tick, leg);
                }
                None
            }
            "/team/mates" => {
                if let Some(t) = read::decode::<schema::TeamMates>(m) {
                    let v: Vec<MoverNed> = t
                        .pos_ned_m
                        .chunks_exact(3)
                        .zip(t.vel_ned_m_s.chunks_exact(3))
                        .map(|(p, v)| MoverNed {
                            pos_ned_m: [p[0], p[1], p[2]],
                            vel_ned_m_s: [v[0], v[1], v[2]],
                        })
                        .collect();
                    mates.insert(t.tick, v);
                }
                None
            }
            "/setpoint" => {
                if let Some(s) = read::decode::<schema::Setpoint>(m)
                    .and_then(|s| LoggedSetpoint::from_message(&s))
                {
                    recorded.push(s);
                }
                None
            }
            _ => None,
        };
        if let Some(i) = input {
            inputs.push((t, i));
        }
    })?;
    // Stable: samples of one kind keep their file order.
    inputs.sort_by_key(|(t, i)| (*t, i.rank()));
    Ok(Logged {
        inputs,
        legs,
        mates,
        recorded,
        truncated,
    })
}

fn same(a: &LoggedSetpoint, b: &LoggedSetpoint) -> bool {
    a.t_ns == b.t_ns
        && a.source == b.source
        && a.interventions == b.interventions
        && a.yaw_rate_rad_s.to_bits() == b.yaw_rate_rad_s.to_bits()
        && a.vel_body_frd_m_s
            .iter()
            .zip(&b.vel_body_frd_m_s)
            .all(|(x, y)| x.to_bits() == y.to_bits())
}

/// Replays the log at `path`.
///
/// # Errors
/// [`ReplayError`]: the log cannot be read or has no setup, the guidance does not load, or
/// the new log cannot be written.
pub fn replay(path: &Path, options: &ReplayOptions) -> Result<ReplayReport, ReplayError> {
    let buf = read::load(path)?;
    let setup =
        read::setup(&buf)?.ok_or_else(|| ReplayError::NoSetup(path.display().to_string()))?;
    let (config, logged_config, guidance) = config_for(&setup, options)?;
    let counterfactual = config != logged_config;
    let mut mission = Mission::empty(
        config.mission.goal_tolerance_m,
        config.mission.goal_height_tolerance_m,
    );
    if !setup.team {
        mission.set_leg(setup.waypoints());
    }
    let guidance_name = guidance.name().to_string();
    // The new log holds every input this one had.
    let new_setup = Setup {
        all_inputs: setup.all_inputs,
        ..Setup::of(&config, &mission, setup.team, &guidance_name)
    };
    let mut decider = Decider::new(&config, mission, guidance, setup.team);
    let Logged {
        inputs,
        legs,
        mates,
        recorded,
        truncated,
    } = read_logged(&buf)?;
    let out_dir = options
        .out_dir
        .clone()
        .or_else(|| counterfactual.then(|| path.parent().unwrap_or(Path::new(".")).join("replay")));
    let log = match &out_dir {
        Some(dir) => Some(FlightLog::create_batch(dir, None, 0, &new_setup)?),
        None => None,
    };
    let mut out = Collect {
        setpoints: Vec::with_capacity(recorded.len()),
        goals: Vec::new(),
        legs: &legs,
        mates: &mates,
        log: log.as_ref(),
    };
    let mut report = ReplayReport {
        guidance: guidance_name,
        truncated,
        partial_inputs: !setup.all_inputs,
        ..ReplayReport::default()
    };
    feed(&inputs, &mut decider, &mut out, &mut report);
    // The recorded setpoints beside the replayed ones, in the new log.
    for s in &recorded {
        out.log(LogRecord::RecordedSetpoint(*s));
    }
    let replayed = std::mem::take(&mut out.setpoints);
    report.goals_reached = std::mem::take(&mut out.goals);
    drop(out);
    report.recorded = recorded.len();
    report.replayed = replayed.len();
    report.emergencies = (
        replayed.iter().filter(|s| s.interventions[0]).count(),
        recorded.iter().filter(|s| s.interventions[0]).count(),
    );
    compare(&replayed, &recorded, &mut report);
    if let Some(log) = log {
        report.log_path = Some(log.path().to_path_buf());
        log.finish()?;
    }
    Ok(report)
}

/// The settings to replay with (the logged ones, or the options' counterfactual), the logged
/// ones, and the guidance they fly.
fn config_for(
    setup: &Setup,
    options: &ReplayOptions,
) -> Result<(Config, Config, Box<dyn policy::Guidance + Send>), ReplayError> {
    let bundled = Config::bundled().map_err(|e| ReplayError::Guidance(e.into()))?;
    let logged_config = setup.apply_to(bundled);
    let mut config = options
        .config
        .clone()
        .unwrap_or_else(|| logged_config.clone());
    if let Some(g) = &options.guidance {
        config.guidance = g.clone();
    }
    let (guidance, limits) = crate::onboard::guidance_of(&config).map_err(ReplayError::Guidance)?;
    config.limits = limits;
    Ok((config, logged_config, guidance))
}

/// Feeds the logged inputs to the decider in their order, each tick a decision, logging them
/// as the loop logs them.
fn feed(
    inputs: &[(u64, Input)],
    decider: &mut Decider,
    out: &mut Collect<'_>,
    report: &mut ReplayReport,
) {
    let mut last_imu: Option<ImuSample> = None;
    let mut arrived = Pending::default();
    let mut last_tick = 0u64;
    for (t, input) in inputs {
        let t = *t;
        match input {
            Input::Imu(imu) => {
                out.log(LogRecord::Imu(t, *imu));
                decider.on_imu(imu, t);
                last_imu = Some(*imu);
            }
            Input::Pose(p) => arrived.pose = Some(*p),
            Input::Scan(s) => arrived.scan = Some(**s),
            Input::Fwd(d) => arrived.fwd = Some(d.clone()),
            Input::Down(d) => arrived.down = Some(d.clone()),
            Input::Up(d) => arrived.up = Some(d.clone()),
            Input::Tick(k) => {
                report.missing_ticks += k.n.saturating_sub(last_tick + 1);
                last_tick = k.n;
                report.ticks += 1;
                let tick = Tick {
                    n: k.n,
                    now_ns: k.t_ns,
                    phase: Phase::from_u8(k.phase as u8),
                    imu: if k.imu { last_imu } else { None },
                    connected: Connected::from_bits(k.connected as u8),
                };
                let a = std::mem::take(&mut arrived);
                // Logged as the loop logs them, so the new log replays too.
                if let Some(p) = a.pose {
                    out.log(LogRecord::Pose(t, p));
                }
                if let Some(s) = a.scan {
                    out.sample(SampleRecord::Scan(t, s));
                }
                if let Some(d) = &a.fwd {
                    out.sample(SampleRecord::DepthForward(t, **d));
                }
                if let Some(d) = &a.down {
                    out.sample(SampleRecord::DepthDown(t, **d));
                }
                if let Some(d) = &a.up {
                    out.sample(SampleRecord::DepthUp(t, **d));
                }
                out.log(LogRecord::Tick {
                    n: tick.n,
                    t_ns: tick.now_ns,
                    phase: tick.phase,
                    imu: tick.imu.is_some(),
                    connected: tick.connected,
                });
                let view = Arrived {
                    pose: a.pose.as_ref(),
                    scan: a.scan.as_ref(),
                    fwd: a.fwd.as_deref(),
                    down: a.down.as_deref(),
                    up: a.up.as_deref(),
                };
                decider.decide(&tick, view, out);
            }
        }
    }
}

/// The replayed setpoints against the recorded ones: how many are identical, and the largest
/// difference per second.
fn compare(replayed: &[LoggedSetpoint], recorded: &[LoggedSetpoint], report: &mut ReplayReport) {
    let mut per_second: BTreeMap<u64, Difference> = BTreeMap::new();
    for (a, b) in replayed.iter().zip(recorded) {
        if same(a, b) {
            report.identical += 1;
            continue;
        }
        let dv = a
            .vel_body_frd_m_s
            .iter()
            .zip(&b.vel_body_frd_m_s)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        let d = Difference {
            t_ns: b.t_ns,
            vel_m_s: dv,
            yaw_rate_rad_s: (a.yaw_rate_rad_s - b.yaw_rate_rad_s).abs(),
        };
        report.first_difference.get_or_insert(d);
        report.max_vel_diff_m_s = report.max_vel_diff_m_s.max(dv);
        let e = per_second.entry(b.t_ns / 1_000_000_000).or_insert(d);
        if dv > e.vel_m_s {
            *e = d;
        }
    }
    report.differences = per_second.into_values().collect();
}
