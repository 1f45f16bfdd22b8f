//! Matrix products fused with their neighbours, each one node of the autodiff graph: a
//! linear layer with its bias, and attention's scores with their scale, additive bias and
//! softmax.
//!
//! Why: candle records a linear layer as `reshape`, `t`, `matmul` and the bias add, and
//! attention's scores as two `contiguous` copies, `matmul`, the scale, the bias add and
//! the softmax; its backward zero-fills and adds a gradient buffer for every input of every
//! node, on the (B, H, L, L) score tensors the largest of the step (perf on the
//! quickstart's training step: this bookkeeping was about a fifth of the time). The forward
//! passes here call `gemm`, candle's own GEMM, with the bias written into the destination
//! first; the backward passes are gemm products of the saved inputs ([`Product`]), only
//! for the inputs that take a gradient.

use candle_core::{bail, CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};
use gemm::Parallelism;

use super::{data, out, softmax_rows, Backward, Broadcast};

/// A strided matrix for [`gemm_into`]: element (i, j) is `data[i * rs + j * cs]`.
#[derive(Clone, Copy)]
struct View<'a> {
    data: &'a [f32],
    rs: usize,
    cs: usize,
}

impl<'a> View<'a> {
    /// The same strides from `start` on (no elements where `start` is past the end).
    fn skip(self, start: usize) -> View<'a> {
        View {
            data: self.data.get(start..).unwrap_or(&[]),
            ..self
        }
    }

    /// Whether every element of a `rows` x `cols` matrix lies inside `data`.
    fn covers(&self, rows: usize, cols: usize) -> bool {
        rows == 0 || cols == 0 || (rows - 1) * self.rs + (cols - 1) * self.cs < self.data.len()
    }
}

/// `dst = scale * lhs @ rhs` (`accumulate`: `dst += ...`) for a contiguous (m, n) `dst`,
/// an (m, k) `lhs` and a (k, n) `rhs`, on candle's thread count.
fn gemm_into(
    dst: &mut [f32],
    (m, n, k): (usize, usize, usize),
    lhs: View,
    rhs: View,
    scale: f32,
    accumulate: bool,
) -> Result<()> {
    if dst.len() != m * n || !lhs.covers(m, k) || !rhs.covers(k, n) {
        bail!("gemm: operands do not cover an ({m}, {k}) x ({k}, {n}) product");
    }
    // SAFETY: the checks above keep every index gemm forms inside the three slices, and
    // `dst` is borrowed mutably, so it aliases neither operand.
    unsafe { gemm_raw(dst.as_mut_ptr(), (m, n, k), lhs, rhs, scale, accumulate) };
    Ok(())
}

/// `scale * lhs_i @ rhs_i` for `batch` products, each (m, k) `lhs_i` and (k, n) `rhs_i`
/// starting `steps` values after the one before, as one new (batch, m, n) buffer that
/// gemm writes without a zero-fill first (it only writes a destination it does not read).
fn gemm_new(
    batch: usize,
    (m, n, k): (usize, usize, usize),
    (lhs, rhs): (View, View),
    steps: (usize, usize),
    scale: f32,
) -> Result<Vec<f32>> {
    // The last product's operands (the earlier ones start before them).
    let last = batch.max(1) - 1;
    if !lhs.skip(last * steps.0).covers(m, k) || !rhs.skip(last * steps.1).covers(k, n) {
        bail!("gemm: operands do not cover {batch} ({m}, {k}) x ({k}, {n}) products");
    }
    if k == 0 {
        return Ok(vec![0.0; batch * m * n]);
    }
    let mut dst = Vec::<f32>::with_capacity(batch * m * n);
    for i in 0..batch {
        // SAFETY: the checks above keep every operand index inside `lhs` and `rhs`, the
        // i-th (m, n) block lies inside `dst`'s capacity, and gemm overwrites all of it
        // without reading it (`accumulate` false), so `dst` is initialised to its end.
        unsafe {
            let out = dst.as_mut_ptr().add(i * m * n);
            let (lhs, rhs) = (lhs.skip(i * steps.0), rhs.skip(i * steps.1));
            gemm_raw(out, (m, n, k), lhs, rhs, scale, false);
        }
    }
    // SAFETY: every block was written above.
    unsafe { dst.set_len(batch * m * n) };
    Ok(dst)
}

