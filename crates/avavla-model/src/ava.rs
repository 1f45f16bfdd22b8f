//! The Active Visual Attention module V(x^t, r^{t-1}) (paper section 3.3) in the layout of the
//! released AVA-VLA code (`AttentionWeightGenerator` of `prismatic/models/attn_weight_generator.py`):
//! it scores every visual token from the current image features, the instruction and the
//! recurrent state, and returns the soft weights omega^t that the LLM uses to modulate
//! attention. Parameter names are the release's (`image2embed.0`, `block.inject_action.cross_attn.q_proj`,
//! `head.proj`, ...), so its `vision_attn_weight_generator--{step}_checkpoint.pt` loads as it is;
//! only B, the release's `action2embed_input`, lives outside (`Vla`'s recurrent-state MLP).
//!
//! Pipeline, all at width d' < d:
//! 1. z̄_I = image2embed(z_I) + 2-D sin-cos positions; z̄_S = text2embed(z_S) over the
//!    language tokens (BOS, prompt, EOS); r̂ = action2embed(r^{t-1}).
//! 2. FiLM from the mean language token: ẑ_I = z̄_I * (1 + F_γ) + F_β.
//! 3. Cross-attention, queries LN(ẑ_I) at rotary positions 0..L_I-1, keys/values LN(r̂) at
//!    L_I + offset .. L_I + offset + L_A - 1, residual.
//! 4. Self-attention, queries LN(step 3), keys/values LN(z̄_I) (rotary positions 0..L_I-1
//!    with two or more cameras, none with one), residual.
//! 5. FFN (LayerNorm, d' -> 2d' -> d', SiLU), residual.
//! 6. rho^t = softmax(W(LN(O^t)) / tau) in R^{L_I x 2};
//!    omega^t = bias + rho_0 * s_pos + rho_1 * s_neg (= rho^t . gamma for bias 0), then the
//!    sink tokens are clamped to omega >= 1.
//!
//! With `ava.gate` (a departure from the release) the LLM's attention uses
//! U = 1 + tanh(a) (omega - 1) instead of omega, a learned scalar a starting at 0.

use candle_core::{DType, Device, Module, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};

use crate::config::{AvaConfig, VlaConfig};
use crate::ops::{self, LayerNorm, Linear, SiluMlp};

/// LayerNorm epsilon inside the block (the release's `DEFAULT_NORM_LAYER`).
const BLOCK_LN_EPS: f64 = 1e-6;
/// The score head's LayerNorm is a plain `nn.LayerNorm`.
const HEAD_LN_EPS: f64 = 1e-5;

/// The release's rotary embedding, per position table `(cos, sin)` (L, head_dim): element
/// c of a position p turns by angle p * inv_freq[c mod head_dim/2], and each even/odd pair
/// (2j, 2j+1) is rotated as `x * cos + pair_turn(x) * sin`. (The release's tables are
/// `cat([freqs, freqs])` read at even and odd indices, so the two elements of a pair use
/// different frequencies: not a textbook rotation, reproduced as released.)
#[derive(Debug, Clone)]
struct Rope {
    cos: Tensor,
    sin: Tensor,
}

/// The rotary angle of channel `c` at position `p`, in f32 as the release computes it
/// (`inv_freq = 1 / theta ** (arange(0, head_dim, 2) / head_dim)`, `outer(t, inv_freq)`, in
/// torch's default f32): at the positions the release reaches (up to 1,151) an f64 angle
/// rounded once would differ from its tables by up to 6e-5.
pub fn release_rope_angle(p: usize, c: usize, head_dim: usize, theta: f64) -> f32 {
    let exponent = (2 * (c % (head_dim / 2))) as f32 / head_dim as f32;
    let inv_freq = 1.0f32 / (theta as f32).powf(exponent);
    p as f32 * inv_freq
}

impl Rope {
    /// The tables in f32, stored in `dtype` (the module's parameters').
    fn new(
        start: usize,
        len: usize,
        head_dim: usize,
        theta: f64,
        dtype: DType,
        dev: &Device,
    ) -> Result<Self> {
        let angles: Vec<f32> = (start..start + len)
            .flat_map(|p| (0..head_dim).map(move |c| release_rope_angle(p, c, head_dim, theta)))
            .collect();
        let angles = Tensor::from_vec(angles, (len, head_dim), dev)?;
        Ok(Self {
            cos: angles.cos()?.to_dtype(dtype)?,
            sin: angles.sin()?.to_dtype(dtype)?,
        })
    }

