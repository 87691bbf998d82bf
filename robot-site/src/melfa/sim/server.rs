//! The simulator's network face: a thin server around one shared [`SimCore`] that keeps its
//! own controller clock.
//!
//! Owns four named threads:
//! - `melfa-sim-udp`: the Mxt port. It only receives: a datagram from the allowed PC IP is
//!   handed to [`SimCore::receive`] (the newest waits for the next cycle) and its sender is
//!   remembered as the reply address. No I/O under the lock, no model logic.
//! - `melfa-sim-cycle`: the controller's clock. It runs [`SimCore::cycle`] on absolute
//!   CLOCK_MONOTONIC deadlines of period `sim.cycle × (1 + drift_ppm·1e-6)`, and sends the
//!   cycle's reply (through the network faults) to the sender of the datagram it consumed. It
//!   asks for SCHED_FIFO + mlockall per [`SimServerConfig::realtime`]. A real controller's cycle
//!   is hardware-timed and never late; this thread can be. Woken a period or more late, it runs
//!   one cycle (counted `late_cycles`) and re-anchors its clock, the cycles it overslept counted
//!   `skipped_cycles`: the host's lateness stretches one cycle. Catching up instead would run
//!   back-to-back cycles that no PC could have sent a packet for — held cycles the simulator
//!   made itself (at speed, an acceleration alarm).
//! - `melfa-sim-r3`: the R3 TCP text port, one client at a time ([`r3_respond`]).
//! - `melfa-sim-ft`: the F/T monitor port.
//!
//! Must never send an Mxt datagram that was not asked for, send outside a controller cycle
//! (delayed replies excepted: that is the injected network), or hold the core's lock across I/O.
//!
//! Phase: a real controller's cycle phase relative to the PC's sends is arbitrary. A PC that
//! sends on its own timer (today's driver anchors it to the handshake reply, which a strict
//! controller sends at its cycle) would otherwise stream right at the cycle boundary, where
//! scheduling jitter alone makes held + overwritten pairs. With
//! [`SimServerConfig::align_stream_phase`] (off by default since the driver is reply-paced; a
//! simulator accommodation for a timer-paced PC such as the driver's `Pacing::Timer`) the clock is re-anchored so that the first MOVE of a stream lands mid-cycle:
//! the first MOVE after the program started, after a held cycle, or the one that overwrote
//! another (the PC's timer slipped or re-timed); that one cycle lasts up to 1.5 periods. The
//! held or overwritten cycle itself is counted as always. Turn it off for an arbitrary, fixed
//! phase (a real controller) — and for a drift benchmark: re-centring after every slip halves
//! the phase walk between two slips, so it doubles their rate against a fixed phase. Either way
//! the semantics per cycle are the strict ones.
//!
//! F/T monitor: any datagram to the monitor port is answered with 24 bytes, six little-endian
//! f32 `[fx, fy, fz, tx, ty, tz]` (N, N·m, tool frame). This mirrors the FORCE structure of the
//! controller's real-time monitor function (melfa.md §2.3); the real port number and request
//! format are **unconfirmed**, so the port is configurable and off by default.

use super::{ProgramState, SimConfig, SimCore, SimError, SimStats};
use crate::melfa::r3;
use crate::melfa::realtime::{RtPolicy, enter_realtime};
use crate::melfa::{Alarm, mono_now_ns, packet::PACKET_LEN, rt};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::io::{self, Read, Write};
use std::net::{IpAddr, SocketAddr, TcpListener, TcpStream, UdpSocket};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::Duration;

/// Largest accepted clock drift (ppm): ±2 %, far beyond a crystal's ±100 ppm, so a test can
/// exaggerate it (the pacing bench runs ±0.5 %); the site warns past 2 % (docs/CONTRACT.md §6.4).
pub const MAX_DRIFT_PPM: f64 = 20_000.0;

/// SCHED_FIFO priority of `melfa-sim-cycle` when real-time is asked for (our choice: above the
/// driver's default 80 — the simulator stands for a controller whose cycle is hardware-timed, so
/// on a shared host nothing of the PC side may delay it; its work per cycle is tens of µs, all
/// it can take from the driver). `melfa-sim-udp` runs one below, still above the driver: a
/// datagram waiting in the socket while the cycle runs would be a held cycle the PC did not cause.
pub const SIM_CYCLE_PRIORITY: i32 = 85;

/// Period of the simulated controller's clock in ns: the nominal cycle stretched by the drift
/// (`drift_ppm` > 0: the controller runs slow against the PC's clock).
pub fn drifted_period_ns(cycle: Duration, drift_ppm: f64) -> f64 {
    // Scaled in ppm units first, so whole-ppm drifts of whole-ns cycles stay exact.
    cycle.as_nanos() as f64 * (1e6 + drift_ppm) / 1e6
}

