//! `teleop-operator check`: the operator-PC preflight checklist (docs/DEPLOY.md).
//!
//! Owns the operator-side checks and their wording: each [`Line`] is PASS, INFO, WARN or FAIL,
//! with the fix for anything that does not pass; the binary prints the [`Report`] and exits
//! non-zero when [`Report::failed`].
//!
//! Must never: publish a `DeltaCommand` or an e-stop, declare this operator's liveliness token,
//! hold the lease longer than one acquire → (wait for the site's clock query) → release exchange
//! bounded by [`CheckSettings::max_hold`], or touch the lease while another agent with the same
//! operator id is connected (its release would take that agent's lease).
//!
//! Lines, in order:
//! - `config`: the file and overrides validated ([`config_error`] when they are not).
//! - `rosbridge`: the bind address is free (a bind test), unless rosbridge is off.
//! - `web` (only with `--web` / `[web] bind`): the page is built (`web/dist`), its address is
//!   free, and the `--web-tls` pair loads.
//! - `zenoh listen`: each `tcp/` or `tls/` listen endpoint is free.
//! - `zenoh connect`: a TCP connect to each `tcp/` or `tls/` connect endpoint; UDP-based ones
//!   (`quic/`, `udp/`) are not checked here (the site lines below show whether they work).
//! - `zenoh session`: the session opens (client mode fails here when no router answers).
//! - `site liveliness`: the token `teleop/{cell}/alive/site` shows up within
//!   [`CheckSettings::site_wait`].
//! - `site state`: from one `SiteStatus`; `fault` or `estop` warns (the site needs a reset).
//! - `latency`: the round trip of [`CheckSettings::samples`] queries of
//!   `teleop/{cell}/site/config` (after one warm-up query). Half the median RTT is reported as
//!   the *estimated* one-way latency and judged against the site's latency limits (docs/CONTRACT.md
//!   §6.2). It assumes a symmetric path and includes the site's reply time; once driving, the site
//!   measures the true one-way latency of every command with its clock sync.
//! - `lease`: acquire with the configured `lease.query_timeout_ms` on the configured lease key
//!   (`lease.keyed`: `teleop/{cell}/site/lease/{op}`, else `teleop/{cell}/site/lease`), then
//!   release at once; fails naming the holder if another operator has it, and with the site's
//!   reason if it refuses the form (a site with `lease.legacy_selector = false`).
//! - `clock sync`: while the lease was held, the site queried this agent's clock queryable
//!   `teleop/{cell}/operator/{op}/clock` (it syncs clocks with the lease holder only) and then
//!   reported `clock_synced`; plus the wall-clock offset estimated from `SiteStatus` stamps.

use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use serde_json::Value;
use teleop_protocol::keys::{LeaseAction, LeaseForm};
use teleop_protocol::messages::{ClockReply, LeaseReply, SiteState, SiteStatus};
use teleop_protocol::time::unix_now_ns;
use teleop_protocol::{Keys, decode_valid, encode};
use zenoh::Session;
use zenoh::bytes::Encoding;
use zenoh::sample::{Sample, SampleKind};

use crate::config::Config;
use crate::link::{self, ZenohSettings};

/// Full speed up to this one-way latency, s (mirrors the site's `pipeline::latency`,
/// docs/CONTRACT.md §6.2; the operator crate cannot depend on the site crate,
/// tests/tests/clients/operator_check.rs checks that the two agree).
pub const FULL_SPEED_LATENCY_S: f64 = 0.050;
/// The site's speed scale reaches [`MIN_SCALE`] at this one-way latency, s.
pub const MIN_SCALE_LATENCY_S: f64 = 0.300;
/// Above this one-way latency the site holds, s.
pub const HOLD_LATENCY_S: f64 = 0.500;
/// The lowest speed scale while driving.
pub const MIN_SCALE: f64 = 0.25;
/// The site's default stale gate (`intake.max_age_s`), s.
pub const DEFAULT_MAX_AGE_S: f64 = 0.150;

/// Fix for every line that needs a running site.
pub const SITE_FIX: &str = "start teleop-robot-site on the cell PC (systemctl start \
teleop-robot-site) with the same cell id, and point zenoh.connect at its listen endpoint (or at \
the router); firewalls must pass the Zenoh port (TCP 7447 by default)";

/// Fix for a rosbridge address in use.
pub const ROSBRIDGE_FIX: &str = "another program holds the port (a teleop-operator already \
running, or a ROS rosbridge_server): stop it, or choose another address with --rosbridge ADDR \
or rosbridge.bind (and the same port in Unity's RosConnector)";

