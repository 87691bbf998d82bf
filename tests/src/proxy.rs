//! A TCP fault proxy for Zenoh links on loopback: added delay and jitter, `stall`, `reset`,
//! `blackhole` (partition) and `heal`, switched at run time through a [`FaultControl`].
//!
//! Owns: one listener on 127.0.0.1, one upstream connection per accepted client, and the bytes
//! in flight between them. Must never: listen on or forward to anything but loopback, reorder
//! bytes within a connection, or split a Zenoh batch when it drops data.
//!
//! Zenoh's TCP link carries length-prefixed batches (a `u16` little-endian length, then the
//! batch). With [`Framing::Zenoh`] (the default) the proxy forwards and drops whole batches, so
//! a link survives a partition exactly as a Zenoh link survives lost packets: the transport
//! sees a gap in its sequence numbers and carries on. [`Framing::Raw`] forwards chunks as read;
//! a blackhole then cuts the byte stream mid-message and the peers close the link.
//!
//! Faults, per direction and per connection:
//! - delay `base ± jitter` per forwarded unit, order kept (a unit never overtakes the previous);
//! - `stall`: nothing is written, everything read is kept; `heal` releases it as one burst —
//!   a frozen middlebox, or what TCP retransmission delivers after a short pulled cable;
//! - `blackhole`: a partition. Whatever falls due while it lasts is dropped (batches already
//!   in flight included); connections stay open and silent. A connection accepted during the
//!   blackhole is never forwarded upstream: its bytes are read and dropped, and it is reset at
//!   `heal` so the client dials again;
//! - `reset`: every connection open at the call is closed with a TCP RST (both sides);
//!   connections accepted later are not affected.
//! - `heal`: back to forwarding (with the configured delay).

use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use rand::Rng;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::tcp::{ReadHalf, WriteHalf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{mpsc, watch};
use tokio::task::JoinSet;
use tokio::time::Instant;

/// What the proxy does with bytes right now.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Forward (after the configured delay).
    Pass,
    /// Hold everything; release it at `heal`.
    Stall,
    /// Drop everything; keep connections open and silent.
    Blackhole,
}

/// How the byte stream is cut into units that are forwarded or dropped whole.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Framing {
    /// Zenoh TCP batches (`u16` LE length prefix): drops never corrupt the stream.
    #[default]
    Zenoh,
    /// Chunks as read (any protocol; a drop corrupts the stream).
    Raw,
}

/// Counters since the proxy started.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FaultStats {
    /// Connections accepted.
    pub accepted: u64,
    /// Connections closed with RST by `reset`.
    pub reset: u64,
    /// Connections accepted during a blackhole (never forwarded).
    pub swallowed: u64,
    /// Units (batches or chunks) written.
    pub forwarded: u64,
    /// Units dropped by a blackhole.
    pub dropped: u64,
    /// Units that waited in a stall.
    pub stalled: u64,
}

#[derive(Debug, Default)]
struct Counters {
    accepted: AtomicU64,
    reset: AtomicU64,
    swallowed: AtomicU64,
    forwarded: AtomicU64,
    dropped: AtomicU64,
    stalled: AtomicU64,
}

#[derive(Debug)]
struct Inner {
    mode: watch::Sender<Mode>,
    /// Bumped by `reset`; a connection resets when it changes after the connection opened.
    reset_gen: watch::Sender<u64>,
    delay: Mutex<(Duration, Duration)>,
    framing: Framing,
    counters: Counters,
}

impl Inner {
    fn delay(&self) -> Duration {
        let (base, jitter) = *self.delay.lock().unwrap_or_else(|p| p.into_inner());
        let j = jitter.as_secs_f64();
        let d = base.as_secs_f64()
            + if j > 0.0 {
                rand::rng().random_range(-j..j)
            } else {
                0.0
            };
        Duration::from_secs_f64(d.max(0.0))
    }
}

/// The run-time switch of a [`FaultProxy`]; cheap to clone.
#[derive(Debug, Clone)]
pub struct FaultControl {
    inner: Arc<Inner>,
}

