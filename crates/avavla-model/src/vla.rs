//! `Vla`: the whole network for one policy step on a batch, as tensors in and out. This is
//! where the parts meet: vision -> projector -> [AVA scores omega] -> sequence assembly
//! (with optional token pruning) -> LLM with the modulation bias -> action head, and the
//! recurrent-state MLP B producing r^t for the next step.
//!
//! Sequence layout per item (OpenVLA-OFT):
//! `[BOS][visual tokens][proprio][pad..][prompt][L_A action placeholders][EOS]`.
//! Prompts of different lengths in a batch are LEFT-padded inside the prompt region so the
//! placeholders sit at the same index for every item; padded keys are masked and padded
//! slots get no RoPE position, so every real token has exactly the position it would have
//! alone (the batched step equals per-episode steps). Pruned visual tokens are removed
//! from the sequence; the kept ones keep their original RoPE positions.

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use crate::action_head::ActionHead;
use crate::ava::AvaModule;
use crate::config::VlaConfig;
use crate::error::ModelError;
use crate::llm::{AttentionProbe, Llm};
use crate::ops::{self, SiluMlp};
use crate::projector::{ProprioProjector, VisionProjector};
use crate::vit::VisionBackbone;

/// Parameter-name prefixes of the AVA additions to an OpenVLA-OFT model: the AVA module
/// and B, the recurrent-state MLP (what an OFT checkpoint lacks).
pub const AVA_PREFIX: &str = "ava";
pub const STATE_MLP_PREFIX: &str = "recurrent_state_mlp";

/// Whether parameter `name` belongs to the AVA additions ([`AVA_PREFIX`],
/// [`STATE_MLP_PREFIX`]).
pub fn is_ava_addition(name: &str) -> bool {
    [AVA_PREFIX, STATE_MLP_PREFIX].iter().any(|p| {
        name.strip_prefix(p)
            .is_some_and(|rest| rest.starts_with('.'))
    })
}

/// Score bias for masked (padded) keys; finite so that no softmax row can become NaN.
const MASKED: f32 = -1e9;

/// A batch of observations, already as tensors.
#[derive(Debug, Clone)]
pub struct StepInputs {
    /// (B, cameras, 3, H, W), RGB in [0, 1].
    pub pixels: Tensor,
    /// (B, proprio_dim), normalised.
    pub proprio: Tensor,
    /// (B, Ls) u32 prompt token ids, left-padded with the pad id.
    pub prompt_ids: Tensor,
    /// Number of real (non-pad) prompt tokens per item.
    pub prompt_lens: Vec<usize>,
}

#[derive(Debug, Clone, Copy)]
pub struct ForwardOptions {
    /// Softmax temperature of the AVA score head.
    pub tau: f64,
    /// Token pruning by omega.
    pub pruning: Pruning,
    /// Return [`StepForward::visual_hidden`] (a training loss on the visual tokens reads
    /// it): the LLM's last layer then computes every row. Without it, that layer computes
    /// only the rows the action head and B read (the same values).
    pub visual_hidden: bool,
    /// Return [`StepForward::visual_attention`].
    pub visual_attention: bool,
    /// omega = 1 on every token of every item: AVA's modulation off, as at a start state
    /// with `ava.neutral_start` (its scores still rank the tokens for pruning and are
    /// returned). Training's phase before `ava_from`.
    pub omega_off: bool,
}

/// Token pruning by omega: the share of the visual tokens pruned and the rule that takes
/// them. Made by [`Pruning::new`], so its ratio is always in [0, 1); whether the model can
/// prune (it needs omega) is checked where it runs ([`check_pruning`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Pruning {
    ratio: f64,
    rule: PruneRule,
}

impl Pruning {
    /// No pruning.
    pub const NONE: Pruning = Pruning {
        ratio: 0.0,
        rule: PruneRule::Avavla,
    };

