//! avavla-train: training AVA-VLA (and its OpenVLA-OFT baseline) on LeRobot datasets.
//!
//! Truncated BPTT over windows of T policy steps with the paper's loss (masked L1 on the
//! action chunks plus lambda |mean(omega) - c|), AdamW or Muon with warm-up and cosine decay,
//! gradient clipping and accumulation, optional LoRA, atomic checkpoints that resume bit
//! for bit, JSONL metrics and a PNG of the curves.
//!
//! Modules: [`config`] (the TOML config), [`batch`] (dataset -> window tensors),
//! [`loss`] (objective and unroll), [`grounding`] (the colour-word grounding loss),
//! [`optim`] (AdamW, Muon, schedule, clipping), [`params`] (trained / frozen parameters,
//! the model builder), [`lora`] (adapters), [`checkpoint`] (training checkpoints, resume
//! and `merge`), [`trainer`] (the loop), [`metrics`] (the metrics log), [`plot`] (the
//! curves), [`error`].
//!
//! Entry points for a CLI: [`train`] (`avavla train --config FILE --data DIR --out DIR
//! [--resume]`, with [`TrainConfig::load`]) and [`merge`] (`avavla merge --checkpoint DIR
//! --out DIR`); [`train_dataset`] trains on an opened dataset, quietly if asked.

pub mod batch;
pub mod checkpoint;
pub mod config;
pub mod error;
pub mod frames;
pub mod grounding;
pub mod lora;
pub mod loss;
pub mod metrics;
pub mod optim;
pub mod params;
pub mod plot;
pub mod trainer;

pub use checkpoint::merge;
pub use config::{DataConfig, LoraConfig, LoraGroup, ModelSource, TrainConfig};
pub use error::{Result, TrainError};
pub use metrics::Metrics;
pub use trainer::{train, train_dataset, TrainOptions, TrainSummary};
