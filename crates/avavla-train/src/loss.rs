//! The training objective over one window and the truncated-BPTT unroll (paper section
//! "Training and Inference Procedure").
//!
//! For a batch of windows {x^{t,n}}_{t=0}^{T-1}:
//! `L_total = sum_t ( L^t + lambda * L_omega^t )` where
//! - `L^t` is the masked mean absolute error between the predicted chunk A^t and the
//!   normalised target A_GT^t (end-of-episode padding excluded),
//! - `L_omega^t = mean_n | mu(omega^{t,n}) - c |`, mu the mean over the visual tokens
//!   (only with AVA; steps past an episode end excluded).
//!
//! and, as a departure from the paper when its weight is above 0, `+ beta * L_follow^t`:
//! `L_follow^t = mean_n KL(q^{t,n} || softmax_j(s^{t,n}_j))`, where s_j is the score head's
//! enhance-minus-weaken logit of visual token j (rho_0 = sigmoid(s / tau)) and q the
//! distribution of the LLM's own attention from its action read-out rows over the visual
//! tokens, without AVA's modulation (`StepForward::visual_attention`, no gradient). It
//! makes omega rank the tokens the way the policy's LLM reads them, where the action
//! loss alone let omega settle on a fixed position prior; L_omega still sets how many of
//! them are enhanced. A window may also run with a share of its visual tokens pruned by
//! omega ([`LossOptions::pruning`]), so the action loss sees what pruning does.
//!
//! The paper sums over the N sequences of the batch; we take the batch mean instead, so
//! the learning rate does not depend on the batch size (a constant factor otherwise).
//! The unroll starts from r^{-1} = 0 and feeds r^t = B(h^t) to the next step. The state is
//! detached on the link into step t when `t % detach_after == 0` (t > 0): with T = 4 and
//! `detach_after = 2`, steps 0-1 and steps 2-3 are two gradient segments, and the loss of
//! step 1 reaches step 0's computation through r^0 while nothing from steps 2-3 reaches
//! steps 0-1. Because no gradient crosses a segment boundary, each segment's loss can be
//! back-propagated (and its graph freed) as soon as the segment ends; [`run_window`] hands
//! every finished segment to a callback for that, which halves the activation memory.

use avavla_model::vla::{gather_tokens, ForwardOptions, Pruning, StepForward, Vla};
use candle_core::{DType, Tensor};

use crate::batch::{StepBatch, WindowBatch};
use crate::error::{Result, TrainError};
use crate::grounding::GroundingHead;

/// The per-window settings of the loss and the unroll.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LossOptions {
    /// Score-head softmax temperature tau of this step.
    pub tau: f64,
    /// See [`crate::config::TrainConfig::detach_after`].
    pub detach_after: usize,
    /// lambda.
    pub lambda_omega: f64,
    /// c.
    pub omega_target: f64,
    /// Weight of the grounding loss (used when the run has a grounding head).
    pub grounding_weight: f64,
    /// beta, the weight of L_follow (AVA only; 0: off, as in the paper).
    pub omega_follow: f64,
    /// Token pruning by omega in this window's steps (AVA only).
    pub pruning: Pruning,
    /// omega = 1 on every token ([`ForwardOptions::omega_off`]; AVA only).
    pub omega_off: bool,
}

/// Whether the recurrent state entering (0-based) step `t` is detached.
pub fn detached_before(t: usize, detach_after: usize) -> bool {
    detach_after > 0 && t > 0 && t.is_multiple_of(detach_after)
}

/// The loss terms of one policy step: [`StepLoss`] as scalar tensors in the autodiff
/// graph, [`StepValues`] as numbers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepTerms<T> {
    /// L^t.
    pub l1: T,
    /// L_omega^t (AVA only).
    pub l_omega: Option<T>,
    /// Mean omega over tokens and valid items (AVA only; for logging).
    pub omega_mean: Option<T>,
    /// L_follow^t (AVA with `omega_follow > 0`).
    pub l_follow: Option<T>,
    /// The colour-word grounding loss (see [`crate::grounding`]), when trained.
    pub grounding: Option<T>,
    /// L^t + lambda L_omega^t (+ the grounding loss times its weight).
    pub total: T,
}

pub type StepLoss = StepTerms<Tensor>;
pub type StepValues = StepTerms<f64>;

impl StepLoss {
    pub fn values(&self) -> Result<StepValues> {
        let num = |t: &Tensor| -> Result<f64> { Ok(t.to_dtype(DType::F64)?.to_scalar::<f64>()?) };
        Ok(StepValues {
            l1: num(&self.l1)?,
            l_omega: self.l_omega.as_ref().map(num).transpose()?,
            omega_mean: self.omega_mean.as_ref().map(num).transpose()?,
            l_follow: self.l_follow.as_ref().map(num).transpose()?,
            grounding: self.grounding.as_ref().map(num).transpose()?,
            total: num(&self.total)?,
        })
    }
}

