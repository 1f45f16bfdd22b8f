//! Built-in, deterministic tabletop manipulation simulator with memory tasks and
//! scripted experts.
//!
//! A floating parallel gripper works above a table with a few big, saturated objects
//! (blocks, bowls, buttons, cups, a signal lamp). Two 64x64 RGB cameras (a fixed
//! third-person view, `"image"`, and a wrist view, `"wrist_image"`) are rendered by a
//! small software rasteriser. Two suites: `mdp` (the instruction names the target by
//! colour) and `memory` (the target is shown only during the first [`CUE_FRAMES`]
//! frames, then every frame, the proprio state and the expert's first actions are the
//! same whatever the answer, so a policy without memory is at chance).
//!
//! ```
//! use avavla_sim::{Env, SimConfig, Suite};
//! let task = Suite::Memory.tasks()[0];
//! let mut env = Env::new(&task, 7, &SimConfig::default());
//! while !env.is_done() {
//!     let a = env.expert_action();
//!     env.step(&a);
//! }
//! assert!(env.is_success());
//! ```
//!
//! Modules:
//! - [`world`]: kinematic state (gripper, objects) and the contact rules.
//! - [`render`]: the rasteriser, the scene built from a world, the two cameras.
//! - [`tasks`]: suites, task specs, scene sampling from a seed, the cue schedule,
//!   instructions and the success/failure check ([`vocabulary`] collects every word).
//! - [`expert`]: the scripted expert (privileged state, no internal state).
//! - [`reach`]: reaching scenes for pretraining (not an evaluation task).
//! - `env` (re-exported here): [`Env`], observations, and demonstration recording.
//! - [`dataset`]: recorded episodes written as a LeRobot dataset.
//!
//! Conventions: action `[dx, dy, dz, droll, dpitch, dyaw, gripper]`, translations in
//! `[-1, 1]` scaled by [`SimConfig::max_step`] metres per step, rotations ignored,
//! gripper `> 0` closes and `<= 0` opens (LIBERO: +1 close, -1 open); non-finite
//! components count as 0. Proprio `[x, y, z, 0, 0, 0, gap/2, -gap/2]`. Images HWC RGB
//! `u8`. One env step is one frame; a policy that outputs chunks of 8 actions sees
//! frames 0, 8, 16, ...

pub mod dataset;
pub mod expert;
pub mod reach;
pub mod render;
pub mod tasks;
pub mod world;

mod env;

pub use env::{
    measure_steps_per_second, observe_world, proprio_of, record_expert_episode, Env, Episode,
    Frame, Observation, SimConfig, StepInfo, CAMERA_NAMES,
};
pub use tasks::{task_by_name, Goal, Suite, TaskKind, TaskSpec, UnknownSuite, CUE_FRAMES, TASKS};

/// Every word any instruction can contain (the reaching scenes' too), sorted and without
/// duplicates.
pub fn vocabulary() -> Vec<&'static str> {
    let mut v: Vec<&'static str> = tasks::TASKS
        .iter()
        .flat_map(|t| t.kind.template().split_whitespace())
        .filter(|w| *w != "{}")
        .chain(tasks::PALETTE.iter().map(|(n, _)| *n))
        .chain([reach::VERB])
        .collect();
    v.sort_unstable();
    v.dedup();
    v
}
