//! `teleop-robot-site check`: the cell-PC preflight checklist. Each line is pass, info, warn or
//! fail, with the fix for a failure. It never commands motion: the controller line sends Mxt NULL
//! packets only (no MOVE, no END), so running it next to a live arm is harmless. It never starts
//! the control loop or the site's Zenoh side: the operator lines open a plain Zenoh session on
//! the site's endpoints that declares no token and no queryable, and only queries an operator's
//! clock queryable (read-only).
//!
//! Operator lines: `operator liveliness` waits up to [`CheckOptions::operator_wait`] for any
//! `teleop/{cell}/alive/operator/*` token. None is INFO, not a failure: a site is normally started
//! before any operator. For each operator seen, `operator clock` runs NTP-style exchanges with
//! its clock queryable (`ClockExchange`, the same min-RTT estimate the site uses) and judges half
//! the median RTT, the estimated one-way latency, against the pipeline's latency limits and
//! stale gate.
//!
//! Controller timing: after the handshake, `cycle measured` sends NULL packets paced by the
//! replies (the next one as the previous reply arrives; the controller answers in its following
//! cycle, docs/reference/melfa.md §1.1) and takes the median reply interval as the controller's
//! period, compared with `controller.cycle_ms` (warn past 2 %, docs/CONTRACT.md §6.4). `real-time`
//! reports the effective `controller.realtime` policy and what this process may do, probed on a
//! throwaway thread exactly as the cycle threads ask (SCHED_FIFO + mlockall), never guessed.

use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs, UdpSocket};
use std::time::Duration;

use teleop_protocol::messages::ClockReply;
use teleop_protocol::time::{ClockExchange, unix_now_ns};
use teleop_protocol::{Keys, OperatorId, decode};
use zenoh::Wait;
use zenoh::sample::SampleKind;

use crate::config::{ControllerChoice, SiteConfig, ZenohConfig};
use crate::melfa::packet::{self, Command, DataType, PACKET_LEN, Packet};
use crate::melfa::realtime::{RtPolicy, enter_realtime};
use crate::melfa::sim::{SimServer, SimServerConfig};
use crate::pipeline::latency::{self, LatencyAction};
use crate::site::clock::ClockSync;

pub use teleop_protocol::report::{Line, Outcome, Report};

/// Fix text for a controller that does not answer.
pub const CONTROLLER_FIX: &str = "check the controller IP and port (Mxt UDP 10000), that the PC's \
IP is the one in the program's Open \"ENET:<pc-ip>\", that the key switch is on AUTOMATIC and \
that the Mxt program (TELEOP.prg) is running";

/// A UDP socket connected to `addr` with read timeout `wait`, and the encoded NULL packet the
/// preflight sends (no motion: the controller only answers with its feedback).
fn null_socket(addr: SocketAddr, wait: Duration) -> std::io::Result<(UdpSocket, [u8; PACKET_LEN])> {
    let local: SocketAddr = if addr.is_ipv4() {
        ([0, 0, 0, 0], 0).into()
    } else {
        (std::net::Ipv6Addr::UNSPECIFIED, 0).into()
    };
    let sock = UdpSocket::bind(local)?;
    sock.connect(addr)?;
    sock.set_read_timeout(Some(wait))?;
    let p = Packet {
        command: Command::Null,
        recv_type: DataType::FbJoint,
        ..Packet::null()
    };
    let mut tx = [0u8; PACKET_LEN];
    packet::encode(&p, &mut tx);
    Ok((sock, tx))
}

/// Sends Mxt NULL packets to `addr` and waits for a reply; returns replies seen and the first
/// reply's round trip.
pub fn null_handshake(
    addr: SocketAddr,
    tries: u32,
    wait: Duration,
) -> std::io::Result<Option<Duration>> {
    let (sock, tx) = null_socket(addr, wait)?;
    let mut rx = [0u8; 512];
    for _ in 0..tries {
        let t0 = std::time::Instant::now();
        // A refused send (ICMP unreachable from an earlier try) is just a missing reply.
        let _ = sock.send(&tx);
        if let Ok(n) = sock.recv(&mut rx) {
            if packet::decode(&rx[..n]).is_ok() {
                return Ok(Some(t0.elapsed()));
            }
        }
    }
    Ok(None)
}

/// Replies counted by [`measure_cycle`] (≈ 0.1 s at 3.5 ms).
pub const CYCLE_PROBE_REPLIES: usize = 32;

