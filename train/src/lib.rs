//! Training the guidance policy with TD3: the lockstep environment ([`env`]), the rewards
//! ([`reward`]), TD3 over `policy::net::batch` networks ([`td3`]), the training loop
//! ([`trainer`]) with its learning curve (drawn by the desk-side `plots` crate), and the
//! validation protocol ([`validate`]).
//!
//! Its own crate so that the plotting and the progress bars are compiled only here and in the
//! launcher (candle only for the tests and benchmarks that check TD3 against it): the onboard
//! binary (`flight`) links none of them. It uses the flight crate's estimator and
//! safety layer, and `sitl`'s vehicle model, so training steps the same stages that fly.

pub mod env;
pub mod gat;
pub mod reward;
pub mod td3;
pub mod trainer;
pub mod validate;
