//! Security (docs/SECURITY.md): a Zenoh router with TLS and an ACL between a real
//! site and the test's operator and observer sessions, certificates made at test time
//! (rcgen). The router, site and client configurations are the files of configs/secure/ with
//! only the host directory (`/etc/teleop/`), the addresses and the credentials substituted,
//! so the documented recipe is the tested one.
//!
//! Checked, for mutual TLS and for TLS + user/password alike: a client without a CA-signed
//! certificate, or with wrong or missing credentials, never gets a session; an authenticated
//! observer reads everything but the video and may press the e-stop, but its commands (even forged under the
//! lease holder's id), lease queries, clock answers and liveliness tokens never reach the
//! site; a second operator cannot take the lease: his `acquire` is refused naming the holder,
//! and his attempts to release or acquire it under the holder's id — on her keyed lease key
//! `teleop/cell1/site/lease/alice` or with the docs/CONTRACT.md §4 selector `…/site/lease?op=alice`
//! — get no reply (the ACL grants each operator only its own lease key), so the holder keeps it;
//! the operator does move the arm.
//!
//! The cameras (docs/SECURITY.md "Video"): an operator receives the access units and may ask
//! for a keyframe, its draw reports reach the site; an observer gets no access unit (not
//! through `teleop/**` either), no keyframe reply, and its draw reports (its own or forged
//! under an operator's id) never reach the site — while it still reads the rest of the
//! feedback.
//!
//! Controls, so each of those can fail: without the ACL the same forgery drives the arm, the
//! site's `lease.legacy_selector = false` alone refuses the docs/CONTRACT.md §4 selector (naming
//! the keyed form), and a query on the holder's keyed lease key does release her lease — so the
//! ACL is what stops that; a site with the docs/CONTRACT.md §4 default (`legacy_selector =
//! true`) lets any operator release the holder's lease with `?op=alice;action=release` and take
//! it; and without the ACL the observer watches the video, gets keyframe replies, and every one
//! of its draw reports reaches the site.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use rcgen::{
    BasicConstraints, CertificateParams, CertifiedIssuer, DnType, ExtendedKeyUsagePurpose, IsCa,
    KeyPair, KeyUsagePurpose,
};
use teleop_operator::link::{Mode, ZenohSettings};
use teleop_protocol::camera::{CameraAttachment, CameraDrawn, KeyframeReply};
use teleop_protocol::keys::{LeaseAction, LeaseForm};
use teleop_protocol::messages::*;
use teleop_protocol::time::unix_now_ns;
use teleop_protocol::{decode, encode};
use teleop_robot_site::camera::CameraConfig;
use teleop_robot_site::config::{SiteConfig, ZenohMode};
use teleop_robot_site::site::RunningSite;
use teleop_tests::{ScriptedOperator, free_port};

/// The tests that run a site take turns: each has a control thread on a 3.5 ms cycle, and
/// the machine may have two cores.
static HEAVY: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// The host directory the example files name; certificates live in its `tls/`.
const HOST_DIR: &str = "/etc/teleop/";

/// The directory of the example configurations under test.
fn secure_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/secure")
}

/// A free UDP port on 127.0.0.1 (for quic/).
fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .and_then(|s| s.local_addr())
        .map(|a| a.port())
        .unwrap()
}

fn set(c: &mut zenoh::Config, key: &str, v: serde_json::Value) {
    c.insert_json5(key, &v.to_string())
        .unwrap_or_else(|e| panic!("{key}: {e}"));
}

/// configs/secure/operator.toml, validated.
fn secure_operator_config() -> teleop_operator::config::Config {
    let path = secure_dir().join("operator.toml");
    let text = std::fs::read_to_string(&path).unwrap();
    let raw = teleop_operator::config::RawConfig::from_toml(&text, &path).unwrap();
    teleop_operator::config::Config::from_raw(raw).unwrap()
}

/// The lease form configs/secure/operator.toml asks for (keyed: the only one its ACL grants).
fn secure_lease_form() -> LeaseForm {
    let form = secure_operator_config().link.lease_form;
    assert_eq!(
        form,
        LeaseForm::Keyed,
        "operator.toml: [lease] keyed = true"
    );
    form
}

/// The test password of a user.
fn password(user: &str) -> String {
    format!("{user}-pw-7f3a")
}

/// A certificate authority and the per-host directories (each one host's `/etc/teleop/`).
struct Pki {
    root: tempfile::TempDir,
    ca: CertifiedIssuer<'static, KeyPair>,
}

impl Pki {
    fn new(name: &str) -> Pki {
        let mut p = CertificateParams::new(Vec::<String>::new()).unwrap();
        p.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        p.distinguished_name.push(DnType::CommonName, name);
        p.key_usages = vec![
            KeyUsagePurpose::KeyCertSign,
            KeyUsagePurpose::CrlSign,
            KeyUsagePurpose::DigitalSignature,
        ];
        Pki {
            root: tempfile::tempdir().unwrap(),
            ca: CertifiedIssuer::self_signed(p, KeyPair::generate().unwrap()).unwrap(),
        }
    }

    /// `<host>/` with `tls/ca.pem` (this CA).
    fn host(&self, host: &str) -> PathBuf {
        let dir = self.root.path().join(host);
        std::fs::create_dir_all(dir.join("tls")).unwrap();
        std::fs::write(dir.join("tls/ca.pem"), self.ca.pem()).unwrap();
        dir
    }

