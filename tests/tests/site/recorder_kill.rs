//! Recorder under SIGKILL: the real `teleop-robot-site` binary, recording while an operator
//! drives it, is killed with SIGKILL; the independent Python `mcap` reader (non-seeking, the
//! file has no footer) reads it up to the last complete chunk, every message valid against its
//! schema, every control cycle up to there without a gap, and at most a second's worth of the
//! operator's commands missing at the end (counted: commands sent against commands recorded).
//! A site stopped with SIGTERM closes its file: the seeking reader reads it through the summary.
//!
//! The recorder stamps messages with the site's wall clock (`CycleSample::t_ns`, Unix ns), the
//! same clock this test reads at the kill: the time lost is printed, not asserted.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use teleop_protocol::keys::LeaseAction;
use teleop_protocol::messages::Delta;
use teleop_protocol::time::unix_now_ns;
use teleop_tests::{ChildGuard, ScriptedOperator, free_port, run_python};

/// Largest acceptable loss at a SIGKILL, in operator commands: a second's worth at the 90 Hz
/// this test sends (a slower sender on a busy machine only sends fewer in that second).
const MAX_LOST_COMMANDS: u64 = 90;

/// Starts the site on the embedded simulator, recording to `record`; returns it with its
/// endpoint once the endpoint accepts connections. A site that exits before listening (its
/// free port was taken in the meantime) is started again on another port, twice at most.
fn spawn_site(bin: &Path, record: &Path, cell: &str, log: &Path) -> (ChildGuard, String) {
    for _attempt in 0..3 {
        let port = free_port();
        let endpoint = format!("tcp/127.0.0.1:{port}");
        let mut site = ChildGuard(
            Command::new(bin)
                .args([
                    "run",
                    "--sim",
                    "--no-camera",
                    "--realtime",
                    "off",
                    "--cell",
                    cell,
                    "--listen",
                    &endpoint,
                ])
                .arg("--record")
                .arg(record)
                .env("RUST_LOG", "info,zenoh=warn")
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .stderr(std::fs::File::create(log).unwrap())
                .spawn()
                .unwrap(),
        );
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            if std::net::TcpStream::connect(("127.0.0.1", port)).is_ok() {
                return (site, endpoint);
            }
            let text = || std::fs::read_to_string(log).unwrap_or_default();
            if let Some(status) = site.0.try_wait().unwrap() {
                eprintln!("site exited ({status}) before listening:\n{}", text());
                break;
            }
            assert!(
                Instant::now() < deadline,
                "site did not listen within 30 s:\n{}",
                text()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }
    panic!("the site did not start in three attempts");
}

/// Waits for the child to exit, at most `limit`.
fn wait_exit(child: &mut Child, limit: Duration) -> std::process::ExitStatus {
    let deadline = Instant::now() + limit;
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            return s;
        }
        assert!(
            Instant::now() < deadline,
            "site still running after {limit:?}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// 0..300 ms from the clock's sub-second digits: enough variation for a kill phase.
fn rand_phase_ms() -> u32 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.subsec_micros() % 300)
        .unwrap_or(0)
}

