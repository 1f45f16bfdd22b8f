//! Projectors into the LLM's embedding space: the 3-layer GELU vision projector
//! (`projector.fc1|fc2|fc3`, OpenVLA's fused-backbone projector) and the 2-layer GELU
//! proprio projector (`proprio_projector.fc1|fc2`) whose output is one token after the
//! patches.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::ops::{self, Activation, Linear};

/// fc1 vision_dim -> hidden, GELU, fc2 hidden -> d, GELU, fc3 d -> d.
#[derive(Debug, Clone)]
pub struct VisionProjector {
    fc1: Linear,
    fc2: Linear,
    fc3: Linear,
}

impl VisionProjector {
    pub fn new(vb: VarBuilder, vision_dim: usize, hidden: usize, llm_dim: usize) -> Result<Self> {
        Ok(Self {
            fc1: Linear::new(vb.pp("fc1"), vision_dim, hidden, true)?,
            fc2: Linear::new(vb.pp("fc2"), hidden, llm_dim, true)?,
            fc3: Linear::new(vb.pp("fc3"), llm_dim, llm_dim, true)?,
        })
    }
}

impl Module for VisionProjector {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = ops::activation(&self.fc1.forward(x)?, Activation::GeluErf)?;
        let x = ops::activation(&self.fc2.forward(&x)?, Activation::GeluErf)?;
        self.fc3.forward(&x)
    }
}

/// fc1 proprio_dim -> d, GELU, fc2 d -> d.
#[derive(Debug, Clone)]
pub struct ProprioProjector {
    fc1: Linear,
    fc2: Linear,
}

impl ProprioProjector {
    pub fn new(vb: VarBuilder, proprio_dim: usize, llm_dim: usize) -> Result<Self> {
        Ok(Self {
            fc1: Linear::new(vb.pp("fc1"), proprio_dim, llm_dim, true)?,
            fc2: Linear::new(vb.pp("fc2"), llm_dim, llm_dim, true)?,
        })
    }
}

impl Module for ProprioProjector {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&ops::activation(
            &self.fc1.forward(x)?,
            Activation::GeluErf,
        )?)
    }
}
