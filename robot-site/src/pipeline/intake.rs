//! Command intake gates: per-operator sequence gate and stale gate, with typed rejects.
//!
//! Owns: the per-operator "last accepted `seq`" table (a fixed array of [`MAX_OPERATORS`] slots
//! holding the operator id inline, least-recently-used eviction), the age checks (relative to the
//! link's one-way latency, docs/CONTRACT.md §6.2) and the epoch-origin test (docs/CONTRACT.md
//! §6.1). Must never: allocate, read a clock (the caller passes the [`CmdAge`] judged on arrival,
//! on the site clock after the clock-offset correction, and `now_ns`), or trust the sender's stamp
//! for a timeout. State-dependent rejects (epoch rules, unsynced, fault/e-stop) are decided by the
//! pipeline core, which owns the state machine; they are listed here so every reject has one
//! stable code.

use teleop_protocol::ids::MAX_ID_LEN;
use teleop_protocol::messages::Delta;

use super::config::IntakeConfig;
use super::latency::HOLD_LATENCY_S;

/// Operators remembered by the sequence gate (older ones are evicted, LRU).
pub const MAX_OPERATORS: usize = 8;

/// Why a command was dropped. [`Reject::code`] is stable (logs, counters, `/site/rejects`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum Reject {
    /// `seq` not above the last accepted one from this operator (duplicate or reordered).
    #[error("duplicate or out-of-order seq {seq} (last accepted {last})")]
    Duplicate {
        /// The command's seq.
        seq: u64,
        /// Last accepted seq.
        last: u64,
    },
    /// Older than the link's one-way latency plus `max_age`, or than 500 ms (site clock).
    #[error("stale: age {age_ns} ns above the limit {max_ns} ns")]
    Stale {
        /// Age on the site clock, ns.
        age_ns: i64,
        /// The limit for this link (`min(link + max_age, 500 ms)`), ns.
        max_ns: i64,
    },
    /// The sender's clock offset is unknown: the command's age cannot be judged, so it moves
    /// nothing (it still counts for the epoch-origin rule, docs/CONTRACT.md §6.2).
    #[error("age cannot be judged: the operator's clock offset is unknown")]
    Unsynced,
    /// The first engaged command of a clutch epoch was far from the epoch's origin; the epoch
    /// is ended (docs/CONTRACT.md §6.1).
    #[error(
        "epoch {epoch} began {dp_um} µm / {dr_urad} µrad from its origin; clutch out and in again"
    )]
    EpochNotAtOrigin {
        /// The refused epoch.
        epoch: u64,
        /// `|Δp|` of its first engaged command, µm.
        dp_um: u64,
        /// `|Δr|` of its first engaged command, µrad.
        dr_urad: u64,
    },
    /// Stamped in the site's future beyond the tolerance (clock offset estimate broken).
    #[error("stamped {ahead_ns} ns in the future (tolerance {max_ns} ns)")]
    FromFuture {
        /// How far ahead, ns.
        ahead_ns: i64,
        /// The tolerance, ns.
        max_ns: i64,
    },
    /// `epoch` below the operator's current clutch epoch.
    #[error("epoch {epoch} is older than the current epoch {current}")]
    OldEpoch {
        /// The command's epoch.
        epoch: u64,
        /// Current epoch.
        current: u64,
    },
    /// An engaged command for a clutch epoch that already ended (hold, clutch-out): re-clutch.
    #[error("epoch {epoch} has ended (hold or clutch-out); a new clutch epoch is needed")]
    EpochEnded {
        /// The ended epoch.
        epoch: u64,
    },
    /// Another operator is driving (engaged or holding); the lease should prevent this.
    #[error("another operator is driving the arm")]
    Busy,
    /// The pipeline is in `fault` or `estop`; commands are ignored until reset.
    #[error("commands are inhibited until reset")]
    Inhibited,
    /// The pipeline has not been seeded from the measured joints yet.
    #[error("pipeline not seeded from encoder feedback")]
    NotSeeded,
}

