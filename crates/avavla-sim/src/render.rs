//! Hand-written software rasteriser.
//!
//! [`build_scene`] turns a [`World`] into flat-shaded triangles (boxes, cylinders and
//! frusta as 16-gon prisms, discs, annuli), each with a Lambert shade baked in once per
//! frame and a mask saying which cameras see it. [`render`] projects them through a
//! pinhole [`Camera`], clips against the near plane, culls back faces and fills a
//! z-buffer (depth compared as 1/z, which is exact under perspective), optionally
//! supersampled and box-filtered down. Everything is plain `f32` arithmetic in a fixed
//! order, so a given world renders to byte-identical images on the same build.
//! The gripper casts a dark blob "shadow" on the table: without it, height is hard to
//! judge from a single 64x64 third-person frame.

use crate::world::*;
use std::sync::OnceLock;

/// Seen by the third-person camera.
pub const MASK_THIRD: u8 = 1;
/// Seen by the wrist camera (the palm and arm are behind it, so they are not).
pub const MASK_WRIST: u8 = 2;
const BOTH: u8 = MASK_THIRD | MASK_WRIST;

pub const BACKGROUND: Rgb = [0.10, 0.10, 0.13];
pub const TABLE: Rgb = [0.47, 0.39, 0.30];
const SHADOW: Rgb = [0.25, 0.21, 0.16];
const HOUSING: Rgb = [0.16, 0.16, 0.18];
const LAMP_BODY: Rgb = [0.16, 0.16, 0.18];
/// Colour of the lamp's face while it is dark.
pub const LAMP_OFF: Rgb = [0.30, 0.30, 0.30];
const FINGER: Rgb = [0.62, 0.62, 0.68];
const PALM: Rgb = [0.24, 0.24, 0.28];

const AMBIENT: f32 = 0.45;
const DIFFUSE: f32 = 0.6;
const SEGMENTS: usize = 16;
const NEAR: f32 = 0.01;

fn light() -> Vec3 {
    normalize([0.35, -0.45, 0.82])
}

fn circle() -> &'static [(f32, f32); SEGMENTS + 1] {
    static C: OnceLock<[(f32, f32); SEGMENTS + 1]> = OnceLock::new();
    C.get_or_init(|| {
        let mut c = [(0.0, 0.0); SEGMENTS + 1];
        for (k, e) in c.iter_mut().enumerate() {
            let a = (k % SEGMENTS) as f32 * std::f32::consts::TAU / SEGMENTS as f32;
            *e = (a.cos(), a.sin());
        }
        c
    })
}

fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn dot(a: Vec3, b: Vec3) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
fn normalize(a: Vec3) -> Vec3 {
    let n = dot(a, a).sqrt().max(1e-12);
    [a[0] / n, a[1] / n, a[2] / n]
}

/// One flat-shaded triangle with its outward normal (for culling).
#[derive(Clone, Copy, Debug)]
pub struct Tri {
    pub v: [Vec3; 3],
    pub n: Vec3,
    pub rgb: [u8; 3],
    pub mask: u8,
    /// What the triangle belongs to (see [`Label`]): the segmentation [`render_labels`]
    /// draws.
    pub label: Label,
}

/// What a pixel shows, for the simulator's own segmentation ([`render_labels`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Label {
    /// Background, table, the gripper's shadow.
    #[default]
    Scenery,
    /// `World::objects[i]`.
    Object(usize),
    /// Fingers and palm.
    Gripper,
}

/// Triangles of one frame, shared by both cameras.
#[derive(Clone, Debug, Default)]
pub struct Scene {
    pub tris: Vec<Tri>,
    /// The label the next triangles get.
    label: Label,
}

fn shade(rgb: Rgb, n: Vec3, emissive: bool) -> [u8; 3] {
    let f = if emissive {
        1.0
    } else {
        AMBIENT + DIFFUSE * dot(n, light()).max(0.0)
    };
    rgb.map(|c| ((c * f).clamp(0.0, 1.0) * 255.0).round() as u8)
}

