//! avavla-model: AVA-VLA and its OpenVLA-OFT baseline on candle.
//!
//! Layout mirrors the model: [`vit`] (dual-branch vision backbone), [`projector`] (vision
//! and proprio projectors), [`llm`] (bidirectional Llama / Qwen2 decoder with the AVA
//! attention modulation), [`ava`] (the Active Visual Attention module V), [`action_head`]
//! (MLPResNet L1 head), [`vla`] (assembly of one step on a batch, token pruning),
//! [`policy`] (the recurrent policy step used by evaluation and serving), [`checkpoint`]
//! (directories, parameter creation, validation), [`hf`] (OpenVLA-OFT's HF checkpoint
//! directories as they are published), [`tokenizer`], [`config`], [`ops`]
//! (numeric building blocks) and [`bench`] (FLOPs and latency).

pub mod action_head;
pub mod ava;
pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod error;
pub mod hf;
pub mod host;
pub mod llm;
pub mod ops;
pub mod policy;
pub mod processor;
pub mod projector;
pub mod tokenizer;
pub mod vit;
pub mod vla;

pub use avavla_data::RgbImage;
pub use config::VlaConfig;
pub use error::{ModelError, Result};
pub use policy::{EpisodeState, Observation, PatchGrid, Policy, StepOptions, StepOutput, VlaModel};
pub use processor::PolicyProcessor;
pub use tokenizer::PromptTokenizer;
