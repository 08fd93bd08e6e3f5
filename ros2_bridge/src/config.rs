//! The bridge's configuration (TOML, `ros2_bridge/config/example.toml`): the DDS domain, the
//! vehicle, which ROS 2 topic feeds which of our streams, how each sensor is mounted, the
//! SLAM map's frame, and the topics the vehicle's state goes out on.

use crate::frames::{MapFrame, Mount};
use serde::Deserialize;
use std::path::Path;

/// Errors reading the configuration.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// Its path.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// Not valid TOML, or a field of the wrong type or name.
    #[error("{path}: {source}")]
    Toml {
        /// Its path.
        path: String,
        /// Why (with the line and field).
        source: toml::de::Error,
    },
    /// A value out of range.
    #[error("{field}: {why}")]
    Value {
        /// The field.
        field: &'static str,
        /// Why.
        why: String,
    },
}

/// How a topic is read: ROS 2's sensor data QoS is best effort (the default here), a
/// reliable reader would not match a best-effort writer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Reliability {
    /// Best effort (SensorDataQoS).
    #[default]
    BestEffort,
    /// Reliable.
    Reliable,
}

/// One sensor topic.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorTopic {
    /// The ROS 2 topic (`/scan`).
    pub topic: String,
    /// The sensor's mounting in the body (FLU), roll, pitch, yaw in degrees.
    #[serde(default)]
    pub rotation_deg: [f64; 3],
    /// QoS reliability.
    #[serde(default)]
    pub reliability: Reliability,
}

/// One depth camera: its image and its camera info.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraTopics {
    /// `sensor_msgs/Image` (16UC1 mm or 32FC1 m), the camera's optical frame as our layout
    /// has it (`perception/LAYOUT.md`).
    pub image: String,
    /// `sensor_msgs/CameraInfo` of the same camera.
    pub info: String,
    /// QoS reliability.
    #[serde(default)]
    pub reliability: Reliability,
}

/// The message type a SLAM node publishes its pose as.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
pub enum PoseType {
    /// `geometry_msgs/PoseStamped`.
    PoseStamped,
    /// `geometry_msgs/PoseWithCovarianceStamped` (slam_toolbox, Cartographer's bridge).
    PoseWithCovarianceStamped,
    /// `nav_msgs/Odometry` (FAST-LIO, Isaac ROS Visual SLAM).
    Odometry,
}

/// The SLAM pose topic.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseTopic {
    /// The ROS 2 topic.
    pub topic: String,
    /// Its type.
    #[serde(rename = "type")]
    pub kind: PoseType,
    /// The map frame's axes.
    #[serde(default)]
    pub map_frame: MapFrame,
    /// QoS reliability (SLAM nodes often publish reliable: a best-effort reader matches a
    /// reliable writer, so best effort reads both).
    #[serde(default)]
    pub reliability: Reliability,
}

/// Where the vehicle's state goes out.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StateTopics {
    /// `nav_msgs/Odometry` of the flight process's estimate.
    #[serde(default = "default_odometry")]
    pub odometry: String,
    /// `geometry_msgs/TwistStamped` of the last setpoint (body FLU).
    #[serde(default = "default_setpoint")]
    pub setpoint: String,
    /// `diagnostic_msgs/DiagnosticArray`: phase, goals, leg, degraded.
    #[serde(default = "default_status")]
    pub status: String,
    /// The frame the odometry is in (the same map frame as the pose's).
    #[serde(default = "default_map_id")]
    pub frame_id: String,
    /// The body frame.
    #[serde(default = "default_body_id")]
    pub child_frame_id: String,
}

/// Our sensor services out as ROS 2 topics (a simulator standing in for ROS 2 drivers).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorsOut {
    /// Whose services are read (`sar/vN/...`): the SITL's `--sensor-id`.
    pub system_id: u8,
    /// Topic prefix: `/sim` publishes `/sim/imu`, `/sim/scan`, `/sim/camera/depth/...`,
    /// `/sim/down/depth/...`, `/sim/pose`.
    #[serde(default = "default_prefix")]
    pub prefix: String,
    /// The pose's map frame.
    #[serde(default)]
    pub map_frame: MapFrame,
}

fn default_prefix() -> String {
    "/sim".into()
}

fn default_odometry() -> String {
    "/sar/odometry".into()
}
fn default_setpoint() -> String {
    "/sar/setpoint".into()
}
fn default_status() -> String {
    "/diagnostics".into()
}
fn default_map_id() -> String {
    "map".into()
}
fn default_body_id() -> String {
    "base_link".into()
}

/// The file as written.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct Raw {
    domain_id: u16,
    system_id: u8,
    /// Interfaces DDS may use, by address (`["127.0.0.1"]`: this host only).
    #[serde(default)]
    interfaces: Vec<std::net::IpAddr>,
    imu: Option<SensorTopic>,
    scan: Option<SensorTopic>,
    depth_forward: Option<CameraTopics>,
    depth_down: Option<CameraTopics>,
    pose: Option<PoseTopic>,
    state: Option<StateTopics>,
    sensors_out: Option<SensorsOut>,
}

/// The bridge's configuration, checked.
#[derive(Debug, Clone)]
pub struct Config {
    /// DDS domain (ROS_DOMAIN_ID).
    pub domain_id: u16,
    /// Our vehicle's system id: the services `sar/v{id}/...` it publishes.
    pub system_id: u8,
    /// Interfaces DDS may use (empty: DDS's own choice).
    pub interfaces: Vec<std::net::IpAddr>,
    /// IMU topic and mounting.
    pub imu: Option<(SensorTopic, Mount)>,
    /// Scan topic and mounting.
    pub scan: Option<(SensorTopic, Mount)>,
    /// Forward depth camera.
    pub depth_forward: Option<CameraTopics>,
    /// Downward depth camera.
    pub depth_down: Option<CameraTopics>,
    /// SLAM pose.
    pub pose: Option<PoseTopic>,
    /// State out (None: not published).
    pub state: Option<StateTopics>,
    /// Sensors out (None: none).
    pub sensors_out: Option<SensorsOut>,
}

