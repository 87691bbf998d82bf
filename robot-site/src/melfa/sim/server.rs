//! The simulator's network face: a thin server around one shared [`SimCore`].
//!
//! Owns three named threads: `melfa-sim-udp` (the Mxt port: one reply per datagram, to its
//! sender, only from the allowed PC IP; network fault injection), `melfa-sim-r3` (the R3 TCP
//! text port, one client at a time) and `melfa-sim-ft` (the F/T monitor port). All model logic
//! stays in the core; the server only timestamps, forwards and applies network faults.
//! Must never send an Mxt datagram that was not asked for.
//!
//! F/T monitor: any datagram to the monitor port is answered with 24 bytes, six little-endian
//! f32 `[fx, fy, fz, tx, ty, tz]` (N, N·m, tool frame). This mirrors the FORCE structure of the
//! controller's real-time monitor function (melfa.md §2.3); the real port number and request
//! format are **unconfirmed**, so the port is configurable and off by default.

use super::{ProgramState, SimConfig, SimCore, SimError, SimStats};
use crate::melfa::r3;
use crate::melfa::{Alarm, packet::PACKET_LEN};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::io::{self, Read, Write};
use std::net::{IpAddr, SocketAddr, TcpListener, TcpStream, UdpSocket};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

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
        }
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

/// Server-side counters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SimCounters {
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
    datagrams: AtomicU64,
    replies_sent: AtomicU64,
    rejected_peer: AtomicU64,
    dropped_by_fault: AtomicU64,
    ft_replies: AtomicU64,
}

fn bump(c: &AtomicU64) {
    c.fetch_add(1, Ordering::Relaxed);
}

#[derive(Debug)]
struct Shared {
    core: Mutex<SimCore>,
    faults: Mutex<NetFaults>,
    counters: AtomicCounters,
    stop: AtomicBool,
    epoch: Instant,
    allowed_peer_ip: Option<IpAddr>,
}