    /// `ratio` of the visual tokens pruned by `rule`; the ratio must lie in [0, 1).
    pub fn new(ratio: f64, rule: PruneRule) -> std::result::Result<Self, ModelError> {
        if !(0.0..1.0).contains(&ratio) {
            return Err(ModelError::Observation(format!(
                "prune ratio must be in [0, 1), found {ratio}"
            )));
        }
        Ok(Self { ratio, rule })
    }

    /// The share of the visual tokens pruned, in [0, 1).
    pub fn ratio(&self) -> f64 {
        self.ratio
    }

    pub fn rule(&self) -> PruneRule {
        self.rule
    }

    pub fn is_on(&self) -> bool {
        self.ratio > 0.0
    }
}

/// How visual tokens are pruned by omega.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PruneRule {
    /// avavla's: the `round(N * (1 - ratio))` tokens of highest omega (after the sink
    /// clamp, so sinks rank high) stay, the others are removed from the LLM sequence: the
    /// cut is compute saved.
    #[default]
    Avavla,
    /// The AVA-VLA release's (`SoftmaxScoreHead`): the lowest `int(N * ratio)` tokens by
    /// omega BEFORE the sink clamp get omega 0, then the clamp lifts pruned sinks back to
    /// 1 (sinks always survive, so the kept count can exceed `N - int(N * ratio)`); every
    /// token stays in the sequence, a pruned one with weight 0 (no compute saved).
    Released,
}

impl std::str::FromStr for PruneRule {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "avavla" => Ok(PruneRule::Avavla),
            "released" => Ok(PruneRule::Released),
            other => Err(format!(
                "unknown prune rule {other:?}: expected avavla or released"
            )),
        }
    }
}

/// What one step returns for the batch.
#[derive(Debug, Clone)]
pub struct StepForward {
    /// (B, L_c, D) normalised action chunk.
    pub actions: Tensor,
    /// (B, L_I) omega^t, when `use_ava`.
    pub omega: Option<Tensor>,
    /// (B, L_A, d) r^t = B(h^t), when the model is recurrent (the next step's r^{t-1}).
    pub r: Option<Tensor>,
    /// Indices of the visual tokens that stayed in the sequence, per item, ascending
    /// (with [`PruneRule::Released`] every token stays, a pruned one at omega 0).
    pub kept_tokens: Vec<Vec<usize>>,
    /// LLM sequence length that was run.
    pub seq_len: usize,
    /// (B, keep, d) the LLM's final outputs at the kept visual tokens (what a training
    /// loss on the visual tokens reads, e.g. the trainer's colour-word grounding), when
    /// [`ForwardOptions::visual_hidden`] asks for them.
    pub visual_hidden: Option<Tensor>,
    /// (B, L_I) the AVA score head's enhance-minus-weaken logit, when `use_ava`.
    pub omega_logit: Option<Tensor>,
    /// (B, keep) where the LLM's action read-out rows attend among the kept visual tokens:
    /// their attention probabilities without AVA's modulation (the scores with only the
    /// padding mask), averaged over layers, heads and rows and normalised to sum 1 over
    /// the visual tokens; outside the autodiff graph. When
    /// [`ForwardOptions::visual_attention`] asks for it.
    pub visual_attention: Option<Tensor>,
}

/// Token ids the sequence needs besides the prompt.
#[derive(Debug, Clone, Copy)]
pub struct SpecialTokens {
    pub bos: u32,
    pub eos: u32,
}

#[derive(Debug, Clone)]
pub struct Vla {
    cfg: VlaConfig,
    vision: VisionBackbone,
    projector: VisionProjector,
    proprio_projector: ProprioProjector,
    llm: Llm,
    action_head: ActionHead,
    ava: Option<AvaModule>,
    /// B: the recurrent-state MLP, r^{t-1} = B(h^{t-1}).
    recurrent_state_mlp: Option<SiluMlp>,
    special: SpecialTokens,
    /// The floating-point type of the parameters and of every activation (`vb`'s).
    dtype: DType,
}

