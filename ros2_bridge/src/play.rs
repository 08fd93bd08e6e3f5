//! A rosbag2 recording (MCAP storage, CDR messages) played into the vehicle's sensor services
//! at its recorded rate, as if its drivers ran: each message of a configured topic goes
//! through the same [`Inputs`] as one off DDS (stamps, conversions, refusals), so a recorded
//! flight drives the estimator and the safety layer open loop (`flight run` beside it, or
//! `flight doctor`). Topics the configuration does not name are counted and skipped.

use crate::config::{Config, PoseType};
use crate::inputs::{position_variance, Counts, Inputs, DOWN, FORWARD};
use crate::msg::{self, RosMessage};
use perception::time::monotonic_now_ns;
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// Why a recording could not be played.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PlayError {
    /// The file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// Its path.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// Not an MCAP file, or a damaged one.
    #[error("{path}: not a readable MCAP recording: {why}")]
    Mcap {
        /// Its path.
        path: String,
        /// Why.
        why: String,
    },
    /// iceoryx2 refused.
    #[error(transparent)]
    Transport(#[from] perception::transport::TransportError),
    /// A speed that is not a positive number.
    #[error("speed {0}: expected a positive number")]
    Speed(f64),
}

/// Where a topic's messages go.
#[derive(Debug, Clone, Copy)]
enum Route {
    Imu,
    Scan,
    Image(usize),
    Info(usize),
    Pose(PoseType),
}

/// What a play did, beside the streams' counts.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Played {
    /// Every stream's counts.
    #[serde(flatten)]
    pub counts: Counts,
    /// Messages of topics the configuration does not name, by topic.
    pub other_topics: BTreeMap<String, u64>,
    /// Recorded time from the first message to the last, s.
    pub recorded_s: f64,
    /// Wall time the play took, s.
    pub played_s: f64,
}

/// A CDR message (a 4-byte encapsulation header, then the body) as `T`.
fn decode<T: RosMessage>(data: &[u8]) -> Option<T> {
    let (head, body) = (data.get(..4)?, data.get(4..)?);
    match head[1] {
        1 => rustdds::cdr_encoding::from_bytes::<T, byteorder::LittleEndian>(body)
            .ok()
            .map(|(v, _)| v),
        0 => rustdds::cdr_encoding::from_bytes::<T, byteorder::BigEndian>(body)
            .ok()
            .map(|(v, _)| v),
        _ => None,
    }
}

