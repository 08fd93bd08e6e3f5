//! Configuration: TOML parsed into a raw struct, then checked into typed values.

pub use crate::altitude::AltitudeConfig;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The configuration bundled with the binary (`flight/config/default.toml`).
pub const DEFAULT_CONFIG_TOML: &str = include_str!("../config/default.toml");

/// Why a configuration was refused.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config {path}: {source}")]
    Io {
        /// Path of the file.
        path: String,
        /// Underlying error.
        source: std::io::Error,
    },
    /// TOML syntax or types; the message names the field.
    #[error("config is not valid: {0}")]
    Syntax(String),
    /// A value out of range.
    #[error("config field `{field}`: {reason}")]
    Invalid {
        /// Dotted field name.
        field: &'static str,
        /// What is wrong.
        reason: String,
    },
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct Raw {
    vehicle: RawVehicle,
    limits: Limits,
    guidance: RawGuidance,
    safety: SafetyConfig,
    mission: RawMission,
    degraded: Degraded,
    altitude: AltitudeConfig,
    vision: RawVision,
    log: RawLog,
    #[serde(default)]
    team: RawTeam,
}

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawTeam {
    key_file: Option<String>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawVision {
    send_odometry: bool,
    frame: String,
    pos_sigma_m: f32,
    vel_sigma_m_s: f32,
    yaw_sigma_rad: f32,
    global_origin: Vec<f64>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawVehicle {
    system_id: u8,
    mavlink_url: String,
    #[serde(default)]
    realtime_priority: u8,
    #[serde(default)]
    signing_key_file: Option<String>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawGuidance {
    kind: String,
    repulse_within_m: f32,
    #[serde(default)]
    manifest: String,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawMission {
    map: String,
    takeoff_height_m: f32,
    takeoff: String,
    goal_tolerance_m: f32,
    goal_height_tolerance_m: f32,
    timeout_s: f32,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawLog {
    dir: String,
    #[serde(default)]
    keep: u32,
    #[serde(default)]
    inputs: Option<String>,
}

/// Which of the samples the loop takes go into the log.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LogInputs {
    /// Every one, so `flight replay` can make the same decisions (the default).
    #[default]
    All,
    /// What a person looks at: the IMU at the 50 Hz decision rate and the depth images at
    /// 10 Hz; about a third of the size, and not replayable bit for bit.
    Display,
}

/// Speed limits the normalised action is scaled to.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Limits {
    /// Forward speed at action 1, m/s.
    pub max_forward_m_s: f32,
    /// Yaw rate at action 1, rad/s.
    pub max_yaw_rate_rad_s: f32,
    /// Vertical speed at action 1, m/s (also the hard limit).
    pub max_vertical_m_s: f32,
}

/// Safety-layer settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SafetyConfig {
    /// Emergency override range, metres.
    pub emergency_within_m: f32,
    /// Escape speed, m/s.
    pub emergency_speed_m_s: f32,
    /// Slow-down range near the goal, metres.
    pub goal_slowdown_within_m: f32,
    /// Floor-depth spread that means a ledge under the vehicle, metres.
    pub ledge_depth_spread_m: f32,
    /// Ranges are shortened by the speed towards them times this, seconds, before the
    /// emergency check: the autopilot's velocity lag.
    pub braking_time_s: f32,
    /// How long the autopilot may fly the last setpoint after the link drops, seconds: its
    /// offboard-loss timeout, the time its failsafe takes to act, and its velocity lag. The
    /// flight process raises it at connect when the autopilot's COM_OF_LOSS_T says more.
    #[serde(default = "default_link_loss_coast_s")]
    pub link_loss_coast_s: f32,
    /// The coasting vehicle's centre must stay this far from every scan return, metres.
    #[serde(default = "default_link_loss_clearance_m")]
    pub link_loss_clearance_m: f32,
    /// Deceleration of the autopilot's failsafe stop, m/s^2.
    #[serde(default = "default_failsafe_decel_m_s2")]
    pub failsafe_decel_m_s2: f32,
    /// The 3D safety filter over every range sensor (`[safety.filter]`; defaults when absent).
    #[serde(default)]
    pub filter: FilterSettings,
}

/// Settings of the 3D safety filter and its local obstacle map (`flight::safety::filter`).
/// The reaction time is the layer's `braking_time_s`, the deceleration its
/// `failsafe_decel_m_s2`, the escape speed its `emergency_speed_m_s`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FilterSettings {
    /// Off: the layer's planar rules only (a baseline, never for flight).
    pub enabled: bool,
    /// Radius of the collision sphere, metres.
    pub radius_m: f32,
    /// Height of its centre above the body origin (the feet), metres.
    pub centre_up_m: f32,
    /// Clearance kept between the sphere and anything a sensor saw, metres.
    pub margin_m: f32,
    /// From a command to the vehicle braking on it, seconds: the filter takes the larger of
    /// this and the layer's `braking_time_s` (PX4 SIH's measured 0.8 s, less than the
    /// slowest autopilots the falsifier draws).
    pub reaction_s: f32,
    /// Points not seen again for this long are forgotten, seconds.
    pub hold_s: f32,
    /// Edge of a voxel of the local map, metres.
    pub voxel_m: f32,
    /// Height of the scan plane above the body origin, metres.
    pub lidar_up_m: f32,
    /// Height of the depth cameras above the body origin, metres.
    pub camera_up_m: f32,
    /// Height of the upward ranger above the body origin, metres (on a real frame it sits
    /// on top, higher than the cameras; the SITL mounts it with them).
    pub ranger_up_m: f32,
    /// Climb only into space a sensor has seen free (the forward camera, the upward ranger)
    /// or the vehicle has flown; off, a ceiling no sensor saw is not known.
    pub seen_headroom: bool,
}

impl Default for FilterSettings {
    fn default() -> Self {
        Self {
            enabled: true,
            radius_m: 0.4,
            centre_up_m: 0.4,
            margin_m: 0.15,
            reaction_s: 1.0,
            hold_s: 2.0,
            voxel_m: 0.15,
            lidar_up_m: 0.3,
            camera_up_m: 0.2,
            ranger_up_m: 0.2,
            seen_headroom: true,
        }
    }
}

fn default_link_loss_coast_s() -> f32 {
    1.5
}

fn default_link_loss_clearance_m() -> f32 {
    0.5
}

fn default_failsafe_decel_m_s2() -> f32 {
    2.0
}

/// Degraded-operation settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Degraded {
    /// Stale for this long means land, seconds.
    pub land_after_stale_s: f32,
}

