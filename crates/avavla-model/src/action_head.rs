//! OpenVLA-OFT's L1-regression action head, an MLPResNet (`action_head.model.*`):
//! LN(D*d) -> fc1 -> ReLU -> blocks of [LN -> Linear -> ReLU] with residuals -> LN -> fc2.
//! It reads the final hidden states at the L_A = L_c * D positions one to the left of
//! the action placeholders, regrouped per chunk step as (B, L_c, D * d), and outputs the
//! normalised chunk (B, L_c, D).

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::config::VlaConfig;
use crate::ops::{LayerNorm, Linear};

const LN_EPS: f64 = 1e-5;

#[derive(Debug, Clone)]
struct ResBlock {
    norm: LayerNorm,
    fc: Linear,
}

#[derive(Debug, Clone)]
pub struct ActionHead {
    layer_norm1: LayerNorm,
    fc1: Linear,
    blocks: Vec<ResBlock>,
    layer_norm2: LayerNorm,
    fc2: Linear,
    chunk_len: usize,
    action_dim: usize,
}

impl ActionHead {
    pub fn new(vb: VarBuilder, cfg: &VlaConfig) -> Result<Self> {
        let m = vb.pp("model");
        let input = cfg.action_dim * cfg.llm.hidden;
        let hidden = cfg.action_head.hidden;
        let blocks = (0..cfg.action_head.blocks)
            .map(|i| {
                let b = m.pp(format!("mlp_resnet_blocks.{i}.ffn"));
                Ok(ResBlock {
                    norm: LayerNorm::new(b.pp("0"), hidden, LN_EPS)?,
                    fc: Linear::new(b.pp("1"), hidden, hidden, true)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            layer_norm1: LayerNorm::new(m.pp("layer_norm1"), input, LN_EPS)?,
            fc1: Linear::new(m.pp("fc1"), input, hidden, true)?,
            blocks,
            layer_norm2: LayerNorm::new(m.pp("layer_norm2"), hidden, LN_EPS)?,
            fc2: Linear::new(m.pp("fc2"), hidden, cfg.action_dim, true)?,
            chunk_len: cfg.chunk_len,
            action_dim: cfg.action_dim,
        })
    }

    /// `h`: (B, L_A, d) hidden states at the action-reading positions -> (B, L_c, D).
    pub fn forward(&self, h: &Tensor) -> Result<Tensor> {
        let (b, _, d) = h.dims3()?;
        let x = h.reshape((b, self.chunk_len, self.action_dim * d))?;
        let mut x = self.fc1.forward(&self.layer_norm1.forward(&x)?)?.relu()?;
        for block in &self.blocks {
            x = (&x + block.fc.forward(&block.norm.forward(&x)?)?.relu()?)?;
        }
        self.fc2.forward(&self.layer_norm2.forward(&x)?)
    }
}