impl Vla {
    pub fn new(vb: VarBuilder, cfg: &VlaConfig, special: SpecialTokens) -> Result<Self> {
        let d = cfg.llm.hidden;
        let ava = if cfg.use_ava {
            Some(AvaModule::new(vb.pp(AVA_PREFIX), cfg)?)
        } else {
            None
        };
        let recurrent_state_mlp = if cfg.recurrent() {
            Some(SiluMlp::new(
                vb.pp(STATE_MLP_PREFIX),
                (d, cfg.ava.state_mlp_hidden, d),
                false,
            )?)
        } else {
            None
        };
        Ok(Self {
            cfg: cfg.clone(),
            vision: VisionBackbone::new(vb.clone(), cfg)?,
            projector: VisionProjector::new(
                vb.pp("projector"),
                cfg.vision_dim(),
                cfg.projector_hidden,
                d,
            )?,
            proprio_projector: ProprioProjector::new(
                vb.pp("proprio_projector"),
                cfg.proprio_dim,
                d,
            )?,
            llm: Llm::new(vb.pp("language_model"), &cfg.llm)?,
            action_head: ActionHead::new(vb.pp("action_head"), cfg)?,
            ava,
            recurrent_state_mlp,
            special,
            dtype: vb.dtype(),
        })
    }

    pub fn config(&self) -> &VlaConfig {
        &self.cfg
    }

    /// The floating-point type the network runs in: its parameters', and that of its
    /// outputs and recurrent state.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// One policy step for a batch. `r_prev`: (B, L_A, d) r^{t-1} (zeros at an episode
    /// start), taken in [`Self::dtype`]. The inputs' pixels and proprio stay f32 (the
    /// vision backbone normalises the pixels before it converts them); every output is in
    /// [`Self::dtype`].
    pub fn forward(
        &self,
        inputs: &StepInputs,
        r_prev: &Tensor,
        opts: &ForwardOptions,
    ) -> Result<StepForward> {
        let cfg = &self.cfg;
        let dev = inputs.pixels.device();
        let (l_i, l_a) = (cfg.visual_tokens(), cfg.action_tokens());
        let r_prev = &r_prev.to_dtype(self.dtype)?;

        let prompt = self.llm.embed(&inputs.prompt_ids)?;
        let ls = inputs.prompt_ids.dim(1)?;
        let prompt_mask = prompt_mask(&inputs.prompt_lens, ls, dev)?.to_dtype(self.dtype)?;
        let visual = self.visual_tokens(&inputs.pixels, &prompt, &prompt_mask)?;
        let ScoredTokens {
            omega,
            modulation,
            omega_logit,
            kept: kept_tokens,
        } = self.score_visual_tokens(&visual, &prompt, &prompt_mask, r_prev, opts)?;
        let keep = kept_tokens[0].len();
        let (visual, kept_modulation) = kept_only(visual, modulation, &kept_tokens)?;
        let unpruned = SequenceLayout::new(l_i, ls, l_a);
        let layout = SequenceLayout::new(keep, ls, l_a);
        let x = self.sequence(&visual, &inputs.proprio, &prompt, r_prev)?;
        let seq_len = layout.seq_len();
        debug_assert_eq!(x.dim(1)?, seq_len);
        let positions = positions(&kept_tokens, &inputs.prompt_lens, &unpruned, dev)?;
        let lens = &inputs.prompt_lens;
        let bias = attention_bias(kept_modulation.as_ref(), lens, &layout, dev)?
            .map(|b| b.to_dtype(self.dtype))
            .transpose()?;
        // The action head and B read the action rows. The visual tokens' outputs are most of
        // the sequence: with them the last layer computes every row.
        let action_rows = layout.action_rows();
        let read = if opts.visual_hidden {
            0..seq_len
        } else {
            action_rows.clone()
        };
        let first_read = read.start;
        let probe = opts
            .visual_attention
            .then(|| attention_probe(lens, &layout, self.dtype, dev))
            .transpose()?;
        let out = self.llm.forward(
            &x,
            &positions,
            bias.as_ref(),
            cfg.ava.state_layer,
            read,
            probe.as_ref(),
        )?;
        let visual_attention = out
            .attention
            .as_ref()
            .map(|a| normalised(&a.narrow(1, layout.visual().start, keep)?))
            .transpose()?;
        let read = |h: &Tensor| h.narrow(1, action_rows.start - first_read, l_a);
        let actions = self.action_head.forward(&read(&out.last)?)?;
        let r = self.recurrent_state_mlp.as_ref();
        let r = r.map(|mlp| mlp.forward(&read(&out.tapped)?)).transpose()?;
        let visual_hidden = opts
            .visual_hidden
            .then(|| out.last.narrow(1, layout.visual().start, keep))
            .transpose()?;
        Ok(StepForward {
            visual_hidden,
            actions,
            omega,
            r,
            kept_tokens,
            seq_len,
            omega_logit,
            visual_attention,
        })
    }

