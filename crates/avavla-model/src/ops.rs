//! Numeric building blocks shared by every component: linear layers, norms, softmax,
//! rotary embeddings and attention, plus a FLOP counter.
//!
//! Why not candle-nn's versions directly: in candle 0.11 the fused `softmax_last_dim`,
//! `layer_norm`, `rms_norm` and `rope` kernels have no backward pass and silently drop
//! gradients. Each op here uses the fused kernel when its input is not part of an autodiff
//! graph (inference: fast) and the composite, differentiable form otherwise (training:
//! correct). The choice is made per call from `Tensor::track_op`, so there is one model
//! code path for both. Every matrix product goes through [`matmul`], which adds its
//! 2*m*n*k FLOPs to a process-wide counter: `bench` reports FLOPs measured from the
//! shapes actually run (pruned sequences included), not from a separate formula.

use std::sync::atomic::{AtomicU64, Ordering};

use candle_core::{DType, Module, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};

static FLOPS: AtomicU64 = AtomicU64::new(0);

/// FLOPs of all matrix products since the process started (see [`matmul`]).
pub fn flops_so_far() -> u64 {
    FLOPS.load(Ordering::Relaxed)
}

/// Batched matrix product `a @ b` over matching (or broadcast) leading dimensions.
pub fn matmul(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let out = a.broadcast_matmul(b)?;
    let k = a.dim(D::Minus1)? as u64;
    FLOPS.fetch_add(2 * out.elem_count() as u64 * k, Ordering::Relaxed);
    Ok(out)
}

/// Init of freshly created embedding tables and prefix tokens: N(0, 0.02), as HF/timm.
pub const EMBEDDING_INIT: Init = Init::Randn {
    mean: 0.0,
    stdev: 0.02,
};

/// Init of a freshly created linear or convolution weight with `fan_in` inputs:
/// U(-1/sqrt(fan_in), 1/sqrt(fan_in)), PyTorch's default for `nn.Linear` / `nn.Conv2d`
/// (kaiming_uniform with a = sqrt 5). A fixed N(0, 0.02) shrinks the signal of narrow
/// from-scratch models at every layer (std 0.02 * sqrt(128) = 0.23 per layer at width
/// 128), which left the projector's output far below the RMSNorm epsilon and the
/// quickstart's policies blind to the image for hundreds of steps.
pub fn fan_in_init(fan_in: usize) -> Init {
    let bound = 1.0 / (fan_in.max(1) as f64).sqrt();
    Init::Uniform {
        lo: -bound,
        up: bound,
    }
}

/// `y = x W^T + b`, the PyTorch `nn.Linear` layout (`weight`: out x in).
#[derive(Debug, Clone)]
pub struct Linear {
    pub weight: Tensor,
    pub bias: Option<Tensor>,
}

impl Linear {
    pub fn new(vb: VarBuilder, in_dim: usize, out_dim: usize, bias: bool) -> Result<Self> {
        let weight = vb.get_with_hints((out_dim, in_dim), "weight", fan_in_init(in_dim))?;
        let bias = if bias {
            Some(vb.get_with_hints(out_dim, "bias", Init::Const(0.0))?)
        } else {
            None
        };
        Ok(Self { weight, bias })
    }
}

/// The query, key and value projections of an attention layer, split into heads, with the
/// rotary embedding on queries and keys: the part the LLM's self-attention and the AVA
/// module's attentions share (`kv_heads < heads` is grouped-query attention).
#[derive(Debug, Clone)]
pub struct RotaryQkv {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    heads: usize,
    kv_heads: usize,
}

impl RotaryQkv {
    /// `q_proj`, `k_proj`, `v_proj` under `vb`, from width `dim` to heads of `head_dim`.
    pub fn new(
        vb: &VarBuilder,
        dim: usize,
        (heads, kv_heads, head_dim): (usize, usize, usize),
        bias: bool,
    ) -> Result<Self> {
        Ok(Self {
            q_proj: Linear::new(vb.pp("q_proj"), dim, heads * head_dim, bias)?,
            k_proj: Linear::new(vb.pp("k_proj"), dim, kv_heads * head_dim, bias)?,
            v_proj: Linear::new(vb.pp("v_proj"), dim, kv_heads * head_dim, bias)?,
            heads,
            kv_heads,
        })
    }

