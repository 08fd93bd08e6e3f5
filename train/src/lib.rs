//! Training the guidance policy: the lockstep environment ([`env`]), the rewards
//! ([`reward`]), TD3 over `policy::net::batch` networks ([`td3`]) and the other learners on
//! the same environment ([`learner`]: [`sac`], [`ppo`], [`dqn`], [`fuzzy`]), the training loop
//! ([`trainer`]) with its learning curve (drawn by the desk-side `plots` crate), and the
//! validation protocol ([`validate`]); one policy copied to a team, scored in lockstep
//! ([`team_copy`]). The errors ([`error`]) sit below the learners and the trainer.
//!
//! Its own crate so that the plotting and the progress bars are compiled only here and in the
//! launcher (candle only for the tests and benchmarks that check TD3 against it): the onboard
//! binary (`flight`) links none of them. It uses the flight crate's estimator and
//! safety layer, and `sitl`'s vehicle model, so training steps the same stages that fly.

pub mod dqn;
pub mod env;
pub mod error;
pub mod falsify;
pub mod fuzzy;
pub mod gat;
pub mod learner;
pub mod movers;
pub mod ppo;
pub mod reward;
pub mod sac;
pub mod td3;
pub mod team_copy;
pub mod trainer;
pub mod validate;
