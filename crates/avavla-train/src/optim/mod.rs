//! The optimiser: [`Optimizer`] routes every trainable parameter to [`AdamW`] or, for the
//! hidden weight matrices of a `muon` run, to [`Muon`]; plus the learning-rate schedule
//! and global gradient-norm clipping. Parameters are visited in name order, so every
//! floating-point reduction happens in the same order in every run and a resumed run is
//! bit-identical to an uninterrupted one.

mod adamw;
mod muon;

use std::collections::{BTreeMap, HashMap};

use candle_core::{Tensor, Var};

pub use adamw::AdamW;
pub use muon::Muon;

use crate::config::{OptimizerKind, TrainConfig};
use crate::error::{Result, TrainError};

/// Weight matrices that stay with AdamW under Muon, as the Muon recipe prescribes for
/// input embeddings and output layers: the token table and the layers that produce the
/// actions and the AVA scores. Callers can add their own (the probe's linear heads).
pub const ADAMW_ONLY: [&str; 3] = [
    "language_model.model.embed_tokens.weight",
    "action_head.model.fc2.weight",
    "ava.head.proj.weight",
];

/// Whether Muon updates parameter `name` of rank `rank`: every `*.weight` of rank >= 2
/// (linear and convolution kernels, LoRA adapters) except those of `adamw_only`; class and
/// register tokens, position embeddings, biases and norm weights stay with AdamW.
pub fn muon_owns(name: &str, rank: usize, adamw_only: &[String]) -> bool {
    rank >= 2 && name.ends_with(".weight") && !adamw_only.iter().any(|n| n == name)
}

/// AdamW plus, in a `muon` run, Muon for the parameters [`muon_owns`].
#[derive(Debug, Clone)]
pub struct Optimizer {
    adamw: AdamW,
    muon: Option<Muon>,
    /// Muon's learning rate over AdamW's (both follow the one schedule).
    muon_lr_ratio: f64,
    adamw_only: Vec<String>,
}

impl Optimizer {
    pub fn new(cfg: &TrainConfig) -> Self {
        let muon = (cfg.optimizer_kind() == OptimizerKind::Muon)
            .then(|| Muon::new(cfg.muon_momentum, cfg.weight_decay));
        Optimizer {
            adamw: AdamW::new(cfg),
            muon,
            muon_lr_ratio: cfg.muon_lr / cfg.lr,
            adamw_only: ADAMW_ONLY.iter().map(|s| s.to_string()).collect(),
        }
    }

    /// Keeps parameter `name` with AdamW also in a `muon` run.
    pub fn keep_with_adamw(&mut self, name: &str) {
        self.adamw_only.push(name.to_string());
    }

    /// Optimiser steps taken.
    pub fn steps(&self) -> u64 {
        self.adamw.steps
    }

    /// One update of every parameter in `params` that has an entry in `grads`; `lr` is
    /// AdamW's learning rate of this step.
    pub fn step(
        &mut self,
        params: &BTreeMap<String, Var>,
        grads: &BTreeMap<String, Tensor>,
        lr: f64,
    ) -> Result<()> {
        self.adamw.begin_step();
        for (name, var) in params {
            let Some(g) = grads.get(name) else { continue };
            match &mut self.muon {
                Some(muon) if muon_owns(name, var.rank(), &self.adamw_only) => {
                    muon.update(name, var, g, lr * self.muon_lr_ratio)?
                }
                _ => self.adamw.update(name, var, g, lr)?,
            }
        }
        Ok(())
    }

    /// Every moment and momentum buffer as named tensors, for a checkpoint.
    pub fn state_tensors(&self) -> HashMap<String, Tensor> {
        let mut out = self.adamw.state_tensors();
        if let Some(muon) = &self.muon {
            out.extend(muon.state_tensors());
        }
        out
    }

