//! Per-operator clock sync (docs/CONTRACT.md §3, §6.2): NTP-style exchanges with the operator's
//! clock queryable; the minimum-RTT sample of a sliding window gives the offset, the median RTT/2
//! of the window gives the link's one-way latency, and the one-way latency of each command is
//! judged on the site clock with the offset.
//!
//! Owns: [`ClockSync`] (one session's estimate), [`ClockBook`] (the sessions of the operators
//! whose liveliness token is live, at most [`MAX_SESSIONS`]) and [`Now`] (the site's time as the
//! handlers see it: monotonic, and the same instant mapped once to wall time).
//! Must never: read a clock (times are passed in), do I/O, grow per operator id without bound,
//! or take a link latency from the commands' own ages.

use teleop_protocol::OperatorId;
use teleop_protocol::time::ClockExchange;

use super::control::WallClock;

/// Exchanges kept; at 4 Hz this is the last 4 s.
pub const WINDOW: usize = 16;

/// Sessions the site keeps a clock for (operators with a live liveliness token, plus a holder
/// without one). An id past this evicts the oldest session that is not the lease holder's.
pub const MAX_SESSIONS: usize = 32;

/// The site's time for one handler call: the monotonic clock, and the same instant on the wall
/// clock through the one [`WallClock`] mapping taken at start, so a wall-clock step never moves
/// a receive time or an exchange stamp.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Now {
    /// Site monotonic ns.
    pub mono_ns: u64,
    /// The same instant as wall-clock ns since the Unix epoch (mapped, never read).
    pub wall_ns: u64,
}

impl Now {
    /// `mono_ns` mapped through `clock`.
    pub fn at(clock: &WallClock, mono_ns: u64) -> Self {
        Self {
            mono_ns,
            wall_ns: clock.wall_ns(mono_ns),
        }
    }

    /// The wall-clock time of another monotonic instant (e.g. a lease expiry).
    pub fn wall_of(&self, mono_ns: u64) -> u64 {
        let d = mono_ns as i128 - self.mono_ns as i128;
        (self.wall_ns as i128 + d).max(0) as u64
    }
}

/// A clock-offset estimator for one operator session.
#[derive(Debug, Clone, Default)]
pub struct ClockSync {
    samples: [Option<ClockExchange>; WINDOW],
    next: usize,
}

/// The current estimate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ClockEstimate {
    /// Operator clock minus site clock, ns.
    pub offset_ns: i64,
    /// Round trip of the best sample, ns.
    pub rtt_ns: i64,
}

impl ClockSync {
    /// An empty estimator.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds one exchange (site ns before/after — monotonic mapped to wall —, operator ns in the
    /// reply).
    pub fn add(&mut self, x: ClockExchange) {
        if x.t2_site_ns < x.t0_site_ns {
            return; // the site clock stepped backwards during the exchange: useless sample
        }
        self.samples[self.next] = Some(x);
        self.next = (self.next + 1) % WINDOW;
    }

    /// Forgets everything (operator restarted or changed).
    pub fn clear(&mut self) {
        *self = Self::default();
    }

    /// The minimum-RTT sample's offset, or `None` before the first exchange.
    pub fn estimate(&self) -> Option<ClockEstimate> {
        self.samples
            .iter()
            .flatten()
            .min_by_key(|x| x.rtt_ns())
            .map(|x| ClockEstimate {
                offset_ns: x.offset_ns(),
                rtt_ns: x.rtt_ns(),
            })
    }

    /// The link's one-way latency: half the median RTT of the window (the upper median for an
    /// even count), ns; `None` before the first exchange. From the exchanges only, so a burst
    /// of late commands cannot widen it (docs/CONTRACT.md §6.2).
    pub fn link_one_way_ns(&self) -> Option<i64> {
        let mut rtts = [0i64; WINDOW];
        let mut n = 0;
        for x in self.samples.iter().flatten() {
            rtts[n] = x.rtt_ns();
            n += 1;
        }
        if n == 0 {
            return None;
        }
        let s = &mut rtts[..n];
        s.sort_unstable();
        Some(s[n / 2] / 2)
    }

    /// One-way latency (ns) of a message stamped `sent_remote_ns` on the operator clock and
    /// received at `recv_site_ns` on the site clock; `None` without an estimate.
    pub fn latency_ns(&self, sent_remote_ns: u64, recv_site_ns: u64) -> Option<i64> {
        let e = self.estimate()?;
        let sent_site = sent_remote_ns as i128 - e.offset_ns as i128;
        Some((recv_site_ns as i128 - sent_site) as i64)
    }
}

#[derive(Debug, Clone)]
struct Session {
    op: OperatorId,
    /// Live liveliness tokens of this id (0: a lease holder without a token).
    tokens: u32,
    /// Distinguishes it from an earlier session of the same id.
    generation: u64,
    sync: ClockSync,
}

/// The clock of each operator session, bounded. A session is an operator's liveliness token:
/// a new token is a new session (its offset is unknown again), the token's end ends it. A
/// lease re-grant keeps it. A lease holder without a token gets a session that lasts while it
/// holds the lease (each fresh grant starts it again: without a token there is no session to
/// recognise).
#[derive(Debug, Clone, Default)]
pub struct ClockBook {
    sessions: Vec<Session>,
    generations: u64,
}

