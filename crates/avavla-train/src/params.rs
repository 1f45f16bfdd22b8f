//! The parameter store: which parameters are trained (as candle `Var`s), which are frozen,
//! the LoRA adapters, and the [`Vla`] built from them.
//!
//! The model crate's constructors ask a `VarBuilder` for every parameter by name, so the
//! store hands them a map of named tensors (candle's own map backend): a trained parameter
//! as its `Var`'s tensor (autodiff tracks it, and the model's ops switch to their
//! differentiable forms), a frozen one as a plain tensor, and a LoRA-adapted weight as the
//! graph node W + (alpha / rank) lora_B lora_A computed from the frozen W and the two
//! adapter `Var`s. That node is evaluated when the model is built, so the trainer rebuilds
//! the (cheap, tensors-only) `Vla` after every optimiser step. Without LoRA everything is trained.
//!
//! This module also creates the starting parameters of a run: a seeded random init for a
//! preset, or the tensors of an `init_checkpoint` (avavla's directory or OpenVLA-OFT's as
//! its fine-tuning script writes it; with a fresh AVA module and state MLP B when the
//! checkpoint is an OpenVLA-OFT one without them).

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};

use avavla_model::checkpoint::{
    init_model, parameter_shapes, read_config_and_tokenizer, special_tokens, varmap_tensors,
    SeededInit, WEIGHTS_FILE,
};
use avavla_model::hf;
use avavla_model::vit::{is_film_parameter, unused_checkpoint_prefixes};
use avavla_model::vla::is_ava_addition;
use avavla_model::vla::Vla;
use avavla_model::{PromptTokenizer, VlaConfig};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{Init, VarBuilder, VarMap};

use crate::config::{LoraConfig, TrainConfig};
use crate::error::{Result, TrainError};
use crate::lora::{self, AdapterConfig};

/// An adapted weight's lora_A and lora_B parameter names.
#[derive(Debug, Clone)]
struct AdapterPair {
    lora_a: String,
    lora_b: String,
}

/// Parameters of one model under training.
pub struct ParamStore {
    cfg: VlaConfig,
    tokenizer: PromptTokenizer,
    device: Device,
    /// Trained parameters by name (full parameters and LoRA matrices), in name order.
    trainable: BTreeMap<String, Var>,
    /// Frozen parameters (the groups LoRA adapts).
    frozen: HashMap<String, Tensor>,
    /// Adapted weight name -> its adapter.
    adapters: BTreeMap<String, AdapterPair>,
    lora: Option<AdapterConfig>,
}

impl ParamStore {
    /// Splits `params` (every parameter of `cfg`) into trained and frozen ones following
    /// `lora`. The LoRA matrices come from `adapters` (a resumed run) or, when `None`,
    /// are freshly initialised from `seed`.
    pub fn new(
        cfg: VlaConfig,
        tokenizer: PromptTokenizer,
        params: HashMap<String, Tensor>,
        lora: &LoraConfig,
        adapters: Option<HashMap<String, Tensor>>,
        seed: u64,
        device: &Device,
    ) -> Result<Self> {
        let mut trainable = BTreeMap::new();
        let mut frozen = HashMap::new();
        let mut adapted = BTreeMap::new();
        let lora_cfg = lora.enabled.then(|| AdapterConfig::from_lora(lora));
        for (name, t) in params {
            let t = t.to_dtype(DType::F32)?;
            let in_lora_group =
                lora.enabled && lora::group_of(&name).is_some_and(|g| lora.groups.contains(&g));
            if in_lora_group {
                if lora::is_target(&name) {
                    let (lora_a, lora_b) = lora::adapter_names(&name);
                    adapted.insert(name.clone(), AdapterPair { lora_a, lora_b });
                }
                frozen.insert(name, t.detach());
            } else {
                trainable.insert(name, Var::from_tensor(&t)?);
            }
        }
        let mut store = ParamStore {
            cfg,
            tokenizer,
            device: device.clone(),
            trainable,
            frozen,
            adapters: adapted,
            lora: lora_cfg,
        };
        match adapters {
            Some(saved) => store.insert_adapters(saved)?,
            None => store.init_adapters(seed)?,
        }
        Ok(store)
    }

