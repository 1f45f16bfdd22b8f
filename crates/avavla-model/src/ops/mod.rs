//! Numeric building blocks shared by every component: linear layers, norms, softmax,
//! rotary embeddings, attention, activations and broadcasts, plus a FLOP counter.
//!
//! Why not candle-nn's versions directly: in candle 0.11 the fused `softmax_last_dim`,
//! `layer_norm`, `rms_norm` and `rope` kernels have no backward pass and silently drop
//! gradients. Each op here picks, per call, from `Tensor::track_op` and the device (so
//! there is one model code path for both): on the CPU in f32, linear layers, attention's
//! scores-to-probabilities, softmax and the activations are kernels of [`kernels`], in
//! inference and training alike (they are faster than candle's: vectorised `exp`, `erf`
//! and `tanh`, the bias written into the product); the norms, rope and broadcasts are
//! candle's fused kernels outside an autodiff graph and kernels of [`kernels`] with a
//! backward of their own inside one; elsewhere (CUDA, or another dtype than f32)
//! candle's fused kernels, or in a graph the composite, differentiable forms
//! ([`with_candle_ops`] takes those on the CPU too; `kernels::matmul` says why the linear
//! layer and the scores are single kernels). Every matrix product goes through [`matmul`]
//! or counts itself, adding its 2*m*n*k FLOPs to a process-wide counter: `bench` reports
//! FLOPs measured from the shapes actually run (pruned sequences included), not from a
//! separate formula.

use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::LocalKey;

use candle_core::{DType, Device, Module, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};

pub mod kernels;
pub use kernels::Activation;

static FLOPS: AtomicU64 = AtomicU64::new(0);

/// FLOPs of all matrix products since the process started (see [`matmul`]).
pub fn flops_so_far() -> u64 {
    FLOPS.load(Ordering::Relaxed)
}

/// Runs `f` on a worker of a rayon pool of the calling thread's own, the pool that the
/// loops of candle's CPU kernels (its fused norms and rope, its elementwise maps) and the
/// GEMM then split over. Called from outside any pool, each such loop hands its work to
/// a worker of rayon's global pool and puts the caller to sleep until it is done: two
/// context switches per op, about 3 % of the `small` preset's batched step in perf
/// (futex wake-ups; docs/research-log.md, "Cross-thread wake-ups"), more with one thread.
/// Inside a worker the same loops run in place (or are shared by work stealing). The pool
/// is per calling thread, with candle's thread count, so that callers stepping side by
/// side (the quickstart trains a variant per core) do not queue on one global pool. Wrap
/// whole steps, not single ops. Inside [`with_candle_ops`], `f` runs inside it too.
pub fn on_kernel_pool<T: Send>(f: impl FnOnce() -> T + Send) -> T {
    thread_local! {
        static POOL: Option<rayon::ThreadPool> = rayon::ThreadPoolBuilder::new()
            .num_threads(candle_core::utils::get_num_threads())
            .build()
            .ok();
    }
    if rayon::current_thread_index().is_some() {
        return f();
    }
    let candle_ops = CANDLE_OPS.get();
    let f = move || match candle_ops {
        true => with_candle_ops(f),
        false => f(),
    };
    POOL.with(|pool| match pool {
        Some(pool) => pool.install(f),
        // No pool could be started (no threads left): run on the calling thread.
        None => f(),
    })
}

/// Batched matrix product `a @ b` over matching (or broadcast) leading dimensions.
pub fn matmul(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let out = product(a, b)?;
    count_flops(out.elem_count(), a.dim(D::Minus1)?);
    Ok(out)
}

/// `a @ b` (broadcast), not counted. candle's CPU matmul has no bf16 (its `gemm` takes
/// f16, f32 and f64): on the CPU a bf16 product is taken of the bf16 values in f32 and
/// rounded back to bf16 once, what a bf16 GEMM accumulating in f32 (cuBLAS's) computes.
pub(crate) fn product(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    if a.device().is_cpu() && a.dtype() == DType::BF16 {
        let (a, b) = (a.to_dtype(DType::F32)?, b.to_dtype(DType::F32)?);
        return a.broadcast_matmul(&b)?.to_dtype(DType::BF16);
    }
    a.broadcast_matmul(b)
}