    /// Issues `<host>/tls/<file>.pem` and `<file>-key.pem` with common name `cn`: a server
    /// certificate for `sans`, or a client certificate when `sans` is empty.
    fn issue(&self, host_dir: &Path, file: &str, cn: &str, sans: &[&str]) {
        let mut p =
            CertificateParams::new(sans.iter().map(|s| s.to_string()).collect::<Vec<_>>()).unwrap();
        p.distinguished_name.push(DnType::CommonName, cn);
        p.use_authority_key_identifier_extension = true;
        p.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        p.extended_key_usages = vec![if sans.is_empty() {
            ExtendedKeyUsagePurpose::ClientAuth
        } else {
            ExtendedKeyUsagePurpose::ServerAuth
        }];
        let key = KeyPair::generate().unwrap();
        let cert = p.signed_by(&key, &self.ca).unwrap();
        let tls = host_dir.join("tls");
        std::fs::write(tls.join(format!("{file}.pem")), cert.pem()).unwrap();
        std::fs::write(tls.join(format!("{file}-key.pem")), key.serialize_pem()).unwrap();
    }
}

/// `configs/secure/<name>` with `/etc/teleop/` replaced by `host_dir` and each `(from, to)` of
/// `more` applied (each must occur), written into `host_dir`; returns the written file.
fn substituted(name: &str, host_dir: &Path, more: &[(&str, String)]) -> PathBuf {
    let mut text = std::fs::read_to_string(secure_dir().join(name)).unwrap();
    assert!(text.contains(HOST_DIR), "{name} names no {HOST_DIR}");
    text = text.replace(HOST_DIR, &format!("{}/", host_dir.display()));
    for (from, to) in more {
        assert!(text.contains(from), "{name} has no {from}");
        text = text.replace(from, to);
    }
    let out = host_dir.join(name);
    std::fs::write(&out, text).unwrap();
    out
}

/// How clients prove who they are.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Auth {
    /// router-acl.json5: mutual TLS, the certificate's CN is the identity.
    Mtls,
    /// router-usrpwd.json5: TLS verifies the router, usrpwd the client.
    UsrPwd,
}

/// Identities the router knows (certificates are issued on demand; these are the users of
/// the usrpwd dictionary).
const USERS: [&str; 5] = ["cell1-site", "alice", "bob", "observer-1", "observer-2"];

/// A router from configs/secure/ on loopback tls/ and quic/.
struct Router {
    pki: Pki,
    auth: Auth,
    session: zenoh::Session,
    tls: String,
    quic: String,
}

impl Router {
    async fn start(auth: Auth, acl: bool) -> Router {
        let pki = Pki::new("teleop test CA");
        let dir = pki.host("router");
        pki.issue(&dir, "router", "router", &["127.0.0.1", "localhost"]);
        let file = match auth {
            Auth::Mtls => "router-acl.json5",
            Auth::UsrPwd => {
                let dict: String = USERS
                    .iter()
                    .map(|u| format!("{u}:{}\n", password(u)))
                    .collect();
                std::fs::write(dir.join("zenoh-users.txt"), dict).unwrap();
                "router-usrpwd.json5"
            }
        };
        let mut c = zenoh::Config::from_file(substituted(file, &dir, &[])).unwrap();
        let tls = format!("tls/127.0.0.1:{}", free_port());
        let quic = format!("quic/127.0.0.1:{}", free_udp_port());
        set(&mut c, "listen/endpoints", serde_json::json!([tls, quic]));
        if !acl {
            set(&mut c, "access_control/enabled", serde_json::json!(false));
        }
        let session = zenoh::open(c).await.expect("router starts");
        Router {
            pki,
            auth,
            session,
            tls,
            quic,
        }
    }

    /// The host directory of client `id` with its client config file (CN or user `id`).
    fn client_file(&self, id: &str) -> PathBuf {
        self.client_file_as(id, id, &password(id))
    }

