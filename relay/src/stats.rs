//! Per-stream counts and latencies of a relay.
//!
//! Two latencies, on CLOCK_MONOTONIC: a sample's age when the relay hands it on (stamp to
//! Zenoh outbound, stamp to iceoryx2 inbound), and, inbound, the link's own share: from the
//! far relay's hand-over (sent with the sample) to this one's. They mean what they say only
//! where both ends share that clock: one machine, or the bench's two network namespaces.
//! Histograms of 1 us bins up to 10 ms and 100 us bins up to 1 s (an impaired link holds
//! samples for hundreds of milliseconds), allocated once, so counting costs nothing in the
//! loop.

use perception::stream::Stream;
use serde::Serialize;

/// Fine bins (1 us each, to 10 ms), then coarse bins (100 us each, to 1 s); later samples go
/// into the last.
const FINE: usize = 10_000;
const COARSE_US: u64 = 100;
const BINS: usize = FINE + (1_000_000 - FINE) / COARSE_US as usize;

/// Counts and latencies of one stream.
#[derive(Debug, Clone)]
pub struct StreamCounts {
    /// The stream.
    pub stream: Stream,
    /// Samples handed on.
    pub forwarded: u64,
    /// Samples refused (wrong size, failed validation).
    pub refused: u64,
    /// Samples the sequence numbers say were lost before the relay saw them.
    pub lost: u64,
    /// Hand-overs that failed (no loan, a closed session).
    pub failed: u64,
    last_seq: Option<u64>,
    age: Histogram,
    link: Histogram,
    /// Samples stamped after the relay's clock (another host's clock): not in the histogram.
    pub from_the_future: u64,
}

/// Counts of latencies in 1 us bins (the last bin takes everything beyond).
#[derive(Debug, Clone)]
struct Histogram(Box<[u32]>);

impl Histogram {
    fn new() -> Self {
        Self(vec![0; BINS].into_boxed_slice())
    }

    fn record_ns(&mut self, d: u64) {
        let us = d / 1000;
        let bin = if us < FINE as u64 {
            us as usize
        } else {
            usize::try_from((us - FINE as u64) / COARSE_US)
                .map_or(BINS - 1, |b| (FINE + b).min(BINS - 1))
        };
        self.0[bin] = self.0[bin].saturating_add(1);
    }

    /// The upper edge of bin `i`, us.
    fn edge_us(i: usize) -> u64 {
        if i < FINE {
            i as u64 + 1
        } else {
            FINE as u64 + (i - FINE + 1) as u64 * COARSE_US
        }
    }

    /// The upper edge of the bin below which a share `q` of the counts lies, us.
    fn quantile_us(&self, q: f64) -> Option<u32> {
        let total: u64 = self.0.iter().map(|&c| u64::from(c)).sum();
        if total == 0 {
            return None;
        }
        let want = ((q.clamp(0.0, 1.0) * total as f64).ceil() as u64).max(1);
        let mut seen = 0u64;
        for (i, &c) in self.0.iter().enumerate() {
            seen += u64::from(c);
            if seen >= want {
                return u32::try_from(Self::edge_us(i)).ok();
            }
        }
        None
    }
}

impl StreamCounts {
    /// Empty counts of `stream`.
    pub fn new(stream: Stream) -> Self {
        Self {
            stream,
            forwarded: 0,
            refused: 0,
            lost: 0,
            failed: 0,
            last_seq: None,
            age: Histogram::new(),
            link: Histogram::new(),
            from_the_future: 0,
        }
    }

    /// Counts a sample with sequence number `seq` and stamp `stamp_ns`, handed on at `now_ns`.
    pub fn forwarded(&mut self, seq: u64, stamp_ns: u64, now_ns: u64) {
        self.forwarded += 1;
        if let Some(prev) = self.last_seq {
            // A restarted publisher counts from 0 again: a step back is no loss.
            if seq > prev + 1 {
                self.lost += seq - prev - 1;
            }
        }
        self.last_seq = Some(seq);
        match now_ns.checked_sub(stamp_ns) {
            Some(d) => self.age.record_ns(d),
            None => self.from_the_future += 1,
        }
    }

    /// Counts the link's share of a sample that the far relay handed on at `sent_ns` and this
    /// one at `now_ns` (a step back, another host's clock, is not counted).
    pub fn crossed(&mut self, sent_ns: u64, now_ns: u64) {
        if let Some(d) = now_ns.checked_sub(sent_ns) {
            self.link.record_ns(d);
        }
    }

