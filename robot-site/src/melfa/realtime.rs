//! Real-time scheduling for the threads that keep the controller's cycle (the driver's `melfa-rt`
//! and the simulator's cycle thread): the policy, and one call that applies it to the calling
//! thread (docs/CONTRACT.md §6.4).
//!
//! Owns: the decision what a refusal means. Must never fail a thread for a refusal under
//! [`RtPolicy::Auto`] (it warns once per thread and carries on with normal scheduling), and never
//! call the OS itself (that is `rt.rs`, the only `unsafe` code).

use std::io;

use serde::{Deserialize, Serialize};

use super::rt;

/// Whether a cycle-keeping thread asks for SCHED_FIFO + mlockall.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RtPolicy {
    /// Ask; when refused (no root, no `RLIMIT_RTPRIO`), warn one line and run normally.
    Auto,
    /// Ask; a refusal is reported as an error in the outcome (the caller decides; the driver
    /// warns, `check` fails).
    On,
    /// Do not ask (tests, a shared development machine).
    #[default]
    Off,
}

impl RtPolicy {
    /// The policy's name as written in a config file.
    pub fn as_str(self) -> &'static str {
        match self {
            RtPolicy::Auto => "auto",
            RtPolicy::On => "on",
            RtPolicy::Off => "off",
        }
    }
}

/// What [`enter_realtime`] obtained.
#[derive(Debug)]
pub struct RtOutcome {
    /// SCHED_FIFO was set (false under `Off`, or when refused).
    pub fifo: bool,
    /// Memory is locked (false under `Off`, or when refused).
    pub locked: bool,
    /// The first refusal, when the policy asked and the OS said no.
    pub refused: Option<io::Error>,
}

/// Apply `policy` to the calling thread (named `thread` in the one-line warning): SCHED_FIFO at
/// `priority` (1–99), then mlockall. Never panics; a refusal under `Auto` or `On` is logged as one
/// warning line and returned in [`RtOutcome::refused`].
pub fn enter_realtime(thread: &str, policy: RtPolicy, priority: i32) -> RtOutcome {
    let mut out = RtOutcome {
        fifo: false,
        locked: false,
        refused: None,
    };
    if policy == RtPolicy::Off {
        return out;
    }
    match rt::set_fifo(priority) {
        Ok(()) => out.fifo = true,
        Err(e) => {
            tracing::warn!(
                "{thread}: SCHED_FIFO priority {priority} refused ({e}); normal scheduling \
                 (run as root, or grant CAP_SYS_NICE / an rtprio limit; realtime = \"off\" \
                 silences this)"
            );
            out.refused = Some(e);
        }
    }
    match rt::lock_memory() {
        Ok(()) => out.locked = true,
        Err(e) => {
            if out.refused.is_none() {
                tracing::warn!("{thread}: mlockall refused ({e}); page faults may add jitter");
                out.refused = Some(e);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn off_asks_nothing() {
        let o = enter_realtime("test", RtPolicy::Off, 10);
        assert!(!o.fifo && !o.locked && o.refused.is_none());
    }

    #[test]
    fn policies_round_trip_through_their_config_names() {
        for p in [RtPolicy::Auto, RtPolicy::On, RtPolicy::Off] {
            let v: RtPolicy = serde_json::from_value(serde_json::json!(p.as_str())).unwrap();
            assert_eq!(v, p);
        }
    }
}
