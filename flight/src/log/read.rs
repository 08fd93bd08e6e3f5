//! Reading flight logs back: records in file order up to the first damaged one (the log of a
//! killed process reads up to its last finished chunk), the setup record, and the protobuf
//! messages decoded. Logs of older versions, whose messages were JSON, are refused with a
//! message that says so.

use super::SETUP_METADATA;
use crate::vocab::Setup;
use std::path::Path;

const MAGIC: &[u8] = b"\x89MCAP0\r\n";

/// Why a log could not be read.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ReadError {
    /// The file could not be read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// Path.
        path: String,
        /// Underlying error.
        source: std::io::Error,
    },
    /// Not an MCAP file at all.
    #[error("{0} is not an MCAP file")]
    NotMcap(String),
    /// A log of an older version, with JSON messages.
    #[error(
        "this log's messages are JSON (channel {0}): it was written by a flight stack older than \
         the protobuf logs; read it with that version's `flight log-summary`, or with any MCAP \
         reader (Foxglove, the Python `mcap` package)"
    )]
    JsonLog(String),
    /// Chunks in a compression this build does not read (zstd: logs before lz4, 2026-12-25).
    #[error(
        "this log's chunks are {0}-compressed, which this build does not read (its logs are \
         lz4 since 2026-12-25): replay it with the version that wrote it, or read it with any \
         MCAP reader (Foxglove, the Python `mcap` package)"
    )]
    Compression(String),
    /// The setup record is there but does not parse.
    #[error("the log's flight_setup record does not parse: {0}")]
    BadSetup(String),
}

/// Reads the whole file, checking that it is MCAP.
///
/// # Errors
/// [`ReadError::Io`] or [`ReadError::NotMcap`].
pub fn load(path: &Path) -> Result<Vec<u8>, ReadError> {
    let buf = std::fs::read(path).map_err(|source| ReadError::Io {
        path: path.display().to_string(),
        source,
    })?;
    if buf.len() < 8 || &buf[..8] != MAGIC {
        return Err(ReadError::NotMcap(path.display().to_string()));
    }
    Ok(buf)
}

/// Calls `f` for every message of the MCAP log in `buf`, in file order, stopping at the first
/// damaged record. Returns true when the file ended early: a damaged record or no footer.
///
/// # Errors
/// [`ReadError::NotMcap`], [`ReadError::JsonLog`] for a log of the older JSON format, or
/// [`ReadError::Compression`] for chunks this build cannot decompress (not a damaged file:
/// reading on would replay nothing and call it a match).
pub fn for_each_message(
    buf: &[u8],
    mut f: impl FnMut(&mcap::Message<'_>),
) -> Result<bool, ReadError> {
    let stream =
        mcap::MessageStream::new_with_options(buf, mcap::read::Options::IgnoreEndMagic.into())
            .map_err(|_| ReadError::NotMcap("the buffer".into()))?;
    let mut truncated = false;
    for m in stream {
        let m = match m {
            Ok(m) => m,
            Err(mcap::McapError::UnsupportedCompression(c)) => {
                return Err(ReadError::Compression(c));
            }
            Err(_) => {
                truncated = true;
                break;
            }
        };
        if m.channel.message_encoding == "json" {
            return Err(ReadError::JsonLog(m.channel.topic.clone()));
        }
        f(&m);
    }
    Ok(truncated || !buf.ends_with(MAGIC) || buf.len() < 16)
}

/// The flight's setup, from its last metadata record (a setting raised at connect writes a
/// second one); None for a log without one.
///
/// # Errors
/// [`ReadError::BadSetup`] when the record is there but does not parse.
pub fn setup(buf: &[u8]) -> Result<Option<Setup>, ReadError> {
    let Ok(reader) =
        mcap::read::LinearReader::new_with_options(buf, mcap::read::Options::IgnoreEndMagic.into())
    else {
        return Ok(None);
    };
    let mut last = None;
    for record in reader {
        let Ok(record) = record else { break };
        if let mcap::records::Record::Metadata(m) = record {
            if m.name == SETUP_METADATA {
                let json = m.metadata.get("json").map(String::as_str).unwrap_or("");
                last = Some(
                    serde_json::from_str(json).map_err(|e| ReadError::BadSetup(e.to_string()))?,
                );
            }
        }
    }
    Ok(last)
}

/// The message decoded as `T`; None when it is not one.
pub fn decode<T: prost::Message + Default>(m: &mcap::Message<'_>) -> Option<T> {
    T::decode(m.data.as_ref()).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A zstd log (a rosbag2 recording, `tests/data/ros2/`) is either read whole (a build that
    /// has zstd: the workspace's tests build `mcap` with the ROS 2 bridge's features) or
    /// refused by its compression (the vehicle's build), never read as a log that ends before
    /// its first message.
    #[test]
    fn chunks_in_a_compression_this_build_lacks_are_refused_by_name() {
        let path =
            Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/data/ros2/husky_imu_odom.mcap");
        let buf = load(&path).expect("an MCAP file");
        let mut n = 0;
        match for_each_message(&buf, |_| n += 1) {
            Err(ReadError::Compression(c)) => assert_eq!((c.as_str(), n), ("zstd", 0)),
            Ok(truncated) => assert!(n > 100 && !truncated, "{n} messages, {truncated}"),
            Err(e) => panic!("{e}"),
        }
    }
}
