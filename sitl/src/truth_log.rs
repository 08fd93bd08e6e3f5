//! Ground truth written to CSV while the stand-in runs (`--truth-log`), and read back for
//! evaluations (the altitude report). This module owns the format.
//!
//! One row per truth update (every 20 ms of simulated time), only while sensors run, stamped
//! with the clock the sensor samples carry so rows join with a flight log by stamp:
//!
//! ```text
//! stamp_ns,time_s,north_m,east_m,down_m,ground_up_m,slam_z_error_m,armed,crashes
//! ```
//!
//! `crashes` counts the crashes so far (the built-in model's, or a follower's contacts).

use crate::runner::Truth;
use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};

/// The header line.
pub const HEADER: &str =
    "stamp_ns,time_s,north_m,east_m,down_m,ground_up_m,slam_z_error_m,armed,crashes";

/// Why a truth log could not be written or read.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TruthLogError {
    /// File system error.
    #[error("truth log {path}: {source}")]
    Io {
        /// Path.
        path: PathBuf,
        /// Underlying error.
        source: std::io::Error,
    },
    /// A line that is not a truth row.
    #[error("truth log {path}, line {line}: {reason}")]
    Format {
        /// Path.
        path: PathBuf,
        /// Line number, from 1.
        line: usize,
        /// What is wrong.
        reason: String,
    },
}

/// One row of the truth log.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthRow {
    /// Sensor clock stamp, ns.
    pub stamp_ns: u64,
    /// Simulation time, seconds.
    pub time_s: f64,
    /// True position, local NED, metres.
    pub pos_ned_m: [f64; 3],
    /// Height of the surface under the vehicle, metres up.
    pub ground_up_m: f64,
    /// SLAM z error, metres (NED).
    pub slam_z_error_m: f64,
    /// Armed.
    pub armed: bool,
    /// Crashes so far.
    pub crashes: u32,
}

/// A truth log being written.
#[derive(Debug)]
pub struct TruthCsv {
    out: BufWriter<File>,
    path: PathBuf,
    last_stamp_ns: u64,
}

impl TruthCsv {
    /// Creates (or truncates) the file and writes the header.
    ///
    /// # Errors
    /// [`TruthLogError::Io`].
    pub fn create(path: &Path) -> Result<Self, TruthLogError> {
        let io = |source| TruthLogError::Io {
            path: path.to_path_buf(),
            source,
        };
        let mut out = BufWriter::new(File::create(path).map_err(io)?);
        writeln!(out, "{HEADER}").map_err(io)?;
        Ok(Self {
            out,
            path: path.to_path_buf(),
            last_stamp_ns: 0,
        })
    }

    /// Appends a row; updates without sensors (no stamp) or repeating a stamp are skipped.
    ///
    /// # Errors
    /// [`TruthLogError::Io`].
    pub fn write(&mut self, t: &Truth) -> Result<(), TruthLogError> {
        let Some(stamp) = t.sensor_stamp_ns.filter(|s| *s > self.last_stamp_ns) else {
            return Ok(());
        };
        self.last_stamp_ns = stamp;
        let p = t.pos_ned_m;
        writeln!(
            self.out,
            "{stamp},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{},{}",
            t.time_s,
            p.x,
            p.y,
            p.z,
            t.ground_up_m,
            t.slam_z_error_m.unwrap_or(0.0),
            u8::from(t.armed),
            t.crashes.len()
        )
        .map_err(|source| TruthLogError::Io {
            path: self.path.clone(),
            source,
        })
    }

    /// Flushes the file.
    ///
    /// # Errors
    /// [`TruthLogError::Io`].
    pub fn finish(mut self) -> Result<(), TruthLogError> {
        self.out.flush().map_err(|source| TruthLogError::Io {
            path: self.path.clone(),
            source,
        })
    }
}

/// Reads a truth log; rows come back in file order. A truncated last line (a killed writer)
/// is dropped; any other bad line is an error naming it.
///
/// # Errors
/// [`TruthLogError`].
pub fn read(path: &Path) -> Result<Vec<TruthRow>, TruthLogError> {
    let file = File::open(path).map_err(|source| TruthLogError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let lines: Vec<String> = BufReader::new(file)
        .lines()
        .collect::<Result<_, _>>()
        .map_err(|source| TruthLogError::Io {
            path: path.to_path_buf(),
            source,
        })?;
    let bad = |line: usize, reason: String| TruthLogError::Format {
        path: path.to_path_buf(),
        line,
        reason,
    };
    match lines.first() {
        Some(h) if h.trim() == HEADER => {}
        _ => return Err(bad(1, format!("expected the header `{HEADER}`"))),
    }
    let mut rows = Vec::with_capacity(lines.len());
    for (i, line) in lines.iter().enumerate().skip(1) {
        let last = i + 1 == lines.len();
        match parse_row(line) {
            Ok(r) => rows.push(r),
            Err(_) if last => {}
            Err(reason) => return Err(bad(i + 1, reason)),
        }
    }
    Ok(rows)
}

fn parse_row(line: &str) -> Result<TruthRow, String> {
    let f: Vec<&str> = line.trim().split(',').collect();
    if f.len() != 9 {
        return Err(format!("{} fields, expected 9", f.len()));
    }
    let num = |k: usize| -> Result<f64, String> {
        f[k].parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| format!("field {} `{}` is not a finite number", k + 1, f[k]))
    };
    Ok(TruthRow {
        stamp_ns: f[0]
            .parse()
            .map_err(|_| format!("stamp `{}` is not an integer", f[0]))?,
        time_s: num(1)?,
        pos_ned_m: [num(2)?, num(3)?, num(4)?],
        ground_up_m: num(5)?,
        slam_z_error_m: num(6)?,
        armed: match f[7] {
            "1" => true,
            "0" => false,
            other => return Err(format!("armed `{other}` is not 0 or 1")),
        },
        crashes: f[8]
            .parse()
            .map_err(|_| format!("crashes `{}` is not a count", f[8]))?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_round_trip_and_bad_lines_are_named() {
        let dir = std::env::temp_dir().join(format!("truth-log-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let path = dir.join("t.csv");
        std::fs::write(
            &path,
            format!("{HEADER}\n5,0.1,1,2,-1.5,0,0.02,1,0\n6,0.2,1,2,-1.5,1,0.03,0,1\n7,0.3,1"),
        )
        .expect("write");
        let rows = read(&path).expect("read");
        assert_eq!(rows.len(), 2, "the truncated last line is dropped");
        assert_eq!(rows[1].ground_up_m, 1.0);
        assert!(rows[0].armed && !rows[1].armed);
        assert_eq!((rows[0].crashes, rows[1].crashes), (0, 1));
        std::fs::write(
            &path,
            format!("{HEADER}\n5,0.1,1,x,-1.5,0,0,1,0\n6,0.2,1,2,-1.5,1,0,0,0\n"),
        )
        .expect("write");
        let e = read(&path).expect_err("bad field").to_string();
        assert!(e.contains("line 2") && e.contains("`x`"), "{e}");
        std::fs::write(&path, "nope\n").expect("write");
        assert!(read(&path).is_err());
    }
}