/// The configured cycle and the measured one may differ by this fraction before `check` warns
/// (docs/CONTRACT.md §6.4).
pub const CYCLE_TOLERANCE: f64 = 0.02;

/// The controller's period, ms, from `replies` NULL exchanges paced by the replies (each NULL
/// sent as the previous reply arrives): the median interval between consecutive replies, with
/// the intervals that span a missed reply left out. `None` with fewer than 8 intervals, or when
/// the replies come faster than any controller cycle (< 0.5 ms apart: a peer that answers on
/// receipt, not at a cycle of its own, has no period to measure).
pub fn measure_cycle(
    addr: SocketAddr,
    replies: usize,
    wait: Duration,
) -> std::io::Result<Option<f64>> {
    let (sock, tx) = null_socket(addr, wait)?;
    let mut rx = [0u8; 512];
    let mut intervals_ms = Vec::with_capacity(replies);
    let mut last: Option<std::time::Instant> = None;
    for _ in 0..replies + 1 {
        let _ = sock.send(&tx);
        match sock.recv(&mut rx) {
            Ok(n) if packet::decode(&rx[..n]).is_ok() => {
                let now = std::time::Instant::now();
                if let Some(prev) = last {
                    intervals_ms.push((now - prev).as_secs_f64() * 1e3);
                }
                last = Some(now);
            }
            // A missed reply: the next interval would span two cycles.
            _ => last = None,
        }
    }
    Ok(median_period_ms(&mut intervals_ms))
}

/// The median of `intervals_ms` when it is a controller period (see [`measure_cycle`]).
fn median_period_ms(intervals_ms: &mut [f64]) -> Option<f64> {
    if intervals_ms.len() < 8 {
        return None;
    }
    intervals_ms.sort_by(f64::total_cmp);
    let n = intervals_ms.len();
    let m = if n % 2 == 1 {
        intervals_ms[n / 2]
    } else {
        0.5 * (intervals_ms[n / 2 - 1] + intervals_ms[n / 2])
    };
    (m >= 0.5).then_some(m)
}

/// The `cycle measured` line: the controller's period as measured against `controller.cycle_ms`.
pub fn cycle_measured_line(configured_ms: f64, measured_ms: Option<f64>) -> Line {
    const WHAT: &str = "cycle measured";
    let Some(m) = measured_ms else {
        return Line::new(
            WHAT,
            Outcome::Info,
            format!(
                "not measured (cycle_ms = {configured_ms} configured): the replies did not come \
                 at a controller cycle (a peer that answers on receipt, or replies missed)"
            ),
            None,
        );
    };
    let dev = (m - configured_ms) / configured_ms;
    let detail = format!(
        "cycle_ms_measured {m:.3} ms, cycle_ms {configured_ms} ms configured ({:+.1} %)",
        dev * 100.0
    );
    if dev.abs() > CYCLE_TOLERANCE {
        Line::new(
            WHAT,
            Outcome::Warn,
            format!("{detail}: more than {:.0} % apart", CYCLE_TOLERANCE * 100.0),
            Some(&format!(
                "set controller.cycle_ms to the controller's cycle (measured {m:.3} ms); a \
                 user-mechanical setting makes a CR800 run at 7.11 ms"
            )),
        )
    } else {
        Line::new(WHAT, Outcome::Pass, detail, None)
    }
}

/// The `real-time` line for the effective `controller.realtime` and what this process may do
/// (`refused`: the OS's answer to the probe, `None` = permitted, or not asked under `Off`).
pub fn realtime_line(policy: RtPolicy, refused: Option<&str>, detail: &str) -> Line {
    const WHAT: &str = "real-time";
    const FIX: &str = "run as root or as the systemd unit (LimitRTPRIO=90, LimitMEMLOCK=infinity; \
docs/DEPLOY.md), or set controller.realtime = \"off\"";
    let p = policy.as_str();
    match (policy, refused) {
        (RtPolicy::Off, _) => Line::new(
            WHAT,
            Outcome::Info,
            format!(
                "realtime = \"{p}\": the cycle threads run with normal scheduling ({detail}); \
                 a busy PC can delay the controller's replies"
            ),
            None,
        ),
        (_, None) => Line::new(
            WHAT,
            Outcome::Pass,
            format!(
                "realtime = \"{p}\": SCHED_FIFO + mlockall permitted; the driver and simulator \
                 cycle threads get them ({detail})"
            ),
            None,
        ),
        (RtPolicy::Auto, Some(e)) => Line::new(
            WHAT,
            Outcome::Warn,
            format!(
                "realtime = \"{p}\": refused here ({e}; {detail}): the site runs with normal \
                 scheduling and says so in one warning line"
            ),
            Some(FIX),
        ),
        (RtPolicy::On, Some(e)) => Line::new(
            WHAT,
            Outcome::Fail,
            format!("realtime = \"{p}\": refused here ({e}; {detail})"),
            Some(FIX),
        ),
    }
}

