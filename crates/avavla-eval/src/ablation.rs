//! What the quickstart's ablation compares and how: the four variants, the preset they
//! share, the training recipe every variant fine-tunes with (the same for all four, so the
//! comparison stays fair) and the sizes of a run.

use std::path::Path;

use avavla_train::config::OptimizerKind;
use avavla_train::grounding::GroundingConfig;
use avavla_train::TrainConfig;
use serde::Serialize;

/// The model preset every variant starts from.
pub const PRESET: &str = "quickstart";
pub const PRUNE_RATIOS: [f64; 4] = [0.0, 0.5, 0.7, 0.9];

/// The four ablation variants: (name, use_ava, state_init).
pub const VARIANTS: [(&str, bool, bool); 4] = [
    ("oft", false, false),
    ("state_init", false, true),
    ("ava", true, false),
    ("full", true, true),
];

/// Sizes of one quickstart run.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Plan {
    pub demo_episodes: usize,
    /// Tasks that get more demonstration episodes than the others (see
    /// [`DEMO_TASK_WEIGHTS`]); written to the report as `{task: weight}`.
    #[serde(serialize_with = "as_map")]
    pub demo_task_weights: &'static [(&'static str, usize)],
    pub train_steps: usize,
    pub batch_size: usize,
    pub eval_episodes_per_task: usize,
    pub prune_episodes_per_task: usize,
}

impl Plan {
    pub fn new(quick: bool) -> Self {
        if quick {
            Plan {
                demo_episodes: 14,
                demo_task_weights: &DEMO_TASK_WEIGHTS,
                train_steps: 4,
                batch_size: 2,
                eval_episodes_per_task: 2,
                prune_episodes_per_task: 1,
            }
        } else {
            // Sized for the budget on 2 cores: two variants train side by side at about
            // 3.7-4.3 (AVA on) and 4.3-4.7 (off) steps per second each under Muon with the
            // training kernels of `avavla_model::ops::kernels`; the default run took
            // 1,050-1,140 s of its 1,200. 4,000 episodes (about 114,000 frames): fine-tuned
            // from an experimental base on 700 episodes the OFT variant reached mdp 16.7 %,
            // on 4,000 31.7 %; from the committed base, 1,600 steps instead of 800 took the
            // full model's memory rate from 15 % to 65-76 %, 2,200 with the mix and no
            // clipping to 95 % and every variant's mdp rate to 80 % or more (docs/quickstart.md).
            Plan {
                demo_episodes: 4000,
                demo_task_weights: &DEMO_TASK_WEIGHTS,
                train_steps: 2200,
                batch_size: 4,
                eval_episodes_per_task: 20,
                prune_episodes_per_task: 10,
            }
        }
    }
}

/// The demonstration mix: pick_place, the one long task of the mdp suite (grasp a 5 cm
/// block to within 2 cm, carry it, release it over the named bowl), gets three times the
/// episodes of each other task, so a third of the training windows. With the default
/// plan's 2,200 steps and one episode per task it reached 0-15 % for every variant while
/// the other mdp tasks reached 90-100 %; with this mix 55-80 % (docs/quickstart.md). The same data
/// for every variant.
pub const DEMO_TASK_WEIGHTS: [(&str, usize); 1] = [("pick_place", 3)];

fn as_map<S: serde::Serializer>(
    weights: &&'static [(&'static str, usize)],
    s: S,
) -> Result<S::Ok, S::Error> {
    s.collect_map(weights.iter().copied())
}

