//! What the stand-in autopilot believes: its position and velocity estimate, off from the truth
//! the way PX4 SIH's EKF2 is (issue 32, docs/px4.md "The stand-in's estimate").
//!
//! PX4 flies on its estimate, not on the truth, and clients only ever see the estimate. Two
//! errors of PX4 SIH's GNSS EKF2 show to a client (`scripts/px4_conformance.sh`):
//!
//! - its velocity estimate is off by 0.2-0.4 m/s, and its velocity loop closes on that
//!   estimate, so the true velocity misses the command while the reported one meets it. Here
//!   that is the vehicle model's tracking error ([`crate::vehicle::VehicleParams::hold_noise_m_s`]):
//!   the reported velocity is the truth less that error, so the two stay one error, not two;
//! - its position estimate wanders from the truth by some tenths of a metre over tens of
//!   seconds (GNSS corrections), and it holds the estimate, not the truth, where asked. Here a
//!   Gauss-Markov offset per axis, plus white noise on each report.
//!
//! The errors move only while airborne: on the pad PX4's estimate sits where it booted.

use crate::vehicle::VehicleState;
use nalgebra::Vector3;

/// How far the estimate is off the truth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EstimateParams {
    /// Position offset, north and east, m (1 sigma of a Gauss-Markov process).
    pub pos_sigma_xy_m: f64,
    /// Position offset, down, m (1 sigma).
    pub pos_sigma_z_m: f64,
    /// Correlation time of the position offset, seconds.
    pub pos_tau_s: f64,
    /// White noise on each reported position, m (1 sigma per axis).
    pub noise_m: f64,
    /// Seed of both.
    pub seed: u64,
}

/// The velocity-tracking error that goes with [`EstimateParams::PX4_SIH`], m/s (1 sigma):
/// with it (and the position offset) MAVSDK's offboard square leaves the stand-in's corners
/// as far off by the estimate as PX4 SIH's (largest corner of a run, median of five: 0.57
/// against 0.54 m); at 0.25 the distance moved in 2 s at 1 m/s spread past PX4's bound
/// (docs/px4.md, "The stand-in's estimate").
pub const PX4_SIH_TRACKING_M_S: f64 = 0.16;

impl EstimateParams {
    /// The position is the truth; the velocity is the truth less the vehicle model's tracking
    /// error (what the velocity loop met), which is none unless a tracking error is drawn.
    pub const EXACT: Self = Self {
        pos_sigma_xy_m: 0.0,
        pos_sigma_z_m: 0.0,
        pos_tau_s: 20.0,
        noise_m: 0.0,
        seed: 1,
    };

    /// As PX4 v1.16 SIH's EKF2 with its simulated GNSS: the estimate and the truth drift
    /// 0.1-0.6 m apart within the first 2 m leg of a square and 0.6-2.1 m over four (corner
    /// errors by the estimate against those by the truth, the ground station's and MAVSDK's
    /// squares in docs/px4.md); in height the truth ran 0.3-1.4 m under the estimate.
    pub const PX4_SIH: Self = Self {
        pos_sigma_xy_m: 0.6,
        pos_sigma_z_m: 0.4,
        pos_tau_s: 20.0,
        noise_m: 0.02,
        seed: 1,
    };

    /// True when the position reported is always the truth.
    pub fn is_exact(&self) -> bool {
        self.pos_sigma_xy_m <= 0.0 && self.pos_sigma_z_m <= 0.0 && self.noise_m <= 0.0
    }
}

impl Default for EstimateParams {
    /// Exact: the lockstep simulation (training, the falsifier, the tests) flies on the truth
    /// unless asked otherwise; the stand-in binary turns [`EstimateParams::PX4_SIH`] on.
    fn default() -> Self {
        Self::EXACT
    }
}

/// The estimate's error now, and what it reports.
#[derive(Debug, Clone)]
pub struct Estimate {
    params: EstimateParams,
    offset_ned_m: Vector3<f64>,
    rng: world::rng::Rng,
    believed: VehicleState,
}

impl Estimate {
    /// An estimate that starts at the truth.
    pub fn new(params: EstimateParams, truth: &VehicleState) -> Self {
        Self {
            params,
            offset_ned_m: Vector3::zeros(),
            rng: world::rng::Rng::new(params.seed ^ 0xE5_71A7E),
            believed: truth.clone(),
        }
    }

    /// The settings in use.
    pub fn params(&self) -> &EstimateParams {
        &self.params
    }

