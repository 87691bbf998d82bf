//! Network partitions, stalls and resets between the operator and the site: the
//! operator is a Zenoh client whose only link to the site runs through the fault proxy; the
//! site runs in this process on its embedded simulator and records every channel.
//!
//! Per-cycle data comes from the site's MCAP recording: the recorder writes one
//! `/site/joint_command` message per control cycle with the cycle counter `seq` (a sample the
//! recorder had to drop shows as a gap in `seq`; the step check then skips that pair, it never
//! spans two cycles). Zenoh's `joint_states` (100 Hz, one message per ~3 cycles) is too coarse
//! for per-cycle steps. The simulator's own `max_increment_rad` (every MOVE it accepted) and
//! alarm count are checked as well, and so are the site's counters.
//!
//! The four tests share the 2 cores badly, so they run one after another (a process-wide lock).

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use teleop_protocol::keys::LeaseAction;
use teleop_protocol::messages::*;
use teleop_protocol::time::unix_now_ns;
use teleop_protocol::{Keys, OperatorId, decode};
use teleop_robot_site::config::SiteConfig;
use teleop_robot_site::kinematics::Chain;
use teleop_robot_site::melfa::RV5AS_LIMITS;
use teleop_robot_site::site::RunningSite;
use teleop_tests::proxy::FaultProxy;
use teleop_tests::{ScriptedOperator, client_session_to, free_port};
use tokio::sync::watch;
use tokio::time::Instant;

const CELL: &str = "cell1";
/// Control cycle, s (the site default).
const CYCLE_S: f64 = 0.0035;
/// Command period of the scripted hand (90 Hz, as the operator agent).
const SEND_PERIOD: Duration = Duration::from_micros(11_111);

static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// The safety layer's per-cycle joint step limit: 90 % of each joint's speed limit × cycle.
fn step_limit_rad() -> [f64; 6] {
    RV5AS_LIMITS.max_vel_rad_s.map(|v| 0.9 * v * CYCLE_S)
}

/// Deterministic randomness for the cycles (SplitMix64).
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    fn chance(&mut self, p: f64) -> bool {
        self.uniform(0.0, 1.0) < p
    }
}

/// What the scripted hand does: a clutch epoch and a straight-line displacement since its
/// clutch-in, `vel · t` capped at `reach_m`.
#[derive(Debug, Clone, Copy)]
struct Hand {
    sending: bool,
    epoch: u64,
    engaged: bool,
    vel_m_s: [f64; 3],
    reach_m: f64,
    t0: Instant,
}

impl Hand {
    fn still() -> Self {
        Self {
            sending: false,
            epoch: 0,
            engaged: false,
            vel_m_s: [0.0; 3],
            reach_m: 0.0,
            t0: Instant::now(),
        }
    }

    fn moving(epoch: u64, vel_m_s: [f64; 3], reach_m: f64) -> Self {
        Self {
            sending: true,
            epoch,
            engaged: true,
            vel_m_s,
            reach_m,
            t0: Instant::now(),
        }
    }

    fn clutch_out(self) -> Self {
        Self {
            engaged: false,
            ..self
        }
    }

    fn delta_p(&self, now: Instant) -> [f64; 3] {
        let t = now.saturating_duration_since(self.t0).as_secs_f64();
        let d = self.vel_m_s.map(|v| v * t);
        let n = norm(&d);
        if n > self.reach_m && n > 0.0 {
            d.map(|x| x * self.reach_m / n)
        } else {
            d
        }
    }
}

