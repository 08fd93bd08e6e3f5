//! LiDAR-SLAM z drift (REFERENCE.md section 6): the simulated SLAM pose stays accurate in x, y
//! and heading, but its z wanders where the geometry gives scan matching nothing to hold on to
//! vertically.
//!
//! The model, per metre travelled horizontally:
//!
//! ```text
//! dz = c * (rate_m_per_m * sign * ds + walk_m_per_sqrt_m * sqrt(ds) * N(0, 1))
//!      + base_walk_m_per_sqrt_m * sqrt(ds) * N(0, 1)
//! ```
//!
//! `c` in 0..1 is the corridor factor of the vehicle's position (below): 1 in a long narrow
//! corridor, 0 in a room or hall. `sign` is drawn once per run from the seed, since a drifting
//! SLAM tends to drift one way. The error is kept (no loop closure corrects it), so it grows
//! over a flight that keeps returning to corridors. Drift follows distance, not time: a vehicle
//! hovering in place does not drift.

use nalgebra::Vector3;
use world::raycast;
use world::rng::Rng;
use world::World;

/// Parameters of the z drift.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlamDriftConfig {
    /// Systematic drift in a full corridor, metres of z per metre travelled.
    pub rate_m_per_m: f64,
    /// Random walk in a full corridor, metres per square-root metre travelled.
    pub walk_m_per_sqrt_m: f64,
    /// Random walk everywhere, metres per square-root metre travelled.
    pub base_walk_m_per_sqrt_m: f64,
    /// Free width at or below which a passage counts as a full corridor, metres.
    pub corridor_width_m: f64,
    /// Free width at or above which a passage is not a corridor at all, metres.
    pub open_width_m: f64,
    /// Length / width ratio from which a passage counts as a full corridor.
    pub corridor_aspect: f64,
    /// How far along a line its width is also probed, metres.
    pub probe_m: f64,
}

impl Default for SlamDriftConfig {
    fn default() -> Self {
        Self {
            rate_m_per_m: 0.04,
            walk_m_per_sqrt_m: 0.01,
            base_walk_m_per_sqrt_m: 0.002,
            corridor_width_m: 2.2,
            open_width_m: 3.0,
            corridor_aspect: 4.0,
            probe_m: 1.0,
        }
    }
}

impl SlamDriftConfig {
    /// No drift at all (an ideal SLAM z).
    pub fn none() -> Self {
        Self {
            rate_m_per_m: 0.0,
            walk_m_per_sqrt_m: 0.0,
            base_walk_m_per_sqrt_m: 0.0,
            ..Self::default()
        }
    }
}

/// Directions sampled over a half turn (each gives a line through the point).
const DIRECTIONS: usize = 18;

/// How corridor-like the free space around `pos_ned_m` is, 0..1.
///
/// For each of 18 lines through the point (10 degrees apart), the free length `L` is the sum of
/// the ray lengths both ways. The width `W` is the free length across the line, taken at the
/// point and `probe_m` either way along the line, and the widest of the three counts: walls
/// that go on (a corridor) keep all three narrow, a single obstacle beside the vehicle does
/// not. A line scores `narrow(W) * long(L / W)`, each factor a ramp from 0 to 1: `narrow` from
/// `open_width_m` down to `corridor_width_m`, `long` from aspect `corridor_aspect / 2` up to
/// `corridor_aspect`. The factor is the best line's score.
pub fn corridor_factor(world: &World, pos_ned_m: &Vector3<f64>, cfg: &SlamDriftConfig) -> f64 {
    let ray = |from: &Vector3<f64>, dir: Vector3<f64>| {
        raycast(world, from, &dir).unwrap_or(50.0).min(50.0)
    };
    let ramp = |x: f64, lo: f64, hi: f64| ((x - lo) / (hi - lo).max(1e-9)).clamp(0.0, 1.0);
    let mut best = 0.0f64;
    for i in 0..DIRECTIONS {
        let a = std::f64::consts::PI * i as f64 / DIRECTIONS as f64;
        let along = Vector3::new(a.cos(), a.sin(), 0.0);
        let across = Vector3::new(-a.sin(), a.cos(), 0.0);
        let (fwd, back) = (ray(pos_ned_m, along), ray(pos_ned_m, -along));
        let length = fwd + back;
        let mut width = 0.0f64;
        // Probes stay 5 cm inside the free space so none starts in a wall.
        let reach = |r: f64| (r - 0.05).clamp(0.0, cfg.probe_m);
        for shift in [-reach(back), 0.0, reach(fwd)] {
            let p = pos_ned_m + along * shift;
            width = width.max(ray(&p, across) + ray(&p, -across));
        }
        let width = width.max(1e-3);
        let narrow = ramp(
            cfg.open_width_m - width,
            0.0,
            cfg.open_width_m - cfg.corridor_width_m,
        );
        let long = ramp(
            length / width,
            cfg.corridor_aspect / 2.0,
            cfg.corridor_aspect,
        );
        best = best.max(narrow * long);
    }
    best
}

