//! A linear layer's weight stored once in the panel layout that gemm's f32 microkernel
//! reads, for weights that do not change (an inference model's).
//!
//! Why by hand: `gemm::gemm` packs its left operand (our weight: it computes y^T = W x^T,
//! candle's row-major y being its column-major y^T) into panels on every call; in perf
//! of the qwen2.5-0.5b policy step on gemm's product, that packing is 5.7 % of the step's
//! time (docs/research-log.md, "Weights packed once"). gemm has no entry point for an
//! operand packed in advance, so the loop nest around its microkernel is written here:
//! gemm's own blocking (`kernel_params`) and its AVX2 + FMA microkernels, with the same
//! depth blocks and the same order of additions within and across them.
//! Everywhere else (AVX-512 hosts, where gemm runs kernels of its own for that width,
//! and every product of the backward passes) gemm's own product runs.

use std::sync::{Arc, OnceLock};

use candle_core::{bail, CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};
use gemm_f32::microkernel::fma::f32::UKR;

use super::data;
use super::matmul::linear_output;

/// Rows of a microkernel's tile of the weight (two AVX2 registers of f32).
const MR: usize = 16;
/// Columns of a microkernel's tile (rows of x).
const NR: usize = 6;
/// Alignment of the panels, in f32s (one cache line).
const ALIGN: usize = 16;

/// Whether this CPU runs the AVX2 + FMA microkernels the packed product calls.
pub fn can_pack() -> bool {
    static FMA: OnceLock<bool> = OnceLock::new();
    *FMA.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        {
            std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            false
        }
    })
}

/// Whether inference models pack their weights here: AVX2 + FMA without AVX-512 (where
/// gemm's wider kernels would outrun these).
pub fn packs_weights() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        can_pack() && !std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// W (out, in) as panels: for each depth block `[d0, d0 + kl)` of gemm's blocking, for
/// each tile of `MR` output rows (the last padded with zeros), `kl` columns of `MR`
/// values, so that the microkernel streams each tile from one contiguous run.
#[derive(Debug)]
pub struct PackedWeight {
    out: usize,
    inp: usize,
    /// Depth (input) block and output block, gemm's `kernel_params`.
    kc: usize,
    mc: usize,
    buf: Vec<f32>,
    /// Where the panels start in `buf` (a cache-line boundary).
    start: usize,
}

impl PackedWeight {
    /// Packs a row-major `w` of `out` rows and `inp` columns; `None` where the CPU lacks
    /// the microkernels ([`can_pack`]).
    pub fn new(w: &[f32], out: usize, inp: usize) -> Result<Option<Self>> {
        if w.len() != out * inp {
            bail!(
                "packed weight: {} values for an ({out}, {inp}) matrix",
                w.len()
            );
        }
        if !can_pack() {
            return Ok(None);
        }
        // The blocking gemm chooses for y^T = W x^T; its depth block depends on k alone
        // and its output block on `out` alone, so any row count gives the same ones.
        let p = gemm_common::cache::kernel_params(out, NR, inp, MR, NR, size_of::<f32>());
        let mut packed = Self {
            out,
            inp,
            kc: p.kc.max(1),
            mc: p.mc.max(MR),
            buf: vec![0.0; Self::padded_out(out) * inp + ALIGN],
            start: 0,
        };
        packed.start = packed.buf.as_ptr().align_offset(ALIGN * size_of::<f32>());
        let blocks: Vec<_> = packed.depth_blocks().collect();
        for (d0, kl) in blocks {
            for o in 0..out {
                let (tile, r) = (o / MR, o % MR);
                let at = packed.panel(d0, kl, tile) + r;
                let src = &w[o * inp + d0..o * inp + d0 + kl];
                for (d, &v) in src.iter().enumerate() {
                    packed.buf[at + d * MR] = v;
                }
            }
        }
        Ok(Some(packed))
    }

    pub fn dims(&self) -> (usize, usize) {
        (self.out, self.inp)
    }

    /// W back in its row-major (out, in) layout.
    pub fn unpack(&self) -> Vec<f32> {
        let mut w = vec![0.0; self.out * self.inp];
        for (d0, kl) in self.depth_blocks() {
            for o in 0..self.out {
                let at = self.panel(d0, kl, o / MR) + o % MR;
                let dst = &mut w[o * self.inp + d0..o * self.inp + d0 + kl];
                for (d, v) in dst.iter_mut().enumerate() {
                    *v = self.buf[at + d * MR];
                }
            }
        }
        w
    }