impl Scene {
    fn quad(&mut self, q: [Vec3; 4], n: Vec3, rgb: Rgb, emissive: bool, mask: u8) {
        let rgb = shade(rgb, n, emissive);
        let label = self.label;
        self.tris.push(Tri {
            v: [q[0], q[1], q[2]],
            n,
            rgb,
            mask,
            label,
        });
        self.tris.push(Tri {
            v: [q[0], q[2], q[3]],
            n,
            rgb,
            mask,
            label,
        });
    }

    /// Axis-aligned box; the bottom face is never visible and is left out.
    fn cuboid(&mut self, lo: Vec3, hi: Vec3, rgb: Rgb, mask: u8) {
        let [x0, y0, z0] = lo;
        let [x1, y1, z1] = hi;
        let q = |s: &mut Scene, q, n| s.quad(q, n, rgb, false, mask);
        q(
            self,
            [[x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]],
            [0.0, 0.0, 1.0],
        );
        q(
            self,
            [[x0, y0, z0], [x1, y0, z0], [x1, y0, z1], [x0, y0, z1]],
            [0.0, -1.0, 0.0],
        );
        q(
            self,
            [[x0, y1, z0], [x1, y1, z0], [x1, y1, z1], [x0, y1, z1]],
            [0.0, 1.0, 0.0],
        );
        q(
            self,
            [[x0, y0, z0], [x0, y1, z0], [x0, y1, z1], [x0, y0, z1]],
            [-1.0, 0.0, 0.0],
        );
        q(
            self,
            [[x1, y0, z0], [x1, y1, z0], [x1, y1, z1], [x1, y0, z1]],
            [1.0, 0.0, 0.0],
        );
    }

    /// Side wall of a (possibly tapered) cylinder; `inward` flips it to be seen from
    /// inside (a bowl's inner wall).
    #[allow(clippy::too_many_arguments)]
    fn wall(
        &mut self,
        c: [f32; 2],
        z0: f32,
        z1: f32,
        r0: f32,
        r1: f32,
        rgb: Rgb,
        emissive: bool,
        inward: bool,
        mask: u8,
    ) {
        let cs = circle();
        let s = if inward { -1.0 } else { 1.0 };
        for k in 0..SEGMENTS {
            let (c0, s0) = cs[k];
            let (c1, s1) = cs[k + 1];
            let m = normalize([c0 + c1, s0 + s1, 0.0]);
            let n = normalize([s * m[0] * (z1 - z0), s * m[1] * (z1 - z0), s * (r0 - r1)]);
            self.quad(
                [
                    [c[0] + r0 * c0, c[1] + r0 * s0, z0],
                    [c[0] + r0 * c1, c[1] + r0 * s1, z0],
                    [c[0] + r1 * c1, c[1] + r1 * s1, z1],
                    [c[0] + r1 * c0, c[1] + r1 * s0, z1],
                ],
                n,
                rgb,
                emissive,
                mask,
            );
        }
    }

    /// Upward-facing disc (`r_in == 0`) or annulus at height `z`.
    #[allow(clippy::too_many_arguments)]
    fn ring(
        &mut self,
        c: [f32; 2],
        z: f32,
        r_in: f32,
        r_out: f32,
        rgb: Rgb,
        emissive: bool,
        mask: u8,
    ) {
        let cs = circle();
        let n = [0.0, 0.0, 1.0];
        let col = shade(rgb, n, emissive);
        for k in 0..SEGMENTS {
            let (c0, s0) = cs[k];
            let (c1, s1) = cs[k + 1];
            let o0 = [c[0] + r_out * c0, c[1] + r_out * s0, z];
            let o1 = [c[0] + r_out * c1, c[1] + r_out * s1, z];
            if r_in <= 0.0 {
                self.tris.push(Tri {
                    v: [[c[0], c[1], z], o0, o1],
                    n,
                    rgb: col,
                    mask,
                    label: self.label,
                });
            } else {
                let i0 = [c[0] + r_in * c0, c[1] + r_in * s0, z];
                let i1 = [c[0] + r_in * c1, c[1] + r_in * s1, z];
                self.quad([i0, o0, o1, i1], n, rgb, emissive, mask);
            }
        }
    }

