//! Operator input on the Zenoh side (docs/CONTRACT.md §4, §6.2): commands, e-stops, lease queries,
//! liveliness and clock replies, each judged by one [`Desk`] handler with the time injected, so
//! every decision is unit-tested without Zenoh (like `Pipeline`). `site::net` only moves bytes
//! in and applies what a handler returns.
//!
//! Owns: the lease, the clock of each operator session ([`ClockBook`]), the lease holder's
//! command-latency window, and every decision about an operator message: the payload cap,
//! decode and validation, the op/key check, the lease check, the command's age ([`CmdAge`]:
//! `Unsynced` while the holder's session has no clock offset, else `Judged` with the link's
//! one-way latency from the clock exchange), what to record and which counter counts it, and the
//! values the control thread is told ([`Signals`]).
//! Must never: read a clock (the caller passes [`Now`]), do I/O, copy or echo a payload above
//! [`MAX_PAYLOAD_BYTES`], trust a raw foreign stamp, let a map grow per operator id without bound,
//! or decide a hold (the control thread does, from [`Signals`]).

use teleop_protocol::keys::LeaseForm;
use teleop_protocol::messages::{
    DeltaCommand, EStop, EventKind, FaultInfo, LatencyMs, LeaseInfo, LeaseReply,
};
use teleop_protocol::time::ClockExchange;
use teleop_protocol::{Keys, MAX_PAYLOAD_BYTES, OperatorId, decode_valid};

use super::clock::{ClockBook, Now};
use super::control::Inbound;
use super::lease::{Lease, LeaseOutcome, parse_query};
use crate::pipeline::intake::CmdAge;
use crate::pipeline::latency::LatencyWindow;

/// The command-latency window for the speed scale and the latency hold, ns (docs/CONTRACT.md §6.2:
/// p95 over 1 s).
pub const LATENCY_WINDOW_NS: u64 = 1_000_000_000;

/// Longest reason text kept from a decoding error (serde echoes offending strings, which an
/// attacker controls).
pub const MAX_REASON_CHARS: usize = 200;

/// A received payload, its size checked against the protocol cap before anything copies it.
#[derive(Debug, Clone, Copy)]
pub enum Payload<'a> {
    /// At most [`MAX_PAYLOAD_BYTES`].
    Bytes(&'a [u8]),
    /// Above the cap: only its length is known here.
    TooLarge {
        /// Bytes.
        len: usize,
    },
}

impl<'a> Payload<'a> {
    /// `bytes`, checked against the cap.
    pub fn of(bytes: &'a [u8]) -> Self {
        if bytes.len() > MAX_PAYLOAD_BYTES {
            Payload::TooLarge { len: bytes.len() }
        } else {
            Payload::Bytes(bytes)
        }
    }

    /// The bytes to record as they arrived, if the payload is within the cap.
    pub fn recordable(&self) -> Option<&'a [u8]> {
        match self {
            Payload::Bytes(b) => Some(b),
            Payload::TooLarge { .. } => None,
        }
    }
}

/// Which Zenoh-side counter a refusal counts in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Counter {
    /// Did not decode or validate, or claims another operator's id.
    Invalid,
    /// From an operator without the lease.
    Unauthorized,
}

/// A command refused before the control thread saw it (recorded in `/site/rejects`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Refusal {
    /// The operator, as far as known (key or payload).
    pub op: Option<String>,
    /// The command's seq, if it decoded.
    pub seq: Option<u64>,
    /// Stable code.
    pub code: &'static str,
    /// Human text, at most [`MAX_REASON_CHARS`] characters.
    pub reason: String,
    /// Where it counts.
    pub counter: Counter,
}

/// What happens to one command.
#[derive(Debug)]
pub enum CmdVerdict {
    /// To the control thread.
    Admit {
        /// The command and its judged age.
        inbound: Inbound,
        /// The first command of the holder's session since it became unsynced: say why it will
        /// not move.
        first_unsynced: bool,
    },
    /// Dropped here.
    Refuse(Refusal),
}

/// An e-stop message, judged. The caller raises the latch *before* calling the handler, for
/// every message, valid or not.
#[derive(Debug, Clone, PartialEq)]
pub struct EstopVerdict {
    /// The message, if it decoded and validated.
    pub estop: Option<EStop>,
    /// Why it did not, if it did not (truncated).
    pub error: Option<String>,
    /// Whose lease the e-stop revoked.
    pub former_holder: Option<OperatorId>,
    /// What status reports as the fault.
    pub fault: FaultInfo,
}

