//! Helpers the binary calls: the shutdown signal and the standalone simulator loop. Kept in the
//! library so the binary stays a thin parser.

use std::net::{IpAddr, SocketAddr};
use std::time::Duration;

use crate::melfa::sim::{SimServer, SimServerConfig};

/// Resolves on Ctrl-C or SIGTERM.
pub async fn shutdown_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = tokio::signal::ctrl_c() => {}
                    _ = term.recv() => {}
                }
            }
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}

/// Errors of the standalone simulator.
#[derive(Debug, thiserror::Error)]
pub enum CliError {
    /// Simulator.
    #[error(transparent)]
    Sim(#[from] crate::melfa::sim::SimError),
    /// Arguments.
    #[error("{0}")]
    Args(String),
    /// Runtime.
    #[error("runtime: {0}")]
    Io(#[from] std::io::Error),
}

/// Runs the controller simulator until Ctrl-C / SIGTERM.
pub fn run_sim(
    bind: SocketAddr,
    cycle_ms: f64,
    r3: SocketAddr,
    allow: Option<IpAddr>,
) -> Result<(), CliError> {
    if !(cycle_ms.is_finite() && (1.0..=20.0).contains(&cycle_ms)) {
        return Err(CliError::Args(format!(
            "--cycle-ms {cycle_ms} is outside [1, 20]"
        )));
    }
    let mut cfg = SimServerConfig::new(bind);
    cfg.r3_bind = Some(r3);
    cfg.allowed_peer_ip = allow;
    cfg.sim.cycle = Duration::from_secs_f64(cycle_ms * 1e-3);
    let h = SimServer::spawn(cfg)?;
    tracing::info!(
        "controller simulator: Mxt on udp/{}, R3 on tcp/{:?}, cycle {cycle_ms} ms",
        h.local_addr(),
        h.r3_addr()
    );
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    rt.block_on(shutdown_signal());
    h.shutdown();
    Ok(())
}
