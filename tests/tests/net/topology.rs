//! Topologies with every agent a separate OS process, all on loopback with explicit
//! endpoints and multicast off. In each, the synthetic operator (`teleop-operator --task`)
//! takes the lease and moves the arm, which an observer session of this test sees on
//! `ee_pose` and `status`; then SIGTERM ends every process cleanly.
//!
//! - peer to peer: `teleop-robot-site` (peer, listening) ← `teleop-operator` (peer);
//! - routed: `teleop-operator` (client) → router → `teleop-robot-site` (client), using the
//!   example configurations `configs/router-lan.json5`, `configs/operator-client.toml` and
//!   `configs/cell-sim-client.toml` (only the ports are overridden);
//! - the site as router: `teleop-robot-site --mode router` ← `teleop-operator` (client).
//!
//! The router is `teleop-test-router` (tests/src/bin), a bare Zenoh session in router mode
//! read from the JSON5 file: what a deployment runs as `zenohd -c router-lan.json5`, without
//! a second site whose control loop and simulator would take a share of the 2 cores from the
//! site under test, and with the example file itself under test. The site in router mode is
//! covered by the third case.
//!
//! Binaries: `teleop-test-router` is this package's (`CARGO_BIN_EXE_…`). The other two belong
//! to other packages; `cargo test` builds them because those packages have integration tests
//! (robot-site/tests/robot_site/cli.rs, operator/tests/), and they are taken from this test's target
//! directory. A binary older than its library is reported (it would test old code): build
//! with `cargo test --workspace` or `cargo build --bins`. (`cargo test` holds the build lock
//! while tests run, so a test cannot build them itself.)

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use teleop_protocol::decode;
use teleop_protocol::messages::{EePose, SiteState, SiteStatus};
use teleop_tests::{client_session_to, free_port, session_to};

const CELL: &str = "cell1";

static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

fn configs(name: &str) -> String {
    format!("{}/../configs/{name}", env!("CARGO_MANIFEST_DIR"))
}

fn site_bin() -> PathBuf {
    teleop_tests::workspace_binary("teleop-robot-site").unwrap()
}

fn operator_bin() -> PathBuf {
    teleop_tests::workspace_binary("teleop-operator").unwrap()
}

/// A child process that is always ended: SIGTERM when dropped, SIGKILL if it lingers.
struct Proc {
    name: &'static str,
    child: Child,
    log: PathBuf,
}

impl Proc {
    fn spawn(name: &'static str, exe: &Path, args: &[&str], dir: &Path) -> Proc {
        let log = dir.join(format!("{name}.log"));
        let out = std::fs::File::create(&log).unwrap();
        let child = Command::new(exe)
            .args(args)
            .env("RUST_LOG", "info,zenoh=warn")
            .stdin(Stdio::null())
            .stdout(out.try_clone().unwrap())
            .stderr(out)
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {}: {e}", exe.display()));
        Proc { name, child, log }
    }

    fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    fn running(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }

    /// SIGTERM (this child's pid only), then wait up to `within`; SIGKILL after that.
    fn terminate(&mut self, within: Duration) -> Option<ExitStatus> {
        if let Ok(Some(s)) = self.child.try_wait() {
            return Some(s);
        }
        let _ = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status();
        let t0 = Instant::now();
        while t0.elapsed() < within {
            if let Ok(Some(s)) = self.child.try_wait() {
                return Some(s);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
        None
    }

    /// Terminates and asserts a clean exit.
    fn stop_cleanly(&mut self) {
        let st = self.terminate(Duration::from_secs(5));
        assert!(
            st.is_some_and(|s| s.success()),
            "{} did not exit cleanly on SIGTERM ({st:?}):\n{}",
            self.name,
            self.log_text()
        );
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        self.terminate(Duration::from_secs(3));
    }
}

/// Waits until something accepts TCP connections on `port` (the process is listening).
async fn wait_listening(port: u16, p: &mut Proc) {
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(20) {
        if tokio::net::TcpStream::connect(("127.0.0.1", port))
            .await
            .is_ok()
        {
            return;
        }
        assert!(p.running(), "{} exited early:\n{}", p.name, p.log_text());
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("{} never listened on {port}:\n{}", p.name, p.log_text());
}

/// What the observer saw.
#[derive(Debug, Default)]
struct Seen {
    moved_mm: f64,
    engaged_by_op: bool,
    last_status: Option<SiteStatus>,
}

/// Watches `ee_pose` and `status` until the arm has moved 20 mm while `op` held the lease and
/// the site was engaged, or `within` passes.
async fn watch_motion(
    obs: &zenoh::Session,
    op: &str,
    within: Duration,
    procs: &mut [&mut Proc],
) -> Seen {
    let ee = obs
        .declare_subscriber(format!("teleop/{CELL}/site/ee_pose"))
        .await
        .unwrap();
    let st = obs
        .declare_subscriber(format!("teleop/{CELL}/site/status"))
        .await
        .unwrap();
    let mut seen = Seen::default();
    let mut p0 = None;
    let t0 = Instant::now();
    while t0.elapsed() < within {
        tokio::select! {
            s = ee.recv_async() => {
                let p = decode::<EePose>(&s.unwrap().payload().to_bytes()).unwrap().measured.p;
                let p0 = *p0.get_or_insert(p);
                let d = ((p[0] - p0[0]).powi(2) + (p[1] - p0[1]).powi(2) + (p[2] - p0[2]).powi(2))
                    .sqrt();
                seen.moved_mm = seen.moved_mm.max(d * 1e3);
            }
            s = st.recv_async() => {
                let s: SiteStatus = decode(&s.unwrap().payload().to_bytes()).unwrap();
                if s.state == SiteState::Engaged
                    && s.lease.as_ref().is_some_and(|l| l.holder == op)
                {
                    seen.engaged_by_op = true;
                }
                seen.last_status = Some(s);
            }
            () = tokio::time::sleep(Duration::from_millis(200)) => {}
        }
        if seen.engaged_by_op && seen.moved_mm >= 20.0 {
            break;
        }
        for p in procs.iter_mut() {
            assert!(p.running(), "{} exited early:\n{}", p.name, p.log_text());
        }
    }
    seen
}

/// The next status with `pred`, within `within`.
async fn wait_status(
    obs: &zenoh::Session,
    within: Duration,
    pred: impl Fn(&SiteStatus) -> bool,
) -> Option<SiteStatus> {
    let st = obs
        .declare_subscriber(format!("teleop/{CELL}/site/status"))
        .await
        .unwrap();
    let t0 = Instant::now();
    while t0.elapsed() < within {
        if let Ok(Ok(s)) = tokio::time::timeout(Duration::from_millis(500), st.recv_async()).await {
            let s: SiteStatus = decode(&s.payload().to_bytes()).unwrap();
            if pred(&s) {
                return Some(s);
            }
        }
    }
    None
}

/// Operator (a task's synthetic hand) drives; the observer sees motion; the operator exits on
/// SIGTERM and the site then holds and frees the lease; everything exits cleanly.
async fn drive_through(
    obs: &zenoh::Session,
    site: &mut Proc,
    mut operator: Proc,
    op: &str,
    label: &str,
) {
    let t0 = Instant::now();
    let seen = watch_motion(
        obs,
        op,
        Duration::from_secs(30),
        &mut [&mut *site, &mut operator],
    )
    .await;
    eprintln!(
        "{label}: arm moved {:.1} mm under {op} within {:.1} s; last status {:?}",
        seen.moved_mm,
        t0.elapsed().as_secs_f64(),
        seen.last_status.as_ref().map(|s| (s.state, s.counters))
    );
    assert!(
        seen.engaged_by_op,
        "{label}: never engaged by {op}: {:?}\noperator:\n{}\nsite:\n{}",
        seen.last_status,
        operator.log_text(),
        site.log_text()
    );
    assert!(
        seen.moved_mm >= 20.0,
        "{label}: moved {:.1} mm\noperator:\n{}",
        seen.moved_mm,
        operator.log_text()
    );
    let st = seen.last_status.unwrap();
    assert_eq!(st.counters.faults, 0, "{st:?}");
    assert!(st.counters.accepted > 0, "{st:?}");
    operator.stop_cleanly();
    // The operator clutched out and released its lease on the way out.
    let after = wait_status(obs, Duration::from_secs(5), |s| {
        s.lease.is_none() && matches!(s.state, SiteState::Holding | SiteState::Stopped)
    })
    .await;
    assert!(
        after.is_some(),
        "{label}: site did not hold and free the lease"
    );
    assert_eq!(after.unwrap().counters.faults, 0);
    site.stop_cleanly();
}

/// Polls until the site's status is seen by `obs` (the site is up and routed to us).
async fn wait_site(obs: &zenoh::Session, site: &mut Proc) {
    let up = wait_status(obs, Duration::from_secs(20), |_| true).await;
    assert!(
        up.is_some(),
        "no status from the site:\n{}",
        site.log_text()
    );
}

fn operator_args<'a>(op: &'a str, extra: &[&'a str]) -> Vec<&'a str> {
    let mut v = vec![
        "--cell",
        CELL,
        "--id",
        op,
        "--task",
        "peg-in-hole",
        "--seed",
        "3",
        "--rosbridge",
        "off",
    ];
    v.extend_from_slice(extra);
    v
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn peer_to_peer_site_and_operator_processes() {
    let _serial = SERIAL.lock().await;
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let mut site = Proc::spawn(
        "site",
        &site_bin(),
        &["--cell", CELL, "--mode", "peer", "--listen", &ep],
        dir.path(),
    );
    wait_listening(port, &mut site).await;
    let obs = session_to(&ep).await.unwrap();
    wait_site(&obs, &mut site).await;
    let operator = Proc::spawn(
        "operator",
        &operator_bin(),
        &operator_args(
            "p2p",
            &[
                "--mode",
                "peer",
                "--connect",
                &ep,
                "--listen",
                "tcp/127.0.0.1:0",
            ],
        ),
        dir.path(),
    );
    drive_through(&obs, &mut site, operator, "p2p", "peer to peer").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn operator_and_site_as_clients_of_a_router() {
    let _serial = SERIAL.lock().await;
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let mut router = Proc::spawn(
        "router",
        Path::new(env!("CARGO_BIN_EXE_teleop-test-router")),
        &[&configs("router-lan.json5"), "--listen", &ep],
        dir.path(),
    );
    wait_listening(port, &mut router).await;
    let mut site = Proc::spawn(
        "site",
        &site_bin(),
        &[
            "--config",
            &configs("cell-sim-client.toml"),
            "--connect",
            &ep,
        ],
        dir.path(),
    );
    let obs = client_session_to(&ep).await.unwrap();
    wait_site(&obs, &mut site).await;
    let operator = Proc::spawn(
        "operator",
        &operator_bin(),
        &operator_args(
            "routed",
            &[
                "--config",
                &configs("operator-client.toml"),
                "--connect",
                &ep,
            ],
        ),
        dir.path(),
    );
    drive_through(&obs, &mut site, operator, "routed", "via router").await;
    router.stop_cleanly();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn site_in_router_mode_with_a_client_operator() {
    let _serial = SERIAL.lock().await;
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let mut site = Proc::spawn(
        "site",
        &site_bin(),
        &["--cell", CELL, "--mode", "router", "--listen", &ep],
        dir.path(),
    );
    wait_listening(port, &mut site).await;
    let obs = client_session_to(&ep).await.unwrap();
    wait_site(&obs, &mut site).await;
    let operator = Proc::spawn(
        "operator",
        &operator_bin(),
        &operator_args("toroute", &["--mode", "client", "--connect", &ep]),
        dir.path(),
    );
    drive_through(&obs, &mut site, operator, "toroute", "site as router").await;
}
