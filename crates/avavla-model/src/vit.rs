//! The dual-branch vision backbone: a DINOv2-style ViT (CLS + registers, LayerScale) and a
//! SigLIP-style ViT, each run to the output of its second-to-last block, prefix tokens
//! dropped, the branches concatenated per patch (OpenVLA-OFT's "fused" featurizer).
//!
//! Parameter names are timm's under `vision_backbone.featurizer.*` (DINOv2) and
//! `vision_backbone.fused_featurizer.*` (SigLIP), LayerScale `gamma` stored as
//! `scale_factor` as in the OFT checkpoints. The last block, the final norm and SigLIP's
//! pooling head exist in those checkpoints but never run; they are not built here and the
//! checkpoint loader skips them by name (see [`unused_checkpoint_prefixes`]).
//!
//! With [`VlaConfig::film`] every block also holds OFT+'s FiLM projections `scale` and
//! `shift` (LLM width -> ViT width) of the mean prompt embedding. (OFT+'s wrapper nests
//! the timm block under `blocks.N.block.`; here the block keeps its plain timm names.)

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::config::{Gelu, VitConfig, VitKind, VlaConfig};
use crate::ops::{self, Activation, LayerNorm, Linear};

/// Checkpoint names of the vision branches, in branch order.
pub const BRANCH_PREFIXES: [&str; 2] = [
    "vision_backbone.featurizer",
    "vision_backbone.fused_featurizer",
];

/// Per-channel pixel normalisation of each ViT family (DINOv2: ImageNet; SigLIP: 0.5), as
/// timm's data configs give them.
pub fn pixel_mean_std(kind: VitKind) -> ([f32; 3], [f32; 3]) {
    match kind {
        VitKind::Dinov2 => ([0.485, 0.456, 0.406], [0.229, 0.224, 0.225]),
        VitKind::Siglip => ([0.5; 3], [0.5; 3]),
    }
}

#[derive(Debug, Clone)]
struct Block {
    norm1: LayerNorm,
    qkv: Linear,
    proj: Linear,
    ls1: Option<Tensor>,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    ls2: Option<Tensor>,
    /// FiLM's `scale` and `shift` projections, when on.
    film: Option<(Linear, Linear)>,
    heads: usize,
    gelu: Gelu,
}

impl Block {
    /// `film`: the LLM width when FiLM is on.
    fn new(vb: VarBuilder, cfg: &VitConfig, film: Option<usize>) -> Result<Self> {
        let d = cfg.hidden;
        let layer_scale = |name: &str| -> Result<Option<Tensor>> {
            match cfg.kind {
                VitKind::Dinov2 => Ok(Some(vb.pp(name).get_with_hints(
                    d,
                    "scale_factor",
                    Init::Const(cfg.layer_scale_init),
                )?)),
                VitKind::Siglip => Ok(None),
            }
        };
        Ok(Self {
            norm1: LayerNorm::new(vb.pp("norm1"), d, cfg.norm_eps)?,
            qkv: Linear::new(vb.pp("attn.qkv"), d, 3 * d, true)?,
            proj: Linear::new(vb.pp("attn.proj"), d, d, true)?,
            ls1: layer_scale("ls1")?,
            norm2: LayerNorm::new(vb.pp("norm2"), d, cfg.norm_eps)?,
            fc1: Linear::new(vb.pp("mlp.fc1"), d, cfg.mlp_hidden, true)?,
            fc2: Linear::new(vb.pp("mlp.fc2"), cfg.mlp_hidden, d, true)?,
            ls2: layer_scale("ls2")?,
            film: film
                .map(|e| -> Result<_> {
                    Ok((
                        Linear::new(vb.pp("scale"), e, d, true)?,
                        Linear::new(vb.pp("shift"), e, d, true)?,
                    ))
                })
                .transpose()?,
            heads: cfg.heads,
            gelu: cfg.gelu(),
        })
    }