impl ClockBook {
    /// An empty book.
    pub fn new() -> Self {
        Self::default()
    }

    fn find(&self, op: &OperatorId) -> Option<usize> {
        self.sessions.iter().position(|s| &s.op == op)
    }

    fn next_generation(&mut self) -> u64 {
        self.generations += 1;
        self.generations
    }

    /// Makes room for one more session, never evicting `keep`.
    fn make_room(&mut self, keep: Option<&OperatorId>) {
        while self.sessions.len() >= MAX_SESSIONS {
            match self.sessions.iter().position(|s| Some(&s.op) != keep) {
                Some(i) => {
                    self.sessions.remove(i);
                }
                None => return,
            }
        }
    }

    /// A liveliness token of `op` appeared: a new session (its clock starts unknown). `holder`
    /// is never evicted to make room.
    pub fn token_appeared(&mut self, op: &OperatorId, holder: Option<&OperatorId>) {
        let generation = self.next_generation();
        match self.find(op) {
            Some(i) => {
                let s = &mut self.sessions[i];
                s.tokens = s.tokens.saturating_add(1);
                s.generation = generation;
                s.sync.clear();
            }
            None => {
                self.make_room(holder);
                self.sessions.push(Session {
                    op: op.clone(),
                    tokens: 1,
                    generation,
                    sync: ClockSync::new(),
                });
            }
        }
    }

    /// A liveliness token of `op` went; returns whether that ended its session (its last token).
    pub fn token_gone(&mut self, op: &OperatorId) -> bool {
        let Some(i) = self.find(op) else {
            return false;
        };
        let s = &mut self.sessions[i];
        s.tokens = s.tokens.saturating_sub(1);
        if s.tokens == 0 {
            self.sessions.remove(i);
            true
        } else {
            false
        }
    }

    /// The lease was granted to `op`; `fresh` when the holder changed. A session with a token
    /// survives; a tokenless one starts again on a fresh grant, and tokenless sessions of other
    /// operators end.
    pub fn granted(&mut self, op: &OperatorId, fresh: bool) {
        if fresh {
            self.sessions.retain(|s| s.tokens > 0 || &s.op == op);
        }
        match self.find(op) {
            Some(i) if self.sessions[i].tokens == 0 && fresh => {
                let generation = self.next_generation();
                let s = &mut self.sessions[i];
                s.generation = generation;
                s.sync.clear();
            }
            Some(_) => {}
            None => {
                let generation = self.next_generation();
                self.make_room(Some(op));
                self.sessions.push(Session {
                    op: op.clone(),
                    tokens: 0,
                    generation,
                    sync: ClockSync::new(),
                });
            }
        }
    }

    /// The current session of `op`, for an exchange about to start.
    pub fn generation(&self, op: &OperatorId) -> Option<u64> {
        self.find(op).map(|i| self.sessions[i].generation)
    }

    /// Adds an exchange to `op`'s session if it is still the one the exchange started in;
    /// returns whether it was added. Never creates a session.
    pub fn add(&mut self, op: &OperatorId, generation: u64, x: ClockExchange) -> bool {
        match self.find(op) {
            Some(i) if self.sessions[i].generation == generation => {
                self.sessions[i].sync.add(x);
                true
            }
            _ => false,
        }
    }

    /// The clock of `op`'s current session.
    pub fn get(&self, op: &OperatorId) -> Option<&ClockSync> {
        self.find(op).map(|i| &self.sessions[i].sync)
    }

    /// Sessions kept.
    pub fn len(&self) -> usize {
        self.sessions.len()
    }