    /// lora_A = U(+-1/sqrt(in)) (PEFT's kaiming-uniform default), lora_B = 0, seeded per
    /// name.
    fn init_adapters(&mut self, seed: u64) -> Result<()> {
        let Some(lora) = &self.lora else {
            return Ok(());
        };
        let varmap = VarMap::new();
        let vb = VarBuilder::from_backend(
            Box::new(SeededInit::new(varmap.clone(), seed)),
            DType::F32,
            self.device.clone(),
        );
        for (weight, pair) in &self.adapters {
            let (out_dim, in_dim) = self.frozen[weight].dims2()?;
            let bound = 1.0 / (in_dim as f64).sqrt();
            vb.get_with_hints(
                (lora.rank, in_dim),
                &pair.lora_a,
                Init::Uniform {
                    lo: -bound,
                    up: bound,
                },
            )?;
            vb.get_with_hints((out_dim, lora.rank), &pair.lora_b, Init::Const(0.0))?;
        }
        let vars = varmap.data().lock().expect("varmap lock");
        for (name, var) in vars.iter() {
            self.trainable.insert(name.clone(), var.clone());
        }
        Ok(())
    }

    fn insert_adapters(&mut self, mut saved: HashMap<String, Tensor>) -> Result<()> {
        let rank = self.lora.as_ref().map_or(0, |l| l.rank);
        let mut problems = Vec::new();
        for (weight, pair) in &self.adapters {
            let (out_dim, in_dim) = self.frozen[weight].dims2()?;
            for (name, shape) in [
                (&pair.lora_a, [rank, in_dim]),
                (&pair.lora_b, [out_dim, rank]),
            ] {
                match saved.remove(name) {
                    Some(t) if t.dims() == shape => {
                        self.trainable
                            .insert(name.clone(), Var::from_tensor(&t.to_dtype(DType::F32)?)?);
                    }
                    Some(t) => problems.push(format!(
                        "{name}: expected shape {shape:?}, found {:?}",
                        t.dims()
                    )),
                    None => problems.push(format!("missing adapter {name}")),
                }
            }
        }
        let mut extra: Vec<String> = saved.into_keys().collect();
        extra.sort();
        problems.extend(extra.into_iter().map(|k| format!("unexpected adapter {k}")));
        if problems.is_empty() {
            Ok(())
        } else {
            Err(TrainError::mismatch("LoRA adapters", problems.join("; ")))
        }
    }

    pub fn config(&self) -> &VlaConfig {
        &self.cfg
    }

    pub fn tokenizer(&self) -> &PromptTokenizer {
        &self.tokenizer
    }

    /// The trained parameters (what the optimiser updates), in name order.
    pub fn trainable(&self) -> &BTreeMap<String, Var> {
        &self.trainable
    }

    /// The LoRA settings, `None` for full training.
    pub fn adapter_config(&self) -> Option<&AdapterConfig> {
        self.lora.as_ref()
    }

    /// Number of trained scalars and of all scalars (base parameters plus adapters).
    pub fn counts(&self) -> (usize, usize) {
        let trained: usize = self.trainable.values().map(|v| v.elem_count()).sum();
        let frozen: usize = self.frozen.values().map(|t| t.elem_count()).sum();
        (trained, trained + frozen)
    }

    /// Every tensor the model sees, by name: the parameters, and an adapted weight as
    /// W + s lora_B lora_A (the adapter matrices are there too, under their own names).
    fn model_tensors(&self) -> candle_core::Result<HashMap<String, Tensor>> {
        let mut tensors = self.frozen.clone();
        tensors.extend(
            self.trainable
                .iter()
                .map(|(k, v)| (k.clone(), v.as_tensor().clone())),
        );
        if let Some(lora) = &self.lora {
            for (name, pair) in &self.adapters {
                let w = lora::adapted_weight(
                    &self.frozen[name],
                    self.trainable[&pair.lora_a].as_tensor(),
                    self.trainable[&pair.lora_b].as_tensor(),
                    lora.scale(),
                )?;
                tensors.insert(name.clone(), w);
            }
        }
        Ok(tensors)
    }

    /// Builds the model from the current parameter values (see the module docs for why
    /// this happens after every optimiser step).
    pub fn build_vla(&self) -> Result<Vla> {
        let vb = VarBuilder::from_tensors(self.model_tensors()?, DType::F32, &self.device);
        Ok(Vla::new(vb, &self.cfg, special_tokens(&self.tokenizer))?)
    }

