//! The candle reference implementation of the trainer's networks and TD3 (tests and benches).

pub mod candle_nets;
pub mod candle_td3;
