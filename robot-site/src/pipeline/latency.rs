//! Latency-aware speed scaling (docs/CONTRACT.md §6.2) and a fixed-size latency window.
//!
//! Owns: the map from the measured one-way latency p95 to a speed scale or a hold, and the ring
//! buffer that yields p50 / p95 / p99 over the last second.
//! Must never: allocate per sample or per query, read a clock (times are passed in), or decide
//! anything from the sender's clock (the caller passes latencies already on the site clock).

/// What the latency calls for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LatencyAction {
    /// Drive with this speed scale, in `[0.25, 1]`.
    Scale(f64),
    /// Latency above the hold threshold: hold (`latency_high`).
    Hold,
}

/// Full speed up to this one-way latency p95, s.
pub const FULL_SPEED_LATENCY_S: f64 = 0.050;
/// The scale reaches [`MIN_SCALE`] at this latency, s.
pub const MIN_SCALE_LATENCY_S: f64 = 0.300;
/// Above this latency, hold, s.
pub const HOLD_LATENCY_S: f64 = 0.500;
/// Lowest scale while driving (also used without clock sync).
pub const MIN_SCALE: f64 = 0.25;

/// Speed scale for a one-way latency p95 `latency_s` (`None`: no clock sync → conservative):
///
/// `1` for `L ≤ 50 ms`; `1 − 0.75·(L − 50 ms)/(250 ms)` for `50 < L ≤ 300 ms`; `0.25` for
/// `300 < L ≤ 500 ms`; [`LatencyAction::Hold`] above 500 ms; `0.25` for `None` or a
/// non-finite value. Negative latencies (clock noise) count as 0.
pub fn speed_scale(latency_s: Option<f64>) -> LatencyAction {
    let Some(l) = latency_s.filter(|l| l.is_finite()) else {
        return LatencyAction::Scale(MIN_SCALE);
    };
    let l = l.max(0.0);
    if l <= FULL_SPEED_LATENCY_S {
        LatencyAction::Scale(1.0)
    } else if l <= MIN_SCALE_LATENCY_S {
        let f = (l - FULL_SPEED_LATENCY_S) / (MIN_SCALE_LATENCY_S - FULL_SPEED_LATENCY_S);
        LatencyAction::Scale(1.0 - (1.0 - MIN_SCALE) * f)
    } else if l <= HOLD_LATENCY_S {
        LatencyAction::Scale(MIN_SCALE)
    } else {
        LatencyAction::Hold
    }
}

/// Samples kept by [`LatencyWindow`] (≥ 1 s at the 90 Hz command rate with room to spare; when
/// full, the oldest sample is overwritten even if younger than the window).
pub const WINDOW_CAPACITY: usize = 512;

/// Percentiles of the samples in the window, s.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Percentiles {
    /// Median, s.
    pub p50_s: f64,
    /// 95th percentile, s.
    pub p95_s: f64,
    /// 99th percentile, s.
    pub p99_s: f64,
    /// Newest sample, s.
    pub last_s: f64,
    /// Samples used.
    pub count: usize,
}

/// Ring buffer of `(t_ns, latency_s)` with percentiles over the last `window_ns`.
#[derive(Debug, Clone)]
pub struct LatencyWindow {
    t_ns: [u64; WINDOW_CAPACITY],
    lat_s: [f64; WINDOW_CAPACITY],
    scratch: [f64; WINDOW_CAPACITY],
    head: usize,
    len: usize,
    window_ns: u64,
}

impl LatencyWindow {
    /// A window over the last `window_ns` (docs/CONTRACT.md: 1 s).
    pub fn new(window_ns: u64) -> LatencyWindow {
        LatencyWindow {
            t_ns: [0; WINDOW_CAPACITY],
            lat_s: [0.0; WINDOW_CAPACITY],
            scratch: [0.0; WINDOW_CAPACITY],
            head: 0,
            len: 0,
            window_ns,
        }
    }