/// Asks for SCHED_FIFO + mlockall on a throwaway thread, as the cycle threads do; the refusal,
/// if any. (The memory lock then holds for this short-lived `check` process.)
fn probe_realtime() -> Option<String> {
    std::thread::Builder::new()
        .name("check-rt-probe".into())
        .spawn(|| enter_realtime("check-rt-probe", RtPolicy::On, 1).refused)
        .map_err(|e| e.to_string())
        .and_then(|h| h.join().map_err(|_| "the probe panicked".to_owned()))
        .map_or_else(Some, |refused| refused.map(|e| e.to_string()))
}

/// The contact line (docs/CONTRACT.md §6.3a): which mode, with what stiffness, and that in
/// stiffness mode the yield needs a live wrench (without an F/T source the arm is
/// position-controlled whatever the mode says: a warning).
pub fn contact_line(cfg: &SiteConfig) -> Line {
    use crate::pipeline::ContactMode;
    const WHAT: &str = "contact";
    let c = &cfg.contact;
    let no_ft =
        cfg.controller.kind == ControllerChoice::Melfa && cfg.controller.ft_monitor.is_none();
    match c.mode {
        ContactMode::Off => Line::new(
            WHAT,
            Outcome::Pass,
            format!(
                "mode off: position control; contact shows as force (hold above {:.0} N)",
                cfg.pipeline.watchdog.max_force_n
            ),
            None,
        ),
        ContactMode::Stiffness if no_ft => Line::new(
            WHAT,
            Outcome::Warn,
            "mode stiffness, but no F/T monitor: the admittance stage has no force to yield to \
             and the arm is position-controlled"
                .to_owned(),
            Some("set controller.ft_monitor, or [contact] mode = \"off\" to say so"),
        ),
        ContactMode::Stiffness => Line::new(
            WHAT,
            Outcome::Pass,
            format!(
                "mode stiffness (site-side admittance): {:?} N/m, {:?} N·m/rad, force limit {:.0} N",
                c.stiffness_n_m, c.stiffness_nm_rad, cfg.pipeline.watchdog.max_force_n
            ),
            None,
        ),
    }
}

/// The force-monitoring line: the force watchdog (docs/CONTRACT.md §6.2, `max_force_n`) needs an
/// F/T source. Without one the site runs with force monitoring off (`SiteStatus.force_monitoring =
/// false`, no `Wrench` published), which `check` says as a warning, never silently.
pub fn force_monitoring_line(cfg: &SiteConfig) -> Line {
    const WHAT: &str = "force monitoring";
    let stale_ms = crate::site::control::wrench_stale_after_ns(
        (cfg.controller.cycle_ms * 1e6).max(0.0) as u64,
    ) as f64
        * 1e-6;
    match (cfg.controller.kind, cfg.controller.ft_monitor) {
        (ControllerChoice::Sim, _) => Line::new(
            WHAT,
            Outcome::Pass,
            format!(
                "on: the simulator's F/T monitor feeds the force watchdog (a sample older than \
                 {stale_ms:.0} ms while engaged holds the arm)"
            ),
            None,
        ),
        (ControllerChoice::Melfa, Some(a)) => Line::new(
            WHAT,
            Outcome::Pass,
            format!(
                "on: F/T monitor at {a} (a sample older than {stale_ms:.0} ms while engaged \
                 holds the arm)"
            ),
            None,
        ),
        (ControllerChoice::Melfa, None) => Line::new(
            WHAT,
            Outcome::Warn,
            format!(
                "force monitoring off (no F/T monitor configured): the force limit \
                 ({:.0} N) cannot act and `Wrench` is not published",
                cfg.pipeline.watchdog.max_force_n
            ),
            Some("set controller.ft_monitor = \"IP:PORT\" of the F/T monitor"),
        ),
    }
}

