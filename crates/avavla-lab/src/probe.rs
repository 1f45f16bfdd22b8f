//! The localisation probe: can a model configuration, trained from scratch, learn to read
//! WHERE something is in its camera image within a given number of steps?
//!
//! Every manipulation task needs that skill, and it is the one the quickstart's policies
//! failed to learn (their actions did not depend on the images). The probe isolates it
//! from the data and the schedule: each batch is fresh observations of a [`Scene`] and
//! the target a position in about [-1, 1]. [`Squares`] (one coloured square on grey in
//! the first camera, the others grey; the target is the square's centre, and the best
//! prediction that ignores the image has an L1 of about 0.4) isolates it from the
//! simulator too; the simulator's own scenes (`crate::probe_scene`) add the
//! conjunction the tasks need: which of several objects the instruction names. The same
//! seeded model is trained (the trainer's optimiser,
//! `adamw` or `muon`, at a constant lr, no weight decay, no clipping) with three
//! read-outs of the same vision features:
//! - [`Readout::Policy`]: the model's own path (vision -> projector -> LLM -> action
//!   head), the first two action dims of every chunk step predict (x, y);
//! - [`Readout::SquareToken`]: a linear map of the projector output at the patch that
//!   holds the square's centre (the features carry the position; no search needed);
//! - [`Readout::AllTokens`]: a linear map of all projector outputs concatenated.
//!
//! The policy read-out can be trained with the colour-word grounding loss beside it
//! ([`ProbeOptions::grounding`], see [`avavla_train::grounding`]), and its trained model saved
//! as a checkpoint ([`ProbeOptions::save`]): that is how the quickstart's base is
//! pretrained.
//!
//! When the two linear read-outs learn and the policy does not, the gap lies in the path
//! from the visual tokens through the LLM and the action head: attention has to find the
//! one relevant token among all of them, and the deep path has to learn to carry what it
//! finds. Measured here: with AdamW alone the policy read-out stays at the constant guess
//! (final/constant ~1.0 after 10,000 steps); with Muon it learns (see docs/training.md).

use std::collections::BTreeMap;
use std::time::Instant;

use avavla_model::checkpoint::{init_model, save_checkpoint, varmap_tensors};
use avavla_model::projector::VisionProjector;
use avavla_model::vit::VisionBackbone;
use avavla_model::vla::{ForwardOptions, Pruning};
use avavla_model::{Observation, PromptTokenizer, RgbImage, VlaConfig, VlaModel};
use candle_core::{DType, Device, Module, Tensor, Var};
use candle_nn::{Linear, VarBuilder};
use indicatif::{ProgressBar, ProgressStyle};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use avavla_train::config::OptimizerKind;
use avavla_train::config::TrainConfig;
use avavla_train::error::{Result, TrainError};
use avavla_train::grounding::{
    self, GroundingConfig, GroundingHead, GroundingTargets, PatchLabeller,
};
use avavla_train::optim::Optimizer;

const COLOURS: [(&str, [u8; 3]); 3] = [
    ("red", [219, 26, 20]),
    ("green", [26, 184, 38]),
    ("blue", [26, 77, 242]),
];
const BACKGROUND: u8 = 128;

/// Which hidden states the probe's head reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
#[value(rename_all = "snake_case")]
pub enum Readout {
    /// The policy's own path: the action head over the action placeholders' outputs.
    Policy,
    /// A linear head on the output of the visual token under the square's centre.
    SquareToken,
    /// A linear head on the outputs of every visual token, side by side.
    AllTokens,
}

