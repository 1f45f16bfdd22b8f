//! Reaching scenes, for pretraining: not an evaluation task.
//!
//! Two to four objects of any kind (block, bowl, button, cup), each in a different colour
//! of [`PALETTE`], stand anywhere on the table (not on the evaluation tasks' slots), the
//! fingertip starts where the tasks start it, and the instruction names one object by
//! colour and kind ("reach the red cup"). What a pretraining on these scenes can learn is
//! the skill every fully observable task needs (find the object the instruction names,
//! among others, and where it lies from the gripper), without the evaluation tasks'
//! layouts, object sets or verbs.

use crate::tasks::PALETTE;
use crate::world::*;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The instruction's verb (the evaluation tasks never use it).
pub const VERB: &str = "reach";
/// Where objects may stand (centre of the base, metres): the table in front of the lamp.
const X_RANGE: f32 = 0.22;
const Y_RANGE: [f32; 2] = [-0.06, 0.2];
/// The fingertip's box: the tasks' start region and everything an episode passes through
/// on its way to an object.
const GRIPPER_MIN: Vec3 = [-0.25, -0.23, 0.02];
const GRIPPER_MAX: Vec3 = [0.25, 0.2, 0.14];
/// Smallest distance between two objects' centres (two bowls just apart).
const MIN_GAP: f32 = 0.15;

/// One sampled scene.
#[derive(Clone, Debug)]
pub struct ReachScene {
    pub world: World,
    /// Index into `world.objects` of the object the instruction names.
    pub target: usize,
    pub instruction: String,
}

fn kind_word(kind: ObjectKind) -> &'static str {
    match kind {
        ObjectKind::Block => "block",
        ObjectKind::Bowl => "bowl",
        ObjectKind::Button => "button",
        ObjectKind::Cup => "cup",
        ObjectKind::Lamp => "lamp",
    }
}

/// The scene of `seed` (`max_step` as in [`crate::SimConfig`]).
pub fn reach_scene(seed: u64, max_step: f32) -> ReachScene {
    use ObjectKind::*;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = rng.random_range(2..=4);
    let mut colours: Vec<usize> = (0..PALETTE.len()).collect();
    colours.shuffle(&mut rng);
    let mut objects: Vec<Object> = Vec::with_capacity(n);
    while objects.len() < n {
        let x = rng.random_range(-X_RANGE..=X_RANGE);
        let y = rng.random_range(Y_RANGE[0]..=Y_RANGE[1]);
        let free = objects
            .iter()
            .all(|o| (o.pos[0] - x).hypot(o.pos[1] - y) >= MIN_GAP);
        if free {
            let kind = [Block, Bowl, Button, Cup][rng.random_range(0..4)];
            let colour = PALETTE[colours[objects.len()]].1;
            objects.push(Object::new(kind, x, y, colour));
        }
    }
    let target = rng.random_range(0..n);
    let instruction = format!(
        "{VERB} the {} {}",
        PALETTE[colours[target]].0,
        kind_word(objects[target].kind)
    );
    let pos = std::array::from_fn(|k| rng.random_range(GRIPPER_MIN[k]..=GRIPPER_MAX[k]));
    let gripper = Gripper {
        pos,
        open: if rng.random_bool(0.5) { 1.0 } else { 0.0 },
        held: None,
    };
    ReachScene {
        world: World {
            gripper,
            objects,
            max_step,
        },
        target,
        instruction,
    }
}
