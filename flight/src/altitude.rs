//! Altitude that does not drift (REFERENCE.md section 6): downward-depth altimetry fused with
//! IMU vertical acceleration, with floor-change detection.
//!
//! - [`downward_altimetry`]: the median of five region medians (the centre and the centre of
//!   each quadrant) of the downward depth image.
//! - [`AltitudeFilter`]: a second-order complementary filter on height above the floor, driven
//!   by the IMU between depth readings. When the rate implied by two consecutive depth readings
//!   disagrees with the filter's vertical velocity by more than a threshold, the floor may have
//!   moved (a step onto or off a platform). The next reading decides: if it stays at the new
//!   level, the floor offset takes the jump and the altitude stays continuous; if it returns,
//!   the reading was an outlier and is dropped. Altitude = floor offset + height above the
//!   floor.
//!
//! Limits, on purpose: a floor that changes slowly (a ramp) is not a step; the filter follows
//! it as a change of altitude.

use perception::samples::DepthImage;
use serde::Deserialize;

/// Half-size of each altimetry region, pixels (regions are `(2r+1)^2`).
const REGION_HALF: usize = 2;

/// The medians of the five altimetry regions of a downward depth image, metres (the centre and
/// the centre of each quadrant; regions without a valid pixel are left out).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FloorRegions {
    medians_m: [f32; 5],
    count: usize,
}

impl FloorRegions {
    /// Region medians of `d`; `None` when fewer than three regions have a valid pixel.
    pub fn of(d: &DepthImage) -> Option<Self> {
        let (w, h) = (d.width as usize, d.height as usize);
        let px = d.pixels();
        if px.len() != w * h || w < 4 || h < 4 {
            return None;
        }
        let centres = [
            (w / 2, h / 2),
            (w / 4, h / 4),
            (3 * w / 4, h / 4),
            (w / 4, 3 * h / 4),
            (3 * w / 4, 3 * h / 4),
        ];
        let mut medians = [0u16; 5];
        let mut count = 0;
        for (cx, cy) in centres {
            let mut vals = [0u16; (2 * REGION_HALF + 1) * (2 * REGION_HALF + 1)];
            let mut n = 0;
            for y in cy.saturating_sub(REGION_HALF)..(cy + REGION_HALF + 1).min(h) {
                for x in cx.saturating_sub(REGION_HALF)..(cx + REGION_HALF + 1).min(w) {
                    let v = px[y * w + x];
                    if v > 0 {
                        vals[n] = v;
                        n += 1;
                    }
                }
            }
            if n > 0 {
                vals[..n].sort_unstable();
                medians[count] = vals[n / 2];
                count += 1;
            }
        }
        if count < 3 {
            return None;
        }
        medians[..count].sort_unstable();
        let mut medians_m = [0.0; 5];
        for (m, v) in medians_m.iter_mut().zip(&medians[..count]) {
            *m = f32::from(*v) / 1000.0;
        }
        Some(Self { medians_m, count })
    }

    /// The median of the region medians: the height below the camera, metres.
    pub fn height_m(&self) -> f32 {
        self.medians_m[self.count / 2]
    }

    /// Whether at least three regions lie within `tol_m` of the median: a floor most of the
    /// view agrees on, rather than an edge whose median is one region's reading.
    pub fn agreed(&self, tol_m: f32) -> bool {
        let m = self.height_m();
        self.medians_m[..self.count]
            .iter()
            .filter(|&&v| (v - m).abs() <= tol_m)
            .count()
            >= 3
    }

    /// Largest minus smallest region median, metres: a ledge under the vehicle when large.
    /// Single wild pixels and walls at the edge of the view do not reach it.
    pub fn spread_m(&self) -> f32 {
        self.medians_m[self.count - 1] - self.medians_m[0]
    }
}

/// The height below the camera, metres: median of the five region medians; `None` when fewer
/// than three regions have a valid pixel.
pub fn downward_altimetry(d: &DepthImage) -> Option<f32> {
    FloorRegions::of(d).map(|r| r.height_m())
}

