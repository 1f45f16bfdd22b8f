//! Muon (Jordan et al., 2024): momentum SGD whose update of a weight matrix is
//! orthogonalised, i.e. replaced by the nearest semi-orthogonal matrix U V^T of its SVD
//! U S V^T, computed with five Newton-Schulz iterations.
//!
//! Why it is here: trained from scratch on scenes that barely change between samples
//! (a grey table, one small object), every layer's inputs are dominated by one
//! sample-independent component. Adam's per-coordinate normalisation turns the noisy
//! rank-1 gradient of that component into a sign-like step of every weight, so the
//! policy's output jitters by about lr * |inputs|_1 each step and the small, position
//! dependent part of the signal is never picked up (the plateau `avavla probe` measures).
//! Orthogonalising the update gives that rank-1 direction the same step size as every
//! other direction of the matrix, and the policy path learns to look.
//!
//! The step, as the reference implementation (for a matrix G of shape (rows, cols);
//! convolution kernels are flattened to (out, in * kh * kw)):
//! `b <- mu b + g`; `u <- g + mu b` (Nesterov); `O = NS5(u)`;
//! `p <- p (1 - lr wd) - lr max(1, rows / cols)^0.5 O`, with
//! `NS5`: `X <- u / (|u|_F + 1e-7)`, five times `A = X X^T; X <- a X + (b A + c A A) X`
//! with (a, b, c) = (3.4445, -4.7750, 2.0315), on the wide orientation of X.
//! No library here has it (candle-nn's optimisers are SGD and AdamW), hence written out.

use std::collections::{BTreeMap, HashMap};

use candle_core::{Tensor, Var};

use crate::error::Result;

/// Coefficients of the quintic Newton-Schulz iteration of the reference implementation.
const NS_COEFFS: (f64, f64, f64) = (3.4445, -4.7750, 2.0315);
const NS_STEPS: usize = 5;

/// Muon state: one momentum buffer per parameter name.
#[derive(Debug, Clone)]
pub struct Muon {
    pub momentum: f64,
    pub weight_decay: f64,
    buffers: BTreeMap<String, Tensor>,
}

/// `NS5(g)`: an approximately semi-orthogonal matrix with the singular vectors of the 2-D
/// `g` (its singular values land near 1, not on it, which is all Muon needs; the test
/// checks their mean square).
pub fn orthogonalise(g: &Tensor) -> Result<Tensor> {
    let (rows, cols) = g.dims2()?;
    // The norm stays a tensor: no device-to-host copy per matrix on the training step.
    let norm = (g.sqr()?.sum_all()?.sqrt()? + 1e-7)?;
    let mut x = g.broadcast_div(&norm)?;
    let tall = rows > cols;
    if tall {
        x = x.t()?.contiguous()?;
    }
    let (a, b, c) = NS_COEFFS;
    for _ in 0..NS_STEPS {
        let gram = x.matmul(&x.t()?)?;
        let poly = ((&gram * b)? + (gram.matmul(&gram)? * c)?)?;
        x = ((&x * a)? + poly.matmul(&x)?)?;
    }
    Ok(if tall { x.t()?.contiguous()? } else { x })
}

impl Muon {
    pub fn new(momentum: f64, weight_decay: f64) -> Self {
        Muon {
            momentum,
            weight_decay,
            buffers: BTreeMap::new(),
        }
    }

    /// Updates `var` (rank >= 2) with gradient `g` at learning rate `lr`.
    pub fn update(&mut self, name: &str, var: &Var, g: &Tensor, lr: f64) -> Result<()> {
        let buffer = match self.buffers.get(name) {
            Some(b) => ((b * self.momentum)? + g)?,
            None => g.clone(),
        };
        let nesterov = (g + (&buffer * self.momentum)?)?;
        let dims = var.dims();
        let (rows, cols) = (dims[0], var.elem_count() / dims[0]);
        let step = orthogonalise(&nesterov.reshape((rows, cols))?)?
            .reshape(dims)?
            .affine((rows as f64 / cols as f64).max(1.0).sqrt() * lr, 0.0)?;
        let p = var.as_tensor();
        let p = if self.weight_decay > 0.0 {
            (p * (1.0 - lr * self.weight_decay))?
        } else {
            p.clone()
        };
        var.set(&(p - step)?.detach())?;
        self.buffers.insert(name.to_string(), buffer);
        Ok(())
    }

    /// The momentum buffers as named tensors (`momentum_buffer.NAME`), for a checkpoint.
    pub fn state_tensors(&self) -> HashMap<String, Tensor> {
        self.buffers
            .iter()
            .map(|(name, b)| (format!("{BUFFER_PREFIX}{name}"), b.clone()))
            .collect()
    }

    /// Takes back a buffer saved by [`Self::state_tensors`]; `None` when `key` is not one.
    pub fn restore_buffer(&mut self, key: &str, t: &Tensor) -> Option<()> {
        let name = key.strip_prefix(BUFFER_PREFIX)?;
        self.buffers.insert(name.to_string(), t.clone());
        Some(())
    }

    pub fn clear(&mut self) {
        self.buffers.clear();
    }
}