/// L^t: mean of |pred - target| over the real (unmasked) chunk entries of the batch.
pub fn masked_l1(pred: &Tensor, step: &StepBatch) -> Result<Tensor> {
    let dim = pred.dim(2)?;
    let err = (pred - &step.target)?.abs()?;
    let masked = err.broadcast_mul(&step.mask.unsqueeze(2)?)?;
    let count = (step.mask_count * dim).max(1) as f64;
    Ok((masked.sum_all()? / count)?)
}

/// (L_omega^t, mean omega): `mean_n |mu(omega^{t,n}) - c|` over the valid items.
pub fn omega_penalty(omega: &Tensor, step: &StepBatch, c: f64) -> Result<(Tensor, Tensor)> {
    let count = step.valid_count.max(1) as f64;
    let mu = omega.mean(1)?;
    let penalty = ((mu.affine(1.0, -c)?.abs()? * &step.valid)?.sum_all()? / count)?;
    let mean = ((mu * &step.valid)?.sum_all()? / count)?;
    Ok((penalty, mean))
}

/// L_follow^t: `mean_n KL(q_n || softmax(s_n))` over the valid items, `s` (B, L) the score
/// logits and `q` (B, L) the LLM's attention over the same tokens (rows sum to 1).
pub fn follow_loss(logits: &Tensor, attention: &Tensor, step: &StepBatch) -> Result<Tensor> {
    let count = step.valid_count.max(1) as f64;
    let log_p = candle_nn::ops::log_softmax(logits, 1)?;
    // q log q with 0 log 0 = 0: q is floored inside the log only.
    let log_q = attention.clamp(1e-12f32, 1.0f32)?.log()?;
    let kl = (attention * (log_q - log_p)?)?.sum(1)?;
    Ok(((kl * &step.valid)?.sum_all()? / count)?)
}

/// One step's loss terms from the model's outputs (and the grounding head's, when the
/// run trains one).
pub fn step_loss(
    out: &StepForward,
    step: &StepBatch,
    opts: &LossOptions,
    grounding: Option<&GroundingHead>,
) -> Result<StepLoss> {
    let (actions, omega) = (&out.actions, out.omega.as_ref());
    let l1 = masked_l1(actions, step)?;
    let (l_omega, omega_mean, total) = match omega {
        Some(omega) => {
            let (p, m) = omega_penalty(omega, step, opts.omega_target)?;
            let total = (&l1 + (&p * opts.lambda_omega)?)?;
            (Some(p), Some(m), total)
        }
        None => (None, None, l1.clone()),
    };
    // Pruned steps keep only some visual tokens: the per-token terms read those.
    let visual_tokens = omega.map(|o| o.dim(1)).transpose()?;
    let pruned = visual_tokens.is_some_and(|n| out.kept_tokens.first().map_or(n, Vec::len) < n);
    let l_follow = match (&out.omega_logit, &out.visual_attention) {
        (Some(logits), Some(attention)) => {
            let logits = if pruned {
                gather_tokens(logits, &out.kept_tokens)?
            } else {
                logits.clone()
            };
            Some(follow_loss(&logits, attention, step)?)
        }
        _ => None,
    };
    let total = match &l_follow {
        Some(f) => (total + (f * opts.omega_follow)?)?,
        None => total,
    };
    let grounding = match (grounding, &step.grounding) {
        (Some(head), Some(targets)) => {
            let hidden = out
                .visual_hidden
                .as_ref()
                .ok_or_else(|| TrainError::Mismatch {
                    context: "the grounding loss".into(),
                    message: "the forward pass did not return the visual tokens' outputs \
                          (ForwardOptions::visual_hidden is off)"
                        .into(),
                })?;
            let kept;
            let targets = if pruned {
                kept = targets.kept(&out.kept_tokens)?;
                &kept
            } else {
                targets
            };
            Some(head.loss(hidden, targets)?)
        }
        _ => None,
    };
    let total = match &grounding {
        Some(g) => (total + (g * opts.grounding_weight)?)?,
        None => total,
    };
    Ok(StepLoss {
        l1,
        l_omega,
        omega_mean,
        l_follow,
        grounding,
        total,
    })
}