pub use teleop_protocol::report::{Line, Outcome, Report};

/// The report of a configuration that did not load or validate (`error` names the file
/// or the key).
pub fn config_error(origin: &str, error: &str) -> Report {
    let mut r = Report::default();
    let detail = if error.contains(origin) {
        error.to_owned()
    } else {
        format!("{origin}: {error}")
    };
    r.push(
        "config",
        Outcome::Fail,
        detail,
        Some("fix the file or the key named above (teleop-operator print-config prints a complete valid file)"),
    );
    r
}

/// How long the check waits and how much it measures.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckSettings {
    /// Wait for the site's liveliness token.
    pub site_wait: Duration,
    /// Round trips measured for the latency line.
    pub samples: usize,
    /// Timeout of one latency probe (and of the diagnostic second lease query).
    pub probe_timeout: Duration,
    /// Timeout of one TCP connect to a Zenoh endpoint.
    pub connect_timeout: Duration,
    /// Longest time the lease is held while waiting for the site's clock query (also capped
    /// at 80 % of the site's lease TTL).
    pub max_hold: Duration,
}

impl Default for CheckSettings {
    fn default() -> Self {
        Self {
            site_wait: Duration::from_secs(3),
            samples: 10,
            probe_timeout: Duration::from_secs(2),
            connect_timeout: Duration::from_secs(1),
            max_hold: Duration::from_millis(800),
        }
    }
}