/// Gains and thresholds of the altitude filter (the config file's `[altitude]`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AltitudeConfig {
    /// Height correction gain per depth reading (0..1].
    pub k_height: f32,
    /// Velocity correction gain per depth reading, applied to residual / dt (0..1].
    pub k_velocity: f32,
    /// Disagreement between depth rate and filter velocity that means a floor change, m/s.
    pub floor_step_rate_m_s: f32,
    /// A floor change is confirmed when the next reading is within this of the new level, m.
    pub floor_confirm_m: f32,
    /// Height of the downward camera above the body origin (the feet), metres.
    pub camera_mount_up_m: f32,
    /// Without a depth reading for this long the estimate falls back to SLAM z, seconds.
    pub depth_timeout_s: f32,
}

impl Default for AltitudeConfig {
    fn default() -> Self {
        Self {
            k_height: 0.3,
            k_velocity: 0.03,
            floor_step_rate_m_s: 2.0,
            floor_confirm_m: 0.15,
            camera_mount_up_m: 0.2,
            depth_timeout_s: 0.5,
        }
    }
}

/// Longest reading interval the step test scales with, seconds.
const STEP_WINDOW_S: f32 = 0.1;
/// After a gap of a second or more, a height change larger than this is a floor change, m.
const LONG_GAP_STEP_M: f32 = 0.3;

/// A suspected floor step, waiting for the next reading.
#[derive(Debug, Clone, Copy)]
struct Pending {
    /// Size of the step, metres up (the floor rose by this much).
    step_up_m: f32,
}

/// Height above the floor and floor offset, fused from depth and IMU.
#[derive(Debug, Clone)]
pub struct AltitudeFilter {
    config: AltitudeConfig,
    height_m: f32,
    vel_up_m_s: f32,
    floor_up_m: f32,
    last_meas: Option<(u64, f32)>,
    pending: Option<Pending>,
    floor_changes: u32,
}

impl AltitudeFilter {
    /// A filter whose floor starts at `floor_up_m` (the surface under the take-off point).
    pub fn new(config: AltitudeConfig, floor_up_m: f32) -> Self {
        Self {
            config,
            height_m: 0.0,
            vel_up_m_s: 0.0,
            floor_up_m,
            last_meas: None,
            pending: None,
            floor_changes: 0,
        }
    }

    /// Propagates with the IMU's vertical acceleration (up positive, gravity removed), `dt_s`
    /// after the previous call.
    pub fn on_imu(&mut self, accel_up_m_s2: f32, dt_s: f32) {
        if !(dt_s > 0.0 && dt_s < 0.5 && accel_up_m_s2.is_finite()) {
            return;
        }
        self.height_m += self.vel_up_m_s * dt_s + 0.5 * accel_up_m_s2 * dt_s * dt_s;
        self.vel_up_m_s += accel_up_m_s2 * dt_s;
    }