    /// Same with explicit usrpwd credentials (ignored under mTLS).
    fn client_file_as(&self, id: &str, user: &str, pw: &str) -> PathBuf {
        let dir = self.pki.host(id);
        match self.auth {
            Auth::Mtls => {
                let site = id == "cell1-site";
                self.pki
                    .issue(&dir, if site { "site" } else { "client" }, id, &[]);
                let file = if site {
                    "site-client-tls.json5"
                } else {
                    "operator-client-tls.json5"
                };
                substituted(file, &dir, &[])
            }
            Auth::UsrPwd => substituted(
                "client-usrpwd.json5",
                &dir,
                &[
                    (r#"user: "alice""#, format!("user: {user:?}")),
                    (r#"password: "change-me""#, format!("password: {pw:?}")),
                ],
            ),
        }
    }

    /// A client config as the operator agent builds it: configs/secure/operator.toml's
    /// `[zenoh]` through `teleop_operator::link`, with `file` as its Zenoh config file and the
    /// test router's `endpoint`.
    fn client_config(file: PathBuf, endpoint: &str) -> zenoh::Config {
        let path = secure_dir().join("operator.toml");
        let text = std::fs::read_to_string(&path).unwrap();
        let raw = teleop_operator::config::RawConfig::from_toml(&text, &path).unwrap();
        let mut z = teleop_operator::config::Config::from_raw(raw)
            .unwrap()
            .zenoh;
        assert_eq!(z.mode, Mode::Client);
        assert!(!z.multicast && z.listen.is_empty());
        let named = z.config_file.as_ref().and_then(|f| f.file_name()).unwrap();
        assert!(
            ["operator-client-tls.json5", "client-usrpwd.json5"].contains(&named.to_str().unwrap()),
            "operator.toml names {named:?}"
        );
        z.connect = vec![endpoint.to_owned()];
        z.config_file = Some(file);
        teleop_operator::link::zenoh_config(&z).unwrap()
    }

    async fn client(&self, id: &str, endpoint: &str) -> zenoh::Session {
        zenoh::open(Self::client_config(self.client_file(id), endpoint))
            .await
            .unwrap_or_else(|e| panic!("{id} connects over {endpoint}: {e}"))
    }

    /// The site from configs/secure/cell.toml as a client of this router (over quic/), on
    /// the embedded simulator instead of the configured controller.
    async fn start_site(&self) -> RunningSite {
        self.start_site_with(&[]).await
    }

    /// [`Router::start_site`] with `cameras`.
    async fn start_site_with(&self, cameras: &[CameraConfig]) -> RunningSite {
        let mut cfg = SiteConfig::load(&secure_dir().join("cell.toml")).unwrap();
        assert_eq!(cfg.zenoh.mode, ZenohMode::Client);
        assert!(
            cfg.zenoh.listen.is_empty(),
            "a site listener bypasses the router"
        );
        assert!(!cfg.zenoh.multicast);
        assert_eq!(
            cfg.zenoh.config_file.as_deref(),
            Some(Path::new("/etc/teleop/site-client-tls.json5"))
        );
        assert!(
            !cfg.lease.legacy_selector,
            "cell.toml: [lease] legacy_selector = false"
        );
        cfg.controller = teleop_tests::site_defaults().unwrap().controller;
        cfg.zenoh.connect = vec![self.quic.clone()];
        cfg.zenoh.config_file = Some(self.client_file("cell1-site"));
        cfg.cameras = teleop_robot_site::camera::config::check_all(cameras).unwrap();
        teleop_robot_site::site::start(&cfg, BTreeMap::new())
            .await
            .expect("site starts behind the router")
    }
}

/// Collects the site's status and measured pose as an observer sees them.
struct Watch {
    status: Arc<Mutex<Option<SiteStatus>>>,
    ee: Arc<Mutex<Option<EePose>>>,
    _sub: zenoh::pubsub::Subscriber<()>,
}

impl Watch {
    async fn start(s: &zenoh::Session) -> Watch {
        let status = Arc::new(Mutex::new(None));
        let ee = Arc::new(Mutex::new(None));
        let (a, b) = (status.clone(), ee.clone());
        let sub = s
            .declare_subscriber("teleop/**")
            .callback(move |x| {
                let key = x.key_expr().as_str();
                if key.ends_with("/site/status") {
                    *a.lock().unwrap() = Some(decode(&x.payload().to_bytes()).unwrap());
                } else if key.ends_with("/site/ee_pose") {
                    *b.lock().unwrap() = Some(decode(&x.payload().to_bytes()).unwrap());
                }
            })
            .await
            .unwrap();
        let w = Watch {
            status,
            ee,
            _sub: sub,
        };
        w.wait_for(
            "status and pose at the observer",
            Duration::from_secs(10),
            |w| w.status().is_some() && w.ee.lock().unwrap().is_some(),
        )
        .await;
        w
    }

    fn status(&self) -> Option<SiteStatus> {
        self.status.lock().unwrap().clone()
    }

    fn measured(&self) -> [f64; 3] {
        self.ee.lock().unwrap().as_ref().unwrap().measured.p
    }

    async fn wait_for(&self, what: &str, timeout: Duration, f: impl Fn(&Watch) -> bool) {
        let t0 = Instant::now();
        while t0.elapsed() < timeout {
            if f(self) {
                return;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        panic!(
            "timed out waiting for {what}; last status {:?}",
            self.status()
        );
    }
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Sends `n` engaged commands (epoch 1) 11 ms apart, all with translation `p`.
async fn drive(op: &mut ScriptedOperator, n: usize, p: [f64; 3]) {
    for _ in 0..n {
        op.send(1, true, Delta { p, r: [0.0; 3] }, None)
            .await
            .unwrap();
        tokio::time::sleep(Duration::from_millis(11)).await;
    }
}

/// `n` commands of one epoch ramping from the origin to `p` (docs/CONTRACT.md §6.1: an epoch that
/// begins far from its origin is refused whoever sends it, so a forgery must ramp to be a real
/// threat, and only the defence under test may stop it).
async fn drive_ramp(op: &mut ScriptedOperator, n: usize, p: [f64; 3]) {
    for k in 1..=n {
        let f = k as f64 / n as f64;
        let d = Delta {
            p: [p[0] * f, p[1] * f, p[2] * f],
            r: [0.0; 3],
        };
        op.send(1, true, d, None).await.unwrap();
        tokio::time::sleep(Duration::from_millis(11)).await;
    }
}

/// One lease query on `selector` with a short timeout; `None` when no reply came.
async fn lease_get(s: &zenoh::Session, selector: &str) -> Option<LeaseReply> {
    let replies = s
        .get(selector)
        .timeout(Duration::from_millis(800))
        .await
        .unwrap();
    let reply = replies.recv_async().await.ok()?;
    Some(decode(&reply.result().ok()?.payload().to_bytes()).unwrap())
}

/// [`lease_get`] of every selector at once (a query that gets no reply costs its timeout once,
/// not once per selector).
async fn lease_gets<'a>(
    s: &zenoh::Session,
    selectors: &[&'a str],
) -> Vec<(&'a str, Option<LeaseReply>)> {
    let replies = futures_util::future::join_all(selectors.iter().map(|q| lease_get(s, q))).await;
    selectors.iter().copied().zip(replies).collect()
}

/// The lease holder in the site's status.
fn holder(site: &RunningSite) -> Option<String> {
    site.status().lease.map(|l| l.holder)
}

/// Whether `zenoh::open` of `c` fails (the router refused the client).
async fn refused(c: zenoh::Config) -> bool {
    match zenoh::open(c).await {
        Err(_) => true,
        Ok(s) => {
            s.close().await.unwrap();
            false
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mtls_refuses_clients_without_a_ca_signed_certificate() {
    let r = Router::start(Auth::Mtls, true).await;
    for ep in [&r.tls, &r.quic] {
        // Control: a CA-signed client certificate connects.
        let c = Router::client_config(r.client_file("observer-1"), ep);
        assert!(
            !refused(c).await,
            "a CA-signed client was refused over {ep}"
        );

        // No client certificate (`enable_mtls: false`: Zenoh then sends none).
        let mut c = Router::client_config(r.client_file("nobody"), ep);
        set(
            &mut c,
            "transport/link/tls/enable_mtls",
            serde_json::json!(false),
        );
        assert!(
            refused(c).await,
            "a client without a certificate got a session over {ep}"
        );
    }

    // A certificate with an operator's CN from another CA (trusting our router's CA).
    let rogue = Pki::new("rogue CA");
    let dir = rogue.host("rogue");
    rogue.issue(&dir, "client", "alice", &[]);
    std::fs::write(dir.join("tls/ca.pem"), r.pki.ca.pem()).unwrap();
    let file = substituted("operator-client-tls.json5", &dir, &[]);
    for ep in [&r.tls, &r.quic] {
        let c = Router::client_config(file.clone(), ep);
        assert!(
            refused(c).await,
            "a foreign-CA certificate got a session over {ep}"
        );
    }

    // A client that trusts only another CA refuses our router (it could be an impostor).
    let file = r.client_file("observer-2");
    std::fs::write(file.parent().unwrap().join("tls/ca.pem"), rogue.ca.pem()).unwrap();
    assert!(refused(Router::client_config(file, &r.tls)).await);

    // Plain TCP to the TLS port.
    let c = teleop_operator::link::zenoh_config(&ZenohSettings {
        mode: Mode::Client,
        connect: vec![r.tls.replace("tls/", "tcp/")],
        ..Default::default()
    })
    .unwrap();
    assert!(refused(c).await, "plain tcp got a session");

    // A router whose certificate is valid, from our CA, but not for the address connected to.
    let dir = r.pki.host("router-elsewhere");
    r.pki
        .issue(&dir, "router", "router", &["router.example.org"]);
    let mut c = zenoh::Config::from_file(substituted("router-acl.json5", &dir, &[])).unwrap();
    let other = format!("tls/127.0.0.1:{}", free_port());
    set(&mut c, "listen/endpoints", serde_json::json!([other]));
    let elsewhere = zenoh::open(c).await.unwrap();
    let c = Router::client_config(r.client_file("observer-1"), &other);
    assert!(
        refused(c).await,
        "verify_name_on_connect let a wrong name pass"
    );
    elsewhere.close().await.unwrap();
    r.session.close().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn usrpwd_refuses_wrong_or_missing_credentials() {
    let r = Router::start(Auth::UsrPwd, true).await;
    for ep in [&r.tls, &r.quic] {
        let c = Router::client_config(r.client_file("alice"), ep);
        assert!(
            !refused(c).await,
            "alice with her password was refused over {ep}"
        );
        let c = Router::client_config(r.client_file_as("a1", "alice", "wrong"), ep);
        assert!(refused(c).await, "a wrong password got a session over {ep}");
        let c = Router::client_config(r.client_file_as("a2", "mallory", "x"), ep);
        assert!(refused(c).await, "an unknown user got a session over {ep}");
        // No credentials at all: TLS (the router's certificate checks out) without usrpwd.
        let dir = r.pki.host("anonymous");
        let c = Router::client_config(substituted("operator-client-tls.json5", &dir, &[]), ep);
        let mut c = c;
        set(
            &mut c,
            "transport/link/tls/enable_mtls",
            serde_json::json!(false),
        );
        assert!(
            refused(c).await,
            "a client without credentials got a session over {ep}"
        );
    }
    r.session.close().await.unwrap();
}

/// How many replies the site gets to a clock query of `op` (each operator session that serves
/// `teleop/cell1/operator/{op}/clock`).
async fn clock_replies(site: &RunningSite, op: &str) -> usize {
    let replies = site
        .session()
        .get(format!("teleop/cell1/operator/{op}/clock"))
        // Count every reply (the default consolidation keeps one per key).
        .consolidation(zenoh::query::ConsolidationMode::None)
        .timeout(Duration::from_millis(500))
        .await
        .unwrap();
    let mut n = 0;
    while replies.recv_async().await.is_ok() {
        n += 1;
    }
    n
}

/// Whether a liveliness token under `key` becomes visible from `s` within `within`.
async fn token_seen(s: &zenoh::Session, key: &str, within: Duration) -> bool {
    let t0 = Instant::now();
    while t0.elapsed() < within {
        let replies = s
            .liveliness()
            .get(key)
            .timeout(Duration::from_millis(200))
            .await
            .unwrap();
        if replies.recv_async().await.is_ok() {
            return true;
        }
    }
    false
}

/// One router (with its ACL) and one site; the assertions of the security tests below.
///
/// Everything that carries a stream runs over quic/: in Zenoh 1.10.2 a tls/ link that reads
/// and writes at the same time can fail with "handshake not complete" and reconnect
/// (eclipse-zenoh/zenoh#2557, seen here within seconds), which would make the counts below
/// depend on luck. tls/ is checked for admission above and for reading here.
async fn only_the_operator_drives_and_anyone_stops(auth: Auth) {
    let _turn = HEAVY.lock().await;
    let r = Router::start(auth, true).await;
    let site = r.start_site().await;

    // An authenticated observer reads the site's feedback through the router (and a second
    // one over tls/).
    let observer = r.client("observer-1", &r.quic).await;
    let w = Watch::start(&observer).await;
    let start = w.measured();
    assert_eq!(w.status().unwrap().state, SiteState::Idle);
    drop(Watch::start(&r.client("observer-2", &r.tls).await).await);

    // (a) The operator agent's own lease loop, set up as configs/secure/operator.toml does it
    // (`[lease] keyed = true`; with bob's id, as his PC would run it), holds the lease through
    // the router and gives it back on close.
    {
        let mut cfg = secure_operator_config();
        cfg.operator = teleop_protocol::OperatorId::new("bob").unwrap();
        let session = r.client("bob", &r.quic).await;
        let link = teleop_operator::link::Link::start(
            session.clone(),
            &cfg.cell,
            &cfg.operator,
            &cfg.link,
            None,
        )
        .await
        .unwrap();
        let t0 = Instant::now();
        while !link.lease_held() && t0.elapsed() < Duration::from_secs(5) {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        assert!(link.lease_held(), "the agent never got its keyed lease");
        assert_eq!(holder(&site).as_deref(), Some("bob"));
        link.close().await;
        assert_eq!(holder(&site), None, "the agent's release");
        session.close().await.unwrap();
    }

    // The operator alice takes the lease.
    let alice_s = r.client("alice", &r.quic).await;
    let mut alice = ScriptedOperator::with_session(alice_s, "cell1", "alice")
        .await
        .unwrap()
        .with_lease_form(secure_lease_form());
    let lr = alice.lease(LeaseAction::Acquire).await.unwrap();
    assert!(lr.granted, "{lr:?}");
    let renewer = alice.spawn_renewer();
    tokio::time::sleep(Duration::from_millis(800)).await; // clock sync with alice

    // (b) The observer forges alice's commands (she holds the lease, so the site alone would
    // accept them: see the control test), sends commands under its own id, asks for the
    // lease and declares a liveliness token as an operator.
    let before = site.status().counters;
    {
        let mut forged = ScriptedOperator::with_session(observer.clone(), "cell1", "alice")
            .await
            .unwrap();
        drive_ramp(&mut forged, 60, [0.05, 0.0, 0.0]).await;
        let mut own = ScriptedOperator::with_session(observer.clone(), "cell1", "mallory")
            .await
            .unwrap();
        drive_ramp(&mut own, 20, [0.05, 0.0, 0.0]).await;
        // Its clock queryable under alice's key would race alice's answers to the site.
        assert_eq!(
            clock_replies(&site, "alice").await,
            1,
            "a forged clock answered"
        );
        for (q, lr) in lease_gets(
            &observer,
            &[
                "teleop/cell1/site/lease?op=mallory;action=acquire",
                "teleop/cell1/site/lease?op=alice;action=release",
                "teleop/cell1/site/lease/mallory?action=acquire",
                "teleop/cell1/site/lease/alice?action=release",
            ],
        )
        .await
        {
            assert!(
                lr.is_none(),
                "the observer's lease query {q} reached the site: {lr:?}"
            );
        }
        assert!(
            !token_seen(
                &alice.session,
                "teleop/cell1/alive/operator/mallory",
                Duration::from_millis(600)
            )
            .await,
            "the observer's operator liveliness token got through"
        );
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    let s = site.status();
    // None of it reached the site: not even counted as unauthorized or invalid.
    assert_eq!(s.counters.accepted, before.accepted, "{:?}", s.counters);
    assert_eq!(
        s.counters.unauthorized, before.unauthorized,
        "{:?}",
        s.counters
    );
    assert_eq!(s.counters.invalid, before.invalid, "{:?}", s.counters);
    assert_eq!(s.state, SiteState::Idle);
    assert_eq!(s.lease.as_ref().map(|l| l.holder.as_str()), Some("alice"));
    assert!(
        dist(w.measured(), start) < 1e-4,
        "the observer moved the arm"
    );

    // (c) bob, a genuine operator, cannot take the lease; his commands pass the ACL, reach
    // the site and are refused there.
    let bob_s = r.client("bob", &r.quic).await;
    let mut bob = ScriptedOperator::with_session(bob_s, "cell1", "bob")
        .await
        .unwrap()
        .with_lease_form(secure_lease_form());
    let rb = bob.lease(LeaseAction::Acquire).await.unwrap();
    assert!(!rb.granted, "{rb:?}");
    assert_eq!(rb.holder.as_deref(), Some("alice"), "{rb:?}");
    assert!(
        rb.reason.as_deref().unwrap_or("").contains("alice"),
        "{rb:?}"
    );
    drive_ramp(&mut bob, 20, [0.05, 0.0, 0.0]).await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let s = site.status();
    // Commands go with congestion control Drop (docs/CONTRACT.md §4): on a loaded machine the
    // router may drop one, so not all 20 need arrive; every one that does is refused.
    let refused = s.counters.unauthorized - before.unauthorized;
    assert!((15..=20).contains(&refused), "{:?}", s.counters);
    assert_eq!(s.counters.accepted, before.accepted, "{:?}", s.counters);
    assert!(dist(w.measured(), start) < 1e-4, "bob moved the arm");

    // (c') bob tries to take the lease by naming alice: release it on her lease key and with
    // the docs/CONTRACT.md §4 selector, acquire on both forms. The ACL lets him query only his own
    // key: everything else gets no reply, and the site refuses what reaches it.
    let attempts = lease_gets(
        &bob.session,
        &[
            "teleop/cell1/site/lease/alice?action=release",
            "teleop/cell1/site/lease?op=alice;action=release",
            "teleop/cell1/site/lease/alice?action=acquire",
            "teleop/cell1/site/lease?op=bob;action=acquire",
            "teleop/cell1/site/lease/bob?action=acquire",
            "teleop/cell1/site/lease/bob?op=alice;action=release",
            "teleop/cell1/site/lease/*?action=release",
        ],
    )
    .await;
    for (q, lr) in &attempts {
        assert!(
            lr.as_ref().is_none_or(|l| !l.granted),
            "bob's {q} was granted: {lr:?}"
        );
        let own_key = q.starts_with("teleop/cell1/site/lease/bob?");
        assert_eq!(lr.is_some(), own_key, "{q}: {lr:?}");
    }
    let own = attempts[4].1.as_ref().unwrap();
    assert_eq!(own.holder.as_deref(), Some("alice"), "{own:?}");
    let forged_op = attempts[5].1.as_ref().unwrap();
    assert!(
        forged_op.reason.as_deref().unwrap_or("").contains("op="),
        "{forged_op:?}"
    );
    let lr = alice.lease(LeaseAction::Renew).await.unwrap();
    assert!(lr.granted, "alice lost her lease to bob: {lr:?}");
    assert_eq!(holder(&site).as_deref(), Some("alice"));

    // (e) alice does move the arm: +3 cm in x, ramped, then held until it arrives (≤ 5 s).
    for k in 0..=90 {
        drive(&mut alice, 1, [0.03 * k as f64 / 90.0, 0.0, 0.0]).await;
    }
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(5) && (w.measured()[0] - start[0] - 0.03).abs() > 0.003
    {
        drive(&mut alice, 5, [0.03, 0.0, 0.0]).await;
    }
    let reached = w.measured();
    assert!(
        (reached[0] - start[0] - 0.03).abs() < 0.003,
        "arm at {reached:?} from {start:?}; {:?}",
        site.status()
    );
    assert!(site.status().counters.accepted > before.accepted + 50);

    // (d) The observer's e-stop stops the site and revokes the lease …
    let estop = EStop {
        source: "observer-1".into(),
        reason: "security test".into(),
        t_ns: unix_now_ns(),
    };
    observer
        .put("teleop/cell1/estop", encode(&estop).unwrap())
        .await
        .unwrap();
    w.wait_for("e-stop at the observer", Duration::from_secs(3), |w| {
        w.status()
            .is_some_and(|s| s.state == SiteState::Estop && s.lease.is_none())
    })
    .await;
    renewer.abort();
    let lr = alice.lease(LeaseAction::Renew).await.unwrap();
    assert!(!lr.granted, "lease revoked by the e-stop: {lr:?}");
    // … and the observer cannot reset it.
    let reset = observer
        .get("teleop/cell1/site/reset")
        .timeout(Duration::from_millis(800))
        .await
        .unwrap();
    assert!(
        reset.recv_async().await.is_err(),
        "the observer's reset reached the site"
    );
    assert_eq!(site.status().state, SiteState::Estop);
    assert_eq!(site.sim().unwrap().alarm(), None);

    // Closed, not just dropped, before the router goes: a client session left to its drop
    // has been seen to hold the test up for 10 s.
    for s in [&alice.session, &bob.session, &observer] {
        s.close().await.unwrap();
    }
    drop((alice, bob, w));
    site.shutdown().await.unwrap();
    r.session.close().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn mtls_acl_lets_only_the_operator_drive_and_anyone_stop() {
    only_the_operator_drives_and_anyone_stops(Auth::Mtls).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn usrpwd_acl_lets_only_the_operator_drive_and_anyone_stop() {
    only_the_operator_drives_and_anyone_stops(Auth::UsrPwd).await;
}

/// Control: the same router without its ACL. Authentication alone does not stop an observer
/// from forging the lease holder's commands: the site cannot tell them apart.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn without_the_acl_an_authenticated_observer_could_drive() {
    let _turn = HEAVY.lock().await;
    let r = Router::start(Auth::Mtls, false).await;
    let site = r.start_site().await;
    let observer = r.client("observer-1", &r.quic).await;
    let w = Watch::start(&observer).await;
    let start = w.measured();
    let alice_s = r.client("alice", &r.quic).await;
    let alice = ScriptedOperator::with_session(alice_s, "cell1", "alice")
        .await
        .unwrap()
        .with_lease_form(secure_lease_form());
    assert!(alice.lease(LeaseAction::Acquire).await.unwrap().granted);
    let renewer = alice.spawn_renewer();
    tokio::time::sleep(Duration::from_millis(800)).await;

    let before = site.status().counters;
    let mut forged = ScriptedOperator::with_session(observer.clone(), "cell1", "alice")
        .await
        .unwrap();
    drive_ramp(&mut forged, 90, [0.05, 0.0, 0.0]).await;
    assert_eq!(
        clock_replies(&site, "alice").await,
        2,
        "alice's and the forged clock"
    );
    let lr = lease_get(&observer, "teleop/cell1/site/lease/mallory?action=acquire").await;
    assert!(
        lr.as_ref().is_some_and(|l| !l.granted),
        "without the ACL the query reaches the site (and is refused there): {lr:?}"
    );
    let _own = ScriptedOperator::with_session(observer.clone(), "cell1", "mallory")
        .await
        .unwrap();
    assert!(
        token_seen(
            &alice.session,
            "teleop/cell1/alive/operator/mallory",
            Duration::from_secs(2)
        )
        .await
    );
    tokio::time::sleep(Duration::from_millis(300)).await;
    let s = site.status();
    let moved = dist(w.measured(), start);
    assert!(
        s.counters.accepted >= before.accepted + 80,
        "{:?}",
        s.counters
    );
    assert!(moved > 0.02, "forged commands moved the arm only {moved} m");
    eprintln!("without the ACL, forged commands moved the arm {moved:.4} m");

    // The lease without the ACL. cell.toml's legacy_selector = false alone refuses bob the
    // docs/CONTRACT.md §4 selector, naming the keyed form …
    let bob = r.client("bob", &r.quic).await;
    let lr = lease_get(&bob, "teleop/cell1/site/lease?op=alice;action=release")
        .await
        .expect("without the ACL the legacy query reaches the site");
    assert!(!lr.granted, "{lr:?}");
    let reason = lr.reason.as_deref().unwrap_or("");
    assert!(
        reason.contains("legacy_selector") && reason.contains("teleop/cell1/site/lease/ID"),
        "{lr:?}"
    );
    assert_eq!(holder(&site).as_deref(), Some("alice"));
    // … but nothing binds bob to his own lease key: naming alice's releases her lease. The
    // ACL is what stops this in the tests above.
    let lr = lease_get(&bob, "teleop/cell1/site/lease/alice?action=release")
        .await
        .unwrap();
    assert!(lr.granted, "{lr:?}");
    renewer.abort();
    let lr = alice.lease(LeaseAction::Renew).await.unwrap();
    assert!(!lr.granted, "{lr:?}");
    assert_eq!(holder(&site), None);

    for s in [&bob, &alice.session, &observer] {
        s.close().await.unwrap();
    }
    drop((alice, forged, w));
    site.shutdown().await.unwrap();
    r.session.close().await.unwrap();
}

/// Control for the lease: a site with the docs/CONTRACT.md §4 default (`lease.legacy_selector =
/// true`) and no ACL in the way (a peer site, no router). `bob` releases `alice`'s lease with
/// `?op=alice;action=release` and takes it: the theft that configs/secure/ stops.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn with_the_legacy_selector_any_operator_takes_the_lease() {
    let _turn = HEAVY.lock().await;
    assert!(SiteConfig::defaults().unwrap().lease.legacy_selector);
    let (site, ep) = teleop_tests::start_site().await.unwrap();
    let alice = ScriptedOperator::connect(&ep, "cell1", "alice")
        .await
        .unwrap();
    assert!(alice.lease(LeaseAction::Acquire).await.unwrap().granted);
    let bob = ScriptedOperator::connect(&ep, "cell1", "bob")
        .await
        .unwrap();
    let lr = lease_get(
        &bob.session,
        "teleop/cell1/site/lease?op=alice;action=release",
    )
    .await
    .unwrap();
    assert!(lr.granted, "{lr:?}");
    let lr = bob.lease(LeaseAction::Acquire).await.unwrap();
    assert!(lr.granted, "{lr:?}");
    let lr = alice.lease(LeaseAction::Renew).await.unwrap();
    assert!(!lr.granted, "{lr:?}");
    assert!(
        lr.reason.as_deref().unwrap_or("").contains("held by bob"),
        "{lr:?}"
    );
    assert_eq!(holder(&site).as_deref(), Some("bob"));
    drop((alice, bob));
    site.shutdown().await.unwrap();
}

/// The test camera: the `pattern` source, small and slow (the site's control thread shares the
/// machine), an IDR every 0.5 s.
fn small_camera() -> CameraConfig {
    CameraConfig {
        name: "front".into(),
        source: "pattern".into(),
        width: 320,
        height: 240,
        fps: 10,
        keyframe_s: 0.5,
        ..CameraConfig::sim_default()
    }
}

/// Access units seen by one session: how many, and the newest `seq`.
#[derive(Default)]
struct Frames {
    n: u64,
    last_seq: Option<u64>,
}

/// Counts the camera access units `s` receives on `key` (any key under
/// `teleop/cell1/site/camera/`).
async fn count_frames(
    s: &zenoh::Session,
    key: &str,
) -> (zenoh::pubsub::Subscriber<()>, Arc<Mutex<Frames>>) {
    let frames = Arc::new(Mutex::new(Frames::default()));
    let f = frames.clone();
    let sub = s
        .declare_subscriber(key)
        .callback(move |x| {
            let k = x.key_expr().as_str();
            if !k.starts_with("teleop/cell1/site/camera/") {
                return;
            }
            let seq = x.attachment().and_then(|a| {
                serde_json::from_slice::<CameraAttachment>(&a.to_bytes())
                    .ok()
                    .map(|a| a.seq)
            });
            let mut f = f.lock().unwrap();
            f.n += 1;
            f.last_seq = seq.or(f.last_seq);
        })
        .await
        .unwrap();
    (sub, frames)
}

/// The reply to a keyframe request from `s`; `None` when none came.
async fn keyframe(s: &zenoh::Session) -> Option<KeyframeReply> {
    let replies = s
        .get("teleop/cell1/site/camera/front/keyframe")
        .timeout(Duration::from_millis(800))
        .await
        .unwrap();
    let reply = replies.recv_async().await.ok()?;
    Some(decode(&reply.result().ok()?.payload().to_bytes()).unwrap())
}

/// Puts `n` draw reports of frame `seq` on `op`'s key from `s`.
async fn report_drawn(s: &zenoh::Session, op: &str, seq: u64, n: usize) {
    for _ in 0..n {
        let d = CameraDrawn {
            name: "front".into(),
            seq,
            t_drawn_ns: unix_now_ns(),
            t_received_ns: None,
        };
        s.put(
            format!("teleop/cell1/operator/{op}/camera_drawn"),
            encode(&d).unwrap(),
        )
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .await
        .unwrap();
    }
}

/// Draw reports the site holds for the `front` camera (its status window).
fn reports(site: &RunningSite) -> u64 {
    site.status()
        .camera_ms
        .and_then(|m| m.get("front").map(|l| l.n))
        .unwrap_or(0)
}

/// One router and a site with a camera: the operator `alice` watches, the observer does not
/// (with `acl`), or does (the control, without it).
async fn the_video_goes_to_viewers_only(auth: Auth, acl: bool) {
    let _turn = HEAVY.lock().await;
    let r = Router::start(auth, acl).await;
    let site = r.start_site_with(&[small_camera()]).await;
    let observer = r.client("observer-1", &r.quic).await;
    // The observer reads the rest of the feedback through teleop/** all along.
    let w = Watch::start(&observer).await;
    let (_wide, seen_wide) = count_frames(&observer, "teleop/**").await;
    let (_direct, seen_direct) = count_frames(&observer, "teleop/cell1/site/camera/front").await;
    // alice holds the lease, as an operator watching her arm does: the site knows her clock
    // offset, so her draw reports are judged whole (capture → drawn).
    let alice_op =
        ScriptedOperator::with_session(r.client("alice", &r.quic).await, "cell1", "alice")
            .await
            .unwrap()
            .with_lease_form(secure_lease_form());
    assert!(alice_op.lease(LeaseAction::Acquire).await.unwrap().granted);
    let renewer = alice_op.spawn_renewer();
    let alice = alice_op.session.clone();
    // The operator agent's own subscription key (docs/CONTRACT.md §4).
    let (_alice_sub, alice_seen) = count_frames(&alice, "teleop/cell1/site/camera/*").await;

    // Two seconds of video at 10 fps reach the operator (up to 15 s on a loaded machine); the
    // site syncs with alice's clock meanwhile.
    let t0 = Instant::now();
    while alice_seen.lock().unwrap().n < 20 && t0.elapsed() < Duration::from_secs(15) {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let (alice_n, seq) = {
        let f = alice_seen.lock().unwrap();
        (f.n, f.last_seq)
    };
    assert!(alice_n >= 20, "alice received {alice_n} access units");
    let seq = seq.expect("every access unit has its JSON attachment");
    let k = keyframe(&alice).await;
    assert!(k.is_some(), "alice's keyframe request got no reply");
    let observer_k = keyframe(&observer).await;

    // Draw reports: alice's own, then the observer's forged under her id and under its own.
    let before = reports(&site);
    report_drawn(&alice, "alice", seq, 3).await;
    report_drawn(&observer, "alice", seq, 5).await;
    report_drawn(&observer, "mallory", seq, 5).await;
    let want = before + if acl { 3 } else { 13 };
    let t0 = Instant::now();
    while reports(&site) < want && t0.elapsed() < Duration::from_secs(3) {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // Anything more on its way arrives within this; the status window is 5 s.
    tokio::time::sleep(Duration::from_millis(400)).await;
    let got = reports(&site) - before;
    let whole = site.status().camera_ms.map(|m| m["front"].whole_p50);
    let (wide, direct) = (seen_wide.lock().unwrap().n, seen_direct.lock().unwrap().n);
    assert_eq!(w.status().unwrap().state, SiteState::Idle);
    eprintln!(
        "acl {acl}: alice {alice_n} access units; observer {wide} (teleop/**), {direct} \
         (direct); draw reports at the site {got} (whole p50 {whole:?} ms); observer keyframe \
         reply {observer_k:?}"
    );
    assert!(
        whole.is_some_and(f64::is_finite),
        "alice's reports judged on the site clock: {whole:?}"
    );
    if acl {
        assert_eq!(
            wide, 0,
            "access units reached the observer through teleop/**"
        );
        assert_eq!(direct, 0, "the observer subscribed to the camera");
        assert!(
            observer_k.is_none(),
            "the observer's keyframe request: {observer_k:?}"
        );
        assert_eq!(got, 3, "only alice's draw reports reach the site");
    } else {
        // Control: the same router without the ACL gives the observer everything.
        assert!(wide > 0 && direct > 0, "{wide} / {direct}");
        assert!(observer_k.is_some(), "the observer's keyframe request");
        assert_eq!(got, 13, "every draw report reaches the site");
    }

    renewer.abort();
    for s in [&alice, &observer] {
        s.close().await.unwrap();
    }
    drop((alice_op, w));
    site.shutdown().await.unwrap();
    r.session.close().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn mtls_acl_gives_the_video_to_operators_only() {
    the_video_goes_to_viewers_only(Auth::Mtls, true).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn usrpwd_acl_gives_the_video_to_operators_only() {
    the_video_goes_to_viewers_only(Auth::UsrPwd, true).await;
}

/// Control: without the ACL an authenticated observer watches the cameras.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn without_the_acl_an_observer_watches_the_video() {
    the_video_goes_to_viewers_only(Auth::Mtls, false).await;
}