    /// One object's triangles. A lit bowl, button cap or lamp face shows its glow
    /// colour, emissive (unaffected by the light).
    fn object(&mut self, o: &Object) {
        let c = [o.pos[0], o.pos[1]];
        let z = o.pos[2];
        let lit = o.lit;
        let body = if lit { o.glow } else { o.color };
        match o.kind {
            ObjectKind::Block => self.block(c, z, o.color),
            ObjectKind::Bowl => self.bowl(c, z, body, lit),
            ObjectKind::Button => self.button(c, z, o.cap, body, lit),
            ObjectKind::Cup => self.cup(c, z, o.color),
            ObjectKind::Lamp => self.lamp(c, z, o.glow, lit),
        }
    }

    /// A cube standing on its base centre `c` at height `z`.
    fn block(&mut self, c: [f32; 2], z: f32, color: Rgb) {
        let h = BLOCK_SIZE / 2.0;
        self.cuboid(
            [c[0] - h, c[1] - h, z],
            [c[0] + h, c[1] + h, z + BLOCK_SIZE],
            color,
            BOTH,
        );
    }

    /// Outer wall, rim, inner wall (darker) and floor.
    fn bowl(&mut self, c: [f32; 2], z: f32, body: Rgb, lit: bool) {
        let inner = body.map(|v| v * 0.8);
        self.wall(c, z, z + BOWL_H, BOWL_R, BOWL_R, body, lit, false, BOTH);
        self.ring(c, z + BOWL_H, BOWL_INNER_R, BOWL_R, body, lit, BOTH);
        let (zf, zt) = (z + BOWL_FLOOR, z + BOWL_H);
        self.wall(
            c,
            zf,
            zt,
            BOWL_INNER_R,
            BOWL_INNER_R,
            inner,
            lit,
            true,
            BOTH,
        );
        self.ring(c, zf, 0.0, BOWL_INNER_R, inner, lit, BOTH);
    }

    /// The dark housing and, on top, the cap standing `cap` above it.
    fn button(&mut self, c: [f32; 2], z: f32, cap: f32, body: Rgb, lit: bool) {
        let zb = z + BUTTON_BASE_H;
        self.wall(c, z, zb, BUTTON_R, BUTTON_R, HOUSING, false, false, BOTH);
        self.ring(c, zb, BUTTON_CAP_R, BUTTON_R, HOUSING, false, BOTH);
        let zc = zb + cap;
        let (r0, r1) = (BUTTON_CAP_R, BUTTON_CAP_R * 0.9);
        self.wall(c, zb, zc, r0, r1, body, lit, false, BOTH);
        self.ring(c, zc, 0.0, r1, body, lit, BOTH);
    }

    /// An upside-down tapered cup with the (darker) knob the gripper grasps.
    fn cup(&mut self, c: [f32; 2], z: f32, color: Rgb) {
        let zt = z + CUP_H;
        let knob = color.map(|v| v * 0.7);
        self.wall(c, z, zt, CUP_R_BOTTOM, CUP_R_TOP, color, false, false, BOTH);
        self.ring(c, zt, 0.0, CUP_R_TOP, color, false, BOTH);
        self.wall(c, zt, zt + KNOB_H, KNOB_R, KNOB_R, knob, false, false, BOTH);
        self.ring(c, zt + KNOB_H, 0.0, KNOB_R, knob, false, BOTH);
    }

    /// An upright panel facing the robot: unlike a button it reads as "the lamp" at a
    /// glance, and its face is visible from both cameras.
    fn lamp(&mut self, c: [f32; 2], z: f32, glow: Rgb, lit: bool) {
        let (hx, hy) = (LAMP_W / 2.0, LAMP_D / 2.0);
        let (x0, x1, y0) = (c[0] - hx, c[0] + hx, c[1] - hy - 0.001);
        self.cuboid(
            [x0 - 0.008, c[1] - hy, z],
            [x1 + 0.008, c[1] + hy, z + LAMP_H + 0.008],
            LAMP_BODY,
            BOTH,
        );
        let face = if lit { glow } else { LAMP_OFF };
        let (za, zb) = (z + 0.008, z + LAMP_H);
        self.quad(
            [[x0, y0, za], [x1, y0, za], [x1, y0, zb], [x0, y0, zb]],
            [0.0, -1.0, 0.0],
            face,
            lit,
            BOTH,
        );
    }

