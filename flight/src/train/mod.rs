//! Training the guidance policy with TD3 (issue 5): the lockstep environment ([`env`]), the
//! rewards ([`reward`]), the candle networks ([`nets`]), TD3 ([`td3`]), the training loop
//! ([`trainer`]), the validation protocol ([`validate`]) and the learning-curve plots
//! ([`plot`]).

pub mod env;
pub mod nets;
pub mod plot;
pub mod reward;
pub mod td3;
pub mod trainer;
pub mod validate;
