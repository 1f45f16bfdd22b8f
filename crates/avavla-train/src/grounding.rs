//! Colour-word grounding: an auxiliary training loss that teaches a from-scratch model
//! which image patches the instruction's colour words name. A departure from OpenVLA-OFT
//! and AVA-VLA (neither has it), used only while training, never at inference.
//!
//! Why: in a scene with several objects the instruction's colour word is the only thing
//! that says which one is the target, so the action depends on a conjunction of the
//! language and the image. Learned from the action loss alone, that conjunction stays on
//! a plateau: among distractors the policy path's "where is the named object" read-out
//! stays near the constant guess where a lone object is learned, and with this loss
//! beside it (weight 1) it is learned too (`avavla probe --scene sim`, docs/training.md,
//! "Seeing the named object").
//!
//! The loss: a linear head (`grounding_head`, [`CHANNELS`] outputs) reads the LLM's final
//! outputs at the visual tokens; its target for channel k at a patch is the fraction of
//! the patch's pixels whose colour is the k-th colour word of the instruction (binary
//! cross-entropy, a channel without such a word masked out). A pixel's colour is the
//! nearest chromaticity (r, g, b) / (r + g + b) among the configured colours and neutral
//! grey; dark pixels (r + g + b below [`DARK`]) count as none. The head is not part of
//! the model: it lives in the training checkpoints (`grounding_head.safetensors`, for
//! resume) and is dropped from `final/`.
//!
//! Nothing here reads the simulator's state: only the images, the instruction and the
//! colour table of the training config. The action head still reads only the LLM's
//! outputs at the action positions.

use std::collections::{BTreeMap, HashMap};

use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::Linear;
use serde::{Deserialize, Serialize};

use crate::error::Result;

/// How many colour words of an instruction are grounded, in order (pick and place names
/// two: the block, then the bowl).
pub const CHANNELS: usize = 2;
/// Pixels darker than this (sum of the u8 channels) are no colour.
pub const DARK: u32 = 60;
/// Name prefix of the head's parameters.
pub const HEAD: &str = "grounding_head";
/// The head's file in a training checkpoint.
pub const HEAD_FILE: &str = "grounding_head.safetensors";

/// `[grounding]` of a training config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GroundingConfig {
    /// Weight of the loss next to the action L1.
    pub weight: f64,
    /// Instruction word -> the object colour it names, as sRGB bytes.
    pub colours: BTreeMap<String, [u8; 3]>,
}

impl GroundingConfig {
    pub fn validate(&self) -> std::result::Result<(), String> {
        if !(self.weight >= 0.0 && self.weight.is_finite()) {
            return Err(format!(
                "grounding.weight must be finite and >= 0, found {}",
                self.weight
            ));
        }
        if self.colours.is_empty() {
            return Err("grounding.colours names no colour".into());
        }
        Ok(())
    }
}

fn chroma(rgb: [f32; 3]) -> [f32; 3] {
    let s = (rgb[0] + rgb[1] + rgb[2]).max(1e-6);
    [rgb[0] / s, rgb[1] / s, rgb[2] / s]
}

/// The per-patch targets of one run's colour table.
#[derive(Debug, Clone)]
pub struct PatchLabeller {
    words: Vec<String>,
    /// Chromaticity of each colour, then of neutral grey.
    refs: Vec<[f32; 3]>,
}

impl PatchLabeller {
    pub fn new(cfg: &GroundingConfig) -> Self {
        let mut refs: Vec<[f32; 3]> = cfg
            .colours
            .values()
            .map(|c| chroma(c.map(f32::from)))
            .collect();
        refs.push([1.0 / 3.0; 3]);
        PatchLabeller {
            words: cfg.colours.keys().cloned().collect(),
            refs,
        }
    }

    /// The colour indices the instruction names, in order, at most [`CHANNELS`].
    pub fn named(&self, instruction: &str) -> Vec<usize> {
        instruction
            .split(|c: char| !c.is_alphanumeric())
            .filter_map(|w| self.words.iter().position(|k| k.eq_ignore_ascii_case(w)))
            .take(CHANNELS)
            .collect()
    }

    /// Index of the nearest reference colour of one pixel, `None` when it is dark.
    fn colour_of(&self, rgb: [u8; 3]) -> Option<usize> {
        if rgb.iter().map(|&v| v as u32).sum::<u32>() < DARK {
            return None;
        }
        let c = chroma(rgb.map(f32::from));
        let dist = |r: &[f32; 3]| (0..3).map(|i| (c[i] - r[i]).powi(2)).sum::<f32>();
        (0..self.refs.len()).min_by(|&a, &b| dist(&self.refs[a]).total_cmp(&dist(&self.refs[b])))
    }