impl FaultControl {
    /// Delays every forwarded unit by `base ± jitter` (uniform), order kept.
    pub fn set_delay(&self, base: Duration, jitter: Duration) {
        *self.inner.delay.lock().unwrap_or_else(|p| p.into_inner()) = (base, jitter);
    }

    /// Stops forwarding and keeps everything read, until [`FaultControl::heal`].
    pub fn stall(&self) {
        self.inner.mode.send_replace(Mode::Stall);
    }

    /// Partition: drops everything until [`FaultControl::heal`]; connections stay open.
    pub fn blackhole(&self) {
        self.inner.mode.send_replace(Mode::Blackhole);
    }

    /// Forwards again (a stall's backlog goes out at once).
    pub fn heal(&self) {
        self.inner.mode.send_replace(Mode::Pass);
    }

    /// Closes every connection open now with a TCP RST on both sides.
    pub fn reset(&self) {
        self.inner.reset_gen.send_modify(|g| *g += 1);
    }

    /// The current mode.
    pub fn mode(&self) -> Mode {
        *self.inner.mode.borrow()
    }

    /// Counters since the start.
    pub fn stats(&self) -> FaultStats {
        let c = &self.inner.counters;
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        FaultStats {
            accepted: g(&c.accepted),
            reset: g(&c.reset),
            swallowed: g(&c.swallowed),
            forwarded: g(&c.forwarded),
            dropped: g(&c.dropped),
            stalled: g(&c.stalled),
        }
    }
}

/// A running fault proxy. Dropping it closes the listener and every connection.
pub struct FaultProxy {
    /// Where clients connect.
    pub addr: SocketAddr,
    ctl: FaultControl,
    task: tokio::task::JoinHandle<()>,
}

impl Drop for FaultProxy {
    fn drop(&mut self) {
        self.task.abort();
    }
}

impl FaultProxy {
    /// Listens on 127.0.0.1:0 and forwards Zenoh TCP links to `upstream` (loopback only),
    /// without faults until told otherwise.
    pub async fn start(upstream: SocketAddr) -> std::io::Result<Self> {
        Self::start_with(upstream, Framing::Zenoh).await
    }

    /// Same, with an explicit [`Framing`].
    pub async fn start_with(upstream: SocketAddr, framing: Framing) -> std::io::Result<Self> {
        if !upstream.ip().is_loopback() {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                format!("fault proxy forwards to loopback only, not {upstream}"),
            ));
        }
        let l = TcpListener::bind("127.0.0.1:0").await?;
        let addr = l.local_addr()?;
        let inner = Arc::new(Inner {
            mode: watch::Sender::new(Mode::Pass),
            reset_gen: watch::Sender::new(0),
            delay: Mutex::new((Duration::ZERO, Duration::ZERO)),
            framing,
            counters: Counters::default(),
        });
        let i = inner.clone();
        let task = tokio::spawn(async move {
            // Owned here, so aborting this task closes every connection.
            let mut conns = JoinSet::new();
            loop {
                tokio::select! {
                    r = l.accept() => {
                        let Ok((down, _)) = r else { continue };
                        i.counters.accepted.fetch_add(1, Ordering::Relaxed);
                        conns.spawn(serve(down, upstream, i.clone()));
                    }
                    Some(_) = conns.join_next() => {}
                }
            }
        });
        Ok(Self {
            addr,
            ctl: FaultControl { inner },
            task,
        })
    }

    /// The run-time switch.
    pub fn ctl(&self) -> &FaultControl {
        &self.ctl
    }

    /// The Zenoh endpoint of the proxy, `tcp/127.0.0.1:PORT`.
    pub fn endpoint(&self) -> String {
        format!("tcp/{}", self.addr)
    }
}

/// Closes `s` with an RST instead of a FIN.
fn rst(s: TcpStream) {
    let _ = s.set_zero_linger();
    drop(s);
}

