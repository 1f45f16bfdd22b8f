//! The optimiser: AdamW written out (candle-nn's keeps its moments private, and resuming
//! needs them), the learning-rate schedule and global gradient-norm clipping.
//!
//! AdamW follows PyTorch's `torch.optim.AdamW` step for step, so numbers compare with the
//! reference trainer: decoupled decay `p <- p (1 - lr wd)`, then
//! `m <- b1 m + (1 - b1) g`, `v <- b2 v + (1 - b2) g^2`,
//! `p <- p - (lr / (1 - b1^t)) m / (sqrt(v) / sqrt(1 - b2^t) + eps)`. Weight decay skips
//! parameters of rank <= 1 (biases, norm weights, LayerScale), the usual transformer
//! recipe. A parameter that got no gradient in a step is left alone (moments included),
//! as PyTorch does for `grad is None`. Parameters are visited in name order, so every
//! floating-point reduction happens in the same order in every run and a resumed run is
//! bit-identical to an uninterrupted one.

use std::collections::{BTreeMap, HashMap};

use candle_core::{Tensor, Var};

use crate::config::TrainConfig;
use crate::error::{Result, TrainError};

/// Linear warm-up from `warmup_start * lr` to `lr` over the first `warmup_frac` of the
/// steps, then cosine decay to `lr_floor * lr` at the last step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LrSchedule {
    pub lr: f64,
    pub warmup_steps: usize,
    pub warmup_start: f64,
    pub floor: f64,
    pub total_steps: usize,
}

impl LrSchedule {
    pub fn new(cfg: &TrainConfig) -> Self {
        LrSchedule {
            lr: cfg.lr,
            warmup_steps: (cfg.warmup_frac * cfg.steps as f64).round() as usize,
            warmup_start: cfg.warmup_start,
            floor: cfg.lr_floor,
            total_steps: cfg.steps,
        }
    }

    /// The learning rate of (0-based) optimiser step `step`.
    pub fn at(&self, step: usize) -> f64 {
        if step < self.warmup_steps {
            let p = step as f64 / self.warmup_steps as f64;
            return self.lr * (self.warmup_start + (1.0 - self.warmup_start) * p);
        }
        let decay_steps = self
            .total_steps
            .saturating_sub(self.warmup_steps + 1)
            .max(1);
        let q = ((step - self.warmup_steps) as f64 / decay_steps as f64).min(1.0);
        let floor = self.floor * self.lr;
        floor + (self.lr - floor) * 0.5 * (1.0 + (std::f64::consts::PI * q).cos())
    }
}

/// Scales `grads` in place so that their global L2 norm is at most `max_norm` (0: no
/// clipping); returns the norm before clipping.
pub fn clip_grad_norm(grads: &mut BTreeMap<String, Tensor>, max_norm: f64) -> Result<f64> {
    let mut sq = 0f64;
    for g in grads.values() {
        sq += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
    }
    let norm = sq.sqrt();
    if !norm.is_finite() {
        return Err(TrainError::mismatch(
            "training",
            format!("gradient norm is {norm}: the loss diverged (lower lr?)"),
        ));
    }
    // PyTorch's clip_grad_norm_: factor max / (norm + 1e-6), only when it is below 1.
    if max_norm > 0.0 && norm > max_norm {
        let factor = max_norm / (norm + 1e-6);
        for g in grads.values_mut() {
            *g = (&*g * factor)?;
        }
    }
    Ok(norm)
}

/// AdamW state: the step count and the first and second moments per parameter name.
#[derive(Debug, Clone)]
pub struct AdamW {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    /// Optimiser steps taken, `t` of the bias correction.
    pub steps: u64,
    first: BTreeMap<String, Tensor>,
    second: BTreeMap<String, Tensor>,
}

impl AdamW {
    pub fn new(cfg: &TrainConfig) -> Self {
        AdamW {
            beta1: cfg.adam_betas[0],
            beta2: cfg.adam_betas[1],
            eps: cfg.adam_eps,
            weight_decay: cfg.weight_decay,
            steps: 0,
            first: BTreeMap::new(),
            second: BTreeMap::new(),
        }
    }

