//! The flight process's shared vocabulary: what the control loop, the decision, the log and
//! replay all speak of (the loop's phase and events, its figures, why a setpoint was sent,
//! which streams are connected, a flight's setup). It imports no sibling but the leaves
//! (`config`, `mission`), so no module cycle runs through it (ARCHITECTURE.md, module order).

use crate::config::{AltitudeConfig, Config, GuidanceKind, Limits, SafetyConfig};
use crate::mission::{Mission, Waypoint};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// Phase the supervisor sets for the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Phase {
    /// Not in offboard yet: estimate and log only.
    Standby = 0,
    /// Guidance flies.
    Guiding = 1,
    /// The mission is over; the loop ends.
    Finished = 2,
    /// Offboard take-off: climb to the take-off height over the start point, holding it by
    /// the loop's own estimate (the autopilot's AUTO.TAKEOFF drifts 0.4-0.6 m on PX4 SIH).
    Climbing = 3,
    /// Offboard landing: descend over the pad, holding it by the loop's estimate with the
    /// safety filter on, to just above the floor; the autopilot's AUTO.LAND does the rest
    /// (on PX4 SIH it drifts 0.4-0.6 m, and a pad beside a wall was hit: the descent moves
    /// off the pad, up to 0.5 m, to leave room for that drift).
    Descending = 4,
    /// The mission ran out of time: guidance flies back the way it came (every waypoint
    /// reached so far, in reverse) to home, then lands as at the mission's end. Landing where
    /// the time ran out put PX4 SIH vehicles onto a mezzanine's deck and into a wall.
    Homing = 5,
}

impl Phase {
    /// From its number (`as u8`); unknown numbers are [`Phase::Standby`].
    pub fn from_u8(v: u8) -> Self {
        match v {
            1 => Self::Guiding,
            2 => Self::Finished,
            3 => Self::Climbing,
            4 => Self::Descending,
            5 => Self::Homing,
            _ => Self::Standby,
        }
    }
}

/// What the loop tells the supervisor.
#[derive(Debug, Clone, PartialEq)]
pub enum LoopEvent {
    /// A map goal was reached.
    GoalReached(String),
    /// Every waypoint was reached: time to land.
    MissionComplete,
    /// Team missions: every waypoint of leg `id` was reached.
    LegComplete(u32),
    /// Holding the last waypoint of leg `id` (team missions; 0 otherwise): within
    /// `decision::SETTLED_M` of it and nearly still, so a landing now lands there.
    Settled(u32),
    /// Sensors went stale: hovering.
    Degraded(&'static str),
    /// Sensors are fresh again.
    Recovered,
    /// Sensors stayed stale: land now.
    LandNow(&'static str),
    /// The offboard climb reached the take-off height.
    ClimbDone,
    /// The offboard descent reached the height the autopilot's landing takes over from.
    DescentDone,
    /// The loop's own pre-flight check passed (the IMU's gravity along the body's down): the
    /// supervisor arms only after it, and after the autopilot's.
    PreflightPassed,
    /// Before the take-off, a sensor says the vehicle must not fly (the IMU's gravity far off
    /// the body's down: [`crate::gravity`]).
    PreflightRefused(&'static str),
}

/// Figures the loop gathered.
#[derive(Debug, Clone, Default)]
pub struct LoopStats {
    /// Decisions made while guiding.
    pub decisions: u64,
    /// Goals reached.
    pub goals_reached: usize,
    /// Goals in the mission.
    pub goal_count: usize,
    /// Shortest scan return while guiding, metres (from the vehicle's centre).
    pub min_clearance_m: f32,
    /// Horizontal and vertical path length while guiding, metres.
    pub path_length_m: f32,
    /// Samples rejected by validation: imu, scan, forward depth, down depth, pose, up.
    pub rejected: [u64; 6],
    /// Samples received: same order.
    pub received: [u64; 6],
    /// Latency from IMU sample stamp to setpoint handed over, nanoseconds, per decision.
    pub latencies_ns: Vec<u64>,
    /// Compute time of each decision (observation, guidance, safety layer), nanoseconds.
    pub compute_ns: Vec<u64>,
    /// Estimated positions while guiding (local NED, metres), every tenth decision.
    pub track_ned_m: Vec<[f32; 3]>,
    /// Decisions where the emergency override fired.
    pub emergencies: u64,
    /// Decisions where the 3D safety filter changed the command.
    pub filtered: u64,
    /// Decisions spent hovering on stale sensors.
    pub degraded_decisions: u64,
}

/// Why a setpoint was sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SetpointSource {
    /// Guidance, through the safety layer.
    Guided,
    /// The offboard climb.
    Climb,
    /// The offboard descent before the landing.
    Descent,
    /// Hovering: sensors stale or the estimate not ready.
    Degraded,
    /// Hovering: no waypoint left (mission or leg complete).
    Idle,
}

impl SetpointSource {
    /// Name in logs.
    pub fn name(self) -> &'static str {
        match self {
            Self::Guided => "guided",
            Self::Climb => "climb",
            Self::Descent => "descent",
            Self::Degraded => "degraded",
            Self::Idle => "idle",
        }
    }

    /// From a logged name.
    pub fn from_name(s: &str) -> Option<Self> {
        [Self::Guided, Self::Climb, Self::Degraded, Self::Idle]
            .into_iter()
            .find(|v| v.name() == s)
    }
}

/// Whether each stream the loop checks for freshness still has a publisher.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Connected {
    /// IMU.
    pub imu: bool,
    /// Scan.
    pub scan: bool,
    /// SLAM pose.
    pub pose: bool,
}

