//! The `melfa-rt` thread: a thin shell around the pure [`Streamer`] core.
//!
//! Owns: the UDP sockets (Mxt, F/T), the clock and the waits, the hand-over to [`Shared`]
//! (feedback and event queues, counters, the measured period, the newest send time), the link
//! state, the R3 alarm query after a link loss, and END on the way out.
//!
//! Must never, on the per-cycle path: allocate, await, take a lock, or log. It decides nothing
//! about what to send or when: the core does (reply pacing, deadline fallback, coast, link loss).
//! The one deliberate exception, off the cycle path: when the link is declared lost, streaming
//! has stopped (after the coast), and the thread asks the R3 port (TCP, blocking, with a timeout)
//! for the controller's error text.

use super::super::r3::R3Client;
use super::super::realtime::enter_realtime;
use super::super::rt;
use super::super::stats::DriverCounters;
use super::config::{DriverConfig, DriverError, duration_ns};
use super::cycle::{ReplyOutcome, Streamer};
use super::handle::{DriverEvent, LinkState, Shared};
use std::net::UdpSocket;
use std::os::fd::AsRawFd;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

/// The thread-owned state.
pub(super) struct Rt {
    pub(super) sock: UdpSocket,
    pub(super) ft_sock: Option<UdpSocket>,
    pub(super) cfg: DriverConfig,
    pub(super) shared: Arc<Shared>,
    pub(super) core: Streamer,
    /// Send intervals above this count `long_intervals` (ns).
    pub(super) stall_ns: u64,
    pub(super) last_send_ns: Option<u64>,
    pub(super) rx: [u8; 512],
}

/// What one step of the streaming loop ended with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Step {
    /// Nothing sent (woken by a datagram that made no send due, or by a spurious wake-up).
    Idle,
    /// A MOVE went out.
    Sent,
    /// `link_lost_after` consecutive deadlines passed without a reply.
    LinkLost,
}

impl Rt {
    fn state(&self, s: LinkState) {
        self.shared.state.store(s.code(), Ordering::Release);
    }

    fn send_raw(sock: &UdpSocket, counters: &DriverCounters, bytes: &[u8]) -> bool {
        match sock.send(bytes) {
            Ok(_) => {
                DriverCounters::bump(&counters.sent);
                true
            }
            Err(_) => {
                DriverCounters::bump(&counters.send_errors);
                false
            }
        }
    }

    /// Feed every datagram waiting on the socket to the core; publish the feedback.
    fn drain(&mut self) {
        while let Ok(n) = self.sock.recv(&mut self.rx) {
            let now = rt::mono_now_ns();
            if let ReplyOutcome::Feedback(fb) = self.core.on_reply(&self.rx[..n], now) {
                self.shared.feedback.force_push(fb);
            }
        }
        self.shared
            .cycle_measured_ns
            .store(self.core.cycle_measured_ns(), Ordering::Relaxed);
    }

    /// Wait for a datagram or the core's deadline, whichever comes first (no wait if a send is
    /// already due).
    fn wait(&self) {
        if self.core.send_due() {
            return;
        }
        let now = rt::mono_now_ns();
        let deadline = self.core.deadline_ns();
        if now < deadline {
            let _ = rt::wait_readable(self.sock.as_raw_fd(), deadline - now);
        }
    }

    /// One step of the paced loop: wait, take the replies, run the deadline if it passed, send
    /// the MOVE if one is due.
    fn step(&mut self) -> Step {
        self.wait();
        let stall = self.shared.stall_ns.load(Ordering::Relaxed);
        if stall > 0 {
            // Test hook: as if the thread were preempted inside its cycle.
            self.shared.stall_ns.store(0, Ordering::Relaxed);
            std::thread::sleep(Duration::from_nanos(stall));
        }
        self.drain();
        let now = rt::mono_now_ns();
        let mut out = Step::Idle;
        if !self.core.send_due() && now >= self.core.deadline_ns() {
            let d = self.core.on_deadline(now);
            if d.link_lost {
                out = Step::LinkLost;
            }
        }
        if self.core.send_due() {
            let newest = self.shared.cell.take();
            let now = rt::mono_now_ns();
            let packet = self.core.next_move(newest, now);
            let ok = Self::send_raw(&self.sock, &self.shared.counters, packet);
            self.core.sent(ok, now);
            self.after_send(now);
            self.poll_ft();
            if out == Step::Idle {
                out = Step::Sent;
            }
        }
        out
    }

