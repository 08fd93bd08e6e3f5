//! The log's own message types (the `sar` channels), in protobuf: `foxglove::Encode` derives
//! each schema and its encoding, `prost::Message` decodes it again. Both number the fields
//! in declaration order from 1, and the prost tags below say so; the round-trip test checks
//! that the two agree. The Foxglove well-known schemas (LaserScan, RawImage, PoseInFrame,
//! FrameTransform, SceneUpdate, Log, CameraCalibration) come from the `foxglove` crate.
//!
//! Field order is the schema: add fields at the end only.

/// An IMU sample, as the driver published it.
#[derive(Clone, PartialEq, foxglove::Encode, prost::Message)]
pub struct Imu {
    /// Sample stamp, CLOCK_MONOTONIC ns.
    #[prost(uint64, tag = "1")]
    pub stamp_ns: u64,
    /// Sequence number.
    #[prost(uint64, tag = "2")]
    pub seq: u64,
    /// Specific force, body FRD, m/s².
    #[prost(float, repeated, tag = "3")]
    pub accel_body_m_s2: Vec<f32>,
    /// Angular rate, body FRD, rad/s.
    #[prost(float, repeated, tag = "4")]
    pub gyro_body_rad_s: Vec<f32>,
}

/// A planar scan, every field of the sample (`/scan` has Foxglove's view of it).
#[derive(Clone, PartialEq, foxglove::Encode, prost::Message)]
pub struct ScanSample {
    /// Sample stamp, ns.
    #[prost(uint64, tag = "1")]
    pub stamp_ns: u64,
    /// Sequence number.
    #[prost(uint64, tag = "2")]
    pub seq: u64,
    /// Angle of the first sector, rad, clockwise from forward.
    #[prost(float, tag = "3")]
    pub angle_min_rad: f32,
    /// Angle between sectors, rad.
    #[prost(float, tag = "4")]
    pub angle_increment_rad: f32,
    /// Shortest valid range, m.
    #[prost(float, tag = "5")]
    pub range_min_m: f32,
    /// Longest valid range, m.
    #[prost(float, tag = "6")]
    pub range_max_m: f32,
    /// Ranges, m, one per sector.
    #[prost(float, repeated, tag = "7")]
    pub ranges_m: Vec<f32>,
}

/// A SLAM pose, every field of the sample (`/slam/pose` has Foxglove's view of it).
#[derive(Clone, PartialEq, foxglove::Encode, prost::Message)]
pub struct PoseSample {
    /// Sample stamp, ns.
    #[prost(uint64, tag = "1")]
    pub stamp_ns: u64,
    /// Sequence number.
    #[prost(uint64, tag = "2")]
    pub seq: u64,
    /// Position, local NED, m.
    #[prost(float, repeated, tag = "3")]
    pub pos_ned_m: Vec<f32>,
    /// Attitude, NED from body FRD, (w, x, y, z).
    #[prost(float, repeated, tag = "4")]
    pub q_ned_from_body: Vec<f32>,
    /// Tracking quality, 0..1.
    #[prost(float, tag = "5")]
    pub quality: f32,
}

/// The state estimate.
#[derive(Clone, PartialEq, foxglove::Encode, prost::Message)]
pub struct Estimate {
    /// Decision time, ns.
    #[prost(uint64, tag = "1")]
    pub t_ns: u64,
    /// Position, local NED, m.
    #[prost(float, repeated, tag = "2")]
    pub pos_ned_m: Vec<f32>,
    /// Velocity, local NED, m/s.
    #[prost(float, repeated, tag = "3")]
    pub vel_ned_m_s: Vec<f32>,
    /// Heading, rad, clockwise from north.
    #[prost(float, tag = "4")]
    pub yaw_rad: f32,
    /// Height above the floor below, m (absent: no floor seen).
    #[prost(float, optional, tag = "5")]
    pub height_above_floor_m: Option<f32>,
}

