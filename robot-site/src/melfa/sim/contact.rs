//! Force/torque contact model of the simulator: a world of a table plane and axis-aligned
//! boxes, point contact at the tool point, the environment in series with the arm, seeded
//! sensor noise (docs/CONTRACT.md §6.3a, docs/SIMULATOR.md "Contact").
//!
//! The servo drives the *servo pose* (where the position loop holds the arm); the environment
//! (stiffness `k_env`) and the arm (stiffness `k_arm`: the structure and position loop of a
//! position-controlled arm, or the controller's own compliance when that mode is modelled) are
//! two springs in series between the servo pose and the surface. For a servo pose `d` deep:
//! `F = k_env·k_arm/(k_env + k_arm) · d`, the tool stops `F / k_env` inside the surface and the
//! rest, `F / k_arm`, is the following error contact adds ([`resolve`]).
//!
//! Owns: geometry, the contact resolution and the wrench formula. Must never read a clock or
//! touch I/O; randomness only from the seeded generator it is handed.

use nalgebra::{Isometry3, Vector3};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// An axis-aligned box in the base frame (m); `[[sim.world.boxes]]` in the site config.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Aabb {
    /// Minimum corner (m).
    pub min_m: [f64; 3],
    /// Maximum corner (m).
    pub max_m: [f64; 3],
}

/// The environment, in the base frame; `[sim.world]` in the site config.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct World {
    /// Height of the table top (m); the table fills everything below it. `None` = no table.
    pub table_z_m: Option<f64>,
    /// Rigid boxes.
    pub boxes: Vec<Aabb>,
}

/// `[sim]` of the site configuration: what the embedded simulator models beyond its defaults.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimSection {
    /// `[sim.world]`: the table and boxes the simulated arm can touch.
    pub world: World,
}

/// Stiffness and noise of the contact model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContactParams {
    /// Environment stiffness (N/m): table, parts, gripper pads.
    pub env_stiffness_n_m: f64,
    /// Cartesian stiffness of the arm under position control (N/m): structure, gears and the
    /// position loop. Assumed (no published RV-5AS value is available, melfa.md §9): 1 MN/m,
    /// the order of a small industrial arm's static TCP stiffness, so that the environment, not
    /// the arm, sets the contact stiffness of a position-controlled arm.
    pub arm_stiffness_n_m: f64,
    /// The controller's own compliance (N/m) when a controller-side stiffness mode is modelled;
    /// `None` (default): the controller runs plain position control, as under Mxt with no
    /// compliance function confirmed (docs/CONTACT.md), and any compliance is the site's
    /// admittance stage, upstream of the command — never modelled a second time here.
    pub controller_stiffness_n_m: Option<f64>,
    /// Contact force (N) above which the simulated controller raises a collision alarm
    /// ([`super::codes::COLLISION`]); `None` disables it. Assumed: the CR800's collision
    /// detection works from motor current and its level in N is not published (docs/CONTACT.md);
    /// 150 N is 2.5 × the site's default force limit, the force a rigid hit at speed reaches.
    pub collision_force_n: Option<f64>,
    /// Standard deviation of the force noise per axis (N).
    pub force_noise_n: f64,
    /// Standard deviation of the torque noise per axis (N·m).
    pub torque_noise_nm: f64,
    /// Seed of the noise generator.
    pub seed: u64,
}

impl Default for ContactParams {
    /// A 50 kN/m environment (a wooden table top or a plastic part under a point load) in
    /// series with the 1 MN/m position-controlled arm: ≈48 kN/m, 48 N per mm the servo pose is
    /// commanded into a surface. The site's admittance stage (`[contact] mode = "stiffness"`)
    /// is what makes contact soft; without it the force limit trips within a millimetre.
    fn default() -> Self {
        ContactParams {
            env_stiffness_n_m: 50_000.0,
            arm_stiffness_n_m: 1.0e6,
            controller_stiffness_n_m: None,
            collision_force_n: Some(150.0),
            force_noise_n: 0.05,
            torque_noise_nm: 0.002,
            seed: 7,
        }
    }
}

impl ContactParams {
    /// The arm's side of the series: the controller's compliance when modelled, else the
    /// position-controlled arm (N/m).
    pub fn robot_side_n_m(&self) -> f64 {
        self.controller_stiffness_n_m
            .unwrap_or(self.arm_stiffness_n_m)
    }

    /// Series combination `k = k_env·k_arm / (k_env + k_arm)` (N/m).
    pub fn effective_stiffness_n_m(&self) -> f64 {
        let k_arm = self.robot_side_n_m();
        let s = self.env_stiffness_n_m + k_arm;
        if s > 0.0 {
            self.env_stiffness_n_m * k_arm / s
        } else {
            0.0
        }
    }
}