/// The controller clock's deadlines, pure: cycle `k` is due at `anchor_ns + round(k · period)`.
/// Computed from the anchor each time, so rounding never accumulates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CycleClock {
    anchor_ns: u64,
    period_ns: f64,
    next_k: u64,
}

impl CycleClock {
    /// First cycle due at `anchor_ns`.
    pub fn new(anchor_ns: u64, period_ns: f64) -> Self {
        CycleClock {
            anchor_ns,
            period_ns,
            next_k: 0,
        }
    }

    /// Deadline of cycle `k` (ns).
    pub fn deadline_ns(&self, k: u64) -> u64 {
        self.anchor_ns
            .saturating_add((k as f64 * self.period_ns).round() as u64)
    }

    /// Deadline of the next cycle to run.
    pub fn next_deadline_ns(&self) -> u64 {
        self.deadline_ns(self.next_k)
    }

    /// The next cycle has run.
    pub fn advance(&mut self) {
        self.next_k += 1;
    }

    /// Start again: the next cycle is due at `anchor_ns`.
    pub fn reanchor(&mut self, anchor_ns: u64) {
        *self = CycleClock::new(anchor_ns, self.period_ns);
    }

    /// How many cycles are due at `now_ns` (deadline ≤ now) and not yet run.
    pub fn due(&self, now_ns: u64) -> u64 {
        if now_ns < self.next_deadline_ns() {
            return 0;
        }
        let elapsed = (now_ns - self.anchor_ns) as f64;
        let mut last = (elapsed / self.period_ns).floor() as u64;
        // Guard the float floor against the rounding in `deadline_ns`.
        while self.deadline_ns(last + 1) <= now_ns {
            last += 1;
        }
        while last > 0 && self.deadline_ns(last) > now_ns {
            last -= 1;
        }
        (last + 1).saturating_sub(self.next_k)
    }
}

/// Network faults applied to Mxt replies; settable at runtime through [`SimHandle::set_faults`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct NetFaults {
    /// Probability in [0, 1] that a reply is dropped.
    pub drop_probability: f64,
    /// Fixed extra delay of every reply.
    pub delay: Duration,
    /// Uniform random extra delay in `[0, jitter)`.
    pub jitter: Duration,
    /// Swap consecutive replies (each reply is held until the next one is ready).
    pub reorder: bool,
    /// Stop answering entirely (the core still runs and sees the datagrams).
    pub silent: bool,
    /// Seed of the fault generator.
    pub seed: u64,
}

/// Configuration of [`SimServer::spawn`].
#[derive(Debug, Clone)]
pub struct SimServerConfig {
    /// Mxt UDP address (the real controller listens on port 10000; tests use port 0).
    pub bind: SocketAddr,
    /// The only PC IP served (the controller program's `Open "ENET:<pc-ip>"`); `None` = any.
    pub allowed_peer_ip: Option<IpAddr>,
    /// R3 TCP address (real: port 10001); `None` = off.
    pub r3_bind: Option<SocketAddr>,
    /// F/T monitor UDP address (port unconfirmed); `None` = off.
    pub ft_bind: Option<SocketAddr>,
    /// The model, including the controller cycle `sim.cycle`.
    pub sim: SimConfig,
    /// Initial network faults (none by default).
    pub faults: NetFaults,
    /// Drift of the controller's clock against the PC's (ppm; |drift| ≤ [`MAX_DRIFT_PPM`]): the
    /// cycle thread's period is `sim.cycle × (1 + drift_ppm·1e-6)`; the model still integrates
    /// `sim.cycle` per cycle (its own idea of time).
    pub drift_ppm: f64,
    /// SCHED_FIFO + mlockall for `melfa-sim-cycle` (default off: tests, shared machines).
    pub realtime: RtPolicy,
    /// Re-anchor the clock so each stream's first MOVE lands mid-cycle (see the module note).
    pub align_stream_phase: bool,
}

impl SimServerConfig {
    /// Defaults around `bind`: any peer, R3 and F/T off, default model, no faults.
    pub fn new(bind: SocketAddr) -> Self {
        SimServerConfig {
            bind,
            allowed_peer_ip: None,
            r3_bind: None,
            ft_bind: None,
            sim: SimConfig::default(),
            faults: NetFaults::default(),
            drift_ppm: 0.0,
            realtime: RtPolicy::Off,
            align_stream_phase: false,
        }
    }

    /// Check the server's own fields (the model's are checked by [`SimConfig::validate`]).
    pub fn validate(&self) -> Result<(), SimError> {
        if !(self.drift_ppm.is_finite() && self.drift_ppm.abs() <= MAX_DRIFT_PPM) {
            return Err(SimError::Config {
                field: "drift_ppm",
                reason: format!("{} is not within ±{MAX_DRIFT_PPM} ppm", self.drift_ppm),
            });
        }
        let f = &self.faults;
        if !(f.drop_probability.is_finite() && (0.0..=1.0).contains(&f.drop_probability)) {
            return Err(SimError::Config {
                field: "faults.drop_probability",
                reason: "must be within [0, 1]".to_owned(),
            });
        }
        self.sim.validate()
    }

