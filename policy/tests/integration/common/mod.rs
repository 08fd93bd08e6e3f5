//! Shared test helpers.
pub mod candle_ref;
