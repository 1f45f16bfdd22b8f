//! The tensors of an OpenVLA-OFT checkpoint: the merged model in safetensors (one
//! `model.safetensors`, or shards listed by `model.safetensors.index.json`), plus the
//! separately saved PyTorch files of the action head and the proprio projector
//! (`{component}--{step}_checkpoint.pt`, keys possibly prefixed `module.` by DDP), and for
//! an AVA-VLA checkpoint the AVA module's ([`generator`]).
//!
//! Everything is gathered into one [`Weights`] store under avavla's parameter names
//! (`action_head.` / `proprio_projector.` + the file's key), which records where each tensor
//! comes from so that every error names the file and the tensor.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::safetensors::MmapedSafetensors;
use candle_core::{DType, Device, Shape, Tensor};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::Init;
use serde::Deserialize;

use super::generator;
use super::pickle::read_state_dict;
use crate::checkpoint::WEIGHTS_FILE;
use crate::error::{ModelError, Result};

pub const INDEX_FILE: &str = "model.safetensors.index.json";
/// The components saved beside the merged model, with the parameter prefix they get.
pub const COMPONENTS: [(&str, &str); 2] = [
    ("action_head", "action_head"),
    ("proprio_projector", "proprio_projector"),
];

/// (name -> shape) of every tensor of a checkpoint, in avavla's parameter names.
pub type Shapes = BTreeMap<String, Vec<usize>>;

fn error(dir: &Path, message: impl Into<String>) -> ModelError {
    ModelError::Checkpoint {
        dir: dir.to_path_buf(),
        message: message.into(),
    }
}

/// Tensor name -> the shard file that holds it (`model.safetensors.index.json`).
type WeightMap = BTreeMap<String, String>;

#[derive(Deserialize)]
struct Index {
    weight_map: WeightMap,
}

/// The safetensors files of the merged model, and for each tensor the file the index
/// puts it in (none for a single file).
fn shard_files(dir: &Path) -> Result<(Vec<PathBuf>, Option<WeightMap>)> {
    let index = dir.join(INDEX_FILE);
    if index.is_file() {
        let text = std::fs::read_to_string(&index).map_err(|e| ModelError::io(&index, e))?;
        let Index { weight_map } =
            serde_json::from_str(&text).map_err(|e| error(dir, format!("{INDEX_FILE}: {e}")))?;
        let mut files: Vec<&String> = weight_map.values().collect();
        files.sort();
        files.dedup();
        let mut paths = Vec::new();
        for f in files {
            let path = dir.join(f);
            if !path.is_file() {
                let n = weight_map.values().filter(|v| *v == f).count();
                return Err(error(
                    dir,
                    format!("missing shard {f} ({INDEX_FILE} puts {n} tensors in it)"),
                ));
            }
            paths.push(path);
        }
        return Ok((paths, Some(weight_map)));
    }
    let single = dir.join(WEIGHTS_FILE);
    if single.is_file() {
        return Ok((vec![single], None));
    }
    Err(error(
        dir,
        format!(
            "no weights: neither {INDEX_FILE} nor {WEIGHTS_FILE} (a run saved without \
             merge_lora_during_training has only lora_adapter/: merge it into the base model first)"
        ),
    ))
}

/// Where a tensor lives.
enum Source {
    /// Shard `i`, under the same name.
    Shard(usize),
    /// Read from a component file, with the file's index in `Weights::components`.
    Component(usize, Tensor),
}

/// All tensors of an OFT checkpoint directory, by avavla parameter name.
pub struct Weights {
    shards: Vec<(PathBuf, MmapedSafetensors)>,
    components: Vec<PathBuf>,
    tensors: HashMap<String, Source>,
    shapes: Shapes,
    /// The AVA release's generator file, when there is one, and its buffers (the entries
    /// that are no parameters) by key.
    generator: Option<(PathBuf, HashMap<String, Tensor>)>,
}

impl Weights {
    /// Opens the shards and reads the component files of `step`.
    pub fn open(dir: &Path, step: Step) -> Result<Self> {
        let (paths, index) = shard_files(dir)?;
        let mut w = Weights {
            shards: Vec::new(),
            components: Vec::new(),
            tensors: HashMap::new(),
            shapes: Shapes::new(),
            generator: None,
        };
        for path in paths {
            w.add_shard(dir, path, index.as_ref())?;
        }
        if let Some(index) = &index {
            if let Some((name, file)) = index.iter().find(|(n, _)| !w.tensors.contains_key(*n)) {
                return Err(error(
                    dir,
                    format!("{file}: no tensor {name}, which {INDEX_FILE} puts there"),
                ));
            }
        }
        for (file_stem, prefix) in COMPONENTS {
            let path = dir.join(component_file(file_stem, step));
            // (no key of these is a buffer)
            w.add_component(dir, path, &|key| Some(format!("{prefix}.{key}")))?;
        }
        if let Some(path) = generator_file(dir, step)? {
            let buffers = w.add_component(dir, path.clone(), &|key| {
                (!generator::is_buffer(key)).then(|| generator::param_name(key))
            })?;
            w.generator = Some((path, buffers));
        }
        Ok(w)
    }

