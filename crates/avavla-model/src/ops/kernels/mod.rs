//! CPU f32 kernels with a backward of their own, used by the ops of the parent module on
//! the CPU: all of them inside an autodiff graph (training), and the linear layer, the
//! attention scores, softmax and the activations outside one too (inference).
//!
//! Why by hand: candle 0.11's fused softmax and norm kernels have no backward, and its
//! composite forms cost one graph node per elementary op, each with a zero-filled
//! gradient buffer, and a backward of every broadcast that reduces over leading
//! dimensions element by element with two integer divisions per element (measured: the
//! largest non-GEMM share of the quickstart's training step). Each kernel here is one
//! node whose backward is one or two passes over the data. The backward passes are
//! themselves kernels without a backward (no second derivatives are taken anywhere).
//! Tests compare values and gradients against the composite forms.

use candle_core::{bail, CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape};
use candle_core::{DType, Tensor};
use std::f32::consts::FRAC_1_SQRT_2;

mod math;
mod matmul;
mod packed;
pub use matmul::{attention_probs, linear};
pub use packed::{packed_linear, packs_weights, PackedWeight};

/// Whether the kernels here run on all of `ts`: f32 tensors on the CPU, unless this
/// thread is inside [`super::with_candle_ops`].
pub fn supported(ts: &[&Tensor]) -> bool {
    !super::CANDLE_OPS.get()
        && ts
            .iter()
            .all(|t| t.device().is_cpu() && t.dtype() == DType::F32)
}

fn data<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<&'a [f32]> {
    let all = s.as_slice::<f32>()?;
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&all[a..b]),
        None => bail!("{op}: expects a contiguous input"),
    }
}

fn last_dim(l: &Layout) -> usize {
    l.dims().last().copied().unwrap_or(1).max(1)
}

fn out(v: Vec<f32>, shape: &Shape) -> (CpuStorage, Shape) {
    (CpuStorage::F32(v), shape.clone())
}

// ---------------------------------------------------------------- softmax

/// Softmax over the last dimension of `x`.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Softmax)
}

struct Softmax;

impl CustomOp1 for Softmax {
    fn name(&self) -> &'static str {
        "avavla-softmax"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let mut y = data(s, l, self.name())?.to_vec();
        softmax_rows(&mut y, last_dim(l));
        Ok(out(y, l.shape()))
    }

    fn bwd(&self, _x: &Tensor, y: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(
            y.apply_op2_no_bwd(&g.contiguous()?, &Backward::Softmax)?,
        ))
    }
}

/// Softmax in place over each row of `n` of `y`.
fn softmax_rows(y: &mut [f32], n: usize) {
    for row in y.chunks_mut(n) {
        let max = lanes_reduce(row, f32::NEG_INFINITY, f32::max);
        row.iter_mut().for_each(|v| *v = math::exp(*v - max));
        let inv = 1.0 / lanes_reduce(row, 0.0, |a, b| a + b);
        row.iter_mut().for_each(|v| *v *= inv);
    }
}

/// `f` folded over `x` in 8 interleaved lanes, then across them: a reduction that
/// vectorises (a single running value is a chain the compiler must keep in order).
fn lanes_reduce(x: &[f32], init: f32, f: impl Fn(f32, f32) -> f32) -> f32 {
    let mut acc = [init; 8];
    let mut chunks = x.chunks_exact(8);
    for c in &mut chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a = f(*a, v);
        }
    }
    let tail = chunks.remainder().iter().fold(init, |a, &v| f(a, v));
    acc.iter().fold(tail, |a, &v| f(a, v))
}

/// dx = y * (g - <g, y>) per row of `n`.
fn softmax_grad(y: &[f32], g: &[f32], n: usize) -> Vec<f32> {
    let mut dx = vec![0f32; y.len()];
    for ((dx, y), g) in dx.chunks_mut(n).zip(y.chunks(n)).zip(g.chunks(n)) {
        let dot: f32 = y.iter().zip(g).map(|(a, b)| a * b).sum();
        for ((d, y), g) in dx.iter_mut().zip(y).zip(g) {
            *d = y * (g - dot);
        }
    }
    dx
}

// ---------------------------------------------------------------- norms

/// RMSNorm over the last dimension: `x / sqrt(mean(x^2) + eps) * weight`.
pub fn rms_norm(x: &Tensor, weight: &Tensor, eps: f64) -> Result<Tensor> {
    x.contiguous()?.apply_op2(
        &weight.contiguous()?,
        Norm {
            eps,
            centred: false,
        },
    )
}

