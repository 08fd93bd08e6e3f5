//! ROS stamps onto our clock. A ROS driver stamps with its node's clock (the system clock,
//! CLOCK_REALTIME, unless it runs on simulated time); the flight process ages samples on
//! CLOCK_MONOTONIC. The bridge keeps one offset between the two: the smallest
//! `arrival - stamp` seen over a window (the sample that came fastest bounds the offset
//! best: transport only ever adds delay), so a mapped stamp is never after its arrival.
//! Per stream, a stamp that runs backwards, or that maps more than [`MAX_AGE_NS`] before its
//! arrival (or after it), is refused and counted.

use crate::msg::Time;

/// A sample older than this at arrival, once mapped, is refused, ns (a stale driver, or a
/// clock that jumped).
pub const MAX_AGE_NS: u64 = 500_000_000;
/// How long the smallest `arrival - stamp` is kept before a larger one may replace it, ns:
/// clocks drift, and a slewed system clock must not leave the offset behind for ever.
const WINDOW_NS: u64 = 10_000_000_000;

/// Why a stamp was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum StampError {
    /// Negative seconds or nanoseconds out of range.
    #[error("stamp is not a time ({0} s, {1} ns)")]
    Invalid(i32, u32),
    /// Earlier than the stream's last stamp.
    #[error("stamp runs backwards")]
    Backwards,
    /// Mapped, too far before (or after) its arrival.
    #[error("stamp {0} ms from its arrival")]
    Jump(i64),
}

/// The offset from ROS time to CLOCK_MONOTONIC.
#[derive(Debug, Clone, Default)]
pub struct ClockMap {
    /// `arrival - stamp` (ns, signed) and when it was taken.
    best: Option<(i128, u64)>,
    /// Offsets taken in (for the report).
    pub updates: u64,
}

/// A ROS time as nanoseconds.
pub fn time_ns(t: Time) -> Result<i128, StampError> {
    if t.sec < 0 || t.nanosec >= 1_000_000_000 {
        return Err(StampError::Invalid(t.sec, t.nanosec));
    }
    Ok(i128::from(t.sec) * 1_000_000_000 + i128::from(t.nanosec))
}

impl ClockMap {
    /// Takes a sample stamped `stamp` that arrived at `arrival_ns` (CLOCK_MONOTONIC); returns
    /// its stamp on CLOCK_MONOTONIC, or why it is refused.
    ///
    /// # Errors
    /// [`StampError`] for an invalid stamp or one too far from its arrival.
    pub fn map(&mut self, stamp: Time, arrival_ns: u64) -> Result<u64, StampError> {
        let t = time_ns(stamp)?;
        let d = i128::from(arrival_ns) - t;
        let renew = match self.best {
            None => true,
            Some((best, at)) => d < best || arrival_ns.saturating_sub(at) > WINDOW_NS,
        };
        if renew {
            // A jump of the ROS clock (a stamp seconds away from the others) is not taken as
            // the new offset unless it lasts a window.
            let jumped = self.best.is_some_and(|(best, at)| {
                (d - best).abs() > i128::from(MAX_AGE_NS)
                    && arrival_ns.saturating_sub(at) <= WINDOW_NS
            });
            if !jumped {
                self.best = Some((d, arrival_ns));
                self.updates += 1;
            }
        }
        let (best, _) = self.best.unwrap_or((d, arrival_ns));
        let mapped = t + best;
        let age = i128::from(arrival_ns) - mapped;
        if !(0..=i128::from(MAX_AGE_NS)).contains(&age) {
            let ms = i64::try_from(age / 1_000_000).unwrap_or(i64::MAX);
            return Err(StampError::Jump(ms));
        }
        u64::try_from(mapped).map_err(|_| StampError::Jump(0))
    }

    /// The offset in use, ns (CLOCK_MONOTONIC minus ROS time), if any.
    pub fn offset_ns(&self) -> Option<i128> {
        self.best.map(|b| b.0)
    }
}