    /// omega^t, the LLM's weights U and the score head's logits (with AVA), and the visual
    /// tokens that stay in the sequence per item at `opts`' pruning (all without AVA).
    fn score_visual_tokens(
        &self,
        visual: &Tensor,
        prompt: &Tensor,
        prompt_mask: &Tensor,
        r_prev: &Tensor,
        opts: &ForwardOptions,
    ) -> Result<ScoredTokens> {
        check_pruning(&opts.pruning, self.ava.is_some())
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        let Some(ava) = &self.ava else {
            let (b, l_i) = (visual.dim(0)?, self.cfg.visual_tokens());
            return Ok(ScoredTokens {
                omega: None,
                modulation: None,
                omega_logit: None,
                kept: vec![(0..l_i).collect(); b],
            });
        };
        let (language, language_mask) = self.language_tokens(prompt, prompt_mask)?;
        let out = if self.cfg.ava.detach_inputs {
            let (v, l, r) = (visual.detach(), language.detach(), r_prev.detach());
            ava.forward(&v, &l, &language_mask, &r, opts.tau)?
        } else {
            ava.forward(visual, &language, &language_mask, r_prev, opts.tau)?
        };
        let start = if opts.omega_off {
            Some(Tensor::ones(
                (visual.dim(0)?, 1),
                self.dtype,
                visual.device(),
            )?)
        } else {
            self.cfg
                .ava
                .neutral_start
                .then(|| at_start_state(r_prev))
                .transpose()?
        };
        prune(ava, &out, start.as_ref(), opts)
    }

    /// z_I^t: (B, L_I, d) the projected visual tokens, cameras in order, patches row-major
    /// inside each camera. With FiLM, the vision backbone is modulated by the mean
    /// embedding of the real prompt tokens (`prompt`, `prompt_mask`).
    fn visual_tokens(
        &self,
        pixels: &Tensor,
        prompt: &Tensor,
        prompt_mask: &Tensor,
    ) -> Result<Tensor> {
        let (b, cams, c, h, w) = pixels.dims5()?;
        let (d, cfg) = (self.cfg.llm.hidden, &self.cfg);
        // FiLM's input: the mean embedding of the real prompt tokens, once per image.
        let language = if cfg.film {
            let sum = prompt.broadcast_mul(&prompt_mask.unsqueeze(2)?)?.sum(1)?;
            let mean = sum.broadcast_div(&prompt_mask.sum_keepdim(1)?.clamp(1.0, f64::MAX)?)?;
            Some(
                mean.unsqueeze(1)?
                    .repeat((1, cams, 1))?
                    .reshape((b * cams, d))?,
            )
        } else {
            None
        };
        let pixels = pixels.reshape((b * cams, c, h, w))?;
        let feats = self.vision.forward(&pixels, language.as_ref())?;
        let feats = feats.reshape((b, cfg.visual_tokens(), cfg.vision_dim()))?;
        self.projector.forward(&feats)
    }