/// Adds the 2 * outputs * k FLOPs of a matrix product to [`flops_so_far`].
fn count_flops(outputs: usize, k: usize) {
    FLOPS.fetch_add(2 * (outputs * k) as u64, Ordering::Relaxed);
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
    weight: Weight,
    bias: Option<Tensor>,
}

/// A linear layer's weight: the tensor, or in a model built by [`with_packed_weights`]
/// only its packed form (the same values, no second copy kept; always on the CPU).
#[derive(Debug, Clone)]
enum Weight {
    Plain(Tensor),
    Packed(Arc<kernels::PackedWeight>),
}

thread_local! {
    static PACK_WEIGHTS: Cell<bool> = const { Cell::new(false) };
    static CANDLE_OPS: Cell<bool> = const { Cell::new(false) };
}

/// Runs `f` with `flag` set on this thread, restoring its value afterwards (also when
/// `f` panics).
fn with_flag<T>(flag: &'static LocalKey<Cell<bool>>, f: impl FnOnce() -> T) -> T {
    struct Restore(&'static LocalKey<Cell<bool>>, bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            self.0.set(self.1);
        }
    }
    let _restore = Restore(flag, flag.replace(true));
    f()
}

/// Runs `build` with the linear layers it makes on this thread keeping their weights
/// packed for the inference product ([`kernels::PackedWeight`]), where this CPU runs it
/// ([`kernels::packs_weights`]) and the weight is a plain f32 CPU tensor (never a `Var`,
/// whose values change in place). Only for models whose weights never change afterwards:
/// the packed copy does not follow the tensor it was made from.
pub fn with_packed_weights<T>(build: impl FnOnce() -> T) -> T {
    with_flag(&PACK_WEIGHTS, build)
}

/// Runs `f` with the ops it calls on this thread taking the forms they take on every
/// device other than the CPU (CUDA): candle's fused kernels outside an autodiff graph,
/// its composite, differentiable forms inside one, no packed weights for the layers
/// built. On the CPU in f32 that is the check that the kernels of [`kernels`] compute
/// what a CUDA build computes (tests compare the two on the whole model); the choice
/// itself is made by each op from its tensors' device and dtype. It holds on this thread
/// and in [`on_kernel_pool`], not on other threads `f` starts.
pub fn with_candle_ops<T>(f: impl FnOnce() -> T) -> T {
    with_flag(&CANDLE_OPS, f)
}

impl Linear {
    pub fn new(vb: VarBuilder, in_dim: usize, out_dim: usize, bias: bool) -> Result<Self> {
        let weight = vb.get_with_hints((out_dim, in_dim), "weight", fan_in_init(in_dim))?;
        let bias = if bias {
            Some(vb.get_with_hints(out_dim, "bias", Init::Const(0.0))?)
        } else {
            None
        };
        let packable = PACK_WEIGHTS.get()
            && kernels::packs_weights()
            && !weight.is_variable()
            && kernels::supported(&[&weight]);
        let packed = match packable {
            true => {
                let values = weight.flatten_all()?.to_vec1::<f32>()?;
                kernels::PackedWeight::new(&values, out_dim, in_dim)?
            }
            false => None,
        };
        let weight = match packed {
            Some(p) => Weight::Packed(Arc::new(p)),
            None => Weight::Plain(weight),
        };
        Ok(Self { weight, bias })
    }

    /// The weight (out, in) as a tensor (unpacked again from a packed one).
    pub fn weight(&self) -> Result<Tensor> {
        match &self.weight {
            Weight::Plain(w) => Ok(w.clone()),
            Weight::Packed(p) => Tensor::from_vec(p.unpack(), p.dims(), &Device::Cpu),
        }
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
        if let Weight::Packed(packed) = &self.weight {
            let mut inputs = vec![x];
            inputs.extend(&self.bias);
            if !x.track_op() && kernels::supported(&inputs) {
                count_flops(rows * packed.dims().0, in_dim);
                return kernels::packed_linear(x, packed, self.bias.as_ref());
            }
        }
        let weight = self.weight()?;
        let mut inputs = vec![x, &weight];
        inputs.extend(&self.bias);
        if kernels::supported(&inputs) {
            count_flops(rows * weight.dim(0)?, in_dim);
            return kernels::linear(x, &weight, self.bias.as_ref());
        }
        let y = matmul(&x.reshape((rows, in_dim))?, &weight.t()?)?;
        let y = match &self.bias {
            Some(b) => broadcast_add(&y, b)?,
            None => y,
        };
        let mut out_dims = dims[..dims.len() - 1].to_vec();
        out_dims.push(weight.dim(0)?);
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
        if kernels::supported(&[x, &self.weight, &self.bias]) {
            return kernels::layer_norm(x, &self.weight, &self.bias, self.eps);
        }
        layer_norm_composite(x, &self.weight, &self.bias, self.eps)
    }
}