/// LayerNorm over the last dimension: `(x - mean) / sqrt(var + eps) * weight + bias`.
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    let normed = x
        .contiguous()?
        .apply_op2(&weight.contiguous()?, Norm { eps, centred: true })?;
    broadcast_add(&normed, bias)
}

/// The normalisation and its scale: LayerNorm without its bias (`centred`) or RMSNorm.
#[derive(Clone, Copy)]
struct Norm {
    eps: f64,
    centred: bool,
}

impl Norm {
    /// dw = sum over rows (of `n`) of g * xh.
    fn weight_grad(&self, x: &[f32], g: &[f32], n: usize) -> Vec<f32> {
        let mut dw = vec![0f32; n];
        for (x, g) in x.chunks(n).zip(g.chunks(n)) {
            let (mean, r) = self.stats(x);
            for ((dw, x), g) in dw.iter_mut().zip(x).zip(g) {
                *dw += g * (x - mean) * r;
            }
        }
        dw
    }

    /// (mean, 1 / sqrt(var + eps)) of one row; the mean is 0 for RMSNorm.
    fn stats(&self, row: &[f32]) -> (f32, f32) {
        let n = row.len() as f32;
        let mean = if self.centred {
            row.iter().sum::<f32>() / n
        } else {
            0.0
        };
        let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
        (mean, 1.0 / (var + self.eps as f32).sqrt())
    }
}

impl CustomOp2 for Norm {
    fn name(&self) -> &'static str {
        "avavla-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, w) = (data(s1, l1, self.name())?, data(s2, l2, self.name())?);
        let n = last_dim(l1);
        if w.len() != n {
            bail!("{}: weight of {} for rows of {n}", self.name(), w.len());
        }
        let mut y = vec![0f32; x.len()];
        for (y, x) in y.chunks_mut(n).zip(x.chunks(n)) {
            let (mean, r) = self.stats(x);
            for ((y, x), w) in y.iter_mut().zip(x).zip(w) {
                *y = (x - mean) * r * w;
            }
        }
        Ok(out(y, l1.shape()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _y: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let g = g.contiguous()?;
        let dx = x.apply_op3_no_bwd(w, &g, &NormGradX(*self))?;
        let dw = x.apply_op2_no_bwd(&g, &Backward::NormWeight(*self))?;
        Ok((Some(dx), Some(dw)))
    }
}

/// With xh = (x - mean) r and gw = g * w: dx = r (gw - mean(gw) [centred only] -
/// xh mean(gw xh)).
struct NormGradX(Norm);

impl CustomOp3 for NormGradX {
    fn name(&self) -> &'static str {
        "avavla-norm-grad-x"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let name = self.name();
        let (x, w, g) = (
            data(s1, l1, name)?,
            data(s2, l2, name)?,
            data(s3, l3, name)?,
        );
        let n = last_dim(l1);
        let nf = n as f32;
        let mut dx = vec![0f32; x.len()];
        let mut gw = vec![0f32; n];
        for ((dx, x), g) in dx.chunks_mut(n).zip(x.chunks(n)).zip(g.chunks(n)) {
            let (mean, r) = self.0.stats(x);
            let (mut sum_gw, mut sum_gw_xh) = (0f32, 0f32);
            for (((gw, g), w), x) in gw.iter_mut().zip(g).zip(w).zip(x) {
                *gw = g * w;
                sum_gw += *gw;
                sum_gw_xh += *gw * (x - mean) * r;
            }
            let mean_gw = if self.0.centred { sum_gw / nf } else { 0.0 };
            let mean_gw_xh = sum_gw_xh / nf;
            for ((dx, gw), x) in dx.iter_mut().zip(&gw).zip(x) {
                *dx = r * (gw - mean_gw - (x - mean) * r * mean_gw_xh);
            }
        }
        Ok(out(dx, l1.shape()))
    }
}

// ---------------------------------------------------------------- rotary embedding

/// Rotary embedding ("rotate half") of `x` (B, H, L, d) with tables (B, L, d / 2).
pub fn rope(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op3(
        &cos.contiguous()?,
        &sin.contiguous()?,
        Rope { inverse: false },
    )
}

/// The rotation by the tables' angles, or by their negatives (`inverse`, the backward).
struct Rope {
    inverse: bool,
}