/// Plays `bag` into the services of `config` at `speed` times its recorded rate until its end
/// or `stop`.
///
/// # Errors
/// [`PlayError`] for a file that cannot be read or is not MCAP, or no iceoryx2.
pub fn play(
    config: &Config,
    bag: &Path,
    speed: f64,
    stop: &AtomicBool,
) -> Result<Played, PlayError> {
    if !(speed.is_finite() && speed > 0.0) {
        return Err(PlayError::Speed(speed));
    }
    let path = bag.display().to_string();
    let bytes = std::fs::read(bag).map_err(|source| PlayError::Io {
        path: path.clone(),
        source,
    })?;
    let mcap_err = |e: mcap::McapError| PlayError::Mcap {
        path: path.clone(),
        why: e.to_string(),
    };
    let mut routes: BTreeMap<&str, Route> = BTreeMap::new();
    if let Some((t, _)) = &config.imu {
        routes.insert(&t.topic, Route::Imu);
    }
    if let Some((t, _)) = &config.scan {
        routes.insert(&t.topic, Route::Scan);
    }
    for (cam, c) in [(FORWARD, &config.depth_forward), (DOWN, &config.depth_down)] {
        if let Some(c) = c {
            routes.insert(&c.image, Route::Image(cam));
            routes.insert(&c.info, Route::Info(cam));
        }
    }
    if let Some(p) = &config.pose {
        routes.insert(&p.topic, Route::Pose(p.kind));
    }
    let mut inputs = Inputs::open(config)?;
    let mut played = Played::default();
    let (mut first_log, mut last_log) = (None::<u64>, 0u64);
    let t0 = monotonic_now_ns();
    // Stamps are scaled with the play's speed about the first one, so that their spacing
    // stays that of the arrivals (at speed 1 they are as recorded).
    let mut first_stamp: Option<i128> = None;
    let mut scale = |h: &mut msg::Header| {
        if speed == 1.0 {
            return;
        }
        let Ok(t) = crate::clock::time_ns(h.stamp) else {
            return;
        };
        let f = *first_stamp.get_or_insert(t);
        let s = f + ((t - f) as f64 / speed) as i128;
        h.stamp = msg::Time {
            sec: i32::try_from(s / 1_000_000_000).unwrap_or(i32::MAX),
            nanosec: (s.rem_euclid(1_000_000_000)) as u32,
        };
    };
    for m in mcap::MessageStream::new(&bytes).map_err(mcap_err)? {
        if stop.load(Ordering::Relaxed) {
            break;
        }
        let m = m.map_err(mcap_err)?;
        let Some(&route) = routes.get(m.channel.topic.as_str()) else {
            *played
                .other_topics
                .entry(m.channel.topic.clone())
                .or_default() += 1;
            continue;
        };
        // At the recorded rate: wait until this message's time has come.
        let f = *first_log.get_or_insert(m.log_time);
        last_log = last_log.max(m.log_time);
        let due = t0 + (m.log_time.saturating_sub(f) as f64 / speed) as u64;
        let now = monotonic_now_ns();
        if due > now {
            std::thread::sleep(Duration::from_nanos(due - now));
        }
        let at = monotonic_now_ns();
        let cdr = m.channel.message_encoding == "cdr";
        let data: &[u8] = &m.data;
        match route {
            Route::Imu => match decode::<msg::Imu>(data).filter(|_| cdr) {
                Some(mut x) => {
                    scale(&mut x.header);
                    inputs.imu(&x, at);
                }
                None => inputs.undecodable("imu"),
            },
            Route::Scan => match decode::<msg::LaserScan>(data).filter(|_| cdr) {
                Some(mut x) => {
                    scale(&mut x.header);
                    inputs.scan(&x, at);
                }
                None => inputs.undecodable("scan"),
            },
            Route::Info(cam) => {
                if let Some(x) = decode::<msg::CameraInfo>(data).filter(|_| cdr) {
                    inputs.camera_info(cam, x);
                }
            }
            Route::Image(cam) => match decode::<msg::Image>(data).filter(|_| cdr) {
                Some(mut x) => {
                    scale(&mut x.header);
                    inputs.image(cam, &x, at);
                }
                None => inputs.undecodable(if cam == FORWARD {
                    "depth_forward"
                } else {
                    "depth_down"
                }),
            },
            Route::Pose(kind) => {
                let decoded = match kind {
                    PoseType::PoseStamped => {
                        decode::<msg::PoseStamped>(data).map(|p| (p.header, p.pose, None))
                    }
                    PoseType::PoseWithCovarianceStamped => {
                        decode::<msg::PoseWithCovarianceStamped>(data).map(|p| {
                            (
                                p.header,
                                p.pose.pose,
                                Some(position_variance(&p.pose.covariance)),
                            )
                        })
                    }
                    PoseType::Odometry => decode::<msg::Odometry>(data).map(|p| {
                        (
                            p.header,
                            p.pose.pose,
                            Some(position_variance(&p.pose.covariance)),
                        )
                    }),
                };
                match decoded.filter(|_| cdr) {
                    Some((mut h, p, v)) => {
                        scale(&mut h);
                        inputs.pose(&h, &p, v, at);
                    }
                    None => inputs.undecodable("slam_pose"),
                }
            }
        }
    }
    played.recorded_s = first_log.map_or(0.0, |f| last_log.saturating_sub(f) as f64 / 1e9);
    played.played_s = monotonic_now_ns().saturating_sub(t0) as f64 / 1e9;
    played.counts = inputs.finish();
    Ok(played)
}
