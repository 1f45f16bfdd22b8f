//! The Active Visual Attention module V(x^t, r^{t-1}) (paper section 3.3, block order of the
//! released inference code): it scores every visual token from the current image features,
//! the instruction and the recurrent state, and returns the soft weights omega^t that the
//! LLM uses to modulate attention.
//!
//! Pipeline, all at width d' < d:
//! 1. z̄_I = image_encoder(z_I) + 2-D sin-cos positions; z̄_S = text_encoder(z_S);
//!    r̂ = state_encoder(r^{t-1}).
//! 2. FiLM from the mean instruction token: ẑ_I = z̄_I * (1 + F_γ) + F_β.
//! 3. Cross-attention, queries ẑ_I (rotary positions 0..L_I-1), keys/values r̂ (positions
//!    L_I..L_I+L_A-1), pre-LayerNorm, residual.
//! 4. Self-attention, queries = step-3 tokens, keys/values = z̄_I, residual.
//! 5. FFN (LayerNorm, d' -> 2d' -> d', GELU), residual.
//! 6. rho^t = softmax(W(LN(O^t)) / tau) in R^{L_I x 2};
//!    omega^t = bias + rho_0 * s_pos + rho_1 * s_neg (= rho^t . gamma for bias 0), then the
//!    sink tokens are clamped to omega >= 1.