async fn serve(down: TcpStream, upstream: SocketAddr, inner: Arc<Inner>) {
    let mut reset_rx = inner.reset_gen.subscribe();
    reset_rx.mark_unchanged();
    let _ = down.set_nodelay(true);
    if *inner.mode.borrow() == Mode::Blackhole {
        inner.counters.swallowed.fetch_add(1, Ordering::Relaxed);
        swallow(down, &inner, reset_rx).await;
        return;
    }
    let Ok(mut up) = TcpStream::connect(upstream).await else {
        rst(down);
        return;
    };
    let _ = up.set_nodelay(true);
    let mut down = down;
    let reset = {
        let (dr, dw) = down.split();
        let (ur, uw) = up.split();
        tokio::select! {
            () = pump(dr, uw, &inner) => false,
            () = pump(ur, dw, &inner) => false,
            _ = reset_rx.changed() => true,
        }
    };
    if reset {
        inner.counters.reset.fetch_add(1, Ordering::Relaxed);
        rst(down);
        rst(up);
    }
}

/// A connection accepted in a partition: read and drop until heal or reset, then RST.
async fn swallow(mut down: TcpStream, inner: &Inner, mut reset_rx: watch::Receiver<u64>) {
    let mut mode_rx = inner.mode.subscribe();
    let mut buf = vec![0u8; 16 * 1024];
    loop {
        tokio::select! {
            r = down.read(&mut buf) => match r {
                Ok(0) | Err(_) => return,
                Ok(_) => {}
            },
            r = mode_rx.wait_for(|m| *m != Mode::Blackhole) => {
                if r.is_err() { return; }
                break;
            }
            _ = reset_rx.changed() => break,
        }
    }
    rst(down);
}

/// One direction: read units, stamp their due time, write them when due unless stalled or
/// blackholed. Ends when the reader has ended and the queue is written, or on a write error.
async fn pump(mut r: ReadHalf<'_>, mut w: WriteHalf<'_>, inner: &Inner) {
    let (tx, mut rx) = mpsc::unbounded_channel::<(Instant, Vec<u8>)>();
    let reader = async move {
        let mut buf = vec![0u8; 64 * 1024];
        let mut pending: Vec<u8> = Vec::new();
        let mut last_due = Instant::now();
        loop {
            let n = match r.read(&mut buf).await {
                Ok(0) | Err(_) => break,
                Ok(n) => n,
            };
            pending.extend_from_slice(&buf[..n]);
            let cut = match inner.framing {
                Framing::Raw => pending.len(),
                Framing::Zenoh => whole_batches(&pending),
            };
            if cut == 0 {
                continue;
            }
            let unit: Vec<u8> = pending.drain(..cut).collect();
            // TCP keeps order: a unit never overtakes the one before it.
            let due = (Instant::now() + inner.delay()).max(last_due);
            last_due = due;
            if tx.send((due, unit)).is_err() {
                break;
            }
        }
    };
    let writer = async {
        let mut mode_rx = inner.mode.subscribe();
        while let Some((due, unit)) = rx.recv().await {
            tokio::time::sleep_until(due).await;
            let mut waited = false;
            let mode = loop {
                let m = *mode_rx.borrow_and_update();
                if m != Mode::Stall {
                    break m;
                }
                waited = true;
                if mode_rx.changed().await.is_err() {
                    return;
                }
            };
            if waited {
                inner.counters.stalled.fetch_add(1, Ordering::Relaxed);
            }
            if mode == Mode::Blackhole {
                inner.counters.dropped.fetch_add(1, Ordering::Relaxed);
                continue;
            }
            if w.write_all(&unit).await.is_err() {
                return;
            }
            inner.counters.forwarded.fetch_add(1, Ordering::Relaxed);
        }
        let _ = w.shutdown().await;
    };
    tokio::pin!(reader, writer);
    tokio::select! {
        () = &mut writer => {}
        () = &mut reader => writer.await,
    }
}

