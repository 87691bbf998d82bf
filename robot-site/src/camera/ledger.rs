//! The camera delay ledger (docs/CONTRACT.md §4, §9): where the time from the sensor to the
//! operator's screen goes, per drawn frame, judged on the site clock.
//!
//! The site keeps each published frame's stamps (capture, encoded, published; site wall clock)
//! by `seq`; a viewer's draw report (`CameraDrawn`, operator clock) names the frame. The stages
//! are `capture_to_encoded = encoded − capture`, `encoded_to_published = published − encoded`,
//! `published_to_operator = (received_op − offset) − published` and
//! `operator_to_drawn = drawn_op − received_op`, where `offset` is the operator's clock offset
//! from the site's clock exchange. They telescope: with an offset, their sum is
//! `drawn − capture` on the site clock. Without an offset (the reporting operator is not the
//! lease holder, or not yet synced) the cross-clock stage and the whole are `null`.
//!
//! Owns: the recent frames' stamps per camera, the entries and their window.
//! Must never: read a clock, trust a report for a frame it did not publish (such a report is
//! counted, not used), or grow without bound.

use std::collections::{BTreeMap, VecDeque};

use teleop_protocol::camera::{CAMERA_STAGES, CameraDrawn, CameraLedgerMs};
use teleop_protocol::messages::StageMs;

use crate::site::ledger::p50_p99;

/// Frames remembered per camera (about 8 s at 30 fps): a report for an older frame is unknown.
pub const FRAMES_KEPT: usize = 256;
/// The status's window of entries, ns.
pub const WINDOW_NS: u64 = 5_000_000_000;
/// Entries kept per camera at most.
const ENTRIES_KEPT: usize = 1024;

/// One published frame's stamps, site wall clock, ns.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameStamps {
    /// The frame's `seq`.
    pub seq: u64,
    /// Capture.
    pub capture_ns: u64,
    /// The encoder returned it.
    pub encoded_ns: u64,
    /// Handed to Zenoh.
    pub published_ns: u64,
}

/// One drawn frame's way, ms per stage of [`CAMERA_STAGES`] (`None`: not judgeable).
#[derive(Debug, Clone, PartialEq)]
pub struct CameraLedgerEntry {
    /// Camera.
    pub name: String,
    /// Frame.
    pub seq: u64,
    /// Who drew it.
    pub op: String,
    /// Capture, site wall clock, ns.
    pub capture_ns: u64,
    /// Per stage, ms.
    pub stages_ms: [Option<f64>; 4],
    /// Capture → drawn on the site clock, ms (`None` without the operator's clock offset).
    pub whole_ms: Option<f64>,
}

impl CameraLedgerEntry {
    /// The `/site/camera_ledger` record (`teleop.CameraLedgerEntry`).
    pub fn to_json(&self, t_ns: u64) -> Vec<u8> {
        let stages: serde_json::Map<String, serde_json::Value> = CAMERA_STAGES
            .iter()
            .zip(self.stages_ms)
            .map(|(n, v)| ((*n).to_owned(), v.into()))
            .collect();
        serde_json::json!({"t_ns": t_ns, "name": self.name, "seq": self.seq, "op": self.op,
                           "t_capture_ns": self.capture_ns, "stages_ms": stages,
                           "whole_ms": self.whole_ms})
        .to_string()
        .into_bytes()
    }
}

/// Why a draw report was not used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReportRefusal {
    /// No such camera.
    UnknownCamera,
    /// The frame is not among the recent ones (too old, or never published).
    UnknownFrame,
    /// Its times are impossible (drawn before received).
    BadTimes,
}

#[derive(Debug, Default)]
struct PerCamera {
    frames: VecDeque<FrameStamps>,
    entries: VecDeque<(u64, CameraLedgerEntry)>,
}

/// The ledger of every camera.
#[derive(Debug, Default)]
pub struct CameraLedger {
    cameras: BTreeMap<String, PerCamera>,
    /// Reports refused.
    pub refused: u64,
}