/// gemm's product on candle's thread count.
///
/// # Safety
/// `dst` points at m * n writable values that alias neither operand (initialised where
/// `accumulate`), and `lhs` and `rhs` cover (m, k) and (k, n) matrices.
unsafe fn gemm_raw(
    dst: *mut f32,
    (m, n, k): (usize, usize, usize),
    lhs: View,
    rhs: View,
    scale: f32,
    accumulate: bool,
) {
    let threads = candle_core::utils::get_num_threads();
    let parallelism = if threads > 1 {
        Parallelism::Rayon(threads)
    } else {
        Parallelism::None
    };
    gemm::gemm(
        m,
        n,
        k,
        dst,
        1,
        n as isize,
        accumulate,
        lhs.data.as_ptr(),
        lhs.cs as isize,
        lhs.rs as isize,
        rhs.data.as_ptr(),
        rhs.cs as isize,
        rhs.rs as isize,
        1.0,
        scale,
        false,
        false,
        false,
        parallelism,
    );
}

/// The matrix products of the backward passes: `scale * a @ b`, or (`a_t`) `scale * a^T @
/// b`, over the last two dimensions of `a` and `b`, which share their leading (batch)
/// dimensions. A kernel without a backward; candle's `matmul` would zero-fill its output
/// first, and the scale would be one more pass.
#[derive(Clone, Copy)]
struct Product {
    a_t: bool,
    scale: f32,
}

/// [`Product`] of `a` and `b`.
fn product(a: &Tensor, b: &Tensor, a_t: bool, scale: f32) -> Result<Tensor> {
    a.contiguous()?
        .apply_op2_no_bwd(&b.contiguous()?, &Product { a_t, scale })
}

impl CustomOp2 for Product {
    fn name(&self) -> &'static str {
        "avavla-product"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (a, b) = (data(s1, l1, self.name())?, data(s2, l2, self.name())?);
        let (da, db) = (l1.dims(), l2.dims());
        let fits = da.len() >= 2 && da.len() == db.len();
        let (lead, &[r, c]) = da.split_at(da.len().saturating_sub(2)) else {
            bail!("{}: expects matrices, got {da:?}", self.name());
        };
        let (m, k) = if self.a_t { (c, r) } else { (r, c) };
        if !fits || lead != &db[..lead.len()] || db[lead.len()] != k {
            bail!("{}: {da:?} and {db:?} do not fit", self.name());
        }
        let n = db[lead.len() + 1];
        let lhs = View {
            data: a,
            rs: if self.a_t { 1 } else { c },
            cs: if self.a_t { c } else { 1 },
        };
        let rhs = View {
            data: b,
            rs: n,
            cs: 1,
        };
        let batch = lead.iter().product();
        let y = gemm_new(batch, (m, n, k), (lhs, rhs), (r * c, k * n), self.scale)?;
        Ok(out(y, &Shape::from([lead, &[m, n]].concat())))
    }
}

// ---------------------------------------------------------------- linear

/// `x W^T + b` over the last dimension of `x` (..., in), for `w` (out, in) and `b` (out):
/// PyTorch's `nn.Linear`. Any leading dimensions are rows (no reshape nodes around it).
pub fn linear(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    let (x, w) = (x.contiguous()?, w.contiguous()?);
    match b {
        Some(b) => x.apply_op3(&w, &b.contiguous()?, LinearOp),
        None => x.apply_op2(&w, LinearOp),
    }
}