/// Root and the soft `RLIMIT_RTPRIO`, as this process sees them (the probe's context).
fn rt_context() -> String {
    let uid_root = std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("Uid:"))
                .map(|l| l.split_whitespace().nth(1) == Some("0"))
        })
        .unwrap_or(false);
    let rtprio = std::fs::read_to_string("/proc/self/limits")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("Max realtime priority"))
                .and_then(|l| l.split_whitespace().nth(3).map(str::to_owned))
        })
        .unwrap_or_else(|| "unknown".into());
    format!("root: {uid_root}, RLIMIT_RTPRIO soft: {rtprio}")
}

fn endpoint_addr(ep: &str) -> Option<(String, String)> {
    let (proto, rest) = ep.split_once('/')?;
    let hostport = rest.split(['?', '#']).next()?;
    Some((proto.to_owned(), hostport.to_owned()))
}

/// How long the operator lines wait and how much they measure.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckOptions {
    /// Wait for an operator's liveliness token. The default, 4.5 s, outlasts Zenoh's longest
    /// connect-retry period (4 s), so an operator agent already retrying towards this PC's
    /// listen endpoint is seen.
    pub operator_wait: Duration,
    /// Clock exchanges per operator (after one uncounted warm-up).
    pub clock_exchanges: usize,
    /// Timeout of one clock exchange.
    pub clock_timeout: Duration,
    /// Operators measured at most.
    pub max_operators: usize,
}

impl Default for CheckOptions {
    fn default() -> Self {
        Self {
            operator_wait: Duration::from_millis(4500),
            clock_exchanges: 8,
            clock_timeout: Duration::from_secs(1),
            max_operators: 4,
        }
    }
}

/// Runs the checklist for `cfg` (already loaded and validated — that is the first line) with
/// the default [`CheckOptions`].
pub fn run_check(cfg: &SiteConfig, origin: &str) -> Report {
    run_check_with(cfg, origin, &CheckOptions::default())
}