    /// Loopback with ephemeral ports for the Mxt, R3 and F/T sockets (tests, embedded use).
    pub fn loopback_ephemeral() -> Self {
        let any = SocketAddr::from(([127, 0, 0, 1], 0));
        SimServerConfig {
            r3_bind: Some(any),
            ft_bind: Some(any),
            allowed_peer_ip: Some(IpAddr::from([127, 0, 0, 1])),
            ..SimServerConfig::new(any)
        }
    }
}

/// Server-side counters, with the model's cycle counts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SimCounters {
    /// Controller cycles run ([`SimStats::cycles`]).
    pub cycles: u64,
    /// Cycles of a streaming program without a new datagram: previous command reused
    /// ([`SimStats::held`]).
    pub held: u64,
    /// Datagrams replaced by a newer one before a cycle took them ([`SimStats::overwritten`]).
    pub overwritten: u64,
    /// Cycles the cycle thread ran a period or more after their deadline (it was preempted;
    /// the model ran the cycle once, late, and the clock re-anchored).
    pub late_cycles: u64,
    /// Deadlines the late cycle thread overslept and never ran (see the module note).
    pub skipped_cycles: u64,
    /// Datagrams received on the Mxt port.
    pub datagrams: u64,
    /// Replies sent.
    pub replies_sent: u64,
    /// Datagrams from an IP other than the allowed PC.
    pub rejected_peer: u64,
    /// Replies withheld by fault injection (drop or silent).
    pub dropped_by_fault: u64,
    /// F/T monitor requests answered.
    pub ft_replies: u64,
}

#[derive(Debug, Default)]
struct AtomicCounters {
    late_cycles: AtomicU64,
    skipped_cycles: AtomicU64,
    datagrams: AtomicU64,
    replies_sent: AtomicU64,
    rejected_peer: AtomicU64,
    dropped_by_fault: AtomicU64,
    ft_replies: AtomicU64,
}

fn bump(c: &AtomicU64) {
    c.fetch_add(1, Ordering::Relaxed);
}

/// What the lock protects: the model and the sender of the datagram waiting in it.
#[derive(Debug)]
struct Controller {
    core: SimCore,
    /// Reply address of the datagram waiting for the next cycle.
    pending_peer: Option<SocketAddr>,
    /// CLOCK_MONOTONIC receive time of a stream's first MOVE, for the phase alignment.
    stream_start_mono_ns: Option<u64>,
}

#[derive(Debug)]
struct Shared {
    ctl: Mutex<Controller>,
    faults: Mutex<NetFaults>,
    counters: AtomicCounters,
    stop: AtomicBool,
    /// CLOCK_MONOTONIC at spawn; the core's time is measured from here.
    epoch_mono_ns: u64,
    allowed_peer_ip: Option<IpAddr>,
}