impl Reject {
    /// Stable machine-readable code.
    pub fn code(&self) -> &'static str {
        match self {
            Reject::Duplicate { .. } => "duplicate",
            Reject::Stale { .. } => "stale",
            Reject::Unsynced => "unsynced",
            Reject::EpochNotAtOrigin { .. } => "epoch_not_at_origin",
            Reject::FromFuture { .. } => "from_future",
            Reject::OldEpoch { .. } => "old_epoch",
            Reject::EpochEnded { .. } => "epoch_ended",
            Reject::Busy => "busy",
            Reject::Inhibited => "inhibited",
            Reject::NotSeeded => "not_seeded",
        }
    }
}

/// How old a command is, as the site judged it when it arrived (docs/CONTRACT.md §6.2).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CmdAge {
    /// The sender's clock offset is unknown (no clock exchange with this operator's session
    /// yet): the age cannot be judged, so the command must not move the arm.
    Unsynced,
    /// Judged on the site clock after the clock offset.
    Judged {
        /// The command's age, ns (negative: stamped in the site's future).
        age_ns: i64,
        /// The link's one-way latency from the clock exchange (median RTT/2), ns; the stale gate
        /// is relative to it.
        link_ns: i64,
    },
}

/// Fixed-capacity operator id (no allocation).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct OpKey {
    bytes: [u8; MAX_ID_LEN],
    len: u8,
}

impl OpKey {
    /// Ids longer than [`MAX_ID_LEN`] are truncated (validated ids never are).
    pub(crate) fn new(id: &str) -> OpKey {
        let b = id.as_bytes();
        let n = b.len().min(MAX_ID_LEN);
        let mut bytes = [0u8; MAX_ID_LEN];
        bytes[..n].copy_from_slice(&b[..n]);
        OpKey {
            bytes,
            len: n as u8,
        }
    }

    pub(crate) fn matches(&self, id: &str) -> bool {
        let b = id.as_bytes();
        b.len().min(MAX_ID_LEN) == usize::from(self.len)
            && self.bytes[..usize::from(self.len)] == b[..usize::from(self.len)]
    }
}

#[derive(Debug, Clone, Copy)]
struct Slot {
    key: OpKey,
    last_seq: u64,
    used_ns: u64,
}

/// The sequence and age gates.
#[derive(Debug, Clone)]
pub struct Intake {
    slots: [Option<Slot>; MAX_OPERATORS],
    max_age_ns: i64,
    max_future_ns: i64,
    origin_max_m: f64,
    origin_max_rad: f64,
}

/// Above this age a command is always stale, whatever the link (the latency hold, docs/CONTRACT.md
/// §6.2).
const ALWAYS_STALE_NS: i64 = (HOLD_LATENCY_S * 1e9) as i64;

/// Seconds → ns, saturating.
pub(crate) fn s_to_ns(s: f64) -> i64 {
    (s * 1e9).round().clamp(0.0, i64::MAX as f64) as i64
}

impl Intake {
    /// Gates with the configured limits.
    pub fn new(cfg: &IntakeConfig) -> Intake {
        Intake {
            slots: [None; MAX_OPERATORS],
            max_age_ns: s_to_ns(cfg.max_age_s),
            max_future_ns: s_to_ns(cfg.max_future_s),
            origin_max_m: cfg.epoch_origin_max_m,
            origin_max_rad: cfg.epoch_origin_max_rad,
        }
    }

    /// Age gate only (docs/CONTRACT.md §6.2): `Stale` iff `age_ns − link_ns > max_age` or
    /// `age_ns > 500 ms`; `FromFuture` iff `-age_ns > max_future`. `link_ns` is the link's
    /// one-way latency from the clock exchange (negative values count as 0).
    pub fn check_age(&self, age_ns: i64, link_ns: i64) -> Result<(), Reject> {
        let max_ns = link_ns
            .max(0)
            .saturating_add(self.max_age_ns)
            .min(ALWAYS_STALE_NS);
        if age_ns > max_ns {
            return Err(Reject::Stale { age_ns, max_ns });
        }
        if age_ns < -self.max_future_ns {
            return Err(Reject::FromFuture {
                ahead_ns: age_ns.saturating_neg(),
                max_ns: self.max_future_ns,
            });
        }
        Ok(())
    }

