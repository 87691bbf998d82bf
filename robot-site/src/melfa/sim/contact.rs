//! Force/torque contact model of the simulator: a static world of a table plane and
//! axis-aligned boxes, penalty contact at the tool point, series stiffness of environment and
//! robot (stiffness-control mode), seeded sensor noise.
//!
//! Owns: geometry and the wrench formula. Must never read a clock or touch I/O; randomness only
//! from the seeded generator it is handed.

use nalgebra::{Isometry3, Vector3};
use rand::Rng;

/// An axis-aligned box in the base frame (m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Aabb {
    /// Minimum corner (m).
    pub min_m: [f64; 3],
    /// Maximum corner (m).
    pub max_m: [f64; 3],
}

/// The static environment, in the base frame.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct World {
    /// Height of the table top (m); the table fills everything below it. `None` = no table.
    pub table_z_m: Option<f64>,
    /// Rigid boxes.
    pub boxes: Vec<Aabb>,
}

/// Stiffness and noise of the contact model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ContactParams {
    /// Environment stiffness (N/m): table, parts, gripper pads.
    pub env_stiffness_n_m: f64,
    /// Cartesian stiffness of the robot in stiffness-control mode (N/m).
    pub robot_stiffness_n_m: f64,
    /// Standard deviation of the force noise per axis (N).
    pub force_noise_n: f64,
    /// Standard deviation of the torque noise per axis (N·m).
    pub torque_noise_nm: f64,
    /// Seed of the noise generator.
    pub seed: u64,
}

impl Default for ContactParams {
    /// 50 kN/m environment in series with a 2 kN/m robot stiffness gives ≈1.9 kN/m, i.e. about
    /// 19 N per cm of commanded penetration — soft enough that the site's 60 N force limit trips
    /// before anything breaks, the regime the paper's stiffness-controlled contact tasks run in.
    fn default() -> Self {
        ContactParams {
            env_stiffness_n_m: 50_000.0,
            robot_stiffness_n_m: 2_000.0,
            force_noise_n: 0.05,
            torque_noise_nm: 0.002,
            seed: 7,
        }
    }
}

impl ContactParams {
    /// Series combination `k = k_env·k_robot / (k_env + k_robot)` (N/m).
    pub fn effective_stiffness_n_m(&self) -> f64 {
        let s = self.env_stiffness_n_m + self.robot_stiffness_n_m;
        if s > 0.0 {
            self.env_stiffness_n_m * self.robot_stiffness_n_m / s
        } else {
            0.0
        }
    }
}

impl World {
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

/// Contact wrench measured by the wrist sensor (at the flange), expressed in the tool frame:
/// `F_base = k_eff · depth · n` at the tool point, `F_tool = Rᵀ F_base`,
/// `τ_tool = Rᵀ ((p_tool − p_flange) × F_base)`, plus Gaussian noise. Returns
/// `[fx, fy, fz, tx, ty, tz]` (N, N·m) and the noise-free base-frame force (N).
pub fn wrench_tool<R: Rng>(
    world: &World,
    params: &ContactParams,
    base_from_tool: &Isometry3<f64>,
    base_from_flange: &Isometry3<f64>,
    rng: &mut R,
) -> ([f64; 6], Vector3<f64>) {
    let p_tool = base_from_tool.translation.vector;
    let f_base = match world.penetration(&p_tool) {
        Some((depth, n)) => n * (params.effective_stiffness_n_m() * depth),
        None => Vector3::zeros(),
    };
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
    (w, f_base)
}

#[cfg(test)]
mod tests {
    //! Geometry and the series-stiffness formula.
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn table_contact_uses_series_stiffness() {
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
        assert!((k - 50_000.0 * 2_000.0 / 52_000.0).abs() < 1e-9);
        // Tool 1 cm into the table, tool frame = base frame rotated 180° about x (pointing down).
        let rot = UnitQuaternion::from_euler_angles(std::f64::consts::PI, 0.0, 0.0);
        let tool = Isometry3::from_parts(Translation3::new(0.5, 0.0, 0.09), rot);
        let flange = Isometry3::from_parts(Translation3::new(0.5, 0.0, 0.19), rot);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let (w, f_base) = wrench_tool(&world, &params, &tool, &flange, &mut rng);
        assert!((f_base.z - k * 0.01).abs() < 1e-9);
        // In the downward-pointing tool frame the table pushes along −z_tool.
        assert!((w[2] + k * 0.01).abs() < 1e-9, "{w:?}");
        // The lever is along the force, so no torque.
        assert!(w[3].abs() < 1e-9 && w[4].abs() < 1e-9 && w[5].abs() < 1e-9);
        // Free space: zero wrench.
        let free = Isometry3::from_parts(Translation3::new(0.5, 0.0, 0.3), rot);
        let (w, _) = wrench_tool(&world, &params, &free, &flange, &mut rng);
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
        let world = World::default();
        let params = ContactParams::default();
        let iso = Isometry3::identity();
        let mut a = ChaCha8Rng::seed_from_u64(3);
        let mut b = ChaCha8Rng::seed_from_u64(3);
        let mut sum_sq = 0.0;
        let n = 4000;
        for _ in 0..n {
            let (wa, _) = wrench_tool(&world, &params, &iso, &iso, &mut a);
            let (wb, _) = wrench_tool(&world, &params, &iso, &iso, &mut b);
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
