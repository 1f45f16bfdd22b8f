//! The trainer's error type. Errors from the data and model crates are wrapped unchanged
//! (they already name the file and field); the trainer's own variants name the config
//! file and key, the checkpoint file, or the dataset/model mismatch, so that a failed run
//! can be fixed from the message alone.

use std::path::PathBuf;

use avavla_data::DataError;
use avavla_fs::FsError;
use avavla_model::ModelError;

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// A training config that does not parse or does not validate.
    #[error("invalid training config ({origin}): {message}")]
    Config { origin: String, message: String },

    /// The dataset and the model (or the training options) do not fit together.
    #[error("{context}: {message}")]
    Mismatch { context: String, message: String },

    /// A training checkpoint (or output folder) that cannot be used as it is.
    #[error("checkpoint {}: {message}", path.display())]
    Checkpoint { path: PathBuf, message: String },

    #[error(transparent)]
    Fs(#[from] FsError),

    #[error(transparent)]
    Data(#[from] DataError),

    #[error(transparent)]
    Model(#[from] ModelError),

    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

pub type Result<T, E = TrainError> = std::result::Result<T, E>;

impl TrainError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        TrainError::Fs(FsError::io(path, source))
    }

    pub(crate) fn checkpoint(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        TrainError::Checkpoint {
            path: path.into(),
            message: message.into(),
        }
    }

    pub(crate) fn mismatch(context: impl Into<String>, message: impl Into<String>) -> Self {
        TrainError::Mismatch {
            context: context.into(),
            message: message.into(),
        }
    }
}
