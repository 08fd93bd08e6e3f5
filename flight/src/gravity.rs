//! The IMU's gravity against the body's down: whether its samples are in the body's frame.
//!
//! The estimator takes the body's z axis for the vertical and the gyro's z for the yaw rate
//! ([`crate::estimator`]), so an IMU whose samples are in its own mounting frame reads as a
//! vehicle falling at up to 1 g that never turns. A real recording had exactly that: a
//! driver publishing in the IMU's frame, its mounting only in a transform (README, "Real
//! sensors (ROS 2)"). At rest on the ground, or hovering, the mean specific force is
//! gravity's reaction: up, -z in FRD. `flight doctor` reports it; the control loop refuses to
//! arm on it ([`crate::decision`]).

use perception::samples::ImuSample;

/// Gravity this far from the body's down is a mounting the samples were not turned by (or
/// a vehicle standing on its side), degrees.
pub const OFF_FAIL_DEG: f64 = 25.0;
/// ... and this far, a vehicle not standing level or a mounting a few degrees off.
pub const OFF_WARN_DEG: f64 = 10.0;
/// Fewer samples than this say nothing.
pub const MIN_SAMPLES: u64 = 20;

/// The IMU's specific force summed over a watch (body FRD, m/s^2).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct GravityCheck {
    sum: [f64; 3],
    n: u64,
}

impl GravityCheck {
    /// Takes one sample in.
    pub fn take(&mut self, s: &ImuSample) {
        for (sum, a) in self.sum.iter_mut().zip(s.accel_body_m_s2) {
            *sum += f64::from(a);
        }
        self.n += 1;
    }

    /// Samples taken.
    pub fn samples(&self) -> u64 {
        self.n
    }

    /// The mean specific force, m/s^2 (FRD); None below [`MIN_SAMPLES`].
    pub fn mean_m_s2(&self) -> Option<[f64; 3]> {
        (self.n >= MIN_SAMPLES).then(|| self.sum.map(|x| x / self.n as f64))
    }

    /// The mean's angle from the body's up reaction (-z in FRD), degrees, and its size,
    /// m/s^2; None below [`MIN_SAMPLES`].
    pub fn off_deg_and_g(&self) -> Option<(f64, f64)> {
        let m = self.mean_m_s2()?;
        let g = (m[0] * m[0] + m[1] * m[1] + m[2] * m[2]).sqrt();
        let off = if g > 1e-3 {
            (-m[2] / g).clamp(-1.0, 1.0).acos().to_degrees()
        } else {
            180.0
        };
        Some((off, g))
    }

    /// Whether the samples are plainly not in the body's frame (more than [`OFF_FAIL_DEG`]).
    pub fn mounting_wrong(&self) -> bool {
        self.off_deg_and_g()
            .is_some_and(|(off, _)| off > OFF_FAIL_DEG)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check(accel: [f32; 3], n: usize) -> GravityCheck {
        let mut c = GravityCheck::default();
        for _ in 0..n {
            c.take(&ImuSample {
                accel_body_m_s2: accel,
                ..ImuSample::default()
            });
        }
        c
    }

    #[test]
    fn level_tilted_sideways_and_upside_down() {
        let (off, g) = check([0.0, 0.0, -9.81], 50)
            .off_deg_and_g()
            .expect("enough");
        assert!(off < 1e-6 && (g - 9.81).abs() < 1e-6);
        assert!(!check([0.0, 0.0, -9.81], 50).mounting_wrong());
        // The real recording's IMU: its y axis up.
        assert!(check([0.86, -9.62, 0.01], 50).mounting_wrong());
        assert!(check([0.0, 0.0, 9.81], 50).mounting_wrong());
        let t = 15f32.to_radians();
        let c = check([9.81 * t.sin(), 0.0, -9.81 * t.cos()], 50);
        let (off, _) = c.off_deg_and_g().expect("enough");
        assert!((off - 15.0).abs() < 0.01 && !c.mounting_wrong(), "{off}");
        assert_eq!(check([0.0, 9.81, 0.0], 5).off_deg_and_g(), None);
        assert!(!check([0.0, 9.81, 0.0], 5).mounting_wrong());
    }
}