    fn add_shard(&mut self, dir: &Path, path: PathBuf, index: Option<&WeightMap>) -> Result<()> {
        let file = file_name(&path);
        // SAFETY: the files are only read; checkpoints are replaced by writing new files.
        let st = unsafe { MmapedSafetensors::new(&path) }.map_err(|e| {
            error(
                dir,
                format!("{file} is not a readable safetensors file: {e}"),
            )
        })?;
        let i = self.shards.len();
        for (name, view) in st.tensors() {
            if index.is_some_and(|m| m.get(&name) != Some(&file)) {
                return Err(error(
                    dir,
                    format!("{file}: tensor {name} is not listed there by {INDEX_FILE}"),
                ));
            }
            if !matches!(
                view.dtype(),
                safetensors::Dtype::F32 | safetensors::Dtype::F16 | safetensors::Dtype::BF16
            ) {
                return Err(error(
                    dir,
                    format!(
                        "{file}: tensor {name}: expected a float dtype, found {:?}",
                        view.dtype()
                    ),
                ));
            }
            self.shapes.insert(name.clone(), view.shape().to_vec());
            self.tensors.insert(name, Source::Shard(i));
        }
        self.shards.push((path, st));
        Ok(())
    }

    /// Reads a component file; `name` gives each key (without the DDP prefix) its
    /// parameter name, or `None` for a buffer. Returns the buffers by key.
    fn add_component(
        &mut self,
        dir: &Path,
        path: PathBuf,
        name: &dyn Fn(&str) -> Option<String>,
    ) -> Result<HashMap<String, Tensor>> {
        if !path.is_file() {
            return Err(error(dir, format!("missing {}", file_name(&path))));
        }
        let i = self.components.len();
        let mut buffers = HashMap::new();
        for (key, t) in read_state_dict(&path)? {
            let bare = key.strip_prefix("module.").unwrap_or(&key);
            let Some(name) = name(bare) else {
                buffers.insert(bare.to_string(), t);
                continue;
            };
            if !t.dtype().is_float() {
                return Err(error(
                    &path,
                    format!(
                        "tensor {key}: expected a float dtype, found {:?}",
                        t.dtype()
                    ),
                ));
            }
            self.shapes.insert(name.clone(), t.dims().to_vec());
            self.tensors.insert(name, Source::Component(i, t));
        }
        self.components.push(path);
        Ok(buffers)
    }

    pub fn shapes(&self) -> &Shapes {
        &self.shapes
    }

    /// The AVA release's generator file and its buffers, when the checkpoint has one.
    pub fn generator_buffers(&self) -> Option<(&Path, &HashMap<String, Tensor>)> {
        self.generator.as_ref().map(|(p, b)| (p.as_path(), b))
    }

    /// The file that holds tensor `name`, for error messages.
    pub fn origin(&self, name: &str) -> String {
        match self.tensors.get(name) {
            Some(Source::Shard(i)) => file_name(&self.shards[*i].0),
            Some(Source::Component(i, _)) => file_name(&self.components[*i]),
            None => "?".to_string(),
        }
    }

    fn load(&self, name: &str, dev: &Device) -> candle_core::Result<Tensor> {
        match self.tensors.get(name) {
            Some(Source::Shard(i)) => self.shards[*i].1.load(name, dev),
            Some(Source::Component(_, t)) => t.to_device(dev),
            None => candle_core::bail!("no tensor {name} in the checkpoint"),
        }
    }

    /// Every tensor, as `dtype` on `dev`.
    pub fn all(&self, dtype: DType, dev: &Device) -> Result<HashMap<String, Tensor>> {
        self.tensors
            .keys()
            .map(|name| Ok((name.clone(), self.load(name, dev)?.to_dtype(dtype)?)))
            .collect()
    }
}

impl SimpleBackend for Weights {
    fn get(
        &self,
        s: Shape,
        name: &str,
        _: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let t = self.get_unchecked(name, dtype, dev)?;
        if t.shape() != &s {
            candle_core::bail!(
                "{}: tensor {name}: expected shape {s:?}, found {:?}",
                self.origin(name),
                t.shape()
            );
        }
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        self.load(name, dev)?.to_dtype(dtype)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }
}