    fn gripper(&mut self, world: &World) {
        let g = &world.gripper;
        let [x, y, z] = g.pos;
        let half = g.gap(&world.objects) / 2.0;
        let (d, t) = (FINGER_DEPTH / 2.0, FINGER_THICK);
        let top = z + FINGER_LEN;
        self.cuboid(
            [x - half - t, y - d, z],
            [x - half, y + d, top],
            FINGER,
            BOTH,
        );
        self.cuboid(
            [x + half, y - d, z],
            [x + half + t, y + d, top],
            FINGER,
            BOTH,
        );
        let w = OPEN_GAP / 2.0 + t + 0.006;
        self.cuboid(
            [x - w, y - 0.02, top],
            [x + w, y + 0.02, top + 0.02],
            PALM,
            MASK_THIRD,
        );
    }
}

/// Triangles for the current world state.
pub fn build_scene(world: &World) -> Scene {
    let mut s = Scene {
        tris: Vec::with_capacity(768),
        label: Label::Scenery,
    };
    let (x0, x1, y0, y1) = (-0.6, 0.6, -0.32, 0.7);
    s.quad(
        [[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]],
        [0.0, 0.0, 1.0],
        TABLE,
        false,
        BOTH,
    );
    s.quad(
        [[x0, y0, -0.1], [x1, y0, -0.1], [x1, y0, 0.0], [x0, y0, 0.0]],
        [0.0, -1.0, 0.0],
        TABLE,
        false,
        BOTH,
    );
    let g = world.gripper.pos;
    s.ring([g[0], g[1]], 0.0008, 0.0, 0.03, SHADOW, true, BOTH);
    for (i, o) in world.objects.iter().enumerate() {
        s.label = Label::Object(i);
        s.object(o);
    }
    s.label = Label::Gripper;
    s.gripper(world);
    s
}

/// Pinhole camera with an orthonormal frame.
#[derive(Clone, Copy, Debug)]
pub struct Camera {
    pub eye: Vec3,
    pub right: Vec3,
    pub up: Vec3,
    pub fwd: Vec3,
    /// Vertical field of view in degrees.
    pub fov_deg: f32,
}

impl Camera {
    pub fn look_at(eye: Vec3, target: Vec3, up_hint: Vec3, fov_deg: f32) -> Camera {
        let fwd = normalize(sub(target, eye));
        let right = normalize(cross(fwd, up_hint));
        let up = cross(right, fwd);
        Camera {
            eye,
            right,
            up,
            fwd,
            fov_deg,
        }
    }

    /// Fixed oblique view from in front of and above the table.
    pub fn third_person() -> Camera {
        Camera::look_at([0.0, -0.42, 0.62], [0.0, 0.04, 0.0], [0.0, 0.0, 1.0], 45.0)
    }

    /// Camera on the gripper, just above the fingers, tilted forward so that the
    /// fingers show at the bottom of the image and the area ahead fills the rest.
    pub fn wrist(fingertip: Vec3) -> Camera {
        let eye = [fingertip[0], fingertip[1] - 0.01, fingertip[2] + 0.13];
        let tilt = 25f32.to_radians();
        let target = [eye[0], eye[1] + tilt.sin(), eye[2] - tilt.cos()];
        Camera::look_at(eye, target, [0.0, 1.0, 0.0], 75.0)
    }
}

fn clip_near(c: &[Vec3; 3]) -> ([Vec3; 4], usize) {
    let mut out = [[0.0; 3]; 4];
    let mut n = 0;
    for i in 0..3 {
        let a = c[i];
        let b = c[(i + 1) % 3];
        let (ia, ib) = (a[2] >= NEAR, b[2] >= NEAR);
        if ia {
            out[n] = a;
            n += 1;
        }
        if ia != ib {
            let t = (NEAR - a[2]) / (b[2] - a[2]);
            out[n] = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), NEAR];
            n += 1;
        }
    }
    (out, n)
}

struct Target<'a> {
    w: usize,
    h: usize,
    col: &'a mut [[u8; 3]],
    zb: &'a mut [f32],
}

