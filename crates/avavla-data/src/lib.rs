//! `avavla_data`: episode datasets for AVA-VLA training.
//!
//! - [`lerobot`]: reader and writer of the LeRobot v3.0 on-disk format (parquet with PNG
//!   images; the reader also decodes video cameras: AV1 in pure Rust, other codecs with the
//!   `ffmpeg` feature; v2.1 read too), with a [`FeatureMap`] naming which features are the
//!   cameras, the proprio state and the action.
//! - [`windows`]: training windows of `T` consecutive policy steps, one every `L_c` frames,
//!   each with its chunk target and padding mask; deterministic shuffling and batching.
//! - [`rgb`]: decoded camera frames ([`RgbImage`]) and their resize.
//! - [`stats`]: q01/q99 (and min/max/mean/std) statistics in OpenVLA's
//!   `dataset_statistics.json` layout, and the q01/q99 normalisation of OpenVLA-OFT.
//! - `summary` (crate-private): the per-feature statistics LeRobot records about a
//!   dataset (`meta/stats.json`), and the quantiles both use.
//! - [`error`]: the error type; every message names the file and the field.

pub mod error;
pub mod lerobot;
pub mod rgb;
pub mod stats;
pub(crate) mod summary;
pub mod windows;

pub use error::{DataError, Result};
pub use lerobot::reader::{CameraFrames, Dataset, EpisodeData, ReadOptions, RgbImage};
pub use lerobot::video::VideoSegment;
pub use lerobot::writer::{CameraSpec, FrameRecord, LeRobotWriter, WriterConfig};
pub use lerobot::{Feature, FeatureMap, Info};
pub use stats::{DatasetStatistics, FeatureStats, UnnormStatistics, STATISTICS_FILE};
pub use windows::{Window, WindowConfig, WindowRef, WindowSampler, WindowStep};