/// LayerNorm written with candle's differentiable elementary ops.
fn layer_norm_composite(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    let dim = x.dim(D::Minus1)? as f64;
    let centred = x.broadcast_sub(&(x.sum_keepdim(D::Minus1)? / dim)?)?;
    let var = (centred.sqr()?.sum_keepdim(D::Minus1)? / dim)?;
    centred
        .broadcast_div(&(var + eps)?.sqrt()?)?
        .broadcast_mul(weight)?
        .broadcast_add(bias)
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
        if kernels::supported(&[x, &self.weight]) {
            return kernels::rms_norm(x, &self.weight, self.eps);
        }
        rms_norm_composite(x, &self.weight, self.eps)
    }
}

/// RMSNorm written with candle's differentiable elementary ops.
fn rms_norm_composite(x: &Tensor, weight: &Tensor, eps: f64) -> Result<Tensor> {
    let dim = x.dim(D::Minus1)? as f64;
    let ms = (x.sqr()?.sum_keepdim(D::Minus1)? / dim)?;
    x.broadcast_div(&(ms + eps)?.sqrt()?)?.broadcast_mul(weight)
}

fn differentiable(x: &Tensor, weight: &Tensor) -> bool {
    x.track_op() || weight.track_op()
}

/// Softmax over the last dimension. In bf16 or f16 on the CPU it runs in f32, rounded
/// once: candle's CPU softmax sums in the tensor's own dtype, its CUDA kernel in f32.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if kernels::supported(&[x]) {
        kernels::softmax_last_dim(x)
    } else if x.device().is_cpu() && matches!(x.dtype(), DType::BF16 | DType::F16) {
        softmax_last_dim(&x.to_dtype(DType::F32)?)?.to_dtype(x.dtype())
    } else if !x.track_op() {
        candle_nn::ops::softmax_last_dim(x)
    } else {
        candle_nn::ops::softmax(x, D::Minus1)
    }
}

/// `act(x)` elementwise.
pub fn activation(x: &Tensor, act: Activation) -> Result<Tensor> {
    if kernels::supported(&[x]) {
        return kernels::activation(x, act);
    }
    match act {
        Activation::Silu => x.silu(),
        Activation::GeluErf => x.gelu_erf(),
        Activation::GeluTanh => x.gelu(),
    }
}

/// `silu(gate) * up`, the SwiGLU of Llama's MLP.
pub fn swiglu(gate: &Tensor, up: &Tensor) -> Result<Tensor> {
    if kernels::supported(&[gate, up]) && gate.shape() == up.shape() {
        return kernels::swiglu(gate, up);
    }
    activation(gate, Activation::Silu)? * up
}

/// Whether a broadcast of `a` and `b` runs as a kernel of [`kernels`]: in a graph, on the
/// CPU in f32, `b` broadcast to `a`'s shape.
fn broadcast_kernel(a: &Tensor, b: &Tensor) -> bool {
    in_kernel_graph(&[a, b]) && kernels::broadcasts_to(a, b)
}

/// Whether an op over `inputs` is part of an autodiff graph that the kernels of
/// [`kernels`] can run: some input is tracked, all are f32 on the CPU.
fn in_kernel_graph(inputs: &[&Tensor]) -> bool {
    inputs.iter().any(|t| t.track_op()) && kernels::supported(inputs)
}

/// `a + b`, `b` broadcast (candle's `broadcast_add`).
pub fn broadcast_add(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    if broadcast_kernel(a, b) {
        kernels::broadcast_add(a, b)
    } else {
        a.broadcast_add(b)
    }
}

/// `a * b`, `b` broadcast (candle's `broadcast_mul`).
pub fn broadcast_mul(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    if broadcast_kernel(a, b) {
        kernels::broadcast_mul(a, b)
    } else {
        a.broadcast_mul(b)
    }
}