/// Something for `/site/events`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Notice {
    /// Kind.
    pub kind: EventKind,
    /// Stable code.
    pub code: String,
    /// Human text.
    pub message: String,
    /// The operator it concerns, if one.
    pub op: Option<String>,
}

impl Notice {
    fn lease(code: &str, message: String, op: &OperatorId) -> Self {
        Self {
            kind: EventKind::Lease,
            code: code.to_owned(),
            message,
            op: Some(op.to_string()),
        }
    }
}

/// The answer to one lease query.
#[derive(Debug, Clone, PartialEq)]
pub struct LeaseAnswer {
    /// The reply.
    pub reply: LeaseReply,
    /// What to announce, if the holder changed.
    pub notice: Option<Notice>,
    /// The query was malformed or used a disabled form (counted invalid).
    pub malformed: bool,
    /// A new holder: forget its sequence counters and start a clock exchange now.
    pub new_holder: Option<OperatorId>,
}

/// What a liveliness sample changed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct TokenOutcome {
    /// The holder's lease was revoked (its token went): hold and announce.
    pub revoked: bool,
    /// A session started or ended: forget the operator's sequence counters.
    pub forget: bool,
}

/// What the control thread is told after every handler (written to `ControlShared` atomics).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Signals {
    /// The holder's lease deadline, site monotonic ns (`None`: no holder).
    pub lease_deadline_ns: Option<u64>,
    /// The holder session's link one-way latency (median clock-exchange RTT/2), ns.
    pub link_one_way_ns: Option<u64>,
    /// The holder's command-latency p95 over the last second, ns.
    pub latency_p95_ns: Option<u64>,
    /// Whether the holder's session has a clock offset.
    pub clock_synced: bool,
}

/// The lease, clock and latency parts of `SiteStatus`.
#[derive(Debug, Clone, PartialEq)]
pub struct StatusView {
    /// The holder and its expiry (wall ns).
    pub lease: Option<LeaseInfo>,
    /// The holder's command latencies over the last second.
    pub latency_ms: Option<LatencyMs>,
    /// Whether the holder's session has a clock offset.
    pub clock_synced: bool,
}

/// The Zenoh side's decision state (one lock in `site::net`).
#[derive(Debug)]
pub struct Desk {
    keys: Keys,
    legacy_selector: bool,
    lease: Lease,
    clocks: ClockBook,
    latency: LatencyWindow,
    /// The holder's session was announced as unsynced and has not been judged since.
    unsynced_told: bool,
}

fn truncated(mut s: String) -> String {
    if let Some((i, _)) = s.char_indices().nth(MAX_REASON_CHARS) {
        s.truncate(i);
        s.push('…');
    }
    s
}

impl Desk {
    /// A free lease with time-to-live `lease_ttl_ns`; `legacy_selector` as in
    /// [`parse_query`].
    pub fn new(keys: Keys, legacy_selector: bool, lease_ttl_ns: u64) -> Self {
        Self {
            keys,
            legacy_selector,
            lease: Lease::new(lease_ttl_ns),
            clocks: ClockBook::new(),
            latency: LatencyWindow::new(LATENCY_WINDOW_NS),
            unsynced_told: false,
        }
    }

