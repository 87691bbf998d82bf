//! The ledger check: does the latency ledger's sum match the hand-to-motion delay
//! measured without it?
//!
//! The ledger (`site::ledger`) places each command's VR sample on the site clock through the
//! clock exchange and follows it to the MOVE whose set-point reached its target and the encoder
//! reading that reached that set-point. The delay it is checked against is measured from the
//! run's ground truth instead: the synthetic operator's clock is a known constant ahead of the
//! site's ([`super::world::OP_CLOCK_AHEAD_NS`]), so a command's `t_ns` gives its sample's true
//! site time with no estimate involved; every accepted target placed at that time is the hand's
//! path on the site clock, and its best-fit lag against the measured tool path (the metrics' own
//! lag search, `filtering.md §4.2`) is the hand-to-motion delay: network, queueing, the
//! filter and the servo, whatever they are.
//!
//! Owns: the per-run collection ([`LedgerProbe`]) and its summary ([`LedgerCheck`]).
//! Must never: change what the run does (it only drains queues the run leaves to the async side:
//! the finished ledger entries and the spent commands).

use crate::metrics::report::{LAG_STEP_S, MAX_LAG_S, PoseSample, Series};
use crate::metrics::signal;
use crate::site::control::{ControlShared, WallClock};
/// Collects one run's ledger entries and hand path (pass it to the run loop).
#[derive(Debug, Default)]
pub struct LedgerProbe {
    /// `(t_s, position m)` of each accepted target at its sample's true site time.
    hand: Vec<(f64, [f64; 3])>,
    /// Finished ledger entries: the sample's time (s since the start, site wall clock), the
    /// whole and each stage, ms.
    entries: Vec<Entry>,
    accepted: u64,
}

/// The ledger against the measured hand-to-motion delay, one run.
#[derive(Debug, Clone, PartialEq)]
pub struct LedgerCheck {
    /// Ledger entries with a motion (every stage present).
    pub n: usize,
    /// Mean of their whole (sample → motion), ms.
    pub whole_mean_ms: f64,
    /// Mean of each stage of [`crate::site::ledger::STAGES`] over the same entries, ms.
    pub stage_mean_ms: [f64; 7],
    /// The whole weighted by the hand's speed² at the entry's sample, ms: what the best-fit
    /// lag measures (to first order the least-squares lag of a path delayed by `d(t)` is
    /// `Σ v²·d / Σ v²`: still periods do not count, fast ones count most).
    pub whole_weighted_ms: f64,
    /// Each stage weighted the same way, ms (they sum to [`Self::whole_weighted_ms`]).
    pub stage_weighted_ms: [f64; 7],
    /// Best-fit lag of the measured tool path behind the hand path, ms.
    pub hand_to_motion_ms: Option<f64>,
}

impl LedgerProbe {
    /// After the cycle at `t_s` (s since the run's start `t0_mono_ns`): the ledger's finished
    /// entries, and the target if the cycle accepted a command (`accepted` counter moved).
    pub(crate) fn after_step(
        &mut self,
        shared: &ControlShared,
        clock: &WallClock,
        t0_mono_ns: u64,
        accepted: u64,
        target: Option<&nalgebra::Isometry3<f64>>,
    ) {
        let t0_wall = clock.wall_ns(t0_mono_ns) as f64;
        while let Some(e) = shared.ledger.pop() {
            let ms = |ns: i64| ns as f64 * 1e-6;
            self.entries.push((
                (e.sample_ns as f64 - t0_wall) * 1e-9,
                ms(e.whole_ns),
                e.stages_ns.map(|s| s.map(ms)),
            ));
        }
        // The newest command the cycle took (the spent queue holds what it was offered).
        let mut newest: Option<(u64, u64)> = None;
        while let Some(inb) = shared.spent.pop() {
            if newest.is_none_or(|(seq, _)| inb.cmd.seq > seq) {
                newest = Some((inb.cmd.seq, inb.cmd.t_ns));
            }
        }
        let took = accepted > self.accepted;
        self.accepted = accepted;
        if let (true, Some((_, t_ns)), Some(t)) = (took, newest, target) {
            let sample_wall = t_ns.saturating_sub(super::world::OP_CLOCK_AHEAD_NS);
            let t_s = (sample_wall as f64 - t0_wall) * 1e-9;
            if self.hand.last().is_none_or(|h| t_s > h.0) {
                let p = t.translation.vector;
                self.hand.push((t_s, [p.x, p.y, p.z]));
            }
        }
    }