    /// The LLM's input sequence `[BOS][visual][proprio][prompt][placeholders][EOS]`; the
    /// placeholders are r^{t-1} with state-init, zeros otherwise.
    fn sequence(
        &self,
        visual: &Tensor,
        proprio: &Tensor,
        prompt: &Tensor,
        r_prev: &Tensor,
    ) -> Result<Tensor> {
        let dev = visual.device();
        let (b, d, l_a) = (
            visual.dim(0)?,
            self.cfg.llm.hidden,
            self.cfg.action_tokens(),
        );
        let special = |id: u32| self.special_embedding(id, b, dev);
        let proprio = proprio.to_dtype(self.dtype)?;
        let proprio = self.proprio_projector.forward(&proprio)?.unsqueeze(1)?;
        let placeholders = if self.cfg.state_init {
            r_prev.clone()
        } else {
            Tensor::zeros((b, l_a, d), self.dtype, dev)?
        };
        Tensor::cat(
            &[
                &special(self.special.bos)?,
                visual,
                &proprio,
                prompt,
                &placeholders,
                &special(self.special.eos)?,
            ],
            1,
        )
    }

    /// (B, 1, d) the input embedding of token `id`, for every item.
    fn special_embedding(&self, id: u32, b: usize, dev: &Device) -> Result<Tensor> {
        self.llm
            .embed(&Tensor::from_slice(&[id], 1, dev)?)?
            .unsqueeze(0)?
            .broadcast_as((b, 1, self.cfg.llm.hidden))
    }

    /// The AVA module's language tokens, as the release takes them (every input token that
    /// is not an action placeholder): (B, 1 + Ls + 1, d) `[BOS][prompt][EOS]` and their
    /// mask, 0.0 at the prompt's left padding.
    fn language_tokens(&self, prompt: &Tensor, prompt_mask: &Tensor) -> Result<(Tensor, Tensor)> {
        let (b, dev) = (prompt.dim(0)?, prompt.device());
        let tokens = Tensor::cat(
            &[
                &self.special_embedding(self.special.bos, b, dev)?,
                prompt,
                &self.special_embedding(self.special.eos, b, dev)?,
            ],
            1,
        )?;
        let one = Tensor::ones((b, 1), self.dtype, dev)?;
        let mask = Tensor::cat(&[&one, prompt_mask, &one], 1)?;
        Ok((tokens, mask))
    }
}

/// The rows `kept[i]` of item `i` of `x` (B, L, ...), stacked: (B, keep, ...).
pub fn gather_tokens(x: &Tensor, kept: &[Vec<usize>]) -> Result<Tensor> {
    let dev = x.device();
    let rows = kept
        .iter()
        .enumerate()
        .map(|(i, idx)| {
            let idx = Tensor::from_iter(idx.iter().map(|&j| j as u32), dev)?;
            x.get(i)?.index_select(&idx, 0)
        })
        .collect::<Result<Vec<_>>>()?;
    Tensor::stack(&rows, 0)
}

/// `x` (B, L) with every row scaled to sum 1.
fn normalised(x: &Tensor) -> Result<Tensor> {
    x.broadcast_div(&x.sum_keepdim(1)?)
}

/// (B, Ls) 1.0 at real prompt tokens, 0.0 at the left padding.
fn prompt_mask(lens: &[usize], ls: usize, dev: &Device) -> Result<Tensor> {
    let data: Vec<f32> = lens
        .iter()
        .flat_map(|&n| (0..ls).map(move |j| if j >= ls - n { 1.0 } else { 0.0 }))
        .collect();
    Tensor::from_vec(data, (lens.len(), ls), dev)
}

/// Pruning needs AVA: it ranks the visual tokens by omega.
pub fn check_pruning(pruning: &Pruning, use_ava: bool) -> std::result::Result<(), ModelError> {
    if pruning.is_on() && !use_ava {
        return Err(ModelError::Unsupported(
            "token pruning ranks visual tokens by omega: this model has use_ava = false"
                .to_string(),
        ));
    }
    Ok(())
}

