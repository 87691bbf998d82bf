//! Pure signal processing for the metrics: resampling, derivatives, jerk, smoothness and
//! tracking error. No I/O; everything works on `f64` slices (positions as `[f64; 3]` in m,
//! quaternions as `[x, y, z, w]`, times in s, strictly increasing where a function says so).
//!
//! Formulas follow `docs/reference/filtering.md` §4; each function states its own in its doc
//! comment. Functions that cannot produce a meaningful number for their input (too few samples,
//! zero peak speed, …) return `None` rather than `NaN`, so the JSON output never carries a NaN.

use std::ops::Range;

/// SPARC parameters (Balasubramanian et al.; defaults of filtering.md §4.3).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SparcParams {
    /// Zero padding: `nfft = 2^(ceil(log2 N) + padlevel)`.
    pub padlevel: u32,
    /// Highest frequency considered, Hz.
    pub fc_hz: f64,
    /// Normalised-magnitude threshold that bounds the band, dimensionless.
    pub amp_th: f64,
}

impl Default for SparcParams {
    /// `padlevel = 4`, `fc = 10 Hz`, `amp_th = 0.05`.
    fn default() -> Self {
        Self {
            padlevel: 4,
            fc_hz: 10.0,
            amp_th: 0.05,
        }
    }
}

/// Result of a lag search: the delay `lag_s` of the second trajectory that minimises the RMS
/// distance, and that minimum `rms_m`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LagFit {
    /// Best-fit lag τ\*, s (the executed trajectory is evaluated at `t + τ*`).
    pub lag_s: f64,
    /// RMS position error at τ\*, m.
    pub rms_m: f64,
}

/// `t0, t0 + 1/rate, …` up to and including `t1` (with a 1e-9 relative slack, so a grid whose
/// last point lands on `t1` up to rounding keeps it). Empty if `t1 < t0`, `rate_hz <= 0` or a
/// bound is not finite.
pub fn uniform_grid(t0_s: f64, t1_s: f64, rate_hz: f64) -> Vec<f64> {
    if !(t0_s.is_finite() && t1_s.is_finite() && rate_hz.is_finite()) || rate_hz <= 0.0 {
        return Vec::new();
    }
    if t1_s < t0_s {
        return Vec::new();
    }
    let dt = 1.0 / rate_hz;
    // Slack of a billionth of a step, so rounding never drops the last point.
    let n = ((t1_s - t0_s) * rate_hz + 1e-9).floor() as usize + 1;
    (0..n).map(|k| t0_s + k as f64 * dt).collect()
}

/// Locates `x` in the strictly increasing `t`: returns `(i, w)` with `t[i] <= x <= t[i+1]` and
/// `w = (x - t[i]) / (t[i+1] - t[i])`, clamped to the ends (`w` in [0, 1]). `hint` is a cursor
/// that makes increasing queries O(1) amortised; any order is still correct (binary search).
/// `t` must have at least two samples.
fn locate(t: &[f64], x: f64, hint: &mut usize) -> (usize, f64) {
    let last = t.len() - 2;
    if x <= t[0] {
        *hint = 0;
        return (0, 0.0);
    }
    if x >= t[last + 1] {
        *hint = last;
        return (last, 1.0);
    }
    let mut i = (*hint).min(last);
    if t[i] > x {
        // Went backwards: binary search for the last t[i] <= x.
        i = t.partition_point(|&v| v <= x).saturating_sub(1).min(last);
    } else {
        while i < last && t[i + 1] <= x {
            i += 1;
        }
    }
    *hint = i;
    let span = t[i + 1] - t[i];
    let w = if span > 0.0 { (x - t[i]) / span } else { 0.0 };
    (i, w.clamp(0.0, 1.0))
}

/// Linear interpolation of `x(t)` at each query time (clamped to the first/last sample outside
/// `t`'s range). `t` strictly increasing, `x.len() == t.len()`. Empty input → empty output;
/// a single sample → that sample everywhere.
pub fn interp_linear(t_s: &[f64], x: &[f64], query_s: &[f64]) -> Vec<f64> {
    let n = t_s.len().min(x.len());
    match n {
        0 => return Vec::new(),
        1 => return vec![x[0]; query_s.len()],
        _ => {}
    }
    let (t, x) = (&t_s[..n], &x[..n]);
    let mut hint = 0;
    query_s
        .iter()
        .map(|&q| {
            let (i, w) = locate(t, q, &mut hint);
            x[i] + w * (x[i + 1] - x[i])
        })
        .collect()
}

/// [`interp_linear`] for 3-vectors: `p(t_q) = p_i + w (p_{i+1} - p_i)`.
pub fn interp_vec3(t_s: &[f64], p: &[[f64; 3]], query_s: &[f64]) -> Vec<[f64; 3]> {
    let n = t_s.len().min(p.len());
    match n {
        0 => return Vec::new(),
        1 => return vec![p[0]; query_s.len()],
        _ => {}
    }
    let (t, p) = (&t_s[..n], &p[..n]);
    let mut hint = 0;
    query_s
        .iter()
        .map(|&q| {
            let (i, w) = locate(t, q, &mut hint);
            lerp3(&p[i], &p[i + 1], w)
        })
        .collect()
}

/// Slerp resampling of unit quaternions `[x, y, z, w]` (clamped outside the range like
/// [`interp_linear`]). Inputs are normalised; the shorter arc is taken (`q ≡ −q`).
pub fn interp_quat(t_s: &[f64], q: &[[f64; 4]], query_s: &[f64]) -> Vec<[f64; 4]> {
    let n = t_s.len().min(q.len());
    match n {
        0 => return Vec::new(),
        1 => return vec![normalize4(&q[0]); query_s.len()],
        _ => {}
    }
    let (t, q) = (&t_s[..n], &q[..n]);
    let mut hint = 0;
    query_s
        .iter()
        .map(|&x| {
            let (i, w) = locate(t, x, &mut hint);
            slerp(&q[i], &q[i + 1], w)
        })
        .collect()
}