/// Fill one screen-space triangle (x, y, 1/z per vertex).
fn raster(p: [[f32; 3]; 3], rgb: [u8; 3], t: &mut Target) {
    let [mut a, mut b, c] = p;
    let mut area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
    if area.is_nan() || area.abs() <= 1e-9 {
        return;
    }
    if area < 0.0 {
        std::mem::swap(&mut a, &mut b);
        area = -area;
    }
    let minx = a[0].min(b[0]).min(c[0]).floor().max(0.0);
    let maxx = a[0].max(b[0]).max(c[0]).ceil().min(t.w as f32 - 1.0);
    let miny = a[1].min(b[1]).min(c[1]).floor().max(0.0);
    let maxy = a[1].max(b[1]).max(c[1]).ceil().min(t.h as f32 - 1.0);
    if !(minx <= maxx && miny <= maxy) {
        return;
    }
    let (x0, x1, y0, y1) = (minx as usize, maxx as usize, miny as usize, maxy as usize);
    let inv = 1.0 / area;
    // Edge functions: e_a is the weight of vertex a (edge b->c), etc. Each is linear in
    // x along a row, so the covered span of a row follows from where each crosses zero;
    // only that span is visited (big triangles such as the table cost their area, not
    // their bounding box).
    let edge = |u: [f32; 3], v: [f32; 3], px: f32, py: f32| {
        (v[0] - u[0]) * (py - u[1]) - (v[1] - u[1]) * (px - u[0])
    };
    let d = [-(c[1] - b[1]), -(a[1] - c[1]), -(b[1] - a[1])];
    let dz = (d[0] * a[2] + d[1] * b[2] + d[2] * c[2]) * inv;
    let px = x0 as f32 + 0.5;
    for y in y0..=y1 {
        let py = y as f32 + 0.5;
        let e = [edge(b, c, px, py), edge(c, a, px, py), edge(a, b, px, py)];
        let (mut lo, mut hi) = (x0 as f32, x1 as f32);
        for k in 0..3 {
            let r = x0 as f32 - e[k] / d[k];
            if d[k] > 0.0 {
                lo = lo.max(r);
            } else if d[k] < 0.0 {
                hi = hi.min(r);
            } else if e[k] < 0.0 {
                hi = -1.0;
            }
        }
        if lo.is_nan() || hi.is_nan() || lo > hi {
            continue;
        }
        let (xs, xe) = (lo.ceil() as usize, hi.floor() as usize);
        if xs > xe {
            continue;
        }
        let z0 = (e[0] * a[2] + e[1] * b[2] + e[2] * c[2]) * inv;
        let row = y * t.w;
        let zrow = &mut t.zb[row + xs..=row + xe];
        let crow = &mut t.col[row + xs..=row + xe];
        let mut iz = z0 + dz * (xs - x0) as f32;
        for (zp, cp) in zrow.iter_mut().zip(crow.iter_mut()) {
            if iz > *zp {
                *zp = iz;
                *cp = rgb;
            }
            iz += dz;
        }
    }
}

/// Render `scene` as seen by `cam` into a `size x size` HWC RGB image. Only triangles
/// whose mask intersects `mask` are drawn; `ss` is the supersampling factor per axis.
pub fn render(scene: &Scene, cam: &Camera, mask: u8, size: usize, ss: usize) -> Vec<u8> {
    let ss = ss.max(1);
    let bg = shade(BACKGROUND, [0.0, 0.0, 1.0], true);
    let col = rasterise(scene, cam, mask, size * ss, bg, |tri| tri.rgb);
    downsample(&col, size, ss)
}

/// The simulator's segmentation: which [`Label`] each pixel of an `n x n` view of `scene`
/// through `cam` shows (row-major), drawn by the same rasteriser as [`render`] at the
/// same triangles, depth test and culling, so a label map at `size * ss` is the
/// supersampled image [`render`] box-filters down.
pub fn render_labels(scene: &Scene, cam: &Camera, mask: u8, n: usize) -> Vec<Label> {
    // A label travels through the rasteriser's colour buffer as three bytes: the kind
    // and, for an object, its index.
    let encode = |label: Label| match label {
        Label::Scenery => [0, 0, 0],
        Label::Object(i) => [1, (i >> 8) as u8, i as u8],
        Label::Gripper => [2, 0, 0],
    };
    rasterise(scene, cam, mask, n, encode(Label::Scenery), |tri| {
        encode(tri.label)
    })
    .into_iter()
    .map(|[kind, hi, lo]| match kind {
        1 => Label::Object((hi as usize) << 8 | lo as usize),
        2 => Label::Gripper,
        _ => Label::Scenery,
    })
    .collect()
}