/// The pose estimate sent to PX4 as ODOMETRY (external vision for EKF2).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VisionConfig {
    /// Send ODOMETRY at the SLAM rate.
    pub send_odometry: bool,
    /// The frame the pose is declared in.
    pub frame: mavlink_bridge::VisionFrame,
    /// Estimator origin to set at connect (latitude, longitude degrees; altitude metres).
    pub global_origin: Option<[f64; 3]>,
    /// Position standard deviation reported, metres.
    pub pos_sigma_m: f32,
    /// Velocity standard deviation reported, m/s.
    pub vel_sigma_m_s: f32,
    /// Heading standard deviation reported, radians.
    pub yaw_sigma_rad: f32,
}

/// Who flies the take-off.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TakeoffKind {
    /// The autopilot's own (MAV_CMD_NAV_TAKEOFF, AUTO.TAKEOFF), then OFFBOARD in the air.
    Autopilot,
    /// OFFBOARD on the ground, and the loop climbs holding the start point by its own
    /// estimate: for tight spaces, where PX4 SIH's AUTO.TAKEOFF drift (0.4-0.6 m) touches walls.
    Offboard,
}

/// Which guidance flies.
#[derive(Debug, Clone, PartialEq)]
pub enum GuidanceKind {
    /// The APF controller.
    Apf {
        /// Repulsive-mode range, metres.
        repulse_within_m: f32,
    },
    /// A learned actor loaded from a manifest (and the safetensors file it names).
    Policy {
        /// Manifest path.
        manifest: PathBuf,
    },
    /// The actor this project trained (`sar train`), compiled into the binary
    /// (`policy/weights/td3_apf`).
    Trained,
}

