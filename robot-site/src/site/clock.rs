//! Per-operator clock sync (DESIGN §3, §6.2): NTP-style exchanges with the operator's clock
//! queryable; the minimum-RTT sample of a sliding window gives the offset, and the one-way
//! latency of each command is judged on the site clock with it. Pure; no clock reads, no I/O.

use teleop_protocol::time::ClockExchange;

/// Exchanges kept; at 4 Hz this is the last 4 s.
pub const WINDOW: usize = 16;

/// A clock-offset estimator for one operator.
#[derive(Debug, Clone, Default)]
pub struct ClockSync {
    samples: [Option<ClockExchange>; WINDOW],
    next: usize,
}

/// The current estimate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ClockEstimate {
    /// Operator clock minus site clock, ns.
    pub offset_ns: i64,
    /// Round trip of the best sample, ns.
    pub rtt_ns: i64,
}

impl ClockSync {
    /// An empty estimator.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds one exchange (site wall-clock ns before/after, operator ns in the reply).
    pub fn add(&mut self, x: ClockExchange) {
        if x.t2_site_ns < x.t0_site_ns {
            return; // the site clock stepped backwards during the exchange: useless sample
        }
        self.samples[self.next] = Some(x);
        self.next = (self.next + 1) % WINDOW;
    }

    /// Forgets everything (operator restarted or changed).
    pub fn clear(&mut self) {
        *self = Self::default();
    }

    /// The minimum-RTT sample's offset, or `None` before the first exchange.
    pub fn estimate(&self) -> Option<ClockEstimate> {
        self.samples
            .iter()
            .flatten()
            .min_by_key(|x| x.rtt_ns())
            .map(|x| ClockEstimate {
                offset_ns: x.offset_ns(),
                rtt_ns: x.rtt_ns(),
            })
    }

    /// One-way latency (ns) of a message stamped `sent_remote_ns` on the operator clock and
    /// received at `recv_site_ns` on the site clock; `None` without an estimate.
    pub fn latency_ns(&self, sent_remote_ns: u64, recv_site_ns: u64) -> Option<i64> {
        let e = self.estimate()?;
        let sent_site = sent_remote_ns as i128 - e.offset_ns as i128;
        Some((recv_site_ns as i128 - sent_site) as i64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn min_rtt_sample_wins() {
        let mut c = ClockSync::new();
        assert!(c.estimate().is_none());
        // Operator clock is 2 s ahead. A congested exchange (asymmetric, 80 ms out, 0 back)
        // would bias the offset by 40 ms; the clean 10 ms exchange must win.
        c.add(ClockExchange {
            t0_site_ns: 1000 * MS,
            t1_remote_ns: 3080 * MS,
            t2_site_ns: 1080 * MS,
        });
        c.add(ClockExchange {
            t0_site_ns: 2000 * MS,
            t1_remote_ns: 4005 * MS,
            t2_site_ns: 2010 * MS,
        });
        let e = c.estimate().unwrap();
        assert_eq!(e.rtt_ns, 10 * MS as i64);
        assert_eq!(e.offset_ns, 2000 * MS as i64);
        // A command sent at operator 5000 ms (= site 3000 ms) received at site 3025 ms.
        assert_eq!(c.latency_ns(5000 * MS, 3025 * MS), Some(25 * MS as i64));
    }

    #[test]
    fn window_slides() {
        let mut c = ClockSync::new();
        c.add(ClockExchange {
            t0_site_ns: 0,
            t1_remote_ns: 1,
            t2_site_ns: 2,
        });
        for i in 0..WINDOW as u64 {
            let t0 = (i + 1) * 1000 * MS;
            c.add(ClockExchange {
                t0_site_ns: t0,
                t1_remote_ns: t0 + 5 * MS,
                t2_site_ns: t0 + 10 * MS,
            });
        }
        assert_eq!(
            c.estimate().unwrap().rtt_ns,
            10 * MS as i64,
            "old best slid out"
        );
    }

    #[test]
    fn backwards_exchange_ignored() {
        let mut c = ClockSync::new();
        c.add(ClockExchange {
            t0_site_ns: 10,
            t1_remote_ns: 5,
            t2_site_ns: 5,
        });
        assert!(c.estimate().is_none());
    }
}