/// One stream's last published stamp: a stamp before it is refused.
#[derive(Debug, Clone, Copy, Default)]
pub struct Order(Option<u64>);

impl Order {
    /// Checks that `stamp_ns` does not run backwards. Keeps nothing: only a sample that is
    /// published moves the order on ([`Order::keep`]), so a refused message with a later stamp
    /// (a bad one among good ones) does not make the good ones behind it refused too.
    ///
    /// # Errors
    /// [`StampError::Backwards`].
    pub fn check(&self, stamp_ns: u64) -> Result<(), StampError> {
        if self.0.is_some_and(|last| stamp_ns < last) {
            return Err(StampError::Backwards);
        }
        Ok(())
    }

    /// Keeps `stamp_ns`, a published sample's stamp, as the one later stamps may not precede.
    pub fn keep(&mut self, stamp_ns: u64) {
        self.0 = Some(self.0.map_or(stamp_ns, |last| last.max(stamp_ns)));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(ns: i64) -> Time {
        Time {
            sec: (ns / 1_000_000_000) as i32,
            nanosec: (ns % 1_000_000_000) as u32,
        }
    }

    #[test]
    fn the_fastest_sample_sets_the_offset_and_late_ones_keep_their_age() {
        let mut c = ClockMap::default();
        // ROS time 1000 s ahead of monotonic; transport delays of 3, 1 and 5 ms.
        let ros0 = 1_000_000_000_000i64;
        let at =
            |ros: i64, delay_ms: u64| (ros - ros0) as u64 + 5_000_000_000 + delay_ms * 1_000_000;
        let a = c.map(t(ros0), at(ros0, 3)).expect("first");
        let b = c
            .map(t(ros0 + 10_000_000), at(ros0 + 10_000_000, 1))
            .expect("faster");
        let late = c
            .map(t(ros0 + 20_000_000), at(ros0 + 20_000_000, 5))
            .expect("late");
        // After the 1 ms sample the offset is 1 ms short of arrival: the 5 ms one reads 4 ms old.
        assert_eq!(at(ros0 + 20_000_000, 5) - late, 4_000_000);
        assert_eq!(
            b,
            at(ros0 + 10_000_000, 1),
            "the fastest maps onto its arrival"
        );
        assert!(a <= at(ros0, 3));
        assert_eq!(
            c.offset_ns(),
            Some(i128::from(5_000_000_000u64 + 1_000_000) - i128::from(ros0))
        );
    }

    #[test]
    fn stamps_that_jump_run_back_or_are_not_times_are_refused() {
        let mut c = ClockMap::default();
        c.map(t(2_000_000_000), 1_000_000_000).expect("first");
        // A stamp 2 s old at arrival.
        assert!(matches!(
            c.map(t(2_000_000_000), 3_000_000_000),
            Err(StampError::Jump(_))
        ));
        // A stamp from the future (the driver's clock jumped ahead 5 s).
        assert!(matches!(
            c.map(t(7_100_000_000), 1_100_000_000),
            Err(StampError::Jump(_))
        ));
        // ... which did not move the offset: the next good one maps fine.
        assert!(c.map(t(2_200_000_000), 1_200_000_000).is_ok());
        assert_eq!(
            c.map(
                Time {
                    sec: -1,
                    nanosec: 0
                },
                1
            ),
            Err(StampError::Invalid(-1, 0))
        );
        assert!(c
            .map(
                Time {
                    sec: 1,
                    nanosec: 1_000_000_000
                },
                1
            )
            .is_err());
        let mut o = Order::default();
        assert!(o.check(10).is_ok());
        o.keep(10);
        assert!(o.check(10).is_ok(), "the same stamp twice is not backwards");
        assert_eq!(o.check(9), Err(StampError::Backwards));
        // A later stamp only checked (its message refused for its content) keeps nothing.
        assert!(o.check(20).is_ok());
        assert!(o.check(15).is_ok());
    }
}
