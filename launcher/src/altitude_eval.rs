//! The altitude evaluation (issue 6): a flight log's altitude estimates against the SITL's
//! ground truth (`sitl --truth-log`), joined on the sensors' clock.
//!
//! - Errors are taken while the vehicle is in the air (its feet more than 5 cm above the
//!   surface below), for SLAM's own z and for the corrected estimate; the truth is linearly
//!   interpolated at each estimate's stamp.
//! - Real floor changes are steps of more than 0.3 m in the true height of the surface under
//!   the vehicle; detected ones are the estimator's. A real change is matched by a detection of
//!   the same sign within 1 s. A further detection of the same sign within 1 s of a matched
//!   change is the rest of that step, seen in two parts as the camera's regions cross the edge
//!   one after another (counted as a split part); other unmatched detections are invented.

use plots::{Figure, PlotError, Series};
use sitl::truth_log::{self, TruthRow};
use std::path::Path;

/// A step of the true surface height larger than this is a floor change, metres.
const FLOOR_STEP_M: f64 = 0.3;
/// Feet above the surface by more than this is "in the air", metres.
const AIRBORNE_M: f64 = 0.05;
/// A detection matches a real change within this time, seconds.
const MATCH_WINDOW_S: f64 = 1.0;

/// Why the evaluation could not run.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum EvalError {
    /// The truth log.
    #[error(transparent)]
    Truth(#[from] truth_log::TruthLogError),
    /// The flight log could not be read.
    #[error("flight log: {0}")]
    Log(#[from] flight::summary::SummaryError),
    /// Nothing to compare.
    #[error("no altitude estimate in the flight log overlaps the truth log while airborne")]
    NoOverlap,
}

/// Error figures of one altitude source, metres.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ErrorStats {
    /// Root mean square error.
    pub rmse_m: f64,
    /// Largest absolute error.
    pub max_m: f64,
}

/// A floor change, real or detected.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FloorChange {
    /// Seconds from the first truth row.
    pub t_s: f64,
    /// Step of the floor, metres up.
    pub step_m: f64,
}

/// The result of an evaluation.
#[derive(Debug, Clone, PartialEq)]
pub struct AltitudeReport {
    /// Estimates compared (airborne).
    pub samples: usize,
    /// Time in the air covered by them, seconds.
    pub airborne_s: f64,
    /// SLAM z against the truth.
    pub raw: ErrorStats,
    /// The corrected estimate against the truth.
    pub corrected: ErrorStats,
    /// Largest SLAM z drift the SITL applied, metres.
    pub max_slam_drift_m: f64,
    /// Floor changes in the truth.
    pub real_changes: Vec<FloorChange>,
    /// Floor changes the estimator detected.
    pub detected_changes: Vec<FloorChange>,
    /// Real changes matched by a detection.
    pub matched: usize,
    /// Detections that are the second part of a matched change.
    pub split_parts: usize,
    /// Detections that match no real change.
    pub invented: usize,
    /// Time series for the plot: seconds, truth, raw, corrected (metres up), surface below.
    series: Vec<[f64; 5]>,
}

/// One altitude record of the flight log.
#[derive(Debug, Clone, Copy)]
struct EstRow {
    stamp_ns: u64,
    altitude_up_m: f64,
    slam_up_m: f64,
    floor_up_m: f64,
    floor_changes: u64,
}

fn read_estimates(path: &Path) -> Result<Vec<EstRow>, EvalError> {
    let mut rows = Vec::new();
    // A damaged tail (killed writer) ends the read; what came before still counts.
    flight::summary::for_each_message(path, |m| {
        if m.channel.topic != "/estimate/altitude" {
            return;
        }
        let Some(a) = flight::log::read::decode::<flight::log::schema::Altitude>(m) else {
            return;
        };
        rows.push(EstRow {
            stamp_ns: m.log_time,
            altitude_up_m: f64::from(a.altitude_up_m),
            slam_up_m: f64::from(a.slam_up_m),
            floor_up_m: f64::from(a.floor_up_m),
            floor_changes: u64::from(a.floor_changes),
        });
    })?;
    rows.sort_by_key(|r| r.stamp_ns);
    Ok(rows)
}