    /// `language`: (N, LLM width) mean prompt embedding, used when FiLM is on.
    fn forward(&self, x: &Tensor, language: Option<&Tensor>) -> Result<Tensor> {
        let (b, l, d) = x.dims3()?;
        let qkv = self.qkv.forward(&self.norm1.forward(x)?)?;
        let qkv = qkv
            .reshape((b, l, 3, self.heads, d / self.heads))?
            .permute((2, 0, 3, 1, 4))?;
        let attn = ops::attention(&qkv.get(0)?, &qkv.get(1)?, &qkv.get(2)?, None)?;
        let attn = self.proj.forward(&ops::merge_heads(&attn)?)?;
        let mut x = (x + scale(attn, &self.ls1)?)?;
        if let (Some((scale, shift)), Some(e)) = (&self.film, language) {
            let gamma = (scale.forward(e)? + 1.0)?.unsqueeze(1)?;
            let beta = shift.forward(e)?.unsqueeze(1)?;
            x = ops::broadcast_add(&ops::broadcast_mul(&x, &gamma)?, &beta)?;
        }
        let h = self.fc1.forward(&self.norm2.forward(&x)?)?;
        let h = match self.gelu {
            Gelu::Erf => ops::activation(&h, Activation::GeluErf)?,
            Gelu::Tanh => ops::activation(&h, Activation::GeluTanh)?,
        };
        let h = self.fc2.forward(&h)?;
        x + scale(h, &self.ls2)?
    }
}

fn scale(x: Tensor, gamma: &Option<Tensor>) -> Result<Tensor> {
    match gamma {
        Some(g) => ops::broadcast_mul(&x, g),
        None => Ok(x),
    }
}

/// One ViT branch.
#[derive(Debug, Clone)]
pub struct Vit {
    cfg: VitConfig,
    patch: usize,
    /// `patch_embed.proj.weight`, (hidden, 3, p, p) in the checkpoint.
    patch_weight: Tensor,
    patch_bias: Tensor,
    /// Learned prefix: CLS followed by the registers (DINOv2), or nothing (SigLIP).
    prefix: Option<Tensor>,
    /// (1, patches, hidden): timm's `no_embed_class` layout, positions for patches only.
    pos_embed: Tensor,
    blocks: Vec<Block>,
    mean: Tensor,
    std: Tensor,
}

impl Vit {
    /// `film`: the LLM width when FiLM is on (see [`VlaConfig::film`]).
    pub fn new(
        vb: VarBuilder,
        cfg: &VitConfig,
        image_size: usize,
        patch: usize,
        film: Option<usize>,
    ) -> Result<Self> {
        let d = cfg.hidden;
        let patches = (image_size / patch) * (image_size / patch);
        let pe = vb.pp("patch_embed.proj");
        let patch_weight = pe.get_with_hints(
            (d, 3, patch, patch),
            "weight",
            ops::fan_in_init(3 * patch * patch),
        )?;
        let patch_bias = pe.get_with_hints(d, "bias", Init::Const(0.0))?;
        let prefix = match cfg.kind {
            VitKind::Dinov2 => {
                let cls = vb.get_with_hints((1, 1, d), "cls_token", ops::EMBEDDING_INIT)?;
                if cfg.registers > 0 {
                    let reg =
                        vb.get_with_hints((1, cfg.registers, d), "reg_token", ops::EMBEDDING_INIT)?;
                    Some(Tensor::cat(&[&cls, &reg], 1)?)
                } else {
                    Some(cls)
                }
            }
            VitKind::Siglip => None,
        };
        let pos_embed = vb.get_with_hints((1, patches, d), "pos_embed", ops::EMBEDDING_INIT)?;
        // Only the blocks up to the second-to-last run: features are its output.
        let blocks = (0..cfg.layers - 1)
            .map(|i| Block::new(vb.pp(format!("blocks.{i}")), cfg, film))
            .collect::<Result<Vec<_>>>()?;
        let (mean, std) = pixel_mean_std(cfg.kind);
        let dev = vb.device();
        Ok(Self {
            cfg: cfg.clone(),
            patch,
            patch_weight,
            patch_bias,
            prefix,
            pos_embed,
            blocks,
            mean: Tensor::from_slice(&mean, (1, 3, 1, 1), dev)?,
            std: Tensor::from_slice(&std, (1, 3, 1, 1), dev)?,
        })
    }

