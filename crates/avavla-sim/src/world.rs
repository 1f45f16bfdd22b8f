//! World state and contact rules.
//!
//! The world is kinematic: a floating gripper (fingertip point, opening, optional held
//! object) above a table at `z = 0`, plus a few objects (blocks, bowls, buttons, cups,
//! a signal lamp) described by their base centre. There is no rigid-body solver; every
//! interaction is a short, explicit rule in [`World::step`] (grasp when the closing
//! gripper crosses half-open around a graspable part, release when it opens, free
//! objects fall at a fixed speed to their resting height, a button is pressed when the
//! fingertip pushes its cap down). Keeping the rules this simple makes episodes exactly
//! reproducible and the expert's success a matter of geometry, not of tuning.

/// Position in metres: x to the right, y away from the robot, z up (table top at 0).
pub type Vec3 = [f32; 3];
/// Linear RGB in `0..=1`.
pub type Rgb = [f32; 3];

/// Edge length of a (cubic) block.
pub const BLOCK_SIZE: f32 = 0.05;
/// Outer radius of a bowl.
pub const BOWL_R: f32 = 0.07;
/// Inner radius of a bowl: a block whose centre rests inside it counts as in the bowl.
pub const BOWL_INNER_R: f32 = 0.055;
/// Rim height of a bowl.
pub const BOWL_H: f32 = 0.03;
/// Height of a bowl's inner floor (where a dropped block comes to rest).
pub const BOWL_FLOOR: f32 = 0.008;
/// Radius of a button's dark housing.
pub const BUTTON_R: f32 = 0.045;
/// Radius of a button's coloured cap; the fingertip must be within it to press.
pub const BUTTON_CAP_R: f32 = 0.03;
/// Height of the housing.
pub const BUTTON_BASE_H: f32 = 0.012;
/// Cap height above the housing when released / fully pushed in.
pub const BUTTON_CAP_H: f32 = 0.015;
pub const BUTTON_CAP_MIN: f32 = 0.004;
/// The press latches once the cap is pushed at least this far down.
pub const BUTTON_PRESS_DEPTH: f32 = 0.008;
/// Cup (upside-down, opaque) radii at the bottom and the top, and height.
pub const CUP_R_BOTTOM: f32 = 0.045;
pub const CUP_R_TOP: f32 = 0.038;
pub const CUP_H: f32 = 0.08;
/// The knob on top of a cup is what the gripper grasps.
pub const KNOB_R: f32 = 0.015;
pub const KNOB_H: f32 = 0.02;
/// A cup counts as lifted once its base is this high.
pub const CUP_LIFTED: f32 = 0.05;
/// Signal lamp (memory cue): an upright panel, width (x), depth (y), height.
pub const LAMP_W: f32 = 0.12;
pub const LAMP_D: f32 = 0.02;
pub const LAMP_H: f32 = 0.09;

/// Finger geometry: length (z), thickness (x), depth (y); inner gap when fully open.
pub const FINGER_LEN: f32 = 0.05;
pub const FINGER_THICK: f32 = 0.012;
pub const FINGER_DEPTH: f32 = 0.03;
pub const OPEN_GAP: f32 = 0.08;
/// Change of the opening per env step: a full open/close takes four steps.
pub const GRIP_SPEED: f32 = 0.25;
/// Fall speed of released objects, metres per step.
pub const FALL_SPEED: f32 = 0.04;

/// Reachable fingertip box.
pub const BOUNDS_MIN: Vec3 = [-0.3, -0.25, 0.0];
pub const BOUNDS_MAX: Vec3 = [0.3, 0.3, 0.35];

/// Fingertip centre within this horizontal distance of a block / knob centre grasps it.
const GRASP_XY: f32 = 0.02;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ObjectKind {
    Block,
    Bowl,
    Button,
    Cup,
    Lamp,
}

/// One object. `pos` is the centre of its base (its lowest point).
#[derive(Clone, Debug, PartialEq)]
pub struct Object {
    pub kind: ObjectKind,
    pub pos: Vec3,
    /// Body colour (for the lamp: the colour it shows while lit).
    pub color: Rgb,
    /// Glowing (button cap, bowl, lamp top); drawn emissive in `glow`.
    pub lit: bool,
    pub glow: Rgb,
    /// Button: cap height above the housing, `BUTTON_CAP_MIN..=BUTTON_CAP_H`.
    pub cap: f32,
    /// Button: latched once pushed in.
    pub pressed: bool,
}