    /// `x`: (B, H, L, head_dim).
    fn apply(&self, x: &Tensor) -> Result<Tensor> {
        let (b, h, l, hd) = x.dims4()?;
        let pairs = x.reshape((b, h, l, hd / 2, 2))?;
        let even = pairs.narrow(4, 0, 1)?;
        let odd = pairs.narrow(4, 1, 1)?;
        let turned = Tensor::cat(&[&odd.neg()?, &even], 4)?.reshape((b, h, l, hd))?;
        ops::broadcast_add(
            &ops::broadcast_mul(x, &self.cos)?,
            &ops::broadcast_mul(&turned, &self.sin)?,
        )
    }
}

/// The release's `MultiheadAttention`: q/k/v/out projections with bias, heads of d'/heads.
#[derive(Debug, Clone)]
struct Attention {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    out_proj: Linear,
    heads: usize,
}

impl Attention {
    fn new(vb: VarBuilder, dim: usize, heads: usize) -> Result<Self> {
        let linear = |name: &str| Linear::new(vb.pp(name), dim, dim, true);
        Ok(Self {
            q_proj: linear("q_proj")?,
            k_proj: linear("k_proj")?,
            v_proj: linear("v_proj")?,
            out_proj: linear("out_proj")?,
            heads,
        })
    }

    fn forward(
        &self,
        query: &Tensor,
        context: &Tensor,
        rope: Option<(&Rope, &Rope)>,
    ) -> Result<Tensor> {
        let split = |l: &Linear, x: &Tensor| ops::split_heads(&l.forward(x)?, self.heads);
        let mut q = split(&self.q_proj, query)?;
        let mut k = split(&self.k_proj, context)?;
        let v = split(&self.v_proj, context)?;
        if let Some((q_rope, k_rope)) = rope {
            q = q_rope.apply(&q)?;
            k = k_rope.apply(&k)?;
        }
        let out = ops::attention(&q, &k, &v, None)?;
        self.out_proj.forward(&ops::merge_heads(&out)?)
    }
}

/// A pre-LayerNorm attention sub-block: `query + attn(LN_q(query), LN_kv(context))`; the
/// release names the norms `pre_norm` and `pre_action_norm` / `pre_ori_norm`.
#[derive(Debug, Clone)]
struct NormedAttention {
    pre_norm: LayerNorm,
    context_norm: LayerNorm,
    attn: Attention,
}

impl NormedAttention {
    fn new(vb: VarBuilder, names: (&str, &str), dim: usize, heads: usize) -> Result<Self> {
        Ok(Self {
            pre_norm: LayerNorm::new(vb.pp("pre_norm"), dim, BLOCK_LN_EPS)?,
            context_norm: LayerNorm::new(vb.pp(names.0), dim, BLOCK_LN_EPS)?,
            attn: Attention::new(vb.pp(names.1), dim, heads)?,
        })
    }

    fn forward(
        &self,
        query: &Tensor,
        context: &Tensor,
        rope: Option<(&Rope, &Rope)>,
    ) -> Result<Tensor> {
        let q = self.pre_norm.forward(query)?;
        let kv = self.context_norm.forward(context)?;
        query + self.attn.forward(&q, &kv, rope)?
    }
}

/// What V returns for a batch.
pub struct AvaOutput {
    /// omega^t: (B, L_I) soft weights of the visual tokens.
    pub omega: Tensor,
    /// (B, L_I) omega before the sink clamp (what the release's pruning ranks).
    pub unclamped: Tensor,
    /// (B, L_I) the score head's enhance-minus-weaken logit, before the temperature:
    /// rho_0 = sigmoid(logit / tau). A loss on omega's ranking reads it.
    pub enhance_logit: Tensor,
}

