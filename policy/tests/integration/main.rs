//! The embedded inference checked against candle, and the learners' networks.
//! One binary per crate: each test file is a module here, so the workspace links a
//! handful of test binaries rather than one per file (CI time, issue 30).

mod common;
mod gat_parity;
mod learners;
mod parity;
