//! The episode driver: [`Env`] ties a task, a sampled world, the cue schedule, the
//! success check and the two cameras together behind a small step/observe API, and
//! [`record_expert_episode`] rolls the scripted expert out into a demonstration.

use crate::expert;
use crate::render::{build_scene, render, render_labels, Camera, Label, MASK_THIRD, MASK_WRIST};
use crate::tasks::{self, Goal, TaskSpec};
use crate::world::World;
use serde::{Deserialize, Serialize};

/// Camera names, in the order of `Observation::images`.
pub const CAMERA_NAMES: [&str; 2] = ["image", "wrist_image"];

/// Simulator settings shared by all tasks.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SimConfig {
    /// Width and height of both camera images, in pixels.
    pub image_size: usize,
    /// Metres the fingertip moves per env step for an action component of 1.
    pub max_step: f32,
    /// Supersampling factor per axis (1 = none): smooths edges so that sub-pixel motion
    /// shows as gradual colour change instead of jumps.
    pub supersample: usize,
    /// Fully observable tasks only: the scene holds just the objects the goal names (the
    /// target block and bowl, button or cup), no distractors. See [`crate::tasks`].
    #[serde(default)]
    pub target_only: bool,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            image_size: 64,
            max_step: 0.02,
            supersample: 2,
            target_only: false,
        }
    }
}

/// What a policy sees at one frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Observation {
    /// One `size x size x 3` HWC RGB image per camera, in [`CAMERA_NAMES`] order.
    pub images: Vec<Vec<u8>>,
    /// LIBERO-style state: fingertip position (3, metres), axis-angle (3, always zero:
    /// the gripper never rotates), finger positions (2: `+gap/2`, `-gap/2`, metres,
    /// about 0.04 / -0.04 when open).
    pub proprio: [f32; 8],
    pub image_size: usize,
}

/// The proprio state of `world` (see [`Observation::proprio`]).
pub fn proprio_of(world: &World) -> [f32; 8] {
    let g = &world.gripper;
    let half = g.gap(&world.objects) / 2.0;
    [g.pos[0], g.pos[1], g.pos[2], 0.0, 0.0, 0.0, half, -half]
}

/// The two cameras with their masks, in [`CAMERA_NAMES`] order.
fn cameras(world: &World) -> [(Camera, u8); 2] {
    [
        (Camera::third_person(), MASK_THIRD),
        (Camera::wrist(world.gripper.pos), MASK_WRIST),
    ]
}

/// Both cameras' images of `world` and its proprio state.
pub fn observe_world(world: &World, cfg: &SimConfig) -> Observation {
    let scene = build_scene(world);
    let size = cfg.image_size.max(1);
    let ss = cfg.supersample.clamp(1, 8);
    let [third, wrist] = cameras(world).map(|(cam, mask)| render(&scene, &cam, mask, size, ss));
    Observation {
        images: vec![third, wrist],
        proprio: proprio_of(world),
        image_size: size,
    }
}

/// Result of one [`Env::step`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct StepInfo {
    /// Frame index after the step (number of steps taken).
    pub t: usize,
    pub success: bool,
    /// A wrong candidate was chosen; the episode is over.
    pub failed: bool,
    /// Success, failure, or the step limit reached.
    pub done: bool,
}

/// One episode of one task.
#[derive(Clone, Debug)]
pub struct Env {
    task: TaskSpec,
    cfg: SimConfig,
    seed: u64,
    answer: usize,
    world: World,
    goal: Goal,
    instruction: String,
    t: usize,
    outcome: Option<bool>,
}

impl Env {
    /// A new episode; the layout and the hidden answer are drawn from `seed`.
    pub fn new(task: &TaskSpec, seed: u64, cfg: &SimConfig) -> Env {
        Env::build(task, seed, cfg, None)
    }

