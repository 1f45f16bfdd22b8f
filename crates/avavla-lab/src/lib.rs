//! avavla-lab: the research jobs on the built-in simulator, apart from the library crates
//! a user builds on.
//!
//! [`ablation`] says what the quickstart compares and with which recipe (the committed
//! `configs/train/quickstart.toml`), [`quickstart`] runs it and [`report`] writes its
//! files; [`probe`] asks whether a preset can learn where an object is in its images, on
//! the scenes of [`probe_scene`]; [`pretrain`] makes the quickstart's pretrained base.

pub mod ablation;
pub mod pretrain;
pub mod probe;
pub mod probe_scene;
pub mod quickstart;
pub mod report;