    /// `pixels`: (N, 3, H, W) in [0, 1]; `language`: (N, LLM width), FiLM's input.
    /// Returns patch features (N, patches, hidden).
    pub fn forward(&self, pixels: &Tensor, language: Option<&Tensor>) -> Result<Tensor> {
        let (n, c, h, w) = pixels.dims4()?;
        let p = self.patch;
        let (gh, gw) = (h / p, w / p);
        // Normalised in the pixels' f32, then in the weights' dtype (as OFT's processor
        // hands a bf16 model its pixel values).
        let x = pixels.broadcast_sub(&self.mean)?.broadcast_div(&self.std)?;
        let x = x.to_dtype(self.patch_weight.dtype())?;
        // A stride-p convolution with a p x p kernel is a matmul over flattened patches;
        // the matmul form has a backward pass and runs at GEMM speed.
        let x = x
            .reshape((n, c, gh, p, gw, p))?
            .permute((0, 2, 4, 1, 3, 5))?
            .reshape((n, gh * gw, c * p * p))?;
        let w = self.patch_weight.reshape((self.cfg.hidden, c * p * p))?;
        let x = ops::broadcast_add(&ops::matmul(&x, &w.t()?)?, &self.patch_bias)?;
        let x = ops::broadcast_add(&x, &self.pos_embed)?;
        let mut x = match &self.prefix {
            Some(prefix) => {
                let prefix = prefix.broadcast_as((n, prefix.dim(1)?, self.cfg.hidden))?;
                Tensor::cat(&[&prefix, &x], 1)?
            }
            None => x,
        };
        for block in &self.blocks {
            x = block.forward(&x, language)?;
        }
        x.narrow(1, self.cfg.prefix_tokens(), gh * gw)
    }
}

/// All vision branches; output is the per-patch concatenation.
#[derive(Debug, Clone)]
pub struct VisionBackbone {
    branches: Vec<Vit>,
}

impl VisionBackbone {
    pub fn new(vb: VarBuilder, cfg: &VlaConfig) -> Result<Self> {
        let branches = cfg
            .vision
            .iter()
            .zip(BRANCH_PREFIXES)
            .map(|(v, prefix)| {
                let film = cfg.film.then_some(cfg.llm.hidden);
                Vit::new(vb.pp(prefix), v, cfg.image_size, cfg.patch_size, film)
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { branches })
    }

    /// `pixels`: (N, 3, H, W) in [0, 1] -> (N, patches, sum of branch widths);
    /// `language`: (N, LLM width), the mean prompt embedding FiLM reads (ignored without).
    pub fn forward(&self, pixels: &Tensor, language: Option<&Tensor>) -> Result<Tensor> {
        let feats = self
            .branches
            .iter()
            .map(|b| b.forward(pixels, language))
            .collect::<Result<Vec<_>>>()?;
        Tensor::cat(&feats, 2)
    }
}

/// Whether `name` is one of FiLM's projections (`...blocks.N.scale|shift.*`, see
/// [`VlaConfig::film`]).
pub fn is_film_parameter(name: &str) -> bool {
    BRANCH_PREFIXES.iter().any(|p| name.starts_with(p))
        && (name.contains(".scale.") || name.contains(".shift."))
}

/// Tensor-name prefixes present in OpenVLA-OFT checkpoints that this model never runs.
pub fn unused_checkpoint_prefixes(cfg: &VlaConfig) -> Vec<String> {
    let mut out = Vec::new();
    for (v, prefix) in cfg.vision.iter().zip(BRANCH_PREFIXES) {
        out.push(format!("{prefix}.blocks.{}.", v.layers - 1));
        out.push(format!("{prefix}.norm."));
        out.push(format!("{prefix}.attn_pool."));
        out.push(format!("{prefix}.head."));
    }
    out.push("language_model.lm_head.".to_string());
    out
}