    /// What a training checkpoint stores: every base parameter under its model name plus
    /// the LoRA matrices, detached.
    pub fn checkpoint_tensors(&self) -> HashMap<String, Tensor> {
        let mut out: HashMap<String, Tensor> = self
            .frozen
            .iter()
            .map(|(k, t)| (k.clone(), t.detach()))
            .collect();
        out.extend(
            self.trainable
                .iter()
                .map(|(k, v)| (k.clone(), v.as_detached_tensor())),
        );
        out
    }

    /// The model's parameters with every adapter merged in: a plain checkpoint's tensors.
    pub fn merged_tensors(&self) -> Result<HashMap<String, Tensor>> {
        let tensors = self.checkpoint_tensors();
        match &self.lora {
            Some(l) => lora::merge_tensors(tensors, l.scale(), Path::new("(in memory)")),
            None => Ok(tensors),
        }
    }

    /// A parameter store from a training checkpoint directory (config, tokenizer,
    /// `model.safetensors` and, for LoRA, `adapter_config.json`). With LoRA the built model
    /// is the unmerged one the run trained.
    pub fn from_checkpoint_dir(dir: &Path, device: &Device) -> Result<Self> {
        let (cfg, tokenizer) = read_config_and_tokenizer(dir)?;
        let adapter = AdapterConfig::load(dir)?;
        let weights = dir.join(WEIGHTS_FILE);
        let tensors = load_safetensors(&weights, device)?;
        let (adapters, params): (HashMap<_, _>, HashMap<_, _>) = tensors
            .into_iter()
            .partition(|(k, _)| k.contains(".lora_A.") || k.contains(".lora_B."));
        check_parameters(&cfg, &params, &weights)?;
        let lora = match &adapter {
            Some(a) => LoraConfig {
                enabled: true,
                rank: a.rank,
                alpha: a.lora_alpha,
                groups: a.groups.clone(),
            },
            None => LoraConfig::default(),
        };
        if adapter.is_none() && !adapters.is_empty() {
            return Err(TrainError::checkpoint(
                dir,
                format!("{WEIGHTS_FILE} holds LoRA adapters but there is no adapter_config.json"),
            ));
        }
        Self::new(cfg, tokenizer, params, &lora, Some(adapters), 0, device)
    }
}

/// Config, tokenizer and every tensor of an init checkpoint, avavla's directory or
/// OpenVLA-OFT's (at `step`, else its newest), and the path the tensors' errors name.
fn read_init_checkpoint(
    dir: &Path,
    step: Option<u64>,
    device: &Device,
) -> Result<(VlaConfig, PromptTokenizer, HashMap<String, Tensor>, PathBuf)> {
    if hf::is_hf_checkpoint(dir) {
        let opts = hf::HfOptions {
            step,
            ..Default::default()
        };
        let ckpt = hf::HfCheckpoint::open(dir, &opts)?;
        let tensors = ckpt.tensors(device)?;
        return Ok((ckpt.cfg, ckpt.tokenizer, tensors, dir.to_path_buf()));
    }
    if let Some(step) = step {
        return Err(TrainError::checkpoint(
            dir,
            format!(
                "model.init_checkpoint_step = {step}, but this is avavla's layout (one \
                 {WEIGHTS_FILE}, no steps); the step applies to an OpenVLA-OFT directory"
            ),
        ));
    }
    let (cfg, tokenizer) = read_config_and_tokenizer(dir)?;
    let weights = dir.join(WEIGHTS_FILE);
    let tensors = load_safetensors(&weights, device)?;
    Ok((cfg, tokenizer, tensors, weights))
}

/// Reads every tensor of a safetensors file; the error names the file.
pub fn load_safetensors(path: &Path, device: &Device) -> Result<HashMap<String, Tensor>> {
    if !path.is_file() {
        return Err(TrainError::checkpoint(path, "missing"));
    }
    candle_core::safetensors::load(path, device)
        .map_err(|e| TrainError::checkpoint(path, format!("not a readable safetensors file: {e}")))
}

