//! The clock offset between one browser page and the operator agent, learnt over the page's
//! camera WebSocket with an NTP-style exchange (a page on a headset has a clock of its own).
//!
//! 1. The page sends `{"type":"clock","t0_ms":T0}`, T0 its clock
//!    (`performance.timeOrigin + performance.now()`, ms since the Unix epoch).
//! 2. The agent answers at once `{"type":"clock","id":N,"t0_ms":T0,"t1_ms":T1,"t2_ms":T2}`:
//!    T1 when the request arrived, T2 when the reply left, both on the operator clock.
//! 3. The page, on receiving it at T3 (its clock), sends `{"type":"clock_done","id":N,"t3_ms":T3}`.
//! 4. The agent, holding all four stamps, takes offset = ((T1 − T0) + (T2 − T3)) / 2 (operator
//!    minus page) and round trip = (T3 − T0) − (T2 − T1), and keeps the offset of the exchange
//!    with the smallest round trip among the last [`SAMPLES`] (its error is at most half that
//!    round trip). It sends the estimate to the page, `{"type":"offset","offset_ms","rtt_ms"}`,
//!    so both sides convert with the same number.
//!
//! The agent never takes the page's arithmetic: it checks that `id` is one of its own recent
//! replies and that the stamps are finite and ordered. Requests faster than
//! [`MIN_REQUEST_INTERVAL_MS`] are refused.
//!
//! Owns: the pending exchanges (at most [`PENDING`]) and the last samples of one page.
//! Must never: read a clock (times are passed in), grow past its bounds, or accept a sample
//! whose round trip is negative or longer than [`MAX_RTT_MS`].

use std::collections::VecDeque;

/// Exchanges kept for the estimate.
pub const SAMPLES: usize = 16;
/// Replies awaiting their `clock_done`.
pub const PENDING: usize = 8;
/// Longest round trip accepted, ms.
pub const MAX_RTT_MS: f64 = 2000.0;
/// Fastest request rate accepted: one per this many ms (operator clock).
pub const MIN_REQUEST_INTERVAL_MS: f64 = 20.0;

/// Why a clock message is refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ClockError {
    /// A stamp is not a finite, positive number.
    #[error("clock stamp {0} is not a finite time in ms since the Unix epoch")]
    BadStamp(f64),
    /// Requests come faster than [`MIN_REQUEST_INTERVAL_MS`].
    #[error("clock requests faster than one per {MIN_REQUEST_INTERVAL_MS} ms")]
    TooFast,
    /// `clock_done` for an id that is not a pending reply.
    #[error("clock_done for unknown exchange {0}")]
    UnknownId(u64),
    /// The round trip is negative or too long.
    #[error("round trip of {0:.3} ms refused")]
    BadRoundTrip(f64),
}

/// One finished exchange.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClockSample {
    /// Operator clock minus page clock, ms.
    pub offset_ms: f64,
    /// Round trip minus the operator's turnaround, ms.
    pub rtt_ms: f64,
}

#[derive(Debug, Clone, Copy)]
struct Pending {
    id: u64,
    t0_ms: f64,
    t1_ms: f64,
    t2_ms: f64,
}

/// One page's clock sync. See the module docs.
#[derive(Debug, Clone, Default)]
pub struct PageClock {
    pending: VecDeque<Pending>,
    samples: VecDeque<ClockSample>,
    next_id: u64,
    last_request_ms: Option<f64>,
    /// Exchanges completed.
    pub exchanges: u64,
    /// Messages refused.
    pub refused: u64,
}

fn stamp(v: f64) -> Result<f64, ClockError> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(ClockError::BadStamp(v))
    }
}

impl PageClock {
    /// A request with the page's `t0_ms`, arrived at `t1_ms` and answered at `t2_ms` (operator
    /// clock): the id of the reply to send.
    pub fn on_request(&mut self, t0_ms: f64, t1_ms: f64, t2_ms: f64) -> Result<u64, ClockError> {
        let r = self.request(t0_ms, t1_ms, t2_ms);
        if r.is_err() {
            self.refused += 1;
        }
        r
    }

