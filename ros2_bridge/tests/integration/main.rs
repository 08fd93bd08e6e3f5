//! The bridge's integration tests, one binary (CI time: each test binary links RustDDS).

mod cyclone;
mod play;
