//! The Llama / Qwen2 decoder stack run with BIDIRECTIONAL attention (OpenVLA-OFT parallel
//! decoding) and the Active Visual Attention modulation in every layer.
//!
//! The paper's modulation A_ij = exp(C_ij) U_ij / sum_l exp(C_il) U_il is computed as an
//! additive bias log U_ij on the raw scores before the softmax (identical maths, one
//! broadcast add); the bias is built once per step by `Vla` and shared by all layers.
//! Parameter names follow HF: `language_model.model.layers.N.self_attn.{q,k,v,o}_proj`,
//! `mlp.{gate,up,down}_proj`, `input_layernorm`, `post_attention_layernorm`, `norm`,
//! `embed_tokens`.

use std::ops::Range;

use candle_core::{Module, Result, Tensor};
use candle_nn::{Embedding, VarBuilder};

use crate::config::LlmConfig;
use crate::ops::{self, Linear, RmsNorm};

#[derive(Debug, Clone)]
struct DecoderLayer {
    qkv: ops::RotaryQkv,
    o_proj: Linear,
    gate_proj: Linear,
    up_proj: Linear,
    down_proj: Linear,
    input_layernorm: RmsNorm,
    post_attention_layernorm: RmsNorm,
}

impl DecoderLayer {
    fn new(vb: VarBuilder, cfg: &LlmConfig) -> Result<Self> {
        let (d, hd) = (cfg.hidden, cfg.head_dim());
        let att = vb.pp("self_attn");
        let mlp = vb.pp("mlp");
        Ok(Self {
            qkv: ops::RotaryQkv::new(&att, d, (cfg.heads, cfg.kv_heads, hd), cfg.qkv_bias)?,
            o_proj: Linear::new(att.pp("o_proj"), cfg.heads * hd, d, false)?,
            gate_proj: Linear::new(mlp.pp("gate_proj"), d, cfg.mlp_hidden, false)?,
            up_proj: Linear::new(mlp.pp("up_proj"), d, cfg.mlp_hidden, false)?,
            down_proj: Linear::new(mlp.pp("down_proj"), cfg.mlp_hidden, d, false)?,
            input_layernorm: RmsNorm::new(vb.pp("input_layernorm"), d, cfg.rms_eps)?,
            post_attention_layernorm: RmsNorm::new(
                vb.pp("post_attention_layernorm"),
                d,
                cfg.rms_eps,
            )?,
        })
    }

    /// `rows`: the sequence rows whose outputs are computed (queries, residual, MLP). Keys
    /// and values come from every row, so each computed row is what it is in a full pass.
    /// With `probe`, also returns [`AttentionProbe::read`] of this layer.
    fn forward(
        &self,
        x: &Tensor,
        rope: &(Tensor, Tensor),
        bias: Option<&Tensor>,
        rows: &Range<usize>,
        probe: Option<&AttentionProbe>,
    ) -> Result<(Tensor, Option<Tensor>)> {
        let h = self.input_layernorm.forward(x)?;
        let pick = |t: &Tensor, dim: usize| -> Result<Tensor> {
            if rows.len() == t.dim(dim)? {
                return Ok(t.clone());
            }
            t.narrow(dim, rows.start, rows.len())?.contiguous()
        };
        let q_rope = (pick(&rope.0, 1)?, pick(&rope.1, 1)?);
        let (q, k, v) = self.qkv.forward(&pick(&h, 1)?, &h, &q_rope, rope)?;
        let (heads, kv_heads) = self.qkv.heads();
        let n_rep = heads / kv_heads;
        let k = ops::repeat_kv(&k, n_rep)?;
        let v = ops::repeat_kv(&v, n_rep)?;
        let probed = probe.map(|p| p.read(&q, &k, rows)).transpose()?;
        let attn = ops::attention(&q, &k, &v, bias.map(|b| pick(b, 2)).transpose()?.as_ref())?;
        let x = (pick(x, 1)? + self.o_proj.forward(&ops::merge_heads(&attn)?)?)?;
        let h = self.post_attention_layernorm.forward(&x)?;
        let mlp = ops::swiglu(&self.gate_proj.forward(&h)?, &self.up_proj.forward(&h)?)?;
        Ok(((x + self.down_proj.forward(&mlp)?)?, probed))
    }
}

/// Where some query rows of the decoder put their attention: the softmax of their raw
/// scores with `bias` (for example the padding mask without AVA's modulation), outside
/// the autodiff graph. What a training loss that follows the LLM's own attention reads.
#[derive(Debug, Clone)]
pub struct AttentionProbe {
    /// The query rows, inside every layer's computed rows.
    pub rows: Range<usize>,
    /// (B, 1, L, L) additive score bias, or none.
    pub bias: Option<Tensor>,
}

impl AttentionProbe {
    /// (B, L) the probe rows' attention over the keys, averaged over heads and rows, from
    /// one layer's `q` (B, H, rows, hd) at the sequence rows `computed` and `k` (B, H, L, hd).
    fn read(&self, q: &Tensor, k: &Tensor, computed: &Range<usize>) -> Result<Tensor> {
        let q = q
            .narrow(2, self.rows.start - computed.start, self.rows.len())?
            .detach()
            .contiguous()?;
        let k = k.detach();
        let scale = 1.0 / (q.dim(3)? as f64).sqrt();
        let mut scores = (ops::product(&q, &k.t()?.contiguous()?)? * scale)?;
        if let Some(b) = &self.bias {
            let b = b.narrow(2, self.rows.start, self.rows.len())?;
            scores = scores.broadcast_add(&b)?;
        }
        candle_nn::ops::softmax_last_dim(&scores)?.mean(2)?.mean(1)
    }
}