    /// Takes a depth altimetry reading (height above the surface below) at `t_ns`.
    pub fn on_height(&mut self, t_ns: u64, height_m: f32) {
        if !height_m.is_finite() || height_m < 0.0 {
            return;
        }
        let Some((t_prev, h_prev)) = self.last_meas else {
            self.height_m = height_m;
            self.last_meas = Some((t_ns, height_m));
            return;
        };
        let dt = t_ns.saturating_sub(t_prev) as f32 * 1e-9;
        if dt <= 1e-4 {
            return; // a repeated or out-of-order stamp: nothing new
        }
        self.last_meas = Some((t_ns, height_m));
        if dt >= 1.0 {
            // After a long gap nothing links the readings. The IMU carried the altitude
            // through it; a large difference is a floor crossed meanwhile, not a jump.
            let step = self.height_m - height_m;
            if step.abs() > LONG_GAP_STEP_M {
                self.floor_up_m += step;
                self.floor_changes += 1;
            }
            self.height_m = height_m;
            self.pending = None;
            return;
        }
        if let Some(p) = self.pending.take() {
            if (height_m - (self.height_m - p.step_up_m)).abs() < self.config.floor_confirm_m {
                // Still at the new level: the floor did move. Keep the altitude, move the floor.
                // The step is sized against the filter's prediction, which is smoother than the
                // reading before the step.
                let step = self.height_m - height_m;
                self.floor_up_m += step;
                self.height_m = height_m;
                self.floor_changes += 1;
                return;
            }
            // Otherwise the reading before was an outlier, dropped; this one is judged alone.
        } else {
            // The rate test, on a window of at most 0.1 s: readings further apart (a short
            // dropout) must not let a step pass as a fast climb.
            let depth_rate = (height_m - h_prev) / dt;
            let window = dt.min(STEP_WINDOW_S);
            if (depth_rate - self.vel_up_m_s).abs() * dt > self.config.floor_step_rate_m_s * window
            {
                // What the vehicle's own motion does not explain is the floor's step.
                let expected = h_prev + self.vel_up_m_s * dt;
                self.pending = Some(Pending {
                    step_up_m: expected - height_m,
                });
                return;
            }
        }
        let e = height_m - self.height_m;
        if e.abs()
            > 2.0 * self.config.floor_confirm_m.max(0.05) + self.config.floor_step_rate_m_s * dt
        {
            // Far from the estimate but not a step between readings (e.g. the first reading
            // after an outlier at the other level): start a new suspicion from here.
            self.pending = Some(Pending { step_up_m: -e });
            return;
        }
        self.height_m += self.config.k_height * e;
        self.vel_up_m_s += self.config.k_velocity * e / dt;
    }

    /// Starts again from a reading `height_m` at `t_ns` with the altitude at `altitude_up_m`
    /// (after the readings stopped for longer than the depth timeout, the altitude another
    /// source carried): what the IMU alone integrated meanwhile is dropped, and a floor that
    /// moved by more than [`LONG_GAP_STEP_M`] counts as a floor change.
    pub fn restart(&mut self, t_ns: u64, height_m: f32, altitude_up_m: f32) {
        if !(height_m.is_finite() && height_m >= 0.0 && altitude_up_m.is_finite()) {
            return;
        }
        let floor = altitude_up_m - height_m;
        if (floor - self.floor_up_m).abs() > LONG_GAP_STEP_M {
            self.floor_changes += 1;
        }
        self.floor_up_m = floor;
        self.height_m = height_m;
        self.vel_up_m_s = 0.0;
        self.last_meas = Some((t_ns, height_m));
        self.pending = None;
    }

    /// Moves the floor offset, as long as no floor change has been detected: the seed from SLAM
    /// z is refined while the vehicle still stands where it started.
    pub fn reseed_floor(&mut self, floor_up_m: f32) {
        if self.floor_changes == 0 && floor_up_m.is_finite() {
            self.floor_up_m = floor_up_m;
        }
    }

    /// Altitude above the map's zero, metres up.
    pub fn altitude_up_m(&self) -> f32 {
        self.floor_up_m + self.height_m
    }

    /// Height above the surface below, metres.
    pub fn height_above_floor_m(&self) -> f32 {
        self.height_m
    }

    /// Vertical velocity, m/s up.
    pub fn vel_up_m_s(&self) -> f32 {
        self.vel_up_m_s
    }

