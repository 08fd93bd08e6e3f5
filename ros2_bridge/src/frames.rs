//! ROS's frames to ours, in one place. ROS (REP 103): bodies are forward-left-up (FLU), the
//! world is east-north-up (ENU); a SLAM node's map frame is z up, and either ENU or, as many
//! LiDAR SLAM nodes start it, x along the vehicle's first heading (north-west-up, NWU). Ours
//! (`perception/LAYOUT.md`): bodies forward-right-down (FRD), the world north-east-down (NED).
//! A sensor's mounting is a rotation of its own FLU frame in the body's FLU frame.

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

/// The frame a SLAM node's map is in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MapFrame {
    /// East-north-up (REP 103).
    #[default]
    Enu,
    /// North-west-up: x along the first heading, z up.
    Nwu,
}

/// NED from the map frame.
fn ned_from_map(m: MapFrame) -> Rotation3<f64> {
    let r = match m {
        // n = y, e = x, d = -z
        MapFrame::Enu => Matrix3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0),
        // n = x, e = -y, d = -z
        MapFrame::Nwu => Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0),
    };
    Rotation3::from_matrix_unchecked(r)
}

/// FRD from FLU (half a turn about x: y and z flip).
fn frd_from_flu() -> Rotation3<f64> {
    Rotation3::from_matrix_unchecked(Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0))
}

/// A sensor's mounting: its FLU frame in the body's FLU frame, from roll, pitch and yaw in
/// degrees (applied yaw, then pitch, then roll, as `tf2`'s RPY).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mount {
    body_from_sensor: Rotation3<f64>,
}

impl Default for Mount {
    fn default() -> Self {
        Self {
            body_from_sensor: Rotation3::identity(),
        }
    }
}

impl Mount {
    /// From roll, pitch, yaw, degrees.
    pub fn from_rpy_deg(rpy: [f64; 3]) -> Self {
        let [r, p, y] = rpy.map(f64::to_radians);
        Self {
            body_from_sensor: Rotation3::from_euler_angles(r, p, y),
        }
    }

    /// A vector measured in the sensor's FLU frame, in the body's FRD frame.
    pub fn to_body_frd(&self, v_sensor_flu: [f64; 3]) -> [f32; 3] {
        let v = frd_from_flu() * (self.body_from_sensor * Vector3::from(v_sensor_flu));
        [v.x as f32, v.y as f32, v.z as f32]
    }

    /// The bearing (ours: clockwise from forward seen from above, radians) of a beam at
    /// `angle_rad` in a planar scanner's own frame (ROS: counter-clockwise from its x).
    pub fn bearing_rad(&self, angle_rad: f64) -> f64 {
        let d = self.to_body_frd([angle_rad.cos(), angle_rad.sin(), 0.0]);
        f64::from(d[1]).atan2(f64::from(d[0]))
    }
}

/// A position in the map frame as local NED, metres.
pub fn position_ned(m: MapFrame, p: [f64; 3]) -> [f32; 3] {
    let v = ned_from_map(m) * Vector3::from(p);
    [v.x as f32, v.y as f32, v.z as f32]
}

/// The attitude of a body whose FLU frame the map-frame quaternion `q_map_from_flu` (x, y, z,
/// w as ROS writes it) gives, as ours: the rotation from body FRD to NED, (w, x, y, z).
/// `None` for a quaternion that is not one (zero or not finite).
pub fn attitude_ned_from_frd(m: MapFrame, q_map_from_flu: [f64; 4]) -> Option<[f32; 4]> {
    let [x, y, z, w] = q_map_from_flu;
    let n = (x * x + y * y + z * z + w * w).sqrt();
    if !n.is_finite() || n < 1e-6 {
        return None;
    }
    let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
    let r = ned_from_map(m) * q.to_rotation_matrix() * frd_from_flu().inverse();
    let q = UnitQuaternion::from_rotation_matrix(&r);
    // One sign for one attitude: w >= 0.
    let s = if q.w < 0.0 { -1.0 } else { 1.0 };
    Some([
        (s * q.w) as f32,
        (s * q.i) as f32,
        (s * q.j) as f32,
        (s * q.k) as f32,
    ])
}

/// A velocity in the map frame as NED, m/s.
pub fn velocity_ned(m: MapFrame, v: [f64; 3]) -> [f32; 3] {
    position_ned(m, v)
}

/// Ours to ROS's, for what the bridge publishes: a NED position in the map frame.
pub fn position_map(m: MapFrame, p_ned: [f32; 3]) -> [f64; 3] {
    let v = ned_from_map(m).inverse() * Vector3::from(p_ned.map(f64::from));
    [v.x, v.y, v.z]
}

/// Ours to ROS's: the heading about NED down as a map-frame quaternion of the body's FLU frame
/// (x, y, z, w), level.
pub fn heading_map(m: MapFrame, yaw_ned_rad: f32) -> [f64; 4] {
    let r_ned_frd = Rotation3::from_euler_angles(0.0, 0.0, f64::from(yaw_ned_rad));
    let r = ned_from_map(m).inverse() * r_ned_frd * frd_from_flu();
    let q = UnitQuaternion::from_rotation_matrix(&r);
    [q.i, q.j, q.k, q.w]
}