    fn request(&mut self, t0_ms: f64, t1_ms: f64, t2_ms: f64) -> Result<u64, ClockError> {
        let t0_ms = stamp(t0_ms)?;
        let t1_ms = stamp(t1_ms)?;
        let t2_ms = stamp(t2_ms)?.max(t1_ms);
        if self
            .last_request_ms
            .is_some_and(|t| t1_ms - t < MIN_REQUEST_INTERVAL_MS)
        {
            return Err(ClockError::TooFast);
        }
        self.last_request_ms = Some(t1_ms);
        let id = self.next_id;
        self.next_id += 1;
        if self.pending.len() >= PENDING {
            self.pending.pop_front();
        }
        self.pending.push_back(Pending {
            id,
            t0_ms,
            t1_ms,
            t2_ms,
        });
        Ok(id)
    }

    /// Reply `id` left at `t2_ms` (operator clock): stamped by the socket's writer just before
    /// the send, later than the `t2_ms` given to [`PageClock::on_request`]. Returns the stamp
    /// to put in the reply (never before its `t1_ms`).
    pub fn replied(&mut self, id: u64, t2_ms: f64) -> Option<f64> {
        let p = self.pending.iter_mut().find(|p| p.id == id)?;
        if t2_ms.is_finite() && t2_ms > p.t2_ms {
            p.t2_ms = t2_ms;
        }
        Some(p.t2_ms)
    }

    /// The page received reply `id` at `t3_ms` (page clock): the new sample.
    pub fn on_done(&mut self, id: u64, t3_ms: f64) -> Result<ClockSample, ClockError> {
        let r = self.done(id, t3_ms);
        if r.is_err() {
            self.refused += 1;
        }
        r
    }

    fn done(&mut self, id: u64, t3_ms: f64) -> Result<ClockSample, ClockError> {
        let t3_ms = stamp(t3_ms)?;
        let i = self
            .pending
            .iter()
            .position(|p| p.id == id)
            .ok_or(ClockError::UnknownId(id))?;
        let p = self.pending.remove(i).ok_or(ClockError::UnknownId(id))?;
        let rtt_ms = (t3_ms - p.t0_ms) - (p.t2_ms - p.t1_ms);
        if !(0.0..=MAX_RTT_MS).contains(&rtt_ms) {
            return Err(ClockError::BadRoundTrip(rtt_ms));
        }
        let s = ClockSample {
            offset_ms: ((p.t1_ms - p.t0_ms) + (p.t2_ms - t3_ms)) / 2.0,
            rtt_ms,
        };
        if self.samples.len() >= SAMPLES {
            self.samples.pop_front();
        }
        self.samples.push_back(s);
        self.exchanges += 1;
        Ok(s)
    }

    /// The estimate: the sample with the smallest round trip among the last [`SAMPLES`].
    pub fn estimate(&self) -> Option<ClockSample> {
        self.samples
            .iter()
            .copied()
            .min_by(|a, b| a.rtt_ms.total_cmp(&b.rtt_ms))
    }

