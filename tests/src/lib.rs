//! Shared fixtures for the end-to-end tests (tests/tests/<area>/*.rs, one binary per area): free
//! loopback ports, Zenoh
//! sessions with explicit endpoints and multicast off, a scripted operator, and the Python
//! interpreter of the test venv.

use std::time::Duration;

pub mod proxy;

use teleop_protocol::messages::*;
use teleop_protocol::time::unix_now_ns;
use teleop_protocol::{CellId, Keys, OperatorId, decode, encode};
use zenoh::bytes::Encoding;
use zenoh::qos::{CongestionControl, Priority};

/// A free TCP port on 127.0.0.1 (bound, read, released).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .unwrap_or(17447)
}

/// A client-ish peer session connecting to `endpoint`, multicast off.
pub async fn session_to(endpoint: &str) -> anyhow::Result<zenoh::Session> {
    let mut c = zenoh::Config::default();
    let e = |e: zenoh::Error| anyhow::anyhow!("{e}");
    c.insert_json5("mode", r#""peer""#).map_err(e)?;
    c.insert_json5("scouting/multicast/enabled", "false")
        .map_err(e)?;
    c.insert_json5("listen/endpoints", "[]").map_err(e)?;
    c.insert_json5(
        "connect/endpoints",
        &serde_json::json!([endpoint]).to_string(),
    )
    .map_err(e)?;
    zenoh::open(c).await.map_err(e)
}

/// A client-mode session to `endpoint` (clients never auto-connect to gossiped locators, so a
/// proxy in the path stays in the path).
pub async fn client_session_to(endpoint: &str) -> anyhow::Result<zenoh::Session> {
    let mut c = zenoh::Config::default();
    let e = |e: zenoh::Error| anyhow::anyhow!("{e}");
    c.insert_json5("mode", r#""client""#).map_err(e)?;
    c.insert_json5("scouting/multicast/enabled", "false")
        .map_err(e)?;
    c.insert_json5(
        "connect/endpoints",
        &serde_json::json!([endpoint]).to_string(),
    )
    .map_err(e)?;
    zenoh::open(c).await.map_err(e)
}

/// The Python interpreter of the test venv (`TELEOP_PYTHON`, set by scripts/test).
pub fn python() -> Option<String> {
    std::env::var("TELEOP_PYTHON").ok()
}

/// A scripted operator: liveliness token, clock queryable, lease, command publisher.
pub struct ScriptedOperator {
    /// Operator id.
    pub op: OperatorId,
    /// Keys.
    pub keys: Keys,
    /// Session.
    pub session: zenoh::Session,
    publisher: zenoh::pubsub::Publisher<'static>,
    _token: zenoh::liveliness::LivelinessToken,
    _clock: zenoh::query::Queryable<()>,
    /// Next sequence number.
    pub seq: u64,
    /// Which lease key [`Self::lease`] and [`Self::spawn_renewer`] query (docs/CONTRACT.md §4's by
    /// default).
    pub lease_form: teleop_protocol::keys::LeaseForm,
}

impl ScriptedOperator {
    /// Connects as `op` to cell `cell` via `endpoint`.
    pub async fn connect(endpoint: &str, cell: &str, op: &str) -> anyhow::Result<Self> {
        Self::with_session(session_to(endpoint).await?, cell, op).await
    }

    /// Same, over an existing session (e.g. a client through a proxy).
    pub async fn with_session(
        session: zenoh::Session,
        cell: &str,
        op: &str,
    ) -> anyhow::Result<Self> {
        let keys = Keys::new(&CellId::new(cell)?);
        let op = OperatorId::new(op)?;
        let e = |e: zenoh::Error| anyhow::anyhow!("{e}");
        let token = session
            .liveliness()
            .declare_token(keys.alive_operator(&op))
            .await
            .map_err(e)?;
        let clock = session
            .declare_queryable(keys.clock(&op))
            .callback(|q| {
                let body = encode(&ClockReply {
                    t_ns: unix_now_ns(),
                })
                .unwrap_or_default();
                use zenoh::Wait;
                let _ = q.reply(q.key_expr().clone(), body).wait();
            })
            .await
            .map_err(e)?;
        let publisher = session
            .declare_publisher(keys.cmd(&op))
            .priority(Priority::InteractiveHigh)
            .express(true)
            .congestion_control(CongestionControl::Drop)
            .encoding(Encoding::APPLICATION_JSON)
            .await
            .map_err(e)?;
        Ok(Self {
            op,
            keys,
            session,
            publisher,
            _token: token,
            _clock: clock,
            seq: 0,
            lease_form: teleop_protocol::keys::LeaseForm::Legacy,
        })
    }

    /// The same operator, querying the lease key of `form`.
    pub fn with_lease_form(mut self, form: teleop_protocol::keys::LeaseForm) -> Self {
        self.lease_form = form;
        self
    }

    /// Sends a lease request and returns the reply.
    pub async fn lease(
        &self,
        action: teleop_protocol::keys::LeaseAction,
    ) -> anyhow::Result<LeaseReply> {
        let replies = self
            .session
            .get(
                self.keys
                    .lease_selector_in(self.lease_form, &self.op, action),
            )
            .timeout(Duration::from_secs(3))
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let reply = replies
            .recv_async()
            .await
            .map_err(|e| anyhow::anyhow!("no lease reply: {e}"))?;
        let sample = reply
            .result()
            .map_err(|e| anyhow::anyhow!("lease error reply: {e:?}"))?;
        Ok(decode(&sample.payload().to_bytes())?)
    }

    /// Renews the lease every 300 ms in the background, as the real operator agent does.
    pub fn spawn_renewer(&self) -> tokio::task::JoinHandle<()> {
        let (session, selector) = (
            self.session.clone(),
            self.keys.lease_selector_in(
                self.lease_form,
                &self.op,
                teleop_protocol::keys::LeaseAction::Renew,
            ),
        );
        tokio::spawn(async move {
            loop {
                tokio::time::sleep(Duration::from_millis(300)).await;
                if let Ok(r) = session.get(&selector).timeout(Duration::from_secs(1)).await {
                    let _ = r.recv_async().await;
                }
            }
        })
    }

    /// Publishes one command with the next seq.
    pub async fn send(
        &mut self,
        epoch: u64,
        engaged: bool,
        delta: Delta,
        gripper: Option<f64>,
    ) -> anyhow::Result<()> {
        self.seq += 1;
        let c = DeltaCommand {
            op: self.op.to_string(),
            seq: self.seq,
            t_ns: unix_now_ns(),
            epoch,
            engaged,
            delta,
            gripper,
            stamps: None,
        };
        self.send_raw(&encode(&c)?).await
    }

    /// Publishes raw bytes on this operator's cmd key.
    pub async fn send_raw(&self, bytes: &[u8]) -> anyhow::Result<()> {
        self.publisher
            .put(bytes.to_vec())
            .await
            .map_err(|e| anyhow::anyhow!("{e}"))
    }
}

/// Runs a Python script of tests/interop in the test venv; returns its stdout as JSON.
///
/// Fails (rather than skipping) when the venv is missing, so a test that needs an independent
/// client can never pass vacuously; `scripts/test` creates the venv.
pub fn run_python(script: &str, args: &[&str]) -> anyhow::Result<serde_json::Value> {
    let py = python().ok_or_else(|| {
        anyhow::anyhow!("TELEOP_PYTHON is not set: run the tests with ./scripts/test")
    })?;
    let path = format!("{}/interop/{script}", env!("CARGO_MANIFEST_DIR"));
    let out = std::process::Command::new(py)
        .arg(&path)
        .args(args)
        .output()?;
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    if !out.status.success() {
        anyhow::bail!(
            "{script} failed ({}):\n{stdout}\n{}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        );
    }
    Ok(serde_json::from_str(stdout.trim())?)
}

/// The site's defaults for a test, with `controller.realtime = "auto"` said explicitly: the
/// simulator is as strict as a controller (one held or overwritten cycle at speed is an
/// acceleration alarm), so every test that moves the arm needs the driver's and the simulator's
/// cycle threads to keep time on a 2-core machine shared with other tests (tests run with it off
/// unless they need it; these do). Without the permission (not root, no rtprio
/// limit) it warns and runs normally. Use it wherever a test would call `SiteConfig::defaults()`.
pub fn site_defaults() -> anyhow::Result<teleop_robot_site::config::SiteConfig> {
    let mut cfg = teleop_robot_site::config::SiteConfig::defaults()?;
    cfg.controller.realtime = teleop_robot_site::melfa::realtime::RtPolicy::Auto;
    Ok(cfg)
}

/// Starts a site on the embedded simulator, listening on a free loopback port (multicast off,
/// real-time auto: [`site_defaults`]); returns it with the endpoint to connect to.
pub async fn start_site() -> anyhow::Result<(teleop_robot_site::site::RunningSite, String)> {
    let port = free_port();
    let mut cfg = site_defaults()?;
    cfg.zenoh.listen = vec![format!("tcp/127.0.0.1:{port}")];
    cfg.zenoh.multicast = false;
    let site = teleop_robot_site::site::start(&cfg, std::collections::BTreeMap::new()).await?;
    Ok((site, format!("tcp/127.0.0.1:{port}")))
}

/// The measured tool position (m, base frame) from the next `ee_pose` of a fresh subscription.
pub async fn measured_position(s: &zenoh::Session, cell: &str) -> anyhow::Result<[f64; 3]> {
    let e = |e: zenoh::Error| anyhow::anyhow!("{e}");
    let sub = s
        .declare_subscriber(format!("teleop/{cell}/site/ee_pose"))
        .await
        .map_err(e)?;
    let x = sub.recv_async().await.map_err(e)?;
    Ok(decode::<EePose>(&x.payload().to_bytes())?.measured.p)
}

/// The path of workspace binary `bin` for the profile these tests were built with
/// (`<target>/<profile>/`, next to the `deps/` directory the test runs from).
///
/// It never builds: `cargo test --workspace` builds both agent binaries (robot-site and operator
/// have integration tests, which makes cargo build their binaries), and a nested
/// `cargo build -p …` resolves features differently, rebuilding Zenoh into the same target
/// directory under a running test suite. A binary older than the workspace's libraries is used
/// with a warning; a missing one is an error that says what to run.
pub fn workspace_binary(bin: &str) -> anyhow::Result<std::path::PathBuf> {
    let exe = std::env::current_exe()?;
    let dir = exe
        .parent()
        .and_then(|d| d.parent())
        .ok_or_else(|| anyhow::anyhow!("unexpected test location {}", exe.display()))?;
    let path = dir.join(bin);
    anyhow::ensure!(
        path.is_file(),
        "{} is missing: run `cargo test --workspace` (or `cargo build --workspace --bins`) first",
        path.display()
    );
    let mtime = |p: &std::path::Path| p.metadata().and_then(|m| m.modified()).ok();
    let built = mtime(&path).unwrap_or(std::time::SystemTime::UNIX_EPOCH);
    let newest_lib = std::fs::read_dir(dir.join("deps"))
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            let n = p.file_name().unwrap_or_default().to_string_lossy();
            n.ends_with(".rlib")
                && ["teleop_robot_site", "teleop_operator", "teleop_protocol"]
                    .iter()
                    .any(|l| n.starts_with(&format!("lib{l}-")))
        })
        .filter_map(|p| mtime(&p))
        .max();
    if newest_lib.is_some_and(|l| l > built) {
        eprintln!(
            "warning: {} is older than the workspace libraries; run `cargo test --workspace` \
             to test the current code",
            path.display()
        );
    }
    Ok(path)
}

/// A child process killed (SIGKILL) and reaped when dropped, so a failing test leaves nothing
/// running.
pub struct ChildGuard(pub std::process::Child);

impl Drop for ChildGuard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// The next `status` of cell `cell` from a fresh subscription (≤ 3 s).
pub async fn site_status(s: &zenoh::Session, cell: &str) -> anyhow::Result<SiteStatus> {
    let e = |e: zenoh::Error| anyhow::anyhow!("{e}");
    let sub = s
        .declare_subscriber(format!("teleop/{cell}/site/status"))
        .await
        .map_err(e)?;
    let x = tokio::time::timeout(Duration::from_secs(3), sub.recv_async())
        .await
        .map_err(|_| anyhow::anyhow!("no status from {cell} within 3 s"))?
        .map_err(e)?;
    Ok(decode(&x.payload().to_bytes())?)
}

/// Waits (up to 60 status messages) until cell `cell` reports `want`.
pub async fn wait_state(
    s: &zenoh::Session,
    cell: &str,
    want: SiteState,
) -> anyhow::Result<SiteStatus> {
    let mut last = None;
    for _ in 0..60 {
        let st = site_status(s, cell).await?;
        if st.state == want {
            return Ok(st);
        }
        last = Some(st);
    }
    anyhow::bail!("never reached {want:?}; last status {last:?}")
}

/// Starts `bin run --sim --no-camera --realtime auto --listen <free port> <extra…>` as a child process (stderr
/// to `log`; a later `--realtime` in `extra` wins);
/// returns it with its endpoint once the endpoint accepts connections. A site that exits before
/// listening (its free port was taken meanwhile) is started again on another port, twice at
/// most.
pub fn spawn_site_process(
    bin: &std::path::Path,
    extra: &[&std::ffi::OsStr],
    log: &std::path::Path,
) -> anyhow::Result<(ChildGuard, String)> {
    for _attempt in 0..3 {
        let port = free_port();
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let mut site = ChildGuard(
            std::process::Command::new(bin)
                .args([
                    "run",
                    "--sim",
                    "--no-camera",
                    "--realtime",
                    "auto",
                    "--listen",
                    &endpoint,
                ])
                .args(extra)
                .env("RUST_LOG", "info,zenoh=warn")
                .stdin(std::process::Stdio::null())
                .stdout(std::process::Stdio::null())
                .stderr(std::fs::File::create(log)?)
                .spawn()?,
        );
        let deadline = std::time::Instant::now() + Duration::from_secs(30);
        loop {
            if std::net::TcpStream::connect(("127.0.0.1", port)).is_ok() {
                return Ok((site, endpoint));
            }
            if site.0.try_wait()?.is_some() {
                break;
            }
            anyhow::ensure!(
                std::time::Instant::now() < deadline,
                "site did not listen within 30 s:\n{}",
                std::fs::read_to_string(log).unwrap_or_default()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }
    anyhow::bail!(
        "the site did not start in three attempts:\n{}",
        std::fs::read_to_string(log).unwrap_or_default()
    )
}

/// Resident set size of process `pid`, KiB (`VmRSS` in /proc/PID/status; Linux).
pub fn vm_rss_kib(pid: u32) -> anyhow::Result<u64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status"))?;
    text.lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .ok_or_else(|| anyhow::anyhow!("no VmRSS for pid {pid}"))
}