    /// What the autopilot believes now: position, velocity, heading and ground contact.
    pub fn believed(&self) -> &VehicleState {
        &self.believed
    }

    /// The estimate's position minus the truth's now (without the white noise), m.
    pub fn offset_ned_m(&self) -> Vector3<f64> {
        self.offset_ned_m
    }

    /// Moves the errors on by `dt_s` and takes the new truth in. `tracking_error_m_s` is the
    /// vehicle model's velocity error now (north, east): the true velocity is the demand plus
    /// it, so the estimate, which the demand was met on, reads the truth less it.
    pub fn update(&mut self, truth: &VehicleState, tracking_error_m_s: [f64; 2], dt_s: f64) {
        let p = &self.params;
        if !truth.on_ground && !p.is_exact() {
            let sigma = [p.pos_sigma_xy_m, p.pos_sigma_xy_m, p.pos_sigma_z_m];
            for (e, s) in self.offset_ned_m.iter_mut().zip(sigma) {
                *e = self.rng.gauss_markov(*e, s, p.pos_tau_s, dt_s);
            }
        }
        let b = &mut self.believed;
        b.clone_from(truth);
        b.pos_ned_m += self.offset_ned_m;
        if p.noise_m > 0.0 && !truth.on_ground {
            for x in b.pos_ned_m.iter_mut() {
                *x += self.rng.gauss(p.noise_m);
            }
        }
        if !truth.on_ground {
            // On the ground nothing moves, and the estimate says so.
            b.vel_ned_m_s.x -= tracking_error_m_s[0];
            b.vel_ned_m_s.y -= tracking_error_m_s[1];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn airborne() -> VehicleState {
        VehicleState {
            pos_ned_m: Vector3::new(1.0, 2.0, -1.5),
            vel_ned_m_s: Vector3::new(0.5, 0.0, 0.0),
            accel_ned_m_s2: Vector3::zeros(),
            yaw_rad: 0.3,
            yaw_rate_rad_s: 0.0,
            on_ground: false,
        }
    }

    #[test]
    fn exact_reports_the_truth_less_the_tracking_error() {
        let truth = airborne();
        let mut e = Estimate::new(EstimateParams::EXACT, &truth);
        for _ in 0..1000 {
            e.update(&truth, [0.2, -0.1], 0.0025);
        }
        let b = e.believed();
        assert_eq!(b.pos_ned_m, truth.pos_ned_m);
        assert!((b.vel_ned_m_s.x - 0.3).abs() < 1e-12 && (b.vel_ned_m_s.y - 0.1).abs() < 1e-12);
    }

    #[test]
    fn px4_sih_wanders_by_its_sigma_and_not_on_the_pad() {
        let mut truth = airborne();
        truth.on_ground = true;
        let mut e = Estimate::new(EstimateParams::PX4_SIH, &truth);
        for _ in 0..4000 {
            e.update(&truth, [0.0; 2], 0.0025);
        }
        assert_eq!(e.believed().pos_ned_m, truth.pos_ned_m, "still on the pad");
        e.update(&truth, [0.2, 0.1], 0.0025);
        assert_eq!(
            e.believed().vel_ned_m_s,
            truth.vel_ned_m_s,
            "at rest on the pad"
        );
        truth.on_ground = false;
        // 40 correlation times of 2.5 ms steps: the offsets' spread is the sigma asked for.
        let (mut sum2, mut n) = (Vector3::zeros(), 0.0);
        for i in 0..320_000 {
            e.update(&truth, [0.0; 2], 0.0025);
            if i % 400 == 0 {
                sum2 += e.offset_ned_m().component_mul(&e.offset_ned_m());
                n += 1.0;
            }
        }
        let rms = (sum2 / n).map(f64::sqrt);
        for (got, want) in rms.iter().zip([0.6, 0.6, 0.4]) {
            assert!((got / want - 1.0).abs() < 0.35, "rms {rms:?}");
        }
        let off = e.believed().pos_ned_m - truth.pos_ned_m - e.offset_ned_m();
        assert!(off.norm() < 0.1, "white noise {off:?}");
    }

    #[test]
    fn the_same_seed_wanders_the_same_way() {
        let truth = airborne();
        let run = |seed| {
            let mut e = Estimate::new(
                EstimateParams {
                    seed,
                    ..EstimateParams::PX4_SIH
                },
                &truth,
            );
            for _ in 0..2000 {
                e.update(&truth, [0.0; 2], 0.0025);
            }
            e.believed().pos_ned_m
        };
        assert_eq!(run(3), run(3));
        assert_ne!(run(3), run(4));
    }
}