/// The output of a linear kernel for x (..., in) and a weight of (`outputs`, `inputs`):
/// the shapes checked, y (rows, out) started as the bias repeated (or zeros), then
/// `product(y, rows)` adds x W^T to it (it must accumulate where there is a bias).
pub(super) fn linear_output(
    name: &str,
    lx: &Layout,
    (outputs, inputs): (usize, usize),
    b: Option<&[f32]>,
    product: impl FnOnce(&mut [f32], usize) -> Result<()>,
) -> Result<(CpuStorage, Shape)> {
    let Some((&x_inputs, lead)) = lx.dims().split_last() else {
        bail!("{name}: expects x (..., in), got {:?}", lx.dims());
    };
    if x_inputs != inputs || b.is_some_and(|b| b.len() != outputs) {
        bail!(
            "{name}: x {:?}, a ({outputs}, {inputs}) weight and a bias of {:?} do not fit",
            lx.dims(),
            b.map(|b| b.len())
        );
    }
    let rows = lead.iter().product::<usize>();
    let mut y = match b {
        Some(b) => b.repeat(rows),
        None => vec![0f32; rows * outputs],
    };
    product(&mut y, rows)?;
    Ok(out(y, &Shape::from([lead, &[outputs]].concat())))
}

struct LinearOp;

impl LinearOp {
    const NAME: &'static str = "avavla-linear";

    fn forward(
        (x, lx): (&[f32], &Layout),
        (w, lw): (&[f32], &Layout),
        b: Option<&[f32]>,
    ) -> Result<(CpuStorage, Shape)> {
        let &[outputs, inputs] = lw.dims() else {
            bail!("{}: expects a 2-D w, got {:?}", Self::NAME, lw.dims());
        };
        linear_output(Self::NAME, lx, (outputs, inputs), b, |y, rows| {
            let x = View {
                data: x,
                rs: inputs,
                cs: 1,
            };
            let wt = View {
                data: w,
                rs: 1,
                cs: inputs,
            };
            gemm_into(y, (rows, outputs, inputs), x, wt, 1.0, b.is_some())
        })
    }

    /// (dx, dw) = (g W, g^T x) over the rows, outside the graph (as every backward pass
    /// here), each only where its input is tracked (PyTorch's autograd computes no
    /// gradient for an input that needs none either: the patches, a frozen weight); also
    /// g as (rows, out), for the bias's gradient.
    fn grads(x: &Tensor, w: &Tensor, g: &Tensor) -> Result<Grads3> {
        let (outputs, inputs) = w.dims2()?;
        let rows = x.elem_count() / inputs.max(1);
        let g = g.contiguous()?.reshape((rows, outputs))?;
        let dx = match x.track_op() {
            true => Some(product(&g, w, false, 1.0)?.reshape(x.shape())?),
            false => None,
        };
        let dw = match w.track_op() {
            true => Some(product(
                &g,
                &x.detach().reshape((rows, inputs))?,
                true,
                1.0,
            )?),
            false => None,
        };
        Ok((dx, dw, g))
    }
}

impl CustomOp2 for LinearOp {
    fn name(&self) -> &'static str {
        Self::NAME
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, w) = (data(s1, l1, Self::NAME)?, data(s2, l2, Self::NAME)?);
        Self::forward((x, l1), (w, l2), None)
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _y: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, _) = Self::grads(x, w, g)?;
        Ok((dx, dw))
    }
}

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        Self::NAME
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
        let (x, w) = (data(s1, l1, Self::NAME)?, data(s2, l2, Self::NAME)?);
        Self::forward((x, l1), (w, l2), Some(data(s3, l3, Self::NAME)?))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _y: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (dx, dw, g) = Self::grads(x, w, g)?;
        // db, the sum of g's rows, by the broadcast kernel (candle's sum over dimension 0
        // walks the rows element by element: 8 % of the training step in perf).
        let db = match b.track_op() {
            true => Some(g.apply_op2_no_bwd(
                &g,
                &Backward::BroadcastOperand(Broadcast::new(g.shape(), b.shape(), false)?),
            )?),
            false => None,
        };
        Ok((dx, dw, db))
    }
}

// ---------------------------------------------------------------- attention scores

/// `softmax(q k^T * scale + bias)` over the last dimension for `q` (B, H, Lq, d), `k`
/// (B, H, Lk, d) and a `bias` that broadcasts to (B, H, Lq, Lk).
pub fn attention_probs(
    q: &Tensor,
    k: &Tensor,
    bias: Option<&Tensor>,
    scale: f64,
) -> Result<Tensor> {
    let op = Scores {
        scale: scale as f32,
    };
    let (q, k) = (q.contiguous()?, k.contiguous()?);
    match bias {
        Some(b) => q.apply_op3(&k, &b.contiguous()?, op),
        None => q.apply_op2(&k, op),
    }
}

