//! The model crate's error type. Every variant names what was wrong and where (file,
//! tensor, field, expected vs. found) so a user can fix the input without reading code.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("unknown preset {name:?}; known presets: {}", known.join(", "))]
    UnknownPreset { name: String, known: Vec<String> },
    #[error("invalid model config ({origin}): {message}")]
    Config { origin: String, message: String },
    #[error("invalid observation: {0}")]
    Observation(String),
    #[error("checkpoint {}: {message}", dir.display())]
    Checkpoint { dir: PathBuf, message: String },
    #[error(transparent)]
    Fs(#[from] avavla_fs::FsError),
    #[error("tokenizer: {0}")]
    Tokenizer(String),
    #[error("{0}")]
    Unsupported(String),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

pub type Result<T> = std::result::Result<T, ModelError>;

impl ModelError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        ModelError::Fs(avavla_fs::FsError::io(path, source))
    }
}
