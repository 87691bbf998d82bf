//! The software renderer of the simulated cell: a [`Scene`] seen through one pinhole camera,
//! drawn into an [`RgbFrame`].
//!
//! Owns: the tessellation of the primitive shapes (built once, unit-sized, scaled per item),
//! triangle rasterization with a z-buffer and near-plane clipping, Lambert shading (ambient +
//! diffuse, Gouraud across curved surfaces), and the contact cue: a soft shadow of every item
//! cast straight down (along the plane's normal) onto each [`Shape::Plane`] the camera sees
//! from above, darker the closer the item is, blurred so that it still shows as a dark rim
//! around an item resting on the plane.
//! Must never: allocate in steady state (every buffer is kept between frames), spawn threads,
//! read a clock, use `unsafe`, or panic on a bad item — an item with a non-finite pose or a
//! size that is not positive and finite is skipped and counted in [`RenderReport`].
//!
//! Pixels are sampled at their centres, which sit at integer image coordinates (the convention
//! of [`crate::scene`]), so a pixel is drawn when its centre lies inside a triangle.

use crate::frame::RgbFrame;
use crate::scene::{
    CameraError, CameraPose, Intrinsics, Item, Mat3, Scene, Shape, cross, dot, finite3, mul, mul_t,
    normalized, sub,
};

/// Nothing closer to the camera than this is drawn (metres along the optical axis).
const NEAR_M: f64 = 0.01;
/// Light every surface receives regardless of its orientation.
const AMBIENT: f64 = 0.3;
/// Light a surface facing the light head-on receives on top of [`AMBIENT`].
const DIFFUSE: f64 = 0.7;
/// Sides of the polygon that stands in for a cylinder's circle.
const CYLINDER_SEGMENTS: usize = 20;
/// Latitude bands of the low-poly sphere.
const SPHERE_STACKS: usize = 8;
/// Longitude sectors of the low-poly sphere.
const SPHERE_SLICES: usize = 12;
/// How much a shadow takes from the plane's brightness where the item touches it (0..1).
const SHADOW_CONTACT: f64 = 0.55;
/// Height above the plane over which a shadow fades to [`SHADOW_FAR_FRACTION`] of its contact
/// strength, metres.
const SHADOW_FADE_M: f64 = 0.4;
/// The fraction of the contact strength a shadow keeps however high the item is.
const SHADOW_FAR_FRACTION: f64 = 0.3;
/// Items larger than this along any axis, or further than [`MAX_POSITION_M`] from the base,
/// are treated as bad input (their numbers would only produce overflowing pixel coordinates).
const MAX_EXTENT_M: f64 = 1.0e4;
/// See [`MAX_EXTENT_M`].
const MAX_POSITION_M: f64 = 1.0e6;
/// Light used when the scene's light direction is zero or not finite: straight down.
const FALLBACK_LIGHT: [f64; 3] = [0.0, 0.0, -1.0];

/// What one [`Renderer::render`] call drew.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RenderReport {
    /// Items that were valid and went through the pipeline (they may still be off-screen).
    pub items_drawn: usize,
    /// Items skipped as bad input: non-finite pose, zero quaternion, or a size that is not
    /// positive and finite (or absurdly large).
    pub items_skipped: usize,
    /// Triangles (after near-plane clipping and back-face culling) handed to the rasterizer,
    /// shadows not included.
    pub triangles: usize,
    /// The scene's light direction was zero or not finite; light from straight above was used.
    pub light_fallback: bool,
}

/// A unit-sized triangle mesh: box [−½, ½]³, cylinder of radius 1 and length 1 along z, sphere
/// of radius 1, plane [−1, 1]² at z = 0. Triangles wind counter-clockwise seen from outside.
struct Mesh {
    pos: Vec<[f64; 3]>,
    nrm: Vec<[f64; 3]>,
    tri: Vec<[u32; 3]>,
    /// A closed solid: back faces are culled and its downward faces cast the shadow.
    closed: bool,
}

impl Mesh {
    fn new(closed: bool) -> Self {
        Mesh {
            pos: Vec::new(),
            nrm: Vec::new(),
            tri: Vec::new(),
            closed,
        }
    }

    fn vertex(&mut self, p: [f64; 3], n: [f64; 3]) -> u32 {
        self.pos.push(p);
        self.nrm.push(n);
        (self.pos.len() - 1) as u32
    }

    fn unit_box() -> Self {
        let mut m = Mesh::new(true);
        for axis in 0..3 {
            for sign in [1.0, -1.0] {
                let mut n = [0.0; 3];
                n[axis] = sign;
                let (mut u, mut v) = ([0.0; 3], [0.0; 3]);
                u[(axis + 1) % 3] = 1.0;
                v[(axis + 2) % 3] = 1.0;
                if sign < 0.0 {
                    std::mem::swap(&mut u, &mut v);
                }
                // u × v = n, so the corners below run counter-clockwise around n.
                let first = m.pos.len() as u32;
                for (s, t) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
                    let c = [0, 1, 2].map(|i| 0.5 * (n[i] + s * u[i] + t * v[i]));
                    m.vertex(c, n);
                }
                m.tri.push([first, first + 1, first + 2]);
                m.tri.push([first, first + 2, first + 3]);
            }
        }
        m
    }

    fn unit_cylinder() -> Self {
        let mut m = Mesh::new(true);
        let n = CYLINDER_SEGMENTS;
        let ring: Vec<(f64, f64)> = (0..n)
            .map(|i| (std::f64::consts::TAU * i as f64 / n as f64).sin_cos())
            .map(|(s, c)| (c, s))
            .collect();
        // Side: bottom and top vertices of segment i at 2i and 2i + 1, radial normals.
        for &(c, s) in &ring {
            m.vertex([c, s, -0.5], [c, s, 0.0]);
            m.vertex([c, s, 0.5], [c, s, 0.0]);
        }
        for i in 0..n {
            let j = (i + 1) % n;
            let (bi, ti, bj, tj) = (
                2 * i as u32,
                2 * i as u32 + 1,
                2 * j as u32,
                2 * j as u32 + 1,
            );
            m.tri.push([bi, bj, tj]);
            m.tri.push([bi, tj, ti]);
        }
        // Caps, flat normals.
        for z in [0.5, -0.5] {
            let nz = [0.0, 0.0, 2.0 * z];
            let centre = m.vertex([0.0, 0.0, z], nz);
            let first = m.pos.len() as u32;
            for &(c, s) in &ring {
                m.vertex([c, s, z], nz);
            }
            for i in 0..n as u32 {
                let (a, b) = (first + i, first + (i + 1) % n as u32);
                m.tri.push(if z > 0.0 {
                    [centre, a, b]
                } else {
                    [centre, b, a]
                });
            }
        }
        m
    }

    fn unit_sphere() -> Self {
        let mut m = Mesh::new(true);
        let (stacks, slices) = (SPHERE_STACKS, SPHERE_SLICES as u32);
        let top = m.vertex([0.0, 0.0, 1.0], [0.0, 0.0, 1.0]);
        for k in 1..stacks {
            let (sp, cp) = (std::f64::consts::PI * k as f64 / stacks as f64).sin_cos();
            for j in 0..slices {
                let (st, ct) = (std::f64::consts::TAU * f64::from(j) / f64::from(slices)).sin_cos();
                let p = [sp * ct, sp * st, cp];
                m.vertex(p, p);
            }
        }
        let bottom = m.vertex([0.0, 0.0, -1.0], [0.0, 0.0, -1.0]);
        let ring = |k: usize, j: u32| 1 + (k as u32 - 1) * slices + j % slices;
        for j in 0..slices {
            m.tri.push([top, ring(1, j), ring(1, j + 1)]);
            for k in 1..stacks - 1 {
                let (a, b, c, d) = (
                    ring(k, j),
                    ring(k + 1, j),
                    ring(k + 1, j + 1),
                    ring(k, j + 1),
                );
                m.tri.push([a, b, c]);
                m.tri.push([a, c, d]);
            }
            m.tri
                .push([bottom, ring(stacks - 1, j + 1), ring(stacks - 1, j)]);
        }
        m
    }

    fn unit_plane() -> Self {
        let mut m = Mesh::new(false);
        for (x, y) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
            m.vertex([x, y, 0.0], [0.0, 0.0, 1.0]);
        }
        m.tri.push([0, 1, 2]);
        m.tri.push([0, 2, 3]);
        m
    }
}