/// The speed scale the site applies at one-way latency `latency_s` (docs/CONTRACT.md §6.2), `None`
/// where it holds.
pub fn expected_speed_scale(latency_s: f64) -> Option<f64> {
    let l = latency_s.max(0.0);
    if l <= FULL_SPEED_LATENCY_S {
        Some(1.0)
    } else if l <= MIN_SCALE_LATENCY_S {
        let f = (l - FULL_SPEED_LATENCY_S) / (MIN_SCALE_LATENCY_S - FULL_SPEED_LATENCY_S);
        Some(1.0 - (1.0 - MIN_SCALE) * f)
    } else if l <= HOLD_LATENCY_S {
        Some(MIN_SCALE)
    } else {
        None
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// `(protocol, host:port)` of a Zenoh endpoint `proto/host:port[?meta][#config]`.
fn endpoint_addr(ep: &str) -> Option<(&str, &str)> {
    let (proto, rest) = ep.split_once('/')?;
    let hostport = rest.split(['?', '#']).next()?;
    Some((proto, hostport))
}

fn mode_str(m: link::Mode) -> &'static str {
    match m {
        link::Mode::Peer => "peer",
        link::Mode::Client => "client",
    }
}

fn is_tcp(proto: &str) -> bool {
    proto == "tcp" || proto == "tls"
}

/// Site status samples with their arrival time on this machine's wall clock.
type StatusLog = Arc<Mutex<Vec<(u64, SiteStatus)>>>;

/// Runs the checklist for `cfg` (already loaded and validated: that is the first line).
pub async fn run_check(cfg: &Config, origin: &str, s: &CheckSettings) -> Report {
    let mut r = Report::default();
    r.push(
        "config",
        Outcome::Pass,
        format!(
            "{origin} valid (operator {}, cell {}, zenoh {}, rosbridge {})",
            cfg.operator,
            cfg.cell,
            mode_str(cfg.zenoh.mode),
            cfg.rosbridge
                .as_ref()
                .map_or_else(|| "off".to_owned(), |b| b.bind.to_string())
        ),
        None,
    );
    rosbridge_line(cfg, &mut r);
    web_line(cfg, &mut r);
    let free_listen = endpoint_lines(&cfg.zenoh, s.connect_timeout, &mut r).await;

    let settings = ZenohSettings {
        listen: free_listen,
        ..cfg.zenoh.clone()
    };
    let session = match link::open_session(&settings).await {
        Ok(session) => session,
        Err(e) => {
            r.push(
                "zenoh session",
                Outcome::Fail,
                format!("cannot open: {e}"),
                Some("in client mode a router must answer on zenoh.connect; check zenoh.config_file (TLS certificates, user/password)"),
            );
            return r;
        }
    };
    r.push(
        "zenoh session",
        Outcome::Pass,
        format!("opened in {} mode", mode_str(settings.mode)),
        None,
    );
    site_lines(&session, cfg, s, &mut r).await;
    if let Err(e) = session.close().await {
        tracing::debug!(error = %e, "closing the check session failed");
    }
    r
}

fn rosbridge_line(cfg: &Config, r: &mut Report) {
    let Some(b) = &cfg.rosbridge else {
        r.push(
            "rosbridge",
            Outcome::Info,
            "off: port not checked".into(),
            None,
        );
        return;
    };
    match std::net::TcpListener::bind(b.bind) {
        Ok(_) => r.push(
            "rosbridge",
            Outcome::Pass,
            format!("{} is free", b.bind),
            None,
        ),
        Err(e) => r.push(
            "rosbridge",
            Outcome::Fail,
            format!("cannot bind {}: {e}", b.bind),
            Some(ROSBRIDGE_FIX),
        ),
    }
}

fn web_line(cfg: &Config, r: &mut Report) {
    let Some(w) = &cfg.web else {
        return;
    };
    if let Err(e) = crate::web::check_assets(&w.assets_dir) {
        let fix = format!(
            "run `{}` in the repository, or set [web] assets_dir",
            crate::web::BUILD_COMMAND
        );
        r.push("web", Outcome::Fail, e.to_string(), Some(&fix));
        return;
    }
    if let Some((cert, key)) = &w.tls
        && let Err(e) = crate::web::check_tls(cert, key)
    {
        r.push(
            "web",
            Outcome::Fail,
            e.to_string(),
            Some("give a PEM certificate chain and its private key (docs/WEB.md has an openssl line)"),
        );
        return;
    }
    match std::net::TcpListener::bind(w.bind) {
        Ok(_) => r.push(
            "web",
            Outcome::Pass,
            format!(
                "page built in {}; {} is free ({})",
                w.assets_dir.display(),
                w.bind,
                if w.tls.is_some() { "https" } else { "http" }
            ),
            None,
        ),
        Err(e) => r.push(
            "web",
            Outcome::Fail,
            format!("cannot bind {}: {e}", w.bind),
            Some("stop what holds the port, or choose another address with --web ADDR or web.bind"),
        ),
    }
}

/// Listen and connect lines; returns the listen endpoints the check session may use.
async fn endpoint_lines(z: &ZenohSettings, timeout: Duration, r: &mut Report) -> Vec<String> {
    let mut free = Vec::new();
    for ep in &z.listen {
        match endpoint_addr(ep) {
            Some((p, hp)) if is_tcp(p) => match std::net::TcpListener::bind(hp) {
                Ok(_) => {
                    r.push("zenoh listen", Outcome::Pass, format!("{ep} is free"), None);
                    free.push(ep.clone());
                }
                Err(e) => r.push(
                    "zenoh listen",
                    Outcome::Fail,
                    format!("{ep}: {e}"),
                    Some("another process holds the port (a teleop-operator already running?); change zenoh.listen"),
                ),
            },
            _ => r.push(
                "zenoh listen",
                Outcome::Warn,
                format!("{ep}: not checked (not TCP-based)"),
                None,
            ),
        }
    }
    for ep in &z.connect {
        let Some((_, hp)) = endpoint_addr(ep).filter(|(p, _)| is_tcp(p)) else {
            r.push(
                "zenoh connect",
                Outcome::Warn,
                format!(
                    "{ep}: not checked (UDP-based; the site lines below show whether it works)"
                ),
                None,
            );
            continue;
        };
        match tokio::time::timeout(timeout, tokio::net::TcpStream::connect(hp)).await {
            Ok(Ok(_)) => r.push(
                "zenoh connect",
                Outcome::Pass,
                format!("{ep} reachable (TCP connect)"),
                None,
            ),
            Ok(Err(e)) => r.push(
                "zenoh connect",
                Outcome::Fail,
                format!("{ep}: {e}"),
                Some("start the site or router there, or fix the address; check firewalls"),
            ),
            Err(_) => r.push(
                "zenoh connect",
                Outcome::Fail,
                format!("{ep}: no TCP answer within {:.0} ms", ms(timeout)),
                Some("the host is down or a firewall drops the port; fix the address or the firewall"),
            ),
        }
    }
    if z.listen.is_empty() && z.connect.is_empty() && !z.multicast {
        r.push(
            "zenoh connect",
            Outcome::Fail,
            "no connect endpoint, no listen endpoint and multicast off: the site cannot be found"
                .into(),
            Some("add zenoh.connect = [\"tcp/CELL_PC:7447\"] (or --connect)"),
        );
    }
    free
}

/// The site's effective configuration, as far as this check needs it.
#[derive(Debug, Clone, Copy)]
struct SiteTiming {
    lease_ttl: Duration,
    clock_sync_hz: f64,
}

impl SiteTiming {
    fn from_json(v: Option<&Value>) -> Self {
        let lease = v.and_then(|v| v.get("lease"));
        let ttl_ms = lease
            .and_then(|l| l.get("ttl_ms"))
            .and_then(Value::as_u64)
            .unwrap_or(1000);
        let hz = lease
            .and_then(|l| l.get("clock_sync_hz"))
            .and_then(Value::as_f64)
            .filter(|h| h.is_finite() && *h > 0.0)
            .unwrap_or(4.0);
        Self {
            lease_ttl: Duration::from_millis(ttl_ms),
            clock_sync_hz: hz,
        }
    }
}

async fn site_lines(session: &Session, cfg: &Config, s: &CheckSettings, r: &mut Report) {
    let keys = Keys::new(&cfg.cell);
    let statuses: StatusLog = Arc::new(Mutex::new(Vec::new()));
    let log = statuses.clone();
    let status_sub = session
        .declare_subscriber(keys.status())
        .callback(move |x: Sample| {
            let recv_ns = unix_now_ns();
            if let Ok(st) = decode_valid::<SiteStatus>(&x.payload().to_bytes()) {
                let mut l = lock(&log);
                if l.len() < 256 {
                    l.push((recv_ns, st.into_inner()));
                }
            }
        })
        .await;

    // Site liveliness.
    let t0 = Instant::now();
    let alive = wait_token(session, &keys.alive_site(), s.site_wait).await;
    if alive {
        r.push(
            "site liveliness",
            Outcome::Pass,
            format!(
                "{} visible after {:.0} ms",
                keys.alive_site(),
                ms(t0.elapsed())
            ),
            None,
        );
    } else {
        r.push(
            "site liveliness",
            Outcome::Fail,
            format!(
                "no token {} within {:.1} s",
                keys.alive_site(),
                s.site_wait.as_secs_f64()
            ),
            Some(SITE_FIX),
        );
    }

    // Site state, from the first status.
    if alive {
        let deadline = Instant::now() + Duration::from_secs(1);
        while lock(&statuses).is_empty() && Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        state_line(&keys, lock(&statuses).first().map(|x| &x.1), r);
    }

    // Latency.
    let (rtts, site_cfg) = probe_config(session, &keys.config(), s).await;
    let timing = SiteTiming::from_json(site_cfg.as_ref());
    latency_line(&keys, &rtts, s, r);

    // Lease, then clock sync while it is held.
    let best_rtt = rtts.iter().min().copied();
    let clock = lease_lines(session, cfg, &keys, s, timing, &statuses, r).await;
    clock_line(&keys, cfg, clock, best_rtt, &statuses, r);
    if let Ok(sub) = status_sub {
        let _ = sub.undeclare().await;
    }
}

/// Waits up to `wait` for a liveliness token on `key`.
async fn wait_token(session: &Session, key: &str, wait: Duration) -> bool {
    let Ok(sub) = session
        .liveliness()
        .declare_subscriber(key)
        .history(true)
        .await
    else {
        return false;
    };
    let seen = tokio::time::timeout(wait, async {
        while let Ok(x) = sub.recv_async().await {
            if x.kind() == SampleKind::Put {
                return true;
            }
        }
        false
    })
    .await
    .unwrap_or(false);
    let _ = sub.undeclare().await;
    seen
}

/// Whether a liveliness token on `key` is alive now.
async fn token_alive(session: &Session, key: &str, timeout: Duration) -> bool {
    let Ok(replies) = session.liveliness().get(key).timeout(timeout).await else {
        return false;
    };
    while let Ok(reply) = replies.recv_async().await {
        if reply.result().is_ok() {
            return true;
        }
    }
    false
}

fn state_line(keys: &Keys, st: Option<&SiteStatus>, r: &mut Report) {
    let Some(st) = st else {
        r.push(
            "site state",
            Outcome::Warn,
            format!("no SiteStatus on {} within 1 s", keys.status()),
            Some(&format!(
                "the site publishes status at ≥ 5 Hz: check that router ACLs pass {}",
                keys.site_all()
            )),
        );
        return;
    };
    let lease = st
        .lease
        .as_ref()
        .map_or_else(|| "free".to_owned(), |l| format!("held by {}", l.holder));
    let detail = format!(
        "{} (filter {}, controller {:?} {}, lease {lease})",
        st.state.as_str(),
        st.filter.as_str(),
        st.controller.kind,
        if st.controller.connected {
            "connected"
        } else {
            "not answering"
        },
    );
    match st.state {
        SiteState::Fault | SiteState::Estop => {
            let why = st
                .fault
                .as_ref()
                .map(|f| format!(" — {}: {}", f.code, f.message))
                .unwrap_or_default();
            r.push(
                "site state",
                Outcome::Warn,
                format!("{detail}{why}; commands are refused until it is reset"),
                Some(&format!(
                    "fix the cause, then reset: query {}/reset (docs/DEPLOY.md, controller \
                     setup step 6)",
                    keys.site_all().trim_end_matches("/*")
                )),
            );
        }
        _ => r.push("site state", Outcome::Pass, detail, None),
    }
}

/// One warm-up query of the site's config queryable, then `samples` timed ones. Returns the
/// round trips and the configuration JSON.
async fn probe_config(
    session: &Session,
    key: &str,
    s: &CheckSettings,
) -> (Vec<Duration>, Option<Value>) {
    let mut rtts = Vec::with_capacity(s.samples);
    let mut json = None;
    for i in 0..=s.samples {
        let t0 = Instant::now();
        let Some(bytes) = first_reply(session, key, s.probe_timeout).await else {
            break;
        };
        let rtt = t0.elapsed();
        if i == 0 {
            json = serde_json::from_slice::<Value>(&bytes).ok();
        } else {
            rtts.push(rtt);
        }
    }
    (rtts, json)
}

async fn first_reply(session: &Session, key: &str, timeout: Duration) -> Option<Vec<u8>> {
    let replies = session.get(key).timeout(timeout).await.ok()?;
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result() {
            return Some(sample.payload().to_bytes().into_owned());
        }
    }
    None
}

