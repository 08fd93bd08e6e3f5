//! Cross-crate tests: the bridge against the SITL, the conformance suite, lockstep.
//! One binary per crate: each test file is a module here, so the workspace links a
//! handful of test binaries rather than one per file (CI time, issue 30).

mod bridge_sitl;
mod conformance;
mod lockstep;
mod scripts;
mod util;