#[derive(Clone, Copy)]
struct Scores {
    scale: f32,
}

impl Scores {
    const NAME: &'static str = "avavla-attention-probs";

    fn forward(
        &self,
        (q, lq): (&[f32], &Layout),
        (k, lk): (&[f32], &Layout),
        bias: Option<(&[f32], &Layout)>,
    ) -> Result<(CpuStorage, Shape)> {
        let (&[b, h, len_q, d], &[kb, kh, len_k, kd]) = (lq.dims(), lk.dims()) else {
            bail!(
                "{}: expects (B, H, L, d) q and k, got {:?} and {:?}",
                Self::NAME,
                lq.dims(),
                lk.dims()
            );
        };
        if (kb, kh, kd) != (b, h, d) {
            bail!(
                "{}: q {:?} and k {:?} do not fit",
                Self::NAME,
                lq.dims(),
                lk.dims()
            );
        }
        let shape = Shape::from((b, h, len_q, len_k));
        // The scores start as the bias, row by row in order (no zero-fill first), or zero.
        let mut p = match bias {
            Some((bias, lb)) => {
                let mut p = Vec::with_capacity(shape.elem_count());
                Broadcast::new(&shape, lb.shape(), false)?.for_rows(
                    |_, off, stride| match stride {
                        0 => p.extend(std::iter::repeat_n(bias[off], len_k)),
                        _ => p.extend_from_slice(&bias[off..off + len_k]),
                    },
                );
                p
            }
            None => vec![0f32; shape.elem_count()],
        };
        let (q_size, k_size) = (len_q * d, len_k * d);
        for (i, p) in p.chunks_mut(len_q * len_k).enumerate() {
            let q = View {
                data: &q[i * q_size..(i + 1) * q_size],
                rs: d,
                cs: 1,
            };
            let kt = View {
                data: &k[i * k_size..(i + 1) * k_size],
                rs: 1,
                cs: d,
            };
            gemm_into(p, (len_q, len_k, d), q, kt, self.scale, bias.is_some())?;
        }
        softmax_rows(&mut p, len_k);
        Ok(out(p, &shape))
    }

    /// (dq, dk, ds) from the probabilities `p` and their gradient `g`, where ds is the
    /// gradient of the scores before the scale (the bias's, before its broadcast); dq and
    /// dk only where q and k are tracked.
    fn grads(&self, q: &Tensor, k: &Tensor, p: &Tensor, g: &Tensor) -> Result<Grads3> {
        let ds = p.apply_op2_no_bwd(&g.contiguous()?, &Backward::Softmax)?;
        let dq = match q.track_op() {
            true => Some(product(&ds, k, false, self.scale)?),
            false => None,
        };
        let dk = match k.track_op() {
            true => Some(product(&ds, q, true, self.scale)?),
            false => None,
        };
        Ok((dq, dk, ds))
    }
}

/// Gradients of the first two inputs of a node (`None`: not asked for) and one more.
type Grads3 = (Option<Tensor>, Option<Tensor>, Tensor);

impl CustomOp2 for Scores {
    fn name(&self) -> &'static str {
        Self::NAME
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (q, k) = (data(s1, l1, Self::NAME)?, data(s2, l2, Self::NAME)?);
        self.forward((q, l1), (k, l2), None)
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        p: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (dq, dk, _) = self.grads(q, k, p, g)?;
        Ok((dq, dk))
    }
}

impl CustomOp3 for Scores {
    fn name(&self) -> &'static str {
        Self::NAME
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
        let (q, k) = (data(s1, l1, Self::NAME)?, data(s2, l2, Self::NAME)?);
        self.forward((q, l1), (k, l2), Some((data(s3, l3, Self::NAME)?, l3)))
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        bias: &Tensor,
        p: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (dq, dk, ds) = self.grads(q, k, p, g)?;
        let dbias = match bias.track_op() {
            true => {
                let reduce = Broadcast::new(ds.shape(), bias.shape(), false)?;
                Some(ds.apply_op2_no_bwd(&ds, &Backward::BroadcastOperand(reduce))?)
            }
            false => None,
        };
        Ok((dq, dk, dbias))
    }
}