fn file_name(path: &Path) -> String {
    path.file_name().map_or_else(
        || path.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    )
}

/// Which saved components to read: those of a training step, or the `latest` ones that
/// finetune.py writes with `save_latest_checkpoint_only`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Step {
    Number(u64),
    Latest,
}

impl std::fmt::Display for Step {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Step::Number(n) => write!(f, "{n}"),
            Step::Latest => write!(f, "latest"),
        }
    }
}

/// `{stem}--{step}_checkpoint.pt`, as finetune.py names it.
pub fn component_file(stem: &str, step: Step) -> String {
    format!("{stem}--{step}_checkpoint.pt")
}

/// The AVA module's file of `step`, if the checkpoint is an AVA-VLA one (it has a
/// generator file of some step); an error if it has them for other steps only.
fn generator_file(dir: &Path, step: Step) -> Result<Option<PathBuf>> {
    let path = dir.join(component_file(generator::STEM, step));
    if path.is_file() {
        return Ok(Some(path));
    }
    let others = steps_of(dir, generator::STEM)?;
    if others.0.is_empty() && !others.1 {
        return Ok(None);
    }
    Err(error(
        dir,
        format!(
            "missing {}: the AVA module was saved at other steps only ({})",
            file_name(&path),
            others
                .0
                .iter()
                .map(u64::to_string)
                .collect::<Vec<_>>()
                .join(", ")
        ),
    ))
}

/// The training steps that have an action head file in `dir`, ascending, and whether a
/// `latest` one is there.
fn saved_steps(dir: &Path) -> Result<(Vec<u64>, bool)> {
    steps_of(dir, COMPONENTS[0].0)
}

/// The steps of the `{stem}--{step}_checkpoint.pt` files in `dir`, ascending, and whether
/// a `latest` one is there.
fn steps_of(dir: &Path, stem: &str) -> Result<(Vec<u64>, bool)> {
    let entries = std::fs::read_dir(dir).map_err(|e| ModelError::io(dir, e))?;
    let suffixes: Vec<String> = entries
        .filter_map(|e| {
            let name = e.ok()?.file_name().into_string().ok()?;
            let s = name.strip_prefix(stem)?.strip_prefix("--")?;
            Some(s.strip_suffix("_checkpoint.pt")?.to_string())
        })
        .collect();
    let mut steps: Vec<u64> = suffixes.iter().filter_map(|s| s.parse().ok()).collect();
    steps.sort_unstable();
    Ok((steps, suffixes.iter().any(|s| s == "latest")))
}

/// `step` when given and saved, else the newest saved step (`latest` when only that is
/// there).
pub fn choose_step(dir: &Path, step: Option<u64>) -> Result<Step> {
    let (steps, latest) = saved_steps(dir)?;
    let listed = || {
        steps
            .iter()
            .map(u64::to_string)
            .collect::<Vec<_>>()
            .join(", ")
    };
    match (step, steps.last()) {
        (Some(s), _) if !steps.contains(&s) => Err(error(
            dir,
            format!("no files of step {s} (saved steps: {})", listed()),
        )),
        (Some(s), _) => Ok(Step::Number(s)),
        (None, Some(&newest)) => Ok(Step::Number(newest)),
        (None, None) if latest => Ok(Step::Latest),
        (None, None) => Err(error(
            dir,
            format!(
                "no {stem}--{{step}}_checkpoint.pt file",
                stem = COMPONENTS[0].0
            ),
        )),
    }
}

/// Files of OFT variants this loader does not run: their weights would be left out and
/// the actions silently wrong, so they are refused.
const UNSUPPORTED: [(&str, &str); 2] = [
    ("vision_backbone--", "FiLM (OFT+) vision backbone"),
    ("noisy_action_projector--", "diffusion action head"),
];

/// Refuses a directory that holds components of an unsupported variant.
pub fn check_supported(dir: &Path) -> Result<()> {
    let entries = std::fs::read_dir(dir).map_err(|e| ModelError::io(dir, e))?;
    for name in entries.filter_map(|e| e.ok()?.file_name().into_string().ok()) {
        if let Some((_, what)) = UNSUPPORTED.iter().find(|(p, _)| name.starts_with(p)) {
            return Err(ModelError::Unsupported(format!(
                "{}: {name} is a {what}, which avavla does not load",
                dir.display()
            )));
        }
    }
    Ok(())
}
