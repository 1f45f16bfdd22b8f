//! Task suites, scene generation, instructions and success checks.
//!
//! A [`TaskSpec`] is static data (name, suite, chance level, episode limit). [`build`]
//! samples one episode's scene from a seed: the layout (the gripper's start pose, which
//! object stands on which slot and its jitter, colours) comes from ChaCha stream 0 of the
//! seed and the hidden answer (which object is the target)
//! from stream 1, so that the same layout can be replayed with every answer (that is how
//! the tests prove the memory tasks hide the answer). [`apply_schedule`] drives the
//! scripted cue (lights, cups lowering) as a pure function of the frame index, and
//! [`outcome`] decides success or failure from the world state. Choosing a wrong
//! candidate (pressing a wrong button, lifting a wrong cup, dropping a block into a
//! wrong bowl) ends the episode as a failure; otherwise a policy could just try every
//! candidate and the chance level would mean nothing.

use crate::world::*;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::fmt;
use std::str::FromStr;

pub const RED: Rgb = [0.86, 0.10, 0.08];
pub const GREEN: Rgb = [0.10, 0.72, 0.15];
pub const BLUE: Rgb = [0.10, 0.30, 0.95];
pub const YELLOW: Rgb = [0.95, 0.82, 0.05];
/// Body colour of the identical candidates of the memory tasks.
pub const NEUTRAL: Rgb = [0.80, 0.80, 0.82];
/// Emissive colour of a lit button / flashing bowl.
pub const GLOW: Rgb = [1.0, 0.95, 0.2];

/// Named colours of the fully observable tasks, with their instruction words.
pub const PALETTE: [(&str, Rgb); 4] = [
    ("red", RED),
    ("green", GREEN),
    ("blue", BLUE),
    ("yellow", YELLOW),
];

/// Centre of the fingertip's start pose ...
pub const START_POS: Vec3 = [0.0, -0.2, 0.12];
/// ... and how far the start is drawn from it on each axis. A fixed start would let a
/// policy read the direction to the target off its own position once the first chunk has
/// moved it (behaviour cloning's "copycat" shortcut): trained on such demonstrations, the
/// quickstart's policies fitted the later steps from the proprio alone and the first
/// step not at all, and went straight ahead from the start. The start comes from the
/// layout stream, so it says nothing about a memory task's answer.
pub const START_SPREAD: Vec3 = [0.14, 0.03, 0.02];

/// Frames (from 0) during which a memory task's cue is visible. Exactly one policy step
/// of an 8-action chunk: the first chunk is planned while the cue is up, the second one
/// already has to come from memory.
pub const CUE_FRAMES: usize = 8;

/// Where the signal lamp of `color_match` stands (behind the candidates).
const LAMP_POS: [f32; 2] = [0.0, 0.26];
/// Objects stand on fixed slots, shuffled per episode and jittered by up to
/// [`SLOT_JITTER`] on each axis. A layout is then "which object on which slot" plus a
/// small offset the closed loop has to correct: what a 1-M-parameter policy trained from
/// scratch for minutes on a CPU can learn to see, while the memory tasks stay exactly as
/// hard (identical candidates on every slot, the answer only in the cue). The slot pitch
/// (0.16 m) keeps two bowls (radius 0.07 m) apart at any jitter.
const ROW_SLOTS: [[f32; 2]; 3] = [[-0.16, 0.06], [0.0, 0.06], [0.16, 0.06]];
/// Two rows of two for the four objects of pick and place.
const GRID_SLOTS: [[f32; 2]; 4] = [[-0.12, -0.02], [0.12, -0.02], [-0.12, 0.15], [0.12, 0.15]];
const SLOT_JITTER: f32 = 0.01;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Suite {
    /// Fully observable: the instruction names the target by colour.
    Mdp,
    /// The target is shown only during the first [`CUE_FRAMES`] frames.
    Memory,
}

impl Suite {
    pub const ALL: [Suite; 2] = [Suite::Mdp, Suite::Memory];

    /// The suite's tasks, in a fixed order.
    pub fn tasks(&self) -> Vec<TaskSpec> {
        TASKS.iter().filter(|t| t.suite == *self).copied().collect()
    }

    pub fn name(&self) -> &'static str {
        match self {
            Suite::Mdp => "mdp",
            Suite::Memory => "memory",
        }
    }
}

impl fmt::Display for Suite {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown suite {0:?} (expected \"mdp\" or \"memory\")")]
pub struct UnknownSuite(pub String);

