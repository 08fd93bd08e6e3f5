//! Horizontal velocity from the IMU's acceleration, held to the SLAM pose.
//!
//! The pose's finite difference, smoothed, was the velocity until 2026-12-25: 0.1 m/s of noise
//! (RMS, against the truth, in a falsifier trace) and 0.1 s of lag. The safety filter reads
//! both twice: its momentum term flies the velocity for its 1 s reaction time (0.1 m of
//! free distance per 0.1 m/s), and its push estimate is the velocity less a model of the
//! commands. So the acceleration is integrated at the IMU's rate, turned into NED by the
//! pose's attitude (roll and pitch included: a tilted airframe's accelerometer reads gravity
//! along its body axes), and a third-order observer holds position, velocity and the
//! accelerometer's bias to the pose: the pose corrects the drift, the IMU carries the motion
//! between poses without lag.
//!
//! Without IMU samples (a stalled stream) the same observer runs on the pose alone, as a
//! constant-velocity tracker. A pose that jumps by more than [`RELOCALISED_M`] from the
//! prediction (SLAM relocalised) moves the position there and leaves the velocity alone.

use perception::samples::{ImuSample, SlamPose};

/// The observer's bandwidth: its three poles, rad/s. Higher follows the pose's noise
/// (0.01-0.02 m at 30 Hz in the SITL), lower leaves an accelerometer bias (up to 0.05 m/s^2)
/// to show longer.
const OMEGA_RAD_S: f32 = 3.0;
/// A pose this far from the prediction is a relocalisation, not motion, metres.
pub const RELOCALISED_M: f32 = 0.5;
/// IMU steps longer than this are a gap, not one step, seconds.
const MAX_IMU_STEP_S: f32 = 0.1;
/// Poses further apart than this restart the observer, seconds.
const MAX_POSE_GAP_S: f32 = 0.5;
/// The largest bias estimate, m/s^2. An IMU mounted a few degrees off the body reads part of
/// gravity as a horizontal acceleration, which the bias takes up: 2 m/s^2 is 12 degrees
/// (`flight doctor` warns from 10, the loop refuses to arm from 25: crate::gravity). Beyond the
/// cap the excess would stay in the velocity, `1 / OMEGA_RAD_S` seconds' worth of it (0.4 m/s
/// for a mounting 10 degrees off under a cap of 0.5): a bias that reaches the cap turns the
/// IMU out of the velocity for the rest of the run, which goes on on the pose alone.
const MAX_BIAS_M_S2: f32 = 2.0;

/// The observer, north and east (a plain struct: no clock, no I/O).
#[derive(Debug, Clone, Default)]
pub struct VelocityObserver {
    /// Position, velocity and accelerometer bias, north and east; at `t_ns`.
    pos_m: [f32; 2],
    vel_m_s: [f32; 2],
    bias_m_s2: [f32; 2],
    t_ns: u64,
    /// The last pose's attitude (NED from body), for the IMU's samples until the next.
    q: Option<[f32; 4]>,
    /// Whether a pose has started the observer, and when the last came.
    last_pose_ns: Option<u64>,
    /// The IMU's acceleration disagreed with the pose beyond any mounting error (the bias
    /// reached its cap): the pose alone from then on.
    imu_rejected: bool,
    /// An IMU sample carried the state since the last pose.
    imu_since_pose: bool,
}

impl VelocityObserver {
    /// The velocity, north and east, m/s.
    pub fn vel_ne_m_s(&self) -> [f32; 2] {
        self.vel_m_s
    }

    /// The attitude (NED from body, unit) of the last pose with a valid one.
    pub fn attitude(&self) -> Option<[f32; 4]> {
        self.q
    }

    /// The accelerometer's bias as estimated, north and east, m/s^2.
    pub fn bias_ne_m_s2(&self) -> [f32; 2] {
        self.bias_m_s2
    }

    /// Whether the IMU was turned out of the velocity (its acceleration disagreed with the
    /// pose by more than [`MAX_BIAS_M_S2`]).
    pub fn imu_rejected(&self) -> bool {
        self.imu_rejected
    }