/// Number of visual tokens kept at `prune_ratio` by [`PruneRule::Avavla`].
pub fn kept_count(visual_tokens: usize, prune_ratio: f64) -> usize {
    (((1.0 - prune_ratio) * visual_tokens as f64).round() as usize).clamp(1, visual_tokens)
}

/// Number of visual tokens [`PruneRule::Released`] zeroes at `prune_ratio`: the release's
/// `int(N * (1 - kept))` with its kept fraction `kept = 1 - prune_ratio` (in floating
/// point, as it computes it).
pub fn released_pruned_count(visual_tokens: usize, prune_ratio: f64) -> usize {
    let kept = 1.0 - prune_ratio;
    ((visual_tokens as f64 * (1.0 - kept)) as usize).min(visual_tokens)
}

/// (B, 1) 1.0 for the items whose `r_prev` (B, L_A, d) is all zeros (the start state),
/// 0.0 for the others.
fn at_start_state(r_prev: &Tensor) -> Result<Tensor> {
    r_prev
        .abs()?
        .flatten_from(1)?
        .max_keepdim(1)?
        .eq(0f32)?
        .to_dtype(r_prev.dtype())
}

/// What AVA decides for a batch's visual tokens (all `None` and every token kept without
/// AVA).
struct ScoredTokens {
    /// (B, L_I) omega^t as the step reports it (1 at the items marked as start states).
    omega: Option<Tensor>,
    /// (B, L_I) the weights U of the LLM's attention ([`AvaModule::modulation`] of omega).
    modulation: Option<Tensor>,
    /// (B, L_I) the score head's enhance-minus-weaken logit.
    omega_logit: Option<Tensor>,
    /// The visual tokens that stay in the sequence, per item, ascending.
    kept: Vec<Vec<usize>>,
}

/// omega, the LLM's weights U and the visual tokens that stay in the sequence, per item,
/// at `opts`' pruning. Items marked in `start` (B, 1) get omega 1 (0 where the released
/// rule pruned), ranked by their scores all the same.
fn prune(
    ava: &AvaModule,
    out: &crate::ava::AvaOutput,
    start: Option<&Tensor>,
    opts: &ForwardOptions,
) -> Result<ScoredTokens> {
    let (b, l_i) = out.omega.dims2()?;
    // omega' = omega (1 - s) + s: 1 for a start-state item, omega for the others.
    let neutral = |w: &Tensor| -> Result<Tensor> {
        match start {
            Some(s) => w.broadcast_mul(&s.affine(-1.0, 1.0)?)?.broadcast_add(s),
            None => Ok(w.clone()),
        }
    };
    let pruning = opts.pruning;
    let kept = match pruning.rule() {
        _ if !pruning.is_on() => vec![(0..l_i).collect::<Vec<_>>(); b],
        PruneRule::Avavla => top_tokens(&out.omega, kept_count(l_i, pruning.ratio()))?,
        PruneRule::Released => {
            let keep = l_i - released_pruned_count(l_i, pruning.ratio());
            let survive: Vec<f32> = top_tokens(&out.unclamped, keep)?
                .iter()
                .flat_map(|kept| {
                    (0..l_i).map(|j| f32::from(u8::from(kept.binary_search(&j).is_ok())))
                })
                .collect();
            let survive = Tensor::from_vec(survive, (b, l_i), out.omega.device())?
                .to_dtype(out.omega.dtype())?;
            // Every token stays in the sequence; the pruned ones get weight 0.
            let unclamped = neutral(&out.unclamped)?;
            let zeroed = |w: &Tensor| ava.sink_clamp(&(w * &survive)?);
            return Ok(ScoredTokens {
                omega: Some(zeroed(&unclamped)?),
                modulation: Some(zeroed(&ava.modulation(&unclamped)?)?),
                omega_logit: Some(out.enhance_logit.clone()),
                kept: vec![(0..l_i).collect(); b],
            });
        }
    };
    let omega = neutral(&out.omega)?;
    Ok(ScoredTokens {
        modulation: Some(ava.modulation(&omega)?),
        omega: Some(omega),
        omega_logit: Some(out.enhance_logit.clone()),
        kept,
    })
}

