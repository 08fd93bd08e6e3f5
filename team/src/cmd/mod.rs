//! `team`'s commands, one module each (as `sar`'s): each has its `Args` (clap) and its
//! `run`; `main.rs` only parses and dispatches.

use anyhow::Context;

pub mod compare;
pub mod scale;
pub mod server;

/// The learned allocator from `path`, or the bundled one.
pub fn load_gat(path: Option<&std::path::Path>) -> anyhow::Result<team::gat::Gat> {
    Ok(match path {
        Some(p) => team::gat::Gat::load(p)
            .with_context(|| format!("learned allocator `{}`", p.display()))?,
        None => team::gat::Gat::bundled().context("bundled learned allocator")?,
    })
}