fn check(file: &Path, extra: &[&str]) -> serde_json::Value {
    let mut args = vec![file.to_str().unwrap()];
    args.extend_from_slice(extra);
    run_python("check_mcap.py", &args).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigkill_loses_at_most_a_second_and_sigterm_closes_the_file() {
    let t0 = Instant::now();
    let bin = teleop_tests::workspace_binary("teleop-robot-site").unwrap();
    eprintln!(
        "site binary ready after {:.1} s",
        t0.elapsed().as_secs_f64()
    );
    let dir = tempfile::tempdir().unwrap();
    let cell = format!("rk{}", std::process::id());

    // --- SIGKILL while an operator drives the arm.
    let killed = dir.path().join("killed.mcap");
    let log = dir.path().join("killed.log");
    let (mut site, endpoint) = spawn_site(&bin, &killed, &cell, &log);
    let mut op = ScriptedOperator::connect(&endpoint, &cell, "rk")
        .await
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        match op.lease(LeaseAction::Acquire).await {
            Ok(r) if r.granted => break,
            other => assert!(Instant::now() < deadline, "no lease: {other:?}"),
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let renewer = op.spawn_renewer();
    // 3 s plus a phase that varies from run to run, so that over many runs the kill lands
    // anywhere in the recorder's flush period (a fixed duration lands at the same phase).
    let drive = Duration::from_millis(3000 + u64::from(rand_phase_ms()));
    let start = Instant::now();
    let mut sent = 0u64;
    while start.elapsed() < drive {
        let t = start.elapsed().as_secs_f64();
        let delta = Delta {
            p: [0.02 * (t * 2.0).sin(), 0.01 * t.min(1.0), 0.0],
            r: [0.0; 3],
        };
        op.send(1, true, delta, None).await.unwrap();
        sent += 1;
        tokio::time::sleep(Duration::from_millis(11)).await;
    }
    let kill_ns = unix_now_ns();
    site.0.kill().unwrap(); // SIGKILL on unix
    wait_exit(&mut site.0, Duration::from_secs(10));
    renewer.abort();
    let _ = op.session.close().await;

    let r = check(&killed, &["--truncated-ok"]);
    let site_log = std::fs::read_to_string(&log).unwrap_or_default();
    assert!(
        r["errors"].as_array().unwrap().is_empty(),
        "{r}\n{site_log}"
    );
    assert_eq!(
        r["reader"], "stream",
        "a killed recorder cannot have written a footer: {r}"
    );
    assert_eq!(r["complete"], false, "{r}");
    assert_eq!(r["metadata"]["filter"], "smooth", "{r}");
    let last_ns = r["last_log_time_ns"].as_u64().unwrap();
    let first_ns = r["first_log_time_ns"].as_u64().unwrap();
    let loss_ms = (kill_ns as f64 - last_ns as f64) * 1e-6;
    eprintln!(
        "SIGKILL: {:.0} ms recorded, last message {loss_ms:.1} ms before the kill; {sent} \
         commands sent; counts {}",
        (last_ns - first_ns) as f64 * 1e-6,
        r["counts"]
    );
    // What was read is a complete prefix: every control cycle up to the last chunk, no gaps.
    assert_eq!(r["joint_state_seq_gaps"], 0, "{r}");
    assert!(
        r["counts"]["/site/joint_states"].as_u64().unwrap() > 0,
        "{r}"
    );
    // Every command the operator sent is recorded but those of the last unflushed second.
    let cmds = r["counts"]["/operator/cmd"].as_u64().unwrap();
    assert!(cmds <= sent, "{cmds} commands recorded of {sent} sent: {r}");
    assert!(
        sent - cmds <= MAX_LOST_COMMANDS,
        "{} of {sent} commands lost at SIGKILL (limit {MAX_LOST_COMMANDS}): {r}",
        sent - cmds
    );

    eprintln!(
        "SIGKILL phase done after {:.1} s",
        t0.elapsed().as_secs_f64()
    );

    // --- SIGTERM: the site shuts down and closes the recording (summary and footer).
    let closed = dir.path().join("closed.mcap");
    let log = dir.path().join("closed.log");
    let (mut site, _endpoint) = spawn_site(&bin, &closed, &cell, &log);
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let term = Command::new("kill")
        .args(["-TERM", &site.0.id().to_string()])
        .status()
        .unwrap();
    assert!(term.success());
    let status = wait_exit(&mut site.0, Duration::from_secs(20));
    let site_log = std::fs::read_to_string(&log).unwrap_or_default();
    assert!(status.success(), "{status}\n{site_log}");
    let idle = "/site/commanded,/site/measured,/site/joint_command,/site/joint_states,\
                /site/wrench,/site/status";
    let r = check(&closed, &["--require", idle]);
    assert!(
        r["errors"].as_array().unwrap().is_empty(),
        "{r}\n{site_log}"
    );
    assert_eq!(r["reader"], "seeking", "{r}");
    assert_eq!(r["complete"], true, "{r}");
    assert!(r["counts"]["/site/measured"].as_u64().unwrap() > 100, "{r}");
    eprintln!(
        "SIGTERM phase done after {:.1} s",
        t0.elapsed().as_secs_f64()
    );
}