/// Index into [`Renderer::meshes`].
#[derive(Clone, Copy, PartialEq, Eq)]
enum Kind {
    Box = 0,
    Cylinder = 1,
    Sphere = 2,
    Plane = 3,
}

/// The unit mesh and per-axis scale of a valid shape, or `None` for bad dimensions.
fn kind_and_scale(shape: &Shape) -> Option<(Kind, [f64; 3])> {
    let (kind, scale) = match *shape {
        Shape::Box { size_m } => (Kind::Box, size_m),
        Shape::Cylinder { radius_m, length_m } => (Kind::Cylinder, [radius_m, radius_m, length_m]),
        Shape::Sphere { radius_m } => (Kind::Sphere, [radius_m; 3]),
        Shape::Plane { half_extent_m } => (Kind::Plane, [half_extent_m[0], half_extent_m[1], 1.0]),
    };
    scale
        .iter()
        .all(|s| s.is_finite() && *s > 0.0 && *s <= MAX_EXTENT_M)
        .then_some((kind, scale))
}

/// A vertex in some 3-D frame with one interpolated attribute (brightness or shadow strength).
#[derive(Clone, Copy, Default)]
struct Vert {
    p: [f64; 3],
    a: f64,
}

/// A vertex on the screen: pixel coordinates, inverse depth, attribute.
#[derive(Clone, Copy, Default)]
struct ScreenVert {
    x: f64,
    y: f64,
    iz: f64,
    a: f64,
}

/// Room for a triangle clipped by two planes (at most 5 vertices).
type Poly = [Vert; 8];

/// Sutherland–Hodgman: the part of the convex polygon `inp` where `dist(v) ≥ 0`, into `out`;
/// returns its vertex count (0 when nothing is left).
fn clip(inp: &[Vert], dist: impl Fn(&Vert) -> f64, out: &mut Poly) -> usize {
    let mut n = 0;
    for (i, cur) in inp.iter().enumerate() {
        let next = &inp[(i + 1) % inp.len()];
        let (dc, dn) = (dist(cur), dist(next));
        if dc >= 0.0 && n < out.len() {
            out[n] = *cur;
            n += 1;
        }
        if (dc >= 0.0) != (dn >= 0.0) && n < out.len() {
            let t = dc / (dc - dn);
            out[n] = Vert {
                p: [0, 1, 2].map(|k| cur.p[k] + t * (next.p[k] - cur.p[k])),
                a: cur.a + t * (next.a - cur.a),
            };
            n += 1;
        }
    }
    n
}

/// Twice the signed area of a screen polygon; with y down, positive means clockwise on screen,
/// i.e. a back face of a counter-clockwise (outward) triangle.
fn signed_area2(s: &[ScreenVert]) -> f64 {
    let mut a = 0.0;
    for (i, p) in s.iter().enumerate() {
        let q = &s[(i + 1) % s.len()];
        a += p.x * q.y - q.x * p.y;
    }
    a
}

/// Calls `span(y, x_first, x_last, iz, d_iz, a, d_a)` for every row of pixel centres inside the
/// triangle, with the inverse depth and attribute at `x_first` and their change per pixel.
/// Rows and columns are clipped to `width` × `height`.
fn rasterize(
    width: usize,
    height: usize,
    v0: ScreenVert,
    mut v1: ScreenVert,
    mut v2: ScreenVert,
    span: &mut impl FnMut(usize, usize, usize, f64, f64, f64, f64),
) {
    let mut det = (v1.x - v0.x) * (v2.y - v0.y) - (v2.x - v0.x) * (v1.y - v0.y);
    if !(det.abs() > 1e-9 && det.is_finite()) {
        return;
    }
    if det < 0.0 {
        std::mem::swap(&mut v1, &mut v2);
        det = -det;
    }
    let gradient = |f0: f64, f1: f64, f2: f64| {
        (
            ((f1 - f0) * (v2.y - v0.y) - (f2 - f0) * (v1.y - v0.y)) / det,
            ((f2 - f0) * (v1.x - v0.x) - (f1 - f0) * (v2.x - v0.x)) / det,
        )
    };
    let (iz_dx, iz_dy) = gradient(v0.iz, v1.iz, v2.iz);
    let (a_dx, a_dy) = gradient(v0.a, v1.a, v2.a);
    // Edge a→b: E(x, y) = (b.x − a.x)(y − a.y) − (b.y − a.y)(x − a.x) ≥ 0 inside, written as
    // ex·x + ey·y + e0.
    let edge = |a: ScreenVert, b: ScreenVert| {
        (a.y - b.y, b.x - a.x, (b.y - a.y) * a.x - (b.x - a.x) * a.y)
    };
    let edges = [edge(v0, v1), edge(v1, v2), edge(v2, v0)];
    let x_max = (width - 1) as f64;
    let y_first = v0.y.min(v1.y).min(v2.y).max(0.0).ceil();
    let y_last = v0.y.max(v1.y).max(v2.y).min((height - 1) as f64).floor();
    if y_first > y_last {
        return;
    }
    for y in y_first as usize..=y_last as usize {
        let yf = y as f64;
        let (mut lo, mut hi) = (0.0_f64, x_max);
        for &(ex, ey, e0) in &edges {
            let c = ey * yf + e0;
            if ex > 0.0 {
                lo = lo.max(-c / ex);
            } else if ex < 0.0 {
                hi = hi.min(-c / ex);
            } else if c < 0.0 {
                hi = -1.0;
            }
        }
        let (x_first, x_last) = (lo.ceil(), hi.floor());
        if x_first > x_last {
            continue;
        }
        let (dx, dy) = (x_first - v0.x, yf - v0.y);
        span(
            y,
            x_first as usize,
            x_last as usize,
            v0.iz + iz_dx * dx + iz_dy * dy,
            iz_dx,
            v0.a + a_dx * dx + a_dy * dy,
            a_dx,
        );
    }
}

