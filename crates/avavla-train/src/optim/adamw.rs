//! AdamW written out (candle-nn's keeps its moments private, and resuming needs them).
//!
//! It follows PyTorch's `torch.optim.AdamW` step for step, so numbers compare with the
//! reference trainer: decoupled decay `p <- p (1 - lr wd)`, then
//! `m <- b1 m + (1 - b1) g`, `v <- b2 v + (1 - b2) g^2`,
//! `p <- p - (lr / (1 - b1^t)) m / (sqrt(v) / sqrt(1 - b2^t) + eps)`. Weight decay skips
//! parameters of rank <= 1 (biases, norm weights, LayerScale), the usual transformer
//! recipe. A parameter that got no gradient in a step is left alone (moments included),
//! as PyTorch does for `grad is None`.

use std::collections::{BTreeMap, HashMap};

use candle_core::{Tensor, Var};

use crate::config::TrainConfig;
use crate::error::Result;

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

    /// Starts an optimiser step: the bias corrections of the following updates use it.
    pub fn begin_step(&mut self) {
        self.steps += 1;
    }

    /// Updates one parameter with its gradient.
    pub fn update(&mut self, name: &str, var: &Var, g: &Tensor, lr: f64) -> Result<()> {
        let t = self.steps.max(1) as i32;
        let bias1 = 1.0 - self.beta1.powi(t);
        let bias2_sqrt = (1.0 - self.beta2.powi(t)).sqrt();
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
        self.first.insert(name.to_string(), m);
        self.second.insert(name.to_string(), v);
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

    /// Takes back a moment saved by [`Self::state_tensors`]; `None` when `key` is not one.
    pub fn restore_moment(&mut self, key: &str, t: &Tensor) -> Option<()> {
        let (map, name) = if let Some(n) = key.strip_prefix(FIRST_PREFIX) {
            (&mut self.first, n)
        } else {
            (&mut self.second, key.strip_prefix(SECOND_PREFIX)?)
        };
        map.insert(name.to_string(), t.clone());
        Some(())
    }

    pub fn clear(&mut self) {
        self.first.clear();
        self.second.clear();
    }
}

const FIRST_PREFIX: &str = "exp_avg.";
const SECOND_PREFIX: &str = "exp_avg_sq.";

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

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
            opt.begin_step();
            for (name, var) in &params {
                opt.update(name, var, &grads[name], lr).unwrap();
            }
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
}