impl FromStr for Suite {
    type Err = UnknownSuite;
    fn from_str(s: &str) -> Result<Suite, UnknownSuite> {
        match s.trim().to_ascii_lowercase().as_str() {
            "mdp" => Ok(Suite::Mdp),
            "memory" => Ok(Suite::Memory),
            _ => Err(UnknownSuite(s.to_string())),
        }
    }
}

/// What a task asks for; decides the scene, the instruction and the expert's skill.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum TaskKind {
    /// "put the {c} block in the {c} bowl": 2 blocks, 2 bowls, 4 distinct colours.
    PickPlace,
    /// "press the {c} button": 3 buttons of distinct colours.
    PressButton,
    /// "lift the {c} cup": 3 cups of distinct colours.
    LiftCup,
    /// "press the button that lit up": 3 identical buttons, one glows during the cue.
    LitButton,
    /// "lift the cup hiding the block": 3 identical cups hover, one above a red block,
    /// and all lower at once to cover it.
    ShellGame,
    /// "put the block in the bowl that flashed": the gripper starts holding a red block;
    /// 3 identical bowls, one glows during the cue.
    FlashBowl,
    /// "press the button with the color of the lamp": red, green and blue buttons; a
    /// lamp shows one of those colours during the cue, then goes dark.
    ColorMatch,
}

impl TaskKind {
    /// Instruction template; each `{}` takes a colour word.
    pub fn template(&self) -> &'static str {
        match self {
            TaskKind::PickPlace => "put the {} block in the {} bowl",
            TaskKind::PressButton => "press the {} button",
            TaskKind::LiftCup => "lift the {} cup",
            TaskKind::LitButton => "press the button that lit up",
            TaskKind::ShellGame => "lift the cup hiding the block",
            TaskKind::FlashBowl => "put the block in the bowl that flashed",
            TaskKind::ColorMatch => "press the button with the color of the lamp",
        }
    }
}

/// Static description of a task.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TaskSpec {
    pub name: &'static str,
    pub suite: Suite,
    pub kind: TaskKind,
    /// Best success rate a policy without memory (current frame, proprio and
    /// instruction only) can reach: 1.0 for fully observable tasks, a uniform guess
    /// among the identical candidates (1 / `num_candidates`) for memory tasks. For the
    /// latter this is a hard bound for any such policy whose open-loop action chunks
    /// are at most `cue_frames` long: the arm is locked during the cue, and afterwards
    /// frames and proprio do not depend on the answer until a candidate is chosen.
    pub chance: f64,
    /// Number of possible hidden answers (`Env::with_answer` takes `0..num_candidates`).
    pub num_candidates: usize,
    /// Frames during which the cue is visible (0 for fully observable tasks).
    pub cue_frames: usize,
    /// Episode limit in env steps; the expert needs well under it.
    pub max_steps: usize,
}

const fn spec(
    name: &'static str,
    suite: Suite,
    kind: TaskKind,
    num_candidates: usize,
    max_steps: usize,
) -> TaskSpec {
    let memory = matches!(suite, Suite::Memory);
    TaskSpec {
        name,
        suite,
        kind,
        chance: if memory {
            1.0 / num_candidates as f64
        } else {
            1.0
        },
        num_candidates,
        cue_frames: if memory { CUE_FRAMES } else { 0 },
        max_steps,
    }
}

/// Every task of every suite.
pub const TASKS: [TaskSpec; 7] = [
    spec("pick_place", Suite::Mdp, TaskKind::PickPlace, 4, 100),
    spec("press_button", Suite::Mdp, TaskKind::PressButton, 3, 50),
    spec("lift_cup", Suite::Mdp, TaskKind::LiftCup, 3, 64),
    spec("lit_button", Suite::Memory, TaskKind::LitButton, 3, 60),
    spec("shell_game", Suite::Memory, TaskKind::ShellGame, 3, 72),
    spec("flash_bowl", Suite::Memory, TaskKind::FlashBowl, 3, 64),
    spec("color_match", Suite::Memory, TaskKind::ColorMatch, 3, 60),
];

/// Look a task up by name.
pub fn task_by_name(name: &str) -> Option<TaskSpec> {
    TASKS.iter().find(|t| t.name == name).copied()
}

/// What has to happen for success, in indices into `World::objects`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Goal {
    Place { block: usize, bowl: usize },
    Press { button: usize },
    Lift { cup: usize },
}

impl Goal {
    /// Indices of the objects the goal names.
    pub fn objects(&self) -> Vec<usize> {
        match *self {
            Goal::Place { block, bowl } => vec![block, bowl],
            Goal::Press { button } => vec![button],
            Goal::Lift { cup } => vec![cup],
        }
    }
}

