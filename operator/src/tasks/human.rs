//! The human and tracker imperfections added on top of the nominal motion:
//!
//! - **Physiological tremor**: one dominant frequency `f₀ ∈ [9.2, 10.8]` Hz per run, slowly
//!   frequency-modulated by ±0.5 Hz (so the instantaneous frequency stays in 8.7–11.3 Hz) and
//!   amplitude-modulated by ±20 %, with a different phase and share per axis. The combined
//!   amplitude `A = √(Σ Aᵢ²)` is drawn in 0.40–0.75 mm, so the envelope stays within 0.32–0.90 mm.
//!   A small rotational tremor (0.3–0.8 mrad) rides along.
//! - **Postural sway**: two slow sinusoids per axis (0.15–0.6 Hz, 0.3–0.6 mm; 0.8–1.6 Hz,
//!   0.1–0.3 mm), the hand never quite holds still.
//! - **Tracker noise**: white Gaussian, σ 0.1–0.3 mm per axis and 0.2–0.5 mrad per axis, drawn from
//!   a counter-based hash of `(seed, t)`, so a sample is a pure function of its time stamp.
//! - **Tracking glitches**: a 2–5 cm jump lasting 1–3 samples at 90 Hz that then reverts. The
//!   jump's z component is never negative (a glitch must not push the target into the table).

use std::f64::consts::TAU;

use nalgebra::Vector3;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Rate the glitch lengths are counted in (the VR frame rate), Hz.
pub const GLITCH_RATE_HZ: f64 = 90.0;

/// Per-run tremor parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct Tremor {
    /// Dominant frequency, Hz.
    pub freq_hz: f64,
    /// Combined translational amplitude `√(Σ Aᵢ²)`, m.
    pub amplitude_m: f64,
    /// Relative amplitude-modulation depth (the envelope is `A·(1 ± depth)`).
    pub am_depth: f64,
    /// Peak frequency deviation of the frequency modulation, Hz.
    pub fm_dev_hz: f64,
    axis_amp_m: [f64; 3],
    axis_phase: [f64; 3],
    rot_amp_rad: [f64; 3],
    rot_phase: [f64; 3],
    am_hz: f64,
    am_phase: f64,
    fm_hz: f64,
}

impl Tremor {
    pub(crate) fn draw(rng: &mut ChaCha8Rng) -> Self {
        let freq_hz = rng.random_range(9.2..10.8);
        let amplitude_m = rng.random_range(0.40e-3..0.75e-3);
        // Axis shares: a random direction with every share at least 0.2 (tremor is 3-D).
        let mut w = [0.0_f64; 3];
        for wi in &mut w {
            *wi = rng.random_range(0.2..1.0);
        }
        let n = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
        let axis_amp_m = w.map(|wi| amplitude_m * wi / n);
        let axis_phase = [(); 3].map(|()| rng.random_range(0.0..TAU));
        let rot_amp_rad = [(); 3].map(|()| rng.random_range(0.3e-3..0.8e-3));
        let rot_phase = [(); 3].map(|()| rng.random_range(0.0..TAU));
        Self {
            freq_hz,
            amplitude_m,
            am_depth: 0.2,
            fm_dev_hz: 0.5,
            axis_amp_m,
            axis_phase,
            rot_amp_rad,
            rot_phase,
            am_hz: rng.random_range(0.2..0.6),
            am_phase: rng.random_range(0.0..TAU),
            fm_hz: rng.random_range(0.1..0.4),
        }
    }

    /// Tremor phase at `t_s`: `2π f₀ t + (Δf/f_m)·sin(2π f_m t)`, so the instantaneous frequency
    /// is `f₀ + Δf·cos(2π f_m t)`.
    fn phase(&self, t_s: f64) -> f64 {
        TAU * self.freq_hz * t_s + (self.fm_dev_hz / self.fm_hz) * (TAU * self.fm_hz * t_s).sin()
    }

    fn envelope(&self, t_s: f64) -> f64 {
        1.0 + self.am_depth * (TAU * self.am_hz * t_s + self.am_phase).sin()
    }

    /// Translational tremor at `t_s`, m.
    pub fn position_m(&self, t_s: f64) -> Vector3<f64> {
        let (ph, env) = (self.phase(t_s), self.envelope(t_s));
        Vector3::from_fn(|i, _| env * self.axis_amp_m[i] * (ph + self.axis_phase[i]).sin())
    }

    /// Rotational tremor at `t_s` (base-frame rotation vector), rad.
    pub fn rotation_rad(&self, t_s: f64) -> Vector3<f64> {
        let (ph, env) = (self.phase(t_s), self.envelope(t_s));
        Vector3::from_fn(|i, _| env * self.rot_amp_rad[i] * (ph + self.rot_phase[i]).sin())
    }

    /// Largest possible magnitude of [`Self::position_m`], m.
    pub fn peak_m(&self) -> f64 {
        self.amplitude_m * (1.0 + self.am_depth)
    }
}

/// Slow postural sway.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Sway {
    freq_hz: [[f64; 3]; 2],
    amp_m: [[f64; 3]; 2],
    phase: [[f64; 3]; 2],
}

impl Sway {
    pub(crate) fn draw(rng: &mut ChaCha8Rng) -> Self {
        let mut s = Self {
            freq_hz: [[0.0; 3]; 2],
            amp_m: [[0.0; 3]; 2],
            phase: [[0.0; 3]; 2],
        };
        for i in 0..3 {
            s.freq_hz[0][i] = rng.random_range(0.15..0.6);
            s.amp_m[0][i] = rng.random_range(0.3e-3..0.6e-3);
            s.freq_hz[1][i] = rng.random_range(0.8..1.6);
            s.amp_m[1][i] = rng.random_range(0.1e-3..0.3e-3);
            s.phase[0][i] = rng.random_range(0.0..TAU);
            s.phase[1][i] = rng.random_range(0.0..TAU);
        }
        s
    }

