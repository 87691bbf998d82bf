//! Cost of one software-rendered frame of the simulated cell (plain `std::time::Instant`, no
//! harness).
//!
//! Run: `cargo bench -p teleop-camera --bench render [-- --frames N] [-- --dump DIR]`.
//! A representative cell: the table top, 6 boxes on it and an arm of 12 primitives (cylinders,
//! spheres, boxes) moving a little every frame, seen by a 70° camera from the front right, at
//! 640×480 and 1280×720. Baseline, measured in the same run and interleaved frame by frame: the
//! same renderer drawing an empty scene (clearing the picture and its depth and plane buffers,
//! nothing else). Prints p50 / p99 / max in ms and each as a ratio to the baseline.
//! Target: 640×480 well under 10 ms on one core. `--dump DIR` writes the first frame of each
//! size as a binary PPM for a look.

use std::hint::black_box;
use std::time::Instant;

use teleop_camera::frame::RgbFrame;
use teleop_camera::render::Renderer;
use teleop_camera::scene::{
    CameraPose, Intrinsics, Iso, Item, Mat3, Scene, Shape, look_at, rotation_from_rpy,
};

const DEFAULT_FRAMES: usize = 600;
const WARM_UP: usize = 30;

/// A pose as rotation and translation, for chaining the arm's links.
#[derive(Clone, Copy)]
struct Pose {
    r: Mat3,
    p: [f64; 3],
}

impl Pose {
    fn new(p: [f64; 3], rpy: [f64; 3]) -> Self {
        Pose {
            r: rotation_from_rpy(rpy),
            p,
        }
    }

    fn then(&self, child: &Pose) -> Pose {
        let mut r = [[0.0; 3]; 3];
        for (i, row) in r.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = (0..3).map(|k| self.r[i][k] * child.r[k][j]).sum();
            }
        }
        let p =
            [0, 1, 2].map(|i| self.p[i] + (0..3).map(|k| self.r[i][k] * child.p[k]).sum::<f64>());
        Pose { r, p }
    }

    fn iso(&self) -> Iso {
        Iso::from_rotation_matrix(self.p, &self.r)
    }
}

fn item(shape: Shape, at: &Pose, color_rgb: [u8; 3]) -> Item {
    Item {
        shape,
        pose: at.iso(),
        color_rgb,
    }
}

/// The cell at frame `i`: table, 6 boxes, a 6-joint arm drawn with 12 primitives.
fn cell(i: usize, items: &mut Vec<Item>) {
    items.clear();
    let t = i as f64 * 0.03;
    items.push(item(
        Shape::Plane {
            half_extent_m: [0.7, 0.5],
        },
        &Pose::new([0.35, 0.0, 0.0], [0.0; 3]),
        [170, 160, 140],
    ));
    let colors = [
        [200, 40, 40],
        [40, 160, 60],
        [40, 80, 200],
        [220, 180, 30],
        [160, 60, 180],
        [30, 170, 170],
    ];
    for (n, c) in colors.iter().enumerate() {
        let x = 0.25 + 0.12 * (n % 3) as f64;
        let y = if n < 3 { 0.22 } else { -0.25 };
        let s = 0.04 + 0.01 * n as f64;
        items.push(item(
            Shape::Box { size_m: [s; 3] },
            &Pose::new([x, y, 0.5 * s], [0.0, 0.0, 0.3 * n as f64]),
            *c,
        ));
    }
    let grey = [190, 190, 200];
    let dark = [70, 70, 80];
    let q = [
        0.4 * t.sin(),
        -0.3 + 0.2 * (0.7 * t).sin(),
        1.2 + 0.2 * (0.9 * t).cos(),
        0.3 * (1.3 * t).sin(),
        0.9 + 0.2 * (1.1 * t).sin(),
        t,
    ];
    let cyl = |radius_m, length_m| Shape::Cylinder { radius_m, length_m };
    let base = Pose::new([0.0; 3], [0.0; 3]);
    items.push(item(
        cyl(0.09, 0.2),
        &base.then(&Pose::new([0.0, 0.0, 0.1], [0.0; 3])),
        dark,
    ));
    let j1 = base.then(&Pose::new([0.0, 0.0, 0.25], [0.0, 0.0, q[0]]));
    items.push(item(Shape::Sphere { radius_m: 0.08 }, &j1, grey));
    let j2 = j1.then(&Pose::new([0.0, 0.0, 0.0], [0.0, q[1], 0.0]));
    items.push(item(
        Shape::Box {
            size_m: [0.08, 0.1, 0.3],
        },
        &j2.then(&Pose::new([0.0, 0.0, 0.15], [0.0; 3])),
        grey,
    ));
    let j3 = j2.then(&Pose::new([0.0, 0.0, 0.3], [0.0, q[2], 0.0]));
    items.push(item(
        cyl(0.06, 0.14),
        &j3.then(&Pose::new(
            [0.0; 3],
            [std::f64::consts::FRAC_PI_2, 0.0, 0.0],
        )),
        dark,
    ));
    items.push(item(
        cyl(0.045, 0.27),
        &j3.then(&Pose::new([0.0, 0.0, 0.135], [0.0; 3])),
        grey,
    ));
    let j4 = j3.then(&Pose::new([0.0, 0.0, 0.27], [0.0, 0.0, q[3]]));
    items.push(item(Shape::Sphere { radius_m: 0.05 }, &j4, dark));
    let j5 = j4.then(&Pose::new([0.0; 3], [0.0, q[4], 0.0]));
    items.push(item(
        cyl(0.04, 0.08),
        &j5.then(&Pose::new([0.0, 0.0, 0.04], [0.0; 3])),
        grey,
    ));
    let j6 = j5.then(&Pose::new([0.0, 0.0, 0.08], [0.0, 0.0, q[5]]));
    items.push(item(
        cyl(0.035, 0.02),
        &j6.then(&Pose::new([0.0, 0.0, 0.01], [0.0; 3])),
        dark,
    ));
    items.push(item(
        Shape::Box {
            size_m: [0.1, 0.05, 0.04],
        },
        &j6.then(&Pose::new([0.0, 0.0, 0.04], [0.0; 3])),
        grey,
    ));
    let gap = 0.025 + 0.01 * (2.0 * t).sin();
    for side in [-1.0, 1.0] {
        items.push(item(
            Shape::Box {
                size_m: [0.012, 0.03, 0.06],
            },
            &j6.then(&Pose::new([side * gap, 0.0, 0.09], [0.0; 3])),
            dark,
        ));
    }
    items.push(item(
        cyl(0.008, 0.05),
        &j6.then(&Pose::new([0.0, 0.0, 0.145], [0.0; 3])),
        [230, 120, 30],
    ));
}

