//! The crate's one error type. Every variant that can come from user data carries the file
//! it came from and the key, column or field inside it, and where a value was wrong, what
//! was expected and what was found, so that a bad dataset can be fixed from the message
//! alone. Nothing in this crate panics on user data; it returns one of these instead.

use std::path::{Path, PathBuf};

use arrow::error::ArrowError;
use avavla_fs::FsError;
use parquet::errors::ParquetError;

/// Errors of the dataset reader, writer, window sampler and statistics.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// A file or folder that the format requires is not there.
    #[error("{}: missing ({what})", path.display())]
    MissingFile { path: PathBuf, what: String },

    /// Reading, writing or renaming failed at the operating-system level, or a JSON file
    /// does not parse at all.
    #[error(transparent)]
    Fs(#[from] FsError),

    /// A required key of a JSON document is absent.
    #[error("{}: missing key \"{key}\"", path.display())]
    MissingKey { path: PathBuf, key: String },

    /// A key, field or value holds something other than what the format allows.
    #[error("{}: {field}: expected {expected}, found {found}", path.display())]
    Invalid {
        path: PathBuf,
        field: String,
        expected: String,
        found: String,
    },

    /// The dataset declares a LeRobot codebase version this reader does not read.
    #[error(
        "{}: codebase_version: expected \"v3.0\" or \"v2.1\", found \"{found}\" \
         (LeRobot {found} datasets are not supported yet; convert them with lerobot's \
         converters to v3.0)",
        path.display()
    )]
    UnsupportedVersion { path: PathBuf, found: String },

    /// The file is not a readable parquet file (wrong magic, corrupt footer, truncated).
    #[error("{}: not a parquet file or corrupt ({source})", path.display())]
    Parquet {
        path: PathBuf,
        #[source]
        source: parquet::errors::ParquetError,
    },

    /// An Arrow-level failure while assembling or decoding record batches of a file.
    #[error("{}: {source}", path.display())]
    Arrow {
        path: PathBuf,
        #[source]
        source: arrow::error::ArrowError,
    },

    /// A parquet file lacks a column the format requires.
    #[error("{}: missing column \"{column}\" (present: {present})", path.display())]
    MissingColumn {
        path: PathBuf,
        column: String,
        present: String,
    },

    /// A parquet column has the wrong Arrow type.
    #[error("{}: column \"{column}\": expected {expected}, found {found}", path.display())]
    ColumnType {
        path: PathBuf,
        column: String,
        expected: String,
        found: String,
    },

    /// An image cell that is not a decodable PNG (or has the wrong size).
    #[error(
        "{}: column \"{column}\": episode {episode} frame {frame}: {message}",
        path.display()
    )]
    Image {
        path: PathBuf,
        column: String,
        episode: u64,
        frame: usize,
        message: String,
    },

    /// A key of the feature map (config) names no feature of the dataset.
    #[error(
        "{}: feature map {role} \"{key}\" is not a feature of the dataset (features: {available})",
        path.display()
    )]
    FeatureMapKey {
        path: PathBuf,
        role: String,
        key: String,
        available: String,
    },

    /// A caller passed arguments that cannot work (wrong lengths, zero sizes, bad indices).
    #[error("{context}: {message}")]
    InvalidInput { context: String, message: String },
}

/// Result alias used throughout the crate.
pub type Result<T, E = DataError> = std::result::Result<T, E>;

impl DataError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        DataError::Fs(FsError::io(path, source))
    }

    pub(crate) fn json(path: &Path, source: serde_json::Error) -> Self {
        DataError::Fs(FsError::json(path, source))
    }

    pub(crate) fn invalid(
        path: &Path,
        field: impl Into<String>,
        expected: impl Into<String>,
        found: impl Into<String>,
    ) -> Self {
        DataError::Invalid {
            path: path.to_path_buf(),
            field: field.into(),
            expected: expected.into(),
            found: found.into(),
        }
    }

    pub(crate) fn input(context: impl Into<String>, message: impl Into<String>) -> Self {
        DataError::InvalidInput {
            context: context.into(),
            message: message.into(),
        }
    }
}

/// Maps a failure to open or read `path`: a missing file becomes [`DataError::MissingFile`]
/// saying `what` it is, anything else an I/O error.
pub(crate) fn missing_or_io<'a>(
    path: &'a Path,
    what: &'a str,
) -> impl FnOnce(std::io::Error) -> DataError + 'a {
    move |e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            DataError::MissingFile {
                path: path.to_path_buf(),
                what: what.into(),
            }
        } else {
            DataError::io(path, e)
        }
    }
}

/// Maps a parquet failure on `path` to [`DataError::Parquet`].
pub(crate) fn parquet_error(path: &Path) -> impl Fn(ParquetError) -> DataError + '_ {
    |source| DataError::Parquet {
        path: path.to_path_buf(),
        source,
    }
}

/// Maps an Arrow failure on `path` to [`DataError::Arrow`].
pub(crate) fn arrow_error(path: &Path) -> impl Fn(ArrowError) -> DataError + '_ {
    |source| DataError::Arrow {
        path: path.to_path_buf(),
        source,
    }
}