#[derive(Debug, Clone)]
pub struct AvaModule {
    image2embed: SiluMlp,
    text2embed: SiluMlp,
    action2embed: SiluMlp,
    /// FiLM MLP d' -> 4d' -> 2d' (scale, shift): `block.inject_text.proj`.
    inject_text: SiluMlp,
    inject_action: NormedAttention,
    self_attn: NormedAttention,
    ffn_norm: LayerNorm,
    ffn: SiluMlp,
    head_norm: LayerNorm,
    head_proj: Linear,
    /// (L_I, d') fixed 2-D sin-cos position embedding, repeated per camera.
    pos_embed: Tensor,
    /// Rotary tables of the image tokens and of the state tokens (cross-attention keys).
    image_rope: Rope,
    state_rope: Rope,
    /// (L_I,) 1.0 at sink tokens, 0.0 elsewhere.
    sink_mask: Tensor,
    /// (1,) the gate's parameter a, with `ava.gate`.
    gate: Option<Tensor>,
    cfg: AvaConfig,
    cameras: usize,
}

impl AvaModule {
    /// `vb` points at `ava`.
    pub fn new(vb: VarBuilder, cfg: &VlaConfig) -> Result<Self> {
        let a = &cfg.ava;
        let (d, dp, l_i) = (cfg.llm.hidden, a.dim, cfg.visual_tokens());
        let dev = vb.device().clone();
        let mut sink = vec![0f32; l_i];
        for &i in &a.sink_tokens {
            sink[i] = 1.0;
        }
        let block = vb.pp("block");
        let dtype = vb.dtype();
        let rope = |start, len| Rope::new(start, len, dp / a.heads, a.rope_theta, dtype, &dev);
        Ok(Self {
            image2embed: SiluMlp::new(vb.pp("image2embed"), (d, a.encoder_hidden, dp), false)?,
            text2embed: SiluMlp::new(vb.pp("text2embed"), (d, a.encoder_hidden, dp), true)?,
            action2embed: SiluMlp::new(vb.pp("action2embed"), (d, a.encoder_hidden, dp), true)?,
            inject_text: SiluMlp::new(block.pp("inject_text.proj"), (dp, 4 * dp, 2 * dp), false)?,
            inject_action: NormedAttention::new(
                block.pp("inject_action"),
                ("pre_action_norm", "cross_attn"),
                dp,
                a.heads,
            )?,
            self_attn: NormedAttention::new(
                block.pp("self_attn"),
                ("pre_ori_norm", "self_attn"),
                dp,
                a.heads,
            )?,
            ffn_norm: LayerNorm::new(block.pp("ffn.pre_norm"), dp, BLOCK_LN_EPS)?,
            ffn: SiluMlp::new(block.pp("ffn.proj"), (dp, 2 * dp, dp), false)?,
            head_norm: LayerNorm::new(vb.pp("head.pre_norm"), dp, HEAD_LN_EPS)?,
            head_proj: Linear::new(vb.pp("head.proj"), dp, 2, false)?,
            pos_embed: sincos_2d(cfg.grid(), cfg.cameras.len(), dp, SinCos::Interleaved, &dev)?
                .to_dtype(dtype)?,
            image_rope: rope(0, l_i)?,
            state_rope: rope(l_i + a.key_position_offset, cfg.action_tokens())?,
            sink_mask: Tensor::from_vec(sink, l_i, &dev)?.to_dtype(dtype)?,
            gate: a
                .gate
                .then(|| vb.get_with_hints(1, "gate", Init::Const(0.0)))
                .transpose()?,
            cfg: a.clone(),
            cameras: cfg.cameras.len(),
        })
    }

    /// `visual`: (B, L_I, d) projected patch tokens z_I^t; `language`: (B, Lt, d) the
    /// input embeddings of the language tokens (BOS, prompt, EOS) with `language_mask`
    /// (B, Lt) 1.0 for real tokens and 0.0 for padding; `r_prev`: (B, L_A, d) recurrent
    /// state r^{t-1}; `tau`: softmax temperature.
    pub fn forward(
        &self,
        visual: &Tensor,
        language: &Tensor,
        language_mask: &Tensor,
        r_prev: &Tensor,
        tau: f64,
    ) -> Result<AvaOutput> {
        let z_img = ops::broadcast_add(
            &self.image2embed.forward(visual)?,
            &self.pos_embed.unsqueeze(0)?,
        )?;
        let x = self.film(&z_img, language, language_mask)?;
        let r_encoded = self.action2embed.forward(r_prev)?;
        let x = self.inject_action.forward(
            &x,
            &r_encoded,
            Some((&self.image_rope, &self.state_rope)),
        )?;
        let self_rope = (self.cameras > 1).then_some((&self.image_rope, &self.image_rope));
        let x = self.self_attn.forward(&x, &z_img, self_rope)?;
        let x = (&x + self.ffn.forward(&self.ffn_norm.forward(&x)?)?)?;
        let logits = self.head_proj.forward(&self.head_norm.forward(&x)?)?;
        let enhance_logit = (logits.narrow(D::Minus1, 0, 1)? - logits.narrow(D::Minus1, 1, 1)?)?
            .squeeze(D::Minus1)?;
        let unclamped = self.omega(&logits, tau)?;
        Ok(AvaOutput {
            omega: self.sink_clamp(&unclamped)?,
            unclamped,
            enhance_logit,
        })
    }