/// Checks that `tensors` holds exactly the parameters of `cfg` with their shapes; the
/// error lists every problem and names `origin`.
pub fn check_parameters(
    cfg: &VlaConfig,
    tensors: &HashMap<String, Tensor>,
    origin: &Path,
) -> Result<()> {
    let mut problems = Vec::new();
    let expected = parameter_shapes(cfg)?;
    for (name, shape) in &expected {
        match tensors.get(name) {
            None => problems.push(format!("missing tensor {name} (expected shape {shape:?})")),
            Some(t) if t.dims() != shape.as_slice() => problems.push(format!(
                "tensor {name}: expected shape {shape:?}, found {:?}",
                t.dims()
            )),
            Some(_) => {}
        }
    }
    let known: HashSet<&str> = expected.iter().map(|(n, _)| n.as_str()).collect();
    let mut extra: Vec<&String> = tensors
        .keys()
        .filter(|k| !known.contains(k.as_str()))
        .collect();
    extra.sort();
    problems.extend(extra.into_iter().map(|k| format!("unexpected tensor {k}")));
    if problems.is_empty() {
        Ok(())
    } else {
        Err(TrainError::checkpoint(origin, problems.join("; ")))
    }
}

/// A run's model config from its starting one: the `[model]` overrides, the center
/// crop that inference applies to a model trained with `[data] random_crop`, and the
/// score head's temperature the training anneals to (`tau_end`), which inference keeps.
fn run_model_config(cfg: &TrainConfig, model_cfg: &mut VlaConfig) -> Result<()> {
    cfg.model.apply_overrides(model_cfg)?;
    model_cfg.processor.center_crop_area = cfg.data.random_crop.then_some(cfg.data.crop_area);
    model_cfg.ava.tau = cfg.tau_end;
    Ok(())
}

/// The model config, tokenizer and starting parameters of a fresh run. A preset gets a
/// word-level tokenizer over `instructions` and a seeded random init; an
/// `init_checkpoint` keeps its own config (plus the overrides) and tokenizer.
pub fn initial_parameters(
    cfg: &TrainConfig,
    instructions: &[String],
    device: &Device,
) -> Result<(VlaConfig, PromptTokenizer, HashMap<String, Tensor>)> {
    if let Some(preset) = &cfg.model.preset {
        let mut model_cfg = VlaConfig::preset(preset)?;
        run_model_config(cfg, &mut model_cfg)?;
        let tokenizer = PromptTokenizer::word_level(instructions.iter().map(String::as_str))?;
        let (_, varmap) = init_model(&model_cfg, &tokenizer, cfg.seed, device)?;
        return Ok((model_cfg, tokenizer, varmap_tensors(&varmap)));
    }
    let dir = cfg
        .model
        .init_checkpoint
        .as_deref()
        .expect("validated: preset or init_checkpoint");
    if AdapterConfig::load(dir)?.is_some() {
        return Err(TrainError::checkpoint(
            dir,
            "a LoRA training checkpoint: merge it first (avavla merge) to start a run from it",
        ));
    }
    let (mut model_cfg, tokenizer, mut loaded, weights) =
        read_init_checkpoint(dir, cfg.model.init_checkpoint_step, device)?;
    run_model_config(cfg, &mut model_cfg)?;
    // Parameters the checkpoint lacks come from a seeded init, but only the parts added
    // on top of it: AVA's, and FiLM's when `film` is switched on for the run (OFT+).
    let (_, varmap) = init_model(&model_cfg, &tokenizer, cfg.seed, device)?;
    let fresh = varmap_tensors(&varmap);
    let ignorable = unused_checkpoint_prefixes(&model_cfg);
    let mut params = HashMap::new();
    let mut missing = Vec::new();
    for (name, _) in parameter_shapes(&model_cfg)? {
        match loaded.remove(&name) {
            Some(t) => {
                params.insert(name, t.to_dtype(DType::F32)?);
            }
            None if is_ava_addition(&name) || is_film_parameter(&name) => {
                tracing::info!("{name}: not in the init checkpoint, freshly initialised");
                params.insert(name.clone(), fresh[&name].clone());
            }
            None => missing.push(name),
        }
    }
    // Tensors the model does not use: the unused ViT block / heads, and the AVA parts
    // when this run trains the baseline from an AVA checkpoint.
    loaded.retain(|k, _| !ignorable.iter().any(|p| k.starts_with(p)) && !is_ava_addition(k));
    if !missing.is_empty() || !loaded.is_empty() {
        let mut problems: Vec<String> = missing
            .into_iter()
            .map(|n| format!("missing tensor {n}"))
            .collect();
        let mut extra: Vec<String> = loaded.into_keys().collect();
        extra.sort();
        problems.extend(extra.into_iter().map(|n| format!("unexpected tensor {n}")));
        return Err(TrainError::checkpoint(&weights, problems.join("; ")));
    }
    check_parameters(&model_cfg, &params, &weights)?;
    Ok((model_cfg, tokenizer, params))
}