/// Rotary position tables for arbitrary (per-sequence) positions.
///
/// `positions`: (B, L) u32. Returns `(cos, sin)` each (B, L, head_dim / 2), the
/// non-interleaved ("rotate half") convention of HF Llama / Qwen2, computed in f32 and
/// stored in `dtype` (the queries' and keys').
pub fn rope_tables(
    positions: &Tensor,
    head_dim: usize,
    theta: f64,
    dtype: DType,
) -> Result<(Tensor, Tensor)> {
    let half = head_dim / 2;
    let inv_freq: Vec<f32> = (0..half)
        .map(|i| (1.0 / theta.powf(2.0 * i as f64 / head_dim as f64)) as f32)
        .collect();
    let inv_freq = Tensor::from_vec(inv_freq, (1, 1, half), positions.device())?;
    let pos = positions.to_dtype(DType::F32)?.unsqueeze(2)?;
    let angles = pos.broadcast_mul(&inv_freq)?;
    Ok((
        angles.cos()?.to_dtype(dtype)?,
        angles.sin()?.to_dtype(dtype)?,
    ))
}

/// Applies rotary embeddings to `x` (B, H, L, head_dim) with tables from [`rope_tables`].
pub fn apply_rope(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    if !x.track_op() {
        return candle_nn::rotary_emb::rope(&x.contiguous()?, cos, sin);
    }
    if kernels::supported(&[x, cos, sin]) {
        return kernels::rope(x, cos, sin);
    }
    rope_composite(x, cos, sin)
}

/// The rotary embedding written with candle's differentiable elementary ops.
fn rope_composite(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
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
    let probs = if fused_scores(q, k, bias)? {
        let (b, h, lq, d) = q.dims4()?;
        count_flops(b * h * lq * k.dim(2)?, d);
        kernels::attention_probs(q, k, bias, scale)?
    } else {
        let scores = (matmul(&q.contiguous()?, &k.t()?.contiguous()?)? * scale)?;
        let scores = match bias {
            Some(b) => broadcast_add(&scores, b)?,
            None => scores,
        };
        softmax_last_dim(&scores)?
    };
    matmul(&probs, &v.contiguous()?)
}

/// Whether attention's scores run as one kernel ([`kernels::attention_probs`]): on the
/// CPU in f32, (B, H, L, d) inputs and a rank-4 bias that broadcasts to the
/// scores.
fn fused_scores(q: &Tensor, k: &Tensor, bias: Option<&Tensor>) -> Result<bool> {
    let mut inputs = vec![q, k];
    inputs.extend(bias);
    if !kernels::supported(&inputs) || q.rank() != 4 || k.rank() != 4 {
        return Ok(false);
    }
    let scores = [q.dim(0)?, q.dim(1)?, q.dim(2)?, k.dim(2)?];
    Ok(bias.is_none_or(|b| b.rank() == 4 && kernels::shape_broadcasts_to(&scores, b.dims())))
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
        let h = activation(&self.fc_in.forward(x)?, Activation::Silu)?;
        let y = self.fc_out.forward(&h)?;
        if self.silu_out {
            activation(&y, Activation::Silu)
        } else {
            Ok(y)
        }
    }
}

#[cfg(test)]
mod tests {
    //! The kernels with a backward against candle's composite, differentiable forms on
    //! random inputs: values and the gradients of every input.
    use super::*;
    use candle_core::{Device, Var};

