//! The `sim` camera's scene: the simulator's world (`[sim.world]`: the table and the boxes) and
//! the arm drawn from its URDF visual geometry, posed from the measured joints.
//!
//! Owns: reading the URDF's visuals and materials once, the world's colours, and composing each
//! frame's [`Scene`] from the joints.
//! Must never: read a clock or the control thread's state itself (the joints are passed in), or
//! panic on a URDF or joint vector it cannot use (an unusable visual is left out, counted).

use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use teleop_camera::scene::{Iso, Item, Scene, Shape};
use teleop_protocol::messages::JOINT_NAMES;
use teleop_viz::TfTree;

use crate::melfa::sim::World;

/// Background: a light grey-blue wall.
const BACKGROUND_RGB: [u8; 3] = [196, 204, 214];
/// The table top (or, without a table, the floor the base stands on).
const TABLE_RGB: [u8; 3] = [176, 142, 104];
const FLOOR_RGB: [u8; 3] = [150, 152, 156];
/// Boxes get these in turn, so neighbours differ.
const BOX_RGB: [[u8; 3]; 6] = [
    [214, 64, 52],
    [52, 120, 214],
    [236, 178, 40],
    [60, 170, 96],
    [150, 80, 190],
    [230, 120, 40],
];
/// Half extents of the table top around the task area, m.
const TABLE_HALF_M: [f64; 2] = [0.75, 0.8];
/// Centre of the table top in x and y, m (in front of the base, where the tasks are).
const TABLE_CENTRE_M: [f64; 2] = [0.45, 0.0];
/// Sun-like light from above, in front and to the left of the camera.
const LIGHT_DIR_BASE: [f64; 3] = [-0.35, 0.45, -0.82];

/// One visual of a link: its shape, where it sits in the link frame, its colour.
#[derive(Debug, Clone)]
struct Visual {
    link: String,
    shape: Shape,
    origin: Isometry3<f64>,
    color_rgb: [u8; 3],
}

/// The world and the arm's visuals, ready to pose every frame.
#[derive(Debug)]
pub struct SimScene {
    tree: TfTree,
    visuals: Vec<Visual>,
    fixed: Vec<Item>,
    /// Visuals of the URDF that cannot be drawn (meshes, bad numbers).
    pub skipped_visuals: usize,
}

/// Why the scene could not be built.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SimSceneError {
    /// The URDF does not parse.
    #[error("robot description: {0}")]
    Urdf(String),
    /// Its transform tree cannot be built.
    #[error("robot description: {0}")]
    Tree(#[from] teleop_viz::derive::TfError),
}

fn rgb_of(rgba: &[f64]) -> Option<[u8; 3]> {
    let c = |v: f64| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    match rgba {
        [r, g, b, ..] if [*r, *g, *b].iter().all(|v| v.is_finite()) => Some([c(*r), c(*g), c(*b)]),
        _ => None,
    }
}

fn iso_of(p: [f64; 3], rpy: [f64; 3]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(p[0], p[1], p[2]),
        UnitQuaternion::from_euler_angles(rpy[0], rpy[1], rpy[2]),
    )
}

fn to_iso(i: &Isometry3<f64>) -> Iso {
    let t = i.translation.vector;
    let q = i.rotation.coords;
    Iso {
        p_base_m: [t.x, t.y, t.z],
        q_xyzw: [q.x, q.y, q.z, q.w],
    }
}

impl SimScene {
    /// The scene of `world` with the arm of `urdf`.
    pub fn new(urdf: &str, world: &World) -> Result<Self, SimSceneError> {
        let robot =
            urdf_rs::read_from_string(urdf).map_err(|e| SimSceneError::Urdf(e.to_string()))?;
        let tree = TfTree::from_urdf(urdf)?;
        let named: Vec<(String, [u8; 3])> = robot
            .materials
            .iter()
            .filter_map(|m| {
                let c = m.color.as_ref()?;
                Some((m.name.clone(), rgb_of(&c.rgba.0)?))
            })
            .collect();
        let mut visuals = Vec::new();
        let mut skipped_visuals = 0;
        for link in &robot.links {
            for v in &link.visual {
                let shape = match &v.geometry {
                    urdf_rs::Geometry::Box { size } => Shape::Box { size_m: size.0 },
                    urdf_rs::Geometry::Cylinder { radius, length } => Shape::Cylinder {
                        radius_m: *radius,
                        length_m: *length,
                    },
                    urdf_rs::Geometry::Sphere { radius } => Shape::Sphere { radius_m: *radius },
                    _ => {
                        skipped_visuals += 1;
                        continue;
                    }
                };
                let color_rgb = v
                    .material
                    .as_ref()
                    .and_then(|m| {
                        m.color
                            .as_ref()
                            .and_then(|c| rgb_of(&c.rgba.0))
                            .or_else(|| named.iter().find(|(n, _)| *n == m.name).map(|(_, c)| *c))
                    })
                    .unwrap_or([200, 200, 200]);
                visuals.push(Visual {
                    link: link.name.clone(),
                    shape,
                    origin: iso_of(v.origin.xyz.0, v.origin.rpy.0),
                    color_rgb,
                });
            }
        }
        let (z, table_rgb) = match world.table_z_m {
            Some(z) => (z, TABLE_RGB),
            None => (0.0, FLOOR_RGB),
        };
        let mut fixed = vec![Item {
            shape: Shape::Plane {
                half_extent_m: TABLE_HALF_M,
            },
            pose: Iso::from_translation([TABLE_CENTRE_M[0], TABLE_CENTRE_M[1], z]),
            color_rgb: table_rgb,
        }];
        for (i, b) in world.boxes.iter().enumerate() {
            let size_m = [0, 1, 2].map(|k| b.max_m[k] - b.min_m[k]);
            let centre = [0, 1, 2].map(|k| 0.5 * (b.max_m[k] + b.min_m[k]));
            fixed.push(Item {
                shape: Shape::Box { size_m },
                pose: Iso::from_translation(centre),
                color_rgb: BOX_RGB[i % BOX_RGB.len()],
            });
        }
        Ok(Self {
            tree,
            visuals,
            fixed,
            skipped_visuals,
        })
    }