/// A contact resolved from the servo pose: the force the surface pushes back with and how far
/// the tool point is held back from the servo pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Contact {
    /// Outward unit normal of the surface (base frame).
    pub normal: Vector3<f64>,
    /// Contact force magnitude, N (along `normal`, on the tool).
    pub force_n: f64,
    /// Penetration of the tool point into the surface, `F / k_env` (m).
    pub penetration_m: f64,
    /// How far the surface holds the tool point back from the servo pose along `normal`,
    /// `F / k_arm` (m): the following error contact adds.
    pub held_back_m: f64,
}

/// Resolves contact for a servo (position-loop) tool point `p_servo`: `None` when free.
pub fn resolve(world: &World, params: &ContactParams, p_servo: &Vector3<f64>) -> Option<Contact> {
    let (depth, normal) = world.penetration(p_servo)?;
    let force_n = params.effective_stiffness_n_m() * depth;
    let penetration_m = if params.env_stiffness_n_m > 0.0 {
        force_n / params.env_stiffness_n_m
    } else {
        depth
    };
    Some(Contact {
        normal,
        force_n,
        penetration_m,
        held_back_m: (depth - penetration_m).max(0.0),
    })
}

impl World {
    /// Finite values, and `min_m < max_m` on every axis of every box.
    pub fn validate(&self) -> Result<(), String> {
        if self.table_z_m.is_some_and(|z| !z.is_finite()) {
            return Err("table_z_m must be finite".into());
        }
        for (k, b) in self.boxes.iter().enumerate() {
            let ok = (0..3).all(|i| {
                b.min_m[i].is_finite() && b.max_m[i].is_finite() && b.min_m[i] < b.max_m[i]
            });
            if !ok {
                return Err(format!(
                    "boxes[{k}]: min_m {:?} must be finite and below max_m {:?} on every axis",
                    b.min_m, b.max_m
                ));
            }
        }
        Ok(())
    }

    /// Deepest penetration of point `p` (base frame) into the world: (depth m, outward unit
    /// normal of the surface pushed against). `None` when free.
    pub fn penetration(&self, p: &Vector3<f64>) -> Option<(f64, Vector3<f64>)> {
        let mut best: Option<(f64, Vector3<f64>)> = None;
        let mut consider = |d: f64, n: Vector3<f64>| {
            if d > 0.0 && best.is_none_or(|(bd, _)| d > bd) {
                best = Some((d, n));
            }
        };
        if let Some(z) = self.table_z_m {
            consider(z - p.z, Vector3::z());
        }
        for b in &self.boxes {
            let inside = (0..3).all(|i| p[i] > b.min_m[i] && p[i] < b.max_m[i]);
            if !inside {
                continue;
            }
            // Push out through the nearest face.
            let mut depth = f64::INFINITY;
            let mut normal = Vector3::z();
            for i in 0..3 {
                let to_min = p[i] - b.min_m[i];
                let to_max = b.max_m[i] - p[i];
                if to_min < depth {
                    depth = to_min;
                    normal = -Vector3::ith(i, 1.0);
                }
                if to_max < depth {
                    depth = to_max;
                    normal = Vector3::ith(i, 1.0);
                }
            }
            consider(depth, normal);
        }
        best
    }
}