impl CustomOp3 for Rope {
    fn name(&self) -> &'static str {
        "avavla-rope"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let name = self.name();
        let (x, cos, sin) = (
            data(s1, l1, name)?,
            data(s2, l2, name)?,
            data(s3, l3, name)?,
        );
        let [b, h, l, d] = l1.dims() else {
            bail!("{name}: expects (B, H, L, d), got {:?}", l1.dims());
        };
        let (b, h, l, d) = (*b, *h, *l, *d);
        let half = d / 2;
        if cos.len() != b * l * half || sin.len() != cos.len() {
            bail!(
                "{name}: tables of {} for (B, L, d / 2) = ({b}, {l}, {half})",
                cos.len()
            );
        }
        let sign = if self.inverse { -1.0 } else { 1.0 };
        let mut y = vec![0f32; x.len()];
        for (i, (y, x)) in y.chunks_mut(d).zip(x.chunks(d)).enumerate() {
            let (bi, li) = (i / (h * l), i % l);
            let t = (bi * l + li) * half;
            for k in 0..half {
                let (c, s) = (cos[t + k], sign * sin[t + k]);
                y[k] = x[k] * c - x[k + half] * s;
                y[k + half] = x[k + half] * c + x[k] * s;
            }
        }
        Ok(out(y, l1.shape()))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
        _y: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let inverse = Rope {
            inverse: !self.inverse,
        };
        let dx = g.contiguous()?.apply_op3_no_bwd(cos, sin, &inverse)?;
        Ok((Some(dx), None, None))
    }
}

// ---------------------------------------------------------------- broadcasts

/// `a + b` where `b` broadcasts to `a`'s shape.
pub fn broadcast_add(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let op = Broadcast::new(a.shape(), b.shape(), false)?;
    a.contiguous()?.apply_op2(&b.contiguous()?, op)
}

/// `a * b` where `b` broadcasts to `a`'s shape.
pub fn broadcast_mul(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let op = Broadcast::new(a.shape(), b.shape(), true)?;
    a.contiguous()?.apply_op2(&b.contiguous()?, op)
}

/// Whether `b` broadcasts to exactly `a`'s shape, `a` not a scalar (the kernels'
/// precondition: they run over `a`'s rows).
pub fn broadcasts_to(a: &Tensor, b: &Tensor) -> bool {
    shape_broadcasts_to(a.dims(), b.dims())
}

/// [`broadcasts_to`] on dimensions.
pub fn shape_broadcasts_to(ad: &[usize], bd: &[usize]) -> bool {
    !ad.is_empty()
        && bd.len() <= ad.len()
        && bd
            .iter()
            .rev()
            .zip(ad.iter().rev())
            .all(|(&bn, &an)| bn == an || bn == 1)
}

/// An elementwise op of a full-shape `a` and a broadcast `b`. `strides` are `b`'s strides
/// over `a`'s dimensions (0 where `b` is broadcast); the inner loop runs over `a`'s last
/// dimension, where `b` either varies (stride 1) or is constant (stride 0).
#[derive(Clone)]
struct Broadcast {
    mul: bool,
    dims: Vec<usize>,
    strides: Vec<usize>,
    b_shape: Shape,
}

impl Broadcast {
    fn new(a: &Shape, b: &Shape, mul: bool) -> Result<Self> {
        if !shape_broadcasts_to(a.dims(), b.dims()) {
            bail!("broadcast of {:?} to {:?}", b.dims(), a.dims());
        }
        let dims = a.dims().to_vec();
        let lead = dims.len() - b.rank();
        let mut strides = vec![0; dims.len()];
        let mut stride = 1;
        for (i, &bn) in b.dims().iter().enumerate().rev() {
            if bn != 1 {
                strides[lead + i] = stride;
            }
            stride *= bn;
        }
        Ok(Self {
            mul,
            dims,
            strides,
            b_shape: b.clone(),
        })
    }

    /// Calls `f(row, b_offset, b_stride)` for every row (last dimension) of `a`.
    fn for_rows(&self, mut f: impl FnMut(usize, usize, usize)) {
        let rank = self.dims.len();
        let n = self.dims[rank - 1];
        let rows = self.dims.iter().product::<usize>() / n.max(1);
        let mut index = vec![0usize; rank];
        let mut offset = 0usize;
        for row in 0..rows {
            f(row, offset, self.strides[rank - 1]);
            // Advance the multi-index over the leading dimensions.
            for d in (0..rank - 1).rev() {
                index[d] += 1;
                offset += self.strides[d];
                if index[d] < self.dims[d] {
                    break;
                }
                offset -= self.strides[d] * index[d];
                index[d] = 0;
            }
        }
    }