/// Mission settings.
#[derive(Debug, Clone, PartialEq)]
pub struct MissionConfig {
    /// Map file (None: bundled arena).
    pub map: Option<PathBuf>,
    /// Take-off height above home, metres.
    pub takeoff_height_m: f32,
    /// Who flies the take-off.
    pub takeoff: TakeoffKind,
    /// Horizontal goal tolerance, metres.
    pub goal_tolerance_m: f32,
    /// Vertical goal tolerance, metres.
    pub goal_height_tolerance_m: f32,
    /// Mission time limit, seconds.
    pub timeout_s: f32,
}

/// The checked configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    /// MAVLink system id of the vehicle.
    pub system_id: u8,
    /// Link URL to PX4.
    pub mavlink_url: String,
    /// SCHED_FIFO priority of the control thread (1-99); 0 keeps normal scheduling.
    pub realtime_priority: u8,
    /// MAVLink 2 signing key file for the link to the autopilot (`vehicle.signing_key_file`):
    /// sign what is sent, refuse what is not signed with it.
    pub signing_key_file: Option<PathBuf>,
    /// Speed limits.
    pub limits: Limits,
    /// Guidance selection.
    pub guidance: GuidanceKind,
    /// The APF controller's repulsive range, metres (APF guidance, and the reference of the
    /// training reward whatever flies).
    pub apf_repulse_within_m: f32,
    /// Safety layer.
    pub safety: SafetyConfig,
    /// Mission.
    pub mission: MissionConfig,
    /// Degraded operation.
    pub degraded: Degraded,
    /// Altitude filter (downward depth + IMU).
    pub altitude: AltitudeConfig,
    /// Vision pose to PX4.
    pub vision: VisionConfig,
    /// Log directory.
    pub log_dir: PathBuf,
    /// Flights whose logs are kept in `log_dir` (the oldest go first); 0 keeps all.
    pub log_keep: u32,
    /// Which samples are logged (`log.inputs`: `all` or `display`).
    pub log_inputs: LogInputs,
    /// MAVLink 2 signing key file for the team link (`[team] key_file`, or `--team-key`):
    /// the client signs what it sends and refuses unsigned, wrongly signed and replayed frames.
    pub team_key_file: Option<PathBuf>,
    /// Serve the flight's log channels live over the Foxglove WebSocket protocol on this
    /// address (`--live`); not a config file setting.
    pub live: Option<std::net::SocketAddr>,
}

/// A signing key from a configured key file (`vehicle.signing_key_file`, `team.key_file`);
/// none configured: the link is unsigned.
///
/// # Errors
/// The key file cannot be read, is not private, or is not a key.
pub fn signing_key(
    file: Option<&Path>,
) -> Result<Option<mavlink_bridge::signing::SigningKey>, mavlink_bridge::signing::KeyError> {
    file.map(mavlink_bridge::signing::SigningKey::from_file)
        .transpose()
}

fn positive(field: &'static str, v: f32, max: f32) -> Result<(), ConfigError> {
    if v.is_finite() && v > 0.0 && v <= max {
        Ok(())
    } else {
        Err(ConfigError::Invalid {
            field,
            reason: format!("{v} must be in (0, {max}]"),
        })
    }
}

/// The `[vehicle]` fields that are not plain ranges.
fn check_vehicle(v: &RawVehicle) -> Result<(), ConfigError> {
    if v.system_id == 0 {
        return Err(ConfigError::Invalid {
            field: "vehicle.system_id",
            reason: "0 is the broadcast id".into(),
        });
    }
    if v.realtime_priority > 99 {
        return Err(ConfigError::Invalid {
            field: "vehicle.realtime_priority",
            reason: "SCHED_FIFO priorities are 1-99 (0: normal scheduling)".into(),
        });
    }
    mavlink_bridge::LinkUrl::parse(&v.mavlink_url).map_err(|e| ConfigError::Invalid {
        field: "vehicle.mavlink_url",
        reason: e.to_string(),
    })?;
    Ok(())
}