    /// The summary against the run's measured tool path.
    pub fn finish(self, series: &Series) -> LedgerCheck {
        let (th, ph): (Vec<f64>, Vec<[f64; 3]>) = self.hand.iter().copied().unzip();
        let full: Vec<&Entry> = self
            .entries
            .iter()
            .filter(|e| e.2.iter().all(Option::is_some))
            .collect();
        // The hand's speed² at each entry's sample (central difference over ±50 ms).
        let weights: Vec<f64> = if th.len() < 2 {
            vec![0.0; full.len()]
        } else {
            let h = 0.05;
            let before: Vec<f64> = full.iter().map(|e| e.0 - h).collect();
            let after: Vec<f64> = full.iter().map(|e| e.0 + h).collect();
            let (pb, pa) = (
                signal::interp_vec3(&th, &ph, &before),
                signal::interp_vec3(&th, &ph, &after),
            );
            pb.iter()
                .zip(&pa)
                .map(|(b, a)| {
                    let v: f64 = (0..3).map(|i| ((a[i] - b[i]) / (2.0 * h)).powi(2)).sum();
                    v
                })
                .collect()
        };
        let n = full.len();
        let mean = |f: &dyn Fn(&Entry) -> f64| {
            if n == 0 {
                f64::NAN
            } else {
                full.iter().map(|e| f(e)).sum::<f64>() / n as f64
            }
        };
        let w_sum: f64 = weights.iter().sum();
        let stage_mean_ms: [f64; 7] =
            std::array::from_fn(|i| mean(&|e: &Entry| e.2[i].unwrap_or(0.0)));
        let stage_weighted_ms: [f64; 7] = std::array::from_fn(|i| {
            full.iter()
                .zip(&weights)
                .map(|(e, w)| w * e.2[i].unwrap_or(0.0))
                .sum::<f64>()
                / w_sum
        });
        let (tm, pm): (Vec<f64>, Vec<[f64; 3]>) = series
            .measured
            .iter()
            .map(|s: &PoseSample| (s.t_s, s.p_m))
            .unzip();
        let hand_to_motion_ms = match (th.first(), th.last()) {
            (Some(&a), Some(&b)) if b > a => {
                let grid = signal::uniform_grid(a, b, 100.0);
                signal::lag_search(&th, &ph, &tm, &pm, &grid, MAX_LAG_S, LAG_STEP_S)
                    .map(|f| f.lag_s * 1e3)
            }
            _ => None,
        };
        LedgerCheck {
            n,
            whole_mean_ms: mean(&|e: &Entry| e.1),
            whole_weighted_ms: stage_weighted_ms.iter().sum(),
            stage_mean_ms,
            stage_weighted_ms,
            hand_to_motion_ms,
        }
    }
}

/// A finished ledger entry: sample time (s), whole and stages (ms).
type Entry = (f64, f64, [Option<f64>; 7]);

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)] // tests: a panic is a failure report

    use teleop_operator::tasks::TaskName;
    use teleop_protocol::messages::FilterKind;

    use super::super::{Profile, RunSpec, Variant, run_ledger_check};
    use crate::pipeline::ContactConfig;
    use crate::site::ledger::STAGES;

    /// Over the WAN profile (50 ± 20 ms one way), the ledger's whole (weighted by the hand's
    /// speed², as the best-fit lag weighs it) matches the hand-to-motion delay measured from the
    /// run's ground truth within 10 %, on average over the eight tasks (simulated time: the runs
    /// are deterministic, no wall clock is involved). Without the `filter` stage the ledger
    /// ended at the servo's answer to the first set-point after each command.
    #[test]
    fn over_wan_the_ledger_sums_to_the_hand_to_motion_delay() {
        let (mut whole, mut delay) = (0.0, 0.0);
        for task in TaskName::ALL {
            let spec = RunSpec {
                task,
                seed: 0,
                variant: Variant::new(FilterKind::Smooth, true),
                max_s: Some(30.0),
                latency_ns: 0,
                contact: ContactConfig::default(),
                fixtures: false,
            };
            let (m, c) = run_ledger_check(&spec, Profile::Wan).unwrap();
            let d = c.hand_to_motion_ms.unwrap();
            let stages: Vec<String> = STAGES
                .iter()
                .zip(c.stage_weighted_ms)
                .map(|(n, v)| format!("{n} {v:.1}"))
                .collect();
            eprintln!(
                "{:<26} ledger {:6.1} ms weighted, {:6.1} ms mean ({} entries; weighted: {}), \
                 hand → motion {d:6.1} ms, faults {}",
                task.as_str(),
                c.whole_weighted_ms,
                c.whole_mean_ms,
                c.n,
                stages.join(", "),
                m.faults
            );
            assert!(c.n > 100, "{task:?}: {} entries", c.n);
            assert_eq!(m.faults, 0);
            whole += c.whole_weighted_ms;
            delay += d;
        }
        let n = TaskName::ALL.len() as f64;
        let (whole, delay) = (whole / n, delay / n);
        eprintln!("mean: ledger {whole:.1} ms, hand → motion {delay:.1} ms");
        assert!(
            (whole - delay).abs() <= 0.1 * delay,
            "ledger {whole:.1} ms vs hand → motion {delay:.1} ms"
        );
    }
}