    /// One update of every parameter in `params` that has an entry in `grads`.
    pub fn step(
        &mut self,
        params: &BTreeMap<String, Var>,
        grads: &BTreeMap<String, Tensor>,
        lr: f64,
    ) -> Result<()> {
        self.steps += 1;
        let t = self.steps as i32;
        let bias1 = 1.0 - self.beta1.powi(t);
        let bias2_sqrt = (1.0 - self.beta2.powi(t)).sqrt();
        for (name, var) in params {
            let Some(g) = grads.get(name) else { continue };
            let m = match self.first.get(name) {
                Some(m) => ((m * self.beta1)? + (g * (1.0 - self.beta1))?)?,
                None => (g * (1.0 - self.beta1))?,
            };
            let g2 = g.sqr()?;
            let v = match self.second.get(name) {
                Some(v) => ((v * self.beta2)? + (g2 * (1.0 - self.beta2))?)?,
                None => (g2 * (1.0 - self.beta2))?,
            };
            let p = var.as_tensor();
            let p = if self.weight_decay > 0.0 && p.rank() >= 2 {
                (p * (1.0 - lr * self.weight_decay))?
            } else {
                p.clone()
            };
            let denom = ((v.sqrt()? / bias2_sqrt)? + self.eps)?;
            let update = ((&m / denom)? * (lr / bias1))?;
            var.set(&(p - update)?.detach())?;
            self.first.insert(name.clone(), m);
            self.second.insert(name.clone(), v);
        }
        Ok(())
    }

    /// The moments as named tensors (`exp_avg.NAME`, `exp_avg_sq.NAME`), for a checkpoint.
    pub fn state_tensors(&self) -> HashMap<String, Tensor> {
        let mut out = HashMap::new();
        for (name, m) in &self.first {
            out.insert(format!("{FIRST_PREFIX}{name}"), m.clone());
        }
        for (name, v) in &self.second {
            out.insert(format!("{SECOND_PREFIX}{name}"), v.clone());
        }
        out
    }

    /// Restores moments saved by [`Self::state_tensors`] and the step count; every moment
    /// must belong to a parameter of `params` and have its shape.
    pub fn restore(
        &mut self,
        steps: u64,
        tensors: HashMap<String, Tensor>,
        params: &BTreeMap<String, Var>,
    ) -> std::result::Result<(), String> {
        self.steps = steps;
        self.first.clear();
        self.second.clear();
        for (key, t) in tensors {
            let (map, name) = if let Some(n) = key.strip_prefix(FIRST_PREFIX) {
                (&mut self.first, n)
            } else if let Some(n) = key.strip_prefix(SECOND_PREFIX) {
                (&mut self.second, n)
            } else {
                return Err(format!("unexpected tensor {key}"));
            };
            let Some(var) = params.get(name) else {
                return Err(format!("moment {key} of a parameter that is not trained"));
            };
            if var.shape() != t.shape() {
                return Err(format!(
                    "moment {key}: shape {:?}, parameter has {:?}",
                    t.dims(),
                    var.dims()
                ));
            }
            map.insert(name.to_string(), t);
        }
        Ok(())
    }
}