/// A freshly sampled episode.
pub(crate) struct Setup {
    pub world: World,
    pub goal: Goal,
    pub instruction: String,
    pub answer: usize,
}

/// `n` distinct slots of `slots` in random order, each jittered (see [`ROW_SLOTS`]).
fn slot_positions(rng: &mut ChaCha8Rng, slots: &[[f32; 2]], n: usize) -> Vec<[f32; 2]> {
    let mut order: Vec<usize> = (0..slots.len()).collect();
    order.shuffle(rng);
    order
        .into_iter()
        .take(n)
        .map(|i| {
            let [x, y] = slots[i];
            [
                x + rng.random_range(-SLOT_JITTER..=SLOT_JITTER),
                y + rng.random_range(-SLOT_JITTER..=SLOT_JITTER),
            ]
        })
        .collect()
}

fn objects_at(kinds: &[ObjectKind], pos: &[[f32; 2]], colors: &[Rgb]) -> Vec<Object> {
    kinds
        .iter()
        .zip(pos)
        .zip(colors)
        .map(|((&k, p), &c)| Object::new(k, p[0], p[1], c))
        .collect()
}

fn fill(template: &str, words: &[&str]) -> String {
    let mut s = String::new();
    let mut it = words.iter();
    for (i, part) in template.split("{}").enumerate() {
        if i > 0 {
            s.push_str(it.next().copied().unwrap_or(""));
        }
        s.push_str(part);
    }
    s
}

/// The goal's objects only, with the goal re-indexed into them.
fn only_goal_objects(objects: Vec<Object>, goal: Goal) -> (Vec<Object>, Goal) {
    let objects = goal.objects().iter().map(|&i| objects[i].clone()).collect();
    let goal = match goal {
        Goal::Place { .. } => Goal::Place { block: 0, bowl: 1 },
        Goal::Press { .. } => Goal::Press { button: 0 },
        Goal::Lift { .. } => Goal::Lift { cup: 0 },
    };
    (objects, goal)
}

/// The objects, goal and instruction of one episode, as a task's scene builder samples
/// them (before `target_only` and the cue schedule).
struct TaskScene {
    objects: Vec<Object>,
    goal: Goal,
    instruction: String,
}

/// Sample the scene of `task` for `seed`; `answer` overrides the hidden answer (taken
/// modulo the number of candidates). `target_only` drops a fully observable task's
/// distractors (the same layout otherwise): a scene with one candidate has a first-order
/// signal (where the object is) that a scene whose candidates always fill every slot
/// lacks, since there only the pairing of the instruction's colour with a slot says where
/// to go.
pub(crate) fn build(
    task: &TaskSpec,
    seed: u64,
    answer: Option<usize>,
    max_step: f32,
    target_only: bool,
) -> Setup {
    let mut layout = ChaCha8Rng::seed_from_u64(seed);
    layout.set_stream(0);
    let mut hidden = ChaCha8Rng::seed_from_u64(seed);
    hidden.set_stream(1);
    let n = task.num_candidates.max(1);
    let answer = answer.unwrap_or_else(|| hidden.random_range(0..n)) % n;

    let palette = shuffled_palette(&mut layout);
    let mut gripper = start_gripper(task, &mut layout);
    let scene = match task.kind {
        TaskKind::PickPlace => pick_place(task, &mut layout, &palette, answer),
        TaskKind::PressButton | TaskKind::LiftCup => {
            colored_row(task, &mut layout, &palette, answer)
        }
        TaskKind::LitButton => lit_button(task, &mut layout, answer),
        TaskKind::ShellGame => shell_game(task, &mut layout, answer),
        TaskKind::FlashBowl => flash_bowl(task, &mut layout, answer, &mut gripper),
        TaskKind::ColorMatch => color_match(task, &mut layout, answer),
    };
    let (objects, goal) = if target_only && task.suite == Suite::Mdp {
        only_goal_objects(scene.objects, scene.goal)
    } else {
        (scene.objects, scene.goal)
    };
    let mut world = World {
        gripper,
        objects,
        max_step,
    };
    apply_schedule(task, &mut world, 0, answer);
    Setup {
        world,
        goal,
        instruction: scene.instruction,
        answer,
    }
}

/// [`PALETTE`] in the episode's random order: the fully observable tasks colour their
/// objects by position in it.
fn shuffled_palette(layout: &mut ChaCha8Rng) -> Vec<(&'static str, Rgb)> {
    let mut colors: Vec<usize> = (0..PALETTE.len()).collect();
    colors.shuffle(layout);
    colors.into_iter().map(|c| PALETTE[c]).collect()
}