/// Runs the checklist for `cfg` with `opts`.
pub fn run_check_with(cfg: &SiteConfig, origin: &str, opts: &CheckOptions) -> Report {
    let mut r = Report::default();
    r.push(
        "config",
        Outcome::Pass,
        format!(
            "{origin} valid (cell {}, filter {}, controller {:?})",
            cfg.cell,
            cfg.pipeline.filter.as_str(),
            cfg.controller.kind
        ),
        None,
    );

    // Controller answers the NULL handshake.
    let mut sim = None;
    let target = match cfg.controller.kind {
        ControllerChoice::Sim => match SimServer::spawn({
            let mut sc = SimServerConfig::loopback_ephemeral();
            sc.sim.cycle = cfg.cycle();
            sc
        }) {
            Ok(h) => {
                let a = h.local_addr();
                sim = Some(h);
                Some(a)
            }
            Err(e) => {
                r.push(
                    "controller",
                    Outcome::Fail,
                    format!("embedded simulator did not start: {e}"),
                    Some("free a loopback UDP port"),
                );
                None
            }
        },
        ControllerChoice::Melfa => cfg.controller.robot,
    };
    if let Some(addr) = target {
        let kind = if sim.is_some() {
            "simulator"
        } else {
            "controller"
        };
        match null_handshake(addr, 5, Duration::from_millis(100)) {
            Ok(Some(rtt)) => {
                r.push(
                    "controller",
                    Outcome::Pass,
                    format!(
                        "{kind} at {addr} answered the NULL handshake in {:.2} ms",
                        rtt.as_secs_f64() * 1e3
                    ),
                    None,
                );
                let measured = measure_cycle(addr, CYCLE_PROBE_REPLIES, Duration::from_millis(100))
                    .ok()
                    .flatten();
                r.lines
                    .push(cycle_measured_line(cfg.controller.cycle_ms, measured));
            }
            Ok(None) => r.push(
                "controller",
                Outcome::Fail,
                format!("{kind} at {addr} did not answer 5 NULL packets (100 ms each)"),
                Some(CONTROLLER_FIX),
            ),
            Err(e) => r.push(
                "controller",
                Outcome::Fail,
                format!("cannot open a UDP socket towards {addr}: {e}"),
                Some(CONTROLLER_FIX),
            ),
        }
    }
    if let Some(h) = sim {
        h.shutdown();
    }

    r.lines.push(force_monitoring_line(cfg));
    r.lines.push(contact_line(cfg));

    // Cycle matches a known controller model.
    let c = cfg.controller.cycle_ms;
    let model = if (c - 3.5).abs() < 0.01 {
        Some("CR800-D/R")
    } else if (c - 7.11).abs() < 0.01 {
        Some("CR750 / CR800-Q / user mechanical")
    } else {
        None
    };
    match model {
        Some(m) => r.push("cycle", Outcome::Pass, format!("{c} ms matches {m}"), None),
        None => r.push(
            "cycle",
            Outcome::Fail,
            format!("{c} ms matches no MELFA controller"),
            Some("use cycle_ms = 3.5 (CR800-D, RV-5AS) or 7.11 (CR750)"),
        ),
    }

    // Zenoh endpoints: listen ports free, connect endpoints reachable.
    let mut free_listen = Vec::new();
    for ep in &cfg.zenoh.listen {
        match endpoint_addr(ep) {
            Some((p, hp)) if p == "tcp" || p == "tls" => match TcpListener::bind(&hp) {
                Ok(_) => {
                    r.push("zenoh listen", Outcome::Pass, format!("{ep} is free"), None);
                    free_listen.push(ep.clone());
                }
                Err(e) => r.push(
                    "zenoh listen",
                    Outcome::Fail,
                    format!("{ep}: {e}"),
                    Some("another process holds the port (a second site?); change zenoh.listen"),
                ),
            },
            _ => r.push(
                "zenoh listen",
                Outcome::Warn,
                format!("{ep}: not checked"),
                None,
            ),
        }
    }
    for ep in &cfg.zenoh.connect {
        let reach = endpoint_addr(ep)
            .filter(|(p, _)| p == "tcp" || p == "tls")
            .and_then(|(_, hp)| hp.to_socket_addrs().ok())
            .and_then(|mut a| a.next())
            .map(|a| TcpStream::connect_timeout(&a, Duration::from_secs(1)));
        match reach {
            Some(Ok(_)) => r.push(
                "zenoh connect",
                Outcome::Pass,
                format!("{ep} reachable"),
                None,
            ),
            Some(Err(e)) => r.push(
                "zenoh connect",
                Outcome::Fail,
                format!("{ep}: {e}"),
                Some("start the router/peer there, or fix the address; check firewalls"),
            ),
            None => r.push(
                "zenoh connect",
                Outcome::Warn,
                format!("{ep}: not checked"),
                None,
            ),
        }
    }
    if cfg.zenoh.listen.is_empty() && cfg.zenoh.connect.is_empty() && !cfg.zenoh.multicast {
        r.push(
            "zenoh",
            Outcome::Fail,
            "no listen or connect endpoint and multicast off: nobody can reach the site".into(),
            Some("add zenoh.listen = [\"tcp/0.0.0.0:7447\"]"),
        );
    }

    // Operators, on a session of our own (never the site's token or queryables).
    let z = ZenohConfig {
        listen: free_listen,
        ..cfg.zenoh.clone()
    };
    let max_age_s = cfg.pipeline.intake.max_age_s;
    let (keys, o) = (Keys::new(&cfg.cell), opts.clone());
    let lines = std::thread::Builder::new()
        .name("check-operators".into())
        .spawn(move || operator_lines(&z, &keys, max_age_s, &o))
        .map_err(|e| e.to_string())
        .and_then(|h| {
            h.join()
                .map_err(|_| "the operator check panicked".to_owned())
        });
    match lines {
        Ok(lines) => r.lines.extend(lines),
        Err(e) => r.push("operator liveliness", Outcome::Warn, e, None),
    }

    // Real-time scheduling: the effective policy, and what this process may do (probed only
    // when the policy asks: under "off" nothing here changes the process's scheduling).
    let policy = cfg.controller.realtime;
    let refused = match policy {
        RtPolicy::Off => None,
        RtPolicy::Auto | RtPolicy::On => probe_realtime(),
    };
    r.lines
        .push(realtime_line(policy, refused.as_deref(), &rt_context()));
    r
}