/// Standard normal sample (Box–Muller), from any RNG.
fn gauss<R: Rng>(rng: &mut R) -> f64 {
    let u1: f64 = rng.random::<f64>().max(1e-300);
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// Contact wrench measured by the wrist sensor (at the flange), expressed in the tool frame,
/// for the base-frame force `f_base` acting at the (measured) tool point: `F_tool = Rᵀ F_base`,
/// `τ_tool = Rᵀ ((p_tool − p_flange) × F_base)`, plus Gaussian noise. Returns
/// `[fx, fy, fz, tx, ty, tz]` (N, N·m).
pub fn wrench_tool<R: Rng>(
    params: &ContactParams,
    f_base: &Vector3<f64>,
    base_from_tool: &Isometry3<f64>,
    base_from_flange: &Isometry3<f64>,
    rng: &mut R,
) -> [f64; 6] {
    let f_base = *f_base;
    let p_tool = base_from_tool.translation.vector;
    let lever = p_tool - base_from_flange.translation.vector;
    let t_base = lever.cross(&f_base);
    let r_inv = base_from_tool.rotation.inverse();
    let f_tool = r_inv * f_base;
    let t_tool = r_inv * t_base;
    let mut w = [f_tool.x, f_tool.y, f_tool.z, t_tool.x, t_tool.y, t_tool.z];
    for (i, v) in w.iter_mut().enumerate() {
        let sigma = if i < 3 {
            params.force_noise_n
        } else {
            params.torque_noise_nm
        };
        if sigma > 0.0 {
            *v += sigma * gauss(rng);
        }
    }
    w
}

#[cfg(test)]
mod tests {
    //! Geometry and the series-stiffness formula.
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn table_contact_uses_series_stiffness_and_holds_the_tool_at_the_surface() {
        let world = World {
            table_z_m: Some(0.10),
            boxes: vec![],
        };
        let params = ContactParams {
            force_noise_n: 0.0,
            torque_noise_nm: 0.0,
            ..ContactParams::default()
        };
        let k = params.effective_stiffness_n_m();
        assert!((k - 50_000.0 * 1.0e6 / 1.05e6).abs() < 1e-6);
        // Servo pose 1 cm into the table.
        let c = resolve(&world, &params, &Vector3::new(0.5, 0.0, 0.09)).unwrap();
        assert!((c.force_n - k * 0.01).abs() < 1e-9);
        // The tool sinks only F / k_env; the rest is held back (following error).
        assert!((c.penetration_m - c.force_n / 50_000.0).abs() < 1e-12);
        assert!((c.penetration_m + c.held_back_m - 0.01).abs() < 1e-12);
        // With the controller's own compliance modelled, it is the soft side of the series.
        let soft = ContactParams {
            controller_stiffness_n_m: Some(1_000.0),
            ..params
        };
        let c2 = resolve(&world, &soft, &Vector3::new(0.5, 0.0, 0.09)).unwrap();
        assert!((c2.force_n - 0.01 * 50_000.0 * 1_000.0 / 51_000.0).abs() < 1e-9);
        // Tool frame = base frame rotated 180° about x (pointing down).
        let rot = UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0);
        let tool = Isometry3::from_parts(Translation3::new(0.5, 0.0, 0.09), rot);
        let flange = Isometry3::from_parts(Translation3::new(0.5, 0.0, 0.19), rot);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let w = wrench_tool(&params, &(c.normal * c.force_n), &tool, &flange, &mut rng);
        // In the downward-pointing tool frame the table pushes along −z_tool.
        assert!((w[2] + k * 0.01).abs() < 1e-9, "{w:?}");
        // The lever is along the force, so no torque.
        assert!(w[3].abs() < 1e-9 && w[4].abs() < 1e-9 && w[5].abs() < 1e-9);
        // Free space: no contact, zero wrench.
        assert!(resolve(&world, &params, &Vector3::new(0.5, 0.0, 0.3)).is_none());
        let w = wrench_tool(&params, &Vector3::zeros(), &tool, &flange, &mut rng);
        assert_eq!(w, [0.0; 6]);
    }

    #[test]
    fn box_pushes_out_through_the_nearest_face() {
        let world = World {
            table_z_m: None,
            boxes: vec![Aabb {
                min_m: [0.0, 0.0, 0.0],
                max_m: [1.0, 1.0, 0.2],
            }],
        };
        let (d, n) = world.penetration(&Vector3::new(0.5, 0.5, 0.19)).unwrap();
        assert!((d - 0.01).abs() < 1e-12);
        assert_eq!(n, Vector3::z());
        let (d, n) = world.penetration(&Vector3::new(0.005, 0.5, 0.1)).unwrap();
        assert!((d - 0.005).abs() < 1e-12);
        assert_eq!(n, -Vector3::x());
        assert!(world.penetration(&Vector3::new(1.5, 0.5, 0.1)).is_none());
    }

    #[test]
    fn noise_is_seeded_and_has_the_configured_spread() {
        let params = ContactParams::default();
        let iso = Isometry3::identity();
        let mut a = ChaCha8Rng::seed_from_u64(3);
        let mut b = ChaCha8Rng::seed_from_u64(3);
        let mut sum_sq = 0.0;
        let n = 4000;
        let f = Vector3::zeros();
        for _ in 0..n {
            let wa = wrench_tool(&params, &f, &iso, &iso, &mut a);
            let wb = wrench_tool(&params, &f, &iso, &iso, &mut b);
            assert_eq!(wa, wb);
            sum_sq += wa[0] * wa[0];
        }
        let sigma = (sum_sq / n as f64).sqrt();
        assert!(
            (sigma - params.force_noise_n).abs() < 0.1 * params.force_noise_n,
            "{sigma}"
        );
    }
}