    /// Same layout as `Env::new(task, seed, cfg)` but with the hidden answer forced to
    /// `answer % task.num_candidates` (which object is the target). Used to check that
    /// the answer leaves no trace after the cue, and to balance evaluations.
    pub fn with_answer(task: &TaskSpec, seed: u64, cfg: &SimConfig, answer: usize) -> Env {
        Env::build(task, seed, cfg, Some(answer))
    }

    fn build(task: &TaskSpec, seed: u64, cfg: &SimConfig, answer: Option<usize>) -> Env {
        let max_step = if cfg.max_step.is_finite() && cfg.max_step > 0.0 {
            cfg.max_step
        } else {
            SimConfig::default().max_step
        };
        let s = tasks::build(task, seed, answer, max_step, cfg.target_only);
        Env {
            task: *task,
            cfg: cfg.clone(),
            seed,
            answer: s.answer,
            world: s.world,
            goal: s.goal,
            instruction: s.instruction,
            t: 0,
            outcome: None,
        }
    }

    pub fn instruction(&self) -> &str {
        &self.instruction
    }
    pub fn task(&self) -> &TaskSpec {
        &self.task
    }
    pub fn seed(&self) -> u64 {
        self.seed
    }
    /// The hidden answer, `0..task.num_candidates`.
    pub fn answer(&self) -> usize {
        self.answer
    }
    /// Frame index: number of steps taken so far.
    pub fn t(&self) -> usize {
        self.t
    }
    /// Privileged state (for experts, debugging and tests).
    pub fn world(&self) -> &World {
        &self.world
    }
    pub fn goal(&self) -> Goal {
        self.goal
    }
    /// Whether the current frame still shows the memory cue.
    pub fn in_cue_phase(&self) -> bool {
        self.t < self.task.cue_frames
    }
    pub fn is_success(&self) -> bool {
        self.outcome == Some(true)
    }
    pub fn is_failed(&self) -> bool {
        self.outcome == Some(false)
    }
    pub fn is_done(&self) -> bool {
        self.outcome.is_some() || self.t >= self.task.max_steps
    }

    fn info(&self) -> StepInfo {
        StepInfo {
            t: self.t,
            success: self.is_success(),
            failed: self.is_failed(),
            done: self.is_done(),
        }
    }

    pub fn proprio(&self) -> [f32; 8] {
        proprio_of(&self.world)
    }

    /// Render both cameras and read the proprio state.
    pub fn observe(&self) -> Observation {
        observe_world(&self.world, &self.cfg)
    }

    /// Which patches of a `grid x grid` split of each camera image (cameras in
    /// [`CAMERA_NAMES`] order, patches row-major) show anything task-relevant, from the
    /// simulator's own segmentation ([`render_labels`] at the supersampled resolution the
    /// images are filtered from): the objects the goal names, the cues (objects of a kind
    /// the goal does not name: `color_match`'s lamp, the shell game's block) and the
    /// gripper. A patch counts when any of its samples does. For measuring where a
    /// policy looks; nothing a policy may be trained on.
    pub fn relevant_patches(&self, grid: usize) -> Vec<Vec<bool>> {
        let world = &self.world;
        let named = self.goal.objects();
        let named_kinds: Vec<_> = named.iter().map(|&i| world.objects[i].kind).collect();
        let relevant = |label: Label| match label {
            Label::Gripper => true,
            Label::Object(i) => named.contains(&i) || !named_kinds.contains(&world.objects[i].kind),
            Label::Scenery => false,
        };
        let scene = build_scene(world);
        let n = self.cfg.image_size.max(1) * self.cfg.supersample.clamp(1, 8);
        let grid = grid.clamp(1, n);
        cameras(world)
            .iter()
            .map(|(cam, mask)| {
                let labels = render_labels(&scene, cam, *mask, n);
                let mut patches = vec![false; grid * grid];
                for (p, &label) in labels.iter().enumerate() {
                    if relevant(label) {
                        let (y, x) = (p / n, p % n);
                        patches[(y * grid / n) * grid + x * grid / n] = true;
                    }
                }
                patches
            })
            .collect()
    }