    /// One payload on `…/operator/{op}/cmd` (`key`): cap, decode, op/key check, lease check
    /// (an accepted command renews the lease), then its age.
    pub fn on_cmd(&mut self, key: &str, payload: Payload<'_>, now: Now) -> CmdVerdict {
        let key_op = self.keys.operator_of(key);
        let refuse = |op: Option<String>, seq, code, reason: String, counter| {
            CmdVerdict::Refuse(Refusal {
                op,
                seq,
                code,
                reason: truncated(reason),
                counter,
            })
        };
        let bytes = match payload {
            Payload::Bytes(b) => b,
            Payload::TooLarge { len } => {
                return refuse(
                    key_op.map(|o| o.to_string()),
                    None,
                    "too_large",
                    format!("payload of {len} bytes exceeds {MAX_PAYLOAD_BYTES} (not recorded)"),
                    Counter::Invalid,
                );
            }
        };
        let cmd = match decode_valid::<DeltaCommand>(bytes) {
            Ok(c) => c,
            Err(e) => {
                return refuse(
                    key_op.map(|o| o.to_string()),
                    None,
                    e.code(),
                    e.to_string(),
                    Counter::Invalid,
                );
            }
        };
        let Some(op) = key_op.filter(|o| o.as_str() == cmd.op) else {
            return refuse(
                Some(cmd.op.clone()),
                Some(cmd.seq),
                "op_mismatch",
                format!("op {:?} does not match key {key}", cmd.op),
                Counter::Invalid,
            );
        };
        if !self.lease.is_held_by(&op, now.mono_ns) {
            return refuse(
                Some(op.to_string()),
                Some(cmd.seq),
                "unauthorized",
                format!("{op} does not hold the lease"),
                Counter::Unauthorized,
            );
        }
        self.lease.touch(&op, now.mono_ns);
        let judged = self.clocks.get(&op).and_then(|c| {
            let age_ns = c.latency_ns(cmd.t_ns, now.wall_ns)?;
            Some((age_ns, c.link_one_way_ns()?))
        });
        let age = match judged {
            Some((age_ns, link_ns)) => {
                self.latency.push(now.mono_ns, age_ns as f64 * 1e-9);
                self.unsynced_told = false;
                CmdAge::Judged { age_ns, link_ns }
            }
            None => CmdAge::Unsynced,
        };
        let first_unsynced =
            age == CmdAge::Unsynced && !std::mem::replace(&mut self.unsynced_told, true);
        CmdVerdict::Admit {
            inbound: Inbound {
                cmd,
                age,
                rx_mono_ns: now.mono_ns,
            },
            first_unsynced,
        }
    }

    /// One message on `teleop/{cell}/estop`: revokes the lease whatever the payload.
    pub fn on_estop(&mut self, payload: Payload<'_>) -> EstopVerdict {
        let former_holder = self.lease.revoke();
        let decoded = match payload {
            Payload::Bytes(b) => decode_valid::<EStop>(b).map_err(|e| e.to_string()),
            Payload::TooLarge { len } => Err(format!(
                "payload of {len} bytes exceeds {MAX_PAYLOAD_BYTES}"
            )),
        };
        match decoded {
            Ok(e) => {
                let e = e.into_inner();
                EstopVerdict {
                    fault: FaultInfo {
                        code: "estop".into(),
                        message: truncated(format!("e-stop by {}: {}", e.source, e.reason)),
                    },
                    estop: Some(e),
                    error: None,
                    former_holder,
                }
            }
            Err(err) => {
                let err = truncated(err);
                EstopVerdict {
                    fault: FaultInfo {
                        code: "estop".into(),
                        message: format!("e-stop with invalid payload: {err}"),
                    },
                    estop: None,
                    error: Some(err),
                    former_holder,
                }
            }
        }
    }

    /// One lease query (either form) on `key` with `params`.
    pub fn on_lease(&mut self, form: LeaseForm, key: &str, params: &str, now: Now) -> LeaseAnswer {
        let (op, action) = match parse_query(&self.keys, self.legacy_selector, form, key, params) {
            Ok(x) => x,
            Err(reason) => {
                return LeaseAnswer {
                    reply: LeaseReply {
                        granted: false,
                        holder: None,
                        expires_ns: None,
                        reason: Some(truncated(reason)),
                    },
                    notice: None,
                    malformed: true,
                    new_holder: None,
                };
            }
        };
        let outcome = self.lease.request(&op, action, now.mono_ns);
        let (granted, reason, notice, new_holder) = match outcome {
            LeaseOutcome::Granted { changed, .. } => {
                // The clock belongs to the session, not the grant: a re-grant keeps it.
                self.clocks.granted(&op, changed);
                if changed {
                    self.latency = LatencyWindow::new(LATENCY_WINDOW_NS);
                    self.unsynced_told = false;
                }
                let notice = changed
                    .then(|| Notice::lease("lease_granted", format!("lease granted to {op}"), &op));
                (true, None, notice, changed.then(|| op.clone()))
            }
            LeaseOutcome::Released => (
                true,
                None,
                Some(Notice::lease(
                    "lease_released",
                    format!("{op} released the lease"),
                    &op,
                )),
                None,
            ),
            LeaseOutcome::Refused(r) => (false, Some(r), None, None),
        };
        let holder = self
            .lease
            .holder(now.mono_ns)
            .map(|(h, e)| (h.to_string(), now.wall_of(e)));
        LeaseAnswer {
            reply: LeaseReply {
                granted,
                holder: holder.as_ref().map(|h| h.0.clone()),
                expires_ns: holder.map(|h| h.1),
                reason,
            },
            notice,
            malformed: false,
            new_holder,
        }
    }