fn median(sorted: &[Duration]) -> Duration {
    match sorted.len() {
        0 => Duration::ZERO,
        n if n % 2 == 1 => sorted[n / 2],
        n => (sorted[n / 2 - 1] + sorted[n / 2]) / 2,
    }
}

const LATENCY_FIX: &str = "shorten the path (same LAN, a router nearer the cell, QUIC on lossy \
links); on a WAN, raise the site's intake.max_age_s above the one-way latency";

fn latency_line(keys: &Keys, rtts: &[Duration], s: &CheckSettings, r: &mut Report) {
    if rtts.is_empty() {
        r.push(
            "latency",
            Outcome::Fail,
            format!(
                "not measured: no reply from {} (timeout {:.0} ms)",
                keys.config(),
                ms(s.probe_timeout)
            ),
            Some(SITE_FIX),
        );
        return;
    }
    let mut sorted = rtts.to_vec();
    sorted.sort_unstable();
    let med = median(&sorted);
    let one_way_s = med.as_secs_f64() / 2.0;
    let measured = format!(
        "RTT min/median/max {:.2}/{:.2}/{:.2} ms over {} queries of {}; estimated one-way \
         latency {:.2} ms (half the median RTT, symmetric path assumed)",
        ms(sorted[0]),
        ms(med),
        ms(sorted[sorted.len() - 1]),
        sorted.len(),
        keys.config(),
        one_way_s * 1e3
    );
    match expected_speed_scale(one_way_s) {
        Some(_) if one_way_s <= FULL_SPEED_LATENCY_S => {
            r.push(
                "latency",
                Outcome::Pass,
                format!(
                    "{measured}: ≤ {:.0} ms, the site drives at full speed",
                    FULL_SPEED_LATENCY_S * 1e3
                ),
                None,
            );
        }
        Some(scale) => {
            // The site's stale gate is relative to the link (docs/CONTRACT.md §6.2): a steady
            // latency drops nothing; a command later than the median one-way latency by more than
            // max_age is dropped. Half the RTT spread above the median estimates that lateness.
            let late_s = (sorted[sorted.len() - 1].as_secs_f64() - med.as_secs_f64()) / 2.0;
            let stale = if late_s > DEFAULT_MAX_AGE_S {
                format!(
                    "; commands up to {:.0} ms later than the median would pass the site's \
                     default intake.max_age_s ({:.0} ms) and be dropped as stale",
                    late_s * 1e3,
                    DEFAULT_MAX_AGE_S * 1e3
                )
            } else {
                String::new()
            };
            r.push(
                "latency",
                Outcome::Warn,
                format!("{measured}: the site will scale speed to {scale:.2}{stale}"),
                Some(LATENCY_FIX),
            );
        }
        None => r.push(
            "latency",
            Outcome::Fail,
            format!(
                "{measured}: above {:.0} ms the site holds",
                HOLD_LATENCY_S * 1e3
            ),
            Some(LATENCY_FIX),
        ),
    }
}