/// A valid item of the current frame, kept for the shadow pass.
struct Placed {
    kind: Kind,
    /// Its first vertex in [`Buffers::world`].
    start: usize,
    /// For a plane: its pose, to take points into its frame.
    r: Mat3,
    p_m: [f64; 3],
    /// For a plane: 1 + its index among the frame's planes (0 for other items and for planes
    /// beyond the 255th, which get no shadows).
    slot: u8,
}

/// The per-frame working memory, kept between frames.
struct Buffers {
    /// Inverse depth of the nearest surface per pixel (0 = nothing).
    inv_depth: Vec<f32>,
    /// Which plane (its [`Placed::slot`]) a pixel shows, 0 for anything else.
    slot: Vec<u8>,
    /// Shadow strength per pixel (0..255) for the plane being shaded; all zero between planes.
    shadow: Vec<u8>,
    /// The shadow after the horizontal blur pass.
    shadow_tmp: Vec<u8>,
    /// Column sums of the vertical blur pass.
    column_sum: Vec<u32>,
    /// Base-frame positions of every valid item's vertices this frame.
    world: Vec<[f64; 3]>,
    /// Camera-frame position and brightness of the current item's vertices.
    cam: Vec<Vert>,
    placed: Vec<Placed>,
}

/// The rectangle of pixels a shadow pass touched, inclusive.
#[derive(Clone, Copy)]
struct Dirty {
    x0: usize,
    y0: usize,
    x1: usize,
    y1: usize,
}

impl Dirty {
    const NONE: Dirty = Dirty {
        x0: usize::MAX,
        y0: usize::MAX,
        x1: 0,
        y1: 0,
    };

    fn add(&mut self, y: usize, x0: usize, x1: usize) {
        self.x0 = self.x0.min(x0);
        self.x1 = self.x1.max(x1);
        self.y0 = self.y0.min(y);
        self.y1 = self.y1.max(y);
    }

    fn is_empty(&self) -> bool {
        self.x0 > self.x1 || self.y0 > self.y1
    }
}

/// Draws scenes through one fixed camera, reusing its buffers from frame to frame.
pub struct Renderer {
    k: Intrinsics,
    camera: CameraPose,
    /// Indexed by [`Kind`].
    meshes: [Mesh; 4],
    buf: Buffers,
}

impl Renderer {
    /// A renderer for pictures of `intrinsics`' size seen from `camera` (its optical frame in
    /// the base frame). Errors on an invalid camera model.
    pub fn new(intrinsics: Intrinsics, camera: CameraPose) -> Result<Self, CameraError> {
        let k = intrinsics.validated()?;
        if !finite3(camera.p_base_m) {
            return Err(CameraError::NotFinite {
                what: "position",
                value: camera.p_base_m,
            });
        }
        if let Some(row) = camera.r_base_cam.iter().find(|r| !finite3(**r)) {
            return Err(CameraError::NotFinite {
                what: "rotation",
                value: *row,
            });
        }
        let (w, h) = (k.width as usize, k.height as usize);
        Ok(Renderer {
            k,
            camera,
            meshes: [
                Mesh::unit_box(),
                Mesh::unit_cylinder(),
                Mesh::unit_sphere(),
                Mesh::unit_plane(),
            ],
            buf: Buffers {
                inv_depth: vec![0.0; w * h],
                slot: vec![0; w * h],
                shadow: vec![0; w * h],
                shadow_tmp: vec![0; w * h],
                column_sum: vec![0; w],
                world: Vec::new(),
                cam: Vec::new(),
                placed: Vec::new(),
            },
        })
    }

    /// The camera model this renderer draws with.
    pub fn intrinsics(&self) -> &Intrinsics {
        &self.k
    }

    /// The camera pose this renderer draws from.
    pub fn camera(&self) -> &CameraPose {
        &self.camera
    }

    /// Draws `scene` into `out`, which is resized to the intrinsics' size if it differs (the
    /// only allocation, once). Bad items are skipped and counted, never drawn.
    pub fn render(&mut self, scene: &Scene, out: &mut RgbFrame) -> RenderReport {
        let (w, h) = (self.k.width as usize, self.k.height as usize);
        if out.width != self.k.width || out.height != self.k.height || out.data.len() != 3 * w * h {
            out.width = self.k.width;
            out.height = self.k.height;
            out.data.resize(3 * w * h, 0);
        }
        // One row by pixels, the others copied from it.
        let (first, rest) = out.data.split_at_mut(3 * w);
        for px in first.chunks_exact_mut(3) {
            px.copy_from_slice(&scene.background_rgb);
        }
        for row in rest.chunks_exact_mut(3 * w) {
            row.copy_from_slice(first);
        }
        self.buf.inv_depth.fill(0.0);
        self.buf.slot.fill(0);
        self.buf.world.clear();
        self.buf.placed.clear();

        let mut report = RenderReport::default();
        let to_light = match normalized(scene.light_dir_base) {
            Some(l) => [-l[0], -l[1], -l[2]],
            None => {
                report.light_fallback = true;
                FALLBACK_LIGHT.map(|c| -c)
            }
        };
        let mut planes = 0usize;
        for item in &scene.items {
            match self.draw_item(item, to_light, &mut planes, &mut out.data) {
                Some(triangles) => {
                    report.items_drawn += 1;
                    report.triangles += triangles;
                }
                None => report.items_skipped += 1,
            }
        }
        if planes > 0 {
            self.shadows(&mut out.data);
        }
        report
    }