const BUFFER_PREFIX: &str = "momentum_buffer.";

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// The same iteration as nested f64 loops over plain arrays.
    fn naive_ns5(g: &[Vec<f64>]) -> Vec<Vec<f64>> {
        let mm = |a: &[Vec<f64>], b: &[Vec<f64>]| -> Vec<Vec<f64>> {
            (0..a.len())
                .map(|i| {
                    (0..b[0].len())
                        .map(|j| (0..b.len()).map(|k| a[i][k] * b[k][j]).sum())
                        .collect()
                })
                .collect()
        };
        let t = |a: &[Vec<f64>]| -> Vec<Vec<f64>> {
            (0..a[0].len())
                .map(|j| a.iter().map(|r| r[j]).collect())
                .collect()
        };
        let norm: f64 = g.iter().flatten().map(|v| v * v).sum::<f64>().sqrt();
        let tall = g.len() > g[0].len();
        let mut x: Vec<Vec<f64>> = g
            .iter()
            .map(|r| r.iter().map(|v| v / (norm + 1e-7)).collect())
            .collect();
        if tall {
            x = t(&x);
        }
        let (a, b, c) = NS_COEFFS;
        for _ in 0..NS_STEPS {
            let gram = mm(&x, &t(&x));
            let gram2 = mm(&gram, &gram);
            let poly: Vec<Vec<f64>> = (0..gram.len())
                .map(|i| {
                    (0..gram.len())
                        .map(|j| b * gram[i][j] + c * gram2[i][j])
                        .collect()
                })
                .collect();
            let px = mm(&poly, &x);
            x = (0..x.len())
                .map(|i| (0..x[0].len()).map(|j| a * x[i][j] + px[i][j]).collect())
                .collect();
        }
        if tall {
            t(&x)
        } else {
            x
        }
    }

    fn matrix(rows: usize, cols: usize, seed: u64) -> Vec<Vec<f64>> {
        let mut s = seed;
        (0..rows)
            .map(|_| {
                (0..cols)
                    .map(|_| {
                        s = s
                            .wrapping_mul(6364136223846793005)
                            .wrapping_add(1442695040888963407);
                        ((s >> 33) as f64 / (1u64 << 31) as f64) - 0.5
                    })
                    .collect()
            })
            .collect()
    }

    fn tensor(m: &[Vec<f64>]) -> Tensor {
        let data: Vec<f32> = m.iter().flatten().map(|&v| v as f32).collect();
        Tensor::from_vec(data, (m.len(), m[0].len()), &Device::Cpu).unwrap()
    }

    #[test]
    fn newton_schulz_matches_a_naive_loop_and_flattens_the_spectrum() {
        for (rows, cols) in [(6, 4), (4, 6), (5, 5)] {
            let g = matrix(rows, cols, rows as u64 * 31 + cols as u64);
            let want = naive_ns5(&g);
            let got = orthogonalise(&tensor(&g))
                .unwrap()
                .to_vec2::<f32>()
                .unwrap();
            for (r_got, r_want) in got.iter().zip(&want) {
                for (a, b) in r_got.iter().zip(r_want) {
                    assert!((*a as f64 - b).abs() < 1e-4, "{rows}x{cols}: {a} vs {b}");
                }
            }
            // X X^T (wide side) has eigenvalues = squared singular values, all near 1.
            let x = tensor(&want);
            let x = if rows > cols { x.t().unwrap() } else { x };
            let gram = x.matmul(&x.t().unwrap()).unwrap().to_vec2::<f32>().unwrap();
            let n = gram.len();
            let trace: f32 = (0..n).map(|i| gram[i][i]).sum();
            assert!(
                (0.5..1.5).contains(&(trace / n as f32)),
                "{rows}x{cols}: {trace}"
            );
        }
    }

    #[test]
    fn a_step_follows_the_reference_recurrence() {
        let init = matrix(3, 4, 7);
        let var = Var::from_tensor(&tensor(&init)).unwrap();
        let mut opt = Muon::new(0.95, 0.1);
        let (lr, mu, wd) = (0.02, 0.95, 0.1);
        let mut p = init.clone();
        let mut buf = vec![vec![0.0; 4]; 3];
        for t in 0..3 {
            let g = matrix(3, 4, 100 + t);
            opt.update("w", &var, &tensor(&g), lr).unwrap();
            for i in 0..3 {
                for j in 0..4 {
                    buf[i][j] = mu * buf[i][j] + g[i][j];
                }
            }
            let nesterov: Vec<Vec<f64>> = (0..3)
                .map(|i| (0..4).map(|j| g[i][j] + mu * buf[i][j]).collect())
                .collect();
            let o = naive_ns5(&nesterov);
            for i in 0..3 {
                for j in 0..4 {
                    p[i][j] = p[i][j] * (1.0 - lr * wd) - lr * o[i][j];
                }
            }
        }
        let got = var.as_tensor().to_vec2::<f32>().unwrap();
        for (r_got, r_want) in got.iter().zip(&p) {
            for (a, b) in r_got.iter().zip(r_want) {
                assert!((*a as f64 - b).abs() < 1e-5, "{a} vs {b}");
            }
        }
        let saved = opt.state_tensors();
        assert_eq!(saved.len(), 1);
        let mut back = Muon::new(0.95, 0.1);
        let (key, t) = saved.iter().next().unwrap();
        assert!(back.restore_buffer(key, t).is_some());
        assert!(back.restore_buffer("exp_avg.w", t).is_none());
    }
}