/// What the lease step learnt about clock sync.
#[derive(Debug, Clone, Copy)]
enum ClockSeen {
    /// The lease was not held, so the site had no reason to query our clock.
    NotChecked,
    /// Held for `held`; the site's first clock query came `queried` after the grant, and a
    /// status with `clock_synced` for us followed if `synced`.
    Held {
        held: Duration,
        queried: Option<Duration>,
        synced: bool,
        sync_hz: f64,
    },
}

async fn lease_lines(
    session: &Session,
    cfg: &Config,
    keys: &Keys,
    s: &CheckSettings,
    timing: SiteTiming,
    statuses: &StatusLog,
    r: &mut Report,
) -> ClockSeen {
    let op = &cfg.operator;
    // Another agent with our id: its lease must not be touched.
    let holder_in_status = lock(statuses)
        .last()
        .and_then(|x| x.1.lease.as_ref().map(|l| l.holder.clone()));
    if token_alive(session, &keys.alive_operator(op), s.probe_timeout).await
        || holder_in_status.as_deref() == Some(op.as_str())
    {
        r.push(
            "lease",
            Outcome::Fail,
            format!(
                "an operator agent with id {op} is already connected to cell {} (or holds its \
                 lease): not acquiring, releasing would take its lease",
                cfg.cell
            ),
            Some("stop that teleop-operator first, or run the check with another --id"),
        );
        return ClockSeen::NotChecked;
    }

    // Our clock queryable, so the site's clock sync with the holder can be observed.
    let first_query: Arc<Mutex<Option<Instant>>> = Arc::new(Mutex::new(None));
    let fq = first_query.clone();
    let clock = session
        .declare_queryable(keys.clock(op))
        .callback(move |q| {
            lock(&fq).get_or_insert_with(Instant::now);
            let Ok(body) = encode(&ClockReply {
                t_ns: unix_now_ns(),
            }) else {
                return;
            };
            use zenoh::Wait;
            if let Err(e) = q
                .reply(q.key_expr().clone(), body)
                .encoding(Encoding::APPLICATION_JSON)
                .wait()
            {
                tracing::debug!(error = %e, "clock reply failed");
            }
        })
        .await;

    let timeout = cfg.link.query_timeout;
    let form = cfg.link.lease_form;
    let mut reply = link::lease_query(session, keys, form, op, LeaseAction::Acquire, timeout).await;
    let mut slow = None;
    if reply.is_none() {
        // Diagnose: does the site answer at all, only slower than the configured timeout?
        let t0 = Instant::now();
        reply = link::lease_query(
            session,
            keys,
            form,
            op,
            LeaseAction::Acquire,
            s.probe_timeout,
        )
        .await;
        slow = reply.as_ref().map(|_| t0.elapsed());
    }
    let seen = match reply {
        Some(LeaseReply { granted: true, .. }) => {
            let granted_at = Instant::now();
            let hold = s.max_hold.min(timing.lease_ttl.mul_f64(0.8));
            let synced =
                wait_clock_sync(op.as_str(), &first_query, statuses, granted_at + hold).await;
            let released = link::lease_query(
                session,
                keys,
                form,
                op,
                LeaseAction::Release,
                s.probe_timeout,
            )
            .await;
            let held = granted_at.elapsed();
            let queried = lock(&first_query).map(|t| t.saturating_duration_since(granted_at));
            lease_granted_line(cfg, keys, timeout, slow, held, released.as_ref(), r);
            ClockSeen::Held {
                held,
                queried,
                synced,
                sync_hz: timing.clock_sync_hz,
            }
        }
        Some(LeaseReply {
            holder: Some(h), ..
        }) if h != op.as_str() => {
            r.push(
                "lease",
                Outcome::Fail,
                format!("refused: the lease of cell {} is held by {h}", cfg.cell),
                Some(&format!(
                    "ask {h} to stop their teleop-operator (it releases on exit), or wait: the \
                     site frees the lease 1 s after its holder stops renewing"
                )),
            );
            ClockSeen::NotChecked
        }
        Some(other) => {
            let reason = other.reason.as_deref().unwrap_or("no reason given");
            // A site with lease.legacy_selector = false refuses the docs/CONTRACT.md §4 selector.
            let fix = if form == LeaseForm::Legacy && reason.contains("legacy_selector") {
                "set lease.keyed = true in operator.toml: this site answers only its keyed \
                 lease teleop/{cell}/site/lease/{op}"
            } else {
                "read the site's log (journalctl -u teleop-robot-site)"
            };
            r.push(
                "lease",
                Outcome::Fail,
                format!("refused: {reason}"),
                Some(fix),
            );
            ClockSeen::NotChecked
        }
        None => {
            // Through a router, an ACL that does not grant this identity the key also looks
            // like silence (docs/SECURITY.md).
            let acl = if cfg.zenoh.mode == link::Mode::Client {
                match form {
                    LeaseForm::Keyed => {
                        "; a router ACL must grant this identity query on its own lease key"
                    }
                    LeaseForm::Legacy => {
                        "; a secured router denies this key to everyone (set lease.keyed = true)"
                    }
                }
            } else {
                ""
            };
            r.push(
                "lease",
                Outcome::Fail,
                format!(
                    "no reply from {} (timeout {:.0} ms, after one at lease.query_timeout_ms){acl}",
                    keys.lease_key_in(form, op),
                    ms(s.probe_timeout)
                ),
                Some(SITE_FIX),
            );
            ClockSeen::NotChecked
        }
    };
    if let Ok(q) = clock {
        let _ = q.undeclare().await;
    }
    seen
}