/// Every field that must lie in (0, max]: its name, value and max, in file order.
fn ranges(raw: &Raw) -> Vec<(&'static str, f32, f32)> {
    let (l, s, fs, m) = (&raw.limits, &raw.safety, &raw.safety.filter, &raw.mission);
    let (a, v) = (&raw.altitude, &raw.vision);
    vec![
        ("limits.max_forward_m_s", l.max_forward_m_s, 5.0),
        ("limits.max_yaw_rate_rad_s", l.max_yaw_rate_rad_s, 3.0),
        ("limits.max_vertical_m_s", l.max_vertical_m_s, 0.3),
        (
            "guidance.repulse_within_m",
            raw.guidance.repulse_within_m,
            5.0,
        ),
        ("safety.emergency_within_m", s.emergency_within_m, 3.0),
        ("safety.emergency_speed_m_s", s.emergency_speed_m_s, 1.0),
        (
            "safety.goal_slowdown_within_m",
            s.goal_slowdown_within_m,
            10.0,
        ),
        ("safety.ledge_depth_spread_m", s.ledge_depth_spread_m, 5.0),
        ("safety.link_loss_coast_s", s.link_loss_coast_s, 10.0),
        ("safety.link_loss_clearance_m", s.link_loss_clearance_m, 3.0),
        ("safety.failsafe_decel_m_s2", s.failsafe_decel_m_s2, 20.0),
        ("safety.filter.radius_m", fs.radius_m, 3.0),
        ("safety.filter.centre_up_m", fs.centre_up_m, 3.0),
        ("safety.filter.margin_m", fs.margin_m, 2.0),
        ("safety.filter.reaction_s", fs.reaction_s, 5.0),
        ("safety.filter.hold_s", fs.hold_s, 60.0),
        ("safety.filter.voxel_m", fs.voxel_m, 1.0),
        ("safety.filter.lidar_up_m", fs.lidar_up_m, 3.0),
        ("safety.filter.camera_up_m", fs.camera_up_m, 3.0),
        ("safety.filter.ranger_up_m", fs.ranger_up_m, 3.0),
        ("mission.takeoff_height_m", m.takeoff_height_m, 10.0),
        ("mission.goal_tolerance_m", m.goal_tolerance_m, 2.0),
        (
            "mission.goal_height_tolerance_m",
            m.goal_height_tolerance_m,
            2.0,
        ),
        ("mission.timeout_s", m.timeout_s, 3600.0),
        (
            "degraded.land_after_stale_s",
            raw.degraded.land_after_stale_s,
            60.0,
        ),
        ("altitude.k_height", a.k_height, 1.0),
        ("altitude.k_velocity", a.k_velocity, 1.0),
        ("altitude.floor_step_rate_m_s", a.floor_step_rate_m_s, 50.0),
        ("altitude.floor_confirm_m", a.floor_confirm_m, 2.0),
        ("altitude.depth_timeout_s", a.depth_timeout_s, 5.0),
        ("vision.pos_sigma_m", v.pos_sigma_m, 10.0),
        ("vision.yaw_sigma_rad", v.yaw_sigma_rad, 3.2),
        ("vision.vel_sigma_m_s", v.vel_sigma_m_s, 10.0),
    ]
}