    pub(crate) fn position_m(&self, t_s: f64) -> Vector3<f64> {
        Vector3::from_fn(|i, _| {
            (0..2)
                .map(|k| {
                    self.amp_m[k][i] * (TAU * self.freq_hz[k][i] * t_s + self.phase[k][i]).sin()
                })
                .sum()
        })
    }
}

/// White tracker noise as a pure function of `(key, t)`.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackerNoise {
    /// Per-axis position standard deviation, m.
    pub sigma_m: f64,
    /// Per-axis rotation standard deviation, rad.
    pub sigma_rad: f64,
    key: u64,
}

/// SplitMix64 finaliser: a well-mixed 64-bit hash step.
fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Uniform in (0, 1] from the top 53 bits.
fn unit_open(h: u64) -> f64 {
    ((h >> 11) + 1) as f64 * (1.0 / (1u64 << 53) as f64)
}

impl TrackerNoise {
    pub(crate) fn draw(rng: &mut ChaCha8Rng) -> Self {
        Self {
            sigma_m: rng.random_range(0.1e-3..0.3e-3),
            sigma_rad: rng.random_range(0.2e-3..0.5e-3),
            key: rng.random(),
        }
    }

    /// Six standard normal draws for time `t_s` (Box–Muller on hashed uniforms).
    fn normals(&self, t_s: f64) -> [f64; 6] {
        let base = mix64(self.key ^ t_s.to_bits());
        let mut out = [0.0; 6];
        for k in 0..3 {
            let h1 = mix64(base.wrapping_add(2 * k as u64 + 1));
            let h2 = mix64(base.wrapping_add(2 * k as u64 + 2));
            let r = (-2.0 * unit_open(h1).ln()).sqrt();
            let (s, c) = (TAU * unit_open(h2)).sin_cos();
            out[2 * k] = r * c;
            out[2 * k + 1] = r * s;
        }
        out
    }

    /// Position noise (m) and rotation noise (rad, base-frame rotation vector) at `t_s`.
    pub fn at(&self, t_s: f64) -> (Vector3<f64>, Vector3<f64>) {
        let n = self.normals(t_s);
        (
            Vector3::new(n[0], n[1], n[2]) * self.sigma_m,
            Vector3::new(n[3], n[4], n[5]) * self.sigma_rad,
        )
    }
}

/// One tracking glitch: the reported pose jumps by `offset_m` on `[t0_s, t1_s)` and reverts.
#[derive(Debug, Clone, PartialEq)]
pub struct Glitch {
    /// Start, s (placed half-way between 90 Hz frames).
    pub t0_s: f64,
    /// End (exclusive), s.
    pub t1_s: f64,
    /// The jump, m (2–5 cm, z ≥ 0).
    pub offset_m: Vector3<f64>,
}

impl Glitch {
    /// A glitch starting after 90 Hz frame `frame`, lasting `frames` (1–3) frames.
    pub(crate) fn draw(rng: &mut ChaCha8Rng, frame: u64, frames: u64) -> Self {
        let t0_s = (frame as f64 + 0.5) / GLITCH_RATE_HZ;
        let t1_s = (frame + frames) as f64 / GLITCH_RATE_HZ + 0.5 / GLITCH_RATE_HZ;
        // Uniform direction on the upper hemisphere.
        let z: f64 = rng.random_range(0.0..1.0);
        let az: f64 = rng.random_range(0.0..TAU);
        let r = (1.0 - z * z).sqrt();
        let mag = rng.random_range(0.02..0.05);
        Self {
            t0_s,
            t1_s,
            offset_m: Vector3::new(r * az.cos(), r * az.sin(), z) * mag,
        }
    }

    /// Whether the glitch is active at `t_s`.
    pub fn active(&self, t_s: f64) -> bool {
        t_s >= self.t0_s && t_s < self.t1_s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn noise_is_a_pure_function_of_time_and_roughly_standard() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let n = TrackerNoise::draw(&mut rng);
        assert_eq!(n.at(1.25), n.at(1.25));
        assert_ne!(n.at(1.25), n.at(1.25 + 1.0 / 90.0));
        let (mut sum, mut sum2, count) = (0.0, 0.0, 20_000);
        for k in 0..count {
            let (p, _) = n.at(k as f64 / 90.0);
            sum += p.x;
            sum2 += p.x * p.x;
        }
        let mean = sum / count as f64;
        let sd = (sum2 / count as f64 - mean * mean).sqrt();
        assert!(mean.abs() < 0.05 * n.sigma_m, "mean {mean}");
        assert!(
            (sd / n.sigma_m - 1.0).abs() < 0.05,
            "sd {sd} vs {}",
            n.sigma_m
        );
    }

    #[test]
    fn tremor_stays_within_its_envelope() {
        for seed in 0..20 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let tr = Tremor::draw(&mut rng);
            let peak = (0..9000)
                .map(|k| tr.position_m(k as f64 / 900.0).norm())
                .fold(0.0, f64::max);
            assert!(peak <= tr.peak_m() + 1e-12);
            assert!(peak >= 0.3e-3, "peak {peak}");
            assert!(tr.peak_m() <= 1.0e-3);
        }
    }

    #[test]
    fn glitch_covers_the_stated_frames() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let g = Glitch::draw(&mut rng, 100, 2);
        let hits: Vec<u64> = (95..110)
            .filter(|k| g.active(*k as f64 / GLITCH_RATE_HZ))
            .collect();
        assert_eq!(hits, vec![101, 102]);
        let m = g.offset_m.norm();
        assert!((0.02..0.05).contains(&m) && g.offset_m.z >= 0.0);
    }
}