use candle_core::{Device, Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use crate::config::{AvaConfig, VlaConfig};
use crate::ops::{self, Activation, LayerNorm, Linear, SiluMlp};

const LN_EPS: f64 = 1e-6;

/// Pre-LayerNorm multi-head attention with rotary positions on queries and keys.
#[derive(Debug, Clone)]
struct RotaryAttention {
    norm_q: LayerNorm,
    norm_kv: LayerNorm,
    qkv: ops::RotaryQkv,
    o_proj: Linear,
}

impl RotaryAttention {
    fn new(vb: VarBuilder, dim: usize, heads: usize) -> Result<Self> {
        Ok(Self {
            norm_q: LayerNorm::new(vb.pp("norm_q"), dim, LN_EPS)?,
            norm_kv: LayerNorm::new(vb.pp("norm_kv"), dim, LN_EPS)?,
            qkv: ops::RotaryQkv::new(&vb, dim, (heads, heads, dim / heads), true)?,
            o_proj: Linear::new(vb.pp("o_proj"), dim, dim, true)?,
        })
    }

    /// Returns `query + attention(query, context)`.
    fn forward(
        &self,
        query: &Tensor,
        context: &Tensor,
        q_rope: &(Tensor, Tensor),
        k_rope: &(Tensor, Tensor),
    ) -> Result<Tensor> {
        let q_in = self.norm_q.forward(query)?;
        let kv_in = self.norm_kv.forward(context)?;
        let (q, k, v) = self.qkv.forward(&q_in, &kv_in, q_rope, k_rope)?;
        let out = ops::attention(&q, &k, &v, None)?;
        query + self.o_proj.forward(&ops::merge_heads(&out)?)?
    }
}

/// What V returns for a batch.
pub struct AvaOutput {
    /// omega^t: (B, L_I) soft weights of the visual tokens.
    pub omega: Tensor,
}

#[derive(Debug, Clone)]
pub struct AvaModule {
    image_encoder: SiluMlp,
    text_encoder: SiluMlp,
    state_encoder: SiluMlp,
    film_in: Linear,
    film_out: Linear,
    cross_attn: RotaryAttention,
    self_attn: RotaryAttention,
    ffn_norm: LayerNorm,
    ffn_fc1: Linear,
    ffn_fc2: Linear,
    score_norm: LayerNorm,
    score_proj: Linear,
    /// (L_I, d') fixed 2-D sin-cos position embedding, repeated per camera.
    pos_embed: Tensor,
    /// (L_I,) 1.0 at sink tokens, 0.0 elsewhere.
    sink_mask: Tensor,
    cfg: AvaConfig,
    visual_tokens: usize,
    action_tokens: usize,
}

impl AvaModule {
    /// `vb` points at `ava`.
    pub fn new(vb: VarBuilder, cfg: &VlaConfig) -> Result<Self> {
        let a = &cfg.ava;
        let (d, dp) = (cfg.llm.hidden, a.dim);
        let dev = vb.device().clone();
        let mut sink = vec![0f32; cfg.visual_tokens()];
        for &i in &a.sink_tokens {
            sink[i] = 1.0;
        }
        Ok(Self {
            image_encoder: SiluMlp::new(vb.pp("image_encoder"), (d, a.encoder_hidden, dp), false)?,
            text_encoder: SiluMlp::new(vb.pp("text_encoder"), (d, a.encoder_hidden, dp), true)?,
            state_encoder: SiluMlp::new(vb.pp("state_encoder"), (d, a.encoder_hidden, dp), true)?,
            film_in: Linear::new(vb.pp("film.0"), dp, 4 * dp, true)?,
            film_out: Linear::new(vb.pp("film.2"), 4 * dp, 2 * dp, true)?,
            cross_attn: RotaryAttention::new(vb.pp("cross_attn"), dp, a.heads)?,
            self_attn: RotaryAttention::new(vb.pp("self_attn"), dp, a.heads)?,
            ffn_norm: LayerNorm::new(vb.pp("ffn.norm"), dp, LN_EPS)?,
            ffn_fc1: Linear::new(vb.pp("ffn.fc1"), dp, 2 * dp, true)?,
            ffn_fc2: Linear::new(vb.pp("ffn.fc2"), 2 * dp, dp, true)?,
            score_norm: LayerNorm::new(vb.pp("score_head.norm"), dp, LN_EPS)?,
            score_proj: Linear::new(vb.pp("score_head.proj"), dp, 2, false)?,
            pos_embed: sincos_2d(cfg.grid(), cfg.cameras.len(), dp, &dev)?,
            sink_mask: Tensor::from_vec(sink, cfg.visual_tokens(), &dev)?,
            cfg: a.clone(),
            visual_tokens: cfg.visual_tokens(),
            action_tokens: cfg.action_tokens(),
        })
    }

    /// `visual`: (B, L_I, d) projected patch tokens z_I^t; `text`: (B, Ls, d) instruction
    /// token embeddings with `text_mask` (B, Ls) 1.0 for real tokens and 0.0 for padding;
    /// `r_prev`: (B, L_A, d) recurrent state r^{t-1}; `tau`: softmax temperature.
    pub fn forward(
        &self,
        visual: &Tensor,
        text: &Tensor,
        text_mask: &Tensor,
        r_prev: &Tensor,
        tau: f64,
    ) -> Result<AvaOutput> {
        let b = visual.dim(0)?;
        let dev = visual.device();
        let z_img = ops::broadcast_add(
            &self.image_encoder.forward(visual)?,
            &self.pos_embed.unsqueeze(0)?,
        )?;
        // Mean of the encoded instruction over its real tokens.
        let z_txt = self.text_encoder.forward(text)?;
        let mask = text_mask.unsqueeze(2)?;
        let txt_mean = z_txt
            .broadcast_mul(&mask)?
            .sum(1)?
            .broadcast_div(&mask.sum(1)?)?;
        let film = self.film_out.forward(&ops::activation(
            &self.film_in.forward(&txt_mean)?,
            Activation::Silu,
        )?)?;
        let dp = self.cfg.dim;
        let film_scale = film.narrow(D::Minus1, 0, dp)?.unsqueeze(1)?;
        let film_shift = film.narrow(D::Minus1, dp, dp)?.unsqueeze(1)?;
        let x = ops::broadcast_add(
            &ops::broadcast_mul(&z_img, &(film_scale + 1.0)?)?,
            &film_shift,
        )?;
        let r_encoded = self.state_encoder.forward(r_prev)?;

        let head_dim = dp / self.cfg.heads;
        let rope = |start: usize, len: usize| -> Result<(Tensor, Tensor)> {
            let pos = Tensor::arange(start as u32, (start + len) as u32, dev)?
                .unsqueeze(0)?
                .broadcast_as((b, len))?
                .contiguous()?;
            ops::rope_tables(&pos, head_dim, self.cfg.rope_theta)
        };
        let img_rope = rope(0, self.visual_tokens)?;
        let state_rope = rope(self.visual_tokens, self.action_tokens)?;
        let x = self
            .cross_attn
            .forward(&x, &r_encoded, &img_rope, &state_rope)?;
        let x = self.self_attn.forward(&x, &z_img, &img_rope, &img_rope)?;
        let h = ops::activation(
            &self.ffn_fc1.forward(&self.ffn_norm.forward(&x)?)?,
            Activation::GeluErf,
        )?;
        let x = (x + self.ffn_fc2.forward(&h)?)?;
        let logits = self.score_proj.forward(&self.score_norm.forward(&x)?)?;
        let rho = ops::softmax_last_dim(&(logits / tau)?)?;
        let rho_pos = rho.narrow(D::Minus1, 0, 1)?.squeeze(D::Minus1)?;
        let rho_neg = rho.narrow(D::Minus1, 1, 1)?.squeeze(D::Minus1)?;
        let omega = (((rho_pos * self.cfg.s_pos)? + (rho_neg * self.cfg.s_neg)?)? + self.cfg.bias)?;
        // Sink clamp omega >= 1 written as omega + m * relu(1 - omega): differentiable.
        let lift = omega
            .affine(-1.0, 1.0)?
            .relu()?
            .broadcast_mul(&self.sink_mask)?;
        Ok(AvaOutput {
            omega: (omega + lift)?,
        })
    }
}

/// 2-D sin-cos position embedding: for the patch at (row, col) of every camera image,
/// sincos_1d(row) + sincos_1d(col), each `dim` wide ([sin | cos] halves).
pub fn sincos_2d(grid: usize, cameras: usize, dim: usize, dev: &Device) -> Result<Tensor> {
    let half = dim / 2;
    let value = |pos: usize, c: usize| -> f64 {
        let k = c % half;
        let angle = pos as f64 / 10000f64.powf(k as f64 / half as f64);
        if c < half {
            angle.sin()
        } else {
            angle.cos()
        }
    };
    let mut data = Vec::with_capacity(cameras * grid * grid * dim);
    for _ in 0..cameras {
        for row in 0..grid {
            for col in 0..grid {
                data.extend((0..dim).map(|c| (value(row, c) + value(col, c)) as f32));
            }
        }
    }
    Tensor::from_vec(data, (cameras * grid * grid, dim), dev)
}