/// The drift state of one run.
#[derive(Debug, Clone)]
pub struct SlamDrift {
    config: SlamDriftConfig,
    sign: f64,
    z_error_m: f64,
    last_pos: Option<Vector3<f64>>,
}

impl SlamDrift {
    /// A drift model whose direction is drawn from `rng`.
    pub fn new(config: SlamDriftConfig, rng: &mut Rng) -> Self {
        let sign = if rng.uniform(0.0, 1.0) < 0.5 {
            -1.0
        } else {
            1.0
        };
        Self {
            config,
            sign,
            z_error_m: 0.0,
            last_pos: None,
        }
    }

    /// Advances the drift to the vehicle's new position; returns the z error, metres (NED, so
    /// positive reads lower than the truth).
    pub fn update(&mut self, world: &World, pos_ned_m: &Vector3<f64>, rng: &mut Rng) -> f64 {
        let ds = self
            .last_pos
            .map_or(0.0, |p| (pos_ned_m.xy() - p.xy()).norm());
        self.last_pos = Some(*pos_ned_m);
        if ds > 0.0 {
            let c = &self.config;
            let corridor = if c.rate_m_per_m > 0.0 || c.walk_m_per_sqrt_m > 0.0 {
                corridor_factor(world, pos_ned_m, c)
            } else {
                0.0
            };
            let root = ds.sqrt();
            self.z_error_m += corridor
                * (c.rate_m_per_m * self.sign * ds + rng.gauss(c.walk_m_per_sqrt_m) * root)
                + rng.gauss(c.base_walk_m_per_sqrt_m) * root;
        }
        self.z_error_m
    }

    /// The current z error, metres (NED).
    pub fn z_error_m(&self) -> f64 {
        self.z_error_m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(n: f64, e: f64) -> Vector3<f64> {
        Vector3::new(n, e, -1.5)
    }

    #[test]
    fn the_west_corridor_is_a_corridor_and_the_hall_is_not() {
        let w = World::default_arena();
        let c = SlamDriftConfig::default();
        // West corridor: 2 m wide, 8.6 m long.
        assert!(corridor_factor(&w, &at(4.0, 1.1), &c) > 0.95);
        // The hall (5.6 m x 3.6 m) and the room above the platform.
        assert!(corridor_factor(&w, &at(6.5, 3.2), &c) < 0.05);
        assert!(corridor_factor(&w, &at(2.6, 4.1), &c) < 0.05);
        // Beside the pillar: narrow here, but the walls do not go on.
        assert!(corridor_factor(&w, &at(8.0, 3.2), &c) < 0.05);
        // The far end of the corridor, where it opens to the hall.
        assert!(corridor_factor(&w, &at(9.6, 1.1), &c) < 0.05);
    }

    #[test]
    fn drift_grows_along_a_corridor_and_stops_in_the_hall() {
        let w = World::default_arena();
        let mut rng = Rng::new(3);
        let mut d = SlamDrift::new(SlamDriftConfig::default(), &mut rng);
        // Hovering does not drift.
        for _ in 0..100 {
            d.update(&w, &at(1.1, 1.1), &mut rng);
        }
        assert_eq!(d.z_error_m(), 0.0);
        // 8 m up the corridor in 1 cm steps.
        for i in 0..800 {
            d.update(&w, &at(1.1 + 0.01 * f64::from(i), 1.1), &mut rng);
        }
        let after_corridor = d.z_error_m();
        assert!(after_corridor.abs() > 0.15, "{after_corridor}");
        // 3 m across the hall: only the small base walk.
        for i in 0..300 {
            d.update(&w, &at(6.0 + 0.01 * f64::from(i), 3.2), &mut rng);
        }
        assert!((d.z_error_m() - after_corridor).abs() < 0.03);
    }

    #[test]
    fn no_drift_config_is_exact() {
        let w = World::default_arena();
        let mut rng = Rng::new(3);
        let mut d = SlamDrift::new(SlamDriftConfig::none(), &mut rng);
        for i in 0..500 {
            d.update(&w, &at(1.1 + 0.01 * f64::from(i), 1.1), &mut rng);
        }
        assert_eq!(d.z_error_m(), 0.0);
    }
}
