//! Training the guidance policy with TD3: the lockstep environment ([`env`]), the rewards
//! ([`reward`]), TD3 over `policy::net::batch` networks ([`td3`]), the training loop
//! ([`trainer`]), the validation protocol ([`validate`]) and the learning-curve plots
//! ([`plot`]).
//!
//! Its own crate so that the plots and the progress bars are compiled only here (candle only
//! for the tests and benchmarks that check TD3 against it): the onboard binary (`flight`)
//! links none of them. It uses the flight crate's estimator and
//! safety layer, and `sitl`'s vehicle model, so training steps the same stages that fly.

pub mod env;
pub mod plot;
pub mod reward;
pub mod td3;
pub mod trainer;
pub mod validate;