    /// Targets of one frame: `cameras x 3 x size x size` CHW bytes -> (L_I x CHANNELS)
    /// row-major (tokens in the model's order: cameras, then patches row-major), each the
    /// fraction of the patch's pixels of the named colour (0 for an unnamed channel).
    pub fn labels(&self, chw: &[u8], size: usize, patch: usize, named: &[usize]) -> Vec<f32> {
        let plane = size * size;
        let cameras = chw.len() / (3 * plane);
        self.labels_of(cameras, size, patch, named, |cam, p| {
            let img = &chw[cam * 3 * plane..];
            [img[p], img[plane + p], img[2 * plane + p]]
        })
    }

    /// [`Self::labels`] of HWC images (one per camera, `size x size x 3` bytes).
    pub fn labels_hwc(
        &self,
        images: &[&[u8]],
        size: usize,
        patch: usize,
        named: &[usize],
    ) -> Vec<f32> {
        self.labels_of(images.len(), size, patch, named, |cam, p| {
            let px = &images[cam][p * 3..];
            [px[0], px[1], px[2]]
        })
    }

    /// `pixel(camera, y * size + x)` is one pixel's RGB.
    fn labels_of(
        &self,
        cameras: usize,
        size: usize,
        patch: usize,
        named: &[usize],
        pixel: impl Fn(usize, usize) -> [u8; 3],
    ) -> Vec<f32> {
        let grid = size / patch;
        let mut out = vec![0.0f32; cameras * grid * grid * CHANNELS];
        let share = 1.0 / (patch * patch) as f32;
        for cam in 0..cameras {
            for y in 0..grid * patch {
                for x in 0..grid * patch {
                    let Some(colour) = self.colour_of(pixel(cam, y * size + x)) else {
                        continue;
                    };
                    let token = cam * grid * grid + (y / patch) * grid + x / patch;
                    for (k, _) in named.iter().enumerate().filter(|(_, &n)| n == colour) {
                        out[token * CHANNELS + k] += share;
                    }
                }
            }
        }
        out
    }
}

/// (B, 1, CHANNELS) 1.0 where the item is real and its instruction names a k-th colour.
pub fn channel_mask(named: &[Vec<usize>], valid: &[bool], dev: &Device) -> Result<Tensor> {
    let data: Vec<f32> = named
        .iter()
        .zip(valid)
        .flat_map(|(n, &v)| (0..CHANNELS).map(move |k| f32::from(u8::from(v && k < n.len()))))
        .collect();
    Ok(Tensor::from_vec(data, (named.len(), 1, CHANNELS), dev)?)
}

/// One step's grounding targets.
#[derive(Debug, Clone)]
pub struct GroundingTargets {
    /// (B, L_I, CHANNELS) patch fractions.
    pub labels: Tensor,
    /// (B, 1, CHANNELS), see [`channel_mask`].
    pub mask: Tensor,
}

impl GroundingTargets {
    /// The targets of the visual tokens that stayed in a pruned step's sequence
    /// (`StepForward::kept_tokens`).
    pub fn kept(&self, kept: &[Vec<usize>]) -> Result<Self> {
        Ok(Self {
            labels: avavla_model::vla::gather_tokens(&self.labels, kept)?,
            mask: self.mask.clone(),
        })
    }
}

/// The trained head, zero-initialised (so its first gradients reach only itself and the
/// run's start does not depend on a seed).
pub struct GroundingHead {
    vars: BTreeMap<String, Var>,
}

impl GroundingHead {
    pub fn zeros(hidden: usize, dev: &Device) -> Result<Self> {
        let w = Var::zeros((CHANNELS, hidden), DType::F32, dev)?;
        let b = Var::zeros(CHANNELS, DType::F32, dev)?;
        Ok(Self::from_vars(w, b))
    }

    fn from_vars(w: Var, b: Var) -> Self {
        let vars = BTreeMap::from([(format!("{HEAD}.weight"), w), (format!("{HEAD}.bias"), b)]);
        GroundingHead { vars }
    }

    /// The head saved by [`Self::tensors`]; shapes are checked.
    pub fn from_tensors(
        tensors: &HashMap<String, Tensor>,
        hidden: usize,
    ) -> std::result::Result<Self, String> {
        let get = |suffix: &str, dims: &[usize]| -> std::result::Result<Var, String> {
            let name = format!("{HEAD}.{suffix}");
            let t = tensors.get(&name).ok_or(format!("missing tensor {name}"))?;
            if t.dims() != dims {
                return Err(format!(
                    "tensor {name}: expected shape {dims:?}, found {:?}",
                    t.dims()
                ));
            }
            Var::from_tensor(t).map_err(|e| e.to_string())
        };
        Ok(Self::from_vars(
            get("weight", &[CHANNELS, hidden])?,
            get("bias", &[CHANNELS])?,
        ))
    }

    pub fn vars(&self) -> &BTreeMap<String, Var> {
        &self.vars
    }

    pub fn tensors(&self) -> HashMap<String, Tensor> {
        self.vars
            .iter()
            .map(|(k, v)| (k.clone(), v.as_detached_tensor()))
            .collect()
    }

