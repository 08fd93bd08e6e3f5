//! The onboard binary and the decision rate.
//! One binary per crate: each test file is a module here, so the workspace links a
//! handful of test binaries rather than one per file (CI time, issue 30).

mod decision_rate;
mod onboard;