impl Readout {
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
    /// Weight of the colour-word grounding loss next to the policy read-out's L1 (see
    /// [`avavla_train::grounding`]; over the scene's colours); `None`: off.
    pub grounding: Option<f64>,
    /// Write the trained model here as a checkpoint (policy read-out only).
    pub save: Option<std::path::PathBuf>,
    pub quiet: bool,
    /// Where the model and the batches live.
    pub device: Device,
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

/// One batch of a scene's observations.
pub struct ProbeBatch {
    pub observations: Vec<Observation>,
    /// The positions to read out, (x, y) in about [-1, 1] per item.
    pub targets: Vec<[f32; 2]>,
    /// Index (camera 0, row-major) of the patch holding each target, where the scene
    /// knows it (the [`Readout::SquareToken`] read-out needs it).
    pub target_token: Option<Vec<usize>>,
}

/// What the probe shows the model: fresh observations and the position to read out. `Sync`:
/// a training step reads it on the kernels' thread pool (`ops::on_kernel_pool`).
pub trait Scene: Sync {
    /// `--scene` name.
    fn name(&self) -> &'static str;
    /// Every instruction word the scene uses (for the word-level tokenizer).
    fn vocabulary(&self) -> Vec<&'static str>;
    /// Instruction colour words and their sRGB colours, for the grounding loss.
    fn colours(&self) -> Vec<(&'static str, [u8; 3])>;
    /// `batch` fresh observations for the preset `cfg`.
    fn draw(&mut self, rng: &mut ChaCha8Rng, cfg: &VlaConfig, batch: usize) -> ProbeBatch;
}

/// One coloured square on grey in the first camera, the others grey; the target is the
/// square's centre (x, y) in [-1, 1].
pub struct Squares {
    /// Side of the square in pixels.
    side: usize,
}

impl Squares {
    /// Squares of `side` pixels, which must fit the preset's images.
    pub fn new(cfg: &VlaConfig, side: usize) -> Result<Self> {
        if side == 0 || side > cfg.image_size {
            return Err(probe_error(format!(
                "--square must be in 1..={} (the image size of preset {}), found {side}",
                cfg.image_size, cfg.name
            )));
        }
        Ok(Squares { side })
    }
}

impl Scene for Squares {
    fn name(&self) -> &'static str {
        "squares"
    }

    fn vocabulary(&self) -> Vec<&'static str> {
        let mut words = vec!["find", "the", "square"];
        words.extend(COLOURS.iter().map(|(n, _)| *n));
        words
    }

    fn colours(&self) -> Vec<(&'static str, [u8; 3])> {
        COLOURS.to_vec()
    }

    fn draw(&mut self, rng: &mut ChaCha8Rng, cfg: &VlaConfig, batch: usize) -> ProbeBatch {
        draw_squares(rng, cfg, batch, self.side)
    }
}