/// The value named `text` among `choices`, or an error naming `field` and the choices.
fn one_of<T: Copy>(
    field: &'static str,
    text: &str,
    choices: &[(&str, T)],
) -> Result<T, ConfigError> {
    choices
        .iter()
        .find(|(name, _)| *name == text)
        .map(|&(_, v)| v)
        .ok_or_else(|| ConfigError::Invalid {
            field,
            reason: format!(
                "`{text}` is not one of {}",
                choices
                    .iter()
                    .map(|(n, _)| format!("\"{n}\""))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        })
}

/// The `[guidance]` section's guidance.
fn guidance_of(g: &RawGuidance) -> Result<GuidanceKind, ConfigError> {
    match g.kind.as_str() {
        "trained" => Ok(GuidanceKind::Trained),
        "apf" => Ok(GuidanceKind::Apf {
            repulse_within_m: g.repulse_within_m,
        }),
        "policy" if g.manifest.is_empty() => Err(ConfigError::Invalid {
            field: "guidance.manifest",
            reason: "required when guidance.kind = \"policy\"".into(),
        }),
        "policy" => Ok(GuidanceKind::Policy {
            manifest: PathBuf::from(&g.manifest),
        }),
        other => Err(ConfigError::Invalid {
            field: "guidance.kind",
            reason: format!(
                "unknown guidance `{other}` (expected \"trained\", \"apf\" or \"policy\")"
            ),
        }),
    }
}

/// The `[vision]` section as the bridge takes it.
fn vision_of(rv: &RawVision) -> Result<VisionConfig, ConfigError> {
    let frame = one_of(
        "vision.frame",
        &rv.frame,
        &[
            ("ned", mavlink_bridge::VisionFrame::LocalNed),
            ("frd", mavlink_bridge::VisionFrame::LocalFrd),
        ],
    )?;
    let global_origin = match rv.global_origin.as_slice() {
        [] => None,
        &[lat, lon, alt]
            if lat.abs() < 89.0 && lon.abs() <= 180.0 && alt.is_finite() && alt.abs() < 1e4 =>
        {
            Some([lat, lon, alt])
        }
        _ => {
            return Err(ConfigError::Invalid {
                field: "vision.global_origin",
                reason: "must be [] or [latitude deg, longitude deg, altitude m] in range".into(),
            })
        }
    };
    Ok(VisionConfig {
        send_odometry: rv.send_odometry,
        frame,
        global_origin,
        pos_sigma_m: rv.pos_sigma_m,
        vel_sigma_m_s: rv.vel_sigma_m_s,
        yaw_sigma_rad: rv.yaw_sigma_rad,
    })
}

impl Config {
    /// Parses and checks a configuration.
    ///
    /// # Errors
    /// [`ConfigError`] naming the offending field.
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        let raw: Raw = toml::from_str(text).map_err(|e| ConfigError::Syntax(e.to_string()))?;
        check_vehicle(&raw.vehicle)?;
        for (field, v, max) in ranges(&raw) {
            positive(field, v, max)?;
        }
        let a = &raw.altitude;
        if !(a.camera_mount_up_m.is_finite() && (0.0..=2.0).contains(&a.camera_mount_up_m)) {
            return Err(ConfigError::Invalid {
                field: "altitude.camera_mount_up_m",
                reason: format!("{} must be in [0, 2]", a.camera_mount_up_m),
            });
        }
        if raw.log.dir.is_empty() {
            return Err(ConfigError::Invalid {
                field: "log.dir",
                reason: "must not be empty".into(),
            });
        }
        let guidance = guidance_of(&raw.guidance)?;
        let takeoff = one_of(
            "mission.takeoff",
            &raw.mission.takeoff,
            &[
                ("autopilot", TakeoffKind::Autopilot),
                ("offboard", TakeoffKind::Offboard),
            ],
        )?;
        let vision = vision_of(&raw.vision)?;
        let log_inputs = match raw.log.inputs.as_deref() {
            None => LogInputs::All,
            Some(v) => one_of(
                "log.inputs",
                v,
                &[("all", LogInputs::All), ("display", LogInputs::Display)],
            )?,
        };
        Ok(Self {
            system_id: raw.vehicle.system_id,
            mavlink_url: raw.vehicle.mavlink_url,
            realtime_priority: raw.vehicle.realtime_priority,
            signing_key_file: raw.vehicle.signing_key_file.map(PathBuf::from),
            limits: raw.limits,
            guidance,
            apf_repulse_within_m: raw.guidance.repulse_within_m,
            safety: raw.safety,
            mission: MissionConfig {
                map: (!raw.mission.map.is_empty()).then(|| PathBuf::from(raw.mission.map)),
                takeoff_height_m: raw.mission.takeoff_height_m,
                takeoff,
                goal_tolerance_m: raw.mission.goal_tolerance_m,
                goal_height_tolerance_m: raw.mission.goal_height_tolerance_m,
                timeout_s: raw.mission.timeout_s,
            },
            degraded: raw.degraded,
            altitude: raw.altitude,
            vision,
            log_dir: PathBuf::from(raw.log.dir),
            log_keep: raw.log.keep,
            log_inputs,
            team_key_file: raw.team.key_file.map(PathBuf::from),
            live: None,
        })
    }

    /// Reads and checks a configuration file.
    ///
    /// # Errors
    /// As [`Config::from_toml`], plus [`ConfigError::Io`].
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml(&text)
    }

    /// The bundled default configuration.
    ///
    /// # Errors
    /// Never in a released build (a unit test parses it).
    pub fn bundled() -> Result<Self, ConfigError> {
        Self::from_toml(DEFAULT_CONFIG_TOML)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bundled_config_parses() {
        let c = Config::bundled().expect("bundled");
        assert_eq!(c.system_id, 1);
        assert!(matches!(c.guidance, GuidanceKind::Apf { .. }));
        assert_eq!(c.apf_repulse_within_m, 0.8);
        assert_eq!((c.realtime_priority, c.log_keep), (0, 0));
    }

    #[test]
    fn the_vehicle_example_config_parses() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/jetson.toml");
        let c = Config::from_file(&path).expect("deploy/jetson.toml");
        assert_eq!(c.mavlink_url, "serial:/dev/ttyTHS1:921600");
        assert_eq!(c.realtime_priority, 50);
        assert_eq!(c.log_keep, 200);
        assert_eq!(c.log_dir, Path::new("/var/log/flight"));
        assert_eq!(c.mission.takeoff, TakeoffKind::Offboard);
        // An out-of-range priority is refused by name.
        let text = std::fs::read_to_string(&path)
            .expect("read")
            .replace("realtime_priority = 50", "realtime_priority = 120");
        let e = Config::from_toml(&text).expect_err("refused");
        assert!(e.to_string().contains("vehicle.realtime_priority"), "{e}");
    }

    #[test]
    fn errors_name_the_field() {
        let bad = DEFAULT_CONFIG_TOML.replace("max_vertical_m_s = 0.3", "max_vertical_m_s = 2.0");
        let e = Config::from_toml(&bad).expect_err("too fast");
        assert!(e.to_string().contains("limits.max_vertical_m_s"), "{e}");
        let bad = DEFAULT_CONFIG_TOML.replace("kind = \"apf\"", "kind = \"magic\"");
        let e = Config::from_toml(&bad).expect_err("kind");
        assert!(e.to_string().contains("guidance.kind"), "{e}");
        let bad = DEFAULT_CONFIG_TOML.replace("kind = \"apf\"", "kind = \"policy\"");
        let e = Config::from_toml(&bad).expect_err("no manifest");
        assert!(e.to_string().contains("guidance.manifest"), "{e}");
        let bad = DEFAULT_CONFIG_TOML.replace("takeoff_height_m", "takeof_height_m");
        let e = Config::from_toml(&bad).expect_err("typo");
        assert!(e.to_string().contains("takeof_height_m"), "{e}");
        let bad = DEFAULT_CONFIG_TOML.replace("udpin:127.0.0.1:14540", "carrier-pigeon");
        let e = Config::from_toml(&bad).expect_err("url");
        assert!(e.to_string().contains("vehicle.mavlink_url"), "{e}");
        // A choice names the field and what it may be; a range in each section its field.
        for (from, to, field) in [
            (
                "takeoff = \"autopilot\"",
                "takeoff = \"rocket\"",
                "mission.takeoff",
            ),
            ("frame = \"ned\"", "frame = \"enu\"", "vision.frame"),
            (
                "ranger_up_m = 0.2",
                "ranger_up_m = -0.1",
                "safety.filter.ranger_up_m",
            ),
            (
                "depth_timeout_s = ",
                "depth_timeout_s = 99.0 #",
                "altitude.depth_timeout_s",
            ),
        ] {
            assert!(DEFAULT_CONFIG_TOML.contains(from), "{from}");
            let e = Config::from_toml(&DEFAULT_CONFIG_TOML.replace(from, to)).expect_err(field);
            assert!(e.to_string().contains(field), "{e}");
        }
        let e = Config::from_toml(
            &DEFAULT_CONFIG_TOML.replace("takeoff = \"autopilot\"", "takeoff = \"rocket\""),
        )
        .expect_err("choice");
        assert!(e.to_string().contains("\"autopilot\", \"offboard\""), "{e}");
    }
}
