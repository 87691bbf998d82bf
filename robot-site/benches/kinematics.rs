//! Latency of the kinematics hot path (plain `std::time::Instant`, no harness).
//!
//! Run: `cargo bench -p teleop-robot-site --bench kinematics`.
//! Prints p50 / p99 per call in ns for FK, FK + Jacobian, the DLS step and IK from a nearby seed
//! (the teleop case: the previous cycle's solution), plus a 6×6 matrix multiply as a baseline
//! for the machine, and each result as a ratio to that baseline.
//! Targets: FK + Jacobian < 2 µs, one IK solve < 10 µs.

use std::hint::black_box;
use std::time::Instant;

use nalgebra::{Isometry3, Matrix6, Vector6};
use teleop_robot_site::kinematics::{Chain, IkOptions, Joints};

/// Calls per timed sample for the sub-microsecond operations (amortises `Instant` overhead).
const BATCH: usize = 16;
const SAMPLES: usize = 20_000;
const N_CONFIGS: usize = 1024;

/// SplitMix64, for reproducible configurations.
struct Rng(u64);
impl Rng {
    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        lo + (hi - lo) * ((z >> 11) as f64 / (1u64 << 53) as f64)
    }
}

struct Stats {
    p50_ns: f64,
    p99_ns: f64,
}

fn stats(mut per_call_ns: Vec<f64>) -> Stats {
    per_call_ns.sort_by(f64::total_cmp);
    let at = |p: f64| per_call_ns[((per_call_ns.len() - 1) as f64 * p).round() as usize];
    Stats {
        p50_ns: at(0.50),
        p99_ns: at(0.99),
    }
}

/// Times `f(i)` in batches of `BATCH` calls; returns per-call statistics.
fn bench_batched(mut f: impl FnMut(usize)) -> Stats {
    for i in 0..2_000 {
        f(i % N_CONFIGS);
    }
    let mut out = Vec::with_capacity(SAMPLES);
    let mut k = 0usize;
    for _ in 0..SAMPLES {
        let t0 = Instant::now();
        for _ in 0..BATCH {
            f(k % N_CONFIGS);
            k += 1;
        }
        out.push(t0.elapsed().as_nanos() as f64 / BATCH as f64);
    }
    stats(out)
}

/// Times each call of `f(i)` individually (for the µs-scale IK).
fn bench_single(mut f: impl FnMut(usize)) -> Stats {
    for i in 0..500 {
        f(i % N_CONFIGS);
    }
    let mut out = Vec::with_capacity(SAMPLES);
    for k in 0..SAMPLES {
        let t0 = Instant::now();
        f(k % N_CONFIGS);
        out.push(t0.elapsed().as_nanos() as f64);
    }
    stats(out)
}

fn report(name: &str, s: &Stats, baseline_p50_ns: f64, target_ns: Option<f64>) {
    let verdict = match target_ns {
        Some(t) if s.p99_ns <= t => format!("  (target p99 < {t:.0} ns: ok)"),
        Some(t) => format!("  (target p99 < {t:.0} ns: MISSED)"),
        None => String::new(),
    };
    println!(
        "{name:<34} p50 {:>8.1} ns   p99 {:>8.1} ns   p50/baseline {:>6.1}x{verdict}",
        s.p50_ns,
        s.p99_ns,
        s.p50_ns / baseline_p50_ns
    );
}

fn main() {
    let chain = match Chain::rv5as() {
        Ok(c) => c,
        Err(e) => {
            eprintln!("embedded URDF failed to load: {e}");
            std::process::exit(1);
        }
    };
    let lim = *chain.limits();
    let mut rng = Rng(0xBE7C_0001);
    // Regular configurations (elbow bent, wrist not straight), like a working arm.
    let mut configs: Vec<Joints> = Vec::with_capacity(N_CONFIGS);
    while configs.len() < N_CONFIGS {
        let mut q = [0.0; 6];
        for (i, v) in q.iter_mut().enumerate() {
            *v = rng.uniform(0.8 * lim.lower_rad[i], 0.8 * lim.upper_rad[i]);
        }
        if q[2].sin().abs() > 0.3 && q[4].sin().abs() > 0.3 {
            configs.push(q);
        }
    }
    let targets: Vec<Isometry3<f64>> = configs.iter().map(|q| chain.fk_tool(q)).collect();
    // Teleop seed: the previous cycle's joints; 3.5 ms at ≤ 1 m/s is a few mrad, use ±0.01 rad.
    let seeds: Vec<Joints> = configs
        .iter()
        .map(|q| {
            let mut s = *q;
            for v in s.iter_mut() {
                *v += rng.uniform(-0.01, 0.01);
            }
            lim.clamp(&s, 0.0)
        })
        .collect();
    let far_seeds: Vec<Joints> = (0..N_CONFIGS)
        .map(|_| {
            let mut s = [0.0; 6];
            for (i, v) in s.iter_mut().enumerate() {
                *v = rng.uniform(lim.lower_rad[i], lim.upper_rad[i]);
            }
            s
        })
        .collect();
    let mats: Vec<Matrix6<f64>> = configs.iter().map(|q| chain.jacobian(q)).collect();
    let twist = Vector6::new(1e-3, -5e-4, 2e-4, 1e-3, 0.0, -1e-3);
    let opts = IkOptions::default();

    println!(
        "kinematics bench: {SAMPLES} samples, batch {BATCH} for sub-µs ops, {N_CONFIGS} configs"
    );
    let base = bench_batched(|i| {
        black_box(black_box(&mats[i]) * black_box(&mats[(i + 1) % N_CONFIGS]));
    });
    report("baseline: Matrix6 * Matrix6", &base, base.p50_ns, None);
    let b = base.p50_ns;

    let s = bench_batched(|i| {
        black_box(chain.fk_flange(black_box(&configs[i])));
    });
    report("fk_flange", &s, b, None);
    let s = bench_batched(|i| {
        black_box(chain.fk_and_jacobian(black_box(&configs[i])));
    });
    report("fk_and_jacobian", &s, b, Some(2_000.0));
    let s = bench_batched(|i| {
        black_box(chain.dls_step(black_box(&configs[i]), black_box(&twist), 0.05));
    });
    report("dls_step (FK + J + solve)", &s, b, None);

    let mut failures = 0usize;
    let s = bench_single(
        |i| match chain.ik(black_box(&targets[i]), &seeds[i], &opts) {
            Ok(q) => {
                black_box(q);
            }
            Err(_) => failures += 1,
        },
    );
    report("ik, nearby seed (teleop)", &s, b, Some(10_000.0));
    let mut far_failures = 0usize;
    let s = bench_single(
        |i| match chain.ik(black_box(&targets[i]), &far_seeds[i], &opts) {
            Ok(q) => {
                black_box(q);
            }
            Err(_) => far_failures += 1,
        },
    );
    report("ik, random seed (+closed form)", &s, b, None);
    println!(
        "ik failures: nearby seed {failures}, random seed {far_failures} (of {} calls each)",
        SAMPLES + 500
    );
}