/// Waits until the site has queried our clock and reported `clock_synced` with us as holder,
/// or `deadline`; returns whether the synced status was seen.
async fn wait_clock_sync(
    op: &str,
    first_query: &Mutex<Option<Instant>>,
    statuses: &StatusLog,
    deadline: Instant,
) -> bool {
    loop {
        let synced = lock(statuses)
            .iter()
            .any(|(_, st)| st.clock_synced && st.lease.as_ref().is_some_and(|l| l.holder == op));
        if (synced && lock(first_query).is_some()) || Instant::now() >= deadline {
            return synced;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

fn lease_granted_line(
    cfg: &Config,
    keys: &Keys,
    timeout: Duration,
    slow: Option<Duration>,
    held: Duration,
    released: Option<&LeaseReply>,
    r: &mut Report,
) {
    let op = &cfg.operator;
    if let Some(t) = slow {
        r.push(
            "lease",
            Outcome::Fail,
            format!(
                "granted to {op}, but only after {:.0} ms: more than lease.query_timeout_ms = \
                 {:.0}, so the agent would never see a grant (released again)",
                ms(t),
                ms(timeout)
            ),
            Some("raise lease.query_timeout_ms above the round trip to the site (and check the latency line)"),
        );
        return;
    }
    match released {
        Some(LeaseReply { granted: true, .. }) => r.push(
            "lease",
            Outcome::Pass,
            format!(
                "acquired as {op} and released after {:.0} ms; no command was sent",
                ms(held)
            ),
            None,
        ),
        _ => r.push(
            "lease",
            Outcome::Warn,
            format!(
                "acquired as {op}, but {} did not confirm the release; the site frees it when \
                 its TTL expires (1 s by default)",
                keys.lease_key_in(cfg.link.lease_form, op)
            ),
            Some("re-run the check; if it persists, read the site's log"),
        ),
    }
}

fn clock_line(
    keys: &Keys,
    cfg: &Config,
    seen: ClockSeen,
    best_rtt: Option<Duration>,
    statuses: &StatusLog,
    r: &mut Report,
) {
    let key = keys.clock(&cfg.operator);
    // Operator clock − site clock from status stamps: min(arrival − stamp) minus the one-way
    // latency estimated as half the best RTT.
    let offset = best_rtt.and_then(|rtt| {
        let min_gap = lock(statuses)
            .iter()
            .map(|(recv, st)| *recv as i128 - st.t_ns as i128)
            .min()?;
        Some((min_gap as f64 * 1e-9 - rtt.as_secs_f64() / 2.0, rtt))
    });
    let offset_text = offset.map_or_else(String::new, |(o, rtt)| {
        format!(
            "; operator clock − site clock ≈ {:+.1} ms (± {:.1} ms, from status stamps)",
            o * 1e3,
            ms(rtt) / 2.0
        )
    });
    let skewed = offset.is_some_and(|(o, _)| o.abs() > 0.1);
    const NTP: &str = "clocks differ by more than 100 ms: the site corrects for it, but enable \
NTP (chrony, systemd-timesyncd) on both PCs so logs and recordings line up";
    match seen {
        ClockSeen::NotChecked => r.push(
            "clock sync",
            Outcome::Warn,
            format!(
                "not checked: the site syncs clocks only with the lease holder, and the lease \
                 was not obtained{offset_text}"
            ),
            Some("fix the lease line, then re-run"),
        ),
        ClockSeen::Held {
            held,
            queried: None,
            sync_hz,
            ..
        } => r.push(
            "clock sync",
            Outcome::Fail,
            format!(
                "the site (clock sync at {sync_hz} Hz with the holder) did not query {key} during \
                 the {:.0} ms the lease was held; without clock sync it cannot judge command age \
                 and our commands move nothing (docs/CONTRACT.md §6.2)",
                ms(held)
            ),
            Some(&format!(
                "let the site's queries reach this PC: router ACLs must pass queries on {key} \
                 from the cell side"
            )),
        ),
        ClockSeen::Held {
            queried: Some(q),
            synced,
            ..
        } => {
            let synced_text = if synced {
                "and then reported clock_synced"
            } else {
                "but reported no clock_synced before the release"
            };
            let outcome = if synced && !skewed {
                Outcome::Pass
            } else {
                Outcome::Warn
            };
            let fix = if skewed {
                NTP
            } else {
                "re-run; if clock_synced never appears, read the site's log"
            };
            r.push(
                "clock sync",
                outcome,
                format!(
                    "the site queried {key} {:.0} ms after the grant {synced_text}{offset_text}",
                    ms(q)
                ),
                Some(fix),
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::RawConfig;

    #[test]
    fn speed_scale_matches_design() {
        assert_eq!(expected_speed_scale(0.0), Some(1.0));
        assert_eq!(expected_speed_scale(0.050), Some(1.0));
        let mid = expected_speed_scale(0.175).unwrap();
        assert!((mid - 0.625).abs() < 1e-9, "{mid}");
        assert_eq!(expected_speed_scale(0.4), Some(MIN_SCALE));
        assert_eq!(expected_speed_scale(0.501), None);
    }

    #[test]
    fn config_error_is_one_failed_line_naming_the_origin() {
        let r = config_error("x.toml", "input.rate_hz: bad");
        assert!(r.failed());
        assert_eq!(r.lines.len(), 1);
        assert_eq!(r.lines[0].detail, "x.toml: input.rate_hz: bad");
        let r = config_error("x.toml", "x.toml: line 3: bad");
        assert_eq!(
            r.lines[0].detail, "x.toml: line 3: bad",
            "origin not repeated"
        );
    }

    #[test]
    fn web_line_names_the_build_command_or_passes() {
        let dir = tempfile::tempdir().unwrap();
        let mut raw = RawConfig::default();
        raw.web.bind = Some("127.0.0.1:0".parse().unwrap());
        raw.web.assets_dir = Some(dir.path().to_owned());
        let cfg = Config::from_raw(raw).unwrap();
        let mut r = Report::default();
        web_line(&cfg, &mut r);
        let l = r.line("web").unwrap();
        assert_eq!(l.outcome, Outcome::Fail, "{l:?}");
        assert!(
            l.fix
                .as_deref()
                .unwrap()
                .contains(crate::web::BUILD_COMMAND),
            "{l:?}"
        );
        std::fs::write(dir.path().join("index.html"), "x").unwrap();
        std::fs::write(dir.path().join("app.js"), "x").unwrap();
        let mut r = Report::default();
        web_line(&cfg, &mut r);
        assert_eq!(r.line("web").unwrap().outcome, Outcome::Pass);
        let mut r = Report::default();
        web_line(&Config::from_raw(RawConfig::default()).unwrap(), &mut r);
        assert!(r.line("web").is_none(), "no line without --web");
    }

    #[test]
    fn endpoints_parse() {
        assert_eq!(
            endpoint_addr("tcp/127.0.0.1:7447#iface=lo"),
            Some(("tcp", "127.0.0.1:7447"))
        );
        assert_eq!(
            endpoint_addr("tls/router:7447?prio=1"),
            Some(("tls", "router:7447"))
        );
        assert_eq!(endpoint_addr("nonsense"), None);
    }

    #[test]
    fn median_of_even_and_odd() {
        let d = Duration::from_millis;
        assert_eq!(median(&[d(1), d(2), d(9)]), d(2));
        assert_eq!(median(&[d(1), d(3)]), d(2));
    }
}
