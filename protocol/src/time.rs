//! Time helpers: nanoseconds since the Unix epoch, conversions, and NTP-style clock offset
//! estimation from one request/reply exchange (docs/CONTRACT.md §3, §6.2).
//!
//! Reading the system clock is the only side effect here; timeouts elsewhere use the monotonic
//! clock, never these stamps.

use std::time::{SystemTime, UNIX_EPOCH};

/// Now, ns since the Unix epoch, on this machine's wall clock (0 if the clock is before 1970).
pub fn unix_now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

/// ns → s.
pub fn ns_to_s(ns: i64) -> f64 {
    ns as f64 * 1e-9
}

/// ns → ms.
pub fn ns_to_ms(ns: i64) -> f64 {
    ns as f64 * 1e-6
}

/// s → ns, saturating.
pub fn s_to_ns(s: f64) -> i64 {
    (s * 1e9).round() as i64
}

/// One clock-sync exchange, all stamps in ns since the Unix epoch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ClockExchange {
    /// Site clock when the query was sent.
    pub t0_site_ns: u64,
    /// Remote clock when it answered.
    pub t1_remote_ns: u64,
    /// Site clock when the reply arrived.
    pub t2_site_ns: u64,
}

impl ClockExchange {
    /// Round-trip time, ns (never negative).
    pub fn rtt_ns(&self) -> i64 {
        (self.t2_site_ns as i64 - self.t0_site_ns as i64).max(0)
    }

    /// Offset `remote − site`, ns, assuming a symmetric path: `t1 − (t0 + t2)/2`.
    pub fn offset_ns(&self) -> i64 {
        let mid = (self.t0_site_ns as i128 + self.t2_site_ns as i128) / 2;
        (self.t1_remote_ns as i128 - mid) as i64
    }

    /// A remote stamp expressed on the site clock, using this exchange's offset.
    pub fn to_site_ns(&self, remote_ns: u64) -> i64 {
        remote_ns as i64 - self.offset_ns()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn offset_and_rtt_symmetric_path() {
        // Remote clock 5 s ahead, 10 ms each way.
        let x = ClockExchange {
            t0_site_ns: 1_000_000_000,
            t1_remote_ns: 6_010_000_000,
            t2_site_ns: 1_020_000_000,
        };
        assert_eq!(x.rtt_ns(), 20_000_000);
        assert_eq!(x.offset_ns(), 5_000_000_000);
        assert_eq!(x.to_site_ns(6_010_000_000), 1_010_000_000);
    }

    #[test]
    fn conversions() {
        assert_eq!(s_to_ns(0.15), 150_000_000);
        assert!((ns_to_ms(2_500_000) - 2.5).abs() < 1e-12);
        assert!(unix_now_ns() > 1_700_000_000_000_000_000);
    }
}
