//! `teleop-test-router CONFIG.json5 [--listen EP]…`: a plain Zenoh router for the multi-process
//! tests, standing in for `zenohd -c CONFIG.json5` (zenohd is not part of this build). It opens
//! one session from the JSON5 file, which must say `mode: "router"`, optionally replacing its
//! listen endpoints (tests pick free ports), and runs until SIGTERM or Ctrl-C.
//!
//! Owns nothing but that session: no teleop logic, no keys, no controller.

use std::process::ExitCode;

use anyhow::{Context, bail};

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info,zenoh=warn".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match real_main() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

struct Args {
    config: String,
    listen: Vec<String>,
}

fn parse_args() -> anyhow::Result<Args> {
    let mut config = None;
    let mut listen = Vec::new();
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        match a.as_str() {
            "--listen" => listen.push(it.next().context("--listen needs an endpoint")?),
            "-h" | "--help" => {
                println!("usage: teleop-test-router CONFIG.json5 [--listen EP]...");
                std::process::exit(0);
            }
            s if s.starts_with('-') => bail!("unknown flag {s}"),
            _ if config.is_none() => config = Some(a),
            _ => bail!("one configuration file only"),
        }
    }
    Ok(Args {
        config: config.context("usage: teleop-test-router CONFIG.json5 [--listen EP]...")?,
        listen,
    })
}

fn real_main() -> anyhow::Result<()> {
    let args = parse_args()?;
    let zerr = |e: zenoh::Error| anyhow::anyhow!("{e}");
    let mut cfg = zenoh::Config::from_file(&args.config)
        .map_err(zerr)
        .with_context(|| format!("loading {}", args.config))?;
    let mode = cfg.get_json("mode").map_err(zerr)?;
    if mode.trim() != "\"router\"" {
        bail!("{}: mode is {mode}, expected \"router\"", args.config);
    }
    if !args.listen.is_empty() {
        cfg.insert_json5(
            "listen/endpoints",
            &serde_json::json!(args.listen).to_string(),
        )
        .map_err(zerr)?;
    }
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    rt.block_on(async {
        let session = zenoh::open(cfg).await.map_err(zerr)?;
        tracing::info!(zid = %session.zid(), config = %args.config, "router up");
        shutdown_signal().await;
        tracing::info!("router shutting down");
        session.close().await.map_err(zerr)
    })
}

async fn shutdown_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        if let Ok(mut term) = signal(SignalKind::terminate()) {
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = term.recv() => {}
            }
            return;
        }
    }
    let _ = tokio::signal::ctrl_c().await;
}