/// The altitude estimate beside SLAM's own z.
#[derive(Clone, PartialEq, foxglove::Encode, prost::Message)]
pub struct Altitude {
    /// Sensor stamp, ns.
    #[prost(uint64, tag = "1")]
    pub stamp_ns: u64,
    /// Altitude, m up.
    #[prost(float, tag = "2")]
    pub altitude_up_m: f32,
    /// SLAM's altitude, m up.
    #[prost(float, tag = "3")]
    pub slam_up_m: f32,
    /// Height above the floor, m.
    #[prost(float, tag = "4")]
    pub height_above_floor_m: f32,
    /// Floor height, m up.
    #[prost(float, tag = "5")]
    pub floor_up_m: f32,
    /// Floor changes so far.
    #[prost(uint32, tag = "6")]
    pub floor_changes: u32,
    /// Which measurement the altitude follows.
    #[prost(string, tag = "7")]
    pub source: String,
}

/// The policy's input state and its action.
#[derive(Clone, PartialEq, foxglove::Encode, prost::Message)]
pub struct PolicyInput {
    /// Decision time, ns.
    #[prost(uint64, tag = "1")]
    pub t_ns: u64,
    /// Range to the goal, m.
    #[prost(float, tag = "2")]
    pub goal_range_m: f32,
    /// Bearing to the goal, rad.
    #[prost(float, tag = "3")]
    pub goal_bearing_rad: f32,
    /// Altitude error, m.
    #[prost(float, tag = "4")]
    pub altitude_error_m: f32,
    /// Height above the floor, m.
    #[prost(float, tag = "5")]
    pub height_above_floor_m: f32,
    /// The previous action.
    #[prost(float, repeated, tag = "6")]
    pub prev_action: Vec<f32>,
    /// Nearest scan return, m.
    #[prost(float, tag = "7")]
    pub nearest_m: f32,
    /// The action decided (vx, yaw rate, vz up), normalised.
    #[prost(float, repeated, tag = "8")]
    pub action: Vec<f32>,
}

/// The action decided, normalised to -1..1.
#[derive(Clone, PartialEq, foxglove::Encode, prost::Message)]
pub struct Action {
    /// Decision time, ns.
    #[prost(uint64, tag = "1")]
    pub t_ns: u64,
    /// Forward.
    #[prost(float, tag = "2")]
    pub vx: f32,
    /// Yaw rate.
    #[prost(float, tag = "3")]
    pub yaw_rate: f32,
    /// Vertical, up.
    #[prost(float, tag = "4")]
    pub vz_up: f32,
}

/// A setpoint the loop sent, after the safety layer.
#[derive(Clone, PartialEq, foxglove::Encode, prost::Message)]
pub struct Setpoint {
    /// Decision time, ns.
    #[prost(uint64, tag = "1")]
    pub t_ns: u64,
    /// Why: guided, climb, degraded, idle.
    #[prost(string, tag = "2")]
    pub source: String,
    /// Velocity, heading-aligned body (forward, right, down), m/s.
    #[prost(float, repeated, tag = "3")]
    pub vel_body_frd_m_s: Vec<f32>,
    /// Yaw rate, rad/s, clockwise.
    #[prost(float, tag = "4")]
    pub yaw_rate_rad_s: f32,
    /// The emergency override fired.
    #[prost(bool, tag = "5")]
    pub emergency: bool,
    /// The vertical speed was clipped.
    #[prost(bool, tag = "6")]
    pub vz_limited: bool,
    /// A descent was refused over a ledge.
    #[prost(bool, tag = "7")]
    pub ledge_hold: bool,
    /// Slowed near the goal.
    #[prost(bool, tag = "8")]
    pub slowed: bool,
    /// Slowed so that the command could be flown on after a link loss.
    #[prost(bool, tag = "9")]
    pub link_loss_limited: bool,
    /// Changed by the 3D safety filter.
    #[prost(bool, tag = "10")]
    pub filtered: bool,
}

/// Vehicle telemetry from MAVLink.
#[derive(Clone, PartialEq, foxglove::Encode, prost::Message)]
pub struct Telemetry {
    /// Time, ns.
    #[prost(uint64, tag = "1")]
    pub t_ns: u64,
    /// Armed.
    #[prost(bool, tag = "2")]
    pub armed: bool,
    /// Flight mode.
    #[prost(string, tag = "3")]
    pub mode: String,
    /// Landed state.
    #[prost(string, tag = "4")]
    pub landed: String,
    /// Position, local NED, m.
    #[prost(float, repeated, tag = "5")]
    pub pos_ned_m: Vec<f32>,
    /// Link alive.
    #[prost(bool, tag = "6")]
    pub link_alive: bool,
}