    /// Takes an IMU sample: carries the state to its time on its acceleration.
    pub fn on_imu(&mut self, s: &ImuSample) {
        let (Some(q), Some(_), false) = (self.q, self.last_pose_ns, self.imu_rejected) else {
            return;
        };
        let f = s.accel_body_m_s2;
        if !f.iter().all(|x| x.is_finite()) || s.header.stamp_ns <= self.t_ns {
            return;
        }
        let dt = (s.header.stamp_ns - self.t_ns) as f32 * 1e-9;
        self.imu_since_pose = true;
        if dt > MAX_IMU_STEP_S {
            // A gap: carried on the velocity alone, as the pose would.
            self.coast_to(s.header.stamp_ns);
            return;
        }
        // Specific force into NED; gravity's reaction is vertical, so north and east are the
        // acceleration itself.
        let a = rotate(q, f);
        let axes = self.pos_m.iter_mut().zip(&mut self.vel_m_s);
        for ((p, v), (ak, b)) in axes.zip(a.iter().zip(&self.bias_m_s2)) {
            let acc = ak - b;
            *p += *v * dt + 0.5 * acc * dt * dt;
            *v += acc * dt;
        }
        self.t_ns = s.header.stamp_ns;
    }

    /// Takes a SLAM pose: corrects the state towards it.
    pub fn on_pose(&mut self, p: &SlamPose) {
        let t = p.header.stamp_ns;
        let finite = p.pos_ned_m.iter().all(|x| x.is_finite())
            && p.q_ned_from_body.iter().all(|x| x.is_finite());
        if !finite {
            return;
        }
        let q = normalised(p.q_ned_from_body);
        let restart = match self.last_pose_ns {
            None => true,
            Some(last) => t <= last || (t - last) as f32 * 1e-9 > MAX_POSE_GAP_S,
        };
        if restart {
            let carried = self.vel_m_s;
            *self = Self {
                pos_m: [p.pos_ned_m[0], p.pos_ned_m[1]],
                // A restart after a gap keeps the velocity it had: better than zero.
                vel_m_s: if self.last_pose_ns.is_some() {
                    carried
                } else {
                    [0.0; 2]
                },
                bias_m_s2: self.bias_m_s2,
                t_ns: t,
                q: q.or(self.q),
                last_pose_ns: Some(t),
                imu_rejected: self.imu_rejected,
                imu_since_pose: false,
            };
            return;
        }
        let dt_pose = (t - self.last_pose_ns.unwrap_or(t)) as f32 * 1e-9;
        // The state is the IMU's time. The pose is compared with it along the velocity, either
        // way (a pose's latency, or a driver's clock a little ahead); moved on to the pose's
        // time, a clock 10 ms ahead would drop 10 ms of every pose period's acceleration.
        // Only with no IMU sample since the last pose does the pose carry the state's time on.
        if !self.imu_since_pose && t > self.t_ns {
            self.coast_to(t);
        }
        self.imu_since_pose = false;
        let back_s = (self.t_ns as f64 - t as f64) as f32 * 1e-9;
        let (l1, l2, l3) = (
            3.0 * OMEGA_RAD_S,
            3.0 * OMEGA_RAD_S * OMEGA_RAD_S,
            OMEGA_RAD_S * OMEGA_RAD_S * OMEGA_RAD_S,
        );
        let r: [f32; 2] =
            std::array::from_fn(|k| p.pos_ned_m[k] - (self.pos_m[k] - self.vel_m_s[k] * back_s));
        if r[0].hypot(r[1]) > RELOCALISED_M {
            for (x, rk) in self.pos_m.iter_mut().zip(r) {
                *x += rk;
            }
        } else {
            // The discrete form of the continuous gains (poles at -OMEGA), over the pose's
            // period; each correction at most the whole residual.
            let k1 = (l1 * dt_pose).min(1.0);
            for (k, rk) in r.into_iter().enumerate() {
                self.pos_m[k] += k1 * rk;
                self.vel_m_s[k] += l2 * dt_pose * rk;
                if !self.imu_rejected {
                    let b = self.bias_m_s2[k] - l3 * dt_pose * rk;
                    if b.abs() >= MAX_BIAS_M_S2 {
                        self.imu_rejected = true;
                        self.bias_m_s2 = [0.0; 2];
                    } else {
                        self.bias_m_s2[k] = b;
                    }
                }
            }
        }
        self.q = q.or(self.q);
        self.last_pose_ns = Some(t);
    }