const FIRST_PREFIX: &str = "exp_avg.";
const SECOND_PREFIX: &str = "exp_avg_sq.";

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn schedule() -> LrSchedule {
        let mut cfg = TrainConfig::for_preset("tiny", 100, 1);
        cfg.lr = 1.0;
        LrSchedule::new(&cfg)
    }

    #[test]
    fn warmup_starts_at_a_tenth_and_cosine_ends_at_the_floor() {
        let s = schedule();
        assert_eq!(s.warmup_steps, 10);
        assert!((s.at(0) - 0.1).abs() < 1e-12);
        assert!((s.at(5) - 0.55).abs() < 1e-12);
        assert!((s.at(10) - 1.0).abs() < 1e-12);
        assert!((s.at(99) - 0.1).abs() < 1e-12);
        let mut prev = f64::INFINITY;
        for step in 10..100 {
            let lr = s.at(step);
            assert!(lr <= prev + 1e-12, "lr rose at step {step}");
            prev = lr;
        }
    }

    #[test]
    fn adamw_matches_a_scalar_reference() {
        let mut cfg = TrainConfig::for_preset("tiny", 10, 1);
        cfg.weight_decay = 0.1;
        let mut opt = AdamW::new(&cfg);
        let dev = Device::Cpu;
        let params = BTreeMap::from([
            ("w".to_string(), Var::new(&[[1.0f32, -2.0]], &dev).unwrap()),
            ("b".to_string(), Var::new(&[0.5f32], &dev).unwrap()),
        ]);
        // Reference: the same recurrence in f64, one element each.
        let (mut p_w, mut p_b, mut m_w, mut v_w, mut m_b, mut v_b) =
            (1.0f64, 0.5f64, 0.0, 0.0, 0.0, 0.0);
        for t in 1..=3 {
            let (g_w, g_b) = (0.3 * t as f64, -0.2);
            let grads = BTreeMap::from([
                (
                    "w".to_string(),
                    Tensor::new(&[[g_w as f32, 0.0]], &dev).unwrap(),
                ),
                ("b".to_string(), Tensor::new(&[g_b as f32], &dev).unwrap()),
            ]);
            let lr = 0.01;
            opt.step(&params, &grads, lr).unwrap();
            let (b1, b2, eps) = (0.9f64, 0.999f64, 1e-8);
            let bc1 = 1.0 - b1.powi(t);
            let bc2 = (1.0 - b2.powi(t)).sqrt();
            p_w *= 1.0 - lr * 0.1;
            m_w = b1 * m_w + (1.0 - b1) * g_w;
            v_w = b2 * v_w + (1.0 - b2) * g_w * g_w;
            p_w -= lr / bc1 * m_w / (v_w.sqrt() / bc2 + eps);
            // No decay on the rank-1 bias.
            m_b = b1 * m_b + (1.0 - b1) * g_b;
            v_b = b2 * v_b + (1.0 - b2) * g_b * g_b;
            p_b -= lr / bc1 * m_b / (v_b.sqrt() / bc2 + eps);
        }
        let w = params["w"].as_tensor().to_vec2::<f32>().unwrap();
        let b = params["b"].as_tensor().to_vec1::<f32>().unwrap();
        assert!((w[0][0] as f64 - p_w).abs() < 1e-6, "{} vs {p_w}", w[0][0]);
        assert!((b[0] as f64 - p_b).abs() < 1e-6, "{} vs {p_b}", b[0]);
        // A zero gradient still decays the weight and moves it by the momentum.
        assert!((w[0][1] as f64 - (-2.0 * (1.0f64 - 0.001).powi(3))).abs() < 1e-6);
    }

    #[test]
    fn clipping_caps_the_global_norm() {
        let dev = Device::Cpu;
        let mut grads = BTreeMap::from([
            ("a".to_string(), Tensor::new(&[3.0f32], &dev).unwrap()),
            ("b".to_string(), Tensor::new(&[4.0f32], &dev).unwrap()),
        ]);
        let norm = clip_grad_norm(&mut grads, 1.0).unwrap();
        assert!((norm - 5.0).abs() < 1e-6);
        let a = grads["a"].to_vec1::<f32>().unwrap()[0];
        let b = grads["b"].to_vec1::<f32>().unwrap()[0];
        assert!(((a * a + b * b).sqrt() - 1.0).abs() < 1e-5);
        let mut small = BTreeMap::from([("a".to_string(), Tensor::new(&[0.5f32], &dev).unwrap())]);
        clip_grad_norm(&mut small, 1.0).unwrap();
        assert_eq!(small["a"].to_vec1::<f32>().unwrap()[0], 0.5);
    }
}
