//! Training the guidance policy (issue 5, in progress): the lockstep environment and the
//! rewards. The TD3 trainer that uses them is not written yet.

pub mod env;
pub mod reward;