/// The operator lines. Blocking (zenoh's `Wait` API): runs on a thread of its own so that it
/// works whether or not the caller is inside an async runtime.
fn operator_lines(z: &ZenohConfig, keys: &Keys, max_age_s: f64, o: &CheckOptions) -> Vec<Line> {
    const WHAT: &str = "operator liveliness";
    if z.listen.is_empty() && z.connect.is_empty() && !z.multicast {
        return vec![Line::new(
            WHAT,
            Outcome::Info,
            "not checked: no free listen endpoint and no connect endpoint to meet an operator on"
                .into(),
            None,
        )];
    }
    let session = match crate::site::net::zenoh_config(z)
        .map_err(|e| e.to_string())
        .and_then(|c| zenoh::open(c).wait().map_err(|e| e.to_string()))
    {
        Ok(s) => s,
        Err(e) => {
            return vec![Line::new(
                WHAT,
                Outcome::Warn,
                format!("not checked: cannot open a Zenoh session on the site's endpoints: {e}"),
                Some("fix the zenoh section (see the listen/connect lines above)"),
            )];
        }
    };
    let ops = wait_operators(&session, keys, o.operator_wait);
    let mut lines = Vec::new();
    if ops.is_empty() {
        lines.push(Line::new(
            WHAT,
            Outcome::Info,
            format!(
                "none visible ({}) within {:.1} s — informational, not a failure: a site is \
                 normally started before any operator; start teleop-operator (zenoh.connect = \
                 this PC's listen endpoint) and re-run to measure its clock sync and latency",
                keys.alive_operator_all(),
                o.operator_wait.as_secs_f64()
            ),
            None,
        ));
    } else {
        let names: Vec<&str> = ops.iter().map(OperatorId::as_str).collect();
        lines.push(Line::new(
            WHAT,
            Outcome::Pass,
            format!(
                "{} visible ({})",
                names.join(", "),
                keys.alive_operator_all()
            ),
            None,
        ));
        for op in ops.iter().take(o.max_operators) {
            lines.push(clock_line(&session, keys, op, max_age_s, o));
        }
    }
    if let Err(e) = session.close().wait() {
        tracing::debug!(error = %e, "closing the check session failed");
    }
    lines
}

/// Operators whose token appears within `wait` (sorted); after the first one, the others alive
/// at that moment.
fn wait_operators(session: &zenoh::Session, keys: &Keys, wait: Duration) -> Vec<OperatorId> {
    let mut ops = Vec::new();
    let Ok(sub) = session
        .liveliness()
        .declare_subscriber(keys.alive_operator_all())
        .history(true)
        .wait()
    else {
        return ops;
    };
    let deadline = std::time::Instant::now() + wait;
    while let Ok(Some(s)) = sub.recv_deadline(deadline) {
        if s.kind() != SampleKind::Put {
            continue;
        }
        if let Some(op) = keys.operator_of(s.key_expr().as_str()) {
            ops.push(op);
            break;
        }
    }
    if !ops.is_empty() {
        if let Ok(replies) = session
            .liveliness()
            .get(keys.alive_operator_all())
            .timeout(Duration::from_millis(300))
            .wait()
        {
            while let Ok(reply) = replies.recv() {
                if let Some(op) = reply
                    .result()
                    .ok()
                    .and_then(|s| keys.operator_of(s.key_expr().as_str()))
                {
                    ops.push(op);
                }
            }
        }
    }
    let _ = sub.undeclare().wait();
    ops.sort_by(|a, b| a.as_str().cmp(b.as_str()));
    ops.dedup();
    ops
}

/// One NTP-style exchange with `key`; `None` without a valid reply.
fn clock_exchange(session: &zenoh::Session, key: &str, timeout: Duration) -> Option<ClockExchange> {
    let t0 = unix_now_ns();
    let replies = session.get(key).timeout(timeout).wait().ok()?;
    while let Ok(reply) = replies.recv() {
        let t2 = unix_now_ns();
        if let Ok(sample) = reply.result() {
            if let Ok(c) = decode::<ClockReply>(&sample.payload().to_bytes()) {
                return Some(ClockExchange {
                    t0_site_ns: t0,
                    t1_remote_ns: c.t_ns,
                    t2_site_ns: t2,
                });
            }
        }
    }
    None
}

