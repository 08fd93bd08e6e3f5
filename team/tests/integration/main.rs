//! The team layer's tests: allocators, arenas, the server and its client, signing.
//! One binary per crate: each test file is a module here, so the workspace links a
//! handful of test binaries rather than one per file (CI time, issue 30).

mod allocators;
mod arenas;
mod client;
mod common;
mod server;
mod signing;