    /// Transforms, shades and rasterizes one item; `None` when it is bad input.
    fn draw_item(
        &mut self,
        item: &Item,
        to_light: [f64; 3],
        planes: &mut usize,
        rgb: &mut [u8],
    ) -> Option<usize> {
        let (kind, scale) = kind_and_scale(&item.shape)?;
        let r = item.pose.rotation_matrix()?;
        let p = item.pose.p_base_m;
        if p.iter().any(|c| c.abs() > MAX_POSITION_M) {
            return None;
        }
        let (w, h) = (self.k.width as usize, self.k.height as usize);
        let k = self.k;
        let cam = self.camera;
        let mesh = &self.meshes[kind as usize];
        let buf = &mut self.buf;
        // A plane is seen from both sides: light its side that faces the camera.
        let flip = kind == Kind::Plane && mul_t(&r, sub(cam.p_base_m, p))[2] < 0.0;
        let start = buf.world.len();
        buf.cam.clear();
        for (pos, nrm) in mesh.pos.iter().zip(&mesh.nrm) {
            let local = [0, 1, 2].map(|i| pos[i] * scale[i]);
            let world = [0, 1, 2].map(|i| dot(r[i], local) + p[i]);
            // Normals go through the inverse transpose of the scale.
            let n_local = normalized([0, 1, 2].map(|i| nrm[i] / scale[i])).unwrap_or(*nrm);
            let mut n = mul(&r, n_local);
            if flip {
                n = n.map(|c| -c);
            }
            let bright = AMBIENT + DIFFUSE * dot(n, to_light).max(0.0);
            buf.world.push(world);
            buf.cam.push(Vert {
                p: cam.to_camera(world),
                a: bright,
            });
        }
        let slot = if kind == Kind::Plane && *planes < usize::from(u8::MAX) {
            *planes += 1;
            *planes as u8
        } else {
            0
        };
        buf.placed.push(Placed {
            kind,
            start,
            r,
            p_m: p,
            slot,
        });

        let color = item.color_rgb.map(f64::from);
        let Buffers {
            inv_depth,
            slot: slots,
            cam: verts,
            ..
        } = buf;
        let mut span =
            |y: usize, x0: usize, x1: usize, mut iz: f64, diz: f64, mut a: f64, da: f64| {
                let (i0, i1) = (y * w + x0, y * w + x1 + 1);
                let (Some(zs), Some(ss), Some(cs)) = (
                    inv_depth.get_mut(i0..i1),
                    slots.get_mut(i0..i1),
                    rgb.get_mut(3 * i0..3 * i1),
                ) else {
                    return;
                };
                for ((z, s), c) in zs.iter_mut().zip(ss.iter_mut()).zip(cs.chunks_exact_mut(3)) {
                    let izf = iz as f32;
                    if izf > *z {
                        *z = izf;
                        *s = slot;
                        // `as u8` saturates: brightness above 1 clamps to 255, NaN to 0.
                        c[0] = (color[0] * a) as u8;
                        c[1] = (color[1] * a) as u8;
                        c[2] = (color[2] * a) as u8;
                    }
                    iz += diz;
                    a += da;
                }
            };
        let mut triangles = 0;
        for t in &mesh.tri {
            let tri = t.map(|i| verts[i as usize]);
            let drawn = draw_polygon(&k, w, h, &tri, mesh.closed, &mut span);
            triangles += usize::from(drawn);
        }
        Some(triangles)
    }

    /// The contact cue: for each plane the camera sees from above, every other item's footprint
    /// straight down onto it, blurred, darkens the pixels that show that plane.
    fn shadows(&mut self, rgb: &mut [u8]) {
        let (w, h) = (self.k.width as usize, self.k.height as usize);
        let radius = (w / 160).max(2);
        let k = self.k;
        let cam = self.camera;
        let buf = &mut self.buf;
        for pi in 0..buf.placed.len() {
            let (slot, plane_r, plane_p) = {
                let p = &buf.placed[pi];
                (p.slot, p.r, p.p_m)
            };
            if slot == 0 || mul_t(&plane_r, sub(cam.p_base_m, plane_p))[2] <= 0.0 {
                continue;
            }
            let mut dirty = Dirty::NONE;
            let shadow = &mut buf.shadow;
            let mut span =
                |y: usize, x0: usize, x1: usize, _iz: f64, _diz: f64, mut a: f64, da: f64| {
                    dirty.add(y, x0, x1);
                    let Some(row) = shadow.get_mut(y * w + x0..y * w + x1 + 1) else {
                        return;
                    };
                    for s in row {
                        *s = (*s).max((a * 255.0) as u8);
                        a += da;
                    }
                };
            for caster in buf.placed.iter().filter(|c| c.kind != Kind::Plane) {
                let mesh = &self.meshes[caster.kind as usize];
                for t in &mesh.tri {
                    let local = t.map(|i| {
                        let world = buf.world[caster.start + i as usize];
                        mul_t(&plane_r, sub(world, plane_p))
                    });
                    // The underside of a closed solid covers its whole footprint.
                    let normal = cross(sub(local[1], local[0]), sub(local[2], local[0]));
                    if mesh.closed && normal[2] >= 0.0 {
                        continue;
                    }
                    let tri = local.map(|p| Vert {
                        p,
                        a: shadow_strength(p[2]),
                    });
                    let mut above = Poly::default();
                    let n = clip(&tri, |v| v.p[2], &mut above);
                    // Flatten onto the plane and take it into the camera frame.
                    let mut flat = Poly::default();
                    for (f, v) in flat.iter_mut().zip(&above[..n]) {
                        let on_plane = [v.p[0], v.p[1], 0.0];
                        let world = [0, 1, 2].map(|i| dot(plane_r[i], on_plane) + plane_p[i]);
                        *f = Vert {
                            p: cam.to_camera(world),
                            a: v.a,
                        };
                    }
                    draw_polygon(&k, w, h, &flat[..n], false, &mut span);
                }
            }
            if dirty.is_empty() {
                continue;
            }
            let area = Dirty {
                x0: dirty.x0.saturating_sub(radius),
                y0: dirty.y0.saturating_sub(radius),
                x1: (dirty.x1 + radius).min(w - 1),
                y1: (dirty.y1 + radius).min(h - 1),
            };
            blur(
                &mut buf.shadow,
                &mut buf.shadow_tmp,
                &mut buf.column_sum,
                w,
                area,
                radius,
            );
            darken(&mut buf.shadow, &buf.slot, rgb, w, area, slot);
        }
    }
}

/// How much a shadow cast from `height_m` above the plane darkens it (0..1).
fn shadow_strength(height_m: f64) -> f64 {
    SHADOW_CONTACT * (1.0 - height_m.max(0.0) / SHADOW_FADE_M).max(SHADOW_FAR_FRACTION)
}