    /// The masked mean binary cross-entropy of the head's logits at `visual_hidden`
    /// ((B, L_I, d), the LLM's outputs at the visual tokens) against `targets`.
    pub fn loss(&self, visual_hidden: &Tensor, targets: &GroundingTargets) -> Result<Tensor> {
        let w = self.vars[&format!("{HEAD}.weight")].as_tensor();
        let b = self.vars[&format!("{HEAD}.bias")].as_tensor();
        let logits = Linear::new(w.clone(), Some(b.clone())).forward(visual_hidden)?;
        // BCE with logits, stable form: max(z, 0) - z y + log(1 + exp(-|z|)).
        let y = &targets.labels;
        let per = ((logits.relu()? - (&logits * y)?)?
            + logits.abs()?.neg()?.exp()?.affine(1.0, 1.0)?.log()?)?;
        let per = per.broadcast_mul(&targets.mask)?;
        let count = (targets.mask.sum_all()?.to_scalar::<f32>()? as f64
            * visual_hidden.dim(1)? as f64)
            .max(1.0);
        Ok((per.sum_all()? / count)?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> GroundingConfig {
        GroundingConfig {
            weight: 1.0,
            colours: BTreeMap::from([
                ("red".to_string(), [219, 26, 20]),
                ("blue".to_string(), [26, 77, 242]),
                ("yellow".to_string(), [242, 209, 13]),
            ]),
        }
    }

    #[test]
    fn a_training_config_reads_and_checks_its_grounding_table() {
        use crate::config::TrainConfig;
        let text = "steps = 1\nbatch_size = 1\n[model]\npreset = \"tiny\"\n\
                    [grounding]\nweight = 0.5\n[grounding.colours]\nred = [219, 26, 20]\n";
        let cfg = TrainConfig::from_toml(text, "t.toml").unwrap();
        let g = cfg.grounding.unwrap();
        assert_eq!((g.weight, g.colours["red"]), (0.5, [219, 26, 20]));
        let bad = text.replace("weight = 0.5", "weight = -1.0");
        let e = TrainConfig::from_toml(&bad, "t.toml")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("grounding.weight") && e.contains("t.toml"),
            "{e}"
        );
        let bad = text.replace("219", "300");
        assert!(TrainConfig::from_toml(&bad, "t.toml").is_err());
    }

    #[test]
    fn named_colours_come_in_instruction_order() {
        let l = PatchLabeller::new(&cfg());
        // Keys are sorted: blue 0, red 1, yellow 2.
        assert_eq!(l.named("put the Yellow block in the red bowl"), vec![2, 1]);
        assert_eq!(l.named("press the button that lit up"), Vec::<usize>::new());
        assert_eq!(l.named("red, blue, yellow"), vec![1, 0]);
    }

    /// A naive count against the labeller: one camera, 8 px, patch 4; a shaded red 2x3
    /// block in patch 0 and a dark-yellow pixel (still yellow in chromaticity) in patch 3,
    /// a brown table elsewhere, one too-dark red pixel.
    #[test]
    fn labels_are_the_fraction_of_named_pixels_per_patch() {
        let l = PatchLabeller::new(&cfg());
        let (s, p) = (8, 4);
        let mut hwc = vec![[120u8, 99, 77]; s * s];
        for y in 1..3 {
            for x in 0..3 {
                hwc[y * s + x] = [110, 14, 10];
            }
        }
        hwc[7 * s + 7] = [121, 104, 7];
        hwc[6 * s + 6] = [20, 3, 2];
        let mut chw = vec![0u8; 3 * s * s];
        for (i, px) in hwc.iter().enumerate() {
            for c in 0..3 {
                chw[c * s * s + i] = px[c];
            }
        }
        let out = l.labels(&chw, s, p, &[1, 2]);
        assert_eq!(out.len(), 4 * CHANNELS);
        let expect = [6.0 / 16.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0 / 16.0];
        for (a, b) in out.iter().zip(expect) {
            assert!((a - b).abs() < 1e-6, "{out:?}");
        }
    }

    #[test]
    fn the_loss_is_the_masked_mean_bce() {
        let dev = Device::Cpu;
        let head = GroundingHead::zeros(3, &dev).unwrap();
        head.vars()["grounding_head.bias"]
            .set(&Tensor::new(&[0.5f32, -1.0], &dev).unwrap())
            .unwrap();
        let hidden = Tensor::zeros((1, 2, 3), DType::F32, &dev).unwrap();
        let labels = Tensor::new(&[[[1.0f32, 0.0], [0.25, 1.0]]], &dev).unwrap();
        let mask = channel_mask(&[vec![4]], &[true], &dev).unwrap();
        let loss = head
            .loss(&hidden, &GroundingTargets { labels, mask })
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        // Channel 0 only (one colour named), logit 0.5, targets 1.0 and 0.25.
        let bce = |z: f32, y: f32| {
            -(y * (1.0 / (1.0 + (-z).exp())).ln() + (1.0 - y) * (1.0 / (1.0 + z.exp())).ln())
        };
        let expect = (bce(0.5, 1.0) + bce(0.5, 0.25)) / 2.0;
        assert!((loss - expect).abs() < 1e-5, "{loss} vs {expect}");
    }
}
