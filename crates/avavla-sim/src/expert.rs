//! Scripted experts.
//!
//! The expert reads the privileged state (object positions, the goal) and keeps no state
//! of its own, so its action is a deterministic function of the world and the frame
//! index. Three skills cover all tasks: place (grasp a block, carry it over a bowl,
//! open), press (descend onto a button cap with the gripper closed) and lift (grasp a
//! cup's knob, raise it). Motion is a saturated proportional step toward a moving
//! set-point on a "funnel" (the allowed height shrinks with the horizontal distance to
//! the goal), which gives straight, smooth approaches that end exactly on the goal.
//! During a memory task's cue phase (when the env locks the arm) the expert's label is
//! "hold still" with the gripper as it starts, so its first chunk carries nothing about
//! the answer.

use crate::tasks::{Goal, TaskKind, TaskSpec};
use crate::world::*;

/// Heights the fingertip cruises at while travelling, per skill.
const CRUISE_PLACE: f32 = 0.12;
const CRUISE_PRESS: f32 = 0.10;
const CRUISE_LIFT: f32 = 0.15;
/// Height gained per metre of horizontal distance on the approach funnel.
const FUNNEL: f32 = 1.5;
/// Fingertip height when grasping a block, and when releasing one over a bowl.
const GRASP_Z: f32 = 0.005;
const RELEASE_Z: f32 = 0.05;
/// Height a cup is carried to.
const LIFT_Z: f32 = 0.18;
const TOL: f32 = 1e-3;

const OPEN: f32 = -1.0;
const CLOSE: f32 = 1.0;

fn action(v: [f32; 3], grip: f32) -> [f32; 7] {
    [v[0], v[1], v[2], 0.0, 0.0, 0.0, grip]
}

/// Normalised step toward `target`, saturated uniformly so the path stays straight.
fn toward(world: &World, target: Vec3) -> [f32; 3] {
    let p = world.gripper.pos;
    let s = world.max_step.max(1e-6);
    let v = [
        (target[0] - p[0]) / s,
        (target[1] - p[1]) / s,
        (target[2] - p[2]) / s,
    ];
    let m = v.iter().fold(0.0f32, |m, x| m.max(x.abs()));
    if m > 1.0 {
        v.map(|x| x / m)
    } else {
        v
    }
}

fn dist_xy(a: Vec3, b: Vec3) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// Step along the funnel that ends at `goal`.
fn approach(world: &World, goal: Vec3, cruise: f32) -> [f32; 3] {
    let p = world.gripper.pos;
    let lift = (cruise - goal[2]).max(0.0);
    let z = goal[2] + (dist_xy(p, goal) * FUNNEL).min(lift);
    toward(world, [goal[0], goal[1], z])
}

fn reached(world: &World, goal: Vec3) -> bool {
    let p = world.gripper.pos;
    dist_xy(p, goal) < TOL && (p[2] - goal[2]).abs() < TOL
}

/// Close at the grasp pose; a gripper that arrived (or ended up) closed without a grasp
/// opens first, since only the closing edge grasps.
fn grasp_at(world: &World, goal: Vec3, cruise: f32) -> [f32; 7] {
    if reached(world, goal) {
        let g = if world.gripper.open >= 0.5 {
            CLOSE
        } else {
            OPEN
        };
        action([0.0; 3], g)
    } else {
        action(approach(world, goal, cruise), OPEN)
    }
}

fn place(world: &World, block: usize, bowl: usize) -> [f32; 7] {
    let g = &world.gripper;
    let b = &world.objects[block];
    match g.held {
        Some(h) if h == block => {
            let w = world.objects[bowl].pos;
            let goal = [w[0], w[1], RELEASE_Z];
            if reached(world, goal) {
                action([0.0; 3], OPEN)
            } else {
                action(approach(world, goal, CRUISE_PLACE), CLOSE)
            }
        }
        Some(_) => action([0.0; 3], OPEN),
        // Released and still falling: wait for it to land.
        None if !world.is_resting(block) => action([0.0; 3], OPEN),
        None => {
            let goal = [b.pos[0], b.pos[1], b.pos[2] + GRASP_Z];
            grasp_at(world, goal, CRUISE_PLACE)
        }
    }
}

fn press(world: &World, button: usize) -> [f32; 7] {
    let b = world.objects[button].pos;
    // Aim below the fully pushed-in cap; the cap's floor stops the fingertip.
    let goal = [b[0], b[1], b[2] + BUTTON_BASE_H];
    action(approach(world, goal, CRUISE_PRESS), CLOSE)
}

fn lift(world: &World, cup: usize) -> [f32; 7] {
    let g = &world.gripper;
    match g.held {
        Some(h) if h == cup => {
            let p = g.pos;
            action(toward(world, [p[0], p[1], LIFT_Z]), CLOSE)
        }
        Some(_) => action([0.0; 3], OPEN),
        None => {
            let c = &world.objects[cup];
            grasp_at(world, [c.pos[0], c.pos[1], c.top()], CRUISE_LIFT)
        }
    }
}

/// The expert's action for frame `t`.
pub(crate) fn act(task: &TaskSpec, world: &World, goal: &Goal, t: usize) -> [f32; 7] {
    if t < task.cue_frames {
        // The arm is locked anyway; the label is the same for every answer: keep still,
        // keep the gripper as it starts (closed for pressing and for the held block).
        let grip = match task.kind {
            TaskKind::ShellGame | TaskKind::LiftCup | TaskKind::PickPlace => OPEN,
            _ => CLOSE,
        };
        return action([0.0; 3], grip);
    }
    match *goal {
        Goal::Place { block, bowl } => place(world, block, bowl),
        Goal::Press { button } => press(world, button),
        Goal::Lift { cup } => lift(world, cup),
    }
}
