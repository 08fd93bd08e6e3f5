//! The launcher's end-to-end tests: `sar` and `flight` as a user runs them.
//! One binary per crate: each test file is a module here, so the workspace links a
//! handful of test binaries rather than one per file (CI time, issue 30).

mod aarch64;
mod common;
mod doctor;
mod follow;
mod hil_bench;
mod mission;
mod ros2;
mod team;
mod validate;
