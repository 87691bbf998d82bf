//! The handle the site holds, and the lock-free state it shares with the driver thread.
//!
//! Owns: [`CommandCell`] (newest-wins set-point in), [`DriverEvent`], [`LinkState`], the
//! [`Shared`] atomics and queues, and [`DriverHandle`]. Must never: block the driver thread
//! (every hand-over is an atomic or a bounded newest-wins queue).

use super::super::Alarm;
use super::super::r3::R3Client;
use super::super::stats::{CounterSnapshot, DriverCounters, Histogram, HistogramSummary};
use super::config::{DriverConfig, DriverError, duration_ns};
use super::cycle::{Feedback, JointCommand};
use crossbeam_queue::ArrayQueue;
use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU8, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

/// Latest-value cell for commands: lock-free, newest wins (capacity 1 + `force_push`).
#[derive(Debug)]
pub struct CommandCell {
    slot: ArrayQueue<JointCommand>,
}

impl Default for CommandCell {
    fn default() -> Self {
        CommandCell {
            slot: ArrayQueue::new(1),
        }
    }
}

impl CommandCell {
    /// Replace the pending command (never blocks).
    pub fn publish(&self, cmd: JointCommand) {
        self.slot.force_push(cmd);
    }

    pub(super) fn take(&self) -> Option<JointCommand> {
        self.slot.pop()
    }
}

/// Something the site must react to.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum DriverEvent {
    /// `missed_cycles` consecutive cycles without a reply: streaming stopped.
    LinkLost {
        /// Consecutive misses when declared lost.
        missed_cycles: u32,
    },
    /// The controller reported an error (read over R3 after a link loss).
    Alarm(Alarm),
    /// A reconnect handshake succeeded; streaming resumed, holding at the encoder position.
    LinkRestored,
    /// A reconnect handshake got no reply.
    ReconnectFailed {
        /// NULL packets sent.
        attempts: u32,
    },
}

/// Link state of the driver thread.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinkState {
    /// MOVE packets every cycle.
    Streaming,
    /// No replies: waiting for [`DriverHandle::reconnect`].
    Lost,
    /// The thread has ended (END sent when possible).
    Stopped,
}

impl LinkState {
    pub(super) fn code(self) -> u8 {
        match self {
            LinkState::Streaming => 0,
            LinkState::Lost => 1,
            LinkState::Stopped => 2,
        }
    }

    pub(super) fn from_code(c: u8) -> Self {
        match c {
            0 => LinkState::Streaming,
            1 => LinkState::Lost,
            _ => LinkState::Stopped,
        }
    }
}

#[derive(Debug)]
pub(super) struct Shared {
    pub(super) cell: CommandCell,
    pub(super) feedback: ArrayQueue<Feedback>,
    pub(super) events: ArrayQueue<DriverEvent>,
    pub(super) counters: Arc<DriverCounters>,
    /// |send-to-send interval − cycle| (ns).
    pub(super) period: Histogram,
    pub(super) state: AtomicU8,
    pub(super) stop: AtomicBool,
    pub(super) reconnect: AtomicBool,
    /// Test hook: sleep this long once, inside the next cycle.
    pub(super) stall_ns: AtomicU64,
    /// CLOCK_MONOTONIC of the newest MOVE sent (0 before the first): the phase other threads
    /// lock to, so their set-point is ready well before the next send.
    pub(super) last_send_mono_ns: AtomicU64,
    /// The controller's cycle measured from its reply times, ns (0 = not known yet). Written by
    /// the driver thread, read by the site (status, `check`): docs/CONTRACT.md §6.4.
    pub(super) cycle_measured_ns: AtomicU64,
    /// The 2 % mismatch warning was logged (once, by the reader, off the cycle path).
    pub(super) cycle_warned: AtomicBool,
}

/// Handle to the running driver thread. Dropping it stops the thread (END is sent).
#[derive(Debug)]
pub struct DriverHandle {
    pub(super) shared: Arc<Shared>,
    pub(super) thread: Option<JoinHandle<()>>,
    pub(super) cfg: DriverConfig,
    pub(super) initial_q_rad: [f64; 6],
    pub(super) local_addr: SocketAddr,
}

impl DriverHandle {
    /// Publish a new set-point (lock-free, newest wins).
    pub fn set_command(&self, cmd: JointCommand) {
        self.shared.cell.publish(cmd);
    }

    /// The command cell itself (to hand to a producer).
    pub fn command_cell(&self) -> &CommandCell {
        &self.shared.cell
    }

    /// Oldest queued feedback sample.
    pub fn pop_feedback(&self) -> Option<Feedback> {
        self.shared.feedback.pop()
    }

    /// Drain the feedback queue and return the newest sample.
    pub fn latest_feedback(&self) -> Option<Feedback> {
        let mut last = None;
        while let Some(f) = self.shared.feedback.pop() {
            last = Some(f);
        }
        last
    }

    /// Oldest queued event.
    pub fn pop_event(&self) -> Option<DriverEvent> {
        self.shared.events.pop()
    }