/// The visual tokens (B, L_I, d) and their weights U (B, L_I) of `kept` alone, in order
/// (as they are when every token is kept).
fn kept_only(
    visual: Tensor,
    modulation: Option<Tensor>,
    kept: &[Vec<usize>],
) -> Result<(Tensor, Option<Tensor>)> {
    if kept[0].len() == visual.dim(1)? {
        return Ok((visual, modulation));
    }
    let gather = |x: &Tensor| gather_tokens(x, kept);
    Ok((
        gather(&visual)?,
        modulation.as_ref().map(gather).transpose()?,
    ))
}

/// The `keep` visual tokens of highest `scores` (B, L_I) per item (ties to the lower
/// index), in ascending index order.
fn top_tokens(scores: &Tensor, keep: usize) -> Result<Vec<Vec<usize>>> {
    let visual_tokens = scores.dim(1)?;
    if keep >= visual_tokens {
        return Ok(vec![(0..visual_tokens).collect(); scores.dim(0)?]);
    }
    scores
        .to_dtype(DType::F32)?
        .to_vec2::<f32>()?
        .into_iter()
        .map(|row| {
            let mut order: Vec<usize> = (0..visual_tokens).collect();
            order.sort_by(|&a, &b| row[b].total_cmp(&row[a]).then(a.cmp(&b)));
            let mut kept = order[..keep].to_vec();
            kept.sort_unstable();
            Ok(kept)
        })
        .collect()
}

/// Where each part of the LLM sequence lies, computed once per step and used by sequence
/// assembly, positions, the attention bias and the read-out:
/// `[BOS | visual (kept) | proprio | prompt (left-padded to the batch's longest) |
/// action placeholders | EOS]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SequenceLayout {
    /// Visual tokens in the sequence (after pruning).
    pub visual_tokens: usize,
    /// Prompt slots, padding included.
    pub prompt_tokens: usize,
    pub action_tokens: usize,
}

impl SequenceLayout {
    pub fn new(visual_tokens: usize, prompt_tokens: usize, action_tokens: usize) -> Self {
        SequenceLayout {
            visual_tokens,
            prompt_tokens,
            action_tokens,
        }
    }

    pub fn visual(&self) -> std::ops::Range<usize> {
        1..1 + self.visual_tokens
    }

    pub fn proprio(&self) -> usize {
        self.visual().end
    }

    pub fn prompt(&self) -> std::ops::Range<usize> {
        let start = self.proprio() + 1;
        start..start + self.prompt_tokens
    }

    /// The padding of an item whose prompt has `prompt_len` tokens (left-padded).
    pub fn padding(&self, prompt_len: usize) -> std::ops::Range<usize> {
        let start = self.prompt().start;
        start..start + self.prompt_tokens.saturating_sub(prompt_len)
    }

    pub fn placeholders(&self) -> std::ops::Range<usize> {
        let start = self.prompt().end;
        start..start + self.action_tokens
    }

    pub fn eos(&self) -> usize {
        self.placeholders().end
    }

    /// Tokens in the whole sequence.
    pub fn seq_len(&self) -> usize {
        self.eos() + 1
    }

    /// The rows the action head and B read: one to the left of each placeholder
    /// (OpenVLA-OFT's read-out).
    pub fn action_rows(&self) -> std::ops::Range<usize> {
        let p = self.placeholders();
        p.start - 1..p.end - 1
    }
}