    fn padded_out(out: usize) -> usize {
        out.div_ceil(MR) * MR
    }

    /// (first column, columns) of each depth block.
    fn depth_blocks(&self) -> impl Iterator<Item = (usize, usize)> + '_ {
        (0..self.inp)
            .step_by(self.kc)
            .map(|d0| (d0, self.kc.min(self.inp - d0)))
    }

    /// Index in `buf` of output tile `tile`'s panel in the depth block at `d0` of `kl`.
    fn panel(&self, d0: usize, kl: usize, tile: usize) -> usize {
        self.start + d0 * Self::padded_out(self.out) + tile * MR * kl
    }

    /// `y = x W^T` (`accumulate`: `y += x W^T`) for a row-major x (rows, in) and y (rows,
    /// out), on candle's thread count (the output tiles split between the threads).
    pub fn matmul_into(
        &self,
        x: &[f32],
        rows: usize,
        y: &mut [f32],
        accumulate: bool,
    ) -> Result<()> {
        let (out, inp) = (self.out, self.inp);
        if x.len() != rows * inp || y.len() != rows * out {
            bail!(
                "packed linear: x of {} and y of {} values for {rows} rows of ({out}, {inp})",
                x.len(),
                y.len()
            );
        }
        if inp == 0 {
            if !accumulate {
                y.fill(0.0);
            }
            return Ok(());
        }
        let tiles = out.div_ceil(MR);
        let threads = candle_core::utils::get_num_threads().min(tiles).max(1);
        let work = rows.saturating_mul(out).saturating_mul(inp);
        let dst = Dst(y.as_mut_ptr());
        let x = &Rhs::new(self, x, rows);
        if threads == 1 || work < gemm::get_threading_threshold() {
            // SAFETY: `x` and `y` were checked against (rows, in) and (rows, out) above.
            unsafe { self.run(x, rows, dst, 0..tiles, accumulate) };
            return Ok(());
        }
        let per = tiles.div_ceil(threads);
        rayon::scope(|s| {
            for t in 0..threads {
                let range = t * per..((t + 1) * per).min(tiles);
                // SAFETY: as above; each thread writes only the columns of its own
                // output tiles, so the writes never overlap.
                s.spawn(move |_| unsafe { self.run(x, rows, dst, range, accumulate) });
            }
        });
        Ok(())
    }

    /// The loop nest of gemm's single-threaded product over output tiles `tiles`: depth
    /// blocks, then blocks of `mc` output rows (their panels stay in L2), then tiles of
    /// `NR` rows of x, then the output tiles of the block.
    ///
    /// # Safety
    /// `x` holds `rows * inp` values and `dst` points at `rows * out` writable ones that
    /// no other thread writes in the columns of `tiles`.
    unsafe fn run(
        &self,
        x: &Rhs,
        rows: usize,
        dst: Dst,
        tiles: std::ops::Range<usize>,
        accumulate: bool,
    ) {
        let out = self.out;
        let per_block = self.mc / MR;
        for (d0, kl) in self.depth_blocks() {
            // gemm's alpha status: 0 writes the product, 1 adds it to the destination.
            let status = u8::from(accumulate || d0 > 0);
            for block in tiles.clone().step_by(per_block) {
                let block_end = (block + per_block).min(tiles.end);
                for r0 in (0..rows).step_by(NR) {
                    let nl = NR.min(rows - r0);
                    let (rhs, rhs_rs, rhs_cs) = x.tile(r0, d0, kl);
                    for tile in block..block_end {
                        let o = tile * MR;
                        let ml = MR.min(out - o);
                        let kernel = UKR[ml.div_ceil(MR / 2) - 1][nl - 1];
                        kernel(
                            ml,
                            nl,
                            kl,
                            dst.0.add(r0 * out + o),
                            self.buf.as_ptr().add(self.panel(d0, kl, tile)),
                            rhs,
                            out as isize,
                            1,
                            MR as isize,
                            rhs_rs,
                            rhs_cs,
                            1.0,
                            1.0,
                            status,
                            false,
                            false,
                            false,
                            std::ptr::null(),
                        );
                    }
                }
            }
        }
    }
}

