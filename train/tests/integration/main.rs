//! Training, the GAT's training and the safety regressions.
//! One binary per crate: each test file is a module here, so the workspace links a
//! handful of test binaries rather than one per file (CI time, issue 30).

mod gat;
mod reference;
mod safety_regressions;
mod train;