/// The gripper at its drawn start pose (see [`START_SPREAD`]), open unless the task is
/// about pressing.
fn start_gripper(task: &TaskSpec, layout: &mut ChaCha8Rng) -> Gripper {
    let pos: Vec3 =
        std::array::from_fn(|k| START_POS[k] + layout.random_range(-1.0..=1.0) * START_SPREAD[k]);
    // Pressing is done with a closed gripper; those tasks start closed so that nothing
    // has to happen while the arm is locked during a cue.
    let pressing = matches!(
        task.kind,
        TaskKind::PressButton | TaskKind::LitButton | TaskKind::ColorMatch
    );
    Gripper {
        pos,
        open: if pressing { 0.0 } else { 1.0 },
        held: None,
    }
}

/// Two bowls and two blocks of four distinct colours on the grid; the answer picks the
/// block (`answer / 2`) and the bowl (`answer % 2`).
fn pick_place(
    task: &TaskSpec,
    layout: &mut ChaCha8Rng,
    palette: &[(&'static str, Rgb)],
    answer: usize,
) -> TaskScene {
    use ObjectKind::{Block, Bowl};
    let kinds = [Bowl, Bowl, Block, Block];
    let pos = slot_positions(layout, &GRID_SLOTS, kinds.len());
    let colors: Vec<Rgb> = palette.iter().map(|&(_, c)| c).collect();
    let objects = objects_at(&kinds, &pos, &colors);
    let (block, bowl) = (2 + answer / 2, answer % 2);
    let instruction = fill(task.kind.template(), &[palette[block].0, palette[bowl].0]);
    TaskScene {
        objects,
        goal: Goal::Place { block, bowl },
        instruction,
    }
}

/// Three buttons (press_button) or cups (lift_cup) of distinct colours on the row; the
/// instruction names the answer's colour.
fn colored_row(
    task: &TaskSpec,
    layout: &mut ChaCha8Rng,
    palette: &[(&'static str, Rgb)],
    answer: usize,
) -> TaskScene {
    let (kind, goal) = if task.kind == TaskKind::PressButton {
        (ObjectKind::Button, Goal::Press { button: answer })
    } else {
        (ObjectKind::Cup, Goal::Lift { cup: answer })
    };
    let kinds = [kind; 3];
    let pos = slot_positions(layout, &ROW_SLOTS, kinds.len());
    let colors: Vec<Rgb> = palette[..3].iter().map(|&(_, c)| c).collect();
    TaskScene {
        objects: objects_at(&kinds, &pos, &colors),
        goal,
        instruction: fill(task.kind.template(), &[palette[answer].0]),
    }
}

/// Three identical candidates of `kind` on the row, in [`NEUTRAL`] (the memory tasks'
/// candidates, which only the cue tells apart), and their positions.
fn neutral_row(layout: &mut ChaCha8Rng, kind: ObjectKind) -> (Vec<Object>, Vec<[f32; 2]>) {
    let kinds = [kind; 3];
    let pos = slot_positions(layout, &ROW_SLOTS, kinds.len());
    (objects_at(&kinds, &pos, &[NEUTRAL; 3]), pos)
}

/// Three identical buttons; the answer's glows during the cue.
fn lit_button(task: &TaskSpec, layout: &mut ChaCha8Rng, answer: usize) -> TaskScene {
    let (mut objects, _) = neutral_row(layout, ObjectKind::Button);
    objects.iter_mut().for_each(|o| o.glow = GLOW);
    TaskScene {
        objects,
        goal: Goal::Press { button: answer },
        instruction: task.kind.template().to_string(),
    }
}

/// Three identical cups, the answer's above a red block (the schedule lowers them).
fn shell_game(task: &TaskSpec, layout: &mut ChaCha8Rng, answer: usize) -> TaskScene {
    let (mut objects, pos) = neutral_row(layout, ObjectKind::Cup);
    let p = pos[answer];
    objects.push(Object::new(ObjectKind::Block, p[0], p[1], RED));
    TaskScene {
        objects,
        goal: Goal::Lift { cup: answer },
        instruction: task.kind.template().to_string(),
    }
}

/// Three identical bowls (the answer's glows during the cue) and a red block that the
/// closed `gripper` already holds at its start pose.
fn flash_bowl(
    task: &TaskSpec,
    layout: &mut ChaCha8Rng,
    answer: usize,
    gripper: &mut Gripper,
) -> TaskScene {
    let (mut objects, _) = neutral_row(layout, ObjectKind::Bowl);
    objects.iter_mut().for_each(|o| o.glow = GLOW);
    let start = gripper.pos;
    let mut block = Object::new(ObjectKind::Block, start[0], start[1], RED);
    block.pos[2] = start[2];
    objects.push(block);
    gripper.open = 0.0;
    gripper.held = Some(3);
    TaskScene {
        objects,
        goal: Goal::Place {
            block: 3,
            bowl: answer,
        },
        instruction: task.kind.template().to_string(),
    }
}

/// The three buttons and the signal lamp of `color_match`.
fn color_match(task: &TaskSpec, layout: &mut ChaCha8Rng, answer: usize) -> TaskScene {
    let kinds = [ObjectKind::Button; 3];
    let pos = slot_positions(layout, &ROW_SLOTS, kinds.len());
    // Buttons are always red, green, blue (in random places); the answer is the
    // colour the lamp shows.
    let mut order = [0usize, 1, 2];
    order.shuffle(layout);
    let rgb = order.map(|i| PALETTE[i].1);
    let mut objects = objects_at(&kinds, &pos, &rgb);
    let button = order.iter().position(|&i| i == answer).unwrap_or(0);
    let mut lamp = Object::new(
        ObjectKind::Lamp,
        LAMP_POS[0],
        LAMP_POS[1],
        PALETTE[answer].1,
    );
    lamp.glow = PALETTE[answer].1;
    objects.push(lamp);
    TaskScene {
        objects,
        goal: Goal::Press { button },
        instruction: task.kind.template().to_string(),
    }
}

/// Height of the hovering cups of the shell game at frame `t`: up for the first frames
/// (the block is visible under one of them), lowered together, down from frame 6 on.
fn cup_hover(t: usize) -> f32 {
    0.12 * ((6.0 - t as f32) / 4.0).clamp(0.0, 1.0)
}

/// The objects of `kind`, in scene order.
fn of_kind(objects: &mut [Object], kind: ObjectKind) -> impl Iterator<Item = &mut Object> {
    objects.iter_mut().filter(move |o| o.kind == kind)
}

/// Scripted, answer-driven state for frame `t` (the cue). After the cue phase it leaves
/// nothing behind that depends on the answer.
pub(crate) fn apply_schedule(task: &TaskSpec, world: &mut World, t: usize, answer: usize) {
    let cue = t < task.cue_frames;
    match task.kind {
        TaskKind::LitButton | TaskKind::FlashBowl => {
            let kind = if task.kind == TaskKind::LitButton {
                ObjectKind::Button
            } else {
                ObjectKind::Bowl
            };
            for (i, o) in of_kind(&mut world.objects, kind).enumerate() {
                o.lit = cue && i == answer;
            }
        }
        TaskKind::ColorMatch => {
            for o in of_kind(&mut world.objects, ObjectKind::Lamp) {
                o.lit = cue;
            }
        }
        TaskKind::ShellGame if cue => {
            let held = world.gripper.held;
            for (i, o) in world.objects.iter_mut().enumerate() {
                if o.kind == ObjectKind::Cup && held != Some(i) {
                    o.pos[2] = cup_hover(t);
                }
            }
        }
        _ => {}
    }
}

/// `Some(true)` on success, `Some(false)` once a wrong candidate was chosen, `None`
/// while undecided.
pub(crate) fn outcome(world: &World, goal: &Goal) -> Option<bool> {
    let objs = &world.objects;
    match *goal {
        Goal::Place { block, bowl } => {
            for (i, b) in objs.iter().enumerate() {
                if b.kind != ObjectKind::Block || !world.is_resting(i) {
                    continue;
                }
                for (j, w) in objs.iter().enumerate() {
                    let d = ((b.pos[0] - w.pos[0]).powi(2) + (b.pos[1] - w.pos[1]).powi(2)).sqrt();
                    if w.kind == ObjectKind::Bowl && d < BOWL_INNER_R {
                        return Some(i == block && j == bowl);
                    }
                }
            }
            None
        }
        Goal::Press { button } => {
            if objs[button].pressed {
                return Some(true);
            }
            let wrong = objs
                .iter()
                .any(|o| o.kind == ObjectKind::Button && o.pressed);
            wrong.then_some(false)
        }
        Goal::Lift { cup } => {
            // Only a carried cup counts: during the shell game's cue the cups hover.
            let h = world.gripper.held?;
            (objs[h].kind == ObjectKind::Cup && objs[h].pos[2] > CUP_LIFTED).then_some(h == cup)
        }
    }
}