impl Shared {
    fn ctl(&self) -> MutexGuard<'_, Controller> {
        // A panic while holding the lock leaves a usable model; keep serving.
        self.ctl.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn faults(&self) -> NetFaults {
        *self.faults.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Core time of the CLOCK_MONOTONIC instant `mono_ns`.
    fn core_ns(&self, mono_ns: u64) -> u64 {
        mono_ns.saturating_sub(self.epoch_mono_ns)
    }

    fn peer_allowed(&self, peer: &SocketAddr) -> bool {
        self.allowed_peer_ip.is_none_or(|ip| ip == peer.ip())
    }
}

/// Spawns the simulator threads.
#[derive(Debug)]
pub struct SimServer;

/// Handle to a running simulator; shuts it down on drop.
#[derive(Debug)]
pub struct SimHandle {
    shared: Arc<Shared>,
    mxt_addr: SocketAddr,
    r3_addr: Option<SocketAddr>,
    ft_addr: Option<SocketAddr>,
    threads: Vec<JoinHandle<()>>,
}

fn io_err(what: &'static str, addr: SocketAddr) -> impl FnOnce(io::Error) -> SimError {
    move |source| SimError::Io {
        what,
        addr: addr.to_string(),
        source,
    }
}

fn spawn_named(
    name: &'static str,
    f: impl FnOnce() + Send + 'static,
) -> Result<JoinHandle<()>, SimError> {
    std::thread::Builder::new()
        .name(name.to_owned())
        .spawn(f)
        .map_err(|source| SimError::Spawn { name, source })
}

impl SimServer {
    /// Bind the sockets and start the threads.
    pub fn spawn(cfg: SimServerConfig) -> Result<SimHandle, SimError> {
        cfg.validate()?;
        let core = SimCore::new(cfg.sim.clone())?;
        let period_ns = drifted_period_ns(cfg.sim.cycle, cfg.drift_ppm);
        let udp = UdpSocket::bind(cfg.bind).map_err(io_err("Mxt UDP", cfg.bind))?;
        let mxt_addr = udp.local_addr().map_err(io_err("Mxt UDP", cfg.bind))?;
        let tx = udp.try_clone().map_err(io_err("Mxt UDP", mxt_addr))?;
        let r3 = match cfg.r3_bind {
            Some(a) => Some(TcpListener::bind(a).map_err(io_err("R3 TCP", a))?),
            None => None,
        };
        let ft = match cfg.ft_bind {
            Some(a) => Some(UdpSocket::bind(a).map_err(io_err("F/T UDP", a))?),
            None => None,
        };
        let r3_addr = r3.as_ref().and_then(|l| l.local_addr().ok());
        let ft_addr = ft.as_ref().and_then(|s| s.local_addr().ok());
        let shared = Arc::new(Shared {
            ctl: Mutex::new(Controller {
                core,
                pending_peer: None,
                stream_start_mono_ns: None,
            }),
            faults: Mutex::new(cfg.faults),
            counters: AtomicCounters::default(),
            stop: AtomicBool::new(false),
            epoch_mono_ns: mono_now_ns(),
            allowed_peer_ip: cfg.allowed_peer_ip,
        });
        let mut handle = SimHandle {
            shared: shared.clone(),
            mxt_addr,
            r3_addr,
            ft_addr,
            threads: Vec::new(),
        };
        // The receive thread only needs to wake for the stop flag.
        udp.set_read_timeout(Some(Duration::from_millis(20)))
            .map_err(io_err("Mxt UDP", mxt_addr))?;
        let s = shared.clone();
        let (policy, align) = (cfg.realtime, cfg.align_stream_phase);
        // The receive thread feeds the cycle: starved, the cycle finds no datagram (a held
        // cycle), so it gets the same policy, one priority below.
        handle.threads.push(spawn_named("melfa-sim-udp", move || {
            let _ = enter_realtime("melfa-sim-udp", policy, SIM_CYCLE_PRIORITY - 1);
            receive_loop(&s, &udp)
        })?);
        let s = shared.clone();
        handle.threads.push(spawn_named("melfa-sim-cycle", move || {
            let _ = enter_realtime("melfa-sim-cycle", policy, SIM_CYCLE_PRIORITY);
            // The kernel's default 50 µs timer slack is jitter on every deadline; 1 µs is
            // unprivileged (a refusal only costs that jitter).
            let _ = rt::set_timer_slack_ns(1_000);
            cycle_loop(&s, &tx, period_ns, align)
        })?);
        if let Some(listener) = r3 {
            listener
                .set_nonblocking(true)
                .map_err(io_err("R3 TCP", mxt_addr))?;
            let s = shared.clone();
            handle
                .threads
                .push(spawn_named("melfa-sim-r3", move || r3_loop(&s, &listener))?);
        }
        if let Some(sock) = ft {
            sock.set_read_timeout(Some(Duration::from_millis(20)))
                .map_err(io_err("F/T UDP", mxt_addr))?;
            let s = shared.clone();
            handle
                .threads
                .push(spawn_named("melfa-sim-ft", move || ft_loop(&s, &sock))?);
        }
        Ok(handle)
    }
}

/// A reply waiting for its injected network delay.
struct Delayed {
    due_mono_ns: u64,
    peer: SocketAddr,
    bytes: [u8; PACKET_LEN],
}

/// Replies held back by the injected delay; at most this many (our choice: 64 cycles, 224 ms
/// at 3.5 ms — beyond that the "network" drops them).
const MAX_DELAYED: usize = 64;

/// `melfa-sim-udp`: hand every datagram from the allowed PC to the core; remember its sender.
fn receive_loop(shared: &Shared, sock: &UdpSocket) {
    // Larger than a packet, so oversize datagrams are seen with their real length.
    let mut buf = [0u8; 2048];
    while !shared.stop.load(Ordering::Relaxed) {
        // Timeouts (the stop check) and ICMP errors from a vanished peer: keep serving.
        let Ok((n, peer)) = sock.recv_from(&mut buf) else {
            continue;
        };
        let rx_mono = mono_now_ns();
        bump(&shared.counters.datagrams);
        if !shared.peer_allowed(&peer) {
            bump(&shared.counters.rejected_peer);
            continue;
        }
        let now = shared.core_ns(rx_mono);
        let mut ctl = shared.ctl();
        let overwritten = ctl.core.stats().overwritten;
        if ctl.core.receive_accepted(&buf[..n], now) {
            ctl.pending_peer = Some(peer);
            // A stream (re)starts, or the PC's timer slipped against the cycle.
            if ctl.core.pending_is_move()
                && (!ctl.core.streaming()
                    || ctl.core.held_run() >= 1
                    || ctl.core.stats().overwritten != overwritten)
            {
                ctl.stream_start_mono_ns = Some(rx_mono);
            }
        }
    }
}

/// `melfa-sim-cycle`: the controller's clock.
fn cycle_loop(shared: &Shared, sock: &UdpSocket, period_ns: f64, align: bool) {
    let mut clock = CycleClock::new(mono_now_ns(), period_ns);
    let mut delayed: Vec<Delayed> = Vec::with_capacity(MAX_DELAYED);
    let mut reordered: Option<Delayed> = None;
    let mut rng = ChaCha8Rng::seed_from_u64(shared.faults().seed);
    let period_whole_ns = period_ns.round() as u64;
    // With the alignment on, wake at least four times a cycle so a stream start is seen
    // before its mid-cycle anchor has passed.
    let poll_ns = if align { period_whole_ns / 4 } else { u64::MAX };
    while !shared.stop.load(Ordering::Relaxed) {
        let next = clock.next_deadline_ns();
        let wake = delayed
            .iter()
            .map(|d| d.due_mono_ns)
            .fold(next, u64::min)
            .min(mono_now_ns().saturating_add(poll_ns));
        rt::sleep_until_ns(wake);
        let now = mono_now_ns();
        send_due(shared, sock, &mut delayed, now);
        if align && let Some(rx) = shared.ctl().stream_start_mono_ns.take() {
            let anchor = rx.saturating_add(period_whole_ns / 2);
            if anchor > now {
                clock.reanchor(anchor);
                continue;
            }
        }
        let due = clock.due(now);
        if due == 0 {
            continue;
        }
        let deadline = clock.next_deadline_ns();
        // The cycle's time is its deadline (the model sees an exact clock), or, woken a period
        // or more late, now: that one cycle stretches and the clock re-anchors (module note).
        let late = due > 1;
        let t = shared.core_ns(if late { now } else { deadline });
        let (reply, peer) = {
            let mut ctl = shared.ctl();
            let reply = ctl.core.cycle(t);
            (reply, ctl.pending_peer.take())
        };
        if late {
            bump(&shared.counters.late_cycles);
            shared
                .counters
                .skipped_cycles
                .fetch_add(due - 1, Ordering::Relaxed);
            clock.reanchor(now.saturating_add(period_whole_ns));
        } else {
            clock.advance();
        }
        if let (Some(bytes), Some(peer)) = (reply, peer) {
            route_reply(
                shared,
                sock,
                &mut delayed,
                &mut reordered,
                &mut rng,
                Delayed {
                    due_mono_ns: now,
                    peer,
                    bytes,
                },
            );
        }
    }
}

fn send_due(shared: &Shared, sock: &UdpSocket, delayed: &mut Vec<Delayed>, now: u64) {
    while let Some(i) = delayed
        .iter()
        .enumerate()
        .filter(|(_, d)| d.due_mono_ns <= now)
        .min_by_key(|(_, d)| d.due_mono_ns)
        .map(|(i, _)| i)
    {
        let d = delayed.swap_remove(i);
        if sock.send_to(&d.bytes, d.peer).is_ok() {
            bump(&shared.counters.replies_sent);
        }
    }
}

/// Apply the network faults to one reply: drop, delay, reorder, or send now.
fn route_reply(
    shared: &Shared,
    sock: &UdpSocket,
    delayed: &mut Vec<Delayed>,
    reordered: &mut Option<Delayed>,
    rng: &mut ChaCha8Rng,
    mut item: Delayed,
) {
    let f = shared.faults();
    if f.silent || (f.drop_probability > 0.0 && rng.random::<f64>() < f.drop_probability) {
        bump(&shared.counters.dropped_by_fault);
        return;
    }
    let now = item.due_mono_ns;
    let mut extra_ns = u64::try_from(f.delay.as_nanos()).unwrap_or(u64::MAX);
    if !f.jitter.is_zero() {
        extra_ns =
            extra_ns.saturating_add((rng.random::<f64>() * f.jitter.as_nanos() as f64) as u64);
    }
    item.due_mono_ns = now.saturating_add(extra_ns);
    let items = if f.reorder {
        match reordered.take() {
            // The newer reply goes out first, the held older one right after it.
            Some(mut older) => {
                older.due_mono_ns = item.due_mono_ns;
                [Some(item), Some(older)]
            }
            None => {
                *reordered = Some(item);
                [None, None]
            }
        }
    } else {
        [Some(item), None]
    };
    for d in items.into_iter().flatten() {
        if d.due_mono_ns <= now && delayed.is_empty() {
            if sock.send_to(&d.bytes, d.peer).is_ok() {
                bump(&shared.counters.replies_sent);
            }
        } else if delayed.len() < MAX_DELAYED {
            delayed.push(d);
        } else {
            bump(&shared.counters.dropped_by_fault);
        }
    }
}

fn ft_loop(shared: &Shared, sock: &UdpSocket) {
    let mut buf = [0u8; 256];
    while !shared.stop.load(Ordering::Relaxed) {
        let Ok((_, peer)) = sock.recv_from(&mut buf) else {
            continue;
        };
        if !shared.peer_allowed(&peer) {
            continue;
        }
        let w = shared.ctl().core.wrench_tool();
        let mut out = [0u8; 24];
        for (i, v) in w.iter().enumerate() {
            out[4 * i..4 * i + 4].copy_from_slice(&(*v as f32).to_le_bytes());
        }
        if sock.send_to(&out, peer).is_ok() {
            bump(&shared.counters.ft_replies);
        }
    }
}

/// The simulator's R3 port: the precondition-checked requests of the core's R3 model (`RUN`,
/// `SRVON`, `SRVOFF`, `RSTALRM`, `STOP`, `STATE`), everything else by [`r3::respond`].
/// Refusals are `QeR<code>;<reason>` ([`super::R3Refusal`]). `STATE` extends the shared format
/// with the servo, the key switch and the cycle counts:
/// `QoKPROG=<RUN|END|ALARM|STOP>;ERR=<code>;SERVO=<ON|OFF>;MODE=<AUTO|MANUAL>;CYCLES=<n>;HELD=<n>;OVERWRITTEN=<n>`.
pub fn r3_respond(core: &mut SimCore, line: &str) -> String {
    let mut parts = line.trim().splitn(3, ';');
    let (Some(_robot), Some(_slot), Some(cmd)) = (parts.next(), parts.next(), parts.next()) else {
        return r3::respond(core, line);
    };
    let upper = cmd.trim().to_ascii_uppercase();
    let refused = |e: super::R3Refusal| format!("QeR{:04};{e}", e.code());
    if upper == "STATE" {
        let prog = match core.state() {
            ProgramState::Running => "RUN",
            ProgramState::Ended => "END",
            ProgramState::Alarm => "ALARM",
            ProgramState::Stopped => "STOP",
        };
        let st = core.stats();
        format!(
            "QoKPROG={prog};ERR={};SERVO={};MODE={};CYCLES={};HELD={};OVERWRITTEN={}",
            core.alarm().map_or(0, |a| a.code),
            if core.servo_on() { "ON" } else { "OFF" },
            match core.key_switch() {
                super::KeySwitch::Automatic => "AUTO",
                super::KeySwitch::Manual => "MANUAL",
            },
            st.cycles,
            st.held,
            st.overwritten
        )
    } else if upper.starts_with("RUN") {
        match core.try_run() {
            Ok(()) => "QoK".to_owned(),
            Err(e) => refused(e),
        }
    } else if upper == "SRVON" {
        match core.try_servo_on() {
            Ok(()) => "QoK".to_owned(),
            Err(e) => refused(e),
        }
    } else if upper == "SRVOFF" {
        core.servo_off();
        "QoK".to_owned()
    } else {
        r3::respond(core, line)
    }
}

fn r3_loop(shared: &Shared, listener: &TcpListener) {
    while !shared.stop.load(Ordering::Relaxed) {
        match listener.accept() {
            Ok((stream, peer)) => {
                if shared.peer_allowed(&peer) {
                    serve_r3(shared, stream);
                }
            }
            Err(_) => std::thread::sleep(Duration::from_millis(5)),
        }
    }
}

fn serve_r3(shared: &Shared, mut stream: TcpStream) {
    if stream.set_nonblocking(false).is_err()
        || stream
            .set_read_timeout(Some(Duration::from_millis(50)))
            .is_err()
    {
        return;
    }
    let mut line: Vec<u8> = Vec::with_capacity(r3::MAX_LINE);
    let mut buf = [0u8; 256];
    while !shared.stop.load(Ordering::Relaxed) {
        let n = match stream.read(&mut buf) {
            Ok(0) => return,
            Ok(n) => n,
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
                ) =>
            {
                continue;
            }
            Err(_) => return,
        };
        for &b in &buf[..n] {
            if b == b'\r' || b == b'\n' {
                if line.is_empty() {
                    continue;
                }
                let text = String::from_utf8_lossy(&line).into_owned();
                line.clear();
                let reply = r3_respond(&mut shared.ctl().core, &text);
                if stream.write_all(reply.as_bytes()).is_err() || stream.write_all(b"\r").is_err() {
                    return;
                }
            } else if line.len() < r3::MAX_LINE {
                line.push(b);
            }
        }
    }
}