/// The training recipe every variant shares: a fine-tune of the pretrained base `base`
/// (see [`crate::pretrain`]; the AVA module and the state MLP start fresh from the run's
/// seed) with Muon, as from scratch, and the grounding loss. Windows start at frame 0 of
/// each episode and span `WINDOW` policy steps (past-the-end steps masked), so that every
/// window holds a memory task's cue and the state is trained the way the policy runs,
/// from r^{-1} = 0 at the episode start; `WINDOW` covers the longest expert episode (44
/// frames).
pub fn train_config(
    plan: &Plan,
    base: &Path,
    use_ava: bool,
    state_init: bool,
) -> anyhow::Result<TrainConfig> {
    let mut cfg = TrainConfig::for_preset(PRESET, plan.train_steps, plan.batch_size);
    cfg.model.preset = None;
    cfg.model.init_checkpoint = Some(base.to_path_buf());
    cfg.optimizer = Some(OptimizerKind::Muon);
    cfg.model.use_ava = Some(use_ava);
    cfg.model.state_init = Some(state_init);
    cfg.window = WINDOW;
    cfg.lr = LR;
    cfg.max_grad_norm = MAX_GRAD_NORM;
    cfg.data.start_stride = usize::MAX;
    cfg.data.allow_partial = true;
    cfg.checkpoint_every = 0;
    cfg.keep_last = 1;
    cfg.log_every = (plan.train_steps / 50).max(1);
    cfg.grounding = Some(sim_grounding());
    cfg.omega_target = OMEGA_TARGET;
    if use_ava {
        cfg.omega_follow = OMEGA_FOLLOW;
    }
    Ok(cfg)
}

/// beta, the weight of L_follow (omega ranks the visual tokens as the LLM's action
/// read-out attends to them; `avavla_train::loss`), for the variants with AVA: a
/// departure from the paper. Trained by the action loss alone, omega settled on a fixed
/// position prior (the same patches in every scene) and pruning by it collapsed the
/// full model's success (memory 47.5 / 27.5 % at 50 / 70 % pruned); with it, 90.0 / 85.0 %
/// (docs/training.md, "Active Visual Attention").
pub const OMEGA_FOLLOW: f64 = 1.0;

/// c, the target mean of omega: 1 (the score range's middle, so the modulation is neutral
/// on average) instead of the paper's LIBERO 0.6, a departure; with 0.6 and L_follow the
/// full model's memory rate was 73.8 %, with 1.0 85.0 % (one run each, docs/research-log.md).
pub const OMEGA_TARGET: f64 = 1.0;

/// The grounding loss over the simulator's named colours (see
/// `avavla_train::grounding`): the same for every variant.
pub fn sim_grounding() -> GroundingConfig {
    GroundingConfig {
        weight: GROUNDING_WEIGHT,
        colours: sim_colours()
            .into_iter()
            .map(|(w, c)| (w.to_string(), c))
            .collect(),
    }
}

/// The simulator's colour words and their sRGB bytes.
pub fn sim_colours() -> Vec<(&'static str, [u8; 3])> {
    avavla_sim::tasks::PALETTE
        .iter()
        .map(|(word, rgb)| (*word, rgb.map(|v| (v * 255.0).round() as u8)))
        .collect()
}

/// Weight of the grounding loss next to the action L1.
pub const GROUNDING_WEIGHT: f64 = 1.0;

/// Policy steps per training window (see [`train_config`]).
pub const WINDOW: usize = 6;
/// No gradient clipping, as OpenVLA-OFT's `finetune.py` (the trainer's default, 1.0, is
/// prismatic's). With AVA on, the score head's and the state encoder's gradients grow as
/// the Gumbel temperature anneals (global norm 40 at the start, 120-150 at the end against
/// 9-10 for OFT), so a global clip at 1.0 scales every other parameter's gradient down by
/// a factor that keeps shrinking, and AdamW's second moment (a 1,000-step memory) turns
/// that into a shrinking step. Measured on the same data, one run each: the full model's
/// mdp / memory rates went from 51.7 / 57.5 % clipped to 90.0 / 95.0 % unclipped (OFT 83.3
/// / 27.5 % and 83.3 / 25.0 %).
pub const MAX_GRAD_NORM: f64 = 0.0;

/// Peak learning rate of the shared recipe (3e-3 trained slower in a side-by-side run).
pub const LR: f64 = 1e-3;