    /// Adds one sample taken at site time `now_ns`. Non-finite samples are ignored. O(1).
    pub fn push(&mut self, now_ns: u64, latency_s: f64) {
        if !latency_s.is_finite() {
            return;
        }
        self.t_ns[self.head] = now_ns;
        self.lat_s[self.head] = latency_s;
        self.head = (self.head + 1) % WINDOW_CAPACITY;
        self.len = (self.len + 1).min(WINDOW_CAPACITY);
    }

    /// Percentiles (nearest rank, `k = ceil(p·n)`) over samples with `now − t ≤ window`;
    /// `None` if there are none. O(n) selection in a fixed scratch array, no allocation.
    pub fn percentiles(&mut self, now_ns: u64) -> Option<Percentiles> {
        let mut n = 0;
        let mut last = None;
        for k in 0..self.len {
            let i = (self.head + WINDOW_CAPACITY - 1 - k) % WINDOW_CAPACITY;
            if now_ns.saturating_sub(self.t_ns[i]) > self.window_ns {
                break;
            }
            if last.is_none() {
                last = Some(self.lat_s[i]);
            }
            self.scratch[n] = self.lat_s[i];
            n += 1;
        }
        let last_s = last?;
        let s = &mut self.scratch[..n];
        let rank = |p: f64| ((p * n as f64).ceil() as usize).clamp(1, n) - 1;
        let mut pick = |p: f64| {
            let k = rank(p);
            *s.select_nth_unstable_by(k, f64::total_cmp).1
        };
        let p50_s = pick(0.50);
        let p95_s = pick(0.95);
        let p99_s = pick(0.99);
        Some(Percentiles {
            p50_s,
            p95_s,
            p99_s,
            last_s,
            count: n,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scale(ms: f64) -> f64 {
        match speed_scale(Some(ms * 1e-3)) {
            LatencyAction::Scale(s) => s,
            LatencyAction::Hold => -1.0,
        }
    }

    #[test]
    fn scale_values_at_the_anchor_latencies() {
        assert!((scale(0.0) - 1.0).abs() < 1e-12);
        assert!((scale(50.0) - 1.0).abs() < 1e-12);
        // Halfway along the ramp: 1 − 0.75/2.
        assert!((scale(175.0) - 0.625).abs() < 1e-12);
        assert!((scale(300.0) - 0.25).abs() < 1e-12);
        assert!((scale(500.0) - 0.25).abs() < 1e-12);
        assert_eq!(speed_scale(Some(0.5001)), LatencyAction::Hold);
        assert_eq!(speed_scale(None), LatencyAction::Scale(0.25));
        assert_eq!(speed_scale(Some(f64::NAN)), LatencyAction::Scale(0.25));
    }

    #[test]
    fn window_percentiles_over_the_last_second() {
        let mut w = LatencyWindow::new(1_000_000_000);
        assert_eq!(w.percentiles(0), None);
        // Old samples (t < 1 s) at 1.0 s latency must fall out of the window at t = 2.5 s.
        for k in 0..50u64 {
            w.push(k * 10_000_000, 1.0);
        }
        // 100 samples at 1.5 s … 2.49 s with latency k ms, k = 1..=100.
        for k in 1..=100u64 {
            w.push(1_500_000_000 + (k - 1) * 10_000_000, k as f64 * 1e-3);
        }
        let p = w.percentiles(2_500_000_000).unwrap();
        assert_eq!(p.count, 100);
        assert!((p.p50_s - 0.050).abs() < 1e-12, "{p:?}");
        assert!((p.p95_s - 0.095).abs() < 1e-12, "{p:?}");
        assert!((p.p99_s - 0.099).abs() < 1e-12, "{p:?}");
        assert!((p.last_s - 0.100).abs() < 1e-12);
        // Nothing within the last second much later.
        assert_eq!(w.percentiles(10_000_000_000), None);
    }

    #[test]
    fn window_overwrites_when_full() {
        let mut w = LatencyWindow::new(u64::MAX);
        for k in 0..(WINDOW_CAPACITY as u64 + 10) {
            w.push(k, if k < 10 { 100.0 } else { 0.001 });
        }
        let p = w.percentiles(WINDOW_CAPACITY as u64 + 10).unwrap();
        assert_eq!(p.count, WINDOW_CAPACITY);
        assert!(p.p99_s < 1.0);
    }
}