/// Ours to ROS's: an attitude (body FRD to NED, w, x, y, z) as the map-frame quaternion of
/// the body's FLU frame (x, y, z, w).
pub fn attitude_map_from_flu(m: MapFrame, q_ned_from_frd: [f32; 4]) -> [f64; 4] {
    let [w, x, y, z] = q_ned_from_frd.map(f64::from);
    let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z));
    let r = ned_from_map(m).inverse() * q.to_rotation_matrix() * frd_from_flu();
    let q = UnitQuaternion::from_rotation_matrix(&r);
    [q.i, q.j, q.k, q.w]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &[f32], b: &[f32]) -> bool {
        a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5)
    }

    #[test]
    fn each_axis_of_a_body_goes_where_frd_says() {
        let m = Mount::default();
        assert!(
            close(&m.to_body_frd([1.0, 0.0, 0.0]), &[1.0, 0.0, 0.0]),
            "forward"
        );
        assert!(
            close(&m.to_body_frd([0.0, 1.0, 0.0]), &[0.0, -1.0, 0.0]),
            "left is -right"
        );
        assert!(
            close(&m.to_body_frd([0.0, 0.0, 1.0]), &[0.0, 0.0, -1.0]),
            "up is -down"
        );
        // An IMU at rest reads +g up in FLU: ours reads -g down.
        assert!(close(&m.to_body_frd([0.0, 0.0, 9.81]), &[0.0, 0.0, -9.81]));
        // A yaw rate to the left (counter-clockwise, FLU +z) is a negative FRD yaw rate.
        assert!(close(&m.to_body_frd([0.0, 0.0, 0.5]), &[0.0, 0.0, -0.5]));
    }

    #[test]
    fn a_mount_turns_the_sensor_into_the_body() {
        // A scanner mounted backwards: its forward is the body's back.
        let back = Mount::from_rpy_deg([0.0, 0.0, 180.0]);
        assert!(close(&back.to_body_frd([1.0, 0.0, 0.0]), &[-1.0, 0.0, 0.0]));
        // Beams: ROS's +90 degrees (left) is our -90 (counter-clockwise); backwards it is right.
        let up = Mount::default();
        assert!(
            (up.bearing_rad(std::f64::consts::FRAC_PI_2) + std::f64::consts::FRAC_PI_2).abs()
                < 1e-6
        );
        assert!(
            (back.bearing_rad(std::f64::consts::FRAC_PI_2) - std::f64::consts::FRAC_PI_2).abs()
                < 1e-6
        );
        // Mounted upside down (roll 180): its left is the body's right, so bearings keep sign.
        let flipped = Mount::from_rpy_deg([180.0, 0.0, 0.0]);
        assert!((flipped.bearing_rad(0.3) - 0.3).abs() < 1e-6);
    }

    #[test]
    fn map_positions_and_attitudes_in_ned() {
        // ENU: east is our +E, north our +N, up our -D.
        assert!(close(
            &position_ned(MapFrame::Enu, [1.0, 2.0, 3.0]),
            &[2.0, 1.0, -3.0]
        ));
        // NWU: x is north, y west.
        assert!(close(
            &position_ned(MapFrame::Nwu, [1.0, 2.0, 3.0]),
            &[1.0, -2.0, -3.0]
        ));
        // A body level and facing east in ENU (identity): yaw 90 degrees in NED.
        let q = attitude_ned_from_frd(MapFrame::Enu, [0.0, 0.0, 0.0, 1.0]).expect("unit");
        let yaw =
            (2.0 * (q[0] * q[3] + q[1] * q[2])).atan2(1.0 - 2.0 * (q[2] * q[2] + q[3] * q[3]));
        assert!((yaw - std::f32::consts::FRAC_PI_2).abs() < 1e-5, "{q:?}");
        // Level and facing map x in NWU: yaw 0, the identity.
        let q = attitude_ned_from_frd(MapFrame::Nwu, [0.0, 0.0, 0.0, 1.0]).expect("unit");
        assert!(close(&q, &[1.0, 0.0, 0.0, 0.0]), "{q:?}");
        // Turned 30 degrees left (counter-clockwise) in NWU: yaw -30 degrees.
        let h = 30f64.to_radians() / 2.0;
        let q = attitude_ned_from_frd(MapFrame::Nwu, [0.0, 0.0, h.sin(), h.cos()]).expect("unit");
        let yaw =
            (2.0 * (q[0] * q[3] + q[1] * q[2])).atan2(1.0 - 2.0 * (q[2] * q[2] + q[3] * q[3]));
        assert!((yaw + 30f32.to_radians()).abs() < 1e-5, "{q:?}");
        assert!(attitude_ned_from_frd(MapFrame::Enu, [0.0; 4]).is_none());
        assert!(attitude_ned_from_frd(MapFrame::Enu, [f64::NAN, 0.0, 0.0, 1.0]).is_none());
    }

    #[test]
    fn ours_back_to_the_map_frame() {
        for m in [MapFrame::Enu, MapFrame::Nwu] {
            let p = [1.5f32, -2.0, -1.2];
            let back = position_ned(m, position_map(m, p));
            assert!(close(&back, &p), "{m:?}");
            let att = [0.9f32, 0.1, -0.2, 0.37];
            let n = att.iter().map(|v| v * v).sum::<f32>().sqrt();
            let att = att.map(|v| v / n);
            let back = attitude_ned_from_frd(m, attitude_map_from_flu(m, att)).expect("unit");
            assert!(close(&back, &att), "{m:?}: {back:?} {att:?}");
            let q = heading_map(m, 0.7);
            let a = attitude_ned_from_frd(m, q).expect("unit");
            let yaw =
                (2.0 * (a[0] * a[3] + a[1] * a[2])).atan2(1.0 - 2.0 * (a[2] * a[2] + a[3] * a[3]));
            assert!((yaw - 0.7).abs() < 1e-5, "{m:?} {a:?}");
        }
    }
}
