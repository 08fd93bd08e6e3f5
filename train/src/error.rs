//! Why training could not run: the crate's error types, below every module that returns them
//! (the learners and the trainer that drives them), so no module cycle runs through them.

use crate::env::EnvError;
use policy::net::batch::BatchError;
use std::path::{Path, PathBuf};

/// Why training could not run.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TrainError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// Path.
        path: PathBuf,
        /// Underlying error.
        source: std::io::Error,
    },
    /// The configuration is wrong; the message names the field.
    #[error("training config: {0}")]
    Config(String),
    /// A map did not load.
    #[error("map {path}: {source}")]
    Map {
        /// Path.
        path: PathBuf,
        /// Underlying error.
        source: world::MapError,
    },
    /// The environment refused.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// The networks.
    #[error(transparent)]
    Net(#[from] Td3Error),
    /// Exported weights that the embedded inference refuses (a bug, reported, not hidden).
    #[error("exported weights: {0}")]
    Export(String),
    /// The learning curve could not be drawn.
    #[error("learning-curve plot: {0}")]
    Plot(#[from] plots::PlotError),
    /// A checkpoint that does not fit this configuration.
    #[error("checkpoint {path}: {reason}")]
    Checkpoint {
        /// Path.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

pub(crate) fn io(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Why an agent cannot be built or restored.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Td3Error {
    /// The architecture has no batched passes.
    #[error(transparent)]
    Net(#[from] BatchError),
    /// A tensor in a checkpoint is missing or has the wrong size.
    #[error("checkpoint tensor `{0}` is missing or has the wrong shape")]
    Checkpoint(String),
}