impl Object {
    pub fn new(kind: ObjectKind, x: f32, y: f32, color: Rgb) -> Object {
        Object {
            kind,
            pos: [x, y, 0.0],
            color,
            lit: false,
            glow: color,
            cap: BUTTON_CAP_H,
            pressed: false,
        }
    }

    fn dist_xy(&self, p: Vec3) -> f32 {
        ((self.pos[0] - p[0]).powi(2) + (self.pos[1] - p[1]).powi(2)).sqrt()
    }

    /// Height of the top of the body (for a cup: without the knob).
    pub fn top(&self) -> f32 {
        self.pos[2]
            + match self.kind {
                ObjectKind::Block => BLOCK_SIZE,
                ObjectKind::Bowl => BOWL_H,
                ObjectKind::Button => BUTTON_BASE_H + self.cap,
                ObjectKind::Cup => CUP_H,
                ObjectKind::Lamp => LAMP_H,
            }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Gripper {
    /// Centre of the fingertips (the lowest point of the gripper).
    pub pos: Vec3,
    /// Opening command state: 1 = fully open, 0 = fully closed.
    pub open: f32,
    /// Index into `World::objects` of the carried object.
    pub held: Option<usize>,
}

impl Gripper {
    /// Inner gap between the fingers: a held object keeps them apart.
    pub fn gap(&self, objects: &[Object]) -> f32 {
        let min = match self.held.map(|i| objects[i].kind) {
            Some(ObjectKind::Block) => BLOCK_SIZE,
            Some(ObjectKind::Cup) => 2.0 * KNOB_R,
            _ => 0.0,
        };
        (self.open * OPEN_GAP).max(min)
    }
}

/// Everything that changes during an episode.
#[derive(Clone, Debug, PartialEq)]
pub struct World {
    pub gripper: Gripper,
    pub objects: Vec<Object>,
    /// Metres per unit of action.
    pub max_step: f32,
}

impl World {
    /// Resting height of a free object at its current xy.
    pub fn rest_height(&self, i: usize) -> f32 {
        let o = &self.objects[i];
        if o.kind != ObjectKind::Block {
            return 0.0;
        }
        let in_bowl = self
            .objects
            .iter()
            .any(|b| b.kind == ObjectKind::Bowl && b.dist_xy(o.pos) < BOWL_INNER_R);
        if in_bowl {
            BOWL_FLOOR
        } else {
            0.0
        }
    }

    /// Whether object `i` is free and at its resting height.
    pub fn is_resting(&self, i: usize) -> bool {
        self.gripper.held != Some(i) && self.objects[i].pos[2] <= self.rest_height(i) + 1e-6
    }

    /// Whether block `i` sits under a resting cup. A covered block is inert (no floor,
    /// not graspable): otherwise a gripper slid sideways into the cup could feel it and
    /// the proprio state would reveal which cup hides it.
    pub fn is_covered(&self, i: usize) -> bool {
        let b = &self.objects[i];
        self.objects.iter().enumerate().any(|(j, c)| {
            c.kind == ObjectKind::Cup
                && self.gripper.held != Some(j)
                && c.pos[2] <= b.pos[2] + 1e-6
                && c.dist_xy(b.pos) < CUP_R_BOTTOM
        })
    }

    /// Lowest fingertip height allowed at `p`: the gripper cannot sink into the table, a
    /// resting cup, a button housing, or (when too closed to straddle it) a block.
    fn floor_at(&self, p: Vec3) -> f32 {
        let held = self.gripper.held;
        let mut floor = match held.map(|i| self.objects[i].kind) {
            // A carried cup hangs below the fingers and must stay above the table.
            Some(ObjectKind::Cup) => CUP_H,
            _ => BOUNDS_MIN[2],
        };
        let gap = self.gripper.gap(&self.objects);
        for (i, o) in self.objects.iter().enumerate() {
            if Some(i) == held {
                continue;
            }
            let f = match o.kind {
                ObjectKind::Cup if o.pos[2] <= 1e-6 && o.dist_xy(p) < CUP_R_TOP => o.top(),
                ObjectKind::Button if o.dist_xy(p) < BUTTON_CAP_R => {
                    o.pos[2] + BUTTON_BASE_H + BUTTON_CAP_MIN
                }
                ObjectKind::Block
                    if gap < BLOCK_SIZE
                        && !self.is_covered(i)
                        && (o.pos[0] - p[0]).abs() < BLOCK_SIZE / 2.0
                        && (o.pos[1] - p[1]).abs() < BLOCK_SIZE / 2.0 =>
                {
                    o.top()
                }
                _ => continue,
            };
            floor = floor.max(f);
        }
        floor
    }

    /// Index of the object a gripper closing at its current pose would grasp.
    fn graspable(&self) -> Option<usize> {
        let p = self.gripper.pos;
        self.objects
            .iter()
            .enumerate()
            .position(|(i, o)| match o.kind {
                ObjectKind::Block => {
                    let dz = p[2] - o.pos[2];
                    o.dist_xy(p) < GRASP_XY && (-0.005..0.03).contains(&dz) && !self.is_covered(i)
                }
                ObjectKind::Cup => {
                    let dz = p[2] - o.top();
                    o.dist_xy(p) < GRASP_XY && (-0.005..0.015).contains(&dz)
                }
                _ => false,
            })
    }

    /// Advance one step. `delta` is the normalised translation in `[-1, 1]` (already
    /// sanitised), `close` the gripper command.
    pub fn step(&mut self, delta: [f32; 3], close: bool) {
        let g_prev = self.gripper.open;
        let p = self.move_gripper(delta, close);
        self.grasp_or_release(g_prev, p);
        self.settle_objects(p);
    }

    /// Opens or closes the gripper by one [`GRIP_SPEED`] towards the command and moves
    /// the fingertip by `delta`, within the bounds and not through a surface; returns the
    /// new fingertip position.
    fn move_gripper(&mut self, delta: [f32; 3], close: bool) -> Vec3 {
        let target = if close { 0.0 } else { 1.0 };
        let g = &mut self.gripper;
        g.open = if target > g.open {
            (g.open + GRIP_SPEED).min(1.0)
        } else {
            (g.open - GRIP_SPEED).max(0.0)
        };

        let prev_z = self.gripper.pos[2];
        let mut p = self.gripper.pos;
        for k in 0..3 {
            p[k] = (p[k] + delta[k] * self.max_step).clamp(BOUNDS_MIN[k], BOUNDS_MAX[k]);
        }
        // A surface stops a descent from above; a gripper already below it (fingers
        // around a block, or having slid in sideways) is not pushed up, which would be a
        // teleport.
        p[2] = p[2].max(self.floor_at(p).min(prev_z));
        self.gripper.pos = p;
        p
    }

    /// Grasps as the gripper closes past half-open (it was `g_prev` open before this
    /// step), releases as it opens, and carries the held object to the fingertip `p`.
    fn grasp_or_release(&mut self, g_prev: f32, p: Vec3) {
        // Grasp on the closing edge only, so that an already-closed gripper sweeping over
        // a block does not pick it up.
        if self.gripper.held.is_none() && g_prev >= 0.5 && self.gripper.open < 0.5 {
            self.gripper.held = self.graspable();
        }
        if self.gripper.held.is_some() && self.gripper.open >= 0.5 {
            self.gripper.held = None;
        }
        if let Some(i) = self.gripper.held {
            let o = &mut self.objects[i];
            o.pos = match o.kind {
                ObjectKind::Cup => [p[0], p[1], p[2] - CUP_H],
                _ => p,
            };
        }
    }

    /// Free blocks and cups fall towards their resting height; a button's cap follows a
    /// fingertip at `p` pushing it down, and latches as pressed once pushed deep enough.
    fn settle_objects(&mut self, p: Vec3) {
        for i in 0..self.objects.len() {
            let o = &self.objects[i];
            match o.kind {
                ObjectKind::Block | ObjectKind::Cup if self.gripper.held != Some(i) => {
                    let rest = self.rest_height(i);
                    let o = &mut self.objects[i];
                    if o.pos[2] > rest {
                        o.pos[2] = (o.pos[2] - FALL_SPEED).max(rest);
                    }
                }
                ObjectKind::Button => {
                    let inside = o.dist_xy(p) < BUTTON_CAP_R;
                    let base = o.pos[2] + BUTTON_BASE_H;
                    let o = &mut self.objects[i];
                    o.cap = if inside {
                        (p[2] - base).clamp(BUTTON_CAP_MIN, BUTTON_CAP_H)
                    } else {
                        BUTTON_CAP_H
                    };
                    if o.cap <= BUTTON_CAP_H - BUTTON_PRESS_DEPTH {
                        o.pressed = true;
                    }
                }
                _ => {}
            }
        }
    }
}