    fn last(&self) -> usize {
        *self.dims.last().unwrap_or(&1)
    }

    /// The gradient of the broadcast operand: the sum over its broadcast positions of `g`
    /// (addition) or of `g * a` (multiplication).
    fn operand_grad(&self, g: &[f32], a: &[f32]) -> Vec<f32> {
        let n = self.last();
        let mut db = vec![0f32; self.b_shape.elem_count()];
        self.for_rows(|row, off, stride| {
            let g = &g[row * n..(row + 1) * n];
            let a = &a[row * n..(row + 1) * n];
            match (self.mul, stride) {
                (false, 0) => db[off] += g.iter().sum::<f32>(),
                (true, 0) => db[off] += g.iter().zip(a).map(|(g, a)| g * a).sum::<f32>(),
                (false, _) => db[off..off + n]
                    .iter_mut()
                    .zip(g)
                    .for_each(|(d, g)| *d += g),
                (true, _) => db[off..off + n]
                    .iter_mut()
                    .zip(g.iter().zip(a))
                    .for_each(|(d, (g, a))| *d += g * a),
            }
        });
        db
    }
}

impl CustomOp2 for Broadcast {
    fn name(&self) -> &'static str {
        if self.mul {
            "avavla-broadcast-mul"
        } else {
            "avavla-broadcast-add"
        }
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (a, b) = (data(s1, l1, self.name())?, data(s2, l2, self.name())?);
        let n = self.last();
        let mut y = a.to_vec();
        self.for_rows(|row, off, stride| {
            let y = &mut y[row * n..(row + 1) * n];
            match (self.mul, stride) {
                (false, 0) => y.iter_mut().for_each(|v| *v += b[off]),
                (true, 0) => y.iter_mut().for_each(|v| *v *= b[off]),
                (false, _) => y
                    .iter_mut()
                    .zip(&b[off..off + n])
                    .for_each(|(v, b)| *v += b),
                (true, _) => y
                    .iter_mut()
                    .zip(&b[off..off + n])
                    .for_each(|(v, b)| *v *= b),
            }
        });
        Ok(out(y, l1.shape()))
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        _y: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let g = g.contiguous()?;
        let db = g.apply_op2_no_bwd(a, &Backward::BroadcastOperand(self.clone()))?;
        let da = if self.mul {
            g.apply_op2_no_bwd(b, self)?
        } else {
            g
        };
        Ok((Some(da), Some(db)))
    }
}

// ---------------------------------------------------------------- activations

/// The elementwise activations of the model.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Activation {
    Silu,
    /// GELU with the exact erf form.
    GeluErf,
    /// GELU with the tanh approximation.
    GeluTanh,
}

/// `act(x)` elementwise.
pub fn activation(x: &Tensor, act: Activation) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Act(act))
}

const SQRT_2_OVER_PI: f32 = 0.797_884_6;

impl Activation {
    /// `act` over `x`, one loop per activation so that each vectorises.
    fn values(self, x: &[f32]) -> Vec<f32> {
        match self {
            Activation::Silu => x.iter().map(|&x| x / (1.0 + math::exp(-x))).collect(),
            Activation::GeluErf => x
                .iter()
                .map(|&x| 0.5 * x * (1.0 + math::erf(x * FRAC_1_SQRT_2)))
                .collect(),
            Activation::GeluTanh => x
                .iter()
                .map(|&x| 0.5 * x * (1.0 + math::tanh(gelu_tanh_inner(x))))
                .collect(),
        }
    }