/// Where the action read-out rows attend, without AVA's modulation: the padding mask only.
fn attention_probe(
    prompt_lens: &[usize],
    layout: &SequenceLayout,
    dtype: DType,
    dev: &Device,
) -> Result<AttentionProbe> {
    let bias = attention_bias(None, prompt_lens, layout, dev)?;
    let bias = bias.map(|b| b.to_dtype(dtype)).transpose()?;
    Ok(AttentionProbe {
        rows: layout.action_rows(),
        bias,
    })
}

/// RoPE positions (B, L): what each token would have in the unpadded, unpruned sequence
/// (`unpruned`: the layout with every visual token).
fn positions(
    kept: &[Vec<usize>],
    prompt_lens: &[usize],
    unpruned: &SequenceLayout,
    dev: &Device,
) -> Result<Tensor> {
    let mut data = Vec::new();
    for (kept, &n) in kept.iter().zip(prompt_lens) {
        data.push(0u32);
        data.extend(kept.iter().map(|&j| (unpruned.visual().start + j) as u32));
        let proprio = unpruned.proprio() as u32;
        data.push(proprio);
        data.extend(std::iter::repeat_n(0u32, unpruned.padding(n).len()));
        // Prompt, placeholders and EOS follow the proprio token contiguously.
        let start = proprio + 1;
        data.extend(start..start + (n + unpruned.action_tokens + 1) as u32);
    }
    let len = data.len() / kept.len();
    Tensor::from_vec(data, (kept.len(), len), dev)
}

/// The additive score bias (B, 1, L, L) shared by all LLM layers for `layout`, or `None`
/// when there is nothing to add (no AVA, no padding); in f32 whatever `kept_omega`'s
/// dtype (the caller converts it to the scores').
///
/// bias_ij = log U_ij + mask_j with U_ij = u_j for a visual key j != i and 1 otherwise
/// (the paper's diagonal rule: a token's weight on itself is never modulated), u the kept
/// tokens' `modulation` (omega_j, or [`AvaModule::modulation`]'s gated weights), and
/// mask_j = MASKED for padded keys.
pub fn attention_bias(
    modulation: Option<&Tensor>,
    prompt_lens: &[usize],
    layout: &SequenceLayout,
    dev: &Device,
) -> Result<Option<Tensor>> {
    let (b, seq_len) = (prompt_lens.len(), layout.seq_len());
    let padded = prompt_lens.iter().any(|&n| n < layout.prompt_tokens);
    if modulation.is_none() && !padded {
        return Ok(None);
    }
    let mut bias = Tensor::zeros((b, seq_len, seq_len), DType::F32, dev)?;
    if let Some(u) = modulation {
        // log u, floored so that u = 0 (allowed by some score configs) stays finite.
        let u = u.to_dtype(DType::F32)?;
        let log_w = u.clamp(1e-12f32, f32::MAX)?.log()?;
        let cols = Tensor::cat(
            &[
                &Tensor::zeros((b, layout.visual().start), DType::F32, dev)?,
                &log_w,
                &Tensor::zeros((b, seq_len - layout.visual().end), DType::F32, dev)?,
            ],
            1,
        )?;
        let off_diagonal = (Tensor::ones((seq_len, seq_len), DType::F32, dev)?
            - Tensor::eye(seq_len, DType::F32, dev)?)?;
        let off_diagonal = off_diagonal.broadcast_as((b, seq_len, seq_len))?;
        bias = ops::broadcast_mul(&off_diagonal, &cols.unsqueeze(1)?)?;
    }
    if padded {
        let mask: Vec<f32> = prompt_lens
            .iter()
            .flat_map(|&n| {
                let pad = layout.padding(n);
                (0..seq_len).map(move |j| if pad.contains(&j) { MASKED } else { 0.0 })
            })
            .collect();
        let mask = Tensor::from_vec(mask, (b, 1, seq_len), dev)?;
        bias = bias.broadcast_add(&mask)?;
    }
    Ok(Some(bias.unsqueeze(1)?.contiguous()?))
}