    /// Counter snapshot.
    pub fn counters(&self) -> CounterSnapshot {
        self.shared.counters.snapshot()
    }

    /// |send interval − cycle| statistics (p50 / p99 / max, ns).
    pub fn period_stats(&self) -> HistogramSummary {
        self.shared.period.summary()
    }

    /// Send intervals that deviated from the cycle by at least `threshold_ns` (at histogram
    /// resolution), e.g. 1.5 ms to count intervals above 5 ms at a 3.5 ms cycle.
    pub fn period_deviations_at_least_ns(&self, threshold_ns: u64) -> u64 {
        self.shared.period.count_at_least_ns(threshold_ns)
    }

    /// Forget the send-period statistics (e.g. after warm-up).
    pub fn clear_period_stats(&self) {
        self.shared.period.clear();
    }

    /// The controller's real cycle, ms, as measured from its reply times; `None` until enough
    /// replies were seen (docs/CONTRACT.md §6.4: compare with the configured `cycle_ms`, warn past
    /// 2 %).
    pub fn cycle_ms_measured(&self) -> Option<f64> {
        let ns = self.shared.cycle_measured_ns.load(Ordering::Relaxed);
        if ns == 0 {
            return None;
        }
        let cfg_ns = duration_ns(self.cfg.cycle);
        if cycle_mismatch(ns, cfg_ns) && !self.shared.cycle_warned.swap(true, Ordering::Relaxed) {
            // Once, on the reader's thread: never on the driver's cycle path.
            tracing::warn!(
                "the controller's measured cycle is {:.4} ms, the configured cycle_ms is {:.4} ms \
                 (more than 2 % apart): set cycle_ms to the controller's period",
                ns as f64 * 1e-6,
                cfg_ns as f64 * 1e-6
            );
        }
        Some(ns as f64 * 1e-6)
    }

    /// The measured controller cycle differs from the configured one by more than 2 %
    /// (docs/CONTRACT.md §6.4); `false` while unknown.
    pub fn cycle_mismatch(&self) -> bool {
        match self.shared.cycle_measured_ns.load(Ordering::Relaxed) {
            0 => false,
            ns => cycle_mismatch(ns, duration_ns(self.cfg.cycle)),
        }
    }

    /// Current link state.
    pub fn link_state(&self) -> LinkState {
        LinkState::from_code(self.shared.state.load(Ordering::Acquire))
    }

    /// CLOCK_MONOTONIC (ns, [`super::mono_now_ns`]) of the newest MOVE sent; 0 before the first.
    pub fn last_send_mono_ns(&self) -> u64 {
        self.shared.last_send_mono_ns.load(Ordering::Acquire)
    }

    /// Encoder joints from the start-up handshake (rad).
    pub fn initial_q_rad(&self) -> [f64; 6] {
        self.initial_q_rad
    }

    /// The local address (the IP the controller program must `Open "ENET:…"`).
    pub fn local_addr(&self) -> SocketAddr {
        self.local_addr
    }

    /// The configuration in use.
    pub fn config(&self) -> &DriverConfig {
        &self.cfg
    }

    /// After a link loss: repeat the NULL handshake on the driver thread. The result arrives as
    /// [`DriverEvent::LinkRestored`] or [`DriverEvent::ReconnectFailed`]. On success the driver
    /// holds the encoder position until a command with a higher `seq` is published.
    pub fn reconnect(&self) {
        self.shared.reconnect.store(true, Ordering::Release);
    }

    /// Reset the controller's alarm and restart its program over R3 (blocking, on the caller's
    /// thread). Call [`DriverHandle::reconnect`] afterwards.
    pub fn reset_controller(&self) -> Result<(), DriverError> {
        let addr = self.cfg.r3_addr.ok_or(DriverError::NoR3)?;
        let mut c = R3Client::connect(addr, self.cfg.r3_timeout)?;
        c.reset_and_run(&self.cfg.program_name)?;
        Ok(())
    }

    /// Fault injection for tests: the driver thread sleeps `stall` once, inside its next cycle
    /// (as if preempted).
    pub fn inject_stall(&self, stall: Duration) {
        self.shared
            .stall_ns
            .store(duration_ns(stall).max(1), Ordering::Relaxed);
    }

    /// Send END (when streaming) and join the thread.
    pub fn shutdown(mut self) -> Result<(), DriverError> {
        self.stop_and_join()
    }

    fn stop_and_join(&mut self) -> Result<(), DriverError> {
        self.shared.stop.store(true, Ordering::Release);
        match self.thread.take() {
            Some(t) => t.join().map_err(|_| DriverError::Panicked),
            None => Ok(()),
        }
    }
}

impl Drop for DriverHandle {
    fn drop(&mut self) {
        let _ = self.stop_and_join();
    }
}

/// `measured_ns` and `configured_ns` differ by more than 2 % of the configured cycle.
pub(super) fn cycle_mismatch(measured_ns: u64, configured_ns: u64) -> bool {
    measured_ns.abs_diff(configured_ns) * 50 > configured_ns
}