    /// A liveliness token of `op` appeared (`true`) or went (`false`).
    pub fn on_token(&mut self, op: &OperatorId, appeared: bool, now: Now) -> TokenOutcome {
        if appeared {
            let holder = self.lease.holder(now.mono_ns).map(|(h, _)| h.clone());
            self.clocks.token_appeared(op, holder.as_ref());
            if holder.as_ref() == Some(op) {
                self.unsynced_told = false;
            }
            TokenOutcome {
                revoked: false,
                forget: true,
            }
        } else {
            self.clocks.token_gone(op);
            TokenOutcome {
                revoked: self.lease.revoke_if(op),
                forget: true,
            }
        }
    }

    /// How far `op`'s clock runs ahead of the site's (its session's clock exchange), ns; `None`
    /// before an exchange (only the lease holder's clock is exchanged).
    pub fn clock_offset_ns(&self, op: &OperatorId) -> Option<i64> {
        self.clocks.get(op)?.estimate().map(|e| e.offset_ns)
    }

    /// Whom to exchange clocks with now (the holder) and its session's generation.
    pub fn clock_target(&mut self, now: Now) -> Option<(OperatorId, u64)> {
        let (op, _) = self.lease.holder(now.mono_ns)?;
        let op = op.clone();
        let g = self.clocks.generation(&op)?;
        Some((op, g))
    }

    /// A clock exchange with `op` that started in session `generation` completed (stamps from
    /// [`Now::wall_ns`]); returns whether it counted.
    pub fn on_clock_reply(&mut self, op: &OperatorId, generation: u64, x: ClockExchange) -> bool {
        self.clocks.add(op, generation, x)
    }

    /// Periodic: the lease that expired since the last tick, to announce.
    pub fn tick(&mut self, now: Now) -> Option<Notice> {
        self.lease
            .take_expired(now.mono_ns)
            .map(|op| Notice::lease("lease_expired", format!("lease of {op} expired"), &op))
    }

    /// What the control thread must know now.
    pub fn signals(&mut self, now: Now) -> Signals {
        let lease_deadline_ns = self.lease.deadline_ns();
        let holder = self.lease.holder(now.mono_ns).map(|(h, _)| h.clone());
        let clock = holder.as_ref().and_then(|h| self.clocks.get(h));
        let clock_synced = clock.is_some_and(|c| c.estimate().is_some());
        let link_one_way_ns = clock
            .and_then(|c| c.link_one_way_ns())
            .map(|l| l.max(0) as u64);
        let latency_p95_ns = if clock_synced {
            self.latency
                .percentiles(now.mono_ns)
                .map(|p| (p.p95_s.max(0.0) * 1e9) as u64)
        } else {
            None
        };
        Signals {
            lease_deadline_ns,
            link_one_way_ns,
            latency_p95_ns,
            clock_synced,
        }
    }

    /// The lease, latency and clock parts of the status.
    pub fn status_view(&mut self, now: Now) -> StatusView {
        let holder = self
            .lease
            .holder(now.mono_ns)
            .map(|(h, e)| (h.clone(), now.wall_of(e)));
        let clock_synced = holder
            .as_ref()
            .and_then(|(h, _)| self.clocks.get(h))
            .is_some_and(|c| c.estimate().is_some());
        let latency_ms = self.latency.percentiles(now.mono_ns).map(|p| LatencyMs {
            last: p.last_s * 1e3,
            p50: p.p50_s * 1e3,
            p99: p.p99_s * 1e3,
        });
        StatusView {
            lease: holder.map(|(h, expires_ns)| LeaseInfo {
                holder: h.to_string(),
                expires_ns,
            }),
            latency_ms,
            clock_synced,
        }
    }

    /// The current holder (for events that concern it).
    pub fn holder(&mut self, now: Now) -> Option<OperatorId> {
        self.lease.holder(now.mono_ns).map(|(h, _)| h.clone())
    }