/// Clips `poly` (camera frame) at the near plane, projects it, culls it when `cull_back` and it
/// faces away, and rasterizes it as a fan. Returns whether anything was handed to the
/// rasterizer.
fn draw_polygon(
    k: &Intrinsics,
    w: usize,
    h: usize,
    poly: &[Vert],
    cull_back: bool,
    span: &mut impl FnMut(usize, usize, usize, f64, f64, f64, f64),
) -> bool {
    if poly.len() < 3 || poly.iter().all(|v| v.p[2] < NEAR_M) {
        return false;
    }
    let mut clipped = Poly::default();
    let n = if poly.iter().all(|v| v.p[2] >= NEAR_M) {
        clipped[..poly.len()].copy_from_slice(poly);
        poly.len()
    } else {
        clip(poly, |v| v.p[2] - NEAR_M, &mut clipped)
    };
    if n < 3 {
        return false;
    }
    let mut screen = [ScreenVert::default(); 8];
    for (s, v) in screen.iter_mut().zip(&clipped[..n]) {
        let iz = 1.0 / v.p[2];
        *s = ScreenVert {
            x: k.fx * v.p[0] * iz + k.cx,
            y: k.fy * v.p[1] * iz + k.cy,
            iz,
            a: v.a,
        };
    }
    let area = signed_area2(&screen[..n]);
    if !area.is_finite() || (cull_back && area >= 0.0) {
        return false;
    }
    for i in 1..n - 1 {
        rasterize(w, h, screen[0], screen[i], screen[i + 1], span);
    }
    true
}

/// Box blur of radius `r` of `shadow` over `area` (which holds every non-zero value with a
/// margin of `r`), in place; `tmp` and `column_sum` are scratch of the picture's size and width.
fn blur(
    shadow: &mut [u8],
    tmp: &mut [u8],
    column_sum: &mut [u32],
    w: usize,
    area: Dirty,
    r: usize,
) {
    // Dividing by the window's 2r + 1 pixels as a multiply and shift (a division per pixel
    // was most of the cost of a wide shadow): sums stay below 2^16, so this is exact enough.
    let scale = (1u32 << 16).div_ceil((2 * r + 1) as u32);
    let mean = |sum: u32| ((sum * scale) >> 16).min(255) as u8;
    for y in area.y0..=area.y1 {
        let row = y * w;
        let (Some(src), Some(dst)) = (shadow.get(row..row + w), tmp.get_mut(row..row + w)) else {
            return;
        };
        let mut sum: u32 = (area.x0..=(area.x0 + r).min(area.x1))
            .map(|x| u32::from(src[x]))
            .sum();
        for x in area.x0..=area.x1 {
            dst[x] = mean(sum);
            if x + r < area.x1 {
                sum += u32::from(src[x + r + 1]);
            }
            if x >= area.x0 + r {
                sum -= u32::from(src[x - r]);
            }
        }
    }
    let Some(sums) = column_sum.get_mut(area.x0..=area.x1) else {
        return;
    };
    sums.fill(0);
    let tmp = &*tmp;
    let row_of = |y: usize| tmp.get(y * w + area.x0..=y * w + area.x1);
    for y in area.y0..=(area.y0 + r).min(area.y1) {
        if let Some(src) = row_of(y) {
            sums.iter_mut()
                .zip(src)
                .for_each(|(s, v)| *s += u32::from(*v));
        }
    }
    for y in area.y0..=area.y1 {
        if let Some(dst) = shadow.get_mut(y * w + area.x0..=y * w + area.x1) {
            dst.iter_mut()
                .zip(sums.iter())
                .for_each(|(d, s)| *d = mean(*s));
        }
        if y + r < area.y1 {
            if let Some(entering) = row_of(y + r + 1) {
                sums.iter_mut()
                    .zip(entering)
                    .for_each(|(s, v)| *s += u32::from(*v));
            }
        }
        if y >= area.y0 + r {
            if let Some(leaving) = row_of(y - r) {
                sums.iter_mut()
                    .zip(leaving)
                    .for_each(|(s, v)| *s -= u32::from(*v));
            }
        }
    }
}