    /// The scene with the arm at the joints `q_rad` (`j1`…`j6`).
    pub fn scene(&self, q_rad: &[f64; 6], out: &mut Scene) {
        out.items.clear();
        out.items.extend_from_slice(&self.fixed);
        out.background_rgb = BACKGROUND_RGB;
        out.light_dir_base = LIGHT_DIR_BASE;
        let mut link_pose: Option<(&str, Isometry3<f64>)> = None;
        for v in &self.visuals {
            let pose = match link_pose {
                Some((l, p)) if l == v.link => Some(p),
                _ => self.tree.pose_of(&v.link, &JOINT_NAMES, q_rad),
            };
            let Some(p) = pose else {
                continue;
            };
            link_pose = Some((&v.link, p));
            out.items.push(Item {
                shape: v.shape,
                pose: to_iso(&(p * v.origin)),
                color_rgb: v.color_rgb,
            });
        }
    }

    /// Items drawn every frame besides the arm (the table and the boxes).
    pub fn fixed_items(&self) -> usize {
        self.fixed.len()
    }

    /// The arm's visuals.
    pub fn arm_items(&self) -> usize {
        self.visuals.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::melfa::sim::Aabb;
    use teleop_camera::frame::RgbFrame;
    use teleop_camera::render::Renderer;
    use teleop_camera::scene::{CameraPose, Intrinsics, look_at};

    fn world() -> World {
        World {
            table_z_m: Some(0.0),
            boxes: vec![Aabb {
                min_m: [0.40, -0.25, 0.0],
                max_m: [0.50, -0.15, 0.08],
            }],
        }
    }

    fn render(scene: &Scene) -> RgbFrame {
        let (p, rpy) = look_at(
            crate::camera::config::SIM_VIEW_EYE_M,
            crate::camera::config::SIM_VIEW_TARGET_M,
            [0.0, 0.0, 1.0],
        )
        .unwrap();
        let k = Intrinsics::from_fov(320, 240, 60.0).unwrap();
        let mut r = Renderer::new(k, CameraPose::from_xyz_rpy(p, rpy).unwrap()).unwrap();
        let mut f = RgbFrame::black(320, 240);
        r.render(scene, &mut f);
        f
    }

    #[test]
    fn the_arm_comes_from_the_urdf_and_the_world_from_the_config() {
        let s = SimScene::new(crate::kinematics::RV5AS_URDF, &world()).unwrap();
        assert_eq!(s.skipped_visuals, 0);
        assert_eq!(s.fixed_items(), 2, "the table and one box");
        assert!(s.arm_items() >= 8, "{}", s.arm_items());
        let mut scene = Scene {
            items: vec![],
            background_rgb: [0; 3],
            light_dir_base: [0.0, 0.0, -1.0],
        };
        s.scene(&[0.0; 6], &mut scene);
        assert_eq!(scene.items.len(), s.fixed_items() + s.arm_items());
        // The flange sits on top of the upright arm: at z = 0.254 + 0.410 + 0.500 + 0.125.
        let top = scene
            .items
            .iter()
            .map(|i| i.pose.p_base_m[2])
            .fold(f64::MIN, f64::max);
        assert!((top - 1.283).abs() < 0.01, "{top}");
    }

    #[test]
    fn moving_a_joint_changes_the_picture_where_the_arm_is() {
        let s = SimScene::new(crate::kinematics::RV5AS_URDF, &world()).unwrap();
        let mut scene = Scene {
            items: vec![],
            background_rgb: [0; 3],
            light_dir_base: [0.0, 0.0, -1.0],
        };
        s.scene(&[0.0, 0.3, 1.2, 0.0, 1.0, 0.0], &mut scene);
        let a = render(&scene);
        s.scene(&[0.6, 0.3, 1.2, 0.0, 1.0, 0.0], &mut scene);
        let b = render(&scene);
        let changed = a
            .data
            .chunks(3)
            .zip(b.data.chunks(3))
            .filter(|(x, y)| x != y)
            .count();
        assert!(changed > 200, "only {changed} pixels changed");
        assert!(
            changed < 320 * 240 / 2,
            "{changed} pixels changed: more than the arm"
        );
    }

    #[test]
    fn a_urdf_that_does_not_parse_is_an_error_not_a_panic() {
        assert!(SimScene::new("<robot", &World::default()).is_err());
    }
}