    /// Whether no session is kept.
    pub fn is_empty(&self) -> bool {
        self.sessions.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn op(s: &str) -> OperatorId {
        OperatorId::new(s).unwrap()
    }

    fn x(t0_ms: u64, rtt_ms: u64, offset_ms: u64) -> ClockExchange {
        ClockExchange {
            t0_site_ns: t0_ms * MS,
            t1_remote_ns: (t0_ms + rtt_ms / 2 + offset_ms) * MS,
            t2_site_ns: (t0_ms + rtt_ms) * MS,
        }
    }

    #[test]
    fn min_rtt_sample_wins() {
        let mut c = ClockSync::new();
        assert!(c.estimate().is_none());
        // Operator clock is 2 s ahead. A congested exchange (asymmetric, 80 ms out, 0 back)
        // would bias the offset by 40 ms; the clean 10 ms exchange must win.
        c.add(ClockExchange {
            t0_site_ns: 1000 * MS,
            t1_remote_ns: 3080 * MS,
            t2_site_ns: 1080 * MS,
        });
        c.add(ClockExchange {
            t0_site_ns: 2000 * MS,
            t1_remote_ns: 4005 * MS,
            t2_site_ns: 2010 * MS,
        });
        let e = c.estimate().unwrap();
        assert_eq!(e.rtt_ns, 10 * MS as i64);
        assert_eq!(e.offset_ns, 2000 * MS as i64);
        // A command sent at operator 5000 ms (= site 3000 ms) received at site 3025 ms.
        assert_eq!(c.latency_ns(5000 * MS, 3025 * MS), Some(25 * MS as i64));
    }

    #[test]
    fn window_slides() {
        let mut c = ClockSync::new();
        c.add(ClockExchange {
            t0_site_ns: 0,
            t1_remote_ns: 1,
            t2_site_ns: 2,
        });
        for i in 0..WINDOW as u64 {
            let t0 = (i + 1) * 1000 * MS;
            c.add(ClockExchange {
                t0_site_ns: t0,
                t1_remote_ns: t0 + 5 * MS,
                t2_site_ns: t0 + 10 * MS,
            });
        }
        assert_eq!(
            c.estimate().unwrap().rtt_ns,
            10 * MS as i64,
            "old best slid out"
        );
    }

    #[test]
    fn backwards_exchange_ignored() {
        let mut c = ClockSync::new();
        c.add(ClockExchange {
            t0_site_ns: 10,
            t1_remote_ns: 5,
            t2_site_ns: 5,
        });
        assert!(c.estimate().is_none());
    }

    #[test]
    fn link_is_half_the_median_rtt_not_the_best() {
        let mut c = ClockSync::new();
        assert_eq!(c.link_one_way_ns(), None);
        // A 200 ms WAN hop with one lucky 20 ms exchange and one 900 ms outlier.
        for (i, rtt) in [400, 20, 400, 900, 400].into_iter().enumerate() {
            c.add(x(1000 * i as u64, rtt, 7));
        }
        assert_eq!(c.link_one_way_ns(), Some(200 * MS as i64));
        assert_eq!(c.estimate().unwrap().rtt_ns, 20 * MS as i64);
    }

    #[test]
    fn session_survives_regrant_and_ends_with_its_token() {
        let mut b = ClockBook::new();
        let a = op("alice");
        b.token_appeared(&a, None);
        b.granted(&a, true);
        let g = b.generation(&a).unwrap();
        assert!(b.add(&a, g, x(0, 10, 5)));
        assert!(b.get(&a).unwrap().estimate().is_some());
        // Lease expired and re-granted (fresh) to the same session: the offset stays.
        b.granted(&a, true);
        b.granted(&a, false);
        assert!(b.get(&a).unwrap().estimate().is_some(), "re-grant kept it");
        // A new token: a new session, the offset is unknown again; the old exchange is refused.
        b.token_appeared(&a, None);
        assert!(b.get(&a).unwrap().estimate().is_none(), "new session");
        assert!(
            !b.add(&a, g, x(100, 10, 5)),
            "stale exchange of the old session"
        );
        // Two tokens live: the older one going does not end the session.
        assert!(!b.token_gone(&a));
        let g2 = b.generation(&a).unwrap();
        assert!(b.add(&a, g2, x(200, 10, 5)));
        assert!(b.token_gone(&a), "last token gone");
        assert!(b.get(&a).is_none());
        assert!(b.is_empty());
    }

    #[test]
    fn tokenless_holder_restarts_on_each_fresh_grant_and_ends_when_the_lease_moves() {
        let mut b = ClockBook::new();
        let (a, c) = (op("alice"), op("carol"));
        b.granted(&a, true);
        let g = b.generation(&a).unwrap();
        assert!(b.add(&a, g, x(0, 10, 5)));
        b.granted(&a, false);
        assert!(b.get(&a).unwrap().estimate().is_some(), "renew keeps it");
        b.granted(&a, true);
        assert!(
            b.get(&a).unwrap().estimate().is_none(),
            "no token: new session"
        );
        b.granted(&c, true);
        assert!(b.get(&a).is_none(), "tokenless session ends with the lease");
        assert_eq!(b.len(), 1);
    }

    #[test]
    fn bounded_and_never_evicts_the_holder() {
        let mut b = ClockBook::new();
        let holder = op("holder");
        b.token_appeared(&holder, None);
        let g = b.generation(&holder).unwrap();
        b.add(&holder, g, x(0, 10, 5));
        for i in 0..10 * MAX_SESSIONS {
            b.token_appeared(&op(&format!("m{i}")), Some(&holder));
            assert!(b.len() <= MAX_SESSIONS);
        }
        assert_eq!(b.len(), MAX_SESSIONS);
        assert!(b.get(&holder).unwrap().estimate().is_some());
        assert!(b.get(&op("m0")).is_none(), "oldest evicted");
    }

    #[test]
    fn now_maps_monotonic_time_through_one_offset() {
        let clock = WallClock::now_offset();
        let a = Now::at(&clock, 5_000 * MS);
        let b = Now::at(&clock, 5_250 * MS);
        // Wall time advances exactly as the monotonic clock does, whatever the system clock does.
        assert_eq!(b.wall_ns - a.wall_ns, 250 * MS);
        assert_eq!(a.wall_of(5_250 * MS), b.wall_ns);
        assert_eq!(b.wall_of(5_000 * MS), a.wall_ns);
    }
}