/// Darkens the pixels of `area` that show plane `slot` by the shadow there, then clears the
/// shadow over `area`.
fn darken(shadow: &mut [u8], slots: &[u8], rgb: &mut [u8], w: usize, area: Dirty, slot: u8) {
    for y in area.y0..=area.y1 {
        let (i0, i1) = (y * w + area.x0, y * w + area.x1 + 1);
        let (Some(shadow), Some(slots), Some(px)) = (
            shadow.get_mut(i0..i1),
            slots.get(i0..i1),
            rgb.get_mut(3 * i0..3 * i1),
        ) else {
            return;
        };
        for ((s, &sl), c) in shadow.iter_mut().zip(slots).zip(px.chunks_exact_mut(3)) {
            if *s > 0 && sl == slot {
                let keep = 255 - u16::from(*s);
                for ch in c {
                    *ch = (u16::from(*ch) * keep / 255) as u8;
                }
            }
            *s = 0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{Iso, look_at};

    const BG: [u8; 3] = [10, 20, 30];
    const RED: [u8; 3] = [200, 30, 30];
    const GREEN: [u8; 3] = [30, 200, 30];
    const TABLE: [u8; 3] = [200, 200, 200];

    fn camera(eye: [f64; 3], target: [f64; 3]) -> CameraPose {
        let (xyz, rpy) = look_at(eye, target, [0.0, 0.0, 1.0]).unwrap();
        CameraPose::from_xyz_rpy(xyz, rpy).unwrap()
    }

    /// A 160×120, 60° camera at the origin looking along base +x.
    fn ahead() -> (Intrinsics, CameraPose) {
        (
            Intrinsics::from_fov(160, 120, 60.0).unwrap(),
            camera([0.0; 3], [1.0, 0.0, 0.0]),
        )
    }

    fn cube(centre: [f64; 3], side_m: f64, color_rgb: [u8; 3]) -> Item {
        Item {
            shape: Shape::Box {
                size_m: [side_m; 3],
            },
            pose: Iso::from_translation(centre),
            color_rgb,
        }
    }

    fn table() -> Item {
        Item {
            shape: Shape::Plane {
                half_extent_m: [1.0, 1.0],
            },
            pose: Iso::IDENTITY,
            color_rgb: TABLE,
        }
    }

    fn scene(items: Vec<Item>, light_dir_base: [f64; 3]) -> Scene {
        Scene {
            items,
            background_rgb: BG,
            light_dir_base,
        }
    }

    fn draw(k: Intrinsics, cam: CameraPose, s: &Scene) -> (RgbFrame, RenderReport) {
        let mut r = Renderer::new(k, cam).unwrap();
        let mut f = RgbFrame::black(1, 1);
        let report = r.render(s, &mut f);
        (f, report)
    }

    /// The pixel nearest to the projection of `p_base_m`.
    fn pixel_at(f: &RgbFrame, k: &Intrinsics, cam: &CameraPose, p_base_m: [f64; 3]) -> [u8; 3] {
        let (u, v, _) = cam.project(k, p_base_m).unwrap();
        f.pixel(u.round() as u32, v.round() as u32).unwrap()
    }

    fn only_background(f: &RgbFrame) -> bool {
        f.data.chunks_exact(3).all(|p| p == BG)
    }

    fn dot3(a: [f64; 3], b: [f64; 3]) -> f64 {
        a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
    }

    #[test]
    fn unit_meshes_wind_outward_and_close_up() {
        for (name, m) in [
            ("box", Mesh::unit_box()),
            ("cylinder", Mesh::unit_cylinder()),
            ("sphere", Mesh::unit_sphere()),
        ] {
            assert!(m.closed, "{name}");
            let mut total = [0.0; 3];
            for t in &m.tri {
                let [a, b, c] = t.map(|i| m.pos[i as usize]);
                let n = cross(sub(b, a), sub(c, a));
                let centroid = [0, 1, 2].map(|i| (a[i] + b[i] + c[i]) / 3.0);
                assert!(dot3(n, centroid) > 0.0, "{name}: inward triangle {t:?}");
                // Vertex normals lean the same way as the face.
                for i in t {
                    assert!(dot3(n, m.nrm[*i as usize]) > 0.0, "{name}: normal of {i}");
                }
                total = [0, 1, 2].map(|i| total[i] + n[i]);
            }
            // A closed surface's area vectors sum to zero.
            assert!(total.iter().all(|c| c.abs() < 1e-9), "{name}: {total:?}");
        }
        let c = Mesh::unit_cylinder();
        assert_eq!(c.tri.len(), 4 * CYLINDER_SEGMENTS);
        assert!(!Mesh::unit_plane().closed);
    }

    #[test]
    fn a_red_box_straight_ahead_covers_the_centre_and_nothing_far_outside_it() {
        let (k, cam) = ahead();
        let s = scene(vec![cube([2.0, 0.0, 0.0], 0.4, RED)], [0.0, 0.0, -1.0]);
        let (f, report) = draw(k, cam, &s);
        assert_eq!((f.width, f.height), (160, 120));
        assert_eq!(report.items_drawn, 1);
        assert_eq!(report.items_skipped, 0);
        // Only the front face (2 triangles) survives culling.
        assert_eq!(report.triangles, 2);
        for (x, y) in [(79, 59), (80, 60), (79, 60), (80, 59)] {
            let p = f.pixel(x, y).unwrap();
            assert!(
                p[0] > 3 * p[1] && p[0] > 3 * p[2] && p[0] > 50,
                "({x},{y}) = {p:?}"
            );
        }
        // The near face spans ±fx·0.2/1.8 ≈ ±15.4 px around the centre.
        let half_px = k.fx * 0.2 / 1.8;
        for (x, y) in [
            (k.cx + half_px + 3.0, k.cy),
            (k.cx - half_px - 3.0, k.cy),
            (k.cx, k.cy + half_px + 3.0),
            (k.cx, k.cy - half_px - 3.0),
            (5.0, 5.0),
        ] {
            assert_eq!(f.pixel(x as u32, y as u32), Some(BG), "({x},{y})");
        }
        for (x, y) in [(k.cx + half_px - 2.0, k.cy), (k.cx, k.cy - half_px + 2.0)] {
            assert_ne!(f.pixel(x as u32, y as u32), Some(BG), "({x},{y})");
        }
    }

    #[test]
    fn the_nearer_of_two_overlapping_boxes_wins_whatever_their_order() {
        let (k, cam) = ahead();
        let near = cube([2.0, 0.0, 0.0], 0.3, RED);
        let far = cube([3.0, 0.0, 0.0], 1.0, GREEN);
        for items in [vec![near, far], vec![far, near]] {
            let (f, _) = draw(k, cam, &scene(items, [1.0, 0.0, 0.0]));
            let centre = f.pixel(80, 60).unwrap();
            assert!(centre[0] > centre[1], "centre {centre:?}");
            // Beyond the red footprint (±12 px) but inside the green one (±28 px).
            let side = f.pixel(80 + 20, 60).unwrap();
            assert!(side[1] > side[0], "side {side:?}");
        }
    }

    #[test]
    fn a_scene_behind_the_camera_renders_only_background() {
        let (k, cam) = ahead();
        let s = scene(
            vec![
                cube([-2.0, 0.0, 0.0], 0.5, RED),
                cube([-0.5, 0.3, -0.2], 0.2, GREEN),
                Item {
                    shape: Shape::Sphere { radius_m: 0.3 },
                    pose: Iso::from_translation([-1.0, -0.5, 0.0]),
                    color_rgb: RED,
                },
            ],
            [0.0, 0.0, -1.0],
        );
        let (f, report) = draw(k, cam, &s);
        assert!(only_background(&f));
        assert_eq!(report.items_drawn, 3);
        assert_eq!(report.triangles, 0);
    }

    #[test]
    fn the_face_turned_toward_the_light_is_the_brighter_one() {
        let k = Intrinsics::from_fov(160, 120, 60.0).unwrap();
        // From above and in front: the front (−x) and top (+z) faces are both in view.
        let cam = camera([0.0, 0.0, 1.0], [2.0, 0.0, 0.0]);
        let b = cube([2.0, 0.0, 0.0], 0.4, RED);
        let (front, top) = ([1.8, 0.0, 0.0], [2.0, 0.0, 0.2]);
        let (from_above, _) = draw(k, cam, &scene(vec![b], [0.0, 0.0, -1.0]));
        let (f_front, f_top) = (
            pixel_at(&from_above, &k, &cam, front),
            pixel_at(&from_above, &k, &cam, top),
        );
        assert!(
            f_top[0] > f_front[0] + 50,
            "top {f_top:?} front {f_front:?}"
        );
        // Top face head-on: full colour; front face edge-on to the light: ambient only.
        assert!(f_top[0].abs_diff(RED[0]) <= 1);
        assert!(f_front[0].abs_diff((f64::from(RED[0]) * AMBIENT) as u8) <= 1);
        let (from_front, _) = draw(k, cam, &scene(vec![b], [1.0, 0.0, 0.0]));
        let (g_front, g_top) = (
            pixel_at(&from_front, &k, &cam, front),
            pixel_at(&from_front, &k, &cam, top),
        );
        assert!(
            g_front[0] > g_top[0] + 50,
            "top {g_top:?} front {g_front:?}"
        );
        // Colours stay clamped: nothing brighter than the item's colour under full light.
        assert!(from_front.data.chunks_exact(3).all(|p| p[0] <= RED[0]));
    }

    #[test]
    fn back_faces_are_culled_so_the_lit_front_face_is_what_shows() {
        // Light along the view: the face toward the camera is fully lit, the far face (seen if
        // culling were inverted) gets ambient only.
        let (k, cam) = ahead();
        let (f, _) = draw(
            k,
            cam,
            &scene(vec![cube([2.0, 0.0, 0.0], 0.4, RED)], [1.0, 0.0, 0.0]),
        );
        assert_eq!(f.pixel(80, 60), Some(RED));
    }

    #[test]
    fn a_box_corner_lands_where_project_puts_it() {
        let k = Intrinsics::from_fov(320, 240, 60.0).unwrap();
        let cam = camera([0.0; 3], [1.0, 0.0, 0.0]);
        // Up and to the left of the view; its silhouette's top-left corner is the near face's
        // (+y, +z) corner and its bottom-right corner is the far face's (−y, −z) corner.
        let (f, _) = draw(
            k,
            cam,
            &scene(vec![cube([2.0, 0.3, 0.2], 0.2, RED)], [1.0, 0.0, 0.0]),
        );
        let drawn: Vec<(u32, u32)> = (0..f.height)
            .flat_map(|y| (0..f.width).map(move |x| (x, y)))
            .filter(|&(x, y)| f.pixel(x, y) != Some(BG))
            .collect();
        assert!(drawn.len() > 100);
        let min_u = drawn.iter().map(|p| p.0).min().unwrap();
        let max_u = drawn.iter().map(|p| p.0).max().unwrap();
        let min_v = drawn.iter().map(|p| p.1).min().unwrap();
        let max_v = drawn.iter().map(|p| p.1).max().unwrap();
        let (u0, v0, d0) = cam.project(&k, [1.9, 0.4, 0.3]).unwrap();
        let (u1, v1, _) = cam.project(&k, [2.1, 0.2, 0.1]).unwrap();
        assert!((d0 - 1.9).abs() < 1e-9);
        assert!((f64::from(min_u) - u0).abs() <= 1.0, "{min_u} vs {u0}");
        assert!((f64::from(min_v) - v0).abs() <= 1.0, "{min_v} vs {v0}");
        assert!((f64::from(max_u) - u1).abs() <= 1.0, "{max_u} vs {u1}");
        assert!((f64::from(max_v) - v1).abs() <= 1.0, "{max_v} vs {v1}");
    }

    #[test]
    fn a_cylinder_straddling_the_camera_plane_is_clipped_not_smeared() {
        let (k, cam) = ahead();
        // Along the view, 0.3 m to the right (base −y), from 1 m behind to 1 m in front: every
        // point in front of the camera lands right of the centre column.
        let s = scene(
            vec![Item {
                shape: Shape::Cylinder {
                    radius_m: 0.05,
                    length_m: 2.0,
                },
                pose: Iso::from_xyz_rpy([0.0, -0.3, 0.0], [0.0, std::f64::consts::FRAC_PI_2, 0.0]),
                color_rgb: RED,
            }],
            [0.0, 0.0, -1.0],
        );
        let (f, report) = draw(k, cam, &s);
        assert!(report.triangles > 0);
        let mut right = 0;
        for y in 0..f.height {
            for x in 0..f.width {
                if f.pixel(x, y) != Some(BG) {
                    assert!(f64::from(x) > k.cx, "smear at ({x},{y})");
                    right += 1;
                }
            }
        }
        assert!(right > 200, "{right} pixels drawn");
        // And the same tube across the camera's plane sideways (through x = 0): only its
        // front half shows, on both sides of the centre, never wrapped around.
        let s = scene(
            vec![Item {
                shape: Shape::Cylinder {
                    radius_m: 0.05,
                    length_m: 4.0,
                },
                pose: Iso::from_xyz_rpy(
                    [0.005, 0.0, -0.2],
                    [std::f64::consts::FRAC_PI_2, 0.0, 0.0],
                ),
                color_rgb: RED,
            }],
            [0.0, 0.0, -1.0],
        );
        let (f, _) = draw(k, cam, &s);
        for y in 0..f.height {
            for x in 0..f.width {
                if f.pixel(x, y) != Some(BG) {
                    // Below the horizon only: the tube is 0.15–0.25 m under the camera.
                    assert!(f64::from(y) > k.cy, "wrapped to ({x},{y})");
                }
            }
        }
    }

    /// A 320×240 camera in front of and above the table's centre, and a table point inside
    /// the footprint of a 10 cm box centred over (0, 0) that the box, hovering, does not hide.
    fn shadow_setup() -> (Intrinsics, CameraPose, [f64; 3]) {
        let k = Intrinsics::from_fov(320, 240, 60.0).unwrap();
        (k, camera([0.0, -1.0, 1.0], [0.0; 3]), [0.0, -0.035, 0.0])
    }

    fn shadow_scene(box_centre: [f64; 3]) -> Scene {
        scene(vec![table(), cube(box_centre, 0.1, RED)], [0.0, 0.0, -1.0])
    }

    #[test]
    fn the_shadow_of_a_hovering_box_darkens_the_table_below_it_and_leaves_with_it() {
        let (k, cam, under) = shadow_setup();
        let (bare, _) = draw(k, cam, &scene(vec![table()], [0.0, 0.0, -1.0]));
        let lit = pixel_at(&bare, &k, &cam, under);
        assert_eq!(lit, TABLE);
        let (hover, _) = draw(k, cam, &shadow_scene([0.0, 0.0, 0.1]));
        let dark = pixel_at(&hover, &k, &cam, under);
        assert!(
            dark[0] == dark[1] && dark[1] == dark[2],
            "not table: {dark:?}"
        );
        assert!(
            f64::from(dark[0]) < 0.7 * f64::from(lit[0]),
            "{dark:?} vs {lit:?}"
        );
        // The box itself is not darkened by its own shadow: it looks as it does with no table.
        let (alone, _) = draw(
            k,
            cam,
            &scene(vec![cube([0.0, 0.0, 0.1], 0.1, RED)], [0.0, 0.0, -1.0]),
        );
        for p in [[0.0, -0.05, 0.1], [0.0, 0.0, 0.15], [0.03, -0.05, 0.07]] {
            assert_eq!(
                pixel_at(&hover, &k, &cam, p),
                pixel_at(&alone, &k, &cam, p),
                "{p:?}"
            );
        }
        // Far from the footprint the table is untouched.
        assert_eq!(pixel_at(&hover, &k, &cam, [0.0, -0.3, 0.0]), lit);
        assert_eq!(pixel_at(&hover, &k, &cam, [0.4, 0.0, 0.0]), lit);
        // Moved far sideways, on the table or off it: no shadow is left at that pixel.
        for centre in [[0.6, 0.0, 0.1], [3.0, 0.0, 0.1]] {
            let (moved, _) = draw(k, cam, &shadow_scene(centre));
            assert_eq!(pixel_at(&moved, &k, &cam, under), lit, "{centre:?}");
        }
        // Below the table (or the camera below it): no shadow.
        let (sunk, _) = draw(k, cam, &shadow_scene([0.0, 0.0, -0.2]));
        assert_eq!(pixel_at(&sunk, &k, &cam, under), lit);
    }

    #[test]
    fn the_shadow_darkens_as_the_box_comes_down_and_hugs_it_on_contact() {
        let (k, cam, under) = shadow_setup();
        let value = |gap_m: f64| {
            let (f, _) = draw(k, cam, &shadow_scene([0.0, 0.0, gap_m + 0.05]));
            pixel_at(&f, &k, &cam, under)[0]
        };
        let (high, low) = (value(0.25), value(0.05));
        assert!(
            low + 20 < high && high < TABLE[0],
            "5 cm {low}, 25 cm {high}"
        );
        // Resting on the table the footprint is hidden by the box itself; the soft edge shows
        // as a dark rim on the table right below its bottom edge in the picture.
        let (f, _) = draw(k, cam, &shadow_scene([0.0, 0.0, 0.05]));
        let column = k.cx.round() as u32;
        let is_red = |p: [u8; 3]| p[0] > p[1] + 40;
        let bottom = (0..f.height)
            .filter(|&y| is_red(f.pixel(column, y).unwrap()))
            .max()
            .unwrap();
        let rim = f.pixel(column, bottom + 1).unwrap();
        assert!(rim[0] == rim[1] && rim[0] < TABLE[0] - 20, "rim {rim:?}");
        assert_eq!(f.pixel(column, bottom + 25), Some(TABLE));
    }

    #[test]
    fn degenerate_items_draw_nothing_and_are_counted() {
        let (k, cam) = ahead();
        let nan = f64::NAN;
        let bad = [
            cube([2.0, 0.0, 0.0], 0.0, RED),
            cube([2.0, nan, 0.0], 0.4, RED),
            Item {
                pose: Iso {
                    p_base_m: [2.0, 0.0, 0.0],
                    q_xyzw: [0.0; 4],
                },
                ..cube([0.0; 3], 0.4, RED)
            },
            Item {
                pose: Iso {
                    p_base_m: [2.0, 0.0, 0.0],
                    q_xyzw: [nan, 0.0, 0.0, 1.0],
                },
                ..cube([0.0; 3], 0.4, RED)
            },
            Item {
                shape: Shape::Cylinder {
                    radius_m: -0.1,
                    length_m: 1.0,
                },
                ..cube([2.0, 0.0, 0.0], 0.4, RED)
            },
            Item {
                shape: Shape::Sphere {
                    radius_m: f64::INFINITY,
                },
                ..cube([2.0, 0.0, 0.0], 0.4, RED)
            },
            Item {
                shape: Shape::Plane {
                    half_extent_m: [1.0, nan],
                },
                ..cube([2.0, 0.0, 0.0], 0.4, RED)
            },
            cube([1e300, 0.0, 0.0], 0.4, RED),
        ];
        let (f, report) = draw(k, cam, &scene(bad.to_vec(), [0.0, 0.0, -1.0]));
        assert!(only_background(&f));
        assert_eq!(report.items_skipped, bad.len());
        assert_eq!(report.items_drawn, 0);
        // A bad light falls back to light from above and says so; good items still draw.
        let (f, report) = draw(
            k,
            cam,
            &scene(
                vec![cube([2.0, 0.0, 0.0], 0.4, RED), bad[1]],
                [nan, 0.0, 0.0],
            ),
        );
        assert!(report.light_fallback);
        assert_eq!((report.items_drawn, report.items_skipped), (1, 1));
        assert_ne!(f.pixel(80, 60), Some(BG));
    }

    #[test]
    fn a_bad_camera_is_refused() {
        let (k, cam) = ahead();
        assert!(matches!(
            Renderer::new(Intrinsics { width: 0, ..k }, cam),
            Err(CameraError::Size { .. })
        ));
        assert!(matches!(
            Renderer::new(Intrinsics { fx: -1.0, ..k }, cam),
            Err(CameraError::Intrinsics { .. })
        ));
        let mut bad = cam;
        bad.r_base_cam[1][2] = f64::NAN;
        assert!(matches!(
            Renderer::new(k, bad),
            Err(CameraError::NotFinite { .. })
        ));
    }

    #[test]
    fn frames_do_not_leak_into_each_other() {
        let (k, cam, _) = shadow_setup();
        let mut r = Renderer::new(k, cam).unwrap();
        let a = shadow_scene([0.0, 0.0, 0.1]);
        let b = scene(vec![cube([0.3, 0.2, 0.4], 0.3, GREEN)], [0.3, 0.2, -1.0]);
        let mut f = RgbFrame::black(7, 3);
        r.render(&a, &mut f);
        let first = f.clone();
        r.render(&b, &mut f);
        assert_ne!(f, first);
        r.render(&a, &mut f);
        assert_eq!(f, first);
        assert_eq!(f.data.len(), 3 * 320 * 240);
    }

    #[test]
    fn curved_surfaces_are_shaded_smoothly_across_their_facets() {
        // A sphere lit from the side: brightness falls steadily across it, with no step larger
        // than a flat facet's would be.
        let (k, cam) = ahead();
        let s = scene(
            vec![Item {
                shape: Shape::Sphere { radius_m: 0.5 },
                pose: Iso::from_translation([2.0, 0.0, 0.0]),
                color_rgb: [250, 250, 250],
            }],
            [0.0, -1.0, 0.0],
        );
        let (f, _) = draw(k, cam, &s);
        let row: Vec<u8> = (0..f.width)
            .map(|x| f.pixel(x, 60).unwrap())
            .filter(|p| *p != BG)
            .map(|p| p[0])
            .collect();
        assert!(row.len() > 50);
        // Light travels towards −y (image right), so the left (+y) side is lit.
        assert!(row[3] > row[row.len() - 4] + 100, "{row:?}");
        // Flat 30° facets would step by tens of levels; Gouraud moves a few per pixel. The
        // outermost pixels sit on the silhouette polygon and are left out.
        let inner = &row[2..row.len() - 2];
        let max_step = inner.windows(2).map(|w| w[0].abs_diff(w[1])).max().unwrap();
        assert!(max_step < 20, "step {max_step} in {row:?}");
    }
}