fn norm(v: &[f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

fn dist(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    norm(&[a[0] - b[0], a[1] - b[1], a[2] - b[2]])
}

/// A command the hand sent: site-comparable wall time, seq, epoch.
#[derive(Debug, Clone, Copy)]
struct Sent {
    t_ns: u64,
    seq: u64,
}

/// Aborts its tasks when dropped (a failed test must not leave senders running).
struct Tasks(Vec<tokio::task::JoinHandle<()>>);

impl Drop for Tasks {
    fn drop(&mut self) {
        for t in &self.0 {
            t.abort();
        }
    }
}

/// Site + fault proxy + a scripted operator (client through the proxy) sending at 90 Hz
/// whatever [`Hand`] says, and renewing its lease every 250 ms without waiting for replies (acquiring it again when
/// the site refuses a renewal, as the operator agent does).
struct Rig {
    site: Option<RunningSite>,
    proxy: FaultProxy,
    hand: watch::Sender<Hand>,
    sent: Arc<Mutex<Vec<Sent>>>,
    session: zenoh::Session,
    chain: Chain,
    rec: PathBuf,
    _dir: tempfile::TempDir,
    _tasks: Tasks,
}

async fn lease_query(
    session: &zenoh::Session,
    keys: &Keys,
    op: &OperatorId,
    action: LeaseAction,
) -> Option<LeaseReply> {
    let replies = session
        .get(keys.lease_selector(op, action))
        .timeout(Duration::from_secs(1))
        .await
        .ok()?;
    let reply = replies.recv_async().await.ok()?;
    decode(&reply.result().ok()?.payload().to_bytes()).ok()
}

impl Rig {
    async fn start(op_name: &str) -> Rig {
        let dir = tempfile::tempdir().unwrap();
        let rec = dir.path().join("site.mcap");
        let port = free_port();
        let mut cfg = teleop_tests::site_defaults().unwrap();
        cfg.zenoh.listen = vec![format!("tcp/127.0.0.1:{port}")];
        cfg.zenoh.multicast = false;
        cfg.record = Some(rec.clone());
        let site = teleop_robot_site::site::start(&cfg, BTreeMap::new())
            .await
            .unwrap();
        let proxy = FaultProxy::start(format!("127.0.0.1:{port}").parse().unwrap())
            .await
            .unwrap();
        let session = client_session_to(&proxy.endpoint()).await.unwrap();
        let mut op = ScriptedOperator::with_session(session.clone(), CELL, op_name)
            .await
            .unwrap();
        let (keys, op_id) = (op.keys.clone(), op.op.clone());
        let r = lease_query(&session, &keys, &op_id, LeaseAction::Acquire)
            .await
            .unwrap();
        assert!(r.granted, "{r:?}");

        let (hand, hand_rx) = watch::channel(Hand::still());
        let sent = Arc::new(Mutex::new(Vec::new()));
        let log = sent.clone();
        let sender = tokio::spawn(async move {
            let mut tick = tokio::time::interval(SEND_PERIOD);
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
            loop {
                tick.tick().await;
                let h = *hand_rx.borrow();
                if !h.sending {
                    continue;
                }
                let delta = Delta {
                    p: h.delta_p(Instant::now()),
                    r: [0.0; 3],
                };
                let t_ns = unix_now_ns();
                if op.send(h.epoch, h.engaged, delta, None).await.is_ok() {
                    log.lock().unwrap().push(Sent { t_ns, seq: op.seq });
                }
            }
        });
        // As the operator agent: renew, and acquire again when the site says the lease is gone.
        let (s, k, o) = (session.clone(), keys.clone(), op_id.clone());
        let keeper = tokio::spawn(async move {
            let lost = Arc::new(std::sync::atomic::AtomicBool::new(false));
            loop {
                tokio::time::sleep(Duration::from_millis(250)).await;
                let (s, k, o, lost) = (s.clone(), k.clone(), o.clone(), lost.clone());
                tokio::spawn(async move {
                    let action = if lost.load(std::sync::atomic::Ordering::Relaxed) {
                        LeaseAction::Acquire
                    } else {
                        LeaseAction::Renew
                    };
                    if let Some(r) = lease_query(&s, &k, &o, action).await {
                        lost.store(!r.granted, std::sync::atomic::Ordering::Relaxed);
                    }
                });
            }
        });
        let rig = Rig {
            site: Some(site),
            proxy,
            hand,
            sent,
            session,
            chain: Chain::rv5as().unwrap(),
            rec,
            _dir: dir,
            _tasks: Tasks(vec![sender, keeper]),
        };
        // Clock sync needs a few samples before commands can be aged.
        rig.until(Duration::from_secs(5), "clock sync", |s| s.clock_synced)
            .await;
        rig
    }

    fn site(&self) -> &RunningSite {
        self.site.as_ref().unwrap()
    }

    fn status(&self) -> SiteStatus {
        self.site().status()
    }

    fn joints(&self) -> [f64; 6] {
        self.site().sim().unwrap().joints()
    }

    /// Tool position of the simulated arm's joints, m.
    fn tool_m(&self) -> [f64; 3] {
        let t = self.chain.fk_tool(&self.joints()).translation.vector;
        [t.x, t.y, t.z]
    }

    fn set(&self, h: Hand) {
        self.hand.send_replace(h);
    }

    /// The hand lets go of the clutch (same epoch, same displacement).
    fn clutch_out(&self) {
        self.hand.send_modify(|h| h.engaged = false);
    }

    /// A new clutch epoch `epoch`: the hand moves at `vel_m_s` until the tool has moved 20 mm
    /// (or 4 s pass), then lets go and the arm stops. Returns how far the tool moved, mm.
    async fn drive_new_epoch(&self, epoch: u64, vel_m_s: [f64; 3]) -> f64 {
        let p0 = self.tool_m();
        self.set(Hand::moving(epoch, vel_m_s, 0.03));
        self.until(Duration::from_secs(3), "the new epoch engages", |s| {
            s.state == SiteState::Engaged
        })
        .await;
        let t0 = Instant::now();
        while dist(&self.tool_m(), &p0) < 0.02 && t0.elapsed() < Duration::from_secs(4) {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        let moved_mm = dist(&self.tool_m(), &p0) * 1e3;
        self.clutch_out();
        self.until(Duration::from_secs(3), "stopped after clutch-out", |s| {
            s.state == SiteState::Stopped
        })
        .await;
        moved_mm
    }

    /// Polls the site status every 2 ms until `pred` holds and returns the time it took (a
    /// starved test thread can miss a state as short as a hold's braking; exact times come from
    /// the recording); past
    /// `within`, panics naming `what`, the states seen while waiting and the status.
    async fn until(
        &self,
        within: Duration,
        what: &str,
        pred: impl Fn(&SiteStatus) -> bool,
    ) -> Duration {
        let t0 = Instant::now();
        let mut states: Vec<(f64, SiteState)> = Vec::new();
        while t0.elapsed() < within {
            let s = self.status();
            if pred(&s) {
                return t0.elapsed();
            }
            if states.last().is_none_or(|x| x.1 != s.state) {
                states.push((t0.elapsed().as_secs_f64(), s.state));
            }
            tokio::time::sleep(Duration::from_millis(2)).await;
        }
        let sim = self.site().sim().unwrap();
        panic!(
            "not {what} within {within:?}; states seen {states:?}; status {:?}; simulator \
             alarm {:?}, {:?}",
            self.status(),
            sim.alarm(),
            sim.stats()
        );
    }

    /// Seqs the hand sent with wall time in `[from_ns, to_ns)`.
    fn sent_between(&self, from_ns: u64, to_ns: u64) -> Vec<u64> {
        self.sent
            .lock()
            .unwrap()
            .iter()
            .filter(|s| s.t_ns >= from_ns && s.t_ns < to_ns)
            .map(|s| s.seq)
            .collect()
    }

    /// Stops the hand, checks the simulator, shuts the site down and reads the recording.
    async fn finish(mut self) -> Recording {
        self.set(Hand::still());
        let site = self.site.take().unwrap();
        let sim = site.sim().unwrap();
        let (stats, alarm) = (sim.stats(), sim.alarm());
        let status = site.status();
        let _ = self.session.close().await;
        site.shutdown().await.unwrap();
        let mut r = read_recording(&self.rec, &self.chain);
        r.sim_stats = Some(stats);
        r.alarm = alarm.map(|a| format!("{a:?}"));
        r.status = Some(status);
        r
    }
}

/// One control cycle from the recording.
#[derive(Debug, Clone, Copy)]
struct Cycle {
    t_ns: u64,
    seq: u64,
    q_cmd: [f64; 6],
    /// Tool position of `q_cmd`, m.
    p_cmd: [f64; 3],
}

#[derive(Debug, Default)]
struct Recording {
    cycles: Vec<Cycle>,
    /// Measured joints per cycle: `(t_ns, tool position m)`.
    measured: Vec<(u64, [f64; 3])>,
    /// Operator target per cycle while engaged: `(t_ns, position m)`.
    targets: Vec<(u64, [f64; 3])>,
    /// Commands received: `(log time, seq, epoch)`.
    cmds: Vec<(u64, u64, u64)>,
    /// Rejected commands: `(log time, seq, code)`.
    rejects: Vec<(u64, Option<u64>, String)>,
    /// Events: `(log time, code)`.
    events: Vec<(u64, String)>,
    sim_stats: Option<teleop_robot_site::melfa::sim::SimStats>,
    alarm: Option<String>,
    status: Option<SiteStatus>,
}

fn read_recording(path: &Path, chain: &Chain) -> Recording {
    let buf = std::fs::read(path).unwrap();
    let mut r = Recording::default();
    let vec6 =
        |v: &serde_json::Value| -> [f64; 6] { std::array::from_fn(|i| v[i].as_f64().unwrap()) };
    let tool = |q: &[f64; 6]| {
        let t = chain.fk_tool(q).translation.vector;
        [t.x, t.y, t.z]
    };
    for m in mcap::MessageStream::new(&buf).unwrap() {
        let m = m.unwrap();
        let t = m.log_time;
        let topic = m.channel.topic.as_str();
        if !matches!(
            topic,
            "/site/joint_command"
                | "/site/joint_states"
                | "/site/target"
                | "/operator/cmd"
                | "/site/rejects"
                | "/site/events"
        ) {
            continue;
        }
        let j: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
        match topic {
            "/site/joint_command" => {
                let q_cmd = vec6(&j["position"]);
                r.cycles.push(Cycle {
                    t_ns: t,
                    seq: j["seq"].as_u64().unwrap(),
                    q_cmd,
                    p_cmd: tool(&q_cmd),
                });
            }
            "/site/joint_states" => r.measured.push((t, tool(&vec6(&j["position"])))),
            "/site/target" => {
                let p = &j["pose"]["position"];
                let g = |k: &str| p[k].as_f64().unwrap();
                r.targets.push((t, [g("x"), g("y"), g("z")]));
            }
            "/operator/cmd" => {
                r.cmds
                    .push((t, j["seq"].as_u64().unwrap(), j["epoch"].as_u64().unwrap()))
            }
            "/site/rejects" => {
                r.rejects
                    .push((t, j["seq"].as_u64(), j["code"].as_str().unwrap().to_owned()))
            }
            "/site/events" => r.events.push((t, j["code"].as_str().unwrap().to_owned())),
            _ => {}
        }
    }
    for v in [&mut r.measured, &mut r.targets] {
        v.sort_by_key(|x| x.0);
    }
    r.cycles.sort_by_key(|c| c.seq);
    r.cmds.sort_by_key(|c| c.0);
    r.events.sort_by_key(|e| e.0);
    r
}

impl Recording {
    /// Largest per-cycle joint step (consecutive cycles only), per joint.
    fn max_step_rad(&self) -> [f64; 6] {
        let mut m = [0.0f64; 6];
        for w in self.cycles.windows(2) {
            if w[1].seq != w[0].seq + 1 {
                continue;
            }
            for (i, mi) in m.iter_mut().enumerate() {
                *mi = mi.max((w[1].q_cmd[i] - w[0].q_cmd[i]).abs());
            }
        }
        m
    }

    /// Cycles the recorder had to drop (gaps in `seq`).
    fn cycle_gaps(&self) -> u64 {
        self.cycles
            .windows(2)
            .map(|w| w[1].seq.saturating_sub(w[0].seq + 1))
            .sum()
    }

    /// Largest joint change between `from_ns` and `to_ns` relative to the first cycle there,
    /// for a window that starts with the arm not engaged (stopped or holding). The window also
    /// ends at the first engaged cycle in it: a cycle is stamped when it begins and a command
    /// when the network thread receives it, so a cycle that began just before a command's
    /// receipt can still take it from the inbox and engage on it (CI saw a 2e-5 rad first step
    /// of the next epoch counted as motion "while stopped").
    fn motion_between_rad(&self, from_ns: u64, to_ns: u64) -> f64 {
        let engaged_ns = self
            .targets
            .iter()
            .find(|t| t.0 >= from_ns)
            .map_or(u64::MAX, |t| t.0);
        // Only that race: the engaging cycle took the command from the inbox after its receipt,
        // so the cycle after it began after the receipt. An arm that engaged earlier (a cycle
        // after the engaging one still stamped before the command arrived) fails.
        if let Some(next) = self.cycles.iter().find(|c| c.t_ns > engaged_ns)
            && engaged_ns < to_ns
        {
            assert!(
                next.t_ns > to_ns,
                "engaged at {engaged_ns}, before the command at {to_ns} that allows it \
                 (the next cycle began at {})",
                next.t_ns
            );
        }
        let to_ns = to_ns.min(engaged_ns);
        let w: Vec<&Cycle> = self
            .cycles
            .iter()
            .filter(|c| c.t_ns >= from_ns && c.t_ns < to_ns)
            .collect();
        let Some(first) = w.first() else {
            return 0.0;
        };
        w.iter()
            .flat_map(|c| (0..6).map(move |i| (c.q_cmd[i] - first.q_cmd[i]).abs()))
            .fold(0.0, f64::max)
    }

    /// Receipt times of the first command of each clutch epoch (the site engages at the next
    /// cycle; its `engaged` event is logged up to a publisher tick later, so event times
    /// cannot bound "before the new epoch").
    fn epoch_starts(&self) -> Vec<u64> {
        let mut last = None;
        let mut v = Vec::new();
        for c in &self.cmds {
            if last.is_none_or(|e| c.2 > e) {
                v.push(c.0);
                last = Some(c.2);
            }
        }
        v
    }

    fn cycle_at(&self, t_ns: u64) -> &Cycle {
        self.cycles
            .iter()
            .rev()
            .find(|c| c.t_ns <= t_ns)
            .unwrap_or(&self.cycles[0])
    }

    fn events_named(&self, code: &str) -> Vec<u64> {
        self.events
            .iter()
            .filter(|e| e.1 == code)
            .map(|e| e.0)
            .collect()
    }

    fn event_after(&self, code: &str, t_ns: u64) -> Option<u64> {
        self.events
            .iter()
            .find(|e| e.1 == code && e.0 >= t_ns)
            .map(|e| e.0)
    }

    /// The common safety checks: no alarm, no fault. Returns the largest joint step the
    /// controller received, for the report (the safety layer caps every step at 90 % of the
    /// speed limit and the driver's shaper at its own bound, so a bound on it would restate
    /// them; the simulator's alarm is what a step too large would trip).
    fn assert_safe(&self) -> [f64; 6] {
        eprintln!(
            "recording: {} cycles (seq {}..{}, {} not recorded), sim {:?}, alarm {:?}",
            self.cycles.len(),
            self.cycles.first().map_or(0, |c| c.seq),
            self.cycles.last().map_or(0, |c| c.seq),
            self.cycle_gaps(),
            self.sim_stats,
            self.alarm
        );
        assert_eq!(self.alarm, None, "simulator alarm");
        let sim = self.sim_stats.unwrap();
        assert_eq!(sim.alarms, 0, "{sim:?}");
        let st = self.status.as_ref().unwrap();
        assert_eq!(st.counters.faults, 0, "{st:?}");
        assert!(self.events_named("controller_alarm").is_empty());
        assert!(self.events_named("link_lost").is_empty());
        eprintln!(
            "largest recorded step {:.0} % of the safety layer's cap",
            frac(&self.max_step_rad()) * 100.0
        );
        assert!(self.cycles.len() > 300, "{} cycles", self.cycles.len());
        sim.max_increment_rad
    }
}

fn frac(step: &[f64; 6]) -> f64 {
    let lim = step_limit_rad();
    (0..6).map(|i| step[i] / lim[i]).fold(0.0, f64::max)
}

/// The arm, moving fast towards a target far ahead, loses its operator: it holds within
/// `hold_after`, brakes within the joint brake's model, does not alarm, and on heal nothing
/// moves until the operator clutches in again, although the old epoch's commands flow again.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn partition_mid_motion_holds_and_heal_needs_a_new_epoch() {
    let _serial = SERIAL.lock().await;
    let rig = Rig::start("part").await;
    let watchdog = SiteConfig::defaults().unwrap().pipeline.watchdog;
    let hold_after_s = watchdog.hold_after_s;

    // A fast hand: 250 mm along +y at 0.5 m/s; the arm follows at its speed limit.
    rig.set(Hand::moving(1, [0.0, 0.5, 0.0], 0.25));
    rig.until(Duration::from_secs(2), "engaged", |s| {
        s.state == SiteState::Engaged
    })
    .await;
    tokio::time::sleep(Duration::from_millis(350)).await;
    let accepted_before = rig.status().counters.accepted;
    let t_part = unix_now_ns();
    rig.proxy.ctl().blackhole();
    let to_hold = rig
        .until(Duration::from_secs(2), "holding after the partition", |s| {
            matches!(s.state, SiteState::Holding | SiteState::Stopped)
        })
        .await;
    let to_stop = rig
        .until(Duration::from_secs(3), "stopped after the hold", |s| {
            s.state == SiteState::Stopped
        })
        .await;
    let accepted_in_partition = rig.status().counters.accepted;
    // Heal after 0.6 s in all (shorter than the 1 s lease, which the hand renews).
    let elapsed = Duration::from_nanos(unix_now_ns() - t_part);
    tokio::time::sleep(Duration::from_millis(600).saturating_sub(elapsed)).await;
    let q_rest = rig.joints();
    let t_heal = unix_now_ns();
    rig.proxy.ctl().heal();

    // The old epoch's commands flow again for 1 s: nothing may move.
    tokio::time::sleep(Duration::from_millis(1000)).await;
    let st = rig.status();
    assert_eq!(st.state, SiteState::Stopped, "{st:?}");
    let moved = (0..6)
        .map(|i| (rig.joints()[i] - q_rest[i]).abs())
        .fold(0.0, f64::max);
    assert!(
        moved < 1e-6,
        "moved {moved} rad after heal on the old epoch"
    );
    assert_eq!(
        st.counters.accepted, accepted_in_partition,
        "an old-epoch command was accepted after heal"
    );
    let t_new = unix_now_ns();

    // A new clutch epoch drives again (from the measured pose, no jump).
    let moved_new_mm = rig.drive_new_epoch(2, [0.0, -0.1, 0.0]).await;
    let rec = rig.finish().await;
    let max_step = rec.assert_safe();
    assert!(moved_new_mm >= 20.0, "new epoch moved {moved_new_mm:.1} mm");

    // From the recording: when the last command arrived, when the site held, where it rested.
    let t_last = rec
        .cmds
        .iter()
        .rev()
        .find(|c| c.0 < t_part + 50_000_000)
        .map(|c| c.0)
        .unwrap();
    assert!(
        rec.cmds.iter().all(|c| c.0 < t_last + 1 || c.0 >= t_heal),
        "a command reached the site during the partition"
    );
    let t_hold = rec.event_after("command_timeout", t_part).unwrap();
    let t_stopped = rec.event_after("stopped", t_hold).unwrap();
    // On the control cycle's own clock (the recorded cycles' stamps, not this test's): the
    // hold is the first cycle after the last command that is no longer engaged (it has no
    // target), and the watchdog trips on the first cycle at least `hold_after` after the cycle
    // that accepted that command. Which cycle that was is known to within one either way of
    // the first to begin after its receipt stamp: one that began just before can still take
    // it from the inbox, and the stamp is taken before the command is decoded and queued.
    let engaged_at = |c: &Cycle| rec.targets.binary_search_by_key(&c.t_ns, |x| x.0).is_ok();
    let hold_i = rec
        .cycles
        .iter()
        .position(|c| c.t_ns > t_last && !engaged_at(c))
        .unwrap();
    let (pre_hold, at_hold) = (rec.cycles[hold_i - 1], rec.cycles[hold_i]);
    assert_eq!(pre_hold.seq + 1, at_hold.seq, "a cycle missing at the hold");
    let after_last = rec.cycles.iter().position(|c| c.t_ns >= t_last).unwrap();
    let hold_after_ns = (hold_after_s * 1e9).round() as u64;
    let trips_from = |acc: &Cycle| {
        at_hold.t_ns - acc.t_ns >= hold_after_ns && pre_hold.t_ns - acc.t_ns < hold_after_ns
    };
    let accepting = &rec.cycles[after_last - 1..=after_last + 1];
    assert!(
        accepting.iter().any(trips_from),
        "the hold came {} cycles after the first cycle after the last command, not at \
         hold_after ({hold_after_s} s = {:.1} cycles): hold cycle {} ns, the one before {} ns, \
         candidates {:?} ns after the receipt",
        at_hold.seq - rec.cycles[after_last].seq,
        hold_after_s / CYCLE_S,
        at_hold.t_ns as i64 - t_last as i64,
        pre_hold.t_ns as i64 - t_last as i64,
        accepting
            .iter()
            .map(|c| c.t_ns as i64 - t_last as i64)
            .collect::<Vec<_>>()
    );
    let hold_delay_s = (at_hold.t_ns - accepting[0].t_ns) as f64 * 1e-9;
    // Braking: counted in cycles from the hold to the `stopped` event's cycle (the event is
    // logged up to a publisher tick late, which only adds cycles).
    let brake_cycles = rec.cycle_at(t_stopped).seq - at_hold.seq;
    let brake_s = brake_cycles as f64 * CYCLE_S;
    let at_last = *rec.cycle_at(t_last);
    let at_rest = *rec.cycle_at(t_heal);
    let before = rec
        .cycles
        .iter()
        .find(|c| c.seq + 10 == at_last.seq)
        .unwrap();
    let v_m_s = dist(&at_last.p_cmd, &before.p_cmd) / (10.0 * CYCLE_S);
    let hold_mm = dist(&at_rest.p_cmd, &at_last.p_cmd) * 1e3;
    let meas = |t: u64| rec.measured.iter().rev().find(|m| m.0 <= t).unwrap().1;
    let hold_meas_mm = dist(&meas(t_heal), &meas(t_last)) * 1e3;
    let target = rec.targets.iter().rev().find(|x| x.0 <= t_last).unwrap().1;
    let free_mm = dist(&target, &at_last.p_cmd) * 1e3;
    let free_meas_mm = dist(&target, &meas(t_last)) * 1e3;
    // The braking model from the state at the hold (its first cycle).
    let v_hold_m_s = dist(&at_hold.p_cmd, &pre_hold.p_cmd) / CYCLE_S;
    let t_b_s = (0..6)
        .map(|i| {
            (at_hold.q_cmd[i] - pre_hold.q_cmd[i]).abs()
                / CYCLE_S
                / (watchdog.brake_acc_frac * RV5AS_LIMITS.max_acc_rad_s2[i])
        })
        .fold(0.0, f64::max);
    let brake_model_mm = v_hold_m_s * (watchdog.brake_ramp_s + t_b_s / 2.0 + 2.0 * CYCLE_S) * 1e3;
    let brake_after_mm = dist(&at_rest.p_cmd, &at_hold.p_cmd) * 1e3;
    eprintln!(
        "partition: v {v_m_s:.3} m/s; hold {hold_delay_s:.3} s after the last command \
         (status {:.3} s after the blackhole), stopped {brake_s:.3} s later \
         (status {:.3} s); hold distance {hold_mm:.1} mm commanded, {hold_meas_mm:.1} mm \
         measured; after the hold {brake_after_mm:.1} mm from {v_hold_m_s:.3} m/s (braking \
         model ≤ {brake_model_mm:.1} mm, t_b {t_b_s:.3} s); the last target was {free_mm:.1} mm \
         ahead; max step {:.0} % of the limit",
        to_hold.as_secs_f64(),
        to_stop.as_secs_f64(),
        frac(&max_step) * 100.0
    );
    assert!(v_m_s > 0.15, "the arm was not moving fast: {v_m_s} m/s");
    assert!(
        brake_cycles as f64 <= 0.6 / CYCLE_S,
        "braking took {brake_cycles} cycles"
    );
    // Never faster than at the partition, then braking: at most v·(delay + braking) …
    assert!(
        hold_mm <= v_m_s * (hold_delay_s + brake_s) * 1e3 + 1.0,
        "{hold_mm} mm"
    );
    // … and once the watchdog fired, the stop is the joint brake's (`Brake`): from the joint
    // speeds q̇ at the hold, deceleration at brake_acc_frac·q̈_max ramped in over brake_ramp_s,
    // the slowest joint taking t_b = maxᵢ q̇ᵢ/(f_a·q̈_max,i) and all joints scaled alike, the arm
    // covers at most v·(t_ramp + t_b/2) (+ 2 cycles for the ease-out) after it. Whatever the
    // speed at the partition, this is what bounds the stopping distance (docs/SAFETY.md §3).
    assert!(
        brake_after_mm <= brake_model_mm + 0.5,
        "{brake_after_mm:.1} mm after the hold, the braking model allows {brake_model_mm:.1} mm"
    );
    assert!(
        hold_mm <= v_m_s * hold_delay_s * 1e3 + brake_model_mm + 1.0,
        "{hold_mm:.1} mm: more than the hold delay at {v_m_s:.3} m/s plus the braking model"
    );
    // The hold stopped the arm short of the last target, where it would go without the
    // watchdog: the command, and the measured arm (which trails the command by the servo lag,
    // so it is measured from where it was itself), and the arm came to rest on the command.
    assert!(hold_mm < free_mm, "{hold_mm} mm vs {free_mm} mm");
    assert!(
        hold_meas_mm < free_meas_mm,
        "{hold_meas_mm} mm measured vs {free_meas_mm} mm"
    );
    let settle_mm = dist(&meas(t_heal), &at_rest.p_cmd) * 1e3;
    assert!(settle_mm < 1.0, "at rest {settle_mm} mm from the command");
    assert!(accepted_before > 0);
    // After heal the old epoch was refused, counted in the recording, and nothing moved until
    // the new epoch engaged.
    let refused = rec
        .rejects
        .iter()
        .filter(|r| r.0 >= t_heal && r.0 < t_new && r.2 == "epoch_ended")
        .count();
    assert!(
        refused >= 50,
        "{refused} old-epoch commands refused after heal"
    );
    let t_epoch2 = rec.cmds.iter().find(|c| c.2 == 2).unwrap().0;
    assert!(t_epoch2 >= t_new);
    let m = rec.motion_between_rad(t_stopped, t_epoch2);
    assert!(m < 1e-9, "moved {m} rad between stopped and the new epoch");
    assert!(rec.event_after("engaged", t_heal).unwrap() >= t_epoch2);
}

/// 100 randomised partition/heal cycles with random motion: zero alarms, zero jumps.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn hundred_random_partitions_no_alarm_no_jump() {
    let _serial = SERIAL.lock().await;
    let rig = Rig::start("cycles").await;
    let mut rng = Rng(7);
    let home = rig.tool_m();
    let (mut long_partitions, mut partitions) = (0, 0);
    let t_start = Instant::now();
    let mut idle_windows = Vec::new();
    for epoch in 1..=100u64 {
        // Towards a random point within ±50 mm of the start, at 0.05–0.25 m/s.
        let p = rig.tool_m();
        let goal: [f64; 3] = std::array::from_fn(|i| home[i] + rng.uniform(-0.05, 0.05));
        let d = [goal[0] - p[0], goal[1] - p[1], goal[2] - p[2]];
        let n = norm(&d).max(1e-6);
        let speed = rng.uniform(0.05, 0.25);
        let hand = Hand::moving(epoch, d.map(|x| x / n * speed), n);
        rig.set(hand);
        tokio::time::sleep(Duration::from_secs_f64(rng.uniform(0.1, 0.3))).await;
        // A partition of 30–500 ms; sometimes the clutch-out is lost in it.
        let len_s = rng.uniform(0.03, 0.5);
        partitions += 1;
        if len_s >= 0.15 {
            long_partitions += 1;
        }
        rig.proxy.ctl().blackhole();
        if rng.chance(0.25) {
            tokio::time::sleep(Duration::from_secs_f64(len_s / 2.0)).await;
            rig.set(hand.clutch_out());
            tokio::time::sleep(Duration::from_secs_f64(len_s / 2.0)).await;
        } else {
            tokio::time::sleep(Duration::from_secs_f64(len_s)).await;
        }
        rig.proxy.ctl().heal();
        // Sometimes the old epoch keeps coming for a while after heal.
        if rng.chance(0.5) {
            let t0 = unix_now_ns();
            tokio::time::sleep(Duration::from_secs_f64(rng.uniform(0.02, 0.1))).await;
            idle_windows.push((t0, unix_now_ns()));
        }
    }
    rig.clutch_out();
    rig.until(
        Duration::from_secs(3),
        "at rest after the last cycle",
        |s| matches!(s.state, SiteState::Stopped | SiteState::Idle),
    )
    .await;
    let run_s = t_start.elapsed().as_secs_f64();
    let proxy = rig.proxy.ctl().stats();
    let rec = rig.finish().await;
    let max_step = rec.assert_safe();

    let holds = rec.events_named("command_timeout").len();
    let engaged = rec.events_named("engaged").len() + rec.events_named("reanchored").len();
    let grants = rec.events_named("lease_granted").len();
    eprintln!(
        "{partitions} partitions ({long_partitions} ≥ 150 ms) in {run_s:.1} s: {holds} watchdog \
         holds, {engaged} clutch-ins, {} cycles recorded, {} batches dropped by the proxy; \
         max step {:.0} % of the limit (J1..J6 {:?} rad)",
        rec.cycles.len(),
        proxy.dropped,
        frac(&max_step) * 100.0,
        max_step
    );
    assert_eq!(partitions, 100);
    assert_eq!(
        grants, 1,
        "the lease must not have lapsed and been granted afresh"
    );
    // Every partition long enough held the arm, no partition held it twice.
    assert!(
        holds >= long_partitions && holds <= partitions,
        "{holds} holds for {long_partitions} long partitions"
    );
    // Exactly one clutch-in per epoch: no old epoch ever re-engaged.
    assert_eq!(engaged, 100, "clutch-ins");
    // Between `stopped` and the first command of the next epoch, the command never changed.
    let ends = rec.epoch_starts();
    assert_eq!(ends.len(), 100, "epochs received");
    // Events are logged up to a publisher tick after the cycle they describe, so an epoch that
    // began in the tick of a `stopped` can precede it in the log: that gap is empty.
    let mut checked = 0;
    for t_stop in rec.events_named("stopped") {
        let Some(next) = ends.iter().copied().find(|&t| t + 50_000_000 > t_stop) else {
            continue;
        };
        if next <= t_stop {
            continue;
        }
        let m = rec.motion_between_rad(t_stop, next);
        assert!(m < 1e-9, "moved {m} rad while stopped");
        checked += 1;
    }
    eprintln!("{checked} stopped → next-epoch gaps checked: no motion in any");
    assert!(checked >= 50, "{checked} stopped gaps checked");
    assert!(proxy.dropped > 0, "{proxy:?}");
    assert!(!idle_windows.is_empty());
}

/// A stall holds the operator's commands and releases them as one burst at heal: every one of
/// them is refused (stale, or of the epoch the hold ended), counted, and nothing moves. The
/// burst's latency also keeps the site from engaging until it has left the 1 s latency window.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn stall_burst_is_refused_as_stale() {
    let _serial = SERIAL.lock().await;
    let rig = Rig::start("stall").await;
    rig.set(Hand::moving(1, [0.0, 0.0, 0.1], 0.08));
    rig.until(Duration::from_secs(2), "engaged", |s| {
        s.state == SiteState::Engaged
    })
    .await;
    tokio::time::sleep(Duration::from_millis(300)).await;
    let t_stall = unix_now_ns();
    rig.proxy.ctl().stall();
    rig.until(Duration::from_secs(2), "holding in the stall", |s| {
        matches!(s.state, SiteState::Holding | SiteState::Stopped)
    })
    .await;
    tokio::time::sleep(Duration::from_millis(600)).await;
    let in_stall = rig.status().counters;
    let q_before_heal = rig.joints();
    let t_heal = unix_now_ns();
    rig.proxy.ctl().heal();
    tokio::time::sleep(Duration::from_millis(300)).await;
    let burst = rig.status();
    // The old epoch keeps coming until the burst has left the latency window.
    tokio::time::sleep(Duration::from_millis(1200)).await;
    let after = rig.status();
    let moved = (0..6)
        .map(|i| (rig.joints()[i] - q_before_heal[i]).abs())
        .fold(0.0, f64::max);
    let stalled = rig.sent_between(t_stall, t_heal);
    let t_new = unix_now_ns();
    // A new epoch drives again.
    let p0 = rig.tool_m();
    rig.set(Hand::moving(2, [0.0, 0.0, -0.1], 0.03));
    let t0 = Instant::now();
    while dist(&rig.tool_m(), &p0) < 0.02 && t0.elapsed() < Duration::from_secs(4) {
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let moved_new_mm = dist(&rig.tool_m(), &p0) * 1e3;
    rig.clutch_out();
    rig.until(Duration::from_secs(3), "stopped", |s| {
        s.state == SiteState::Stopped
    })
    .await;
    let proxy = rig.proxy.ctl().stats();
    let rec = rig.finish().await;
    let max_step = rec.assert_safe();

    let arrived: Vec<u64> = rec
        .cmds
        .iter()
        .filter(|c| stalled.contains(&c.1))
        .map(|c| c.0)
        .collect();
    let stale = after.counters.stale - in_stall.stale;
    let refused_rec = rec
        .rejects
        .iter()
        .filter(|r| r.1.is_some_and(|s| stalled.contains(&s)))
        .count();
    let burst_p99 = burst.latency_ms.map_or(0.0, |l| l.p99);
    eprintln!(
        "stall: {} commands held for {:.2} s, {} arrived after heal, {stale} counted stale, \
         {refused_rec} refusals recorded, latency p99 {burst_p99:.0} ms just after; proxy \
         {proxy:?}; new epoch moved {moved_new_mm:.1} mm; max step {:.0} % of the limit",
        stalled.len(),
        (t_heal - t_stall) as f64 * 1e-9,
        arrived.len(),
        frac(&max_step) * 100.0
    );
    // The burst arrived after heal …
    assert!(stalled.len() >= 50, "{} sent in the stall", stalled.len());
    assert!(arrived.len() >= stalled.len() * 9 / 10, "{}", arrived.len());
    assert!(
        arrived.iter().all(|&t| t >= t_heal),
        "a stalled command leaked"
    );
    // … and none of it was accepted: most was too old, the rest belonged to the ended epoch.
    assert_eq!(
        after.counters.accepted, in_stall.accepted,
        "a stalled or old-epoch command was accepted"
    );
    assert!(
        stale as usize >= stalled.len() * 6 / 10,
        "{stale} of {} counted stale",
        stalled.len()
    );
    assert!(
        refused_rec >= arrived.len() * 9 / 10,
        "{refused_rec} recorded"
    );
    assert!(
        burst_p99 > 300.0,
        "the burst's latency was not measured: {burst:?}"
    );
    assert!(moved < 1e-6, "moved {moved} rad after the burst");
    assert_eq!(after.state, SiteState::Stopped, "{after:?}");
    let t_epoch2 = rec.cmds.iter().find(|c| c.2 == 2).unwrap().0;
    assert!(rec.motion_between_rad(t_heal, t_epoch2) < 1e-9);
    let mut late: BTreeMap<&str, usize> = BTreeMap::new();
    for r in rec.rejects.iter().filter(|r| r.0 >= t_new) {
        *late.entry(r.2.as_str()).or_default() += 1;
    }
    assert!(
        moved_new_mm >= 20.0,
        "new epoch moved {moved_new_mm:.1} mm; refusals after it began {late:?}; {:?}",
        rec.status
    );
    assert!(proxy.stalled > 0, "{proxy:?}");
}

/// A connection reset mid-motion: the site holds at once (the operator's liveliness is gone,
/// the lease released). The hand lets go while the link is down; the Zenoh client reconnects
/// through the proxy by itself, the lease keeper acquires the lease again, the clutch-out
/// commands flow and nothing moves; then a new epoch drives.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn reset_holds_and_zenoh_reconnects() {
    let _serial = SERIAL.lock().await;
    let rig = Rig::start("reset").await;
    rig.set(Hand::moving(1, [0.0, -0.2, 0.0], 0.1));
    rig.until(Duration::from_secs(2), "engaged", |s| {
        s.state == SiteState::Engaged
    })
    .await;
    tokio::time::sleep(Duration::from_millis(250)).await;
    let t_reset = unix_now_ns();
    rig.proxy.ctl().reset();
    rig.clutch_out();
    let to_hold = rig
        .until(Duration::from_secs(2), "holding after the reset", |s| {
            matches!(s.state, SiteState::Holding | SiteState::Stopped)
        })
        .await;
    rig.until(Duration::from_secs(2), "stopped after the reset", |s| {
        s.state == SiteState::Stopped
    })
    .await;
    let t_stopped = unix_now_ns();
    // The lease is released at once; the keeper acquires it again once Zenoh has reconnected.
    rig.until(Duration::from_secs(3), "lease released", |s| {
        s.lease.is_none()
    })
    .await;
    let to_regrant = rig
        .until(
            Duration::from_secs(15),
            "lease held again after the reconnect",
            |s| s.lease.is_some(),
        )
        .await;
    let q_regrant = rig.joints();
    tokio::time::sleep(Duration::from_millis(1000)).await;
    let moved_mm = dist(
        &tool_of(&rig.chain, &rig.joints()),
        &tool_of(&rig.chain, &q_regrant),
    ) * 1e3;
    let t_new = unix_now_ns();
    let moved_new_mm = rig.drive_new_epoch(2, [0.0, 0.1, 0.0]).await;
    let proxy = rig.proxy.ctl().stats();
    let rec = rig.finish().await;
    let max_step = rec.assert_safe();
    let first_hold = rec
        .events
        .iter()
        .find(|e| e.0 >= t_reset && (e.1 == "command_timeout" || e.1 == "liveliness_lost"))
        .map(|e| e.1.clone());
    eprintln!(
        "reset: holding {:.3} s after the RST ({first_hold:?}), lease held again {:.2} s after \
         its release; arm moved {moved_mm:.2} mm before the new epoch, which moved \
         {moved_new_mm:.1} mm; proxy {proxy:?}; max step {:.0} % of the limit",
        to_hold.as_secs_f64(),
        to_regrant.as_secs_f64(),
        frac(&max_step) * 100.0
    );
    assert!(proxy.reset >= 1 && proxy.accepted >= 2, "{proxy:?}");
    assert_eq!(first_hold.as_deref(), Some("liveliness_lost"));
    assert!(
        moved_mm < 0.5,
        "moved {moved_mm:.2} mm before the new epoch"
    );
    let t_epoch2 = rec.cmds.iter().find(|c| c.2 == 2).unwrap().0;
    assert!(t_epoch2 >= t_new);
    let m = rec.motion_between_rad(t_stopped, t_epoch2);
    assert!(m < 1e-9, "moved {m} rad between stopped and the new epoch");
    assert!(moved_new_mm >= 20.0, "new epoch moved {moved_new_mm:.1} mm");
}