/// Length of the longest prefix of `buf` made of whole Zenoh TCP batches.
fn whole_batches(buf: &[u8]) -> usize {
    let mut at = 0;
    while buf.len() >= at + 2 {
        let len = u16::from_le_bytes([buf[at], buf[at + 1]]) as usize;
        if buf.len() < at + 2 + len {
            break;
        }
        at += 2 + len;
    }
    at
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn batches_are_cut_only_at_boundaries() {
        let mut b = vec![3, 0, 1, 2, 3, 1, 0, 9];
        assert_eq!(whole_batches(&b), 8);
        b.extend_from_slice(&[5, 0, 1]);
        assert_eq!(whole_batches(&b), 8);
        assert_eq!(whole_batches(&[7]), 0);
        assert_eq!(whole_batches(&[0, 0, 0, 0]), 4);
    }

    /// An upstream that echoes every byte back.
    async fn echo() -> SocketAddr {
        let l = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let a = l.local_addr().unwrap();
        tokio::spawn(async move {
            while let Ok((mut s, _)) = l.accept().await {
                tokio::spawn(async move {
                    let (mut r, mut w) = s.split();
                    let _ = tokio::io::copy(&mut r, &mut w).await;
                });
            }
        });
        a
    }

    async fn read_exact_within(s: &mut TcpStream, n: usize, ms: u64) -> Option<Vec<u8>> {
        let mut b = vec![0u8; n];
        tokio::time::timeout(Duration::from_millis(ms), s.read_exact(&mut b))
            .await
            .ok()?
            .ok()?;
        Some(b)
    }

    #[tokio::test]
    async fn stall_holds_then_bursts_blackhole_drops_whole_batches_reset_is_rst() {
        let p = FaultProxy::start(echo().await).await.unwrap();
        let mut c = TcpStream::connect(p.addr).await.unwrap();
        // Pass: a batch goes through whole.
        c.write_all(&[2, 0, 7, 7]).await.unwrap();
        assert_eq!(
            read_exact_within(&mut c, 4, 1000).await.unwrap(),
            [2, 0, 7, 7]
        );
        // Stall: nothing comes back, then everything at once, in order.
        p.ctl().stall();
        c.write_all(&[1, 0, 1]).await.unwrap();
        c.write_all(&[1, 0, 2]).await.unwrap();
        assert!(read_exact_within(&mut c, 1, 200).await.is_none());
        p.ctl().heal();
        assert_eq!(
            read_exact_within(&mut c, 6, 1000).await.unwrap(),
            [1, 0, 1, 1, 0, 2]
        );
        // Blackhole: the batch is lost, the connection survives, the next batch arrives.
        p.ctl().blackhole();
        c.write_all(&[1, 0, 3]).await.unwrap();
        tokio::time::sleep(Duration::from_millis(100)).await;
        // A connection opened in the partition is never forwarded and is reset at heal.
        let mut late = TcpStream::connect(p.addr).await.unwrap();
        late.write_all(&[1, 0, 9]).await.unwrap();
        assert!(read_exact_within(&mut late, 1, 200).await.is_none());
        p.ctl().heal();
        c.write_all(&[1, 0, 4]).await.unwrap();
        assert_eq!(read_exact_within(&mut c, 3, 1000).await.unwrap(), [1, 0, 4]);
        let mut b = [0u8; 1];
        let r = tokio::time::timeout(Duration::from_secs(1), late.read(&mut b)).await;
        assert!(matches!(r, Ok(Err(_)) | Ok(Ok(0))), "{r:?}");
        // Reset: RST to the client.
        p.ctl().reset();
        let r = tokio::time::timeout(Duration::from_secs(1), c.read(&mut b)).await;
        assert!(
            matches!(&r, Ok(Err(e)) if e.kind() == std::io::ErrorKind::ConnectionReset),
            "{r:?}"
        );
        let st = p.ctl().stats();
        assert_eq!((st.accepted, st.swallowed, st.reset), (2, 1, 1), "{st:?}");
        assert!(st.dropped >= 1 && st.stalled >= 1, "{st:?}");
        // Delay: a unit arrives no earlier than the base delay.
        p.ctl().set_delay(Duration::from_millis(80), Duration::ZERO);
        let mut c = TcpStream::connect(p.addr).await.unwrap();
        let t0 = Instant::now();
        c.write_all(&[1, 0, 5]).await.unwrap();
        assert_eq!(read_exact_within(&mut c, 3, 2000).await.unwrap(), [1, 0, 5]);
        assert!(
            t0.elapsed() >= Duration::from_millis(160),
            "{:?}",
            t0.elapsed()
        );
    }
}