    /// Operator sessions with a clock kept.
    pub fn sessions(&self) -> usize {
        self.clocks.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use teleop_protocol::messages::Delta;
    use teleop_protocol::{CellId, encode};

    const MS: u64 = 1_000_000;
    /// The operator's clock runs 3 s ahead of the site's (wall) clock.
    const OP_AHEAD_NS: u64 = 3_000 * MS;
    const WALL0: u64 = 1_700_000_000_000 * MS;

    fn at(mono_ms: u64) -> Now {
        Now {
            mono_ns: mono_ms * MS,
            wall_ns: WALL0 + mono_ms * MS,
        }
    }

    fn op(s: &str) -> OperatorId {
        OperatorId::new(s).unwrap()
    }

    fn desk() -> Desk {
        Desk::new(Keys::new(&CellId::new("cell1").unwrap()), true, 1000 * MS)
    }

    fn cmd_key(op: &str) -> String {
        format!("teleop/cell1/operator/{op}/cmd")
    }

    /// A command stamped on the operator's clock `sent_ago_ms` before site time `now`.
    fn cmd(op: &str, seq: u64, now: Now, sent_ago_ms: u64) -> Vec<u8> {
        encode(&DeltaCommand {
            op: op.into(),
            seq,
            t_ns: now.wall_ns - sent_ago_ms * MS + OP_AHEAD_NS,
            epoch: 1,
            engaged: true,
            delta: Delta {
                p: [0.0; 3],
                r: [0.0; 3],
            },
            gripper: None,
            stamps: None,
        })
        .unwrap()
    }

    fn lease(d: &mut Desk, who: &str, action: &str, now: Now) -> LeaseAnswer {
        d.on_lease(
            LeaseForm::Legacy,
            "teleop/cell1/site/lease",
            &format!("op={who};action={action}"),
            now,
        )
    }

    /// One clock exchange with `who` started at `t0` with round trip `rtt_ms`.
    fn exchange(d: &mut Desk, t0: Now, rtt_ms: u64) -> bool {
        let Some((o, g)) = d.clock_target(t0) else {
            return false;
        };
        d.on_clock_reply(
            &o,
            g,
            ClockExchange {
                t0_site_ns: t0.wall_ns,
                t1_remote_ns: t0.wall_ns + rtt_ms * MS / 2 + OP_AHEAD_NS,
                t2_site_ns: t0.wall_ns + rtt_ms * MS,
            },
        )
    }

    fn admitted(v: CmdVerdict) -> (Inbound, bool) {
        match v {
            CmdVerdict::Admit {
                inbound,
                first_unsynced,
            } => (inbound, first_unsynced),
            CmdVerdict::Refuse(r) => panic!("refused: {r:?}"),
        }
    }

    fn refused(v: CmdVerdict) -> Refusal {
        match v {
            CmdVerdict::Refuse(r) => r,
            CmdVerdict::Admit { inbound, .. } => panic!("admitted: {inbound:?}"),
        }
    }

    #[test]
    fn unsynced_holder_is_admitted_unsynced_and_said_once() {
        let mut d = desk();
        d.on_token(&op("alice"), true, at(0));
        assert!(lease(&mut d, "alice", "acquire", at(0)).reply.granted);
        // 2 s old by its stamp: without an offset the age cannot be judged at all.
        let (inb, first) = admitted(d.on_cmd(
            &cmd_key("alice"),
            Payload::of(&cmd("alice", 1, at(10), 2000)),
            at(10),
        ));
        assert_eq!(inb.age, CmdAge::Unsynced);
        assert!(first);
        let (inb, first) = admitted(d.on_cmd(
            &cmd_key("alice"),
            Payload::of(&cmd("alice", 2, at(20), 0)),
            at(20),
        ));
        assert_eq!(inb.age, CmdAge::Unsynced);
        assert!(!first, "announced once");
        let s = d.signals(at(20));
        assert!(!s.clock_synced);
        assert_eq!((s.link_one_way_ns, s.latency_p95_ns), (None, None));
        assert!(!d.status_view(at(20)).clock_synced);
    }

    #[test]
    fn judged_with_the_link_from_the_clock_exchange() {
        let mut d = desk();
        d.on_token(&op("alice"), true, at(0));
        lease(&mut d, "alice", "acquire", at(0));
        assert!(exchange(&mut d, at(10), 400), "a 200 ms WAN hop");
        // Sent 230 ms before it arrived (site clock, after the 3 s offset).
        let (inb, first) = admitted(d.on_cmd(
            &cmd_key("alice"),
            Payload::of(&cmd("alice", 1, at(500), 230)),
            at(500),
        ));
        assert_eq!(
            inb.age,
            CmdAge::Judged {
                age_ns: 230 * MS as i64,
                link_ns: 200 * MS as i64
            }
        );
        assert!(!first);
        // A burst of 2 s old commands (a partition healing) moves the p95, never the link.
        for k in 0..20 {
            let now = at(600 + k);
            d.on_cmd(
                &cmd_key("alice"),
                Payload::of(&cmd("alice", 2 + k, now, 2000)),
                now,
            );
        }
        let s = d.signals(at(620));
        assert!(s.clock_synced);
        assert_eq!(s.link_one_way_ns, Some(200 * MS));
        assert_eq!(s.latency_p95_ns, Some(2000 * MS));
        assert!(d.status_view(at(620)).clock_synced);
    }

    #[test]
    fn oversize_payload_is_refused_by_length_without_a_copy() {
        let mut d = desk();
        lease(&mut d, "alice", "acquire", at(0));
        let big = vec![b' '; MAX_PAYLOAD_BYTES + 1];
        let p = Payload::of(&big);
        assert!(p.recordable().is_none(), "never recorded whole");
        let r = refused(d.on_cmd(&cmd_key("alice"), p, at(1)));
        assert_eq!((r.code, r.counter), ("too_large", Counter::Invalid));
        assert!(r.reason.contains(&(MAX_PAYLOAD_BYTES + 1).to_string()));
        assert_eq!(r.op.as_deref(), Some("alice"));
        // Only the length: the same refusal from a length alone (what the Zenoh callback passes).
        let r2 = refused(d.on_cmd(
            &cmd_key("alice"),
            Payload::TooLarge { len: 10 << 20 },
            at(2),
        ));
        assert_eq!(r2.code, "too_large");
        // At the cap it is decoded (and refused as bad JSON here), and may be recorded.
        let at_cap = vec![b' '; MAX_PAYLOAD_BYTES];
        assert!(Payload::of(&at_cap).recordable().is_some());
    }

    #[test]
    fn an_echoed_payload_string_is_truncated_in_the_reason() {
        let mut d = desk();
        let evil = format!(
            r#"{{"op":"alice","seq":"{}","t_ns":1,"epoch":1,"engaged":true,"delta":{{"p":[0,0,0],"r":[0,0,0]}}}}"#,
            "x".repeat(60_000)
        );
        let r = refused(d.on_cmd(&cmd_key("alice"), Payload::of(evil.as_bytes()), at(1)));
        assert_eq!(r.counter, Counter::Invalid);
        assert!(
            r.reason.chars().count() <= MAX_REASON_CHARS + 1,
            "{}",
            r.reason.len()
        );
    }

    #[test]
    fn unauthorized_without_the_lease() {
        let mut d = desk();
        let r = refused(d.on_cmd(
            &cmd_key("mallory"),
            Payload::of(&cmd("mallory", 1, at(1), 0)),
            at(1),
        ));
        assert_eq!((r.code, r.counter), ("unauthorized", Counter::Unauthorized));
        lease(&mut d, "alice", "acquire", at(2));
        let r = refused(d.on_cmd(
            &cmd_key("mallory"),
            Payload::of(&cmd("mallory", 2, at(3), 0)),
            at(3),
        ));
        assert_eq!((r.code, r.seq), ("unauthorized", Some(2)));
        // An expired lease authorises nothing.
        let r = refused(d.on_cmd(
            &cmd_key("alice"),
            Payload::of(&cmd("alice", 1, at(1002), 0)),
            at(1002),
        ));
        assert_eq!(r.counter, Counter::Unauthorized);
    }

    #[test]
    fn op_mismatch_and_garbage_are_invalid() {
        let mut d = desk();
        lease(&mut d, "alice", "acquire", at(0));
        // Mallory claims to be Alice on her own key.
        let r = refused(d.on_cmd(
            &cmd_key("mallory"),
            Payload::of(&cmd("alice", 1, at(1), 0)),
            at(1),
        ));
        assert_eq!((r.code, r.counter), ("op_mismatch", Counter::Invalid));
        assert_eq!(r.op.as_deref(), Some("alice"));
        let r = refused(d.on_cmd(
            &cmd_key("alice"),
            Payload::of(b"{\"op\":\"alice\",\"junk"),
            at(1),
        ));
        assert_eq!((r.code, r.counter), ("bad_json", Counter::Invalid));
        // A key outside this cell or not a cmd key is a mismatch even with a valid command.
        let r = refused(d.on_cmd(
            "teleop/cell2/operator/alice/cmd",
            Payload::of(&cmd("alice", 1, at(1), 0)),
            at(1),
        ));
        assert_eq!(r.code, "op_mismatch");
    }

    #[test]
    fn lease_deadline_signal_follows_every_change() {
        let mut d = desk();
        assert_eq!(d.signals(at(0)).lease_deadline_ns, None);
        let a = lease(&mut d, "alice", "acquire", at(0));
        assert_eq!(a.new_holder, Some(op("alice")));
        assert_eq!(a.notice.unwrap().code, "lease_granted");
        assert_eq!(a.reply.expires_ns, Some(WALL0 + 1000 * MS));
        assert_eq!(d.signals(at(0)).lease_deadline_ns, Some(1000 * MS));
        lease(&mut d, "alice", "renew", at(300));
        assert_eq!(d.signals(at(300)).lease_deadline_ns, Some(1300 * MS));
        // An accepted command touches it.
        admitted(d.on_cmd(
            &cmd_key("alice"),
            Payload::of(&cmd("alice", 1, at(500), 0)),
            at(500),
        ));
        assert_eq!(d.signals(at(500)).lease_deadline_ns, Some(1500 * MS));
        // A refused one does not.
        d.on_cmd(
            &cmd_key("mallory"),
            Payload::of(&cmd("mallory", 1, at(600), 0)),
            at(600),
        );
        assert_eq!(d.signals(at(600)).lease_deadline_ns, Some(1500 * MS));
        let r = lease(&mut d, "alice", "release", at(700));
        assert_eq!(r.notice.unwrap().code, "lease_released");
        assert_eq!(d.signals(at(700)).lease_deadline_ns, None);
        lease(&mut d, "alice", "acquire", at(800));
        assert_eq!(d.signals(at(800)).lease_deadline_ns, Some(1800 * MS));
        let e = d.on_estop(Payload::of(b"not json"));
        assert_eq!(e.former_holder, Some(op("alice")));
        assert_eq!(d.signals(at(801)).lease_deadline_ns, None, "e-stop revokes");
        lease(&mut d, "alice", "acquire", at(900));
        assert!(d.on_token(&op("alice"), false, at(901)).revoked);
        assert_eq!(
            d.signals(at(901)).lease_deadline_ns,
            None,
            "liveliness lost"
        );
        // Expiry: the deadline passes, the tick announces it once.
        lease(&mut d, "bob", "acquire", at(1000));
        assert_eq!(d.tick(at(1999)), None);
        assert_eq!(d.tick(at(2000)).unwrap().code, "lease_expired");
        assert_eq!(d.tick(at(2001)), None);
        assert_eq!(d.signals(at(2001)).lease_deadline_ns, None);
    }

    #[test]
    fn expiry_noticed_by_a_command_is_still_announced() {
        let mut d = desk();
        lease(&mut d, "alice", "acquire", at(0));
        refused(d.on_cmd(
            &cmd_key("alice"),
            Payload::of(&cmd("alice", 1, at(1500), 0)),
            at(1500),
        ));
        assert_eq!(d.tick(at(1501)).unwrap().message, "lease of alice expired");
    }

    #[test]
    fn clock_session_survives_a_regrant_and_ends_with_its_token() {
        let mut d = desk();
        let alice = op("alice");
        d.on_token(&alice, true, at(0));
        lease(&mut d, "alice", "acquire", at(0));
        assert!(exchange(&mut d, at(10), 20));
        assert!(d.signals(at(20)).clock_synced);
        // The lease lapses (a partition) and is re-acquired by the same session: still synced,
        // the first command is judged at once.
        assert!(d.tick(at(1100)).is_some());
        let a = lease(&mut d, "alice", "acquire", at(1200));
        assert_eq!(a.new_holder, Some(alice.clone()), "a fresh grant");
        assert!(d.signals(at(1200)).clock_synced, "re-grant kept the offset");
        let (inb, _) = admitted(d.on_cmd(
            &cmd_key("alice"),
            Payload::of(&cmd("alice", 5, at(1210), 30)),
            at(1210),
        ));
        assert!(matches!(inb.age, CmdAge::Judged { age_ns, .. } if age_ns == 30 * MS as i64));
        // Another operator holding in between does not clear it either.
        lease(&mut d, "alice", "release", at(1300));
        lease(&mut d, "bob", "acquire", at(1300));
        lease(&mut d, "bob", "release", at(1400));
        lease(&mut d, "alice", "acquire", at(1400));
        assert!(d.signals(at(1400)).clock_synced);
        // A new token: a new session, unknown again until an exchange.
        assert!(d.on_token(&alice, true, at(1500)).forget);
        assert!(!d.signals(at(1500)).clock_synced);
        let (inb, first) = admitted(d.on_cmd(
            &cmd_key("alice"),
            Payload::of(&cmd("alice", 6, at(1510), 0)),
            at(1510),
        ));
        assert_eq!(inb.age, CmdAge::Unsynced);
        assert!(first);
        assert!(exchange(&mut d, at(1520), 20));
        assert!(d.signals(at(1540)).clock_synced);
        // The old session's token goes (after the new one appeared): the new session stays.
        assert!(d.on_token(&alice, false, at(1590)).revoked);
        assert!(d.clock_target(at(1590)).is_none(), "no holder now");
        lease(&mut d, "alice", "acquire", at(1595));
        assert!(
            d.signals(at(1595)).clock_synced,
            "the new session kept its offset"
        );
        // Its token goes: the session ends (and the lease with it).
        d.on_token(&alice, false, at(1600));
        assert_eq!(d.sessions(), 0);
        lease(&mut d, "alice", "acquire", at(1700));
        assert!(!d.signals(at(1700)).clock_synced);
    }

    #[test]
    fn an_exchange_from_an_ended_session_does_not_count() {
        let mut d = desk();
        let alice = op("alice");
        d.on_token(&alice, true, at(0));
        lease(&mut d, "alice", "acquire", at(0));
        let (o, g) = d.clock_target(at(1)).unwrap();
        d.on_token(&alice, true, at(2)); // operator restarted while the exchange was out
        let x = ClockExchange {
            t0_site_ns: at(1).wall_ns,
            t1_remote_ns: at(1).wall_ns + OP_AHEAD_NS,
            t2_site_ns: at(3).wall_ns,
        };
        assert!(!d.on_clock_reply(&o, g, x));
        assert!(!d.signals(at(3)).clock_synced);
    }

    #[test]
    fn clock_map_stays_bounded_under_a_flood_of_tokens() {
        let mut d = desk();
        d.on_token(&op("alice"), true, at(0));
        lease(&mut d, "alice", "acquire", at(0));
        exchange(&mut d, at(1), 10);
        for i in 0..1000 {
            d.on_token(&op(&format!("bot{i}")), true, at(2));
        }
        assert!(d.sessions() <= super::super::clock::MAX_SESSIONS);
        assert!(
            d.signals(at(3)).clock_synced,
            "the holder's session survives"
        );
    }

    #[test]
    fn malformed_lease_queries_are_counted_and_do_not_touch_the_lease() {
        let mut d = Desk::new(Keys::new(&CellId::new("cell1").unwrap()), false, 1000 * MS);
        let a = lease(&mut d, "alice", "acquire", at(0));
        assert!(a.malformed && !a.reply.granted);
        assert_eq!(d.signals(at(0)).lease_deadline_ns, None);
        let k = d.on_lease(
            LeaseForm::Keyed,
            "teleop/cell1/site/lease/alice",
            "action=acquire",
            at(0),
        );
        assert!(k.reply.granted && !k.malformed);
    }

    #[test]
    fn estop_payload_of_any_kind_revokes() {
        let mut d = desk();
        lease(&mut d, "alice", "acquire", at(0));
        let good = encode(&EStop {
            source: "observer".into(),
            reason: "test".into(),
            t_ns: 1,
        })
        .unwrap();
        let v = d.on_estop(Payload::of(&good));
        assert_eq!(v.estop.unwrap().source, "observer");
        assert_eq!(v.former_holder, Some(op("alice")));
        assert_eq!(v.fault.code, "estop");
        let v = d.on_estop(Payload::TooLarge { len: 1 << 20 });
        assert!(v.estop.is_none() && v.error.unwrap().contains("exceeds"));
        assert_eq!(v.former_holder, None);
    }
}