/// x as the microkernel reads it: in place (a tile's `NR` rows each `inp` apart), or, for
/// products of more than gemm's threshold of outputs (2048 here), packed once per product
/// into tiles of `NR` rows for each depth block, as gemm packs it: there each tile of x is
/// read again for every block of `mc` outputs.
enum Rhs<'a> {
    Rows { x: &'a [f32], inp: usize },
    Packed { x: Vec<f32>, rows_padded: usize },
}

impl<'a> Rhs<'a> {
    /// `x` (rows, inp) for `w`'s product.
    fn new(w: &PackedWeight, x: &'a [f32], rows: usize) -> Self {
        let inp = w.inp;
        if w.out <= gemm::get_rhs_packing_threshold() * MR {
            return Self::Rows { x, inp };
        }
        let rows_padded = rows.div_ceil(NR) * NR;
        let mut packed = vec![0.0; rows_padded * inp];
        for (d0, kl) in w.depth_blocks() {
            for (r, row) in x.chunks_exact(inp).enumerate() {
                let at = d0 * rows_padded + (r / NR) * NR * kl + r % NR;
                for (d, &v) in row[d0..d0 + kl].iter().enumerate() {
                    packed[at + d * NR] = v;
                }
            }
        }
        Self::Packed {
            x: packed,
            rows_padded,
        }
    }

    /// (start, depth stride, row stride) of the tile of rows from `r0` in the depth block
    /// at `d0` of `kl`.
    fn tile(&self, r0: usize, d0: usize, kl: usize) -> (*const f32, isize, isize) {
        match self {
            Self::Rows { x, inp } => (x[r0 * inp + d0..].as_ptr(), 1, *inp as isize),
            Self::Packed { x, rows_padded } => {
                let at = d0 * rows_padded + r0 * kl;
                (x[at..].as_ptr(), NR as isize, 1)
            }
        }
    }
}

/// `x W^T + b` over the last dimension of an f32 CPU `x` (..., in) for a packed W (out,
/// in): [`super::linear`] outside an autodiff graph (an `x` that tracks gradients is an
/// error: this product has no backward pass).
pub fn packed_linear(x: &Tensor, w: &Arc<PackedWeight>, b: Option<&Tensor>) -> Result<Tensor> {
    if x.track_op() {
        bail!(
            "{}: x is part of an autodiff graph; it has no backward pass",
            PackedLinear::NAME
        );
    }
    let op = PackedLinear(w.clone());
    match b {
        Some(b) => x.contiguous()?.apply_op2_no_bwd(&b.contiguous()?, &op),
        None => x.contiguous()?.apply_op1_no_bwd(&op),
    }
}

struct PackedLinear(Arc<PackedWeight>);

impl PackedLinear {
    const NAME: &'static str = "avavla-packed-linear";

    fn forward(
        &self,
        (x, lx): (&[f32], &Layout),
        b: Option<&[f32]>,
    ) -> Result<(CpuStorage, Shape)> {
        linear_output(Self::NAME, lx, self.0.dims(), b, |y, rows| {
            self.0.matmul_into(x, rows, y, b.is_some())
        })
    }
}

impl CustomOp1 for PackedLinear {
    fn name(&self) -> &'static str {
        Self::NAME
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        self.forward((data(s, l, Self::NAME)?, l), None)
    }
}

impl CustomOp2 for PackedLinear {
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
        let x = data(s1, l1, Self::NAME)?;
        self.forward((x, l1), Some(data(s2, l2, Self::NAME)?))
    }
}

/// The destination's pointer, shared by the threads of one product (disjoint columns).
#[derive(Clone, Copy)]
struct Dst(*mut f32);

