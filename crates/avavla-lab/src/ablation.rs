//! What the quickstart's ablation compares and how: the four variants, the preset they
//! share, the training recipe every variant fine-tunes with (the same for all four, so the
//! comparison stays fair) and the sizes of a run.

use std::path::Path;

use avavla_train::TrainConfig;
use serde::Serialize;

/// The model preset every variant starts from.
pub const PRESET: &str = "quickstart";
pub const PRUNE_RATIOS: [f64; 4] = [0.0, 0.5, 0.7, 0.9];

/// The four ablation variants, in the paper's order.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Variant {
    /// The OpenVLA-OFT baseline: no recurrent state, no AVA.
    Oft,
    /// The recurrent state initialises the action placeholders; no AVA.
    #[value(name = "state_init")]
    StateInit,
    /// AVA's re-weighting of the visual tokens; no state initialisation.
    Ava,
    /// Full AVA-VLA: both.
    Full,
}

impl Variant {
    pub const ALL: [Variant; 4] = [
        Variant::Oft,
        Variant::StateInit,
        Variant::Ava,
        Variant::Full,
    ];

    /// The name in reports, run folders and `--variant`.
    pub fn name(self) -> &'static str {
        match self {
            Variant::Oft => "oft",
            Variant::StateInit => "state_init",
            Variant::Ava => "ava",
            Variant::Full => "full",
        }
    }

    /// The model config's `use_ava`.
    pub fn use_ava(self) -> bool {
        matches!(self, Variant::Ava | Variant::Full)
    }

    /// The model config's `state_init`.
    pub fn state_init(self) -> bool {
        matches!(self, Variant::StateInit | Variant::Full)
    }
}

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
            // Sized for the time budget on 2 cores, where two variants train side by side,
            // one per core (the run's wall time: docs/quickstart.md). 4,000 episodes (about
            // 114,000 frames) and 2,200 steps: runs with fewer demonstrations or fewer steps
            // scored lower (docs/training.md; docs/research-log.md, "The quickstart recipe's
            // history").
            let recipe = recipe().expect("the embedded recipe parses (tested)");
            Plan {
                demo_episodes: 4000,
                demo_task_weights: &DEMO_TASK_WEIGHTS,
                train_steps: recipe.steps,
                batch_size: recipe.batch_size,
                // 40 a task at every ratio: with 10 or 20 the rates' standard error (5-7
                // points) was as large as the differences the ablation asks about, and
                // evaluation costs seconds beside training's minutes.
                eval_episodes_per_task: 40,
                prune_episodes_per_task: 40,
            }
        }
    }
}

/// The demonstration mix: pick_place, the one long task of the mdp suite (grasp a 5 cm
/// block to within 2 cm, carry it, release it over the named bowl), gets three times the
/// episodes of each other task, so a third of the training windows: with one episode per
/// task it stayed far below the other mdp tasks for every variant (docs/research-log.md,
/// "The quickstart recipe's history"). The same data for every variant.
pub const DEMO_TASK_WEIGHTS: [(&str, usize); 1] = [("pick_place", 3)];

fn as_map<S: serde::Serializer>(
    weights: &&'static [(&'static str, usize)],
    s: S,
) -> Result<S::Ok, S::Error> {
    s.collect_map(weights.iter().copied())
}

/// The quickstart's training recipe, the same for every variant, as committed in
/// `configs/train/quickstart.toml` (its comments say why each setting) and embedded here.
pub const RECIPE: &str = include_str!("../../../configs/train/quickstart.toml");
const RECIPE_ORIGIN: &str = "configs/train/quickstart.toml";

/// [`RECIPE`], parsed.
pub fn recipe() -> anyhow::Result<TrainConfig> {
    Ok(TrainConfig::from_toml(RECIPE, RECIPE_ORIGIN)?)
}

/// The config `variant` trains with: [`RECIPE`] fine-tuning the pretrained base `base`
/// (see [`crate::pretrain`]), at the plan's steps and batch size.
pub fn train_config(plan: &Plan, base: &Path, variant: Variant) -> anyhow::Result<TrainConfig> {
    let mut cfg = recipe()?;
    cfg.steps = plan.train_steps;
    cfg.batch_size = plan.batch_size;
    cfg.log_every = (plan.train_steps / 50).max(1);
    cfg.model.init_checkpoint = Some(base.to_path_buf());
    cfg.model.use_ava = Some(variant.use_ava());
    cfg.model.state_init = Some(variant.state_init());
    Ok(cfg)
}

/// The simulator's colour words and their sRGB bytes (what the recipe's grounding loss
/// names; a test checks that [`RECIPE`] has exactly these).
pub fn sim_colours() -> Vec<(&'static str, [u8; 3])> {
    avavla_sim::tasks::PALETTE
        .iter()
        .map(|(word, rgb)| (*word, rgb.map(|v| (v * 255.0).round() as u8)))
        .collect()
}