impl SimHandle {
    /// The Mxt UDP address actually bound.
    pub fn local_addr(&self) -> SocketAddr {
        self.mxt_addr
    }

    /// The R3 TCP address, if enabled.
    pub fn r3_addr(&self) -> Option<SocketAddr> {
        self.r3_addr
    }

    /// The F/T monitor address, if enabled.
    pub fn ft_addr(&self) -> Option<SocketAddr> {
        self.ft_addr
    }

    /// The active alarm.
    pub fn alarm(&self) -> Option<Alarm> {
        self.shared.ctl().core.alarm()
    }

    /// Program state.
    pub fn state(&self) -> ProgramState {
        self.shared.ctl().core.state()
    }

    /// Encoder joints (rad).
    pub fn joints(&self) -> [f64; 6] {
        self.shared.ctl().core.joints()
    }

    /// Model counters and extremes.
    pub fn stats(&self) -> SimStats {
        self.shared.ctl().core.stats()
    }

    /// Server counters.
    pub fn counters(&self) -> SimCounters {
        let c = &self.shared.counters;
        let l = |a: &AtomicU64| a.load(Ordering::Relaxed);
        let st = self.stats();
        SimCounters {
            cycles: st.cycles,
            held: st.held,
            overwritten: st.overwritten,
            late_cycles: l(&c.late_cycles),
            skipped_cycles: l(&c.skipped_cycles),
            datagrams: l(&c.datagrams),
            replies_sent: l(&c.replies_sent),
            rejected_peer: l(&c.rejected_peer),
            dropped_by_fault: l(&c.dropped_by_fault),
            ft_replies: l(&c.ft_replies),
        }
    }