struct Stats {
    p50_ms: f64,
    p99_ms: f64,
    max_ms: f64,
}

fn stats(mut ms: Vec<f64>) -> Stats {
    ms.sort_by(f64::total_cmp);
    let at = |p: f64| ms[((ms.len() - 1) as f64 * p).round() as usize];
    Stats {
        p50_ms: at(0.50),
        p99_ms: at(0.99),
        max_ms: at(1.0),
    }
}

fn write_ppm(path: &std::path::Path, f: &RgbFrame) -> std::io::Result<()> {
    let mut bytes = format!("P6\n{} {}\n255\n", f.width, f.height).into_bytes();
    bytes.extend_from_slice(&f.data);
    std::fs::write(path, bytes)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let value_of = |flag: &str| {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1))
            .cloned()
    };
    let frames = value_of("--frames")
        .and_then(|v| v.parse::<usize>().ok())
        .unwrap_or(DEFAULT_FRAMES)
        .max(10);
    let dump = value_of("--dump").map(std::path::PathBuf::from);
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!(
        "render bench: {frames} frames per size after {WARM_UP} warm-up, baseline interleaved; \
         load at start: {}",
        load.trim()
    );
    let (eye, rpy) = match look_at([1.45, -1.05, 0.95], [0.3, 0.0, 0.15], [0.0, 0.0, 1.0]) {
        Ok(v) => v,
        Err(e) => {
            eprintln!("camera: {e}");
            std::process::exit(1);
        }
    };
    let Ok(pose) = CameraPose::from_xyz_rpy(eye, rpy) else {
        eprintln!("camera pose refused");
        std::process::exit(1);
    };
    let empty = Scene {
        items: Vec::new(),
        background_rgb: [40, 44, 52],
        light_dir_base: [-0.3, 0.4, -1.0],
    };
    let mut scene = empty.clone();
    for (w, h) in [(640, 480), (1280, 720)] {
        let k = match Intrinsics::from_fov(w, h, 70.0) {
            Ok(k) => k,
            Err(e) => {
                eprintln!("intrinsics: {e}");
                std::process::exit(1);
            }
        };
        let mut renderer = match Renderer::new(k, pose) {
            Ok(r) => r,
            Err(e) => {
                eprintln!("renderer: {e}");
                std::process::exit(1);
            }
        };
        let mut frame = RgbFrame::black(w, h);
        let mut triangles = 0;
        for i in 0..WARM_UP {
            cell(i, &mut scene.items);
            renderer.render(&scene, &mut frame);
            renderer.render(&empty, &mut frame);
        }
        if let Some(dir) = &dump {
            cell(0, &mut scene.items);
            renderer.render(&scene, &mut frame);
            let path = dir.join(format!("render-{w}x{h}.ppm"));
            match write_ppm(&path, &frame) {
                Ok(()) => println!("wrote {}", path.display()),
                Err(e) => eprintln!("{}: {e}", path.display()),
            }
        }
        let mut base_ms = Vec::with_capacity(frames);
        let mut scene_ms = Vec::with_capacity(frames);
        for i in 0..frames {
            let t0 = Instant::now();
            black_box(renderer.render(black_box(&empty), &mut frame));
            base_ms.push(t0.elapsed().as_secs_f64() * 1e3);
            cell(i, &mut scene.items);
            let t0 = Instant::now();
            let report = renderer.render(black_box(&scene), &mut frame);
            scene_ms.push(t0.elapsed().as_secs_f64() * 1e3);
            triangles = black_box(report).triangles;
        }
        let (b, s) = (stats(base_ms), stats(scene_ms));
        println!(
            "{w}x{h} baseline (clear only)  p50 {:>6.3} ms  p99 {:>6.3} ms  max {:>6.3} ms",
            b.p50_ms, b.p99_ms, b.max_ms
        );
        println!(
            "{w}x{h} cell, {} items       p50 {:>6.3} ms  p99 {:>6.3} ms  max {:>6.3} ms  \
             ({triangles} triangles in the last frame)",
            scene.items.len(),
            s.p50_ms,
            s.p99_ms,
            s.max_ms
        );
        println!(
            "{w}x{h} ratio cell/baseline    p50 {:>6.2}x     p99 {:>6.2}x",
            s.p50_ms / b.p50_ms,
            s.p99_ms / b.p99_ms
        );
    }
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!("load at end: {}", load.trim());
}
