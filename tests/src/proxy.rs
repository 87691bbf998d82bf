//! A TCP proxy that delays every chunk by `base ± jitter` (order preserved, as TCP would), for
//! WAN profiles between a Zenoh client and the site. Loopback only.

use std::net::SocketAddr;
use std::time::Duration;

use rand::Rng;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::time::Instant;

/// A running delay proxy; dropping it stops accepting (open connections end with their peers).
pub struct DelayProxy {
    /// Where clients connect.
    pub addr: SocketAddr,
    task: tokio::task::JoinHandle<()>,
}

impl Drop for DelayProxy {
    fn drop(&mut self) {
        self.task.abort();
    }
}

impl DelayProxy {
    /// Listens on 127.0.0.1:0 and forwards to `upstream`, delaying each direction by
    /// `base ± jitter` per chunk.
    pub async fn start(
        upstream: SocketAddr,
        base: Duration,
        jitter: Duration,
    ) -> std::io::Result<Self> {
        let l = TcpListener::bind("127.0.0.1:0").await?;
        let addr = l.local_addr()?;
        let task = tokio::spawn(async move {
            while let Ok((down, _)) = l.accept().await {
                let _ = down.set_nodelay(true);
                let Ok(up) = TcpStream::connect(upstream).await else {
                    continue;
                };
                let _ = up.set_nodelay(true);
                let (dr, dw) = down.into_split();
                let (ur, uw) = up.into_split();
                tokio::spawn(pipe(dr, uw, base, jitter));
                tokio::spawn(pipe(ur, dw, base, jitter));
            }
        });
        Ok(Self { addr, task })
    }
}

async fn pipe(
    mut r: tokio::net::tcp::OwnedReadHalf,
    mut w: tokio::net::tcp::OwnedWriteHalf,
    base: Duration,
    jitter: Duration,
) {
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<(Instant, Vec<u8>)>();
    let writer = tokio::spawn(async move {
        while let Some((due, buf)) = rx.recv().await {
            tokio::time::sleep_until(due).await;
            if w.write_all(&buf).await.is_err() {
                break;
            }
        }
    });
    let mut buf = vec![0u8; 64 * 1024];
    let mut last_due = Instant::now();
    loop {
        let n = match r.read(&mut buf).await {
            Ok(0) | Err(_) => break,
            Ok(n) => n,
        };
        let j = jitter.as_secs_f64();
        let d = base.as_secs_f64()
            + if j > 0.0 {
                rand::rng().random_range(-j..j)
            } else {
                0.0
            };
        // TCP keeps order: a chunk never overtakes the one before it.
        let due = (Instant::now() + Duration::from_secs_f64(d.max(0.0))).max(last_due);
        last_due = due;
        if tx.send((due, buf[..n].to_vec())).is_err() {
            break;
        }
    }
    drop(tx);
    let _ = writer.await;
}