impl Connected {
    /// As bits: imu 1, scan 2, pose 4 (the log's form).
    pub fn bits(self) -> u8 {
        u8::from(self.imu) | (u8::from(self.scan) << 1) | (u8::from(self.pose) << 2)
    }

    /// From [`Self::bits`].
    pub fn from_bits(b: u8) -> Self {
        Self {
            imu: b & 1 != 0,
            scan: b & 2 != 0,
            pose: b & 4 != 0,
        }
    }
}

/// The guidance a flight flew, as its log records it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum LoggedGuidance {
    /// APF with its repulsive range, metres.
    Apf {
        /// Repulsive-mode range, metres.
        repulse_within_m: f32,
    },
    /// The bundled trained actor.
    Trained,
    /// A policy from a manifest file.
    Policy {
        /// Manifest path, as given to the flight.
        manifest: PathBuf,
    },
}

impl From<&GuidanceKind> for LoggedGuidance {
    fn from(g: &GuidanceKind) -> Self {
        match g {
            GuidanceKind::Apf { repulse_within_m } => Self::Apf {
                repulse_within_m: *repulse_within_m,
            },
            GuidanceKind::Trained => Self::Trained,
            GuidanceKind::Policy { manifest } => Self::Policy {
                manifest: manifest.clone(),
            },
        }
    }
}

impl LoggedGuidance {
    /// As the configuration's guidance.
    pub fn kind(&self) -> GuidanceKind {
        match self {
            Self::Apf { repulse_within_m } => GuidanceKind::Apf {
                repulse_within_m: *repulse_within_m,
            },
            Self::Trained => GuidanceKind::Trained,
            Self::Policy { manifest } => GuidanceKind::Policy {
                manifest: manifest.clone(),
            },
        }
    }
}

/// What shapes a flight's decisions besides its samples: written at the start of each log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Setup {
    /// The guidance flown.
    pub guidance: LoggedGuidance,
    /// Its name, as summaries print it.
    pub guidance_name: String,
    /// Speed limits in force (after a policy manifest's own).
    pub limits: Limits,
    /// Safety layer.
    pub safety: SafetyConfig,
    /// Altitude filter.
    pub altitude: AltitudeConfig,
    /// Stale sensors for this long mean land, seconds.
    pub land_after_stale_s: f32,
    /// Take-off height, metres (the offboard climb's).
    pub takeoff_height_m: f32,
    /// Horizontal goal tolerance, metres.
    pub goal_tolerance_m: f32,
    /// Vertical goal tolerance, metres.
    pub goal_height_tolerance_m: f32,
    /// Legs come from an allocation server (logged on `/mission/leg`).
    pub team: bool,
    /// The mission's waypoints at the start (none for a team mission).
    pub waypoints: Vec<Waypoint>,
    /// Every sample the loop took is in the log (`log.inputs = "all"`).
    pub all_inputs: bool,
}

impl Setup {
    /// The setup of a flight of `mission` under `config` (its limits already the flown ones).
    pub fn of(config: &Config, mission: &Mission, team: bool, guidance_name: &str) -> Self {
        let (tol, htol) = mission.tolerances_m();
        Self {
            guidance: LoggedGuidance::from(&config.guidance),
            guidance_name: guidance_name.to_string(),
            limits: config.limits,
            safety: config.safety,
            altitude: config.altitude,
            land_after_stale_s: config.degraded.land_after_stale_s,
            takeoff_height_m: config.mission.takeoff_height_m,
            goal_tolerance_m: tol,
            goal_height_tolerance_m: htol,
            team,
            waypoints: mission.waypoints().to_vec(),
            all_inputs: config.log_inputs == crate::config::LogInputs::All,
        }
    }

    /// The mission's waypoints at the start.
    pub fn waypoints(&self) -> Vec<Waypoint> {
        self.waypoints.clone()
    }

    /// `base` with this setup's decision settings.
    pub fn apply_to(&self, mut base: Config) -> Config {
        base.guidance = self.guidance.kind();
        base.limits = self.limits;
        base.safety = self.safety;
        base.altitude = self.altitude;
        base.degraded.land_after_stale_s = self.land_after_stale_s;
        base.mission.takeoff_height_m = self.takeoff_height_m;
        base.mission.goal_tolerance_m = self.goal_tolerance_m;
        base.mission.goal_height_tolerance_m = self.goal_height_tolerance_m;
        base
    }
}
