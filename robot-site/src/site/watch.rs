//! The control thread's link watch (docs/CONTRACT.md §6.2): the lease-expiry hold, the
//! latency hold and the latency speed scale, decided every cycle from the values the Zenoh side
//! writes into `ControlShared` atomics (lease deadline, command-latency p95, link one-way
//! latency). Nothing here can be stalled by a publisher.
//!
//! Owns: [`decide`], the pure map from those values to a hold reason and a speed scale. The
//! reason is given in every state: engaged, the pipeline holds; otherwise `Pipeline::hold` only
//! forbids an epoch to engage in that cycle (a new epoch must not engage for one cycle into a
//! gone lease or a 500 ms link).
//! Must never: read a clock (`now_ns` is passed in), allocate, lock or log.

use crate::pipeline::latency::{LatencyAction, MIN_SCALE, speed_scale};
use crate::pipeline::supervisor::HoldReason;

/// What the watch calls for this cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkDecision {
    /// Hold now, and why.
    pub hold: Option<HoldReason>,
    /// The latency speed scale for this cycle's step, in [`MIN_SCALE`]..=1.
    pub speed_scale: f64,
}

/// The decision at `now_ns` (site monotonic):
/// - no lease (`lease_deadline_ns` `None`: released, revoked, expired) or its deadline reached
///   → hold, `lease_lost`;
/// - the command-latency p95 (or, without one, the link's latency) above 500 ms → hold,
///   `latency_high`;
/// - the scale is `speed_scale(p95)`; without a p95 (no judged command in the last second) the
///   link's one-way latency from the clock exchange stands in; without either, the minimum.
pub fn decide(
    now_ns: u64,
    lease_deadline_ns: Option<u64>,
    latency_p95_ns: Option<u64>,
    link_one_way_ns: Option<u64>,
) -> LinkDecision {
    let latency_s = latency_p95_ns
        .or(link_one_way_ns)
        .map(|ns| ns as f64 * 1e-9);
    let action = speed_scale(latency_s);
    let lease_gone = lease_deadline_ns.is_none_or(|d| d <= now_ns);
    let hold = if lease_gone {
        Some(HoldReason::LeaseLost)
    } else if action == LatencyAction::Hold {
        Some(HoldReason::LatencyHigh)
    } else {
        None
    };
    let speed_scale = match action {
        LatencyAction::Scale(s) => s,
        LatencyAction::Hold => MIN_SCALE,
    };
    LinkDecision { hold, speed_scale }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    #[test]
    fn lease_deadline_reached_while_engaged_holds() {
        let d = |now_ms, deadline_ms: Option<u64>| {
            decide(
                now_ms * MS,
                deadline_ms.map(|x| x * MS),
                Some(10 * MS),
                None,
            )
            .hold
        };
        assert_eq!(d(999, Some(1000)), None);
        assert_eq!(d(1000, Some(1000)), Some(HoldReason::LeaseLost));
        assert_eq!(d(5, None), Some(HoldReason::LeaseLost), "released");
    }

    #[test]
    fn latency_p95_above_500_ms_holds() {
        let d = |p95_ms: u64| decide(0, Some(1000 * MS), Some(p95_ms * MS), None);
        assert_eq!(d(500).hold, None);
        assert_eq!(d(501).hold, Some(HoldReason::LatencyHigh));
        assert_eq!(d(501).speed_scale, MIN_SCALE);
        // The lease reason wins when both apply.
        let both = decide(2000 * MS, Some(1000 * MS), Some(900 * MS), None);
        assert_eq!(both.hold, Some(HoldReason::LeaseLost));
    }

    #[test]
    fn scale_follows_the_p95_then_the_link_then_the_minimum() {
        let s = |p95: Option<u64>, link: Option<u64>| {
            decide(0, Some(MS), p95.map(|x| x * MS), link.map(|x| x * MS)).speed_scale
        };
        assert_eq!(s(Some(40), Some(250)), 1.0, "p95 first");
        assert!((s(Some(175), None) - 0.625).abs() < 1e-12);
        assert_eq!(s(Some(400), Some(10)), MIN_SCALE);
        assert!((s(None, Some(175)) - 0.625).abs() < 1e-12, "link stands in");
        assert_eq!(s(None, None), MIN_SCALE);
        // Standing in, the link holds too when it alone is above 500 ms.
        assert_eq!(
            decide(0, Some(MS), None, Some(700 * MS)).hold,
            Some(HoldReason::LatencyHigh)
        );
    }
}
