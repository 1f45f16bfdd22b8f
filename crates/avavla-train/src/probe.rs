//! The localisation probe: can a model configuration, trained from scratch, learn to read
//! WHERE something is in its camera image within a given number of steps?
//!
//! Every manipulation task needs that skill, and it is the one the quickstart's policies
//! failed to learn (their actions did not depend on the images). The probe isolates it
//! from the simulator, the data and the schedule: each batch is fresh synthetic images
//! (one coloured square on grey in the first camera, the others grey) and the target is
//! the square's centre (x, y) in [-1, 1], so the best prediction that ignores the image
//! has an L1 of about 0.4. The same seeded model is trained (the trainer's optimiser,
//! `adamw` or `muon`, at a constant lr, no weight decay, no clipping) with three
//! read-outs of the same vision features:
//! - [`Readout::Policy`]: the model's own path (vision -> projector -> LLM -> action
//!   head), the first two action dims of every chunk step predict (x, y);
//! - [`Readout::SquareToken`]: a linear map of the projector output at the patch that
//!   holds the square's centre (the features carry the position; no search needed);
//! - [`Readout::AllTokens`]: a linear map of all projector outputs concatenated.
//!
//! When the two linear read-outs learn and the policy does not, the gap lies in the path
//! from the visual tokens through the LLM and the action head: attention has to find the
//! one relevant token among all of them, and the deep path has to learn to carry what it
//! finds. Measured here: with AdamW alone the policy read-out stays at the constant guess
//! (final/constant ~1.0 after 10,000 steps); with Muon it learns (see the README).

use std::collections::BTreeMap;
use std::time::Instant;

use avavla_model::checkpoint::init_model;
use avavla_model::projector::VisionProjector;
use avavla_model::vit::VisionBackbone;
use avavla_model::vla::ForwardOptions;
use avavla_model::{CameraImage, Observation, PromptTokenizer, VlaConfig, VlaModel};
use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::VarBuilder;
use indicatif::{ProgressBar, ProgressStyle};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::config::TrainConfig;
use crate::error::{Result, TrainError};
use crate::optim::{Optimizer, OptimizerKind};

const COLOURS: [(&str, [u8; 3]); 3] = [
    ("red", [219, 26, 20]),
    ("green", [26, 184, 38]),
    ("blue", [26, 77, 242]),
];
const BACKGROUND: u8 = 128;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Readout {
    Policy,
    SquareToken,
    AllTokens,
}

impl Readout {
    pub const ALL: [Readout; 3] = [Readout::Policy, Readout::SquareToken, Readout::AllTokens];

    pub fn name(&self) -> &'static str {
        match self {
            Readout::Policy => "policy",
            Readout::SquareToken => "square_token",
            Readout::AllTokens => "all_tokens",
        }
    }
}

#[derive(Clone, Debug)]
pub struct ProbeOptions {
    pub steps: usize,
    pub batch: usize,
    /// AdamW's learning rate (of every parameter under `adamw`) ...
    pub lr: f64,
    /// ... and Muon's (of the hidden weight matrices under `muon`).
    pub muon_lr: f64,
    pub optimizer: OptimizerKind,
    /// Seed of the model init and of the images.
    pub seed: u64,
    /// Side of the square in pixels.
    pub square: usize,
    pub quiet: bool,
}

#[derive(Clone, Debug, Serialize)]
pub struct ProbeRow {
    pub readout: Readout,
    pub steps: usize,
    /// Mean L1 over the first tenth of the steps ...
    pub first_l1: f64,
    /// ... and over the last tenth.
    pub final_l1: f64,
    /// Mean L1 over each tenth of the steps, in order (the learning curve).
    pub tenths: Vec<f64>,
    /// L1 of the best constant prediction (the per-axis median) over every target drawn.
    pub constant_l1: f64,
    pub seconds: f64,
}

impl ProbeRow {
    /// final / constant: about 1 when nothing about the image was learned.
    pub fn ratio(&self) -> f64 {
        self.final_l1 / self.constant_l1.max(1e-12)
    }
}

/// One batch of synthetic observations.
struct Batch {
    observations: Vec<Observation>,
    /// (B, 2) square centres in [-1, 1].
    targets: Tensor,
    /// Index (camera 0, row-major) of the patch holding each square's centre.
    square_token: Vec<usize>,
}

