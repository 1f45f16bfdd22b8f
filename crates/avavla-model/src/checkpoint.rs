//! Checkpoint directories and parameter creation.
//!
//! A checkpoint is a directory holding `config.toml` (the [`VlaConfig`]),
//! `model.safetensors` (all parameters, names as in the reference checkpoints) and
//! `tokenizer.json`. Directories are written atomically: everything goes into a hidden
//! sibling directory that is renamed into place only when complete, so an interrupted
//! write leaves either the old checkpoint or none, never a half-written one.
//!
//! Parameters come from one of three `VarBuilder` backends, all driven by the same model
//! constructors so names and shapes are defined in exactly one place:
//! - [`ShapeRecorder`] lists names and shapes without allocating (dry runs of 7B models,
//!   and the expected-tensor list the loader validates a file against);
//! - [`SeededInit`] creates trainable `Var`s with a per-name seeded RNG (reproducible
//!   `init --seed`, independent of construction order), or the same values as plain
//!   tensors for an inference model of random weights ([`random_model`]);
//! - the safetensors file itself (memory-mapped) for inference.

use std::collections::{BTreeMap, HashMap};
use std::hash::Hasher;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use candle_core::safetensors::MmapedSafetensors;
use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use rand::{Rng, SeedableRng};

use crate::config::VlaConfig;
use crate::error::{ModelError, Result};
use crate::tokenizer::PromptTokenizer;
use crate::vit::unused_checkpoint_prefixes;
use crate::vla::{SpecialTokens, Vla};

pub const CONFIG_FILE: &str = "config.toml";
pub const WEIGHTS_FILE: &str = "model.safetensors";
pub const TOKENIZER_FILE: &str = "tokenizer.json";

/// Records every parameter the model asks for; hands out zero-stride views of one scalar
/// so that building even a 7B model allocates nothing.
/// (name, shape) of each parameter, in construction order.
pub type ParamSpecs = Vec<(String, Vec<usize>)>;

struct ShapeRecorder {
    specs: Arc<Mutex<ParamSpecs>>,
}

impl SimpleBackend for ShapeRecorder {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        self.specs
            .lock()
            .expect("recorder lock")
            .push((name.to_string(), s.dims().to_vec()));
        Tensor::zeros((), dtype, dev)?.broadcast_as(s)
    }
    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
        candle_core::bail!("shape recorder cannot provide {name} without a shape")
    }
    fn contains_tensor(&self, _: &str) -> bool {
        true
    }
}

/// Names and shapes of every parameter of `cfg`, in construction order.
pub fn parameter_shapes(cfg: &VlaConfig) -> Result<ParamSpecs> {
    let specs = Arc::new(Mutex::new(Vec::new()));
    let recorder = ShapeRecorder {
        specs: specs.clone(),
    };
    let vb = VarBuilder::from_backend(Box::new(recorder), DType::F32, Device::Cpu);
    // Token ids do not change any shape.
    Vla::new(vb, cfg, SpecialTokens { bos: 0, eos: 0 })?;
    let specs = specs.lock().expect("recorder lock").clone();
    Ok(specs)
}

/// Creates parameters as trainable `Var`s in a `VarMap` (or, [`SeededInit::plain`], as
/// plain tensors), each drawn from an RNG seeded by (seed, parameter name).
pub struct SeededInit {
    varmap: Option<VarMap>,
    seed: u64,
}

impl SeededInit {
    pub fn new(varmap: VarMap, seed: u64) -> Self {
        Self {
            varmap: Some(varmap),
            seed,
        }
    }

    /// The same values as plain tensors, drawn as the model asks for them and held by
    /// nothing but the model: an inference model of random weights without a second copy
    /// of them in a `VarMap` (1.22 B parameters at the qwen2.5-0.5b preset).
    pub fn plain(seed: u64) -> Self {
        Self { varmap: None, seed }
    }