fn draw_squares(rng: &mut ChaCha8Rng, cfg: &VlaConfig, batch: usize, square: usize) -> ProbeBatch {
    let s = cfg.image_size;
    let grid = s / cfg.patch_size;
    let blank = RgbImage {
        width: s,
        height: s,
        data: vec![BACKGROUND; s * s * 3],
    };
    let mut observations = Vec::with_capacity(batch);
    let mut targets = Vec::with_capacity(batch);
    let mut square_token = Vec::with_capacity(batch);
    for _ in 0..batch {
        let (name, rgb) = COLOURS[rng.random_range(0..COLOURS.len())];
        let x0 = rng.random_range(0..=s - square);
        let y0 = rng.random_range(0..=s - square);
        let mut first = blank.clone();
        for y in y0..y0 + square {
            for x in x0..x0 + square {
                first.data[(y * s + x) * 3..][..3].copy_from_slice(&rgb);
            }
        }
        let centre = |p0: usize| (p0 as f32 + square as f32 / 2.0) / s as f32 * 2.0 - 1.0;
        targets.push([centre(x0), centre(y0)]);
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
    ProbeBatch {
        observations,
        targets,
        target_token: Some(square_token),
    }
}

fn check_options(opts: &ProbeOptions) -> Result<()> {
    let bad = |message: String| Err(probe_error(message));
    if opts.steps < 10 {
        return bad(format!("--steps must be at least 10, found {}", opts.steps));
    }
    if opts.batch == 0 {
        return bad("--batch must be at least 1".into());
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

/// The linear read-outs' modules: the same seeded vision stack and projector as the
/// policy (rebuilt over the same variables) plus one linear head.
struct LinearReadout {
    vision: VisionBackbone,
    projector: VisionProjector,
    head: Linear,
}

impl LinearReadout {
    fn new(vb: &VarBuilder, cfg: &VlaConfig, readout: Readout) -> Result<Option<Self>> {
        let inputs = match readout {
            Readout::Policy => return Ok(None),
            Readout::SquareToken => cfg.llm.hidden,
            Readout::AllTokens => cfg.visual_tokens() * cfg.llm.hidden,
        };
        Ok(Some(LinearReadout {
            vision: VisionBackbone::new(vb.clone(), cfg)?,
            projector: VisionProjector::new(
                vb.pp("projector"),
                cfg.vision_dim(),
                cfg.projector_hidden,
                cfg.llm.hidden,
            )?,
            head: candle_nn::linear(inputs, 2, vb.pp(PROBE_HEAD))?,
        }))
    }

    /// (B, 1, 2): the head over all projector outputs, or over the target's one.
    fn forward(
        &self,
        cfg: &VlaConfig,
        pixels: &Tensor,
        target_token: Option<&[usize]>,
    ) -> Result<Tensor> {
        let (b, cams, c, s) = (pixels.dim(0)?, cfg.cameras.len(), 3, cfg.image_size);
        let feats = self
            .vision
            .forward(&pixels.reshape((b * cams, c, s, s))?, None)?;
        let tokens = self.projector.forward(&feats.reshape((
            b,
            cfg.visual_tokens(),
            cfg.vision_dim(),
        ))?)?;
        let x = match target_token {
            None => tokens.flatten_from(1)?,
            Some(idx) => {
                let rows = (0..b)
                    .map(|i| tokens.get(i)?.get(idx[i]))
                    .collect::<candle_core::Result<Vec<_>>>()?;
                Tensor::stack(&rows, 0)?
            }
        };
        Ok(self.head.forward(&x)?.unsqueeze(1)?)
    }
}

/// The grounding loss of the policy read-out: its weight, labeller and head.
struct ProbeGrounding {
    weight: f64,
    labeller: PatchLabeller,
    head: GroundingHead,
}

impl ProbeGrounding {
    fn new(scene: &dyn Scene, weight: f64, hidden: usize, dev: &Device) -> Result<Self> {
        let colours = scene
            .colours()
            .into_iter()
            .map(|(w, c)| (w.to_string(), c))
            .collect();
        let labeller = PatchLabeller::new(&GroundingConfig { weight, colours });
        Ok(ProbeGrounding {
            weight,
            labeller,
            head: GroundingHead::zeros(hidden, dev)?,
        })
    }

    /// `weight` times the grounding loss of one batch.
    fn loss(&self, cfg: &VlaConfig, obs: &[Observation], hidden: &Tensor) -> Result<Tensor> {
        let (mut labels, mut named) = (Vec::new(), Vec::new());
        for o in obs {
            let n = self.labeller.named(&o.instruction);
            let images: Vec<&[u8]> = o.images.iter().map(|i| i.data.as_slice()).collect();
            labels.extend(
                self.labeller
                    .labels_hwc(&images, cfg.image_size, cfg.patch_size, &n),
            );
            named.push(n);
        }
        let dev = hidden.device();
        let shape = (obs.len(), cfg.visual_tokens(), grounding::CHANNELS);
        let targets = GroundingTargets {
            labels: Tensor::from_vec(labels, shape, dev)?,
            mask: grounding::channel_mask(&named, &vec![true; obs.len()], dev)?,
        };
        Ok((self.head.loss(hidden, &targets)? * self.weight)?)
    }
}

/// The model a probe trains: the seeded policy, its read-out, the optional grounding loss
/// and the optimiser over all of their variables.
struct ProbeModel {
    readout: Readout,
    model: VlaModel,
    varmap: candle_nn::VarMap,
    linear: Option<LinearReadout>,
    grounding: Option<ProbeGrounding>,
    optimizer: Optimizer,
    params: BTreeMap<String, Var>,
    /// r^{-1} = 0 for every item of a batch.
    r_prev: Tensor,
    forward_opts: ForwardOptions,
}

impl ProbeModel {
    fn new(
        cfg: &VlaConfig,
        readout: Readout,
        opts: &ProbeOptions,
        scene: &dyn Scene,
    ) -> Result<Self> {
        let dev = &opts.device;
        let tokenizer = PromptTokenizer::word_level(scene.vocabulary())?;
        let (vla, varmap) = init_model(cfg, &tokenizer, opts.seed, dev)?;
        let model = VlaModel::new(cfg.clone(), vla, tokenizer, dev.clone());
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, dev);
        let linear = LinearReadout::new(&vb, cfg, readout)?;
        let grounding = match (readout, opts.grounding) {
            (Readout::Policy, Some(w)) => Some(ProbeGrounding::new(scene, w, cfg.llm.hidden, dev)?),
            _ => None,
        };
        let mut optimizer = probe_optimizer(cfg, opts);
        optimizer.keep_with_adamw(PROBE_HEAD_WEIGHT);
        optimizer.keep_with_adamw(&format!("{}.weight", grounding::HEAD));
        let mut params: BTreeMap<String, Var> = varmap
            .data()
            .lock()
            .expect("not poisoned")
            .clone()
            .into_iter()
            .collect();
        if let Some(g) = &grounding {
            params.extend(g.head.vars().clone());
        }
        let r_prev = Tensor::zeros(
            (opts.batch, cfg.action_tokens(), cfg.llm.hidden),
            DType::F32,
            dev,
        )?;
        let forward_opts = ForwardOptions {
            tau: cfg.ava.tau,
            pruning: Pruning::NONE,
            visual_hidden: grounding.is_some(),
            visual_attention: false,
            omega_off: false,
        };
        Ok(ProbeModel {
            readout,
            model,
            varmap,
            linear,
            grounding,
            optimizer,
            params,
            r_prev,
            forward_opts,
        })
    }

    /// The read-out's (B, L_c, 2) guesses for a batch, and the weighted grounding loss
    /// when it is on.
    fn predict(&self, batch: &ProbeBatch, scene: &dyn Scene) -> Result<(Tensor, Option<Tensor>)> {
        let cfg = self.model.config();
        let inputs = self.model.inputs(&batch.observations)?;
        let Some(linear) = &self.linear else {
            let out = self
                .model
                .vla()
                .forward(&inputs, &self.r_prev, &self.forward_opts)?;
            let aux = self
                .grounding
                .as_ref()
                .zip(out.visual_hidden.as_ref())
                .map(|(g, hidden)| g.loss(cfg, &batch.observations, hidden))
                .transpose()?;
            // (B, L_c, D) -> the (x, y) guess of every chunk step: (B, L_c, 2).
            return Ok((out.actions.narrow(2, 0, 2)?, aux));
        };
        let token = match self.readout {
            Readout::SquareToken => Some(batch.target_token.as_deref().ok_or_else(|| {
                probe_error(format!(
                    "the {} scene has no square_token read-out",
                    scene.name()
                ))
            })?),
            _ => None,
        };
        Ok((linear.forward(cfg, &inputs.pixels, token)?, None))
    }

    /// One optimiser step on a batch; returns the batch's L1.
    fn train_step(&mut self, batch: &ProbeBatch, scene: &dyn Scene, lr: f64) -> Result<f64> {
        let (prediction, aux) = self.predict(batch, scene)?;
        let flat: Vec<f32> = batch.targets.iter().flatten().copied().collect();
        let targets = Tensor::from_vec(flat, (batch.targets.len(), 2), prediction.device())?;
        let loss = prediction
            .broadcast_sub(&targets.unsqueeze(1)?)?
            .abs()?
            .mean_all()?;
        let total = match &aux {
            Some(a) => (&loss + a)?,
            None => loss.clone(),
        };
        let grads = total.backward()?;
        let grads: BTreeMap<String, Tensor> = self
            .params
            .iter()
            .filter_map(|(name, var)| Some((name.clone(), grads.get(var)?.clone())))
            .collect();
        self.optimizer.step(&self.params, &grads, lr)?;
        Ok(loss.to_scalar::<f32>()? as f64)
    }
}

/// Trains a fresh copy of `cfg` with `readout` on `scene` and reports its L1 before and
/// after.
pub fn run(
    cfg: &VlaConfig,
    readout: Readout,
    opts: &ProbeOptions,
    scene: &mut dyn Scene,
) -> Result<ProbeRow> {
    check_options(opts)?;
    let mut probe = ProbeModel::new(cfg, readout, opts, scene)?;
    let bar = progress_bar(opts, readout);
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let mut losses = Vec::with_capacity(opts.steps);
    let mut all_targets: [Vec<f32>; 2] = Default::default();
    let started = Instant::now();
    for _ in 0..opts.steps {
        let batch = scene.draw(&mut rng, cfg, opts.batch);
        let loss = avavla_model::ops::on_kernel_pool(|| probe.train_step(&batch, scene, opts.lr))?;
        losses.push(loss);
        for (axis, column) in all_targets.iter_mut().enumerate() {
            column.extend(batch.targets.iter().map(|t| t[axis]));
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    if let (Some(dir), Readout::Policy) = (&opts.save, readout) {
        let tensors = varmap_tensors(&probe.varmap);
        save_checkpoint(dir, cfg, &tensors, probe.model.tokenizer())?;
    }
    Ok(summary(readout, &losses, &mut all_targets, started))
}

fn probe_error(message: String) -> TrainError {
    TrainError::Config {
        origin: "probe options".into(),
        message,
    }
}

fn summary(
    readout: Readout,
    losses: &[f64],
    all_targets: &mut [Vec<f32>; 2],
    started: Instant,
) -> ProbeRow {
    let tenth = (losses.len() / 10).max(1);
    let mean = |xs: &[f64]| xs.iter().sum::<f64>() / xs.len() as f64;
    ProbeRow {
        readout,
        steps: losses.len(),
        first_l1: mean(&losses[..tenth]),
        final_l1: mean(&losses[losses.len() - tenth..]),
        tenths: losses.chunks(tenth).take(10).map(mean).collect(),
        constant_l1: all_targets.iter_mut().map(|t| median_l1(t)).sum::<f64>() / 2.0,
        seconds: started.elapsed().as_secs_f64(),
    }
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

    fn squares(cfg: &VlaConfig) -> Squares {
        Squares::new(cfg, 6).unwrap()
    }

    fn opts(steps: usize) -> ProbeOptions {
        ProbeOptions {
            steps,
            batch: 8,
            lr: 1e-3,
            muon_lr: 2e-3,
            optimizer: OptimizerKind::Muon,
            seed: 0,
            grounding: None,
            save: None,
            quiet: true,
            device: Device::Cpu,
        }
    }

    #[test]
    fn targets_and_square_tokens_match_the_drawn_pixels() {
        let cfg = VlaConfig::preset("tiny").unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let b = draw_squares(&mut rng, &cfg, 4, 6);
        let s = cfg.image_size;
        let grid = s / cfg.patch_size;
        let targets = &b.targets;
        for (i, obs) in b.observations.iter().enumerate() {
            let lit: Vec<usize> = (0..s * s)
                .filter(|&j| obs.images[0].data[j * 3..][..3] != [BACKGROUND; 3])
                .collect();
            assert_eq!(lit.len(), 36, "a 6x6 square");
            let (x0, y0) = (lit[0] % s, lit[0] / s);
            let expect = |p0: usize| (p0 as f32 + 3.0) / s as f32 * 2.0 - 1.0;
            assert!((targets[i][0] - expect(x0)).abs() < 1e-6);
            assert!((targets[i][1] - expect(y0)).abs() < 1e-6);
            let centre = ((y0 + 3) / cfg.patch_size) * grid + (x0 + 3) / cfg.patch_size;
            assert_eq!(b.target_token.as_ref().unwrap()[i], centre);
            assert!(obs.images[1].data.iter().all(|&v| v == BACKGROUND));
        }
    }

    #[test]
    fn a_linear_readout_of_all_tokens_learns_the_position() {
        // AdamW: its linear read-out is quick from the first step (ratio 0.19 here); Muon's
        // gets there too but later (0.80 at 120 steps, 0.04 at the CLI's 1000).
        let cfg = VlaConfig::preset("tiny").unwrap();
        let mut o = opts(120);
        o.optimizer = OptimizerKind::Adamw;
        let row = run(&cfg, Readout::AllTokens, &o, &mut squares(&cfg)).unwrap();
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
        let row = run(&cfg, Readout::Policy, &o, &mut squares(&cfg)).unwrap();
        assert!(row.first_l1 > 0.35, "{row:?}");
        assert!(row.ratio() < 0.5, "{row:?}");
    }

    #[test]
    fn bad_options_are_named() {
        let cfg = VlaConfig::preset("tiny").unwrap();
        let e = Squares::new(&cfg, 99).err().unwrap().to_string();
        assert!(e.contains("--square") && e.contains("99"), "{e}");
        let e = run(&cfg, Readout::Policy, &opts(3), &mut squares(&cfg))
            .unwrap_err()
            .to_string();
        assert!(e.contains("--steps"), "{e}");
    }
}