    /// Apply one 7-D action `[dx, dy, dz, droll, dpitch, dyaw, gripper]`.
    ///
    /// `dx..dz` are normalised: each is clipped to `[-1, 1]` and scaled by
    /// `SimConfig::max_step` metres. Rotations are ignored. Gripper (LIBERO convention):
    /// `> 0` closes, `<= 0` opens (-1 = open, +1 = close). Non-finite components count
    /// as 0, so no input can panic or corrupt the state. During a memory task's cue
    /// phase (`in_cue_phase()`) the action is ignored: the arm is locked. Once the
    /// episode is done the world is frozen and `step` only reports the final result.
    pub fn step(&mut self, action: &[f32; 7]) -> StepInfo {
        if self.is_done() {
            return self.info();
        }
        let a = action.map(|v| {
            if v.is_finite() {
                v.clamp(-1.0, 1.0)
            } else {
                0.0
            }
        });
        // The arm is locked while a memory cue is up: whatever a policy does with the
        // chunk it plans from the cue frame, it cannot park the answer in the arm's
        // pose or the gripper, so chance really bounds a memoryless policy.
        if !self.in_cue_phase() {
            self.world.step([a[0], a[1], a[2]], a[6] > 0.0);
        }
        self.t += 1;
        tasks::apply_schedule(&self.task, &mut self.world, self.t, self.answer);
        self.outcome = tasks::outcome(&self.world, &self.goal);
        self.info()
    }

    /// The scripted expert's action for the current frame (see the `expert` module).
    pub fn expert_action(&self) -> [f32; 7] {
        expert::act(&self.task, &self.world, &self.goal, self.t)
    }
}

/// One recorded frame: the observation at frame `t` and the action taken from it.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    pub images: Vec<Vec<u8>>,
    pub proprio: [f32; 8],
    pub action: [f32; 7],
}

/// A demonstration. `frames[t]` is the observation before step `t`; the final
/// observation after the last action is not included (it has no action).
#[derive(Clone, Debug)]
pub struct Episode {
    pub task: &'static str,
    pub seed: u64,
    pub answer: usize,
    pub instruction: String,
    pub image_size: usize,
    pub frames: Vec<Frame>,
    pub success: bool,
}

/// Roll the scripted expert out from `Env::new(task, seed, cfg)` until the episode ends.
pub fn record_expert_episode(task: &TaskSpec, seed: u64, cfg: &SimConfig) -> Episode {
    Env::new(task, seed, cfg).record_expert()
}

impl Env {
    /// Rolls the scripted expert out from this environment's current state until the
    /// episode ends (for example from [`Env::with_answer`], a forced hidden answer).
    pub fn record_expert(mut self) -> Episode {
        let mut frames = Vec::new();
        while !self.is_done() {
            let obs = self.observe();
            let action = self.expert_action();
            frames.push(Frame {
                images: obs.images,
                proprio: obs.proprio,
                action,
            });
            self.step(&action);
        }
        Episode {
            task: self.task.name,
            seed: self.seed,
            answer: self.answer,
            instruction: self.instruction.clone(),
            image_size: self.cfg.image_size.max(1),
            frames,
            success: self.is_success(),
        }
    }
}

/// Env steps per second of `Env::step` + `Env::observe` (both cameras), driving the
/// expert through `episodes` episodes of every task. Run it in release mode.
pub fn measure_steps_per_second(cfg: &SimConfig, episodes: usize) -> f64 {
    let start = std::time::Instant::now();
    let mut steps = 0usize;
    let mut sink = 0u64;
    for task in tasks::TASKS.iter() {
        for seed in 0..episodes as u64 {
            let mut env = Env::new(task, seed, cfg);
            while !env.is_done() {
                let obs = env.observe();
                sink = sink.wrapping_add(obs.images[0][0] as u64 + obs.images[1][0] as u64);
                let a = env.expert_action();
                env.step(&a);
                steps += 1;
            }
        }
    }
    std::hint::black_box(sink);
    steps as f64 / start.elapsed().as_secs_f64().max(1e-9)
}
