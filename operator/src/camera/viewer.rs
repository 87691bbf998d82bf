//! One browser viewer's share of a camera stream, as a pure core: the bounded queue of frames
//! waiting for its socket ([`ViewerQueue`]) and the log of what was sent to it ([`SentLog`]),
//! which its draw reports are checked against.
//!
//! A viewer's decoder must start on an IDR and must never be fed a P-frame whose reference it
//! did not get, so frames are dropped only in whole runs up to the next IDR: when the queue is
//! full the frame is dropped and so is every later one until an IDR, which then replaces the
//! stale frames still queued. A viewer that never reads therefore holds at most the queue's
//! bound, and the ingest never waits for it.
//!
//! Owns: the per-viewer queue, its bounds and counters, the sent log.
//! Must never: block, grow past its bounds, or queue a P-frame after a dropped frame before an
//! IDR.

use std::collections::VecDeque;
use std::sync::Arc;

use tokio_tungstenite::tungstenite::Bytes;

/// One frame as sent to every viewer of its camera: the WebSocket message built once
/// ([`super::wire::frame_message`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FrameMsg {
    /// The frame's `seq`.
    pub seq: u64,
    /// Whether it is an IDR.
    pub keyframe: bool,
    /// When the operator received it, operator clock, ns.
    pub t_received_ns: u64,
    /// The binary WebSocket message (header and access unit).
    pub bytes: Bytes,
}

/// What happened to a pushed frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Pushed {
    /// It was queued.
    pub queued: bool,
    /// The viewer needs an IDR: ask the site for one (the queue overflowed, and the viewer has
    /// taken a frame since the last such wish, so a viewer that never reads asks once).
    pub want_keyframe: bool,
}

/// Counters of one viewer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ViewerStats {
    /// Frames queued.
    pub queued: u64,
    /// Frames taken by the socket's writer.
    pub sent: u64,
    /// P-frames not queued before the viewer's first IDR.
    pub waited: u64,
    /// Frames dropped because the queue was full, and the P-frames after them up to the next
    /// IDR.
    pub dropped: u64,
    /// Queued frames discarded because a newer IDR replaced them.
    pub flushed: u64,
    /// Times the queue overflowed.
    pub overflows: u64,
}

/// The bounded queue of one viewer. See the module docs.
#[derive(Debug)]
pub struct ViewerQueue {
    frames: VecDeque<Arc<FrameMsg>>,
    bytes: usize,
    cap_frames: usize,
    cap_bytes: usize,
    started: bool,
    skipping: bool,
    took_since_wish: bool,
    /// Counters.
    pub stats: ViewerStats,
}

impl ViewerQueue {
    /// An empty queue holding at most `cap_frames` frames and `cap_bytes` bytes (one frame is
    /// always accepted into an empty queue).
    pub fn new(cap_frames: usize, cap_bytes: usize) -> Self {
        Self {
            frames: VecDeque::new(),
            bytes: 0,
            cap_frames: cap_frames.max(1),
            cap_bytes,
            started: false,
            skipping: false,
            took_since_wish: true,
            stats: ViewerStats::default(),
        }
    }

    /// Frames queued now.
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// Whether nothing is queued.
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// Bytes queued now.
    pub fn bytes(&self) -> usize {
        self.bytes
    }

    /// Whether the viewer has had its first IDR.
    pub fn started(&self) -> bool {
        self.started
    }

    /// Offers one frame of the viewer's camera.
    pub fn push(&mut self, f: Arc<FrameMsg>) -> Pushed {
        let not = |want_keyframe| Pushed {
            queued: false,
            want_keyframe,
        };
        if !self.started {
            if !f.keyframe {
                self.stats.waited += 1;
                return not(false);
            }
            self.started = true;
        }
        if self.skipping {
            if !f.keyframe {
                self.stats.dropped += 1;
                return not(false);
            }
            // A fresh start: what is still queued is older than this IDR.
            self.stats.flushed += self.frames.len() as u64;
            self.frames.clear();
            self.bytes = 0;
            self.skipping = false;
        }
        let len = f.bytes.len();
        let full = self.frames.len() >= self.cap_frames
            || (!self.frames.is_empty() && self.bytes + len > self.cap_bytes);
        if full {
            self.stats.dropped += 1;
            self.stats.overflows += 1;
            self.skipping = true;
            let want = self.took_since_wish;
            self.took_since_wish = false;
            return not(want);
        }
        self.bytes += len;
        self.frames.push_back(f);
        self.stats.queued += 1;
        Pushed {
            queued: true,
            want_keyframe: false,
        }
    }

    /// The oldest queued frame, for the socket's writer.
    pub fn pop(&mut self) -> Option<Arc<FrameMsg>> {
        let f = self.frames.pop_front()?;
        self.bytes -= f.bytes.len();
        self.stats.sent += 1;
        self.took_since_wish = true;
        Some(f)
    }
}

/// The frames sent to one viewer, newest last, bounded: a draw report is accepted once per
/// frame sent, so a page cannot report frames it was never sent, nor one twice.
#[derive(Debug, Clone)]
pub struct SentLog {
    entries: VecDeque<(u64, u64, bool)>,
    cap: usize,
}