    fn draw(
        &self,
        shape: &Shape,
        name: &str,
        init: Init,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        if let Some(table) = position_table(name, shape, dev)? {
            return Ok(table);
        }
        let n = shape.elem_count();
        let mut hasher = std::hash::DefaultHasher::new();
        hasher.write_u64(self.seed);
        hasher.write(name.as_bytes());
        let mut rng = rand::rngs::StdRng::seed_from_u64(hasher.finish());
        let data: Vec<f32> = match init {
            Init::Const(v) => vec![v as f32; n],
            Init::Randn { mean, stdev } => (0..n)
                .map(|_| {
                    // Box-Muller: one standard normal from two uniforms.
                    let u1: f64 = rng.random_range(f64::EPSILON..1.0);
                    let u2: f64 = rng.random();
                    let z = (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
                    (mean + stdev * z) as f32
                })
                .collect(),
            Init::Uniform { lo, up } => (0..n).map(|_| rng.random_range(lo..up) as f32).collect(),
            Init::Kaiming { .. } => {
                candle_core::bail!("{name}: Kaiming init is not used by this model")
            }
        };
        Tensor::from_vec(data, shape.clone(), dev)
    }
}

/// The ViTs' learned `pos_embed` (1, N, d) over an n x n patch grid starts as the 2-D
/// sin-cos table (as MAE initialises it) instead of noise: a model trained from scratch
/// then knows from step 0 where each patch lies, which the actions depend on.
fn position_table(name: &str, shape: &Shape, dev: &Device) -> candle_core::Result<Option<Tensor>> {
    let &[1, n, d] = shape.dims() else {
        return Ok(None);
    };
    let grid = (n as f64).sqrt().round() as usize;
    if !name.ends_with(".pos_embed") || grid * grid != n {
        return Ok(None);
    }
    let table = crate::ava::sincos_2d(grid, 1, d, crate::ava::SinCos::Halves, dev)
        .map_err(|e| candle_core::Error::Msg(format!("{name}: {e}")))?;
    Ok(Some(table.unsqueeze(0)?))
}

impl SimpleBackend for SeededInit {
    fn get(
        &self,
        s: Shape,
        name: &str,
        h: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let Some(varmap) = &self.varmap else {
            return self.draw(&s, name, h, dev)?.to_dtype(dtype);
        };
        let mut data = varmap.data().lock().expect("varmap lock");
        if let Some(var) = data.get(name) {
            if var.shape() != &s {
                candle_core::bail!("{name}: shape {:?} requested, {:?} stored", s, var.shape());
            }
            return Ok(var.as_tensor().clone());
        }
        let var = Var::from_tensor(&self.draw(&s, name, h, dev)?.to_dtype(dtype)?)?;
        let tensor = var.as_tensor().clone();
        data.insert(name.to_string(), var);
        Ok(tensor)
    }
    fn get_unchecked(&self, name: &str, _: DType, _: &Device) -> candle_core::Result<Tensor> {
        let var = self.varmap.as_ref().and_then(|varmap| {
            let data = varmap.data().lock().expect("varmap lock");
            data.get(name).map(|v| v.as_tensor().clone())
        });
        var.ok_or_else(|| candle_core::Error::Msg(format!("{name} not initialised")))
    }
    fn contains_tensor(&self, name: &str) -> bool {
        self.varmap.as_ref().is_some_and(|varmap| {
            let data = varmap.data().lock().expect("varmap lock");
            data.contains_key(name)
        })
    }
}

/// A freshly initialised model whose parameters are `Var`s in the returned `VarMap`.
pub fn init_model(
    cfg: &VlaConfig,
    tokenizer: &PromptTokenizer,
    seed: u64,
    dev: &Device,
) -> Result<(Vla, VarMap)> {
    check_vocab(cfg, tokenizer)?;
    let varmap = VarMap::new();
    let vb = VarBuilder::from_backend(
        Box::new(SeededInit::new(varmap.clone(), seed)),
        DType::F32,
        dev.clone(),
    );
    let vla = Vla::new(vb, cfg, special_tokens(tokenizer))?;
    Ok((vla, varmap))
}

/// A model of the same random weights as [`init_model`]'s, as plain tensors that autodiff
/// does not track ([`SeededInit::plain`]), in `dtype` (rounded from the f32 draws).
pub fn random_model(
    cfg: &VlaConfig,
    tokenizer: &PromptTokenizer,
    seed: u64,
    dev: &Device,
    dtype: DType,
) -> Result<Vla> {
    check_vocab(cfg, tokenizer)?;
    let backend = Box::new(SeededInit::plain(seed));
    let vb = VarBuilder::from_backend(backend, dtype, dev.clone());
    Ok(Vla::new(vb, cfg, special_tokens(tokenizer))?)
}

pub fn special_tokens(tokenizer: &PromptTokenizer) -> SpecialTokens {
    SpecialTokens {
        bos: tokenizer.bos,
        eos: tokenizer.eos,
    }
}

pub(crate) fn check_vocab(cfg: &VlaConfig, tokenizer: &PromptTokenizer) -> Result<()> {
    if tokenizer.vocab_size() > cfg.llm.vocab_size {
        return Err(ModelError::Config {
            origin: cfg.name.clone(),
            message: format!(
                "tokenizer has {} tokens but llm.vocab_size is {}",
                tokenizer.vocab_size(),
                cfg.llm.vocab_size
            ),
        });
    }
    Ok(())
}

/// The tensors of a `VarMap`, by name.
pub fn varmap_tensors(varmap: &VarMap) -> HashMap<String, Tensor> {
    varmap
        .data()
        .lock()
        .expect("varmap lock")
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect()
}

/// Writes config, weights and tokenizer into `dir` atomically.
pub fn save_checkpoint(
    dir: &Path,
    cfg: &VlaConfig,
    tensors: &HashMap<String, Tensor>,
    tokenizer: &PromptTokenizer,
) -> Result<()> {
    avavla_fs::write_dir(dir, |tmp| {
        write_checkpoint_files(tmp, cfg, tensors, tokenizer)
    })
}

/// The files of a checkpoint, written into an existing directory (callers that add files
/// of their own, like the trainer, use this inside [`avavla_fs::write_dir`]).
pub fn write_checkpoint_files(
    dir: &Path,
    cfg: &VlaConfig,
    tensors: &HashMap<String, Tensor>,
    tokenizer: &PromptTokenizer,
) -> Result<()> {
    let cfg_path = dir.join(CONFIG_FILE);
    std::fs::write(&cfg_path, cfg.to_toml()).map_err(|e| ModelError::io(&cfg_path, e))?;
    let weights = dir.join(WEIGHTS_FILE);
    candle_core::safetensors::save(tensors, &weights).map_err(|e| ModelError::Checkpoint {
        dir: dir.to_path_buf(),
        message: format!("{WEIGHTS_FILE}: {e}"),
    })?;
    tokenizer.save(&dir.join(TOKENIZER_FILE))
}

/// Config and tokenizer of a checkpoint directory.
pub fn read_config_and_tokenizer(dir: &Path) -> Result<(VlaConfig, PromptTokenizer)> {
    let cfg_path = dir.join(CONFIG_FILE);
    let text = std::fs::read_to_string(&cfg_path).map_err(|e| ModelError::io(&cfg_path, e))?;
    let cfg = VlaConfig::from_toml(&text, &cfg_path.display().to_string())?;
    let tok_path = dir.join(TOKENIZER_FILE);
    if !tok_path.exists() {
        return Err(ModelError::Checkpoint {
            dir: dir.to_path_buf(),
            message: format!("missing {TOKENIZER_FILE}"),
        });
    }
    let tokenizer = PromptTokenizer::from_file(&tok_path)?
        .with_prompt_suffix(cfg.processor.prompt_suffix_token);
    check_vocab(&cfg, &tokenizer)?;
    Ok((cfg, tokenizer))
}

/// What is wrong with a checkpoint's tensors (name -> shape) for `cfg`, one line each:
/// missing, wrongly shaped and unexpected tensors (those OFT checkpoints hold but the model
/// never runs are expected). `origin(name)` names the file of a found tensor in the line
/// ("" for none).
pub(crate) fn tensor_problems(
    cfg: &VlaConfig,
    found: &BTreeMap<String, Vec<usize>>,
    origin: impl Fn(&str) -> String,
) -> Result<Vec<String>> {
    let expected: BTreeMap<String, Vec<usize>> = parameter_shapes(cfg)?.into_iter().collect();
    let ignorable = unused_checkpoint_prefixes(cfg);
    let at = |name: &str| match origin(name) {
        o if o.is_empty() => String::new(),
        o => format!("{o}: "),
    };
    let mut problems = Vec::new();
    for (name, shape) in &expected {
        match found.get(name) {
            None => problems.push(format!("missing tensor {name} (expected shape {shape:?})")),
            Some(s) if s != shape => problems.push(format!(
                "{}tensor {name}: expected shape {shape:?}, found {s:?}",
                at(name)
            )),
            Some(_) => {}
        }
    }
    for name in found.keys() {
        if !expected.contains_key(name) && !ignorable.iter().any(|p| name.starts_with(p)) {
            problems.push(format!("{}unexpected tensor {name}", at(name)));
        }
    }
    Ok(problems)
}

/// Compares the tensors of a safetensors file with what `cfg` needs; every missing,
/// unexpected, wrongly shaped or non-float tensor is named in one error.
fn validate_weights(dir: &Path, cfg: &VlaConfig, file: &MmapedSafetensors) -> Result<()> {
    let mut found = BTreeMap::new();
    let mut problems = Vec::new();
    for (name, view) in file.tensors() {
        if !matches!(
            view.dtype(),
            safetensors::Dtype::F32 | safetensors::Dtype::F16 | safetensors::Dtype::BF16
        ) {
            problems.push(format!(
                "tensor {name}: expected a float dtype, found {:?}",
                view.dtype()
            ));
        }
        found.insert(name, view.shape().to_vec());
    }
    problems.extend(tensor_problems(cfg, &found, |_| String::new())?);
    if found
        .keys()
        .any(|n| n.contains(".lora_A.") || n.contains(".lora_B."))
    {
        problems.push(
            "this is a LoRA training checkpoint (lora_A / lora_B adapters): run `avavla merge` to get a plain checkpoint"
                .to_string(),
        );
    }
    if problems.is_empty() {
        Ok(())
    } else {
        Err(ModelError::Checkpoint {
            dir: dir.to_path_buf(),
            message: format!(
                "{WEIGHTS_FILE} does not match {CONFIG_FILE}:\n  {}",
                problems.join("\n  ")
            ),
        })
    }
}

/// Loads a checkpoint for inference (parameters memory-mapped, converted to `dtype`).
pub fn load_checkpoint(
    dir: &Path,
    dev: &Device,
    dtype: DType,
) -> Result<(VlaConfig, Vla, PromptTokenizer)> {
    let (cfg, tokenizer) = read_config_and_tokenizer(dir)?;
    let weights: PathBuf = dir.join(WEIGHTS_FILE);
    if !weights.exists() {
        return Err(ModelError::Checkpoint {
            dir: dir.to_path_buf(),
            message: format!("missing {WEIGHTS_FILE}"),
        });
    }
    // SAFETY: the file is only read; a concurrent writer replaces checkpoints by renaming a
    // new directory into place, never by rewriting this file.
    let file = unsafe { MmapedSafetensors::new(&weights) }.map_err(|e| ModelError::Checkpoint {
        dir: dir.to_path_buf(),
        message: format!("{WEIGHTS_FILE} is not a readable safetensors file: {e}"),
    })?;
    validate_weights(dir, &cfg, &file)?;
    let vb = VarBuilder::from_backend(Box::new(file), dtype, dev.clone());
    let vla = Vla::new(vb, &cfg, special_tokens(&tokenizer))?;
    Ok((cfg, vla, tokenizer))
}