/// The truth interpolated at `stamp_ns`: (feet up, surface below up).
fn truth_at(truth: &[TruthRow], stamp_ns: u64) -> Option<(f64, f64)> {
    let i = truth.partition_point(|r| r.stamp_ns <= stamp_ns);
    if i == 0 || i >= truth.len() {
        return None;
    }
    let (a, b) = (&truth[i - 1], &truth[i]);
    let span = b.stamp_ns.saturating_sub(a.stamp_ns).max(1) as f64;
    let w = (stamp_ns - a.stamp_ns) as f64 / span;
    let up = -(a.pos_ned_m[2] + w * (b.pos_ned_m[2] - a.pos_ned_m[2]));
    // The surface is a step function: take the nearer row's.
    let ground = if w < 0.5 {
        a.ground_up_m
    } else {
        b.ground_up_m
    };
    Some((up, ground))
}

fn stats(errors: &[f64]) -> ErrorStats {
    if errors.is_empty() {
        return ErrorStats::default();
    }
    let ss: f64 = errors.iter().map(|e| e * e).sum();
    ErrorStats {
        rmse_m: (ss / errors.len() as f64).sqrt(),
        max_m: errors.iter().fold(0.0, |m, e| m.max(e.abs())),
    }
}

/// Matches detected floor changes to real ones: (matched, split parts, invented).
fn classify(real: &[FloorChange], detected: &[FloorChange]) -> (usize, usize, usize) {
    let near = |d: &FloorChange, r: &FloorChange| {
        (d.t_s - r.t_s).abs() <= MATCH_WINDOW_S && d.step_m * r.step_m > 0.0
    };
    let mut used = vec![false; detected.len()];
    let mut matched = 0;
    for r in real {
        if let Some(i) = (0..detected.len()).find(|&i| !used[i] && near(&detected[i], r)) {
            used[i] = true;
            matched += 1;
        }
    }
    let split = (0..detected.len())
        .filter(|&i| !used[i] && real.iter().any(|r| near(&detected[i], r)))
        .count();
    (matched, split, detected.len() - matched - split)
}

/// Evaluates the flight log at `log` against the truth log at `truth`.
///
/// # Errors
/// [`EvalError`]: unreadable files, or no overlap between them.
pub fn evaluate(log: &Path, truth: &Path) -> Result<AltitudeReport, EvalError> {
    let truth = truth_log::read(truth)?;
    let est = read_estimates(log)?;
    let t0 = truth.first().map_or(0, |r| r.stamp_ns);
    let secs = |stamp: u64| stamp.saturating_sub(t0) as f64 * 1e-9;
    let (mut raw, mut corrected, mut series) = (Vec::new(), Vec::new(), Vec::new());
    let mut airborne_s = 0.0;
    let mut last_airborne: Option<u64> = None;
    for e in &est {
        let Some((up, ground)) = truth_at(&truth, e.stamp_ns) else {
            continue;
        };
        series.push([secs(e.stamp_ns), up, e.slam_up_m, e.altitude_up_m, ground]);
        if up - ground <= AIRBORNE_M {
            last_airborne = None;
            continue;
        }
        if let Some(prev) = last_airborne {
            airborne_s += (e.stamp_ns.saturating_sub(prev) as f64 * 1e-9).min(0.1);
        }
        last_airborne = Some(e.stamp_ns);
        raw.push(e.slam_up_m - up);
        corrected.push(e.altitude_up_m - up);
    }
    if raw.is_empty() {
        return Err(EvalError::NoOverlap);
    }
    let first_est = est.first().map_or(0, |e| e.stamp_ns);
    let last_est = est.last().map_or(0, |e| e.stamp_ns);
    let mut real_changes = Vec::new();
    for w in truth.windows(2) {
        let airborne = -w[1].pos_ned_m[2] - w[1].ground_up_m.max(w[0].ground_up_m) > AIRBORNE_M;
        let step = w[1].ground_up_m - w[0].ground_up_m;
        let covered = (first_est..=last_est).contains(&w[1].stamp_ns);
        if airborne && covered && step.abs() > FLOOR_STEP_M {
            real_changes.push(FloorChange {
                t_s: secs(w[1].stamp_ns),
                step_m: step,
            });
        }
    }
    let mut detected_changes = Vec::new();
    for w in est.windows(2) {
        if w[1].floor_changes > w[0].floor_changes {
            detected_changes.push(FloorChange {
                t_s: secs(w[1].stamp_ns),
                step_m: w[1].floor_up_m - w[0].floor_up_m,
            });
        }
    }
    let (matched, split_parts, invented) = classify(&real_changes, &detected_changes);
    Ok(AltitudeReport {
        samples: raw.len(),
        airborne_s,
        raw: stats(&raw),
        corrected: stats(&corrected),
        max_slam_drift_m: truth.iter().fold(0.0, |m, r| m.max(r.slam_z_error_m.abs())),
        invented,
        split_parts,
        real_changes,
        detected_changes,
        matched,
        series,
    })
}

