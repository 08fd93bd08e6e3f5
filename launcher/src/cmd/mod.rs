//! `sar`'s commands, one module each (ripgrep's `crates/core` is the model): each has its
//! `Args` (clap) and its `run`; `main.rs` only parses and dispatches.

use anyhow::Context;
use std::path::Path;

pub mod altitude_report;
pub mod compare_runs;
pub mod falsify;
pub mod mission;
pub mod team_copy;
pub mod train;
pub mod train_gat;
pub mod validate;
pub mod watch;

/// The learned guidance `guidance` names (`trained` or a manifest path); `None` for `apf`.
pub fn learned_guidance(guidance: &str) -> anyhow::Result<Option<policy::net::PolicyGuidance>> {
    if guidance == "apf" {
        return Ok(None);
    }
    let loaded = if guidance == "trained" {
        policy::net::bundled().context("the bundled trained policy")?
    } else {
        policy::net::load(Path::new(guidance))
            .with_context(|| format!("policy manifest {guidance}"))?
    };
    Ok(Some(
        policy::net::PolicyGuidance::new(loaded)
            .with_context(|| format!("policy manifest {guidance}"))?,
    ))
}