fn clock_line(
    session: &zenoh::Session,
    keys: &Keys,
    op: &OperatorId,
    max_age_s: f64,
    o: &CheckOptions,
) -> Line {
    const WHAT: &str = "operator clock";
    let key = keys.clock(op);
    let mut sync = ClockSync::new();
    let mut rtts_ns = Vec::with_capacity(o.clock_exchanges);
    // One uncounted warm-up: an operator's token can arrive before its clock queryable is
    // declared here, and the first query of a key also pays for its routing.
    let _ = clock_exchange(session, &key, o.clock_timeout);
    for _ in 0..o.clock_exchanges {
        if let Some(x) = clock_exchange(session, &key, o.clock_timeout) {
            rtts_ns.push(x.rtt_ns());
            sync.add(x);
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let Some(best) = sync.estimate() else {
        return Line::new(
            WHAT,
            Outcome::Fail,
            format!(
                "{op}: no reply from {key} in {} tries: without clock sync the site cannot \
                 judge command age and the operator's commands move nothing \
                 (docs/CONTRACT.md §6.2)",
                o.clock_exchanges,
            ),
            Some(&format!(
                "let the site's queries reach the operator PC: router ACLs must pass queries on \
                 {key}; check that the operator agent is a current teleop-operator"
            )),
        );
    };
    rtts_ns.sort_unstable();
    let n = rtts_ns.len();
    let median_ns = if n % 2 == 1 {
        rtts_ns[n / 2]
    } else {
        (rtts_ns[n / 2 - 1] + rtts_ns[n / 2]) / 2
    };
    let one_way_s = median_ns as f64 * 0.5e-9;
    let offset_ms = best.offset_ns as f64 * 1e-6;
    let measured = format!(
        "{op}: {n} of {} exchanges with {key} answered: RTT min/median/max {:.2}/{:.2}/{:.2} ms; estimated \
         one-way latency {:.2} ms (half the median RTT); operator clock − site clock {:+.1} ms \
         (± {:.1} ms, best exchange)",
        o.clock_exchanges,
        rtts_ns[0] as f64 * 1e-6,
        median_ns as f64 * 1e-6,
        rtts_ns[n - 1] as f64 * 1e-6,
        one_way_s * 1e3,
        offset_ms,
        best.rtt_ns as f64 * 0.5e-6
    );
    const LATENCY_FIX: &str = "shorten the path (same LAN, a router nearer the cell, QUIC on \
lossy links); on a jittery WAN, raise intake.max_age_s above the lateness";
    // The stale gate is relative to the link (docs/CONTRACT.md §6.2): a steady latency drops
    // nothing; a command later than the median one-way latency by more than max_age is dropped.
    // Half the RTT spread above the median estimates how late commands come.
    let late_s = (rtts_ns[n - 1] - median_ns) as f64 * 0.5e-9;
    if late_s > max_age_s {
        return Line::new(
            WHAT,
            Outcome::Warn,
            format!(
                "{measured}: commands up to {:.0} ms later than the median would pass \
                 intake.max_age_s = {:.0} ms and be dropped as stale",
                late_s * 1e3,
                max_age_s * 1e3
            ),
            Some(LATENCY_FIX),
        );
    }
    match latency::speed_scale(Some(one_way_s)) {
        LatencyAction::Hold => Line::new(
            WHAT,
            Outcome::Fail,
            format!(
                "{measured}: above {:.0} ms the site holds",
                latency::HOLD_LATENCY_S * 1e3
            ),
            Some(LATENCY_FIX),
        ),
        LatencyAction::Scale(s) if s < 1.0 => Line::new(
            WHAT,
            Outcome::Warn,
            format!("{measured}: the site will scale speed to {s:.2}"),
            Some(LATENCY_FIX),
        ),
        LatencyAction::Scale(_) if offset_ms.abs() > 100.0 => Line::new(
            WHAT,
            Outcome::Warn,
            format!("{measured}: full speed; clocks differ by more than 100 ms"),
            Some(
                "the site corrects for the offset, but enable NTP (chrony, systemd-timesyncd) on both PCs so logs and recordings line up",
            ),
        ),
        LatencyAction::Scale(_) => Line::new(
            WHAT,
            Outcome::Pass,
            format!(
                "{measured}: ≤ {:.0} ms, full speed",
                latency::FULL_SPEED_LATENCY_S * 1e3
            ),
            None,
        ),
    }
}

#[cfg(test)]
mod tests {
    //! The force-monitoring line (pure: it reads only the configuration).
    use super::*;

    #[test]
    fn the_contact_line_names_the_mode_and_warns_without_a_force_source() {
        let mut cfg = SiteConfig::defaults().unwrap();
        let l = contact_line(&cfg);
        assert_eq!(l.outcome, Outcome::Pass, "{l:?}");
        assert!(l.detail.starts_with("mode stiffness"), "{l:?}");
        assert!(l.detail.contains("[1000.0, 1000.0, 1000.0] N/m"), "{l:?}");
        cfg.contact.mode = crate::pipeline::ContactMode::Off;
        assert!(contact_line(&cfg).detail.starts_with("mode off"));
        cfg.contact.mode = crate::pipeline::ContactMode::Stiffness;
        cfg.controller.kind = ControllerChoice::Melfa;
        cfg.controller.robot = Some(([192, 168, 0, 20], 10_000).into());
        assert_eq!(contact_line(&cfg).outcome, Outcome::Warn);
    }

    #[test]
    fn a_real_controller_without_an_ft_monitor_warns_that_force_monitoring_is_off() {
        let mut cfg = SiteConfig::defaults().unwrap();
        cfg.controller.kind = ControllerChoice::Melfa;
        cfg.controller.robot = Some(([192, 168, 0, 20], 10_000).into());
        let l = force_monitoring_line(&cfg);
        assert_eq!(l.outcome, Outcome::Warn, "{l:?}");
        assert!(
            l.detail
                .contains("force monitoring off (no F/T monitor configured)"),
            "{l:?}"
        );
        let mut r = Report::default();
        r.lines.push(l);
        assert!(!r.failed(), "a warning, not a failure");

        cfg.controller.ft_monitor = Some(([192, 168, 0, 21], 10_002).into());
        let l = force_monitoring_line(&cfg);
        assert_eq!(l.outcome, Outcome::Pass, "{l:?}");
        assert!(l.detail.contains("192.168.0.21:10002"), "{l:?}");
        assert!(l.detail.contains("50 ms"), "{l:?}");
    }

    #[test]
    fn the_measured_cycle_warns_past_two_percent_and_says_when_it_is_unknown() {
        let l = cycle_measured_line(3.5, None);
        assert_eq!(l.outcome, Outcome::Info, "{l:?}");
        assert!(l.detail.starts_with("not measured"), "{l:?}");
        // 32/9 ms against 3.5 ms configured: +1.6 %, within the tolerance.
        let l = cycle_measured_line(3.5, Some(32.0 / 9.0));
        assert_eq!(l.outcome, Outcome::Pass, "{l:?}");
        assert!(l.detail.contains("cycle_ms_measured 3.556 ms"), "{l:?}");
        assert!(l.detail.contains("+1.6 %"), "{l:?}");
        // A user-mechanical CR800 (7.11 ms) configured as 3.5 ms.
        let l = cycle_measured_line(3.5, Some(7.11));
        assert_eq!(l.outcome, Outcome::Warn, "{l:?}");
        assert!(l.fix.as_deref().unwrap_or("").contains("7.110"), "{l:?}");
        let l = cycle_measured_line(3.5, Some(3.5 * 0.975));
        assert_eq!(l.outcome, Outcome::Warn, "{l:?}");
    }

    #[test]
    fn the_median_period_needs_eight_intervals_and_refuses_an_answer_on_receipt() {
        let mut few = [3.5; 7];
        assert_eq!(median_period_ms(&mut few), None);
        let mut v = [3.5, 3.6, 3.4, 9.0, 3.5, 3.5, 0.1, 3.5, 3.5];
        assert_eq!(median_period_ms(&mut v), Some(3.5));
        let mut echo = [0.05; 20];
        assert_eq!(median_period_ms(&mut echo), None);
    }

    #[test]
    fn the_realtime_line_follows_the_policy_and_what_the_process_may_do() {
        let ctx = "root: false, RLIMIT_RTPRIO soft: 0";
        let l = realtime_line(RtPolicy::Auto, None, ctx);
        assert_eq!(l.outcome, Outcome::Pass, "{l:?}");
        assert!(l.detail.starts_with("realtime = \"auto\""), "{l:?}");
        let l = realtime_line(RtPolicy::Auto, Some("Operation not permitted"), ctx);
        assert_eq!(l.outcome, Outcome::Warn, "{l:?}");
        assert!(l.detail.contains("Operation not permitted"), "{l:?}");
        assert!(
            l.fix.as_deref().unwrap_or("").contains("LimitRTPRIO"),
            "{l:?}"
        );
        let l = realtime_line(RtPolicy::On, Some("Operation not permitted"), ctx);
        assert_eq!(l.outcome, Outcome::Fail, "{l:?}");
        let l = realtime_line(RtPolicy::Off, None, ctx);
        assert_eq!(l.outcome, Outcome::Info, "{l:?}");
        assert!(l.detail.contains(ctx), "{l:?}");
    }

    #[test]
    fn the_simulator_always_has_an_ft_source() {
        let cfg = SiteConfig::defaults().unwrap();
        let l = force_monitoring_line(&cfg);
        assert_eq!(l.outcome, Outcome::Pass, "{l:?}");
        assert!(l.detail.starts_with("on:"), "{l:?}");
    }
}