    pub fn heads(&self) -> (usize, usize) {
        (self.heads, self.kv_heads)
    }

    /// (q, k, v) of queries from `q_in` and keys and values from `kv_in`: (B, heads, Lq,
    /// head_dim) and twice (B, kv_heads, Lk, head_dim).
    pub fn forward(
        &self,
        q_in: &Tensor,
        kv_in: &Tensor,
        q_rope: &(Tensor, Tensor),
        k_rope: &(Tensor, Tensor),
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let q = split_heads(&self.q_proj.forward(q_in)?, self.heads)?;
        let k = split_heads(&self.k_proj.forward(kv_in)?, self.kv_heads)?;
        let v = split_heads(&self.v_proj.forward(kv_in)?, self.kv_heads)?;
        let q = apply_rope(&q, &q_rope.0, &q_rope.1)?;
        let k = apply_rope(&k, &k_rope.0, &k_rope.1)?;
        Ok((q, k, v))
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims();
        let in_dim = dims[dims.len() - 1];
        let rows: usize = dims[..dims.len() - 1].iter().product();
        let x2 = x.reshape((rows, in_dim))?;
        let y = matmul(&x2, &self.weight.t()?)?;
        let y = match &self.bias {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        };
        let mut out_dims = dims[..dims.len() - 1].to_vec();
        out_dims.push(self.weight.dim(0)?);
        y.reshape(out_dims)
    }
}

/// LayerNorm over the last dimension (`weight`, `bias`).
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    pub fn new(vb: VarBuilder, dim: usize, eps: f64) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(dim, "weight", Init::Const(1.0))?,
            bias: vb.get_with_hints(dim, "bias", Init::Const(0.0))?,
            eps,
        })
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if !differentiable(x, &self.weight) && x.is_contiguous() {
            return candle_nn::ops::layer_norm(x, &self.weight, &self.bias, self.eps as f32);
        }
        let dim = x.dim(D::Minus1)? as f64;
        let centred = x.broadcast_sub(&(x.sum_keepdim(D::Minus1)? / dim)?)?;
        let var = (centred.sqr()?.sum_keepdim(D::Minus1)? / dim)?;
        centred
            .broadcast_div(&(var + self.eps)?.sqrt()?)?
            .broadcast_mul(&self.weight)?
            .broadcast_add(&self.bias)
    }
}

/// RMSNorm over the last dimension (`weight` only), Llama / Qwen2.
#[derive(Debug, Clone)]
pub struct RmsNorm {
    weight: Tensor,
    eps: f64,
}

impl RmsNorm {
    pub fn new(vb: VarBuilder, dim: usize, eps: f64) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(dim, "weight", Init::Const(1.0))?,
            eps,
        })
    }
}

impl Module for RmsNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if !differentiable(x, &self.weight) && x.is_contiguous() {
            return candle_nn::ops::rms_norm(x, &self.weight, self.eps as f32);
        }
        let dim = x.dim(D::Minus1)? as f64;
        let ms = (x.sqr()?.sum_keepdim(D::Minus1)? / dim)?;
        x.broadcast_div(&(ms + self.eps)?.sqrt()?)?
            .broadcast_mul(&self.weight)
    }
}

fn differentiable(x: &Tensor, weight: &Tensor) -> bool {
    x.track_op() || weight.track_op()
}

/// Softmax over the last dimension.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if x.track_op() {
        candle_nn::ops::softmax(x, D::Minus1)
    } else {
        candle_nn::ops::softmax_last_dim(x)
    }
}