    /// Random tensor of `shape` as a variable.
    fn var(shape: &[usize], seed: u64) -> Var {
        let n: usize = shape.iter().product();
        let mut state = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let v: Vec<f32> = (0..n)
            .map(|_| {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((state >> 33) as f32 / (1u64 << 31) as f32) * 4.0 - 2.0
            })
            .collect();
        Var::from_tensor(&Tensor::from_vec(v, shape, &Device::Cpu).unwrap()).unwrap()
    }

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        assert_eq!(a.dims(), b.dims());
        let d = || (a - b)?.abs()?.max_all()?.to_scalar::<f32>();
        d().unwrap()
    }

    /// Checks `kernel` against `composite` on the variables `inputs`: values, and the
    /// gradients of `sum(y * r)` for a random `r`, within `tol`.
    fn check(
        inputs: &[Var],
        kernel: impl Fn(&[&Tensor]) -> Result<Tensor>,
        composite: impl Fn(&[&Tensor]) -> Result<Tensor>,
        tol: f32,
    ) {
        let ts: Vec<Tensor> = inputs.iter().map(|v| v.as_tensor().clone()).collect();
        check_inputs(&ts, kernel, composite, tol);
    }

    /// [`check`] on inputs of which only the tracked ones (variables) take a gradient:
    /// the kernel's backward gives none to the others.
    fn check_inputs(
        inputs: &[Tensor],
        kernel: impl Fn(&[&Tensor]) -> Result<Tensor>,
        composite: impl Fn(&[&Tensor]) -> Result<Tensor>,
        tol: f32,
    ) {
        let ts: Vec<&Tensor> = inputs.iter().collect();
        let (yk, yc) = (kernel(&ts).unwrap(), composite(&ts).unwrap());
        assert!(
            max_abs_diff(&yk, &yc) < tol,
            "values differ by {}",
            max_abs_diff(&yk, &yc)
        );
        let r = var(yk.dims(), 99);
        let grads = |y: &Tensor| (y * r.as_tensor()).unwrap().sum_all().unwrap().backward();
        let (gk, gc) = (grads(&yk).unwrap(), grads(&yc).unwrap());
        for (i, t) in ts.iter().enumerate() {
            if !t.track_op() {
                assert!(gk.get(t).is_none(), "input {i} takes no gradient");
                continue;
            }
            let (a, b) = (
                gk.get(t).expect("kernel gradient"),
                gc.get(t).expect("gradient"),
            );
            let d = max_abs_diff(a, b);
            assert!(d < tol, "gradient of input {i} differs by {d}");
        }
    }

    #[test]
    fn with_candle_ops_holds_in_its_scope_and_the_kernel_pool_only() {
        let x = Tensor::zeros(4, DType::F32, &Device::Cpu).unwrap();
        let runs_kernels = || kernels::supported(&[&x]);
        assert!(runs_kernels());
        assert!(!with_candle_ops(runs_kernels));
        assert!(!with_candle_ops(|| on_kernel_pool(runs_kernels)));
        assert!(with_candle_ops(|| std::thread::scope(|s| s
            .spawn(runs_kernels)
            .join()
            .unwrap())));
        let panicked = std::panic::catch_unwind(|| with_candle_ops(|| panic!("inside")));
        assert!(panicked.is_err());
        assert!(runs_kernels(), "restored after a panic");
        assert!(on_kernel_pool(runs_kernels));
    }

    #[test]
    fn on_kernel_pool_runs_on_a_pool_worker_and_nests() {
        assert_eq!(rayon::current_thread_index(), None);
        let (outer, inner) = on_kernel_pool(|| {
            let outer = rayon::current_thread_index();
            (outer, on_kernel_pool(rayon::current_thread_index))
        });
        assert!(outer.is_some(), "f ran outside rayon's pool");
        assert_eq!(inner, outer, "a nested call moved to another worker");
        // Two callers side by side each get a pool of their own, so both are inside theirs
        // at the same time: each hears from the other (on one shared one-thread pool, the
        // second would only start once the first had given up waiting).
        let (b_tells_a, a_hears) = std::sync::mpsc::channel();
        let (a_tells_b, b_hears) = std::sync::mpsc::channel();
        let meet = |tell: std::sync::mpsc::Sender<()>, hear: std::sync::mpsc::Receiver<()>| {
            move || {
                on_kernel_pool(move || {
                    tell.send(()).unwrap();
                    hear.recv_timeout(std::time::Duration::from_secs(10))
                        .is_ok()
                })
            }
        };
        std::thread::scope(|s| {
            let a = s.spawn(meet(a_tells_b, a_hears));
            let b = s.spawn(meet(b_tells_a, b_hears));
            assert!(a.join().unwrap() && b.join().unwrap(), "the callers queued");
        });
    }

    #[test]
    fn softmax_matches_the_composite() {
        check(
            &[var(&[2, 3, 5, 7], 1)],
            |t| kernels::softmax_last_dim(t[0]),
            |t| candle_nn::ops::softmax(t[0], D::Minus1),
            1e-5,
        );
    }

    #[test]
    fn norms_match_the_composites() {
        let (x, w, b) = (var(&[3, 4, 16], 2), var(&[16], 3), var(&[16], 4));
        check(
            &[x.clone(), w.clone()],
            |t| kernels::rms_norm(t[0], t[1], 1e-6),
            |t| rms_norm_composite(t[0], t[1], 1e-6),
            1e-4,
        );
        check(
            &[x, w, b],
            |t| kernels::layer_norm(t[0], t[1], t[2], 1e-5),
            |t| layer_norm_composite(t[0], t[1], t[2], 1e-5),
            1e-4,
        );
    }

    #[test]
    fn rope_matches_the_composite() {
        let pos = Tensor::new(&[[0u32, 3, 1, 7, 2], [5, 5, 6, 0, 9]], &Device::Cpu).unwrap();
        let (cos, sin) = rope_tables(&pos, 8, 10000.0, DType::F32).unwrap();
        check(
            &[var(&[2, 3, 5, 8], 5)],
            |t| kernels::rope(t[0], &cos, &sin),
            |t| rope_composite(t[0], &cos, &sin),
            1e-5,
        );
    }

    #[test]
    fn broadcasts_match_candle() {
        // b broadcast over leading dims, over a middle dim, over the last dim, and equal.
        for (a, b) in [
            (vec![2, 3, 4, 5], vec![5]),
            (vec![2, 3, 4, 5], vec![2, 1, 4, 5]),
            (vec![2, 3, 4, 5], vec![3, 1, 1]),
            (vec![2, 3, 4], vec![2, 3, 4]),
        ] {
            let inputs = [var(&a, 6), var(&b, 7)];
            check(
                &inputs,
                |t| kernels::broadcast_add(t[0], t[1]),
                |t| t[0].broadcast_add(t[1]),
                1e-5,
            );
            check(
                &inputs,
                |t| kernels::broadcast_mul(t[0], t[1]),
                |t| t[0].broadcast_mul(t[1]),
                1e-5,
            );
        }
        // Scalars and shapes that do not broadcast are left to candle.
        let (scalar, row) = (var(&[], 1), var(&[4], 2));
        assert!(!kernels::broadcasts_to(
            scalar.as_tensor(),
            scalar.as_tensor()
        ));
        assert!(!kernels::broadcasts_to(row.as_tensor(), &var(&[3], 3)));
        let sum = broadcast_add(scalar.as_tensor(), scalar.as_tensor()).unwrap();
        assert_eq!(sum.dims(), &[] as &[usize]);
    }

    #[test]
    fn activations_match_candle() {
        for (act, tol) in [
            (Activation::Silu, 1e-5),
            (Activation::GeluErf, 1e-5),
            (Activation::GeluTanh, 1e-5),
        ] {
            check(
                &[var(&[4, 33], 8)],
                |t| kernels::activation(t[0], act),
                |t| match act {
                    Activation::Silu => t[0].silu(),
                    Activation::GeluErf => t[0].gelu_erf(),
                    Activation::GeluTanh => t[0].gelu(),
                },
                tol,
            );
        }
    }

    #[test]
    fn swiglu_matches_candle() {
        check(
            &[var(&[3, 2, 17], 9), var(&[3, 2, 17], 10)],
            |t| kernels::swiglu(t[0], t[1]),
            |t| t[0].silu()? * t[1],
            1e-5,
        );
    }

    #[test]
    fn linear_matches_the_composite() {
        // x with leading dimensions (2, 3): they are rows of the one product.
        let (x, w, b) = (var(&[2, 3, 5], 12), var(&[3, 5], 13), var(&[3], 14));
        let composite = |t: &[&Tensor]| {
            let y = t[0].broadcast_matmul(&t[1].t()?)?;
            t.get(2).map_or(Ok(y.clone()), |b| y.broadcast_add(b))
        };
        check(
            &[x.clone(), w.clone(), b],
            |t| kernels::linear(t[0], t[1], Some(t[2])),
            composite,
            1e-5,
        );
        check(
            &[x, w],
            |t| kernels::linear(t[0], t[1], None),
            composite,
            1e-5,
        );
    }

    #[test]
    fn attention_probs_match_the_composite() {
        // The LLM's bias (B, 1, L, L), one broadcast over all but the keys, and none.
        let (q, k) = (var(&[2, 3, 5, 4], 15), var(&[2, 3, 7, 4], 16));
        let composite = |t: &[&Tensor]| {
            let s = (t[0].matmul(&t[1].t()?)? * 0.5)?;
            let s = t.get(2).map_or(Ok(s.clone()), |b| s.broadcast_add(b))?;
            candle_nn::ops::softmax(&s, D::Minus1)
        };
        for bias in [var(&[2, 1, 5, 7], 17), var(&[1, 1, 1, 7], 18)] {
            check(
                &[q.clone(), k.clone(), bias],
                |t| kernels::attention_probs(t[0], t[1], Some(t[2]), 0.5),
                composite,
                1e-5,
            );
        }
        check(
            &[q, k],
            |t| kernels::attention_probs(t[0], t[1], None, 0.5),
            composite,
            1e-5,
        );
    }

    #[test]
    fn backward_products_skip_inputs_without_gradients() {
        // Past gemm's small-matrix paths (the backward's products fill fresh buffers
        // without zeroing them first), with inputs that take no gradient, as the patches
        // of the ViT, a frozen weight and an attention mask do.
        let constant = |dims: &[usize], seed| var(dims, seed).as_tensor().detach();
        let (x, w, b) = (var(&[3, 40, 37], 23), var(&[45, 37], 21), var(&[45], 22));
        let linear = |t: &[&Tensor]| t[0].broadcast_matmul(&t[1].t()?)?.broadcast_add(t[2]);
        let x_const = constant(&[3, 40, 37], 23);
        let w_const = constant(&[45, 37], 21);
        for inputs in [
            [&x_const, w.as_tensor(), b.as_tensor()],
            [x.as_tensor(), &w_const, b.as_tensor()],
            [x.as_tensor(), w.as_tensor(), &constant(&[45], 22)],
        ] {
            let inputs = inputs.map(Tensor::clone);
            let kernel = |t: &[&Tensor]| kernels::linear(t[0], t[1], Some(t[2]));
            check_inputs(&inputs, kernel, linear, 1e-4);
        }
        let (q, k) = (var(&[2, 2, 33, 20], 24), var(&[2, 2, 41, 20], 25));
        let scores = |t: &[&Tensor]| {
            let s = (t[0].matmul(&t[1].t()?)? * 0.3)?.broadcast_add(t[2])?;
            candle_nn::ops::softmax(&s, D::Minus1)
        };
        let inputs = [q.as_tensor(), k.as_tensor(), &constant(&[2, 1, 33, 41], 26)];
        check_inputs(
            &inputs.map(Tensor::clone),
            |t| kernels::attention_probs(t[0], t[1], Some(t[2]), 0.3),
            scores,
            1e-5,
        );
    }

    #[test]
    fn training_forms_match_the_inference_kernels() {
        // The same op on a variable (training: kernels here) and on a plain tensor
        // (inference: candle's fused kernels) gives the same values.
        let x = var(&[2, 3, 5, 8], 9);
        let (xt, xd) = (x.as_tensor(), x.as_tensor().detach());
        let w = var(&[8], 10).as_tensor().detach();
        let b = var(&[8], 11).as_tensor().detach();
        let rms = RmsNorm {
            weight: w.clone(),
            eps: 1e-6,
        };
        let ln = LayerNorm {
            weight: w,
            bias: b,
            eps: 1e-5,
        };
        let pos = Tensor::new(&[[0u32, 3, 1, 7, 2], [5, 5, 6, 0, 9]], &Device::Cpu).unwrap();
        let (cos, sin) = rope_tables(&pos, 8, 10000.0, DType::F32).unwrap();
        let pairs = [
            (rms.forward(xt).unwrap(), rms.forward(&xd).unwrap()),
            (ln.forward(xt).unwrap(), ln.forward(&xd).unwrap()),
            (
                softmax_last_dim(xt).unwrap(),
                softmax_last_dim(&xd).unwrap(),
            ),
            (
                apply_rope(xt, &cos, &sin).unwrap(),
                apply_rope(&xd, &cos, &sin).unwrap(),
            ),
        ];
        for (i, (train, infer)) in pairs.iter().enumerate() {
            assert!(train.track_op() && !infer.track_op());
            assert!(max_abs_diff(train, infer) < 1e-5, "op {i}");
        }
    }
}