    /// The send-period statistics and the phase other threads lock to.
    fn after_send(&mut self, t_send: u64) {
        if let Some(prev) = self.last_send_ns {
            let dt = t_send.saturating_sub(prev);
            self.shared
                .period
                .record(dt.abs_diff(duration_ns(self.cfg.cycle)));
            if dt > self.stall_ns {
                DriverCounters::bump(&self.shared.counters.long_intervals);
            }
        }
        self.last_send_ns = Some(t_send);
        self.shared
            .last_send_mono_ns
            .store(t_send, Ordering::Release);
    }

    /// Wait until `deadline_ns` for one valid reply during the handshake.
    fn await_handshake_reply(&mut self, deadline_ns: u64) -> bool {
        let fd = self.sock.as_raw_fd();
        loop {
            let now = rt::mono_now_ns();
            if now >= deadline_ns {
                return false;
            }
            match rt::wait_readable(fd, deadline_ns - now) {
                Ok(true) => {}
                Ok(false) => continue,
                Err(_) => return false,
            }
            while let Ok(n) = self.sock.recv(&mut self.rx) {
                let now = rt::mono_now_ns();
                if let Some(fb) = self.core.on_handshake_reply(&self.rx[..n], now) {
                    self.shared.feedback.force_push(fb);
                    return true;
                }
            }
        }
    }

    /// NULL packets (one per `handshake_timeout`, far longer than a controller cycle) until one
    /// valid reply; the core then seeds the command from its encoder joints and makes the first
    /// MOVE due on that reply.
    pub(super) fn handshake(&mut self) -> Result<(), DriverError> {
        // Discard anything stale.
        while self.sock.recv(&mut self.rx).is_ok() {}
        let timeout_ns = duration_ns(self.cfg.handshake_timeout);
        for _ in 0..self.cfg.handshake_retries {
            let packet = self.core.null_packet();
            Self::send_raw(&self.sock, &self.shared.counters, packet);
            let deadline = rt::mono_now_ns().saturating_add(timeout_ns);
            if self.await_handshake_reply(deadline) {
                // Commands published before this point are stale.
                self.core.forget_commands(self.shared.cell.take());
                self.last_send_ns = None;
                return Ok(());
            }
        }
        Err(DriverError::NoReply {
            robot_addr: self.cfg.robot_addr,
            local_ip: self
                .sock
                .local_addr()
                .map_or(self.cfg.local_addr.ip(), |a| a.ip()),
            attempts: self.cfg.handshake_retries,
            timeout_ms: self.cfg.handshake_timeout.as_millis() as u64,
        })
    }

    /// END at the next paced slot (so it never shares a controller cycle with the last MOVE),
    /// then one short wait so the controller's final reply is not left on a closed port.
    fn send_end(&mut self, paced: bool) {
        let period_ns = self.core.period_ns();
        if paced {
            let give_up = rt::mono_now_ns().saturating_add(2 * period_ns);
            while !self.core.send_due() && rt::mono_now_ns() < give_up {
                self.wait();
                self.drain();
                let now = rt::mono_now_ns();
                if !self.core.send_due() && now >= self.core.deadline_ns() {
                    let _ = self.core.on_deadline(now);
                }
            }
        }
        let packet = self.core.end_packet();
        Self::send_raw(&self.sock, &self.shared.counters, packet);
        let deadline = rt::mono_now_ns().saturating_add(2 * period_ns);
        while rt::mono_now_ns() < deadline {
            let now = rt::mono_now_ns();
            if !matches!(
                rt::wait_readable(self.sock.as_raw_fd(), deadline - now),
                Ok(true)
            ) {
                break;
            }
            if self.sock.recv(&mut self.rx).is_ok() {
                break;
            }
        }
    }