impl SentLog {
    /// Remembers the last `cap` frames.
    pub fn new(cap: usize) -> Self {
        Self {
            entries: VecDeque::new(),
            cap: cap.max(1),
        }
    }

    /// Frame `seq`, received at `t_received_ns`, was sent.
    pub fn sent(&mut self, seq: u64, t_received_ns: u64) {
        if self.entries.len() >= self.cap {
            self.entries.pop_front();
        }
        self.entries.push_back((seq, t_received_ns, false));
    }

    /// A draw report of `seq`: its receive time if it was sent and not yet reported.
    pub fn drawn(&mut self, seq: u64) -> Option<u64> {
        let e = self.entries.iter_mut().rev().find(|e| e.0 == seq)?;
        if e.2 {
            return None;
        }
        e.2 = true;
        Some(e.1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(seq: u64, keyframe: bool, len: usize) -> Arc<FrameMsg> {
        Arc::new(FrameMsg {
            seq,
            keyframe,
            t_received_ns: seq * 10,
            bytes: Bytes::from(vec![0u8; len]),
        })
    }

    /// A GOP of `gop` frames: IDR at multiples.
    fn stream(from: u64, n: u64, gop: u64) -> impl Iterator<Item = Arc<FrameMsg>> {
        (from..from + n).map(move |s| frame(s, s % gop == 0, 100))
    }

    #[test]
    fn a_viewer_starts_on_an_idr() {
        let mut q = ViewerQueue::new(100, 1 << 20);
        let queued: Vec<u64> = stream(5, 30, 10)
            .filter_map(|f| {
                let s = f.seq;
                q.push(f).queued.then_some(s)
            })
            .collect();
        assert_eq!(queued.first(), Some(&10));
        assert_eq!(queued.len(), 25);
        assert_eq!(q.stats.waited, 5);
        assert!(q.started());
    }

    #[test]
    fn a_reader_that_keeps_up_gets_every_frame_in_order() {
        let mut q = ViewerQueue::new(4, 1 << 20);
        let mut got = Vec::new();
        for f in stream(0, 200, 30) {
            assert!(q.push(f).queued);
            got.push(q.pop().unwrap().seq);
        }
        assert_eq!(got, (0..200).collect::<Vec<_>>());
        assert_eq!(q.stats.dropped, 0);
    }

    #[test]
    fn a_full_queue_drops_up_to_the_next_idr_and_asks_once_when_never_read() {
        let mut q = ViewerQueue::new(8, 1 << 20);
        let mut wishes = 0;
        for f in stream(0, 1000, 30) {
            let p = q.push(f);
            wishes += u32::from(p.want_keyframe);
            assert!(q.len() <= 8);
        }
        // Never read: one wish only; each IDR replaced the stale frames and refilled the queue.
        assert_eq!(wishes, 1);
        assert_eq!(q.len(), 8);
        assert_eq!(q.stats.queued, q.len() as u64 + q.stats.flushed);
        let first = q.pop().unwrap();
        assert!(first.keyframe, "the queue restarts on an IDR");
        assert_eq!(first.seq, 990);
        // What the decoder gets is an IDR and a run without holes.
        let rest: Vec<u64> = std::iter::from_fn(|| q.pop().map(|f| f.seq)).collect();
        assert_eq!(rest, (991..998).collect::<Vec<_>>());
    }

    #[test]
    fn a_slow_reader_never_gets_a_hole_before_an_idr() {
        let mut q = ViewerQueue::new(6, 1 << 20);
        let mut got: Vec<Arc<FrameMsg>> = Vec::new();
        let mut wishes = 0;
        for (k, f) in stream(0, 3000, 30).enumerate() {
            wishes += u32::from(q.push(f).want_keyframe);
            // Reads one frame for every two pushed.
            if k % 2 == 0 {
                got.extend(q.pop());
            }
        }
        assert!(q.stats.dropped > 0);
        for w in got.windows(2) {
            assert!(
                w[1].keyframe || w[1].seq == w[0].seq + 1,
                "{} after {}",
                w[1].seq,
                w[0].seq
            );
        }
        // A reader that takes frames may ask again, once per overflow at most.
        assert!(wishes >= 2 && u64::from(wishes) <= q.stats.overflows);
    }

    #[test]
    fn the_byte_bound_holds() {
        let mut q = ViewerQueue::new(1000, 1000);
        for s in 0..100 {
            q.push(frame(s, s % 50 == 0, 300));
            assert!(q.bytes() <= 1000);
        }
        assert_eq!(q.len(), 3);
        // One frame larger than the bound still goes into an empty queue.
        let mut one = ViewerQueue::new(10, 10);
        assert!(one.push(frame(0, true, 50)).queued);
        assert!(!one.push(frame(1, false, 50)).queued);
    }

    #[test]
    fn draw_reports_are_accepted_once_per_sent_frame() {
        let mut log = SentLog::new(3);
        for s in 0..5 {
            log.sent(s, s * 10);
        }
        assert_eq!(log.drawn(4), Some(40));
        assert_eq!(log.drawn(4), None);
        assert_eq!(log.drawn(1), None, "forgotten");
        assert_eq!(log.drawn(2), Some(20));
        assert_eq!(log.drawn(99), None, "never sent");
    }
}