    /// FiLM of the image tokens by the mean encoded language token (real tokens only).
    fn film(&self, z_img: &Tensor, language: &Tensor, mask: &Tensor) -> Result<Tensor> {
        let z_txt = self.text2embed.forward(language)?;
        let mask = mask.unsqueeze(2)?;
        let txt_mean = z_txt
            .broadcast_mul(&mask)?
            .sum(1)?
            .broadcast_div(&mask.sum(1)?)?;
        let film = self.inject_text.forward(&txt_mean)?;
        let dp = self.cfg.dim;
        let scale = film.narrow(D::Minus1, 0, dp)?.unsqueeze(1)?;
        let shift = film.narrow(D::Minus1, dp, dp)?.unsqueeze(1)?;
        ops::broadcast_add(&ops::broadcast_mul(z_img, &(scale + 1.0)?)?, &shift)
    }

    /// The score head's softmax: logits (B, L_I, 2) -> omega (B, L_I) before the sink clamp.
    fn omega(&self, logits: &Tensor, tau: f64) -> Result<Tensor> {
        let rho = ops::softmax_last_dim(&(logits / tau)?)?;
        let rho_pos = rho.narrow(D::Minus1, 0, 1)?.squeeze(D::Minus1)?;
        let rho_neg = rho.narrow(D::Minus1, 1, 1)?.squeeze(D::Minus1)?;
        let a = &self.cfg;
        ((rho_pos * a.s_pos)? + (rho_neg * a.s_neg)?)? + a.bias
    }

    /// The weights U the LLM's attention uses for omega (B, L_I): omega itself, or with
    /// the gate 1 + tanh(a) (omega - 1) (1 everywhere while a = 0).
    pub fn modulation(&self, omega: &Tensor) -> Result<Tensor> {
        match &self.gate {
            Some(a) => (omega - 1.0)?.broadcast_mul(&a.tanh()?)? + 1.0,
            None => Ok(omega.clone()),
        }
    }

    /// The sink clamp: omega (B, L_I) with the sink tokens lifted to at least 1.
    pub fn sink_clamp(&self, omega: &Tensor) -> Result<Tensor> {
        // Sink clamp omega >= 1 as the release writes it, a straight-through lift:
        // omega + m * stopgrad(relu(1 - omega)), whose gradient is that of omega.
        let lift = omega
            .affine(-1.0, 1.0)?
            .relu()?
            .detach()
            .broadcast_mul(&self.sink_mask)?;
        omega + lift
    }
}

/// How a 1-D sin-cos embedding lays out its `dim` channels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SinCos {
    /// `[sin | cos]` halves, channel k of each half at frequency k / (dim / 2) (MAE-style;
    /// the ViTs' initial `pos_embed`).
    Halves,
    /// sin at even channels, cos at odd, pair k at frequency 2k / dim (the AVA release's
    /// `get_1d_position_embedding`).
    Interleaved,
}

/// 2-D sin-cos position embedding: for the patch at (row, col) of every camera image,
/// sincos_1d(row) + sincos_1d(col), each `dim` wide, rows in camera then row-major order.
pub fn sincos_2d(
    grid: usize,
    cameras: usize,
    dim: usize,
    layout: SinCos,
    dev: &Device,
) -> Result<Tensor> {
    let half = dim / 2;
    let value = |pos: usize, c: usize| -> f64 {
        let (k, sin) = match layout {
            SinCos::Halves => (c % half, c < half),
            SinCos::Interleaved => (c / 2, c.is_multiple_of(2)),
        };
        let angle = pos as f64 / 10000f64.powf(k as f64 / half as f64);
        if sin {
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
