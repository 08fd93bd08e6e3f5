//! The stack on one machine (`sar`): the main job (the bundled SITL as a child process, the
//! onboard process in this one), the SITL on its own, training and validation, and the
//! post-flight altitude evaluation against the SITL's truth. This is the crate that may
//! compose the onboard side with the simulator side; the onboard binary (`flight`) does not.
//!
//! - [`launch`]: the SITL as a child process.
//! - [`altitude_eval`]: a flight log's altitude against the SITL's truth log.

pub mod altitude_eval;
pub mod launch;