impl Shared {
    fn core(&self) -> MutexGuard<'_, SimCore> {
        // A panic while holding the lock leaves a usable model; keep serving.
        self.core.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn faults(&self) -> NetFaults {
        *self.faults.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn now_ns(&self) -> u64 {
        u64::try_from(self.epoch.elapsed().as_nanos()).unwrap_or(u64::MAX)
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
        let core = SimCore::new(cfg.sim.clone())?;
        let cycle = cfg.sim.cycle;
        let udp = UdpSocket::bind(cfg.bind).map_err(io_err("Mxt UDP", cfg.bind))?;
        let mxt_addr = udp.local_addr().map_err(io_err("Mxt UDP", cfg.bind))?;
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
            core: Mutex::new(core),
            faults: Mutex::new(cfg.faults),
            counters: AtomicCounters::default(),
            stop: AtomicBool::new(false),
            epoch: Instant::now(),
            allowed_peer_ip: cfg.allowed_peer_ip,
        });
        let mut handle = SimHandle {
            shared: shared.clone(),
            mxt_addr,
            r3_addr,
            ft_addr,
            threads: Vec::new(),
        };
        // Poll at most every millisecond so MXTTOUT and the servo advance during silence.
        let poll = (cycle / 2).min(Duration::from_millis(1));
        udp.set_read_timeout(Some(poll))
            .map_err(io_err("Mxt UDP", mxt_addr))?;
        let s = shared.clone();
        handle.threads.push(spawn_named("melfa-sim-udp", move || {
            mxt_loop(&s, &udp, poll)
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

struct Pending {
    due_ns: u64,
    peer: SocketAddr,
    bytes: [u8; PACKET_LEN],
}

fn mxt_loop(shared: &Shared, sock: &UdpSocket, poll: Duration) {
    // Larger than a packet, so oversize datagrams are seen with their real length.
    let mut buf = [0u8; 2048];
    let mut pending: Vec<Pending> = Vec::with_capacity(64);
    let mut held: Option<Pending> = None;
    let mut rng = ChaCha8Rng::seed_from_u64(shared.faults().seed);
    let mut timeout = poll;
    while !shared.stop.load(Ordering::Relaxed) {
        let now = shared.now_ns();
        // Send the replies that are due, earliest first.
        while let Some(i) = pending
            .iter()
            .enumerate()
            .filter(|(_, p)| p.due_ns <= now)
            .min_by_key(|(_, p)| p.due_ns)
            .map(|(i, _)| i)
        {
            let p = pending.swap_remove(i);
            if sock.send_to(&p.bytes, p.peer).is_ok() {
                bump(&shared.counters.replies_sent);
            }
        }
        let next_due = pending.iter().map(|p| p.due_ns).min();
        let want = next_due.map_or(poll, |d| {
            Duration::from_nanos(d.saturating_sub(now).max(50_000)).min(poll)
        });
        if want != timeout && sock.set_read_timeout(Some(want)).is_ok() {
            timeout = want;
        }
        match sock.recv_from(&mut buf) {
            Ok((n, peer)) => {
                bump(&shared.counters.datagrams);
                if !shared.peer_allowed(&peer) {
                    bump(&shared.counters.rejected_peer);
                    continue;
                }
                let now = shared.now_ns();
                let Some(reply) = shared.core().handle(&buf[..n], now) else {
                    continue;
                };
                let f = shared.faults();
                if f.silent
                    || (f.drop_probability > 0.0 && rng.random::<f64>() < f.drop_probability)
                {
                    bump(&shared.counters.dropped_by_fault);
                    continue;
                }
                let mut extra_ns = u64::try_from(f.delay.as_nanos()).unwrap_or(u64::MAX);
                if !f.jitter.is_zero() {
                    extra_ns += (rng.random::<f64>() * f.jitter.as_nanos() as f64) as u64;
                }
                let item = Pending {
                    due_ns: now.saturating_add(extra_ns),
                    peer,
                    bytes: reply,
                };
                let items = if f.reorder {
                    match held.take() {
                        // The newer reply goes out first, the held older one right after it.
                        Some(mut older) => {
                            older.due_ns = item.due_ns;
                            [Some(item), Some(older)]
                        }
                        None => {
                            held = Some(item);
                            [None, None]
                        }
                    }
                } else {
                    [Some(item), None]
                };
                for p in items.into_iter().flatten() {
                    if p.due_ns <= now && pending.is_empty() {
                        if sock.send_to(&p.bytes, p.peer).is_ok() {
                            bump(&shared.counters.replies_sent);
                        }
                    } else {
                        pending.push(p);
                    }
                }
            }
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
                ) =>
            {
                let now = shared.now_ns();
                shared.core().tick(now);
            }
            // ICMP errors from a vanished peer surface here on some systems; keep serving.
            Err(_) => {}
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
        let w = shared.core().wrench_tool();
        let mut out = [0u8; 24];
        for (i, v) in w.iter().enumerate() {
            out[4 * i..4 * i + 4].copy_from_slice(&(*v as f32).to_le_bytes());
        }
        if sock.send_to(&out, peer).is_ok() {
            bump(&shared.counters.ft_replies);
        }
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
                let reply = r3::respond(&mut shared.core(), &text);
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
        self.shared.core().alarm()
    }

    /// Program state.
    pub fn state(&self) -> ProgramState {
        self.shared.core().state()
    }

    /// Encoder joints (rad).
    pub fn joints(&self) -> [f64; 6] {
        self.shared.core().joints()
    }

    /// Model counters and extremes.
    pub fn stats(&self) -> SimStats {
        self.shared.core().stats()
    }

    /// Server counters.
    pub fn counters(&self) -> SimCounters {
        let c = &self.shared.counters;
        let l = |a: &AtomicU64| a.load(Ordering::Relaxed);
        SimCounters {
            datagrams: l(&c.datagrams),
            replies_sent: l(&c.replies_sent),
            rejected_peer: l(&c.rejected_peer),
            dropped_by_fault: l(&c.dropped_by_fault),
            ft_replies: l(&c.ft_replies),
        }
    }

    /// Run `f` on the locked core (inspection and fault injection).
    pub fn with_core<R>(&self, f: impl FnOnce(&mut SimCore) -> R) -> R {
        f(&mut self.shared.core())
    }

    /// Reset the alarm and restart the program.
    pub fn reset(&self) {
        self.shared.core().reset();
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
