//! Team-mates' states as the allocation server relays them (each vehicle's LOCAL_POSITION_NED,
//! forwarded to the others under the sender's system id), kept for the control loop: one
//! writer (the client task), readers that neither lock nor allocate (a sequence lock per
//! slot).

use policy::obs::MoverNed;
use std::sync::atomic::{fence, AtomicU32, AtomicU64, Ordering};

/// Team-mates kept; more are ignored.
pub const MAX_MATES: usize = 8;

/// One team-mate's latest state.
#[derive(Debug, Default)]
struct Slot {
    /// Even: stable; odd: being written.
    seq: AtomicU32,
    /// MAVLink system id (0: free).
    sys: AtomicU32,
    /// When it was heard, CLOCK_MONOTONIC ns.
    heard_ns: AtomicU64,
    /// Position then velocity, local NED, f32 bits.
    values: [AtomicU32; 6],
}

/// The latest state of each team-mate heard.
#[derive(Debug, Default)]
pub struct TeamMates {
    slots: [Slot; MAX_MATES],
}

impl TeamMates {
    /// Nobody heard yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// Records team-mate `sys`'s state heard at `now_ns`; non-finite states are dropped. One
    /// writer only (the client task).
    pub fn update(&self, sys: u8, state: MoverNed, now_ns: u64) {
        let values = [
            state.pos_ned_m[0],
            state.pos_ned_m[1],
            state.pos_ned_m[2],
            state.vel_ned_m_s[0],
            state.vel_ned_m_s[1],
            state.vel_ned_m_s[2],
        ];
        if sys == 0 || !values.iter().all(|v| v.is_finite()) {
            return;
        }
        let id = u32::from(sys);
        let slot = self
            .slots
            .iter()
            .find(|s| s.sys.load(Ordering::Relaxed) == id)
            .or_else(|| {
                self.slots
                    .iter()
                    .find(|s| s.sys.load(Ordering::Relaxed) == 0)
            });
        let Some(slot) = slot else { return };
        let s = slot.seq.load(Ordering::Relaxed);
        slot.seq.store(s.wrapping_add(1), Ordering::Relaxed);
        fence(Ordering::Release);
        slot.sys.store(id, Ordering::Relaxed);
        slot.heard_ns.store(now_ns, Ordering::Relaxed);
        for (a, v) in slot.values.iter().zip(values) {
            a.store(v.to_bits(), Ordering::Relaxed);
        }
        slot.seq.store(s.wrapping_add(2), Ordering::Release);
    }

    /// Writes the team-mates heard within `max_age_ns` of `now_ns` into `out` (as many as fit)
    /// and returns how many. A slot being written at that instant is skipped this time.
    pub fn snapshot(&self, now_ns: u64, max_age_ns: u64, out: &mut [MoverNed]) -> usize {
        let mut n = 0;
        for slot in &self.slots {
            if n == out.len() {
                break;
            }
            let s1 = slot.seq.load(Ordering::Acquire);
            if s1 % 2 == 1 {
                continue;
            }
            let sys = slot.sys.load(Ordering::Relaxed);
            let heard = slot.heard_ns.load(Ordering::Relaxed);
            let v: [f32; 6] =
                std::array::from_fn(|k| f32::from_bits(slot.values[k].load(Ordering::Relaxed)));
            fence(Ordering::Acquire);
            if slot.seq.load(Ordering::Relaxed) != s1 || sys == 0 {
                continue;
            }
            if now_ns.saturating_sub(heard) > max_age_ns
                || heard > now_ns.saturating_add(max_age_ns)
            {
                continue;
            }
            out[n] = MoverNed {
                pos_ned_m: [v[0], v[1], v[2]],
                vel_ned_m_s: [v[3], v[4], v[5]],
            };
            n += 1;
        }
        n
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(n: f32) -> MoverNed {
        MoverNed {
            pos_ned_m: [n, 0.0, -1.5],
            vel_ned_m_s: [0.1, 0.0, 0.0],
        }
    }

    #[test]
    fn keeps_the_latest_per_team_mate_and_forgets_the_silent() {
        let m = TeamMates::new();
        let mut out = [MoverNed::default(); 4];
        assert_eq!(m.snapshot(0, 1_000, &mut out), 0);
        m.update(52, at(1.0), 100);
        m.update(53, at(2.0), 100);
        m.update(52, at(3.0), 200);
        m.update(
            54,
            MoverNed {
                pos_ned_m: [f32::NAN; 3],
                ..at(0.0)
            },
            200,
        );
        m.update(0, at(9.0), 200);
        assert_eq!(m.snapshot(300, 1_000, &mut out), 2);
        assert_eq!(out[0], at(3.0));
        assert_eq!(out[1], at(2.0));
        // 53 last heard at 100: too old at 1_150 with a 1_000 ns horizon.
        assert_eq!(m.snapshot(1_150, 1_000, &mut out), 1);
        assert_eq!(out[0], at(3.0));
        // No room: as many as fit.
        assert_eq!(m.snapshot(300, 1_000, &mut out[..1]), 1);
    }

    #[test]
    fn a_reader_beside_the_writer_sees_whole_states() {
        use std::sync::atomic::AtomicBool;
        let m = std::sync::Arc::new(TeamMates::new());
        let stop = std::sync::Arc::new(AtomicBool::new(false));
        // The writer writes until the reader has read enough: a fixed number of writes could
        // all be done before the reader starts (optimised, 100 000 took under a millisecond,
        // and the test then read nothing).
        let writer = {
            let (w, stop) = (m.clone(), stop.clone());
            std::thread::spawn(move || {
                let mut i = 0u32;
                while !stop.load(Ordering::Relaxed) {
                    let x = (i % 1_000_000) as f32;
                    w.update(
                        52,
                        MoverNed {
                            pos_ned_m: [x, x, x],
                            vel_ned_m_s: [x, x, x],
                        },
                        u64::from(i),
                    );
                    i = i.wrapping_add(1);
                }
                i
            })
        };
        let mut out = [MoverNed::default(); 1];
        let (mut seen, mut values) = (0, std::collections::BTreeSet::new());
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
        while (seen < 1_000 || values.len() < 10) && std::time::Instant::now() < deadline {
            if m.snapshot(u64::MAX / 2, u64::MAX, &mut out) == 1 {
                let x = out[0].pos_ned_m[0];
                assert!(
                    out[0]
                        .pos_ned_m
                        .iter()
                        .chain(&out[0].vel_ned_m_s)
                        .all(|v| *v == x),
                    "a torn state: {:?}",
                    out[0]
                );
                seen += 1;
                values.insert(x.to_bits());
            }
        }
        stop.store(true, Ordering::Relaxed);
        let writes = writer.join().expect("writer");
        // Whole states, read while the writer wrote (several different ones).
        assert!(
            seen >= 1_000 && values.len() >= 10,
            "{seen} reads, {} values, {writes} writes",
            values.len()
        );
    }
}