    fn poll_ft(&mut self) {
        let Some(ft) = &self.ft_sock else { return };
        let mut buf = [0u8; 64];
        while let Ok(n) = ft.recv(&mut buf) {
            if n == 24 {
                let w = std::array::from_fn(|i| {
                    f64::from(f32::from_le_bytes([
                        buf[4 * i],
                        buf[4 * i + 1],
                        buf[4 * i + 2],
                        buf[4 * i + 3],
                    ]))
                });
                self.core.set_wrench(w, rt::mono_now_ns());
            }
        }
        let _ = ft.send(b"FT");
    }

    /// Coast the command to rest on the paced schedule (replies still pace it; without them
    /// the deadline fallback does), so the last MOVE the controller may have received is at
    /// rest, never at speed. Bounded by the core's coast bound. Not cut short by a stop request:
    /// the coast is bounded, and a stop mid-ramp would leave the last MOVE at speed.
    fn coast_to_rest(&mut self) {
        self.core.begin_coast();
        let mut sends = 0;
        let bound = self.core.coast_bound_cycles();
        // Each step either sends or waits for the next datagram or deadline; bounded in steps
        // too, so a flood of datagrams cannot keep it here.
        let mut steps = 0u32;
        while !self.core.at_rest() && sends < bound && steps < 64 * bound {
            steps += 1;
            if self.step() != Step::Idle {
                sends += 1;
            }
        }
    }

    /// Off the cycle path: streaming stops (after the coast to rest, if one is still running).
    fn link_lost(&mut self) {
        self.state(LinkState::Lost);
        DriverCounters::bump(&self.shared.counters.link_losses);
        self.shared.events.force_push(DriverEvent::LinkLost {
            missed_cycles: self.core.consecutive_missed(),
        });
        self.coast_to_rest();
        if let Some(addr) = self.cfg.r3_addr {
            let alarm = R3Client::connect(addr, self.cfg.r3_timeout).and_then(|mut c| c.alarm());
            if let Ok(Some(alarm)) = alarm {
                self.shared.events.force_push(DriverEvent::Alarm(alarm));
            }
        }
    }

    fn run_loop(&mut self) {
        loop {
            if self.shared.stop.load(Ordering::Acquire) {
                // Never END at speed (docs/reference/melfa.md §4): the site's controlled stop has
                // normally brought the command to rest; if it could not (it gave up, or the
                // control thread is gone), coast to rest first. After a link loss the coast has
                // already run (`link_lost`); END then too, for a controller that still hears us.
                match LinkState::from_code(self.shared.state.load(Ordering::Acquire)) {
                    LinkState::Streaming => {
                        self.coast_to_rest();
                        self.send_end(true);
                    }
                    LinkState::Lost => self.send_end(false),
                    LinkState::Stopped => {}
                }
                return;
            }
            match LinkState::from_code(self.shared.state.load(Ordering::Acquire)) {
                LinkState::Streaming => {
                    if self.step() == Step::LinkLost {
                        self.link_lost();
                    }
                }
                LinkState::Lost => {
                    if self.shared.reconnect.swap(false, Ordering::AcqRel) {
                        match self.handshake() {
                            Ok(()) => {
                                self.state(LinkState::Streaming);
                                self.shared.events.force_push(DriverEvent::LinkRestored);
                            }
                            Err(_) => {
                                self.shared.events.force_push(DriverEvent::ReconnectFailed {
                                    attempts: self.cfg.handshake_retries,
                                });
                            }
                        }
                    } else {
                        std::thread::sleep(Duration::from_nanos(duration_ns(self.cfg.cycle)));
                    }
                }
                LinkState::Stopped => return,
            }
        }
    }

    pub(super) fn run(mut self) {
        if let Err(e) = rt::set_timer_slack_ns(1_000) {
            tracing::warn!("melfa-rt: could not reduce timer slack: {e}");
        }
        let _ = enter_realtime("melfa-rt", self.cfg.realtime, self.cfg.rt_priority);
        let result = catch_unwind(AssertUnwindSafe(|| self.run_loop()));
        if result.is_err() {
            // Last word to the controller before the thread dies.
            self.send_end(false);
        }
        self.state(LinkState::Stopped);
    }
}