/// Projects, clips, culls and z-buffers the triangles of `scene` whose mask intersects
/// `mask` into an `n x n` buffer, each pixel taking `pixel(tri)` of its nearest triangle
/// (`background` where none).
fn rasterise(
    scene: &Scene,
    cam: &Camera,
    mask: u8,
    n: usize,
    background: [u8; 3],
    pixel: impl Fn(&Tri) -> [u8; 3],
) -> Vec<[u8; 3]> {
    let mut col = vec![background; n * n];
    let mut zb = vec![0.0f32; n * n];
    let mut t = Target {
        w: n,
        h: n,
        col: &mut col,
        zb: &mut zb,
    };
    let f = (n as f32 / 2.0) / (cam.fov_deg.to_radians() / 2.0).tan();
    let half = n as f32 / 2.0;
    for tri in &scene.tris {
        if tri.mask & mask == 0 || dot(tri.n, sub(tri.v[0], cam.eye)) >= 0.0 {
            continue;
        }
        let rgb = pixel(tri);
        let cs = tri.v.map(|v| {
            let d = sub(v, cam.eye);
            [dot(d, cam.right), dot(d, cam.up), dot(d, cam.fwd)]
        });
        let proj = |v: Vec3| {
            let iz = 1.0 / v[2];
            [half + f * v[0] * iz, half - f * v[1] * iz, iz]
        };
        if cs.iter().all(|v| v[2] >= NEAR) {
            raster(cs.map(proj), rgb, &mut t);
        } else {
            let (poly, k) = clip_near(&cs);
            for j in 1..k.saturating_sub(1) {
                raster(
                    [proj(poly[0]), proj(poly[j]), proj(poly[j + 1])],
                    rgb,
                    &mut t,
                );
            }
        }
    }
    col
}

/// Box filter `ss x ss` blocks of an `(size*ss)^2` buffer into a `size^2` RGB image.
fn downsample(col: &[[u8; 3]], size: usize, ss: usize) -> Vec<u8> {
    let n = size * ss;
    if ss == 1 {
        return col.iter().flatten().copied().collect();
    }
    let mut out = vec![0u8; size * size * 3];
    if ss == 2 {
        // The default: fixed-size blocks let the compiler unroll everything.
        for (y, orow) in out.chunks_exact_mut(size * 3).enumerate() {
            let r0 = &col[2 * y * n..(2 * y + 1) * n];
            let r1 = &col[(2 * y + 1) * n..(2 * y + 2) * n];
            for ((o, a), b) in orow
                .chunks_exact_mut(3)
                .zip(r0.chunks_exact(2))
                .zip(r1.chunks_exact(2))
            {
                for k in 0..3 {
                    let sum = a[0][k] as u16 + a[1][k] as u16 + b[0][k] as u16 + b[1][k] as u16;
                    o[k] = ((sum + 2) >> 2) as u8;
                }
            }
        }
        return out;
    }
    let s2 = (ss * ss) as u32;
    let mut acc = vec![0u32; size * 3];
    for (y, orow) in out.chunks_exact_mut(size * 3).enumerate() {
        acc.iter_mut().for_each(|a| *a = 0);
        for dy in 0..ss {
            let row = &col[(y * ss + dy) * n..(y * ss + dy + 1) * n];
            for (a, block) in acc.chunks_exact_mut(3).zip(row.chunks_exact(ss)) {
                for p in block {
                    a[0] += p[0] as u32;
                    a[1] += p[1] as u32;
                    a[2] += p[2] as u32;
                }
            }
        }
        if s2.is_power_of_two() {
            let sh = s2.trailing_zeros();
            for (o, a) in orow.iter_mut().zip(&acc) {
                *o = ((a + s2 / 2) >> sh) as u8;
            }
        } else {
            for (o, a) in orow.iter_mut().zip(&acc) {
                *o = ((a + s2 / 2) / s2) as u8;
            }
        }
    }
    out
}
