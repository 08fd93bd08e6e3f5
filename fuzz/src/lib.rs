//! Fuzzing on the stable toolchain: a seeded mutation engine and one target per boundary that
//! takes outside input. Each target gets random inputs and inputs mutated from a corpus of
//! valid ones (bit flips, interesting bytes, inserted, deleted, duplicated and spliced ranges,
//! truncation, and frames joined into one datagram). Every input runs under `catch_unwind`,
//! so a panic is counted and its input kept, and the campaign goes on.
//!
//! Why not cargo-fuzz or AFL: both need a nightly compiler or an instrumenting toolchain that
//! this project's machines do not have. What this engine lacks against them is coverage
//! feedback; it makes up for part of it with structure-aware corpora (frames of every MAVLink
//! message with a valid CRC and random payloads, so they get past the decoder into the
//! handlers).

pub mod targets;

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::time::{Duration, Instant};
use world::rng::Rng;

/// One boundary under test.
pub trait Target {
    /// Name on the command line.
    fn name(&self) -> &'static str;
    /// Valid inputs to mutate from.
    fn corpus(&mut self, rng: &mut Rng) -> Vec<Vec<u8>>;
    /// Feeds one input. A panic is a failure; anything else (refusal, error) is fine.
    fn run(&mut self, input: &[u8]);
    /// Checked once at the end: false if the target broke in a way `run` could not report
    /// (a server task that died).
    fn healthy(&mut self) -> bool {
        true
    }
}

/// What a campaign did.
#[derive(Debug, Clone, Default)]
pub struct Outcome {
    /// Inputs fed.
    pub tried: u64,
    /// Inputs that made the target panic (the first 20 kept).
    pub failures: Vec<Vec<u8>>,
    /// Panics in all.
    pub panics: u64,
    /// The target reported itself broken at the end.
    pub unhealthy: bool,
    /// Wall clock.
    pub elapsed: Duration,
}

impl Outcome {
    /// Inputs per second.
    pub fn rate(&self) -> f64 {
        self.tried as f64 / self.elapsed.as_secs_f64().max(1e-9)
    }
}

/// Bytes that break parsers more often than random ones.
const INTERESTING: [u8; 10] = [0x00, 0x01, 0x7F, 0x80, 0xFF, 0xFD, 0xFE, 0x0A, b'"', b'['];

/// Mutates `input` in place with 1-4 random operations, `corpus` for splicing.
pub fn mutate(rng: &mut Rng, input: &mut Vec<u8>, corpus: &[Vec<u8>]) {
    let ops = 1 + rng.next_u64() % 4;
    for _ in 0..ops {
        let len = input.len();
        let at = |rng: &mut Rng, n: usize| (rng.next_u64() % (n.max(1) as u64)) as usize;
        match rng.next_u64() % 9 {
            0 if len > 0 => {
                let i = at(rng, len);
                input[i] ^= 1 << (rng.next_u64() % 8);
            }
            1 if len > 0 => {
                let i = at(rng, len);
                input[i] = rng.next_u64() as u8;
            }
            2 if len > 0 => {
                let i = at(rng, len);
                input[i] = INTERESTING[at(rng, INTERESTING.len())];
            }
            3 => {
                let i = at(rng, len + 1);
                let n = 1 + at(rng, 16);
                let bytes: Vec<u8> = (0..n).map(|_| rng.next_u64() as u8).collect();
                input.splice(i..i, bytes);
            }
            4 if len > 0 => {
                let i = at(rng, len);
                let n = 1 + at(rng, (len - i).min(32));
                input.drain(i..(i + n).min(len));
            }
            5 if len > 0 => {
                let i = at(rng, len);
                let n = 1 + at(rng, (len - i).min(32));
                let copy = input[i..(i + n).min(len)].to_vec();
                let j = at(rng, len + 1);
                input.splice(j..j, copy);
            }
            6 if !corpus.is_empty() => {
                // Splice a piece of another valid input in.
                let other = &corpus[at(rng, corpus.len())];
                if !other.is_empty() {
                    let i = at(rng, other.len());
                    let n = 1 + at(rng, other.len() - i);
                    let j = at(rng, len + 1);
                    input.splice(j..j, other[i..i + n].iter().copied());
                }
            }
            7 if len > 0 => input.truncate(at(rng, len)),
            8 if !corpus.is_empty() => {
                // Join another whole input: two frames in one datagram.
                input.extend_from_slice(&corpus[at(rng, corpus.len())]);
            }
            _ => {}
        }
    }
}

/// Runs `iterations` inputs against `target`, seeded by `seed`: one in eight is random bytes,
/// the rest mutated corpus entries (one in sixteen unmutated). `progress` is called every
/// 4096 inputs with the count so far.
pub fn campaign(
    target: &mut dyn Target,
    iterations: u64,
    seed: u64,
    mut progress: impl FnMut(u64),
) -> Outcome {
    let mut rng = Rng::new(seed ^ 0xF0_22ED);
    let corpus = target.corpus(&mut rng);
    let start = Instant::now();
    let mut out = Outcome::default();
    let mut input = Vec::with_capacity(1024);
    for i in 0..iterations {
        input.clear();
        match (rng.next_u64() % 16, corpus.is_empty()) {
            (0 | 1, _) | (_, true) => {
                let n = (rng.next_u64() % 600) as usize;
                input.extend((0..n).map(|_| rng.next_u64() as u8));
            }
            (2, false) => {
                input.extend_from_slice(&corpus[(rng.next_u64() % corpus.len() as u64) as usize]);
            }
            _ => {
                input.extend_from_slice(&corpus[(rng.next_u64() % corpus.len() as u64) as usize]);
                mutate(&mut rng, &mut input, &corpus);
            }
        }
        if catch_unwind(AssertUnwindSafe(|| target.run(&input))).is_err() {
            out.panics += 1;
            if out.failures.len() < 20 {
                out.failures.push(input.clone());
            }
        }
        out.tried += 1;
        if i % 4096 == 4095 {
            progress(out.tried);
        }
    }
    out.unhealthy = !target.healthy();
    out.elapsed = start.elapsed();
    out
}