    /// Floor changes detected so far.
    pub fn floor_changes(&self) -> u32 {
        self.floor_changes
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic noise in [-1, 1).
    fn noise(i: u64) -> f32 {
        let x = i
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        ((x >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }

    fn image(height_m: f32, seed: u64) -> DepthImage {
        let mut d = DepthImage {
            width: 32,
            height: 24,
            fx: 27.0,
            fy: 28.0,
            cx: 15.5,
            cy: 11.5,
            ..DepthImage::default()
        };
        for i in 0..(32 * 24) {
            let r = noise(seed * 1000 + i as u64);
            d.depth_mm[i] = if r > 0.96 {
                0 // invalid
            } else if r < -0.98 {
                200 // outlier
            } else {
                ((height_m + 0.01 * r) * 1000.0) as u16
            };
        }
        d
    }

    #[test]
    fn altimetry_is_robust_to_zeros_and_outliers() {
        for seed in 0..20 {
            let h = downward_altimetry(&image(1.5, seed)).expect("height");
            assert!((h - 1.5).abs() < 0.02, "{h}");
        }
        let empty = DepthImage {
            width: 32,
            height: 24,
            ..DepthImage::default()
        };
        assert_eq!(downward_altimetry(&empty), None);
    }

    /// Flies a synthetic profile: IMU at 200 Hz, depth at 30 Hz (or none while `dropout`).
    fn fly(
        f: &mut AltitudeFilter,
        seconds: f32,
        alt_up: impl Fn(f32) -> f32,
        floor_up: impl Fn(f32) -> f32,
        dropout: impl Fn(f32) -> bool,
    ) -> f32 {
        let dt = 0.005;
        let steps = (seconds / dt) as u64;
        let mut worst = 0.0f32;
        for i in 0..steps {
            let t = i as f32 * dt;
            // Finite-difference acceleration of the true profile, plus bias and noise.
            let a = (alt_up(t + dt) - 2.0 * alt_up(t) + alt_up(t - dt)) / (dt * dt);
            f.on_imu(a + 0.03 + 0.05 * noise(i), dt);
            if i % 7 == 0 && !dropout(t) {
                let h = alt_up(t) - floor_up(t) + 0.005 * noise(i + 99);
                f.on_height((t * 1e9) as u64, h);
            }
            if t > 1.0 {
                worst = worst.max((f.altitude_up_m() - alt_up(t)).abs());
            }
        }
        worst
    }

    #[test]
    fn level_flight_over_a_floor_step_keeps_altitude() {
        let mut f = AltitudeFilter::new(AltitudeConfig::default(), 0.0);
        // Level at 1.9 m; a 1 m platform under the vehicle from 4 s to 8 s.
        let floor = |t: f32| if (4.0..8.0).contains(&t) { 1.0 } else { 0.0 };
        let worst = fly(&mut f, 12.0, |_| 1.9, floor, |_| false);
        assert!(worst < 0.05, "max error {worst}");
        assert_eq!(f.floor_changes(), 2, "onto and off the platform");
    }

    #[test]
    fn a_few_centimetres_of_reading_error_do_not_set_the_vehicle_sinking() {
        // Hovering still at 1.9 m; three readings drifting 6 cm low (a region straddling a
        // beam's edge, as the falsifier met it; slow enough to pass for a descent), then none
        // for 0.3 s (refused): the IMU carries on whatever velocity they left. At a velocity
        // gain of 0.1 they left 0.2 m/s of sinking, and the altitude fell 0.1 m meanwhile.
        let mut f = AltitudeFilter::new(AltitudeConfig::default(), 0.0);
        fly(&mut f, 3.0, |_| 1.9, |_| 0.0, |_| false);
        let t0 = 3_050_000_000u64;
        for (k, h) in [1.88, 1.86, 1.84].into_iter().enumerate() {
            f.on_height(t0 + k as u64 * 33_000_000, h);
        }
        for _ in 0..60 {
            f.on_imu(0.0, 0.005);
        }
        assert_eq!(f.floor_changes(), 0);
        assert!(f.vel_up_m_s().abs() < 0.12, "{}", f.vel_up_m_s());
        assert!(
            (f.altitude_up_m() - 1.9).abs() < 0.07,
            "{}",
            f.altitude_up_m()
        );
    }

    #[test]
    fn climbing_and_descending_is_not_a_floor_change() {
        let mut f = AltitudeFilter::new(AltitudeConfig::default(), 0.0);
        let profile = |t: f32| 1.0 + 0.3 * (t * 0.8).sin() * 2.0;
        let worst = fly(&mut f, 15.0, profile, |_| 0.0, |_| false);
        assert!(worst < 0.05, "max error {worst}");
        assert_eq!(f.floor_changes(), 0);
    }

    #[test]
    fn a_step_crossed_during_a_dropout_is_still_a_floor_change() {
        let mut f = AltitudeFilter::new(AltitudeConfig::default(), 0.0);
        // Level at 1.9 m; the platform from 4 s to 8 s. Depth drops out for 0.5 s over the
        // first edge and for 1.5 s over the second.
        let floor = |t: f32| if (4.0..8.0).contains(&t) { 1.0 } else { 0.0 };
        let dropout = |t: f32| (3.8..4.3).contains(&t) || (7.3..8.8).contains(&t);
        let worst = fly(&mut f, 12.0, |_| 1.9, floor, dropout);
        assert!(worst < 0.1, "max error {worst}");
        assert_eq!(f.floor_changes(), 2, "onto and off the platform");
    }

    #[test]
    fn a_repeated_stamp_is_ignored() {
        let mut f = AltitudeFilter::new(AltitudeConfig::default(), 0.0);
        f.on_height(1_000_000_000, 1.5);
        f.on_height(1_033_000_000, 1.5);
        f.on_height(1_033_000_000, 0.2); // same stamp, wild value
        assert!((f.altitude_up_m() - 1.5).abs() < 1e-3);
        assert_eq!(f.floor_changes(), 0);
    }

    #[test]
    fn depth_dropout_rides_on_the_imu() {
        let mut f = AltitudeFilter::new(AltitudeConfig::default(), 0.0);
        let worst = fly(
            &mut f,
            8.0,
            |t| 1.5 + 0.1 * t,
            |_| 0.0,
            |t| (3.0..4.0).contains(&t),
        );
        assert!(worst < 0.1, "max error {worst}");
        assert_eq!(f.floor_changes(), 0);
    }

    #[test]
    fn single_outlier_readings_are_dropped_not_floor_changes() {
        let mut f = AltitudeFilter::new(AltitudeConfig::default(), 0.0);
        let dt = 0.005;
        let mut worst = 0.0f32;
        for i in 0..2400u64 {
            let t = i as f32 * dt;
            f.on_imu(0.02 * noise(i), dt);
            if i % 7 == 0 {
                // Every 9th reading is wild: half of them short, half long.
                let k = i / 7;
                let h = match k % 9 {
                    4 => 0.3,
                    8 => 3.5,
                    _ => 1.4 + 0.005 * noise(i + 7),
                };
                f.on_height((t * 1e9) as u64, h);
            }
            if t > 1.0 {
                worst = worst.max((f.altitude_up_m() - 1.4).abs());
            }
        }
        assert_eq!(f.floor_changes(), 0);
        assert!(worst < 0.03, "max error {worst}");
    }

    #[test]
    fn a_step_is_found_even_with_an_outlier_right_after_it() {
        let mut f = AltitudeFilter::new(AltitudeConfig::default(), 0.0);
        let dt = 0.005;
        let mut readings = 0;
        for i in 0..1600u64 {
            let t = i as f32 * dt;
            f.on_imu(0.0, dt);
            if i % 7 == 0 {
                readings += 1;
                // Level at 1.9 m; a 1 m platform from reading 60; reading 61 is an outlier.
                let h = match readings {
                    61 => 0.2,
                    r if r >= 60 => 0.9,
                    _ => 1.9,
                };
                f.on_height((t * 1e9) as u64, h);
            }
        }
        assert_eq!(f.floor_changes(), 1);
        assert!(
            (f.altitude_up_m() - 1.9).abs() < 0.03,
            "{}",
            f.altitude_up_m()
        );
        assert!((f.height_above_floor_m() - 0.9).abs() < 0.03);
    }
}