fn draw_batch(
    rng: &mut ChaCha8Rng,
    cfg: &VlaConfig,
    batch: usize,
    square: usize,
    dev: &Device,
) -> Result<Batch> {
    let s = cfg.image_size;
    let grid = s / cfg.patch_size;
    let blank = CameraImage {
        width: s,
        height: s,
        channels: 3,
        pixels: vec![BACKGROUND; s * s * 3],
    };
    let mut observations = Vec::with_capacity(batch);
    let mut targets = Vec::with_capacity(batch * 2);
    let mut square_token = Vec::with_capacity(batch);
    for _ in 0..batch {
        let (name, rgb) = COLOURS[rng.random_range(0..COLOURS.len())];
        let x0 = rng.random_range(0..=s - square);
        let y0 = rng.random_range(0..=s - square);
        let mut first = blank.clone();
        for y in y0..y0 + square {
            for x in x0..x0 + square {
                first.pixels[(y * s + x) * 3..][..3].copy_from_slice(&rgb);
            }
        }
        let centre = |p0: usize| (p0 as f32 + square as f32 / 2.0) / s as f32 * 2.0 - 1.0;
        targets.extend([centre(x0), centre(y0)]);
        let (cx, cy) = (x0 + square / 2, y0 + square / 2);
        square_token.push((cy / cfg.patch_size) * grid + cx / cfg.patch_size);
        let mut images = vec![first];
        images.resize(cfg.cameras.len(), blank.clone());
        observations.push(Observation {
            images,
            proprio: vec![0.0; cfg.proprio_dim],
            instruction: format!("find the {name} square"),
        });
    }
    Ok(Batch {
        observations,
        targets: Tensor::from_vec(targets, (batch, 2), dev)?,
        square_token,
    })
}

/// The instruction words of the probe, for a word-level tokenizer.
pub fn probe_vocabulary() -> Vec<&'static str> {
    let mut words = vec!["find", "the", "square"];
    words.extend(COLOURS.iter().map(|(n, _)| *n));
    words
}

fn check_options(cfg: &VlaConfig, opts: &ProbeOptions) -> Result<()> {
    let bad = |message: String| {
        Err(TrainError::Config {
            origin: "probe options".into(),
            message,
        })
    };
    if opts.steps < 10 {
        return bad(format!("--steps must be at least 10, found {}", opts.steps));
    }
    if opts.batch == 0 {
        return bad("--batch must be at least 1".into());
    }
    if opts.square == 0 || opts.square > cfg.image_size {
        return bad(format!(
            "--square must be in 1..={} (the image size of preset {}), found {}",
            cfg.image_size, cfg.name, opts.square
        ));
    }
    for (flag, lr) in [("--lr", opts.lr), ("--muon-lr", opts.muon_lr)] {
        if !(lr > 0.0 && lr.is_finite()) {
            return bad(format!("{flag} must be positive, found {lr}"));
        }
    }
    Ok(())
}

const PROBE_HEAD: &str = "probe_head";
/// The linear read-outs' output layer, which stays with AdamW like the policy's.
const PROBE_HEAD_WEIGHT: &str = "probe_head.weight";

/// The trainer's optimiser with the probe's settings: constant lr, no weight decay.
fn probe_optimizer(cfg: &VlaConfig, opts: &ProbeOptions) -> Optimizer {
    let mut tc = TrainConfig::for_preset(&cfg.name, opts.steps, opts.batch);
    tc.lr = opts.lr;
    tc.muon_lr = opts.muon_lr;
    tc.weight_decay = 0.0;
    tc.optimizer = Some(opts.optimizer);
    Optimizer::new(&tc)
}