/// Output of the decoder at the rows read: final hidden states (after the final norm) and
/// the raw output of one intermediate layer (the recurrent state's source).
pub struct LlmOutput {
    pub last: Tensor,
    pub tapped: Tensor,
    /// (B, L) the [`AttentionProbe`]'s reading averaged over the layers, when asked.
    pub attention: Option<Tensor>,
}

#[derive(Debug, Clone)]
pub struct Llm {
    embed_tokens: Embedding,
    layers: Vec<DecoderLayer>,
    norm: RmsNorm,
    cfg: LlmConfig,
}

impl Llm {
    /// `vb` points at `language_model`.
    pub fn new(vb: VarBuilder, cfg: &LlmConfig) -> Result<Self> {
        let m = vb.pp("model");
        let table = m.pp("embed_tokens").get_with_hints(
            (cfg.vocab_size, cfg.hidden),
            "weight",
            ops::EMBEDDING_INIT,
        )?;
        let layers = (0..cfg.layers)
            .map(|i| DecoderLayer::new(m.pp(format!("layers.{i}")), cfg))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            embed_tokens: Embedding::new(table, cfg.hidden),
            layers,
            norm: RmsNorm::new(m.pp("norm"), cfg.hidden, cfg.rms_eps)?,
            cfg: cfg.clone(),
        })
    }

    pub fn embed(&self, ids: &Tensor) -> Result<Tensor> {
        self.embed_tokens.forward(ids)
    }

    /// `x`: (B, L, d) input embeddings; `positions`: (B, L) u32 RoPE positions;
    /// `bias`: optional (B, 1, L, L) additive score bias (padding mask + log U).
    /// `tap_layer`: index of the layer whose raw output is returned as `tapped`.
    /// `read`: the rows of both outputs. Only the last layer's output rows can be skipped
    /// (every earlier row is a key of a later layer), so it computes just these: reading
    /// the 56 action rows of 207 takes the `small` preset's step (`avavla bench`) from
    /// 7.47 to 6.80 GFLOP. `probe`: rows inside `read` whose attention is returned.
    pub fn forward(
        &self,
        x: &Tensor,
        positions: &Tensor,
        bias: Option<&Tensor>,
        tap_layer: usize,
        read: Range<usize>,
        probe: Option<&AttentionProbe>,
    ) -> Result<LlmOutput> {
        let (hd, theta) = (self.cfg.head_dim(), self.cfg.rope_theta);
        let rope = ops::rope_tables(positions, hd, theta, x.dtype())?;
        let (all, last) = (0..x.dim(1)?, self.layers.len().saturating_sub(1));
        let mut x = x.clone();
        let mut tapped = None;
        let mut attention: Option<Tensor> = None;
        for (i, layer) in self.layers.iter().enumerate() {
            let rows = if i == last { &read } else { &all };
            let (out, probed) = layer.forward(&x, &rope, bias, rows, probe)?;
            x = out;
            if let Some(p) = probed {
                attention = Some(match attention {
                    Some(sum) => (sum + p)?,
                    None => p,
                });
            }
            if i == tap_layer {
                tapped = Some(x.narrow(1, read.start - rows.start, read.len())?);
            }
        }
        let tapped = tapped.ok_or_else(|| {
            candle_core::Error::Msg(format!(
                "tap layer {tap_layer} out of range for {} layers",
                self.layers.len()
            ))
        })?;
        let layers = self.layers.len() as f64;
        Ok(LlmOutput {
            last: self.norm.forward(&x)?,
            tapped,
            attention: attention.map(|a| a / layers).transpose()?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// The probe's reading against a naive loop over softmax(q k^T / sqrt(d) + bias),
    /// averaged over heads and the probed rows.
    #[test]
    fn attention_probe_reads_the_mean_softmax_of_its_rows() {
        let dev = Device::Cpu;
        let (b, h, l, hd) = (2, 3, 7, 4);
        let q = Tensor::randn(0f32, 1.0, (b, h, l, hd), &dev).unwrap();
        let k = Tensor::randn(0f32, 1.0, (b, h, l, hd), &dev).unwrap();
        let bias = Tensor::randn(0f32, 1.0, (b, 1, l, l), &dev).unwrap();
        let rows = 3..6;
        let probe = AttentionProbe {
            rows: rows.clone(),
            bias: Some(bias.clone()),
        };
        // The layer computed the sequence rows 1..l, so its q holds those.
        let got = probe
            .read(&q.narrow(2, 1, l - 1).unwrap(), &k, &(1..l))
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        let q = q.flatten(0, 1).unwrap().to_vec3::<f32>().unwrap();
        let k = k.flatten(0, 1).unwrap().to_vec3::<f32>().unwrap();
        let bias = bias.squeeze(1).unwrap().to_vec3::<f32>().unwrap();
        for item in 0..b {
            let mut want = vec![0f64; l];
            for head in 0..h {
                let (q, k) = (&q[item * h + head], &k[item * h + head]);
                for i in rows.clone() {
                    let scores: Vec<f64> = (0..l)
                        .map(|j| {
                            let dot: f64 = (0..hd).map(|c| (q[i][c] * k[j][c]) as f64).sum();
                            dot / (hd as f64).sqrt() + bias[item][i][j] as f64
                        })
                        .collect();
                    let max = scores.iter().cloned().fold(f64::MIN, f64::max);
                    let z: f64 = scores.iter().map(|s| (s - max).exp()).sum();
                    for j in 0..l {
                        want[j] += (scores[j] - max).exp() / z / (h * rows.len()) as f64;
                    }
                }
            }
            for j in 0..l {
                let d = (got[item][j] as f64 - want[j]).abs();
                assert!(
                    d < 1e-5,
                    "item {item}, key {j}: {} vs {}",
                    got[item][j],
                    want[j]
                );
            }
        }
    }
}