    /// Run `f` on the locked core (inspection and fault injection).
    pub fn with_core<R>(&self, f: impl FnOnce(&mut SimCore) -> R) -> R {
        f(&mut self.shared.ctl().core)
    }

    /// Reset the alarm and restart the program.
    pub fn reset(&self) {
        self.shared.ctl().core.reset();
    }

    /// Replace the network faults.
    pub fn set_faults(&self, faults: NetFaults) {
        *self.shared.faults.lock().unwrap_or_else(|e| e.into_inner()) = faults;
    }

    /// Current network faults.
    pub fn faults(&self) -> NetFaults {
        self.shared.faults()
    }

    /// Stop the threads and wait for them.
    pub fn shutdown(mut self) {
        self.stop_and_join();
    }

    fn stop_and_join(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

impl Drop for SimHandle {
    fn drop(&mut self) {
        self.stop_and_join();
    }
}

#[cfg(test)]
mod tests {
    //! The clock arithmetic (pure), the R3 port's preconditions over TCP, and the strict cycle
    //! seen from the network (counts only: no wall-clock assertions).
    use super::*;
    use crate::melfa::packet::{self, Command, DataType, Packet};
    use crate::melfa::r3::{R3Client, R3Error};
    use crate::melfa::sim::{R3Refusal, codes};
    use std::time::Instant;

    #[test]
    fn drift_stretches_the_period_and_the_deadlines_never_accumulate_rounding() {
        let c = Duration::from_nanos(3_500_000);
        assert_eq!(drifted_period_ns(c, 0.0), 3_500_000.0);
        assert_eq!(drifted_period_ns(c, 5_000.0), 3_517_500.0);
        assert_eq!(drifted_period_ns(c, -5_000.0), 3_482_500.0);
        let clock = CycleClock::new(1_000, drifted_period_ns(c, 5_000.0));
        assert_eq!(clock.deadline_ns(0), 1_000);
        assert_eq!(clock.deadline_ns(1_000), 1_000 + 3_517_500_000);
        // 32/9 ms as a fractional period: cycle k stays within 0.5 ns of k · 32/9 ms.
        let p = 32.0e6 / 9.0;
        let clock = CycleClock::new(0, p);
        for k in [1u64, 9, 1_000_000] {
            let exact = k as f64 * p;
            assert!((clock.deadline_ns(k) as f64 - exact).abs() <= 0.5, "{k}");
        }
        assert_eq!(clock.deadline_ns(9), 32_000_000);
    }

    #[test]
    fn cycles_due_over_a_window_follow_the_drifted_period() {
        let c = Duration::from_nanos(3_500_000);
        let window = 1_000_000_000;
        let due = |ppm: f64| CycleClock::new(0, drifted_period_ns(c, ppm)).due(window);
        // Cycles 0..=k with k·period ≤ 1 s.
        assert_eq!(due(0.0), 286);
        assert_eq!(due(5_000.0), 285);
        assert_eq!(due(-5_000.0), 288);
        let mut clock = CycleClock::new(0, 3_500_000.0);
        assert_eq!(clock.due(3_499_999), 1, "cycle 0 at the anchor");
        clock.advance();
        assert_eq!(clock.due(3_499_999), 0);
        assert_eq!(clock.due(3_500_000), 1);
        assert_eq!(clock.due(10_500_000), 3);
        clock.reanchor(20_000_000);
        assert_eq!(clock.due(19_999_999), 0);
        assert_eq!(clock.next_deadline_ns(), 20_000_000);
    }

    #[test]
    fn the_drift_is_validated() {
        let mut cfg = SimServerConfig::loopback_ephemeral();
        cfg.drift_ppm = 25_000.0;
        assert!(matches!(
            SimServer::spawn(cfg.clone()),
            Err(SimError::Config {
                field: "drift_ppm",
                ..
            })
        ));
        cfg.drift_ppm = f64::NAN;
        assert!(cfg.validate().is_err());
        cfg.drift_ppm = -20_000.0;
        assert!(cfg.validate().is_ok());
    }

    fn wait_for<T>(what: &str, mut f: impl FnMut() -> Option<T>) -> T {
        let t0 = Instant::now();
        loop {
            if let Some(v) = f() {
                return v;
            }
            assert!(t0.elapsed() < Duration::from_secs(10), "timed out: {what}");
            std::thread::sleep(Duration::from_millis(2));
        }
    }

    fn refusal(r: Result<String, R3Error>) -> String {
        match r {
            Err(R3Error::Refused { reply, .. }) => reply,
            other => panic!("expected a refusal, got {other:?}"),
        }
    }

    #[test]
    fn the_r3_port_refuses_run_and_srvon_in_the_states_the_model_forbids() {
        let mut cfg = SimServerConfig::loopback_ephemeral();
        cfg.sim.program_servo_on = false;
        let sim = SimServer::spawn(cfg).unwrap();
        let mut r3 = R3Client::connect(sim.r3_addr().unwrap(), Duration::from_secs(2)).unwrap();
        let state = r3.request("STATE").unwrap();
        assert!(
            state.starts_with("QoKPROG=RUN;ERR=0;SERVO=ON;MODE=AUTO;CYCLES="),
            "{state}"
        );
        assert!(refusal(r3.request("RUNTELEOP;1")).contains("already running"));
        sim.with_core(|c| c.inject_alarm(codes::INJECTED, "boom"));
        let r = refusal(r3.request("RUNTELEOP;1"));
        assert!(r.starts_with(&format!("QeR{};", codes::INJECTED)), "{r}");
        assert!(r.contains("RSTALRM"), "{r}");
        assert!(refusal(r3.request("SRVON")).contains("RSTALRM"));
        assert_eq!(r3.request("RSTALRM").unwrap(), "QoK");
        let state = r3.request("STATE").unwrap();
        assert!(
            state.starts_with("QoKPROG=STOP;ERR=0;SERVO=OFF;"),
            "{state}"
        );
        let r = refusal(r3.request("RUNTELEOP;1"));
        assert_eq!(
            r,
            format!("QeR0000;{}", R3Refusal::ServoOff),
            "the program has no servo-on line"
        );
        assert_eq!(r3.request("SRVON").unwrap(), "QoK");
        assert_eq!(r3.request("RUNTELEOP;1").unwrap(), "QoK");
        assert_eq!(sim.state(), ProgramState::Running);
        sim.with_core(|c| c.set_key_switch(super::super::KeySwitch::Manual));
        assert!(refusal(r3.request("RUNTELEOP;1")).contains("MANUAL"));
        // The rest still goes through the shared protocol.
        assert_eq!(r3.request("ERRORMES").unwrap(), "QoK0;no error");
    }

    fn null_request(c_count: u32) -> [u8; PACKET_LEN] {
        let p = Packet {
            command: Command::Null,
            recv_type: DataType::FbJoint,
            c_count,
            ..Packet::null()
        };
        let mut buf = [0u8; PACKET_LEN];
        packet::encode(&p, &mut buf);
        buf
    }

    #[test]
    fn a_burst_gets_replies_only_for_datagrams_a_cycle_consumed_the_newest_always_answered() {
        let mut cfg = SimServerConfig::loopback_ephemeral();
        // A long cycle so that the burst meets few cycles; no phase alignment.
        cfg.sim.cycle = Duration::from_millis(50);
        cfg.align_stream_phase = false;
        let sim = SimServer::spawn(cfg).unwrap();
        let pc = UdpSocket::bind("127.0.0.1:0").unwrap();
        pc.set_read_timeout(Some(Duration::from_millis(500)))
            .unwrap();
        const N: u32 = 20;
        for c in 1..=N {
            pc.send_to(&null_request(c), sim.local_addr()).unwrap();
        }
        pc.send_to(&[0u8; 7], sim.local_addr()).unwrap();
        let mut replies = Vec::new();
        let mut buf = [0u8; 512];
        // The malformed datagram was sent last: wait for it too (asserting on it at once raced
        // with the receive thread: seen once in CI, `malformed` still 0).
        wait_for("every datagram consumed, overwritten or refused", || {
            let c = sim.counters();
            (c.replies_sent + c.overwritten == u64::from(N) && sim.stats().malformed >= 1)
                .then_some(())
        });
        while let Ok(n) = pc.recv(&mut buf) {
            replies.push(packet::decode(&buf[..n]).unwrap().c_count);
            if replies.last() == Some(&N) {
                break;
            }
        }
        let c = sim.counters();
        assert_eq!(
            replies.last(),
            Some(&N),
            "the newest is answered: {replies:?}"
        );
        assert!(c.overwritten >= 1, "{c:?}");
        assert!(
            replies.windows(2).all(|w| w[0] < w[1]),
            "one reply per consumed datagram, in order: {replies:?}"
        );
        assert_eq!(sim.stats().malformed, 1);
        assert!(c.cycles >= 1 && c.held == 0, "{c:?}");
    }
}
