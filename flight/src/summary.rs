//! `flight log-summary`: channels, message counts, duration and outcome of a flight log.
//!
//! Reads the file linearly and stops at the first damaged record, so the log of a killed
//! process is summarised up to its last finished chunk.

use std::collections::BTreeMap;
use std::path::Path;

/// What a log holds.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LogSummary {
    /// Messages per topic.
    pub counts: BTreeMap<String, u64>,
    /// Schema name per topic.
    pub schemas: BTreeMap<String, String>,
    /// Time from the first to the last message, seconds.
    pub duration_s: f64,
    /// The text of the last `outcome` event, if the flight got that far.
    pub outcome: Option<String>,
    /// Goals reached, from `goal_reached` events.
    pub goals_reached: Vec<String>,
    /// True if the file ended without its footer (the writer did not finish).
    pub truncated: bool,
}

pub use crate::log::read::ReadError as SummaryError;

/// Calls `f` for every message of the MCAP log at `path`, in file order, stopping at the
/// first damaged record (the log of a killed process is read up to its last finished chunk).
/// Returns true when the file ended early: a damaged record or no footer.
///
/// # Errors
/// [`SummaryError`] if the file cannot be read, is not MCAP or is of the older JSON format.
pub fn for_each_message(
    path: &Path,
    f: impl FnMut(&mcap::Message<'_>),
) -> Result<bool, SummaryError> {
    let buf = crate::log::read::load(path)?;
    crate::log::read::for_each_message(&buf, f)
}

/// Summarises the MCAP file at `path`.
///
/// # Errors
/// [`SummaryError`] if the file cannot be read, is not MCAP or is of the older JSON format.
pub fn summarize(path: &Path) -> Result<LogSummary, SummaryError> {
    let mut s = LogSummary::default();
    let (mut first, mut last) = (u64::MAX, 0u64);
    s.truncated = for_each_message(path, |m| {
        *s.counts.entry(m.channel.topic.clone()).or_default() += 1;
        if let Some(schema) = &m.channel.schema {
            s.schemas
                .entry(m.channel.topic.clone())
                .or_insert_with(|| schema.name.clone());
        }
        first = first.min(m.log_time);
        last = last.max(m.log_time);
        if m.channel.topic == "/events" {
            if let Some(e) = crate::log::read::decode::<foxglove::schemas::Log>(m) {
                match e.name.as_str() {
                    "outcome" => s.outcome = Some(e.message),
                    "goal_reached" => s.goals_reached.push(e.message),
                    _ => {}
                }
            }
        }
    })?;
    if last >= first && first != u64::MAX {
        s.duration_s = (last - first) as f64 * 1e-9;
    }
    Ok(s)
}

impl LogSummary {
    /// Human-readable form.
    pub fn render(&self) -> String {
        let mut out = String::new();
        out += &format!(
            "duration: {:.1} s{}\n",
            self.duration_s,
            if self.truncated {
                " (file not finished: read up to the last complete chunk)"
            } else {
                ""
            }
        );
        out += &format!(
            "outcome:  {}\n",
            self.outcome.as_deref().unwrap_or("none recorded")
        );
        out += &format!(
            "goals reached: {}\n",
            if self.goals_reached.is_empty() {
                "none".to_string()
            } else {
                self.goals_reached.join(", ")
            }
        );
        out += "channels:\n";
        for (topic, n) in &self.counts {
            out += &format!(
                "  {topic:<20} {:<22} {n}\n",
                self.schemas.get(topic).map(String::as_str).unwrap_or("")
            );
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A log of the older JSON format is refused with a message that says what it is.
    #[test]
    fn a_json_log_is_refused_clearly() {
        let path = std::env::temp_dir().join(format!("json-log-{}.mcap", std::process::id()));
        {
            let file = std::fs::File::create(&path).expect("file");
            let mut w = mcap::WriteOptions::new()
                .create(std::io::BufWriter::new(file))
                .expect("writer");
            let sid = w
                .add_schema("sar.Event", "jsonschema", b"{}")
                .expect("schema");
            let ch = w
                .add_channel(sid, "/events", "json", &std::collections::BTreeMap::new())
                .expect("channel");
            w.write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id: ch,
                    sequence: 1,
                    log_time: 1,
                    publish_time: 1,
                },
                br#"{"kind":"outcome","text":"success"}"#,
            )
            .expect("message");
            w.finish().expect("finish");
        }
        let err = summarize(&path).expect_err("refused");
        assert!(matches!(err, SummaryError::JsonLog(_)), "{err}");
        assert!(err.to_string().contains("JSON"), "{err}");
        let _ = std::fs::remove_file(&path);
        // Not MCAP at all is its own error.
        let junk = std::env::temp_dir().join(format!("junk-log-{}.mcap", std::process::id()));
        std::fs::write(&junk, b"not an mcap file").expect("junk");
        assert!(matches!(summarize(&junk), Err(SummaryError::NotMcap(_))));
        let _ = std::fs::remove_file(&junk);
    }
}