/// Unrolls `vla` over the window batch from r^{-1} = 0, calling `on_segment` with the
/// losses of each gradient segment as soon as it is complete (see the module docs).
/// Returns the values of every step's loss, up to the first step at which every window
/// of the batch has ended: that step and the later ones are pure padding (no observation,
/// no target), so their loss and gradient are exactly zero and they are not run. With
/// windows from frame 0 over episodes of different lengths this skips a sizeable share
/// of the steps, and the logged means are over steps that have targets.
pub fn run_window(
    vla: &Vla,
    batch: &WindowBatch,
    opts: &LossOptions,
    grounding: Option<&GroundingHead>,
    mut on_segment: impl FnMut(&[StepLoss]) -> Result<()>,
) -> Result<Vec<StepValues>> {
    let cfg = vla.config();
    let b = batch.batch_size();
    let first = batch
        .steps
        .first()
        .expect("a window batch has at least one step");
    let dev = first.inputs.pixels.device();
    // r^{-1} = 0.
    let mut r_prev = Tensor::zeros((b, cfg.action_tokens(), cfg.llm.hidden), DType::F32, dev)?;
    let ava = cfg.use_ava;
    let fwd_opts = ForwardOptions {
        tau: opts.tau,
        pruning: if ava { opts.pruning } else { Pruning::NONE },
        visual_hidden: grounding.is_some(),
        visual_attention: ava && opts.omega_follow > 0.0,
        omega_off: ava && opts.omega_off,
    };
    let mut values = Vec::with_capacity(batch.steps.len());
    let mut segment: Vec<StepLoss> = Vec::new();
    for (t, step) in batch.steps.iter().enumerate() {
        if step.valid_count == 0 {
            break;
        }
        if detached_before(t, opts.detach_after) {
            finish_segment(&mut segment, &mut values, &mut on_segment)?;
            r_prev = r_prev.detach();
        }
        let out = vla.forward(&step.inputs, &r_prev, &fwd_opts)?;
        segment.push(step_loss(&out, step, opts, grounding)?);
        // The OFT baseline has no state: r stays 0 (and is never read).
        if let Some(r) = out.r {
            r_prev = r;
        }
    }
    finish_segment(&mut segment, &mut values, &mut on_segment)?;
    Ok(values)
}

fn finish_segment(
    segment: &mut Vec<StepLoss>,
    values: &mut Vec<StepValues>,
    on_segment: &mut impl FnMut(&[StepLoss]) -> Result<()>,
) -> Result<()> {
    if segment.is_empty() {
        return Ok(());
    }
    on_segment(segment.as_slice())?;
    for s in segment.drain(..) {
        values.push(s.values()?);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// L_follow against a naive loop over KL(q || softmax(s)) on the valid items.
    #[test]
    fn follow_loss_is_the_kl_of_the_attention_to_the_score_softmax() {
        let dev = Device::Cpu;
        let logits = [
            [0.3f32, -1.2, 2.0, 0.0, 0.7],
            [1.0, 1.0, -0.5, 0.2, 3.0],
            [0.0; 5],
        ];
        let attention = [
            [0.1f32, 0.4, 0.2, 0.3, 0.0],
            [0.2, 0.2, 0.2, 0.2, 0.2],
            [0.5, 0.5, 0.0, 0.0, 0.0],
        ];
        let valid = [1f32, 0.0, 1.0];
        let tensor =
            |rows: &[[f32; 5]]| Tensor::from_vec(rows.concat(), (rows.len(), 5), &dev).unwrap();
        let step = StepBatch {
            inputs: avavla_model::vla::StepInputs {
                pixels: Tensor::zeros((3, 1, 3, 1, 1), DType::F32, &dev).unwrap(),
                proprio: Tensor::zeros((3, 1), DType::F32, &dev).unwrap(),
                prompt_ids: Tensor::zeros((3, 1), DType::U32, &dev).unwrap(),
                prompt_lens: vec![1; 3],
            },
            target: Tensor::zeros((3, 1, 1), DType::F32, &dev).unwrap(),
            mask: Tensor::zeros((3, 1), DType::F32, &dev).unwrap(),
            valid: Tensor::new(&valid, &dev).unwrap(),
            mask_count: 0,
            valid_count: 2,
            grounding: None,
        };
        let got = follow_loss(&tensor(&logits), &tensor(&attention), &step)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap() as f64;
        let mut want = 0.0;
        for n in [0, 2] {
            let z: f64 = logits[n].iter().map(|&s| (s as f64).exp()).sum();
            for j in 0..5 {
                let (q, p) = (attention[n][j] as f64, (logits[n][j] as f64).exp() / z);
                if q > 0.0 {
                    want += q * (q / p).ln() / 2.0;
                }
            }
        }
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
    }
}
