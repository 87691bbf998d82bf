//! `teleop-robot-site check`: the cell-PC preflight checklist. Each line is pass, warn or fail,
//! with the fix for a failure. It never commands motion: the controller line sends Mxt NULL
//! packets only (no MOVE, no END), so running it next to a live arm is harmless.

use std::io::Write;
use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs, UdpSocket};
use std::time::Duration;

use crate::config::{ControllerChoice, SiteConfig};
use crate::melfa::packet::{self, Command, DataType, PACKET_LEN, Packet};
use crate::melfa::sim::{SimServer, SimServerConfig};

/// Outcome of one line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// Fine.
    Pass,
    /// Worth knowing; does not fail the check.
    Warn,
    /// Must be fixed; the check exits non-zero.
    Fail,
}

/// One checklist line.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Line {
    /// What was checked.
    pub what: String,
    /// Result.
    pub outcome: Outcome,
    /// What was seen.
    pub detail: String,
    /// How to fix a failure or warning.
    pub fix: Option<String>,
}

/// The whole checklist.
#[derive(Debug, Clone, Default)]
pub struct Report {
    /// Lines in order.
    pub lines: Vec<Line>,
}

impl Report {
    fn push(&mut self, what: &str, outcome: Outcome, detail: String, fix: Option<&str>) {
        self.lines.push(Line {
            what: what.to_owned(),
            outcome,
            detail,
            fix: fix.map(str::to_owned),
        });
    }

    /// Whether any line failed.
    pub fn failed(&self) -> bool {
        self.lines.iter().any(|l| l.outcome == Outcome::Fail)
    }

    /// Prints `PASS/WARN/FAIL what: detail` and the fix under it.
    pub fn print(&self, out: &mut impl Write) -> std::io::Result<()> {
        for l in &self.lines {
            let tag = match l.outcome {
                Outcome::Pass => "PASS",
                Outcome::Warn => "WARN",
                Outcome::Fail => "FAIL",
            };
            writeln!(out, "{tag}  {}: {}", l.what, l.detail)?;
            if let (Some(f), false) = (&l.fix, l.outcome == Outcome::Pass) {
                writeln!(out, "      fix: {f}")?;
            }
        }
        Ok(())
    }
}

/// Fix text for a controller that does not answer.
pub const CONTROLLER_FIX: &str = "check the controller IP and port (Mxt UDP 10000), that the PC's \
IP is the one in the program's Open \"ENET:<pc-ip>\", that the key switch is on AUTOMATIC and \
that the Mxt program (TELEOP.prg) is running";

/// Sends Mxt NULL packets to `addr` and waits for a reply; returns replies seen and the first
/// reply's round trip.
pub fn null_handshake(
    addr: SocketAddr,
    tries: u32,
    wait: Duration,
) -> std::io::Result<Option<Duration>> {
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

fn rt_available() -> (bool, String) {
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
    let ok = uid_root || rtprio.parse::<u32>().is_ok_and(|p| p > 0) || rtprio == "unlimited";
    (
        ok,
        format!("root: {uid_root}, RLIMIT_RTPRIO soft: {rtprio}"),
    )
}

fn endpoint_addr(ep: &str) -> Option<(String, String)> {
    let (proto, rest) = ep.split_once('/')?;
    let hostport = rest.split(['?', '#']).next()?;
    Some((proto.to_owned(), hostport.to_owned()))
}

/// Runs the checklist for `cfg` (already loaded and validated — that is the first line).
pub fn run_check(cfg: &SiteConfig, origin: &str) -> Report {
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
        ControllerChoice::Sim => match SimServer::spawn(SimServerConfig::loopback_ephemeral()) {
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
            Ok(Some(rtt)) => r.push(
                "controller",
                Outcome::Pass,
                format!(
                    "{kind} at {addr} answered the NULL handshake in {:.2} ms",
                    rtt.as_secs_f64() * 1e3
                ),
                None,
            ),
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
    for ep in &cfg.zenoh.listen {
        match endpoint_addr(ep) {
            Some((p, hp)) if p == "tcp" || p == "tls" => match TcpListener::bind(&hp) {
                Ok(_) => r.push("zenoh listen", Outcome::Pass, format!("{ep} is free"), None),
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

    // Real-time scheduling.
    let (rt_ok, detail) = rt_available();
    let outcome = match (rt_ok, cfg.controller.realtime) {
        (true, _) => Outcome::Pass,
        (false, false) => Outcome::Warn,
        (false, true) => Outcome::Fail,
    };
    r.push(
        "real-time",
        outcome,
        format!("SCHED_FIFO {}available ({detail})", if rt_ok { "" } else { "not " }),
        Some("run as a unit with LimitRTPRIO=90 and LimitMEMLOCK=infinity (deploy/), or set realtime = false"),
    );
    r
}
