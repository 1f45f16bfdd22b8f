//! The quickstart's pretrained base: the `quickstart` preset (OFT variant) trained once on
//! the simulator's reaching scenes (`avavla_sim::reach`, not an evaluation task), which
//! every quickstart variant fine-tunes from, as the paper's variants all start from
//! OpenVLA.
//!
//! Why a base: trained from a random init on the quickstart's demonstrations, no variant
//! learned which object the instruction names (the first-chunk L1 to the expert stayed at
//! the no-information level whatever the data size or the steps); the same from-scratch
//! path learned it on fresh scenes given some 16,000 of them (see `avavla probe --scene
//! sim`), several times what the quickstart's budget can train. The pretraining is
//! [`crate::probe`]'s policy read-out on [`SimScenes::Reach`]: the first two
//! action dimensions of every chunk step predict where the named object lies from the
//! fingertip, with the colour-word grounding loss beside it. The whole model path is
//! trained (vision, projector, LLM, action head); the fine-tune then relearns what the
//! action head outputs.
//!
//! The committed base (`assets/quickstart-base/`, written by `avavla pretrain`) is
//! embedded in the binary, so a quickstart needs no file beside it.

use std::path::{Path, PathBuf};

use crate::probe::{self, ProbeOptions, ProbeRow, Readout};
use anyhow::Context;
use avavla_model::VlaConfig;
use avavla_train::config::{OptimizerKind, DEFAULT_MUON_LR};
use candle_core::Device;

use crate::ablation::{recipe, PRESET};
use crate::probe_scene::SimScenes;

/// The committed base's recipe: `avavla pretrain`'s defaults.
pub const STEPS: usize = 2000;
pub const BATCH: usize = 16;
pub const LR: f64 = 1e-3;

/// The files of the committed base.
const BASE_FILES: [(&str, &[u8]); 3] = [
    (
        "config.toml",
        include_bytes!("../../../assets/quickstart-base/config.toml"),
    ),
    (
        "model.safetensors",
        include_bytes!("../../../assets/quickstart-base/model.safetensors"),
    ),
    (
        "tokenizer.json",
        include_bytes!("../../../assets/quickstart-base/tokenizer.json"),
    ),
];

/// The base's model config: the preset as the OFT baseline (the AVA module and the state
/// MLP are fresh in every fine-tune that uses them).
pub fn base_config() -> anyhow::Result<VlaConfig> {
    let mut cfg = VlaConfig::preset(PRESET)?;
    (cfg.use_ava, cfg.state_init) = (false, false);
    Ok(cfg)
}

/// Pretrains a base into `out` (a model checkpoint directory).
pub fn pretrain(
    out: &Path,
    steps: usize,
    batch: usize,
    seed: u64,
    quiet: bool,
    device: &Device,
) -> anyhow::Result<ProbeRow> {
    let cfg = base_config()?;
    let grounding = recipe()?.grounding.map(|g| g.weight);
    let opts = ProbeOptions {
        steps,
        batch,
        lr: LR,
        muon_lr: DEFAULT_MUON_LR,
        optimizer: OptimizerKind::Muon,
        seed,
        grounding,
        save: Some(out.to_path_buf()),
        quiet,
        device: device.clone(),
    };
    Ok(probe::run(
        &cfg,
        Readout::Policy,
        &opts,
        &mut SimScenes::Reach,
    )?)
}

/// Writes the committed base into `dir` and returns it.
pub fn write_base(dir: &Path) -> anyhow::Result<PathBuf> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    for (name, bytes) in BASE_FILES {
        let path = dir.join(name);
        std::fs::write(&path, bytes).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(dir.to_path_buf())
}