/// Trains a fresh copy of `cfg` with `readout` and reports its L1 before and after.
pub fn run(cfg: &VlaConfig, readout: Readout, opts: &ProbeOptions) -> Result<ProbeRow> {
    check_options(cfg, opts)?;
    let dev = Device::Cpu;
    let tokenizer = PromptTokenizer::word_level(probe_vocabulary())?;
    let (vla, varmap) = init_model(cfg, &tokenizer, opts.seed, &dev)?;
    let model = VlaModel::new(cfg.clone(), vla, tokenizer, dev.clone());
    // The linear read-outs see the same seeded vision stack and projector as the policy:
    // the modules are rebuilt over the same variables, plus one linear head each.
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
    let vision = VisionBackbone::new(vb.clone(), cfg)?;
    let projector = VisionProjector::new(
        vb.pp("projector"),
        cfg.vision_dim(),
        cfg.projector_hidden,
        cfg.llm.hidden,
    )?;
    let head_inputs = match readout {
        Readout::Policy => None,
        Readout::SquareToken => Some(cfg.llm.hidden),
        Readout::AllTokens => Some(cfg.visual_tokens() * cfg.llm.hidden),
    };
    let head = head_inputs
        .map(|n| candle_nn::linear(n, 2, vb.pp(PROBE_HEAD)))
        .transpose()?;
    let mut optimizer = probe_optimizer(cfg, opts);
    optimizer.keep_with_adamw(PROBE_HEAD_WEIGHT);
    let params: BTreeMap<String, Var> = varmap
        .data()
        .lock()
        .expect("not poisoned")
        .clone()
        .into_iter()
        .collect();
    let state = Tensor::zeros(
        (opts.batch, cfg.action_tokens(), cfg.llm.hidden),
        DType::F32,
        &dev,
    )?;
    let forward_opts = ForwardOptions {
        tau: cfg.ava.tau,
        prune_ratio: 0.0,
    };
    let bar = progress_bar(opts, readout);
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let mut losses = Vec::with_capacity(opts.steps);
    let mut all_targets: [Vec<f32>; 2] = Default::default();
    let started = Instant::now();
    for _ in 0..opts.steps {
        let batch = draw_batch(&mut rng, cfg, opts.batch, opts.square, &dev)?;
        let b = opts.batch;
        let inputs = model.inputs(&batch.observations)?;
        let prediction = match &head {
            None => {
                // (B, L_c, D) -> the (x, y) guess of every chunk step: (B, L_c, 2).
                let actions = model.vla().forward(&inputs, &state, &forward_opts)?.actions;
                actions.narrow(2, 0, 2)?
            }
            Some(head) => {
                let (cams, c, s) = (cfg.cameras.len(), 3, cfg.image_size);
                let feats = vision.forward(&inputs.pixels.reshape((b * cams, c, s, s))?, None)?;
                let tokens = projector.forward(&feats.reshape((
                    b,
                    cfg.visual_tokens(),
                    cfg.vision_dim(),
                ))?)?;
                let x = if readout == Readout::AllTokens {
                    tokens.flatten_from(1)?
                } else {
                    let rows = (0..b)
                        .map(|i| tokens.get(i)?.get(batch.square_token[i]))
                        .collect::<candle_core::Result<Vec<_>>>()?;
                    Tensor::stack(&rows, 0)?
                };
                head.forward(&x)?.unsqueeze(1)?
            }
        };
        let loss = prediction
            .broadcast_sub(&batch.targets.unsqueeze(1)?)?
            .abs()?
            .mean_all()?;
        let grads = loss.backward()?;
        let grads: BTreeMap<String, Tensor> = params
            .iter()
            .filter_map(|(name, var)| Some((name.clone(), grads.get(var)?.clone())))
            .collect();
        optimizer.step(&params, &grads, opts.lr)?;
        losses.push(loss.to_scalar::<f32>()? as f64);
        for (axis, column) in all_targets.iter_mut().enumerate() {
            column.extend(
                batch
                    .targets
                    .narrow(1, axis, 1)?
                    .flatten_all()?
                    .to_vec1::<f32>()?,
            );
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let tenth = (opts.steps / 10).max(1);
    let mean = |xs: &[f64]| xs.iter().sum::<f64>() / xs.len() as f64;
    Ok(ProbeRow {
        readout,
        steps: opts.steps,
        first_l1: mean(&losses[..tenth]),
        final_l1: mean(&losses[losses.len() - tenth..]),
        tenths: losses.chunks(tenth).take(10).map(mean).collect(),
        constant_l1: all_targets.iter_mut().map(|t| median_l1(t)).sum::<f64>() / 2.0,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// Mean |t - median(t)|: the L1 of the best constant guess.
fn median_l1(values: &mut [f32]) -> f64 {
    values.sort_by(f32::total_cmp);
    let median = values[values.len() / 2] as f64;
    values
        .iter()
        .map(|&v| (v as f64 - median).abs())
        .sum::<f64>()
        / values.len() as f64
}

fn progress_bar(opts: &ProbeOptions, readout: Readout) -> ProgressBar {
    if opts.quiet {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(opts.steps as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{prefix:>12} {bar:30.cyan/blue} {pos}/{len} [{elapsed_precise} < {eta_precise}, {per_sec}]",
        )
        .expect("the template is valid"),
    );
    bar.set_prefix(readout.name());
    bar
}

#[cfg(test)]
mod tests {
    use super::*;

    fn opts(steps: usize) -> ProbeOptions {
        ProbeOptions {
            steps,
            batch: 8,
            lr: 1e-3,
            muon_lr: 2e-3,
            optimizer: OptimizerKind::Muon,
            seed: 0,
            square: 6,
            quiet: true,
        }
    }

    #[test]
    fn targets_and_square_tokens_match_the_drawn_pixels() {
        let cfg = VlaConfig::preset("tiny").unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let b = draw_batch(&mut rng, &cfg, 4, 6, &Device::Cpu).unwrap();
        let s = cfg.image_size;
        let grid = s / cfg.patch_size;
        let targets = b.targets.to_vec2::<f32>().unwrap();
        for (i, obs) in b.observations.iter().enumerate() {
            let lit: Vec<usize> = (0..s * s)
                .filter(|&j| obs.images[0].pixels[j * 3..][..3] != [BACKGROUND; 3])
                .collect();
            assert_eq!(lit.len(), 36, "a 6x6 square");
            let (x0, y0) = (lit[0] % s, lit[0] / s);
            let expect = |p0: usize| (p0 as f32 + 3.0) / s as f32 * 2.0 - 1.0;
            assert!((targets[i][0] - expect(x0)).abs() < 1e-6);
            assert!((targets[i][1] - expect(y0)).abs() < 1e-6);
            let centre = ((y0 + 3) / cfg.patch_size) * grid + (x0 + 3) / cfg.patch_size;
            assert_eq!(b.square_token[i], centre);
            assert!(obs.images[1].pixels.iter().all(|&v| v == BACKGROUND));
        }
    }

    #[test]
    fn a_linear_readout_of_all_tokens_learns_the_position() {
        // AdamW: its linear read-out is quick from the first step (ratio 0.19 here); Muon's
        // gets there too but later (0.80 at 120 steps, 0.04 at the CLI's 1000).
        let cfg = VlaConfig::preset("tiny").unwrap();
        let mut o = opts(120);
        o.optimizer = OptimizerKind::Adamw;
        let row = run(&cfg, Readout::AllTokens, &o).unwrap();
        assert!(row.first_l1 > 0.3, "{row:?}");
        assert!(row.ratio() < 0.6, "{row:?}");
    }

    /// The recipe's gate in miniature: the policy's own path (vision -> LLM -> action
    /// head) learns where the square is. Measured on the tiny preset (OFT variant) at 700
    /// steps x batch 16: final/constant 0.116 / 0.103 / 0.094 on seeds 0 / 1 / 2 (the loss
    /// leaves the constant guess between steps 250 and 450); with AdamW alone (seed 0)
    /// 1.017, so the bound fails if the recipe breaks.
    #[test]
    fn the_policy_readout_learns_where_the_square_is() {
        let mut cfg = VlaConfig::preset("tiny").unwrap();
        (cfg.use_ava, cfg.state_init) = (false, false);
        let mut o = opts(700);
        o.batch = 16;
        let row = run(&cfg, Readout::Policy, &o).unwrap();
        assert!(row.first_l1 > 0.35, "{row:?}");
        assert!(row.ratio() < 0.5, "{row:?}");
    }

    #[test]
    fn bad_options_are_named() {
        let cfg = VlaConfig::preset("tiny").unwrap();
        let mut o = opts(10);
        o.square = 99;
        let e = run(&cfg, Readout::Policy, &o).unwrap_err().to_string();
        assert!(e.contains("--square") && e.contains("99"), "{e}");
        let e = run(&cfg, Readout::Policy, &opts(3))
            .unwrap_err()
            .to_string();
        assert!(e.contains("--steps"), "{e}");
    }
}
