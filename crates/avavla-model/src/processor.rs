//! A policy's pre- and post-processing of its proprio state and actions, beside the model
//! as LeRobot keeps a policy's processors: the q01/q99 normalisation of the state going in
//! and the un-normalisation of the action chunks coming out, with the statistics the
//! checkpoint was trained with, checked against the model's widths. The one place of these
//! steps for `train` (states and chunk targets), `eval` (the simulator's observations and
//! actions) and `serve` (requests and replies). Images are the model's own business
//! ([`crate::VlaModel::inputs`]: resized before, cropped inside for models trained with
//! random crops).

use avavla_data::UnnormStatistics;

use crate::config::VlaConfig;
use crate::error::{ModelError, Result};

/// See the module docs. Without statistics, the state passes as it is and actions stay in
/// the model's normalised space.
#[derive(Debug, Clone)]
pub struct PolicyProcessor {
    stats: Option<UnnormStatistics>,
}

impl PolicyProcessor {
    /// The processor of a model with config `cfg`: the statistics must have its proprio
    /// and action widths.
    pub fn new(cfg: &VlaConfig, stats: Option<UnnormStatistics>) -> Result<Self> {
        if let Some(s) = &stats {
            for (what, theirs, ours) in [
                ("proprio", s.proprio.dim(), cfg.proprio_dim),
                ("action", s.action.dim(), cfg.action_dim),
            ] {
                if theirs != ours {
                    return Err(ModelError::Config {
                        origin: "dataset statistics".into(),
                        message: format!(
                            "the statistics have {theirs} {what} dimensions, the model {ours}"
                        ),
                    });
                }
            }
        }
        Ok(Self { stats })
    }

    /// A processor for policies that are not a [`crate::VlaModel`] (scripted ones in
    /// tests), whose widths are the statistics' own.
    pub fn from_statistics(stats: UnnormStatistics) -> Self {
        Self { stats: Some(stats) }
    }

    pub fn statistics(&self) -> Option<&UnnormStatistics> {
        self.stats.as_ref()
    }

    /// Normalises a raw proprio state in place.
    pub fn state(&self, state: &mut [f32]) -> Result<()> {
        match &self.stats {
            Some(s) => s.proprio.normalize(state).map_err(data_error),
            None => Ok(()),
        }
    }

    /// Turns a chunk of the model's normalised actions into robot actions, in place.
    pub fn actions(&self, chunk: &mut [Vec<f32>]) -> Result<()> {
        if let Some(s) = &self.stats {
            for a in chunk.iter_mut() {
                s.action.unnormalize(a).map_err(data_error)?;
            }
        }
        Ok(())
    }

    /// Brings robot actions (one, or several flat, row by row) into the model's normalised
    /// space, in place: training targets, and an expert's action compared with the model's.
    pub fn normalize_actions(&self, action: &mut [f32]) -> Result<()> {
        match &self.stats {
            Some(s) => s.action.normalize(action).map_err(data_error),
            None => Ok(()),
        }
    }
}

fn data_error(e: avavla_data::DataError) -> ModelError {
    ModelError::Observation(e.to_string())
}