impl AltitudeReport {
    /// The report as JSON.
    pub fn to_json(&self) -> serde_json::Value {
        let changes = |v: &[FloorChange]| {
            v.iter()
                .map(|c| serde_json::json!({"t_s": c.t_s, "step_m": c.step_m}))
                .collect::<Vec<_>>()
        };
        serde_json::json!({
            "samples": self.samples,
            "airborne_s": self.airborne_s,
            "raw_rmse_m": self.raw.rmse_m,
            "raw_max_m": self.raw.max_m,
            "corrected_rmse_m": self.corrected.rmse_m,
            "corrected_max_m": self.corrected.max_m,
            "max_slam_drift_m": self.max_slam_drift_m,
            "real_floor_changes": changes(&self.real_changes),
            "detected_floor_changes": changes(&self.detected_changes),
            "matched": self.matched,
            "split_parts": self.split_parts,
            "invented": self.invented,
        })
    }

    /// Human-readable lines.
    pub fn render(&self) -> String {
        format!(
            "altitude vs truth ({} samples, {:.0} s airborne):\n  SLAM z:     RMSE {:.3} m, max {:.3} m (SITL drift up to {:.3} m)\n  corrected:  RMSE {:.3} m, max {:.3} m\n  floor changes: {} real, {} detected, {} matched, {} split parts, {} invented\n",
            self.samples,
            self.airborne_s,
            self.raw.rmse_m,
            self.raw.max_m,
            self.max_slam_drift_m,
            self.corrected.rmse_m,
            self.corrected.max_m,
            self.real_changes.len(),
            self.detected_changes.len(),
            self.matched,
            self.split_parts,
            self.invented
        )
    }

    /// The plot (PNG and SVG): true, SLAM and corrected altitude and the surface below over
    /// time, with the detected floor changes marked.
    ///
    /// # Errors
    /// Drawing or encoding fails.
    pub fn plot(&self) -> Result<Figure, PlotError> {
        let title = "altitude: truth, SLAM z and the depth + IMU estimate";
        // At most ~1500 points a line: enough for the eye, small enough to commit.
        let every = self.series.len() / 1500 + 1;
        let col = |k: usize| -> Vec<(f64, f64)> {
            self.series
                .iter()
                .step_by(every)
                .map(|r| (r[0], r[k]))
                .collect()
        };
        let markers: Vec<(f64, String)> = self
            .detected_changes
            .iter()
            .map(|c| (c.t_s, format!("floor {:+.2} m", c.step_m)))
            .collect();
        plots::time_series(
            title,
            "time, s",
            "altitude, m (up)",
            &[
                Series {
                    name: "truth",
                    colour: [0x2c, 0x3e, 0x50],
                    points: &col(1),
                },
                Series {
                    name: "SLAM z",
                    colour: [0xc0, 0x39, 0x2b],
                    points: &col(2),
                },
                Series {
                    name: "corrected",
                    colour: [0x27, 0xae, 0x60],
                    points: &col(3),
                },
                Series {
                    name: "surface below (truth)",
                    colour: [0x9c, 0xc3, 0xe6],
                    points: &col(4),
                },
            ],
            &markers,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fc(t_s: f64, step_m: f64) -> FloorChange {
        FloorChange { t_s, step_m }
    }

    #[test]
    fn a_step_seen_in_two_parts_is_not_invented_but_a_stray_one_is() {
        let real = [fc(43.08, 1.0), fc(53.09, -1.0)];
        let detected = [fc(43.17, 0.99), fc(53.21, -0.43), fc(53.27, -0.56)];
        assert_eq!(classify(&real, &detected), (2, 1, 0));
        // Wrong sign, or far from any real change: invented.
        let detected = [fc(43.17, 0.99), fc(53.21, 0.4), fc(70.0, -0.5)];
        assert_eq!(classify(&real, &detected), (1, 0, 2));
    }
}