    /// Epoch-origin test for the first engaged command of an epoch (docs/CONTRACT.md §6.1): `Ok`
    /// iff `|Δp| ≤ epoch_origin_max_m` and `|Δr| ≤ epoch_origin_max_rad` (a non-finite norm fails).
    pub fn check_origin(&self, epoch: u64, delta: &Delta) -> Result<(), Reject> {
        let norm = |v: &[f64; 3]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
        let (dp_m, dr_rad) = (norm(&delta.p), norm(&delta.r));
        if dp_m <= self.origin_max_m && dr_rad <= self.origin_max_rad {
            return Ok(());
        }
        let micro = |x: f64| (x * 1e6).round().clamp(0.0, u64::MAX as f64) as u64;
        Err(Reject::EpochNotAtOrigin {
            epoch,
            dp_um: micro(dp_m),
            dr_urad: micro(dr_rad),
        })
    }

    /// Sequence gate only (does not record): `Duplicate` iff `seq ≤` the last accepted seq.
    pub fn check_seq(&self, op: &str, seq: u64) -> Result<(), Reject> {
        match self.find(op) {
            Some(i) => match &self.slots[i] {
                Some(s) if seq <= s.last_seq => Err(Reject::Duplicate {
                    seq,
                    last: s.last_seq,
                }),
                _ => Ok(()),
            },
            None => Ok(()),
        }
    }

    /// Records an accepted `seq` for `op` (call only after every other gate passed).
    pub fn record(&mut self, op: &str, seq: u64, now_ns: u64) {
        if let Some(i) = self.find(op) {
            if let Some(s) = &mut self.slots[i] {
                s.last_seq = seq;
                s.used_ns = now_ns;
            }
            return;
        }
        let slot = Slot {
            key: OpKey::new(op),
            last_seq: seq,
            used_ns: now_ns,
        };
        let idx = match self.slots.iter().position(Option::is_none) {
            Some(i) => i,
            None => {
                let mut oldest = 0;
                for (i, s) in self.slots.iter().enumerate() {
                    let (a, b) = (
                        s.map_or(0, |s| s.used_ns),
                        self.slots[oldest].map_or(0, |s| s.used_ns),
                    );
                    if a < b {
                        oldest = i;
                    }
                }
                oldest
            }
        };
        self.slots[idx] = Some(slot);
    }

    /// The last sequence number accepted from `op`, if it is remembered.
    pub fn last_seq(&self, op: &str) -> Option<u64> {
        self.find(op)
            .and_then(|i| self.slots[i].as_ref())
            .map(|s| s.last_seq)
    }

    /// Forgets an operator (new session: its `seq` may restart). Called by the site when the
    /// operator's liveliness token or lease goes away.
    pub fn forget(&mut self, op: &str) {
        if let Some(i) = self.find(op) {
            self.slots[i] = None;
        }
    }