    /// `g * act'(x)` elementwise.
    fn grads(self, x: &[f32], g: &[f32]) -> Vec<f32> {
        // One monomorphised loop per activation (a function pointer would not vectorise).
        fn times_g(x: &[f32], g: &[f32], d: impl Fn(f32) -> f32) -> Vec<f32> {
            x.iter().zip(g).map(|(&x, g)| g * d(x)).collect()
        }
        match self {
            Activation::Silu => times_g(x, g, |x| {
                let s = 1.0 / (1.0 + math::exp(-x));
                s * (1.0 + x * (1.0 - s))
            }),
            Activation::GeluErf => times_g(x, g, |x| {
                let cdf = 0.5 * (1.0 + math::erf(x * FRAC_1_SQRT_2));
                cdf + x * math::exp(-0.5 * x * x) * FRAC_1_SQRT_2PI
            }),
            Activation::GeluTanh => times_g(x, g, |x| {
                let t = math::tanh(gelu_tanh_inner(x));
                let d_inner = SQRT_2_OVER_PI * (1.0 + 3.0 * GELU_TANH_C * x * x);
                0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * d_inner
            }),
        }
    }
}

const GELU_TANH_C: f32 = 0.044715;
const FRAC_1_SQRT_2PI: f32 = 0.398_942_3;

fn gelu_tanh_inner(x: f32) -> f32 {
    SQRT_2_OVER_PI * (x + GELU_TANH_C * x * x * x)
}

struct Act(Activation);

impl CustomOp1 for Act {
    fn name(&self) -> &'static str {
        "avavla-activation"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = data(s, l, self.name())?;
        Ok(out(self.0.values(x), l.shape()))
    }

    fn bwd(&self, x: &Tensor, _y: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(x.apply_op2_no_bwd(
            &g.contiguous()?,
            &Backward::Activation(self.0),
        )?))
    }
}

/// `silu(gate) * up` elementwise, the SwiGLU of Llama's MLP, as one node: the activation
/// and the product as two nodes write one more (rows, mlp_hidden) tensor in the forward
/// and zero-fill and add one more gradient of that size in candle's backward. The same
/// arithmetic as the two, so the values and gradients are the same bits.
pub fn swiglu(gate: &Tensor, up: &Tensor) -> Result<Tensor> {
    gate.contiguous()?.apply_op2(&up.contiguous()?, SwiGlu)
}

struct SwiGlu;

impl CustomOp2 for SwiGlu {
    fn name(&self) -> &'static str {
        "avavla-swiglu"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        if l1.shape() != l2.shape() {
            bail!(
                "{}: gate {:?} and up {:?} differ in shape",
                self.name(),
                l1.dims(),
                l2.dims()
            );
        }
        let (gate, up) = (data(s1, l1, self.name())?, data(s2, l2, self.name())?);
        let y = gate
            .iter()
            .zip(up)
            .map(|(&x, &u)| x / (1.0 + math::exp(-x)) * u)
            .collect();
        Ok(out(y, l1.shape()))
    }

    /// d gate = (g * up) * silu'(gate); d up = g * silu(gate), this op on (gate, g).
    fn bwd(
        &self,
        gate: &Tensor,
        up: &Tensor,
        _y: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let g = g.detach().contiguous()?;
        let g_up = (&g * up.detach())?;
        let d_gate = gate.apply_op2_no_bwd(&g_up, &Backward::Activation(Activation::Silu))?;
        let d_up = gate.apply_op2_no_bwd(&g, &SwiGlu)?;
        Ok((Some(d_gate), Some(d_up)))
    }
}

// ---------------------------------------------------------------- backward passes

/// The backward passes of two inputs (none has a backward of its own).
#[derive(Clone)]
enum Backward {
    /// dx of the softmax from (y, g).
    Softmax,
    /// dw of a norm from (x, g).
    NormWeight(Norm),
    /// dx = g * act'(x) from (x, g).
    Activation(Activation),
    /// The broadcast operand's gradient from (g, a).
    BroadcastOperand(Broadcast),
}

impl CustomOp2 for Backward {
    fn name(&self) -> &'static str {
        match self {
            Backward::Softmax => "avavla-softmax-grad",
            Backward::NormWeight(_) => "avavla-norm-grad-w",
            Backward::Activation(_) => "avavla-activation-grad",
            Backward::BroadcastOperand(_) => "avavla-broadcast-grad",
        }
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (a, b) = (data(s1, l1, self.name())?, data(s2, l2, self.name())?);
        let n = last_dim(l1);
        Ok(match self {
            Backward::Softmax => out(softmax_grad(a, b, n), l1.shape()),
            Backward::NormWeight(norm) => out(norm.weight_grad(a, b, n), &Shape::from(n)),
            Backward::Activation(act) => out(act.grads(a, b), l1.shape()),
            Backward::BroadcastOperand(op) => out(op.operand_grad(a, b), &op.b_shape),
        })
    }
}