fn lerp3(a: &[f64; 3], b: &[f64; 3], w: f64) -> [f64; 3] {
    [
        a[0] + w * (b[0] - a[0]),
        a[1] + w * (b[1] - a[1]),
        a[2] + w * (b[2] - a[2]),
    ]
}

fn dot4(a: &[f64; 4], b: &[f64; 4]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]
}

/// `q / ‖q‖`; the identity for a zero or non-finite quaternion.
fn normalize4(q: &[f64; 4]) -> [f64; 4] {
    let n = dot4(q, q).sqrt();
    if n.is_finite() && n > 0.0 {
        [q[0] / n, q[1] / n, q[2] / n, q[3] / n]
    } else {
        [0.0, 0.0, 0.0, 1.0]
    }
}

/// Spherical linear interpolation on the shorter arc:
/// `slerp(a, b, w) = sin((1−w)Ω)/sin Ω · a + sin(wΩ)/sin Ω · b`, `cos Ω = |⟨a, b⟩|`,
/// falling back to normalised lerp when Ω is tiny.
fn slerp(a: &[f64; 4], b: &[f64; 4], w: f64) -> [f64; 4] {
    let a = normalize4(a);
    let mut b = normalize4(b);
    let mut d = dot4(&a, &b);
    if d < 0.0 {
        b = [-b[0], -b[1], -b[2], -b[3]];
        d = -d;
    }
    let (ka, kb) = if d > 0.9995 {
        (1.0 - w, w)
    } else {
        let omega = d.clamp(-1.0, 1.0).acos();
        let s = omega.sin();
        (((1.0 - w) * omega).sin() / s, (w * omega).sin() / s)
    };
    normalize4(&[
        ka * a[0] + kb * b[0],
        ka * a[1] + kb * b[1],
        ka * a[2] + kb * b[2],
        ka * a[3] + kb * b[3],
    ])
}

/// Rotation angle between two orientations, rad: `θ = 2·acos(|⟨q_a, q_b⟩|)` (normalised inputs).
pub fn quat_angle_rad(a: &[f64; 4], b: &[f64; 4]) -> f64 {
    let d = dot4(&normalize4(a), &normalize4(b)).abs().min(1.0);
    2.0 * d.acos()
}

/// First derivative of a uniformly sampled signal, same length as `x`.
///
/// Scheme: second-order central differences inside, `x'_k = (x_{k+1} − x_{k−1}) / (2Δt)`, and
/// second-order one-sided differences at the ends, `x'_0 = (−3x_0 + 4x_1 − x_2) / (2Δt)` (mirrored
/// at the last sample). Two samples: the forward difference for both. Fewer: zeros.
pub fn derivative(x: &[f64], dt_s: f64) -> Vec<f64> {
    let n = x.len();
    match n {
        0 => Vec::new(),
        1 => vec![0.0],
        2 => {
            let d = (x[1] - x[0]) / dt_s;
            vec![d, d]
        }
        _ => {
            let mut d = Vec::with_capacity(n);
            d.push((-3.0 * x[0] + 4.0 * x[1] - x[2]) / (2.0 * dt_s));
            for k in 1..n - 1 {
                d.push((x[k + 1] - x[k - 1]) / (2.0 * dt_s));
            }
            d.push((3.0 * x[n - 1] - 4.0 * x[n - 2] + x[n - 3]) / (2.0 * dt_s));
            d
        }
    }
}

/// [`derivative`] applied per axis to 3-vectors.
pub fn derivative_vec3(p: &[[f64; 3]], dt_s: f64) -> Vec<[f64; 3]> {
    let axes: Vec<Vec<f64>> = (0..3)
        .map(|a| derivative(&p.iter().map(|v| v[a]).collect::<Vec<_>>(), dt_s))
        .collect();
    (0..p.len())
        .map(|k| [axes[0][k], axes[1][k], axes[2][k]])
        .collect()
}

/// Euclidean norm of each vector, `‖v_k‖`.
pub fn norms(v: &[[f64; 3]]) -> Vec<f64> {
    v.iter().map(norm3).collect()
}