    fn find(&self, op: &str) -> Option<usize> {
        self.slots
            .iter()
            .position(|s| s.as_ref().is_some_and(|s| s.key.matches(op)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn intake() -> Intake {
        Intake::new(&IntakeConfig::default())
    }

    #[test]
    fn duplicates_and_reorders_are_dropped_per_operator() {
        let mut g = intake();
        assert_eq!(g.check_seq("alice", 5), Ok(()));
        g.record("alice", 5, 0);
        assert_eq!(
            g.check_seq("alice", 5),
            Err(Reject::Duplicate { seq: 5, last: 5 })
        );
        assert_eq!(
            g.check_seq("alice", 4),
            Err(Reject::Duplicate { seq: 4, last: 5 })
        );
        assert_eq!(g.check_seq("alice", 6), Ok(()));
        // Another operator has its own counter.
        assert_eq!(g.check_seq("bob", 1), Ok(()));
        g.forget("alice");
        assert_eq!(g.check_seq("alice", 1), Ok(()));
    }

    #[test]
    fn stale_at_threshold_not_before() {
        let g = intake();
        let max = 150_000_000;
        assert_eq!(g.check_age(0, 0), Ok(()));
        assert_eq!(g.check_age(max - 1, 0), Ok(()));
        assert_eq!(g.check_age(max, 0), Ok(()));
        assert_eq!(
            g.check_age(max + 1, 0),
            Err(Reject::Stale {
                age_ns: max + 1,
                max_ns: max
            })
        );
        assert_eq!(g.check_age(-100_000_000, 0), Ok(()));
        assert!(matches!(
            g.check_age(-100_000_001, 0),
            Err(Reject::FromFuture { .. })
        ));
        // A negative link latency never tightens the gate.
        assert_eq!(g.check_age(max, -50_000_000), Ok(()));
    }

    #[test]
    fn the_stale_gate_is_relative_to_the_link() {
        let g = intake();
        let link = 200_000_000;
        // 250 ms on a 200 ms hop is 50 ms late: fresh. 360 ms is 160 ms late: stale.
        assert_eq!(g.check_age(250_000_000, link), Ok(()));
        assert_eq!(g.check_age(350_000_000, link), Ok(()));
        assert_eq!(
            g.check_age(360_000_000, link),
            Err(Reject::Stale {
                age_ns: 360_000_000,
                max_ns: 350_000_000
            })
        );
        // Above 500 ms always stale, whatever the link claims.
        for link in [200_000_000, 400_000_000, 10_000_000_000, i64::MAX] {
            assert_eq!(
                g.check_age(520_000_000, link),
                Err(Reject::Stale {
                    age_ns: 520_000_000,
                    max_ns: link.saturating_add(150_000_000).min(500_000_000)
                }),
                "link {link}"
            );
        }
        assert_eq!(g.check_age(500_000_000, 400_000_000), Ok(()));
    }

    #[test]
    fn origin_bounds_translation_and_rotation() {
        let g = intake();
        let d = |p: [f64; 3], r: [f64; 3]| Delta { p, r };
        assert_eq!(g.check_origin(1, &d([0.0; 3], [0.0; 3])), Ok(()));
        assert_eq!(g.check_origin(1, &d([0.012, 0.0, 0.016], [0.0; 3])), Ok(()));
        assert_eq!(
            g.check_origin(4, &d([0.2, 0.0, 0.0], [0.0; 3])),
            Err(Reject::EpochNotAtOrigin {
                epoch: 4,
                dp_um: 200_000,
                dr_urad: 0
            })
        );
        // 0.012, 0.016, 0.01 → |Δp| ≈ 22.4 mm: each axis small, the norm counts.
        assert!(
            g.check_origin(1, &d([0.012, 0.016, 0.01], [0.0; 3]))
                .is_err()
        );
        assert_eq!(g.check_origin(1, &d([0.0; 3], [0.0, 0.06, 0.08])), Ok(()));
        assert!(matches!(
            g.check_origin(2, &d([0.0; 3], [0.0, 0.0, 0.11])),
            Err(Reject::EpochNotAtOrigin {
                dr_urad: 110_000,
                ..
            })
        ));
        assert!(
            g.check_origin(1, &d([f64::NAN, 0.0, 0.0], [0.0; 3]))
                .is_err()
        );
    }

    #[test]
    fn lru_eviction_keeps_the_table_bounded() {
        let mut g = intake();
        let names = ["a", "b", "c", "d", "e", "f", "g", "h", "i"];
        for (t, n) in names.iter().enumerate() {
            g.record(n, 10, t as u64);
        }
        // "a" (oldest) was evicted; "i" and "b" are remembered.
        assert_eq!(g.check_seq("a", 1), Ok(()));
        assert!(g.check_seq("b", 1).is_err());
        assert!(g.check_seq("i", 1).is_err());
    }

    #[test]
    fn codes_are_stable() {
        assert_eq!(
            Reject::Stale {
                age_ns: 1,
                max_ns: 0
            }
            .code(),
            "stale"
        );
        assert_eq!(Reject::Duplicate { seq: 1, last: 1 }.code(), "duplicate");
        assert_eq!(Reject::EpochEnded { epoch: 1 }.code(), "epoch_ended");
        assert_eq!(Reject::Unsynced.code(), "unsynced");
        assert_eq!(
            Reject::EpochNotAtOrigin {
                epoch: 1,
                dp_um: 0,
                dr_urad: 0
            }
            .code(),
            "epoch_not_at_origin"
        );
    }
}