    /// Restores what [`Self::state_tensors`] saved and the step count; every tensor must
    /// belong to a trained parameter, have its shape, and suit this run's optimiser.
    pub fn restore(
        &mut self,
        steps: u64,
        tensors: HashMap<String, Tensor>,
        params: &BTreeMap<String, Var>,
    ) -> std::result::Result<(), String> {
        self.adamw.steps = steps;
        self.adamw.clear();
        if let Some(muon) = &mut self.muon {
            muon.clear();
        }
        for (key, t) in tensors {
            let name = key.split_once('.').map_or("", |(_, n)| n);
            let Some(var) = params.get(name) else {
                return Err(format!("state {key} of a parameter that is not trained"));
            };
            if var.shape() != t.shape() {
                return Err(format!(
                    "state {key}: shape {:?}, parameter has {:?}",
                    t.dims(),
                    var.dims()
                ));
            }
            let taken = match &mut self.muon {
                Some(muon) => muon
                    .restore_buffer(&key, &t)
                    .or_else(|| self.adamw.restore_moment(&key, &t)),
                None => self.adamw.restore_moment(&key, &t),
            };
            if taken.is_none() {
                return Err(format!("unexpected tensor {key} for this optimiser"));
            }
        }
        Ok(())
    }
}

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

    #[test]
    fn muon_takes_the_hidden_matrices_and_leaves_the_rest_to_adamw() {
        let only: Vec<String> = ADAMW_ONLY.iter().map(|s| s.to_string()).collect();
        let owns = |n: &str, r: usize| muon_owns(n, r, &only);
        assert!(owns(
            "language_model.model.layers.0.self_attn.q_proj.weight",
            2
        ));
        assert!(owns(
            "vision_backbone.featurizer.patch_embed.proj.weight",
            4
        ));
        assert!(!owns("language_model.model.embed_tokens.weight", 2));
        assert!(!owns("action_head.model.fc2.weight", 2));
        assert!(!owns("vision_backbone.featurizer.pos_embed", 3));
        assert!(!owns(
            "language_model.model.layers.0.self_attn.q_proj.bias",
            1
        ));
        assert!(!owns("language_model.model.norm.weight", 1));
    }

    #[test]
    fn a_muon_run_saves_and_restores_both_kinds_of_state() {
        let mut cfg = TrainConfig::for_preset("tiny", 10, 1);
        cfg.optimizer = Some(OptimizerKind::Muon);
        let dev = Device::Cpu;
        let params = BTreeMap::from([
            (
                "m.weight".to_string(),
                Var::new(&[[1.0f32, -2.0], [0.5, 0.25]], &dev).unwrap(),
            ),
            (
                "m.bias".to_string(),
                Var::new(&[0.5f32, 0.1], &dev).unwrap(),
            ),
        ]);
        let grads = BTreeMap::from([
            (
                "m.weight".to_string(),
                Tensor::new(&[[0.3f32, 0.1], [-0.2, 0.4]], &dev).unwrap(),
            ),
            (
                "m.bias".to_string(),
                Tensor::new(&[0.2f32, -0.1], &dev).unwrap(),
            ),
        ]);
        let mut opt = Optimizer::new(&cfg);
        opt.step(&params, &grads, 1e-3).unwrap();
        let saved = opt.state_tensors();
        let mut keys: Vec<&String> = saved.keys().collect();
        keys.sort();
        assert_eq!(
            keys,
            [
                "exp_avg.m.bias",
                "exp_avg_sq.m.bias",
                "momentum_buffer.m.weight"
            ]
        );
        let mut back = Optimizer::new(&cfg);
        back.restore(1, saved.clone(), &params).unwrap();
        assert_eq!(back.steps(), 1);
        // An AdamW run cannot take a Muon buffer.
        cfg.optimizer = Some(OptimizerKind::Adamw);
        let e = Optimizer::new(&cfg).restore(1, saved, &params).unwrap_err();
        assert!(e.contains("momentum_buffer.m.weight"), "{e}");
    }
}
