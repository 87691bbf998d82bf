//! The decisions of one camera stream, with the time passed in: when the next frame is due,
//! whether a keyframe request is honoured, how long to wait before reopening a failed source,
//! and the stream's rates for `SiteStatus.cameras`.
//!
//! Owns: the frame schedule, the keyframe-request rate limit, the reopen back-off and the
//! rate window.
//! Must never: read a clock, sleep, or allocate per frame (the rate window is a fixed ring).

/// Shortest time between two honoured keyframe requests of one camera, ns. A flood of requests
/// costs at most one IDR per this interval (an IDR is 5–10 P-frames of bits).
pub const KEYFRAME_REQUEST_MIN_NS: u64 = 250_000_000;

/// The frame schedule: frame k is due at `start + k / fps`. A capture that ran late skips the
/// frames it missed instead of bursting to catch up.
#[derive(Debug, Clone)]
pub struct FramePacer {
    period_ns: u64,
    next_ns: u64,
}

impl FramePacer {
    /// Frames every `1 / fps` from `start_ns` (monotonic).
    pub fn new(fps: f64, start_ns: u64) -> Self {
        Self {
            period_ns: (1e9 / fps.max(0.1)).round() as u64,
            next_ns: start_ns,
        }
    }

    /// When the next frame is due (monotonic ns).
    pub fn due_ns(&self) -> u64 {
        self.next_ns
    }

    /// Marks the frame due now as taken at `now_ns`; returns the frames skipped because the
    /// capture ran more than a period late.
    pub fn taken(&mut self, now_ns: u64) -> u64 {
        let mut skipped = 0;
        self.next_ns += self.period_ns;
        while self.next_ns <= now_ns {
            self.next_ns += self.period_ns;
            skipped += 1;
        }
        skipped
    }
}

/// Rate limit of keyframe requests (the `…/keyframe` queryable, viewers' seq-gap requests).
#[derive(Debug, Clone, Default)]
pub struct KeyframeGate {
    last_accept_ns: Option<u64>,
    /// Requests honoured.
    pub accepted: u64,
    /// Requests refused by the rate limit.
    pub limited: u64,
}

impl KeyframeGate {
    /// A request at `now_ns` (monotonic): true if an IDR should be forced on the next frame.
    pub fn request(&mut self, now_ns: u64) -> bool {
        let ok = self
            .last_accept_ns
            .is_none_or(|t| now_ns.saturating_sub(t) >= KEYFRAME_REQUEST_MIN_NS);
        if ok {
            self.last_accept_ns = Some(now_ns);
            self.accepted += 1;
        } else {
            self.limited += 1;
        }
        ok
    }
}

/// Reopen back-off of a failed source: 0.5 s, doubling to 8 s, back to the start after a frame.
#[derive(Debug, Clone, Default)]
pub struct Backoff {
    failures: u32,
}

/// First reopen delay, ns.
pub const BACKOFF_FIRST_NS: u64 = 500_000_000;
/// Longest reopen delay, ns.
pub const BACKOFF_MAX_NS: u64 = 8_000_000_000;

impl Backoff {
    /// A failure: how long to wait before the next attempt.
    pub fn failed(&mut self) -> u64 {
        let d = BACKOFF_FIRST_NS.saturating_mul(1 << self.failures.min(5));
        self.failures = self.failures.saturating_add(1);
        d.min(BACKOFF_MAX_NS)
    }

    /// A frame arrived: the next failure starts from the first delay again.
    pub fn succeeded(&mut self) {
        self.failures = 0;
    }

    /// Failures in a row.
    pub fn failures(&self) -> u32 {
        self.failures
    }
}

/// Published access units over the last [`RateWindow::SPAN_NS`]: frame rate and bit rate.
#[derive(Debug, Clone)]
pub struct RateWindow {
    ring: [(u64, u32); Self::SLOTS],
    head: usize,
    len: usize,
}

impl Default for RateWindow {
    fn default() -> Self {
        Self {
            ring: [(0, 0); Self::SLOTS],
            head: 0,
            len: 0,
        }
    }
}

impl RateWindow {
    /// The window, ns.
    pub const SPAN_NS: u64 = 2_000_000_000;
    /// Entries kept: 2 s at 60 fps, with room.
    const SLOTS: usize = 160;

    /// An access unit of `bytes` published at `now_ns` (monotonic).
    pub fn add(&mut self, now_ns: u64, bytes: usize) {
        self.ring[self.head] = (now_ns, bytes.min(u32::MAX as usize) as u32);
        self.head = (self.head + 1) % Self::SLOTS;
        self.len = (self.len + 1).min(Self::SLOTS);
    }

    /// `(frames/s, kbit/s)` over the window ending at `now_ns`.
    pub fn rates(&self, now_ns: u64) -> (f64, f64) {
        let from = now_ns.saturating_sub(Self::SPAN_NS);
        let (mut n, mut bytes) = (0u64, 0u64);
        for k in 0..self.len {
            let (t, b) = self.ring[(self.head + Self::SLOTS - 1 - k) % Self::SLOTS];
            if t <= from || t > now_ns {
                continue;
            }
            n += 1;
            bytes += u64::from(b);
        }
        let span_s = Self::SPAN_NS as f64 * 1e-9;
        (n as f64 / span_s, bytes as f64 * 8.0 / 1000.0 / span_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn the_pacer_keeps_its_grid_and_skips_what_a_late_capture_missed() {
        let mut p = FramePacer::new(30.0, 1000 * MS);
        assert_eq!(p.due_ns(), 1000 * MS);
        assert_eq!(p.taken(1001 * MS), 0);
        let period = 33_333_333;
        assert_eq!(p.due_ns(), 1000 * MS + period);
        // A capture 100 ms late: three frames missed, the next one on the grid.
        assert_eq!(p.taken(1000 * MS + period + 100 * MS), 3);
        assert_eq!(p.due_ns(), 1000 * MS + 5 * period);
    }

    #[test]
    fn a_keyframe_flood_is_limited_and_counted() {
        let mut g = KeyframeGate::default();
        let honoured = (0..100u64).filter(|i| g.request(i * 10 * MS)).count();
        // 1 s of requests every 10 ms: one at 0 and one per 250 ms after it.
        assert_eq!(honoured, 4);
        assert_eq!((g.accepted, g.limited), (4, 96));
        assert!(g.request(2000 * MS));
    }

    #[test]
    fn backoff_doubles_to_its_cap_and_resets_on_a_frame() {
        let mut b = Backoff::default();
        let d: Vec<u64> = (0..7).map(|_| b.failed() / MS).collect();
        assert_eq!(d, [500, 1000, 2000, 4000, 8000, 8000, 8000]);
        b.succeeded();
        assert_eq!(b.failed() / MS, 500);
    }

    #[test]
    fn rates_count_the_last_two_seconds_only() {
        let mut w = RateWindow::default();
        for i in 0..90u64 {
            w.add(i * 33 * MS, 6250);
        }
        let (fps, kbps) = w.rates(89 * 33 * MS);
        // 2 s of 30 fps at 6250 B a frame = 1500 kbit/s.
        assert!((fps - 30.5).abs() < 1.0, "{fps}");
        assert!((kbps - 1525.0).abs() < 60.0, "{kbps}");
        assert_eq!(w.rates(100_000 * MS), (0.0, 0.0));
    }
}