    /// The age below which a share `q` (0 ..= 1) of the counted samples lies, microseconds
    /// (the upper edge of its bin); None before any.
    pub fn quantile_us(&self, q: f64) -> Option<u32> {
        self.age.quantile_us(q)
    }

    /// The link's share below which a share `q` of the crossed samples lies, microseconds.
    pub fn link_quantile_us(&self, q: f64) -> Option<u32> {
        self.link.quantile_us(q)
    }

    /// What to print and write.
    pub fn summary(&self) -> StreamSummary {
        StreamSummary {
            stream: self.stream.name(),
            forwarded: self.forwarded,
            refused: self.refused,
            lost: self.lost,
            failed: self.failed,
            latency_median_us: self.quantile_us(0.5),
            latency_p99_us: self.quantile_us(0.99),
            latency_max_us: self.quantile_us(1.0),
            link_median_us: self.link_quantile_us(0.5),
            link_p99_us: self.link_quantile_us(0.99),
            link_max_us: self.link_quantile_us(1.0),
            from_the_future: self.from_the_future,
        }
    }
}

/// One stream's figures, as printed and written.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct StreamSummary {
    /// The stream's name.
    pub stream: &'static str,
    /// Samples handed on.
    pub forwarded: u64,
    /// Samples refused.
    pub refused: u64,
    /// Samples lost before the relay (gaps in the sequence numbers).
    pub lost: u64,
    /// Hand-overs that failed.
    pub failed: u64,
    /// Stamp to hand-over, median, microseconds (1 us bins).
    pub latency_median_us: Option<u32>,
    /// ... 99th percentile.
    pub latency_p99_us: Option<u32>,
    /// ... largest.
    pub latency_max_us: Option<u32>,
    /// The link's share (far relay's hand-over to this one's), median, us; inbound only.
    pub link_median_us: Option<u32>,
    /// ... 99th percentile.
    pub link_p99_us: Option<u32>,
    /// ... largest.
    pub link_max_us: Option<u32>,
    /// Samples stamped later than the relay's clock said (the clocks differ).
    pub from_the_future: u64,
}

impl std::fmt::Display for StreamSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let us = |v: Option<u32>| v.map_or("-".to_string(), |v| format!("{v} us"));
        write!(
            f,
            "{:<14} forwarded {:>7}  lost {:>4}  refused {:>3}  failed {:>3}  stamp to hand-over median {} p99 {} max {}",
            self.stream,
            self.forwarded,
            self.lost,
            self.refused,
            self.failed,
            us(self.latency_median_us),
            us(self.latency_p99_us),
            us(self.latency_max_us),
        )?;
        if self.link_median_us.is_some() {
            write!(
                f,
                "  link median {} p99 {} max {}",
                us(self.link_median_us),
                us(self.link_p99_us),
                us(self.link_max_us)
            )?;
        }
        if self.from_the_future > 0 {
            write!(
                f,
                "  ({} stamped ahead of this clock)",
                self.from_the_future
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_losses_and_clock_steps_are_counted() {
        let mut c = StreamCounts::new(Stream::Imu);
        assert_eq!(c.quantile_us(0.5), None);
        for (i, lat_us) in [10u64, 20, 30, 40, 1000].into_iter().enumerate() {
            c.forwarded(i as u64, 1_000_000, 1_000_000 + lat_us * 1000);
        }
        assert_eq!(c.quantile_us(0.5), Some(31));
        assert_eq!(c.quantile_us(1.0), Some(1001));
        assert_eq!(c.lost, 0);
        c.forwarded(9, 0, 1_000);
        assert_eq!(c.lost, 4, "5 to 8 never came");
        c.forwarded(0, 0, 1_000);
        assert_eq!(c.lost, 4, "a restart is no loss");
        c.forwarded(1, 5_000, 1_000);
        assert_eq!(c.from_the_future, 1);
        c.forwarded(2, 0, 10_000_000_000);
        assert_eq!(
            c.quantile_us(1.0),
            Some(1_000_000),
            "past the last bin: in it"
        );
        let mut h = Histogram::new();
        h.record_ns(250_049_000);
        assert_eq!(
            h.quantile_us(1.0),
            Some(250_100),
            "a coarse bin's upper edge"
        );
        assert_eq!(c.link_quantile_us(0.5), None);
        c.crossed(1_000, 251_000);
        c.crossed(2_000, 1_000);
        assert_eq!(
            c.link_quantile_us(1.0),
            Some(251),
            "the step back is not counted"
        );
        let s = c.summary();
        assert_eq!(s.forwarded, 9);
        assert!(s.to_string().contains("imu"), "{s}");
    }
}