impl CameraLedger {
    /// A ledger for cameras `names`.
    pub fn new<'a>(names: impl IntoIterator<Item = &'a str>) -> Self {
        Self {
            cameras: names
                .into_iter()
                .map(|n| (n.to_owned(), PerCamera::default()))
                .collect(),
            refused: 0,
        }
    }

    /// Camera `name` published a frame.
    pub fn published(&mut self, name: &str, f: FrameStamps) {
        if let Some(c) = self.cameras.get_mut(name) {
            if c.frames.len() == FRAMES_KEPT {
                c.frames.pop_front();
            }
            c.frames.push_back(f);
        }
    }

    /// A draw report from operator `op`, whose clock runs `offset_ns` ahead of the site's
    /// (`None`: unknown), received at site monotonic `now_mono_ns`.
    pub fn drawn(
        &mut self,
        op: &str,
        d: &CameraDrawn,
        offset_ns: Option<i64>,
        now_mono_ns: u64,
    ) -> Result<CameraLedgerEntry, ReportRefusal> {
        let r = self.judge(op, d, offset_ns, now_mono_ns);
        if r.is_err() {
            self.refused += 1;
        }
        r
    }

    fn judge(
        &mut self,
        op: &str,
        d: &CameraDrawn,
        offset_ns: Option<i64>,
        now_mono_ns: u64,
    ) -> Result<CameraLedgerEntry, ReportRefusal> {
        let c = self
            .cameras
            .get_mut(&d.name)
            .ok_or(ReportRefusal::UnknownCamera)?;
        let f = *c
            .frames
            .iter()
            .rev()
            .find(|f| f.seq == d.seq)
            .ok_or(ReportRefusal::UnknownFrame)?;
        let ms = |ns: i128| ns as f64 * 1e-6;
        let received = d.t_received_ns;
        if received.is_some_and(|r| r > d.t_drawn_ns) {
            return Err(ReportRefusal::BadTimes);
        }
        let to_site = |t_op: u64| offset_ns.map(|o| t_op as i128 - i128::from(o));
        let stages_ms = [
            Some(ms(f.encoded_ns as i128 - f.capture_ns as i128)),
            Some(ms(f.published_ns as i128 - f.encoded_ns as i128)),
            received
                .and_then(to_site)
                .map(|r| ms(r - f.published_ns as i128)),
            received.map(|r| ms(d.t_drawn_ns as i128 - r as i128)),
        ];
        let whole_ms = to_site(d.t_drawn_ns).map(|t| ms(t - f.capture_ns as i128));
        let e = CameraLedgerEntry {
            name: d.name.clone(),
            seq: d.seq,
            op: op.to_owned(),
            capture_ns: f.capture_ns,
            stages_ms,
            whole_ms,
        };
        if c.entries.len() == ENTRIES_KEPT {
            c.entries.pop_front();
        }
        c.entries.push_back((now_mono_ns, e.clone()));
        Ok(e)
    }

    /// `SiteStatus.camera_ms`: per camera with entries in the window ending at `now_mono_ns`,
    /// p50/p99 per stage and of the whole; `None` when no camera has any.
    pub fn summary(&mut self, now_mono_ns: u64) -> Option<BTreeMap<String, CameraLedgerMs>> {
        let mut out = BTreeMap::new();
        for (name, c) in &mut self.cameras {
            while c
                .entries
                .front()
                .is_some_and(|(t, _)| now_mono_ns.saturating_sub(*t) > WINDOW_NS)
            {
                c.entries.pop_front();
            }
            if c.entries.is_empty() {
                continue;
            }
            let stages: Vec<StageMs> = (0..CAMERA_STAGES.len())
                .filter_map(|i| {
                    let v = c
                        .entries
                        .iter()
                        .filter_map(|(_, e)| e.stages_ms[i])
                        .collect();
                    p50_p99(v).map(|(p50, p99)| StageMs {
                        stage: CAMERA_STAGES[i].to_owned(),
                        p50,
                        p99,
                    })
                })
                .collect();
            let whole = p50_p99(c.entries.iter().filter_map(|(_, e)| e.whole_ms).collect());
            out.insert(
                name.clone(),
                CameraLedgerMs {
                    n: c.entries.len() as u64,
                    stages,
                    whole_p50: whole.map(|w| w.0),
                    whole_p99: whole.map(|w| w.1),
                },
            );
        }
        (!out.is_empty()).then_some(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn frame(seq: u64, capture_ms: u64) -> FrameStamps {
        FrameStamps {
            seq,
            capture_ns: capture_ms * MS,
            encoded_ns: (capture_ms + 6) * MS,
            published_ns: (capture_ms + 7) * MS,
        }
    }

    fn drawn(seq: u64, received_ms: u64, drawn_ms: u64) -> CameraDrawn {
        CameraDrawn {
            name: "sim".into(),
            seq,
            t_drawn_ns: drawn_ms * MS,
            t_received_ns: Some(received_ms * MS),
        }
    }

    #[test]
    fn stages_telescope_to_the_whole_across_the_clock_offset() {
        let mut l = CameraLedger::new(["sim"]);
        l.published("sim", frame(5, 1000));
        // The operator's clock runs 3 s ahead: received 12 ms after publishing, drawn 20 ms
        // after that.
        let off = 3000 * MS as i64;
        let e = l
            .drawn("alice", &drawn(5, 4019, 4039), Some(off), 0)
            .unwrap();
        assert_eq!(e.stages_ms, [Some(6.0), Some(1.0), Some(12.0), Some(20.0)]);
        assert_eq!(e.whole_ms, Some(39.0));
        let sum: f64 = e.stages_ms.iter().flatten().sum();
        assert!((sum - 39.0).abs() < 1e-9);
    }

    #[test]
    fn without_an_offset_only_the_one_clock_stages_are_judged() {
        let mut l = CameraLedger::new(["sim"]);
        l.published("sim", frame(1, 1000));
        let e = l.drawn("bob", &drawn(1, 9_000, 9_025), None, 0).unwrap();
        assert_eq!(e.stages_ms, [Some(6.0), Some(1.0), None, Some(25.0)]);
        assert_eq!(e.whole_ms, None);
    }

    #[test]
    fn reports_for_unknown_frames_cameras_or_impossible_times_are_refused_and_counted() {
        let mut l = CameraLedger::new(["sim"]);
        for s in 0..(FRAMES_KEPT as u64 + 10) {
            l.published("sim", frame(s, 1000 + s));
        }
        assert_eq!(
            l.drawn("a", &drawn(3, 0, 1), None, 0),
            Err(ReportRefusal::UnknownFrame),
            "an evicted frame"
        );
        let mut other = drawn(200, 0, 1);
        other.name = "wrist".into();
        assert_eq!(
            l.drawn("a", &other, None, 0),
            Err(ReportRefusal::UnknownCamera)
        );
        assert_eq!(
            l.drawn("a", &drawn(200, 50, 10), None, 0),
            Err(ReportRefusal::BadTimes)
        );
        assert_eq!(l.refused, 3);
        assert!(l.summary(0).is_none());
    }

    #[test]
    fn the_summary_covers_the_window_only() {
        let mut l = CameraLedger::new(["sim"]);
        for s in 0..10u64 {
            l.published("sim", frame(s, 1000 + 33 * s));
            let _ = l.drawn(
                "a",
                &drawn(s, 1020 + 33 * s, 1040 + 33 * s),
                Some(0),
                s * 100 * MS,
            );
        }
        let m = l.summary(900 * MS).unwrap();
        assert_eq!(m["sim"].n, 10);
        assert_eq!(m["sim"].stages.len(), 4);
        assert!(m["sim"].whole_p50.is_some_and(|w| (w - 40.0).abs() < 1e-9));
        assert!(l.summary(900 * MS + WINDOW_NS + 1).is_none());
    }
}