impl Config {
    /// Reads and checks a configuration file.
    ///
    /// # Errors
    /// [`ConfigError`] naming the file and the field.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml(&text).map_err(|e| match e {
            ConfigError::Toml { source, .. } => ConfigError::Toml {
                path: path.display().to_string(),
                source,
            },
            other => other,
        })
    }

    /// Parses and checks a configuration.
    ///
    /// # Errors
    /// [`ConfigError`].
    pub fn from_toml(text: &str) -> Result<Self, ConfigError> {
        let raw: Raw = toml::from_str(text).map_err(|source| ConfigError::Toml {
            path: String::new(),
            source,
        })?;
        if raw.system_id == 0 {
            return Err(ConfigError::Value {
                field: "system_id",
                why: "0 is the broadcast id".into(),
            });
        }
        // DDS maps a domain to UDP ports: 232 is the last that fits (ROS 2 recommends 0-101).
        if raw.domain_id > 232 {
            return Err(ConfigError::Value {
                field: "domain_id",
                why: format!("{} is past 232", raw.domain_id),
            });
        }
        let topic_ok =
            |t: &str| t.starts_with('/') && t.len() > 1 && !t.contains(char::is_whitespace);
        let mut names: Vec<&str> = Vec::new();
        for (field, t) in [
            ("imu.topic", raw.imu.as_ref().map(|t| t.topic.as_str())),
            ("scan.topic", raw.scan.as_ref().map(|t| t.topic.as_str())),
            (
                "depth_forward.image",
                raw.depth_forward.as_ref().map(|c| c.image.as_str()),
            ),
            (
                "depth_forward.info",
                raw.depth_forward.as_ref().map(|c| c.info.as_str()),
            ),
            (
                "depth_down.image",
                raw.depth_down.as_ref().map(|c| c.image.as_str()),
            ),
            (
                "depth_down.info",
                raw.depth_down.as_ref().map(|c| c.info.as_str()),
            ),
            ("pose.topic", raw.pose.as_ref().map(|p| p.topic.as_str())),
        ] {
            if let Some(t) = t {
                if !topic_ok(t) {
                    return Err(ConfigError::Value {
                        field,
                        why: format!("{t:?} is not a ROS 2 topic name (/name)"),
                    });
                }
                names.push(t);
            }
        }
        if let Some(o) = &raw.sensors_out {
            if o.system_id == 0 || o.system_id == raw.system_id {
                return Err(ConfigError::Value {
                    field: "sensors_out.system_id",
                    why: "must be another vehicle's than system_id (the bridge would read what it writes)".into(),
                });
            }
            if !topic_ok(&o.prefix) {
                return Err(ConfigError::Value {
                    field: "sensors_out.prefix",
                    why: format!("{:?} is not a ROS 2 topic name", o.prefix),
                });
            }
        }
        let mut sorted = names.clone();
        sorted.sort_unstable();
        if let Some(w) = sorted.windows(2).find(|w| w[0] == w[1]) {
            return Err(ConfigError::Value {
                field: "topics",
                why: format!("{} feeds two streams", w[0]),
            });
        }
        let mount = |t: Option<SensorTopic>, field: &'static str| -> Result<_, ConfigError> {
            t.map(|t| {
                if t.rotation_deg.iter().all(|a| a.is_finite()) {
                    let m = Mount::from_rpy_deg(t.rotation_deg);
                    Ok((t, m))
                } else {
                    Err(ConfigError::Value {
                        field,
                        why: "not finite".into(),
                    })
                }
            })
            .transpose()
        };
        Ok(Self {
            domain_id: raw.domain_id,
            system_id: raw.system_id,
            interfaces: raw.interfaces,
            imu: mount(raw.imu, "imu.rotation_deg")?,
            scan: mount(raw.scan, "scan.rotation_deg")?,
            depth_forward: raw.depth_forward,
            depth_down: raw.depth_down,
            pose: raw.pose,
            state: raw.state,
            sensors_out: raw.sensors_out,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const EXAMPLE: &str = include_str!("../config/example.toml");

    #[test]
    fn the_example_reads() {
        let c = Config::from_toml(EXAMPLE).expect("example");
        assert_eq!(c.system_id, 1);
        assert!(c.imu.is_some() && c.scan.is_some() && c.pose.is_some());
        assert_eq!(
            c.pose.as_ref().map(|p| p.kind),
            Some(PoseType::PoseWithCovarianceStamped)
        );
    }

    #[test]
    fn bad_configs_name_the_field() {
        for (text, want) in [
            ("domain_id = 0\nsystem_id = 0\n", "system_id"),
            ("domain_id = 300\nsystem_id = 1\n", "domain_id"),
            ("domain_id = 0\nsystem_id = 1\n[scan]\ntopic = \"scan\"\n", "scan.topic"),
            ("domain_id = 0\nsystem_id = 1\n[scan]\ntopic = \"/a\"\n[imu]\ntopic = \"/a\"\n", "feeds two"),
            ("domain_id = 0\nsystem_id = 1\n[scan]\ntopic = \"/a\"\nrotaton_deg = [0.0, 0.0, 0.0]\n", "rotaton_deg"),
            ("domain_id = 0\nsystem_id = 1\n[pose]\ntopic = \"/p\"\ntype = \"Twist\"\n", "Twist"),
        ] {
            let e = Config::from_toml(text).expect_err(want);
            assert!(e.to_string().contains(want), "{e} should name {want}");
        }
    }
}