// SAFETY: the threads of `matmul_into` write disjoint elements through it.
unsafe impl Send for Dst {}
unsafe impl Sync for Dst {}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(n: usize, seed: u32) -> Vec<f32> {
        (0..n as u32)
            .map(|i| {
                ((i.wrapping_mul(2654435761).wrapping_add(seed) >> 8) % 1000) as f32 / 500.0 - 1.0
            })
            .collect()
    }

    /// The product against a naive loop in f64, over shapes with partial tiles in every
    /// dimension and depths across several of gemm's depth blocks.
    #[test]
    fn matches_a_naive_product() {
        if !can_pack() {
            return;
        }
        for &(rows, out, inp) in &[
            (1, 1, 1),
            (7, 17, 3),
            (13, 37, 1030),
            (6, 16, 600),
            (59, 100, 77),
            (3, 2100, 40),
            (64, 300, 200),
        ] {
            let (x, w) = (values(rows * inp, 1), values(out * inp, 2));
            let packed = PackedWeight::new(&w, out, inp).unwrap().unwrap();
            assert_eq!(packed.unpack(), w, "unpack at {rows}x{out}x{inp}");
            for accumulate in [false, true] {
                let mut y = vec![0.5f32; rows * out];
                packed.matmul_into(&x, rows, &mut y, accumulate).unwrap();
                for r in 0..rows {
                    for o in 0..out {
                        let dot: f64 = (0..inp)
                            .map(|d| x[r * inp + d] as f64 * w[o * inp + d] as f64)
                            .sum();
                        let want = dot + if accumulate { 0.5 } else { 0.0 };
                        let got = y[r * out + o] as f64;
                        assert!(
                            (got - want).abs() <= 1e-4 * (1.0 + want.abs()),
                            "{rows}x{out}x{inp} ({r}, {o}): {got} vs {want}"
                        );
                    }
                }
            }
        }
    }

    /// The same bits as gemm's own product (`kernels::linear`) where inference packs (the
    /// same microkernels, blocks and order of additions), with and without a bias; within
    /// rounding for gemm's small products and on other CPUs.
    #[test]
    fn matches_gemm() {
        if !can_pack() {
            return;
        }
        let dev = candle_core::Device::Cpu;
        for &(rows, out, inp) in &[
            (5, 33, 700),
            (207, 96, 384),
            (64, 300, 1100),
            (40, 2100, 300),
        ] {
            let x = Tensor::from_vec(values(rows * inp, 3), (rows, inp), &dev).unwrap();
            let w = values(out * inp, 4);
            let b = Tensor::from_vec(values(out, 5), out, &dev).unwrap();
            let packed = Arc::new(PackedWeight::new(&w, out, inp).unwrap().unwrap());
            let w = Tensor::from_vec(w, (out, inp), &dev).unwrap();
            for bias in [None, Some(&b)] {
                let want = super::super::linear(&x, &w, bias).unwrap();
                let got = packed_linear(&x, &packed, bias).unwrap();
                let diff = (got - &want).unwrap().abs().unwrap().max_all().unwrap();
                let diff = diff.to_scalar::<f32>().unwrap();
                // gemm computes products of at most 16 x 16 outputs with dot products of
                // its own (another order of additions).
                let exact = packs_weights() && rows * out > 256;
                let limit = if exact { 0.0 } else { 1e-3 };
                assert!(
                    diff <= limit,
                    "{rows}x{out}x{inp}, bias {}: {diff}",
                    bias.is_some()
                );
            }
        }
    }

    /// A mismatched x or bias, and an x inside an autodiff graph, are errors that say so.
    #[test]
    fn refuses_what_it_cannot_compute() {
        if !can_pack() {
            return;
        }
        let dev = candle_core::Device::Cpu;
        let packed = Arc::new(PackedWeight::new(&values(12, 1), 4, 3).unwrap().unwrap());
        let x = Tensor::zeros((2, 5), candle_core::DType::F32, &dev).unwrap();
        let err = packed_linear(&x, &packed, None).unwrap_err().to_string();
        assert!(err.contains("[2, 5]") && err.contains("(4, 3)"), "{err}");
        let x = Tensor::zeros((2, 3), candle_core::DType::F32, &dev).unwrap();
        let b = Tensor::zeros(5, candle_core::DType::F32, &dev).unwrap();
        let err = packed_linear(&x, &packed, Some(&b))
            .unwrap_err()
            .to_string();
        assert!(err.contains("bias of Some(5)"), "{err}");
        let var = candle_core::Var::from_tensor(&x).unwrap();
        let err = packed_linear(var.as_tensor(), &packed, None)
            .unwrap_err()
            .to_string();
        assert!(err.contains("autodiff graph"), "{err}");
        assert!(PackedWeight::new(&values(11, 1), 4, 3).is_err());
    }
}