/// One decision of the loop: the replay's clock and grouping. The samples logged since the
/// previous tick arrived for this one.
#[derive(Clone, PartialEq, foxglove::Encode, prost::Message)]
pub struct Tick {
    /// Decision number, from 1.
    #[prost(uint64, tag = "1")]
    pub n: u64,
    /// Decision time, ns (the samples' arrival time).
    #[prost(uint64, tag = "2")]
    pub t_ns: u64,
    /// Phase: 0 standby, 1 guiding, 2 finished, 3 climbing.
    #[prost(uint32, tag = "3")]
    pub phase: u32,
    /// Triggered by the last IMU sample logged (false: the watchdog).
    #[prost(bool, tag = "4")]
    pub imu: bool,
    /// Publishers connected: imu 1, scan 2, pose 4.
    #[prost(uint32, tag = "5")]
    pub connected: u32,
}

/// A team leg the loop took, at decision `tick`.
#[derive(Clone, PartialEq, foxglove::Encode, prost::Message)]
pub struct Leg {
    /// Decision number it was taken at.
    #[prost(uint64, tag = "1")]
    pub tick: u64,
    /// Leg id.
    #[prost(uint32, tag = "2")]
    pub id: u32,
    /// Waypoint names.
    #[prost(string, repeated, tag = "3")]
    pub names: Vec<String>,
    /// Waypoint positions, local NED, m, three per waypoint.
    #[prost(float, repeated, tag = "4")]
    pub pos_ned_m: Vec<f32>,
    /// Which waypoints are goals.
    #[prost(bool, repeated, tag = "5")]
    pub is_goal: Vec<bool>,
    /// Which waypoints are pass-through corners.
    #[prost(bool, repeated, tag = "6")]
    pub via: Vec<bool>,
}

/// The team-mates' states a decision took (relayed by the allocation server).
#[derive(Clone, PartialEq, foxglove::Encode, prost::Message)]
pub struct TeamMates {
    /// Decision number.
    #[prost(uint64, tag = "1")]
    pub tick: u64,
    /// Positions, local NED, m, three per team-mate.
    #[prost(float, repeated, tag = "2")]
    pub pos_ned_m: Vec<f32>,
    /// Velocities, local NED, m/s, three per team-mate.
    #[prost(float, repeated, tag = "3")]
    pub vel_ned_m_s: Vec<f32>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use foxglove::Encode as _;

    fn round_trip<T: foxglove::Encode + prost::Message + Default + PartialEq>(m: &T) -> T {
        let mut buf = Vec::new();
        foxglove::Encode::encode(m, &mut buf).expect("encode");
        T::decode(buf.as_slice()).expect("decode")
    }

    #[test]
    fn foxglove_encoding_and_prost_decoding_agree() {
        let s = Setpoint {
            t_ns: 123_456_789_000,
            source: "guided".into(),
            vel_body_frd_m_s: vec![0.5, -0.25, 1e-7],
            yaw_rate_rad_s: -0.3,
            emergency: true,
            vz_limited: false,
            ledge_hold: true,
            slowed: true,
            link_loss_limited: true,
            filtered: true,
        };
        assert!(round_trip(&s) == s);
        let e = Estimate {
            t_ns: 7,
            pos_ned_m: vec![1.0, 2.0, -3.0],
            vel_ned_m_s: vec![0.0, f32::MIN_POSITIVE, -0.0],
            yaw_rad: 3.1,
            height_above_floor_m: None,
        };
        assert!(round_trip(&e) == e);
        let e2 = Estimate {
            height_above_floor_m: Some(0.0),
            ..e
        };
        assert!(round_trip(&e2) == e2);
        let l = Leg {
            tick: 9,
            id: 4,
            names: vec!["a".into(), "home".into()],
            pos_ned_m: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
            is_goal: vec![true, false],
            via: vec![false, false],
        };
        assert!(round_trip(&l) == l);
        let t = Tick {
            n: u64::MAX,
            t_ns: 1,
            phase: 3,
            imu: true,
            connected: 7,
        };
        assert!(round_trip(&t) == t);
        let schema = Setpoint::get_schema().expect("schema");
        assert_eq!(schema.encoding, "protobuf");
    }
}