/// The same reset, but the hand keeps the clutch of epoch 1 in throughout: the site forgets the
/// operator (liveliness lost), the keeper acquires the lease again and the old epoch's commands,
/// far from where the arm stopped, flow again. The site must refuse them — the same session
/// still holds an epoch the site ended — until a clutch-out and a new epoch. (Before the fix the
/// site took the re-granted session for a new one and drove ~100 mm without a clutch-in.)
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn old_epoch_must_not_move_after_the_lease_is_granted_again() {
    let _serial = SERIAL.lock().await;
    let rig = Rig::start("regrant").await;
    rig.set(Hand::moving(1, [0.0, -0.2, 0.0], 0.15));
    rig.until(Duration::from_secs(2), "engaged", |s| {
        s.state == SiteState::Engaged
    })
    .await;
    tokio::time::sleep(Duration::from_millis(250)).await;
    rig.proxy.ctl().reset();
    rig.until(Duration::from_secs(3), "stopped after the reset", |s| {
        s.state == SiteState::Stopped
    })
    .await;
    rig.until(Duration::from_secs(3), "lease released", |s| {
        s.lease.is_none()
    })
    .await;
    rig.until(
        Duration::from_secs(15),
        "lease held again after the reconnect",
        |s| s.lease.is_some(),
    )
    .await;
    let (p_regrant, t_regrant) = (rig.tool_m(), unix_now_ns());
    let accepted_at_regrant = rig.status().counters.accepted;
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let st = rig.status();
    let moved_mm = dist(&rig.tool_m(), &p_regrant) * 1e3;
    let sent = rig.sent_between(t_regrant, unix_now_ns()).len();
    assert_eq!(st.state, SiteState::Stopped, "{st:?}");
    assert!(
        moved_mm < 0.5,
        "the old epoch moved the arm {moved_mm:.1} mm after the lease was granted again"
    );
    assert!(
        sent >= 50,
        "only {sent} old-epoch commands sent after the re-grant"
    );
    assert_eq!(
        st.counters.accepted, accepted_at_regrant,
        "an old-epoch command was accepted after the re-grant"
    );

    // Clutch-out, then a new epoch drives from where the arm stands.
    rig.clutch_out();
    tokio::time::sleep(Duration::from_millis(100)).await;
    let moved_new_mm = rig.drive_new_epoch(2, [0.0, 0.1, 0.0]).await;
    let rec = rig.finish().await;
    rec.assert_safe();
    let refused = rec
        .rejects
        .iter()
        .filter(|r| r.0 >= t_regrant && r.2 == "epoch_ended")
        .count();
    eprintln!(
        "re-grant: {sent} old-epoch commands sent in 1.5 s, {refused} refused as epoch_ended, \
         arm moved {moved_mm:.2} mm; the new epoch moved {moved_new_mm:.1} mm"
    );
    assert!(refused >= 50, "{refused} old-epoch commands refused");
    assert!(moved_new_mm >= 20.0, "new epoch moved {moved_new_mm:.1} mm");
}

fn tool_of(chain: &Chain, q: &[f64; 6]) -> [f64; 3] {
    let t = chain.fk_tool(q).translation.vector;
    [t.x, t.y, t.z]
}