/// Rotary position tables for arbitrary (per-sequence) positions.
///
/// `positions`: (B, L) u32. Returns `(cos, sin)` each (B, L, head_dim / 2), the
/// non-interleaved ("rotate half") convention of HF Llama / Qwen2.
pub fn rope_tables(positions: &Tensor, head_dim: usize, theta: f64) -> Result<(Tensor, Tensor)> {
    let half = head_dim / 2;
    let inv_freq: Vec<f32> = (0..half)
        .map(|i| (1.0 / theta.powf(2.0 * i as f64 / head_dim as f64)) as f32)
        .collect();
    let inv_freq = Tensor::from_vec(inv_freq, (1, 1, half), positions.device())?;
    let pos = positions.to_dtype(DType::F32)?.unsqueeze(2)?;
    let angles = pos.broadcast_mul(&inv_freq)?;
    Ok((angles.cos()?, angles.sin()?))
}

/// Applies rotary embeddings to `x` (B, H, L, head_dim) with tables from [`rope_tables`].
pub fn apply_rope(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    if !x.track_op() {
        return candle_nn::rotary_emb::rope(&x.contiguous()?, cos, sin);
    }
    let cos = Tensor::cat(&[cos, cos], D::Minus1)?.unsqueeze(1)?;
    let sin = Tensor::cat(&[sin, sin], D::Minus1)?.unsqueeze(1)?;
    let half = x.dim(D::Minus1)? / 2;
    let x1 = x.narrow(D::Minus1, 0, half)?;
    let x2 = x.narrow(D::Minus1, half, half)?;
    let rotated = Tensor::cat(&[&x2.neg()?, &x1], D::Minus1)?;
    x.broadcast_mul(&cos)? + rotated.broadcast_mul(&sin)?
}

/// Scaled dot-product attention, `softmax(q k^T / sqrt(d) + bias) v`, no causal mask.
///
/// `q`: (B, H, Lq, d); `k`, `v`: (B, H, Lk, d); `bias`: broadcastable to (B, H, Lq, Lk).
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let scale = 1.0 / (q.dim(D::Minus1)? as f64).sqrt();
    let scores = (matmul(&q.contiguous()?, &k.t()?.contiguous()?)? * scale)?;
    let scores = match bias {
        Some(b) => scores.broadcast_add(b)?,
        None => scores,
    };
    matmul(&softmax_last_dim(&scores)?, &v.contiguous()?)
}

/// Splits (B, L, H * d) into (B, H, L, d).
pub fn split_heads(x: &Tensor, heads: usize) -> Result<Tensor> {
    let (b, l, hd) = x.dims3()?;
    x.reshape((b, l, heads, hd / heads))?.transpose(1, 2)
}

/// Inverse of [`split_heads`].
pub fn merge_heads(x: &Tensor) -> Result<Tensor> {
    let (b, h, l, d) = x.dims4()?;
    x.transpose(1, 2)?.reshape((b, l, h * d))
}

/// Repeats each of `kv_heads` key/value heads `n_rep` times (grouped-query attention).
pub fn repeat_kv(x: &Tensor, n_rep: usize) -> Result<Tensor> {
    if n_rep == 1 {
        return Ok(x.clone());
    }
    let (b, h, l, d) = x.dims4()?;
    x.unsqueeze(2)?
        .broadcast_as((b, h, n_rep, l, d))?
        .reshape((b, h * n_rep, l, d))
}

/// Two-layer MLP `Linear -> SiLU -> Dropout -> Linear` with the released AVA code's
/// parameter indices (`.0`, `.3`); `silu_out` adds the SiLU on the output that the text
/// and state encoders have. Dropout is the identity at inference and in our training.
#[derive(Debug, Clone)]
pub struct SiluMlp {
    fc_in: Linear,
    fc_out: Linear,
    silu_out: bool,
}

impl SiluMlp {
    pub fn new(vb: VarBuilder, dims: (usize, usize, usize), silu_out: bool) -> Result<Self> {
        Ok(Self {
            fc_in: Linear::new(vb.pp("0"), dims.0, dims.1, true)?,
            fc_out: Linear::new(vb.pp("3"), dims.1, dims.2, true)?,
            silu_out,
        })
    }
}

impl Module for SiluMlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.fc_out.forward(&self.fc_in.forward(x)?.silu()?)?;
        if self.silu_out {
            y.silu()
        } else {
            Ok(y)
        }
    }
}