    /// A page time (ms since the Unix epoch, page clock) on the operator clock, ns; `None`
    /// before the first exchange or for a time that is not finite and positive.
    pub fn to_operator_ns(&self, t_page_ms: f64) -> Option<u64> {
        let e = self.estimate()?;
        let ms = stamp(t_page_ms).ok()? + e.offset_ms;
        if !(ms.is_finite() && ms > 0.0 && ms < 1.0e16) {
            return None;
        }
        Some((ms * 1.0e6).round() as u64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A page whose clock is `skew_ms` behind the operator's, over a path of `up_ms` and
    /// `down_ms`, the operator taking `turn_ms` to answer: one exchange starting at operator
    /// time `at_ms`.
    fn exchange(
        c: &mut PageClock,
        at_ms: f64,
        skew_ms: f64,
        up_ms: f64,
        turn_ms: f64,
        down_ms: f64,
    ) -> ClockSample {
        let t0 = at_ms - skew_ms;
        let t1 = at_ms + up_ms;
        let t2 = t1 + turn_ms;
        let t3 = t2 + down_ms - skew_ms;
        let id = c.on_request(t0, t1, t2).unwrap();
        c.on_done(id, t3).unwrap()
    }

    const NOW: f64 = 1.76e12;

    #[test]
    fn a_symmetric_path_gives_the_exact_offset() {
        let mut c = PageClock::default();
        let s = exchange(&mut c, NOW, 1234.5, 3.0, 0.4, 3.0);
        assert!((s.offset_ms - 1234.5).abs() < 1e-3, "{s:?}");
        assert!((s.rtt_ms - 6.0).abs() < 1e-3, "{s:?}");
        let ns = c.to_operator_ns(NOW - 1234.5 + 10.0).unwrap();
        // The writer's later stamp moves t2; an earlier one is ignored.
        let id = c.on_request(NOW, NOW + 100.0, NOW + 100.0).unwrap();
        assert_eq!(c.replied(id, NOW + 100.5), Some(NOW + 100.5));
        assert_eq!(c.replied(id, NOW + 99.0), Some(NOW + 100.5));
        assert_eq!(c.replied(id + 1, NOW), None);
        assert!((ns as f64 / 1e6 - (NOW + 10.0)).abs() < 1e-3);
    }

    #[test]
    fn the_fastest_exchange_wins_and_bounds_the_error() {
        let mut c = PageClock::default();
        // Asymmetric, slow exchanges err by half their asymmetry; the fast one is kept.
        exchange(&mut c, NOW, -50.0, 40.0, 0.1, 2.0);
        exchange(&mut c, NOW + 100.0, -50.0, 1.0, 0.1, 1.2);
        exchange(&mut c, NOW + 200.0, -50.0, 2.0, 0.1, 30.0);
        let e = c.estimate().unwrap();
        assert!((e.rtt_ms - 2.2).abs() < 1e-3, "{e:?}");
        assert!((e.offset_ms - -50.0).abs() <= e.rtt_ms / 2.0, "{e:?}");
        assert_eq!(c.exchanges, 3);
    }

    #[test]
    fn only_recent_samples_count() {
        let mut c = PageClock::default();
        exchange(&mut c, NOW, 0.0, 0.1, 0.0, 0.1);
        for k in 1..=SAMPLES {
            exchange(&mut c, NOW + 100.0 * k as f64, 7.0, 5.0, 0.0, 5.0);
        }
        let e = c.estimate().unwrap();
        assert!(
            (e.offset_ms - 7.0).abs() < 1e-3,
            "the old fast sample is gone: {e:?}"
        );
    }

    #[test]
    fn bad_messages_are_refused_and_counted() {
        let mut c = PageClock::default();
        assert_eq!(c.to_operator_ns(NOW), None, "no estimate yet");
        assert!(matches!(
            c.on_request(f64::NAN, NOW, NOW),
            Err(ClockError::BadStamp(_))
        ));
        assert!(matches!(
            c.on_request(-1.0, NOW, NOW),
            Err(ClockError::BadStamp(_))
        ));
        let id = c.on_request(NOW, NOW, NOW).unwrap();
        assert_eq!(
            c.on_request(NOW, NOW + 5.0, NOW + 5.0),
            Err(ClockError::TooFast)
        );
        assert_eq!(c.on_done(id + 7, NOW), Err(ClockError::UnknownId(id + 7)));
        // A reply received before it was asked for, or 10 s later.
        assert!(matches!(
            c.on_done(id, NOW - 1.0),
            Err(ClockError::BadRoundTrip(_))
        ));
        let id = c.on_request(NOW, NOW + 100.0, NOW + 100.0).unwrap();
        assert!(matches!(
            c.on_done(id, NOW + 10_000.0),
            Err(ClockError::BadRoundTrip(_))
        ));
        // Each reply is used once.
        assert!(c.on_done(id, NOW + 1.0).is_err());
        assert_eq!(c.refused, 7);
        assert_eq!(c.estimate(), None);
        // Pending replies are bounded.
        for k in 0..(PENDING as u64 + 4) {
            c.on_request(
                NOW,
                NOW + 1000.0 + 50.0 * k as f64,
                NOW + 1000.0 + 50.0 * k as f64,
            )
            .unwrap();
        }
        assert!(c.pending.len() <= PENDING);
    }
}