    /// Carries the state to `t_ns` on the velocity alone.
    fn coast_to(&mut self, t_ns: u64) {
        let dt = t_ns.saturating_sub(self.t_ns) as f32 * 1e-9;
        for k in 0..2 {
            self.pos_m[k] += self.vel_m_s[k] * dt;
        }
        self.t_ns = self.t_ns.max(t_ns);
    }
}

/// `q` (w, x, y, z) scaled to unit length; None where it has none.
fn normalised(q: [f32; 4]) -> Option<[f32; 4]> {
    let n = q.iter().map(|x| x * x).sum::<f32>().sqrt();
    (n > 1e-3).then(|| q.map(|x| x / n))
}

/// `v` rotated by the unit quaternion `q` (w, x, y, z).
pub(crate) fn rotate(q: [f32; 4], v: [f32; 3]) -> [f32; 3] {
    let [w, x, y, z] = q;
    // v + 2 w (u x v) + 2 u x (u x v), u = (x, y, z).
    let u = [x, y, z];
    let c = cross(u, v);
    let cc = cross(u, c);
    [
        v[0] + 2.0 * (w * c[0] + cc[0]),
        v[1] + 2.0 * (w * c[1] + cc[1]),
        v[2] + 2.0 * (w * c[2] + cc[2]),
    ]
}

fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use perception::samples::SampleHeader;

    /// Standard gravity, m/s^2.
    const GRAVITY_M_S2: f32 = 9.81;

    fn header(t_ns: u64) -> SampleHeader {
        SampleHeader {
            stamp_ns: t_ns,
            seq: 0,
        }
    }

    fn yaw_q(yaw: f32) -> [f32; 4] {
        [(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()]
    }

    /// Flies a vehicle north with acceleration `accel(t)` for `seconds`, facing `yaw`, with
    /// the pose at 30 Hz (noise `pos_noise_m`, stamped `pose_ahead_ns` off the IMU's clock)
    /// and the IMU at 200 Hz (bias `bias`, body);
    /// the largest velocity error after the first `settle_s`, and the old estimate's
    /// (finite difference smoothed by 0.3) for comparison.
    fn fly(
        accel: impl Fn(f32) -> f32,
        yaw: f32,
        bias: [f32; 3],
        pos_noise_m: f32,
        imu: bool,
        pose_ahead_ns: i64,
        seconds: f32,
    ) -> (f32, f32) {
        let mut o = VelocityObserver::default();
        let mut rng = world::rng::Rng::new(3);
        let (mut p, mut v) = (0.0f32, 0.0f32);
        let dt = 0.005;
        let (mut worst, mut worst_old) = (0.0f32, 0.0f32);
        let (mut old, mut last_pose): (f32, Option<(f32, f32)>) = (0.0, None);
        let q = yaw_q(yaw);
        let (s, c) = yaw.sin_cos();
        for i in 0..(seconds / dt) as u64 {
            let t = i as f32 * dt;
            let a = accel(t);
            v += a * dt;
            p += v * dt;
            let t_ns = 1 + i * 5_000_000;
            if imu {
                // North acceleration into the body frame of a vehicle yawed by `yaw`.
                let f = [c * a + bias[0], -s * a + bias[1], -GRAVITY_M_S2 + bias[2]];
                o.on_imu(&ImuSample {
                    header: header(t_ns),
                    accel_body_m_s2: f,
                    gyro_body_rad_s: [0.0; 3],
                });
            }
            if i % 7 == 0 {
                let meas = p + rng.gauss(f64::from(pos_noise_m)) as f32;
                o.on_pose(&SlamPose {
                    header: header((t_ns as i64 + pose_ahead_ns).max(1) as u64),
                    pos_ned_m: [meas, 0.0, -1.0],
                    q_ned_from_body: q,
                    quality: 1.0,
                });
                if let Some((tp, pp)) = last_pose {
                    old += 0.3 * ((meas - pp) / (t - tp) - old);
                }
                last_pose = Some((t, meas));
            }
            if t > 2.0 {
                worst = worst.max((o.vel_ne_m_s()[0] - v).abs());
                worst_old = worst_old.max((old - v).abs());
            }
        }
        (worst, worst_old)
    }

    /// Feeds `o` `steps` IMU samples reading `f` (200 Hz) and a pose at `pos(i)` with
    /// attitude `q` every seventh; `each` sees the observer after every sample.
    fn feed(
        o: &mut VelocityObserver,
        steps: u64,
        f: [f32; 3],
        q: [f32; 4],
        pos: impl Fn(u64) -> [f32; 3],
        mut each: impl FnMut(u64, &VelocityObserver),
    ) {
        for i in 0..steps {
            let t = 1 + i * 5_000_000;
            o.on_imu(&ImuSample {
                header: header(t),
                accel_body_m_s2: f,
                gyro_body_rad_s: [0.0; 3],
            });
            if i % 7 == 0 {
                o.on_pose(&SlamPose {
                    header: header(t),
                    pos_ned_m: pos(i),
                    q_ned_from_body: q,
                    quality: 1.0,
                });
            }
            each(i, o);
        }
    }

    #[test]
    fn the_imu_carries_an_acceleration_without_the_pose_s_lag_or_noise() {
        // Swinging at 1 m/s^2 with a period of 2 s, facing east-north-east, pose noise
        // 0.015 m: under a third of the old estimate's worst error.
        let swing = |t: f32| (std::f32::consts::PI * t).sin();
        let (worst, old) = fly(swing, 1.1, [0.0; 3], 0.015, true, 0, 10.0);
        assert!(worst < 0.1, "{worst}");
        assert!(worst < 0.3 * old, "{worst} against {old}");
        // The same with the pose's clock 10 ms ahead of the IMU's, or 30 ms behind it.
        for ahead in [10_000_000, -30_000_000] {
            let (w, _) = fly(swing, 1.1, [0.0; 3], 0.015, true, ahead, 10.0);
            assert!(w < 0.12, "{ahead}: {w}");
        }
    }

    #[test]
    fn an_accelerometer_bias_is_learned_and_a_tilted_airframe_reads_no_acceleration() {
        // A 0.05 m/s^2 bias on each axis: after 5 s the velocity is within 3 cm/s.
        let (worst, _) = fly(|_| 0.0, 0.4, [0.05, -0.05, 0.05], 0.0, true, 0, 12.0);
        assert!(worst < 0.05, "{worst}");
        let mut o = VelocityObserver::default();
        // Hovering pitched 10 degrees nose down: gravity's reaction along the tilted body
        // axes, no acceleration; the pose's attitude takes it out.
        let th = 10f32.to_radians();
        let q = [(th / 2.0).cos(), 0.0, -(th / 2.0).sin(), 0.0];
        let f = rotate([q[0], -q[1], -q[2], -q[3]], [0.0, 0.0, -GRAVITY_M_S2]);
        assert!(
            f[0].abs() > 1.0,
            "{f:?}: the body reads gravity on its x axis"
        );
        feed(&mut o, 600, f, q, |_| [0.0, 0.0, -1.0], |_, _| {});
        let [vn, ve] = o.vel_ne_m_s();
        assert!(vn.abs() < 0.01 && ve.abs() < 0.01, "{vn} {ve}");
    }

    #[test]
    fn an_imu_mounted_ten_degrees_off_is_taken_up_by_the_bias() {
        // Hovering level, the IMU's x axis tilted 10 degrees: it reads 1.7 m/s^2 forward.
        let th = 10f32.to_radians();
        let f = [GRAVITY_M_S2 * th.sin(), 0.0, -GRAVITY_M_S2 * th.cos()];
        let mut o = VelocityObserver::default();
        let mut worst_late = 0.0f32;
        let level = [1.0, 0.0, 0.0, 0.0];
        feed(
            &mut o,
            4000,
            f,
            level,
            |_| [0.0, 0.0, -1.0],
            |i, o| {
                if i > 2000 {
                    worst_late = worst_late.max(o.vel_ne_m_s()[0].abs());
                }
            },
        );
        assert!(worst_late < 0.02, "{worst_late}");
        assert!(
            (o.bias_ne_m_s2()[0] - f[0]).abs() < 0.05,
            "{:?}",
            o.bias_ne_m_s2()
        );
        assert!(!o.imu_rejected());
    }

    #[test]
    fn an_imu_in_its_own_mounting_is_turned_out_and_the_pose_alone_carries_the_velocity() {
        // The IMU's y axis up (a driver publishing in the IMU's frame): 9.81 m/s^2 sideways.
        // The vehicle moves north at 0.5 m/s.
        let mut o = VelocityObserver::default();
        let level = [1.0, 0.0, 0.0, 0.0];
        let north = |i: u64| [0.5 * i as f32 * 0.005, 0.0, -1.0];
        feed(
            &mut o,
            2000,
            [0.0, -GRAVITY_M_S2, 0.0],
            level,
            north,
            |_, _| {},
        );
        assert!(o.imu_rejected());
        let [vn, ve] = o.vel_ne_m_s();
        assert!((vn - 0.5).abs() < 0.02 && ve.abs() < 0.02, "{vn} {ve}");
    }

    #[test]
    fn without_the_imu_the_pose_alone_tracks_a_steady_speed() {
        // 0.5 m/s^2 for 1 s, then 0.5 m/s steady: the observer on the pose alone ends
        // within 2 cm/s of it.
        let (worst, _) = fly(
            |t| if t < 1.0 { 0.5 } else { 0.0 },
            0.0,
            [0.0; 3],
            0.0,
            false,
            0,
            8.0,
        );
        assert!(worst < 0.02, "{worst}");
    }

    #[test]
    fn a_relocalisation_moves_the_position_and_not_the_velocity_and_bad_samples_change_nothing() {
        let mut o = VelocityObserver::default();
        let pose = |t: u64, n: f32| SlamPose {
            header: header(t),
            pos_ned_m: [n, 0.0, -1.0],
            q_ned_from_body: [1.0, 0.0, 0.0, 0.0],
            quality: 1.0,
        };
        for i in 0..60u64 {
            o.on_pose(&pose(1 + i * 33_000_000, 0.0));
        }
        // SLAM jumps 2 m.
        o.on_pose(&pose(1 + 60 * 33_000_000, 2.0));
        assert!(o.vel_ne_m_s()[0].abs() < 1e-3, "{:?}", o.vel_ne_m_s());
        o.on_pose(&pose(1 + 61 * 33_000_000, 2.0));
        assert!(o.vel_ne_m_s()[0].abs() < 1e-3, "{:?}", o.vel_ne_m_s());
        // Non-finite samples, a zero quaternion and an IMU sample from the past: nothing.
        let before = o.clone();
        let mut bad = pose(1 + 62 * 33_000_000, f32::NAN);
        o.on_pose(&bad);
        bad.pos_ned_m = [2.0, 0.0, -1.0];
        bad.q_ned_from_body = [0.0; 4];
        o.on_imu(&ImuSample {
            header: header(5),
            accel_body_m_s2: [f32::INFINITY, 0.0, 0.0],
            gyro_body_rad_s: [0.0; 3],
        });
        assert_eq!(o.vel_ne_m_s(), before.vel_ne_m_s());
        o.on_pose(&bad);
        assert!(o.vel_ne_m_s()[0].abs() < 1e-3, "{:?}", o.vel_ne_m_s());
    }
}