fn norm3(v: &[f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

fn sub3(a: &[f64; 3], b: &[f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// Speed profile of uniformly sampled positions, m/s: `s_k = ‖v_k‖` with `v` from [`derivative_vec3`].
pub fn speed_profile(p_m: &[[f64; 3]], dt_s: f64) -> Vec<f64> {
    norms(&derivative_vec3(p_m, dt_s))
}

/// Peak of a non-negative profile (e.g. speed, m/s): `max_k s_k`; `None` for an empty slice.
pub fn peak(s: &[f64]) -> Option<f64> {
    s.iter().copied().filter(|v| v.is_finite()).reduce(f64::max)
}

/// Norms of the backward third difference of uniformly sampled positions, m:
/// `‖Δ³p_k‖ = ‖p_k − 3p_{k−1} + 3p_{k−2} − p_{k−3}‖` for `k = 3 … N−1` (N−3 values).
pub fn third_difference_norms(p_m: &[[f64; 3]]) -> Vec<f64> {
    p_m.windows(4)
        .map(|w| {
            let d = [
                w[3][0] - 3.0 * w[2][0] + 3.0 * w[1][0] - w[0][0],
                w[3][1] - 3.0 * w[2][1] + 3.0 * w[1][1] - w[0][1],
                w[3][2] - 3.0 * w[2][2] + 3.0 * w[1][2] - w[0][2],
            ];
            norm3(&d)
        })
        .collect()
}

/// The paper-compatible "average jerk norm" (filtering.md §4.4, `J_d3`), m, for positions
/// resampled at `f_ref`: `J_d3(f_ref) = (1/(N−3)) Σ_{k≥3} ‖Δ³p_k‖`. Unscaled by Δt, so it is only
/// comparable at the same stated `f_ref`. `None` for fewer than 4 samples.
pub fn mean_third_difference_norm(p_m: &[[f64; 3]]) -> Option<f64> {
    let d = third_difference_norms(p_m);
    if d.is_empty() {
        None
    } else {
        Some(d.iter().sum::<f64>() / d.len() as f64)
    }
}

/// Physical jerk of uniformly sampled positions, m/s³: `j_k = Δ³p_k / Δt³` (N−3 values; the
/// value belongs to the time `t_{k−3/2}`).
pub fn jerk_norms(p_m: &[[f64; 3]], dt_s: f64) -> Vec<f64> {
    let s = dt_s.powi(3);
    third_difference_norms(p_m)
        .into_iter()
        .map(|d| d / s)
        .collect()
}

/// Root mean square of the values: `sqrt((1/N) Σ x_k²)`; `None` if empty.
pub fn rms(x: &[f64]) -> Option<f64> {
    if x.is_empty() {
        None
    } else {
        Some((x.iter().map(|v| v * v).sum::<f64>() / x.len() as f64).sqrt())
    }
}

/// Median of the finite values; `None` if there are none.
pub fn median(x: &[f64]) -> Option<f64> {
    quantile(x, 0.5)
}

/// Quantile `q` in [0, 1] of the finite values, linear between order statistics (type 7):
/// position `h = (n−1)q`. `None` if there are no finite values.
pub fn quantile(x: &[f64], q: f64) -> Option<f64> {
    let mut v: Vec<f64> = x.iter().copied().filter(|a| a.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let h = (v.len() - 1) as f64 * q.clamp(0.0, 1.0);
    let lo = h.floor() as usize;
    let hi = h.ceil() as usize;
    Some(v[lo] + (h - lo as f64) * (v[hi] - v[lo]))
}

/// One second-order section in direct form II transposed:
/// `y = b0 x + z1; z1 ← b1 x − a1 y + z2; z2 ← b2 x − a2 y`.
#[derive(Debug, Clone, Copy)]
struct Biquad {
    b: [f64; 3],
    a: [f64; 2],
}

impl Biquad {
    /// Runs the section over `x` in place, starting from the steady state of a constant input
    /// `x[0]` (unity DC gain, so the output starts at `x[0]` without a transient).
    fn run(&self, x: &mut [f64]) {
        let Some(&x0) = x.first() else { return };
        let [b0, b1, b2] = self.b;
        let [a1, a2] = self.a;
        let mut z1 = x0 * (1.0 - b0);
        let mut z2 = x0 * (b2 - a2);
        for v in x.iter_mut() {
            let xin = *v;
            let y = b0 * xin + z1;
            z1 = b1 * xin - a1 * y + z2;
            z2 = b2 * xin - a2 * y;
            *v = y;
        }
    }
}

/// Zero-phase 4th-order Butterworth low-pass (the pre-filter of filtering.md §4.4's `J_phys`).
///
/// Design: analogue 4th-order Butterworth (two sections, `Q = 1/(2 cos(π/8))` and
/// `1/(2 cos(3π/8))`), bilinear transform with pre-warping `K = tan(π f_c / f_s)`; per section
/// `b = [K², 2K², K²]/D`, `a1 = 2(K² − 1)/D`, `a2 = (1 − K/Q + K²)/D`, `D = 1 + K/Q + K²`.
/// Applied forwards then backwards (filtfilt: zero phase, magnitude `|H|²`, i.e. −6 dB at
/// `f_c`), after odd-symmetric extension by `min(N−1, 3·ceil(f_s/f_c))` samples at each end.
/// Returns `x` unchanged if `f_c` is not below Nyquist or there are fewer than 2 samples.
pub fn butterworth4_zero_phase(x: &[f64], fs_hz: f64, fc_hz: f64) -> Vec<f64> {
    let n = x.len();
    if n < 2 || !(fc_hz > 0.0 && fc_hz < 0.5 * fs_hz) {
        return x.to_vec();
    }
    let k = (std::f64::consts::PI * fc_hz / fs_hz).tan();
    let sections: Vec<Biquad> = [
        1.0 / (2.0 * (std::f64::consts::PI / 8.0).cos()),
        1.0 / (2.0 * (3.0 * std::f64::consts::PI / 8.0).cos()),
    ]
    .iter()
    .map(|&q| {
        let d = 1.0 + k / q + k * k;
        let b0 = k * k / d;
        Biquad {
            b: [b0, 2.0 * b0, b0],
            a: [2.0 * (k * k - 1.0) / d, (1.0 - k / q + k * k) / d],
        }
    })
    .collect();
    let pad = (3.0 * (fs_hz / fc_hz).ceil()) as usize;
    let pad = pad.min(n - 1);
    // Odd extension: x_{-i} = 2x_0 − x_i, x_{N−1+i} = 2x_{N−1} − x_{N−1−i}.
    let mut y = Vec::with_capacity(n + 2 * pad);
    y.extend((1..=pad).rev().map(|i| 2.0 * x[0] - x[i]));
    y.extend_from_slice(x);
    y.extend((1..=pad).map(|i| 2.0 * x[n - 1] - x[n - 1 - i]));
    for s in &sections {
        s.run(&mut y);
    }
    y.reverse();
    for s in &sections {
        s.run(&mut y);
    }
    y.reverse();
    y[pad..pad + n].to_vec()
}

/// [`butterworth4_zero_phase`] per axis.
pub fn butterworth4_zero_phase_vec3(p: &[[f64; 3]], fs_hz: f64, fc_hz: f64) -> Vec<[f64; 3]> {
    let axes: Vec<Vec<f64>> = (0..3)
        .map(|a| butterworth4_zero_phase(&p.iter().map(|v| v[a]).collect::<Vec<_>>(), fs_hz, fc_hz))
        .collect();
    (0..p.len())
        .map(|k| [axes[0][k], axes[1][k], axes[2][k]])
        .collect()
}

/// Dimensionless jerk of a speed profile (peak-speed variant, filtering.md §4.3):
/// `DJ = −(T³ / max|s|²) · Σ_k (Δ²s_k / Δt²)² · Δt`, `Δ²s_k = s_{k+2} − 2s_{k+1} + s_k`,
/// `Δt = 1/f_s`, `T = N·Δt`. Always ≤ 0; closer to 0 is smoother. `None` for fewer than 3
/// samples or a zero peak speed.
pub fn dimensionless_jerk(speed: &[f64], fs_hz: f64) -> Option<f64> {
    if speed.len() < 3 || fs_hz <= 0.0 {
        return None;
    }
    let dt = 1.0 / fs_hz;
    let peak = speed.iter().map(|v| v.abs()).fold(0.0, f64::max);
    if !(peak > 0.0 && peak.is_finite()) {
        return None;
    }
    let dur = speed.len() as f64 * dt;
    let sum: f64 = speed
        .windows(3)
        .map(|w| {
            let d2 = (w[2] - 2.0 * w[1] + w[0]) / (dt * dt);
            d2 * d2
        })
        .sum();
    Some(-(dur.powi(3) / (peak * peak)) * sum * dt)
}

/// Log dimensionless jerk: `LDLJ = −ln|DJ|` with [`dimensionless_jerk`]. Higher (less negative)
/// is smoother. `None` where DJ is undefined or zero.
pub fn log_dimensionless_jerk(speed: &[f64], fs_hz: f64) -> Option<f64> {
    let dj = dimensionless_jerk(speed, fs_hz)?;
    if dj == 0.0 {
        None
    } else {
        Some(-dj.abs().ln())
    }
}

/// Spectral arc length of a speed profile (Balasubramanian et al., filtering.md §4.3):
/// `nfft = 2^(ceil(log2 N) + padlevel)`; `M(f) = |FFT(s, nfft)| / max|FFT|` on `f_i = i·f_s/nfft`;
/// keep `f ≤ f_c`, then the bins from the first to the last with `M ≥ amp_th`;
/// `SPARC = −Σ sqrt((Δf / (f_last − f_first))² + ΔM²)`. Always ≤ 0; closer to 0 is smoother.
/// `None` for fewer than 2 samples or an all-zero profile; 0 if the band is a single bin.
pub fn sparc(speed: &[f64], fs_hz: f64, params: &SparcParams) -> Option<f64> {
    let n = speed.len();
    if n < 2 || fs_hz <= 0.0 || params.padlevel > 8 {
        return None;
    }
    let bits = (usize::BITS - (n - 1).leading_zeros()) + params.padlevel;
    let nfft = 1usize.checked_shl(bits)?;
    let mut re = vec![0.0; nfft];
    let mut im = vec![0.0; nfft];
    re[..n].copy_from_slice(speed);
    fft_in_place(&mut re, &mut im);
    let mag: Vec<f64> = re.iter().zip(&im).map(|(r, i)| r.hypot(*i)).collect();
    let max = mag.iter().copied().fold(0.0, f64::max);
    if !(max > 0.0 && max.is_finite()) {
        return None;
    }
    let df = fs_hz / nfft as f64;
    // Bins with f ≤ fc (f_i = i·df), normalised.
    let n_sel = ((params.fc_hz / df).floor() as usize + 1).min(nfft);
    let m: Vec<f64> = mag[..n_sel].iter().map(|v| v / max).collect();
    let first = m.iter().position(|&v| v >= params.amp_th)?;
    let last = m.iter().rposition(|&v| v >= params.amp_th)?;
    if last == first {
        return Some(0.0);
    }
    let band = (last - first) as f64 * df;
    let arc: f64 = m[first..=last]
        .windows(2)
        .map(|w| ((df / band).powi(2) + (w[1] - w[0]).powi(2)).sqrt())
        .sum();
    Some(-arc)
}

/// In-place iterative radix-2 decimation-in-time FFT, `X_k = Σ_n x_n e^{−2πikn/N}`.
/// `re.len()` must be a power of two equal to `im.len()` (otherwise nothing happens).
fn fft_in_place(re: &mut [f64], im: &mut [f64]) {
    let n = re.len();
    if n < 2 || !n.is_power_of_two() || im.len() != n {
        return;
    }
    // Bit-reversal permutation.
    let mut j = 0usize;
    for i in 1..n {
        let mut bit = n >> 1;
        while j & bit != 0 {
            j ^= bit;
            bit >>= 1;
        }
        j |= bit;
        if i < j {
            re.swap(i, j);
            im.swap(i, j);
        }
    }
    let mut len = 2;
    while len <= n {
        let ang = -2.0 * std::f64::consts::PI / len as f64;
        let half = len / 2;
        for start in (0..n).step_by(len) {
            for k in 0..half {
                let (ws, wc) = (ang * k as f64).sin_cos();
                let (a, b) = (start + k, start + k + half);
                let tr = re[b] * wc - im[b] * ws;
                let ti = re[b] * ws + im[b] * wc;
                re[b] = re[a] - tr;
                im[b] = im[a] - ti;
                re[a] += tr;
                im[a] += ti;
            }
        }
        len <<= 1;
    }
}

/// Movement segments of a speed profile: maximal runs with `s_k > frac · max(s)`, each widened
/// by one sample on both sides (to include the sub-threshold boundary), keeping runs of at least
/// `min_len` samples. Empty if the peak is zero.
pub fn movement_segments(speed: &[f64], frac: f64, min_len: usize) -> Vec<Range<usize>> {
    let Some(pk) = peak(speed) else {
        return Vec::new();
    };
    if pk <= 0.0 {
        return Vec::new();
    }
    let th = frac * pk;
    let mut out = Vec::new();
    let mut k = 0;
    while k < speed.len() {
        if speed[k] > th {
            let start = k;
            while k < speed.len() && speed[k] > th {
                k += 1;
            }
            let r = start.saturating_sub(1)..(k + 1).min(speed.len());
            if r.len() >= min_len {
                out.push(r);
            }
        } else {
            k += 1;
        }
    }
    out
}

/// RMS distance between two equally long position sequences, m:
/// `sqrt((1/N) Σ_k ‖a_k − b_k‖²)` over `min(len)` pairs; `None` if empty.
pub fn rms_distance(a_m: &[[f64; 3]], b_m: &[[f64; 3]]) -> Option<f64> {
    let d: Vec<f64> = a_m
        .iter()
        .zip(b_m)
        .map(|(a, b)| norm3(&sub3(a, b)))
        .collect();
    rms(&d)
}

/// RMS position error between a commanded trajectory `(t_cmd, p_cmd)` and an executed one
/// `(t_exe, p_exe)` delayed by `lag_s`, on the evaluation times `grid_s` (sorted):
/// `RMS(τ) = sqrt((1/N_τ) Σ_k ‖p_cmd(t_k) − p_exe(t_k + τ)‖²)`, both linearly interpolated, over
/// the `N_τ` grid times with `t_k` inside the commanded range and `t_k + τ` inside the executed
/// range (no extrapolation). Returns `(rms_m, N_τ)`; `None` if no grid time qualifies or a
/// trajectory has fewer than 2 samples.
pub fn rms_error_at_lag(
    t_cmd_s: &[f64],
    p_cmd_m: &[[f64; 3]],
    t_exe_s: &[f64],
    p_exe_m: &[[f64; 3]],
    grid_s: &[f64],
    lag_s: f64,
) -> Option<(f64, usize)> {
    let nc = t_cmd_s.len().min(p_cmd_m.len());
    let ne = t_exe_s.len().min(p_exe_m.len());
    if nc < 2 || ne < 2 {
        return None;
    }
    let (tc, pc) = (&t_cmd_s[..nc], &p_cmd_m[..nc]);
    let (te, pe) = (&t_exe_s[..ne], &p_exe_m[..ne]);
    let (mut hc, mut he) = (0, 0);
    let mut sum = 0.0;
    let mut count = 0usize;
    for &t in grid_s {
        let te_q = t + lag_s;
        if t < tc[0] || t > tc[nc - 1] || te_q < te[0] || te_q > te[ne - 1] {
            continue;
        }
        let (i, w) = locate(tc, t, &mut hc);
        let a = lerp3(&pc[i], &pc[i + 1], w);
        let (j, v) = locate(te, te_q, &mut he);
        let b = lerp3(&pe[j], &pe[j + 1], v);
        let d = sub3(&a, &b);
        sum += d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
        count += 1;
    }
    if count == 0 {
        None
    } else {
        Some(((sum / count as f64).sqrt(), count))
    }
}

/// [`rms_error_at_lag`] for many lags over the same inputs, with the same result bit for bit: the
/// commanded side (`p_cmd(t_k)` for the grid times inside the commanded range) does not depend on
/// τ, so it is interpolated once; per τ only the executed side is, over the grid times whose
/// `t_k + τ` is inside the executed range (a contiguous run when the grid is sorted, found by
/// binary search). The lag search evaluates ~500 lags per run, which made it 40 % of the eval's
/// CPU (`perf`) when each lag re-interpolated both sides.
struct LagProbe<'a> {
    /// Grid times inside the commanded range, in grid order.
    t_s: Vec<f64>,
    /// `p_cmd(t_k)` at those times.
    p_cmd_m: Vec<[f64; 3]>,
    /// Whether `t_s` is non-decreasing (then the valid run per τ is found by binary search).
    sorted: bool,
    t_exe_s: &'a [f64],
    p_exe_m: &'a [[f64; 3]],
}

impl<'a> LagProbe<'a> {
    fn new(
        t_cmd_s: &[f64],
        p_cmd_m: &[[f64; 3]],
        t_exe_s: &'a [f64],
        p_exe_m: &'a [[f64; 3]],
        grid_s: &[f64],
    ) -> Self {
        let nc = t_cmd_s.len().min(p_cmd_m.len());
        let ne = t_exe_s.len().min(p_exe_m.len());
        let (mut t_s, mut p) = (Vec::new(), Vec::new());
        if nc >= 2 && ne >= 2 {
            let (tc, pc) = (&t_cmd_s[..nc], &p_cmd_m[..nc]);
            let mut hc = 0;
            for &t in grid_s {
                if t < tc[0] || t > tc[nc - 1] {
                    continue;
                }
                let (i, w) = locate(tc, t, &mut hc);
                t_s.push(t);
                p.push(lerp3(&pc[i], &pc[i + 1], w));
            }
        }
        let sorted = t_s.windows(2).all(|w| w[0] <= w[1]);
        LagProbe {
            t_s,
            p_cmd_m: p,
            sorted,
            t_exe_s: &t_exe_s[..ne],
            p_exe_m: &p_exe_m[..ne],
        }
    }

    /// `rms_error_at_lag(…, lag_s)` of the inputs given to [`LagProbe::new`].
    fn rms_at(&self, lag_s: f64) -> Option<(f64, usize)> {
        let (te, pe) = (self.t_exe_s, self.p_exe_m);
        let ne = te.len();
        if ne < 2 || self.t_s.is_empty() {
            return None;
        }
        let (first, last) = (te[0], te[ne - 1]);
        let inside = |t: f64| {
            let q = t + lag_s;
            !(q < first || q > last)
        };
        // fl(t + τ) is non-decreasing in t, so on a sorted grid the times with t + τ inside
        // [first, last] are one run.
        let (lo, hi) = if self.sorted {
            (
                self.t_s.partition_point(|&t| t + lag_s < first),
                self.t_s.partition_point(|&t| t + lag_s <= last),
            )
        } else {
            (0, self.t_s.len())
        };
        let mut he = 0;
        let mut sum = 0.0;
        let mut count = 0usize;
        for (&t, a) in self.t_s[lo..hi.max(lo)]
            .iter()
            .zip(&self.p_cmd_m[lo..hi.max(lo)])
        {
            if !self.sorted && !inside(t) {
                continue;
            }
            let (j, v) = locate(te, t + lag_s, &mut he);
            let b = lerp3(&pe[j], &pe[j + 1], v);
            let d = sub3(a, &b);
            sum += d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
            count += 1;
        }
        if count == 0 {
            None
        } else {
            Some(((sum / count as f64).sqrt(), count))
        }
    }
}

/// Lag search (filtering.md §4.2): `τ* = argmin_{τ ∈ [0, max_lag_s]} RMS(τ)` with
/// [`rms_error_at_lag`]. Exhaustive scan at `step_s` (≤ 1 ms gives the required resolution),
/// then a parabolic refinement of `RMS²` through the best step and its neighbours (kept only if
/// it lowers the RMS). Lags at which fewer than half of the τ = 0 grid points remain valid are
/// skipped, so the fit is never decided on a sliver of data. `None` if nothing is evaluable.
pub fn lag_search(
    t_cmd_s: &[f64],
    p_cmd_m: &[[f64; 3]],
    t_exe_s: &[f64],
    p_exe_m: &[[f64; 3]],
    grid_s: &[f64],
    max_lag_s: f64,
    step_s: f64,
) -> Option<LagFit> {
    if !(step_s > 0.0 && max_lag_s >= 0.0 && max_lag_s.is_finite()) {
        return None;
    }
    let probe = LagProbe::new(t_cmd_s, p_cmd_m, t_exe_s, p_exe_m, grid_s);
    let eval = |tau: f64| probe.rms_at(tau);
    let (_, n0) = eval(0.0)?;
    let min_count = n0.div_ceil(2).max(1);
    let steps = (max_lag_s / step_s + 1e-9).floor() as usize;
    let mut scan: Vec<Option<f64>> = Vec::with_capacity(steps + 1);
    for i in 0..=steps {
        let r = eval(i as f64 * step_s).and_then(|(r, n)| (n >= min_count).then_some(r));
        scan.push(r);
    }
    let (best_i, best_r) = scan
        .iter()
        .enumerate()
        .filter_map(|(i, r)| r.map(|r| (i, r)))
        .min_by(|a, b| a.1.total_cmp(&b.1))?;
    let mut fit = LagFit {
        lag_s: best_i as f64 * step_s,
        rms_m: best_r,
    };
    if best_i > 0 && best_i < steps {
        if let (Some(l), Some(r)) = (scan[best_i - 1], scan[best_i + 1]) {
            let (y0, y1, y2) = (l * l, best_r * best_r, r * r);
            let den = y0 - 2.0 * y1 + y2;
            if den > 0.0 {
                let off = (0.5 * (y0 - y2) / den).clamp(-1.0, 1.0);
                let tau = (best_i as f64 + off) * step_s;
                if let Some((r, n)) = eval(tau)
                    && n >= min_count
                    && r < fit.rms_m
                {
                    fit = LagFit {
                        lag_s: tau,
                        rms_m: r,
                    };
                }
            }
        }
    }
    Some(fit)
}

/// RMS orientation error, deg: `sqrt((1/N) Σ_k θ_k²)`, `θ_k = 2·acos(|⟨q_a,k, q_b,k⟩|)`, over the
/// `min(len)` pairs; `None` if empty.
pub fn rms_orientation_deg(q_a: &[[f64; 4]], q_b: &[[f64; 4]]) -> Option<f64> {
    let th: Vec<f64> = q_a
        .iter()
        .zip(q_b)
        .map(|(a, b)| quat_angle_rad(a, b).to_degrees())
        .collect();
    rms(&th)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(n: usize, dt: f64, v: [f64; 3]) -> Vec<[f64; 3]> {
        (0..n)
            .map(|k| {
                let t = k as f64 * dt;
                [0.1 + v[0] * t, -0.2 + v[1] * t, 0.3 + v[2] * t]
            })
            .collect()
    }

    /// filtering.md §4.3 test vector: t = −1:0.01:0.99, s = exp(−5t²), fs = 100.
    fn gaussian_speed() -> Vec<f64> {
        (0..200)
            .map(|k| {
                let t = -1.0 + k as f64 * 0.01;
                (-5.0 * t * t).exp()
            })
            .collect()
    }

    #[test]
    fn sparc_matches_reference_vector() {
        let s = sparc(&gaussian_speed(), 100.0, &SparcParams::default());
        let s = s.unwrap_or(f64::NAN);
        assert!((s - (-1.41403)).abs() < 5e-5, "SPARC = {s}");
    }

    #[test]
    fn dimensionless_jerk_and_ldlj_match_reference_vector() {
        let s = gaussian_speed();
        let dj = dimensionless_jerk(&s, 100.0).unwrap_or(f64::NAN);
        assert!((dj - (-335.74684)).abs() < 1e-4, "DJ = {dj}");
        let ldlj = log_dimensionless_jerk(&s, 100.0).unwrap_or(f64::NAN);
        assert!((ldlj - (-5.81636)).abs() < 1e-5, "LDLJ = {ldlj}");
    }

    /// Minimum-jerk profile x = A(10τ³ − 15τ⁴ + 6τ⁵): s = (A/T)·30τ²(1−τ)², peak 1.875·A/T,
    /// ∫(d²s/dt²)² dt = 720 A²/T⁵, so DJ = −720/1.875² = −204.8 and LDLJ = −ln 204.8.
    #[test]
    fn minimum_jerk_profile_has_known_dimensionless_jerk() {
        let (amp, dur, fs) = (0.3, 2.0, 1000.0);
        let n = (dur * fs) as usize;
        let s: Vec<f64> = (0..n)
            .map(|k| {
                let tau = (k as f64 + 0.5) / n as f64;
                amp / dur * 30.0 * tau * tau * (1.0 - tau) * (1.0 - tau)
            })
            .collect();
        let dj = dimensionless_jerk(&s, fs).unwrap_or(f64::NAN);
        assert!((dj - (-204.8)).abs() / 204.8 < 0.01, "DJ = {dj}");
        let ldlj = log_dimensionless_jerk(&s, fs).unwrap_or(f64::NAN);
        assert!((ldlj + 204.8f64.ln()).abs() < 0.01, "LDLJ = {ldlj}");
        // A jerkier profile (two bumps) must score worse on both metrics.
        let s2: Vec<f64> = s
            .iter()
            .enumerate()
            .map(|(k, v)| v * (1.0 + 0.3 * (k as f64 / n as f64 * 12.0).sin()))
            .collect();
        assert!(log_dimensionless_jerk(&s2, fs).unwrap_or(0.0) < ldlj);
        let p = SparcParams::default();
        assert!(sparc(&s2, fs, &p).unwrap_or(0.0) < sparc(&s, fs, &p).unwrap_or(f64::NAN));
    }

    #[test]
    fn constant_velocity_line_has_zero_jerk() {
        let p = line(500, 0.01, [0.05, -0.02, 0.01]);
        let j = mean_third_difference_norm(&p).unwrap_or(f64::NAN);
        assert!(j.abs() < 1e-15, "J_d3 = {j}");
        let phys = jerk_norms(&p, 0.01);
        assert_eq!(phys.len(), 497);
        assert!(phys.iter().all(|v| v.abs() < 1e-9));
        // A cubic has constant third difference 6·c·Δt³.
        let c = 2.0;
        let cubic: Vec<[f64; 3]> = (0..50)
            .map(|k| {
                let t = k as f64 * 0.01;
                [c * t * t * t, 0.0, 0.0]
            })
            .collect();
        let j = mean_third_difference_norm(&cubic).unwrap_or(f64::NAN);
        assert!((j - 6.0 * c * 1e-6).abs() < 1e-12, "J_d3 = {j}");
        assert!(mean_third_difference_norm(&cubic[..3]).is_none());
    }

    #[test]
    fn derivative_is_exact_for_quadratics() {
        let dt = 0.1;
        let x: Vec<f64> = (0..20).map(|k| (k as f64 * dt).powi(2)).collect();
        let d = derivative(&x, dt);
        for (k, v) in d.iter().enumerate() {
            assert!((v - 2.0 * k as f64 * dt).abs() < 1e-9, "k={k} d={v}");
        }
        let s = speed_profile(&line(10, 0.5, [3.0, 4.0, 0.0]), 0.5);
        assert!(s.iter().all(|v| (v - 5.0).abs() < 1e-12));
    }

    #[test]
    fn resampling_interpolates_and_clamps() {
        let t = [0.0, 1.0, 3.0];
        let x = [0.0, 10.0, 30.0];
        let y = interp_linear(&t, &x, &[-1.0, 0.5, 2.0, 3.0, 5.0, 0.25]);
        assert_eq!(y, vec![0.0, 5.0, 20.0, 30.0, 30.0, 2.5]);
        let g = uniform_grid(0.0, 1.0, 100.0);
        assert_eq!(g.len(), 101);
        assert!((g[100] - 1.0).abs() < 1e-12);
        assert!(uniform_grid(1.0, 0.0, 100.0).is_empty());
        // Slerp halfway between identity and 90° about z is 45° about z.
        let qz = [
            0.0,
            0.0,
            (std::f64::consts::FRAC_PI_4).sin(),
            (std::f64::consts::FRAC_PI_4).cos(),
        ];
        let q = interp_quat(&[0.0, 1.0], &[[0.0, 0.0, 0.0, 1.0], qz], &[0.5]);
        let ang = quat_angle_rad(&q[0], &[0.0, 0.0, 0.0, 1.0]).to_degrees();
        assert!((ang - 45.0).abs() < 1e-9, "angle {ang}");
        // q and −q are the same rotation.
        assert!(quat_angle_rad(&qz, &[-qz[0], -qz[1], -qz[2], -qz[3]]) < 1e-6);
    }

    #[test]
    fn constant_offset_gives_exactly_that_rms() {
        let dt = 0.004;
        let t: Vec<f64> = (0..300).map(|k| k as f64 * dt).collect();
        let a: Vec<[f64; 3]> = t.iter().map(|&t| [0.1 * t.sin(), 0.2 * t, 0.5]).collect();
        let b: Vec<[f64; 3]> = a
            .iter()
            .map(|p| [p[0] + 0.003, p[1] - 0.004, p[2]])
            .collect();
        let r = rms_distance(&a, &b).unwrap_or(f64::NAN);
        assert!((r - 0.005).abs() < 1e-12, "rms {r}");
        let grid = uniform_grid(0.0, t[t.len() - 1], 500.0);
        let (r, n) = rms_error_at_lag(&t, &a, &t, &b, &grid, 0.0).unwrap_or((f64::NAN, 0));
        assert!((r - 0.005).abs() < 1e-12, "rms {r}");
        assert_eq!(n, grid.len());
        let qa = [[0.0, 0.0, 0.0, 1.0]; 4];
        let h = 10f64.to_radians() / 2.0;
        let qb = [[h.sin(), 0.0, 0.0, h.cos()]; 4];
        let deg = rms_orientation_deg(&qa, &qb).unwrap_or(f64::NAN);
        assert!((deg - 10.0).abs() < 1e-9, "deg {deg}");
    }

    #[test]
    fn lag_probe_equals_rms_error_at_lag_bit_for_bit() {
        // Two engaged segments with a gap (as eval_grid makes them), executed samples on an
        // irregular clock that starts late and ends early, lags past both ends; and the same
        // grid shuffled (the unsorted path).
        let path = |t: f64| {
            [
                0.3 + 0.1 * (0.9 * t).sin(),
                0.02 * t,
                0.25 - 0.04 * (1.7 * t).cos(),
            ]
        };
        let tc: Vec<f64> = (0..700).map(|k| k as f64 * 0.011).collect();
        let pc: Vec<[f64; 3]> = tc.iter().map(|&t| path(t)).collect();
        let te: Vec<f64> = (0..2000)
            .map(|k| 0.05 + k as f64 * 0.0035 + 0.0004 * ((k * 7919) % 5) as f64)
            .collect();
        let pe: Vec<[f64; 3]> = te.iter().map(|&t| path(t - 0.06)).collect();
        let mut grid = uniform_grid(-0.1, 2.5, 500.0);
        grid.extend(uniform_grid(3.2, 8.0, 500.0));
        let mut shuffled = grid.clone();
        shuffled.reverse();
        shuffled.swap(3, 900);
        for g in [&grid, &shuffled] {
            let probe = LagProbe::new(&tc, &pc, &te, &pe, g);
            for i in 0..=800 {
                let tau = i as f64 * 0.001 - 0.1;
                let want = rms_error_at_lag(&tc, &pc, &te, &pe, g, tau);
                let got = probe.rms_at(tau);
                assert_eq!(
                    want.map(|(r, n)| (r.to_bits(), n)),
                    got.map(|(r, n)| (r.to_bits(), n)),
                    "tau {tau}"
                );
            }
        }
        // Degenerate inputs agree too.
        assert_eq!(
            LagProbe::new(&tc[..1], &pc[..1], &te, &pe, &grid).rms_at(0.0),
            None
        );
        assert_eq!(
            LagProbe::new(&tc, &pc, &te[..1], &pe[..1], &grid).rms_at(0.0),
            None
        );
        assert_eq!(LagProbe::new(&tc, &pc, &te, &pe, &[]).rms_at(0.0), None);
    }

    #[test]
    fn lag_search_finds_a_known_delay() {
        // Executed = commanded delayed by 40 ms, sampled on a different clock (3.5 ms vs 11 ms).
        let lag = 0.040;
        let path = |t: f64| {
            [
                0.4 + 0.08 * (1.3 * t).sin(),
                0.05 * (0.7 * t).cos(),
                0.3 + 0.03 * (2.1 * t).sin(),
            ]
        };
        let tc: Vec<f64> = (0..900).map(|k| k as f64 * 0.011).collect();
        let pc: Vec<[f64; 3]> = tc.iter().map(|&t| path(t)).collect();
        let te: Vec<f64> = (0..3000).map(|k| k as f64 * 0.0035).collect();
        let pe: Vec<[f64; 3]> = te.iter().map(|&t| path(t - lag)).collect();
        let grid = uniform_grid(0.0, tc[tc.len() - 1], 500.0);
        let (raw, _) = rms_error_at_lag(&tc, &pc, &te, &pe, &grid, 0.0).unwrap_or((0.0, 0));
        let fit = lag_search(&tc, &pc, &te, &pe, &grid, 0.5, 0.001);
        let fit = fit.unwrap_or(LagFit {
            lag_s: f64::NAN,
            rms_m: f64::NAN,
        });
        assert!((fit.lag_s - lag).abs() < 0.001, "lag {}", fit.lag_s);
        assert!(raw > 1e-3, "raw rms {raw}");
        assert!(fit.rms_m < 2e-5, "lag-compensated rms {}", fit.rms_m);
    }

    #[test]
    fn butterworth_keeps_dc_and_removes_high_frequency() {
        let fs = 100.0;
        let x: Vec<f64> = (0..400)
            .map(|k| 2.0 + (2.0 * std::f64::consts::PI * 40.0 * k as f64 / fs).sin())
            .collect();
        let y = butterworth4_zero_phase(&x, fs, 10.0);
        assert_eq!(y.len(), x.len());
        for v in &y[50..350] {
            assert!((v - 2.0).abs() < 0.01, "{v}");
        }
        // A slow sine passes with no phase shift.
        let slow: Vec<f64> = (0..400)
            .map(|k| (2.0 * std::f64::consts::PI * 0.5 * k as f64 / fs).sin())
            .collect();
        let ys = butterworth4_zero_phase(&slow, fs, 10.0);
        for k in 50..350 {
            assert!((ys[k] - slow[k]).abs() < 1e-3, "k={k}");
        }
    }

    #[test]
    fn segments_split_at_pauses() {
        let mut s = vec![0.0; 10];
        s.extend(vec![1.0; 20]);
        s.extend(vec![0.0; 10]);
        s.extend(vec![0.5; 3]);
        s.extend(vec![0.0; 5]);
        s.extend(vec![0.8; 15]);
        let seg = movement_segments(&s, 0.05, 10);
        assert_eq!(seg, vec![9..31, 47..63]);
    }

    #[test]
    fn quantiles() {
        let x = [5.0, 1.0, 3.0, f64::NAN, 2.0, 4.0];
        assert_eq!(median(&x), Some(3.0));
        assert_eq!(quantile(&x, 0.25), Some(2.0));
        assert_eq!(quantile(&x, 0.75), Some(4.0));
        assert_eq!(median(&[]), None);
    }
}
