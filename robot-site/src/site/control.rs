//! The control thread: one named `std::thread` that, every controller cycle, wakes phase-locked
//! to the driver's sends and runs one [`ControlCycle::step`] (`site::cycle`: the newest encoder
//! feedback from the driver, admitted commands and requests into the [`Pipeline`], the step, the
//! joint command into the driver's latest-value cell). The same step runs in `eval`.
//!
//! It owns the pipeline (inside the cycle). It never awaits, never takes a lock, never logs and
//! never allocates on the per-cycle path: the async side talks to it only through bounded
//! lock-free queues (commands and requests in; snapshots, events and recorder samples out,
//! newest wins or counted drops) and atomics. Commands it has consumed go back to the async side to be freed there.
//! E-stops are a sticky latch, not a queued request: an atomic counter
//! ([`ControlShared::raise_estop`]) that the thread acts on first every cycle, ahead of every
//! queued request, and that only a reset requested after the newest e-stop clears
//! ([`EstopLatch`], docs/CONTRACT.md §6.1).
//!
//! It also owns the decisions of two safety rules at the controller side of the pipeline (the
//! cycle applies them every step):
//! - the controlled stop (docs/CONTRACT.md §6.1, "stopping the process is a hold"): after
//!   [`Control::begin_stop`] the pipeline holds ([`HoldReason::Shutdown`]), commands are
//!   discarded, and the loop keeps cycling until [`stop_verdict`] says the commanded joints are
//!   at rest (or the controller has stopped, or [`STOP_BOUND_NS`] passed); only then does it end
//!   and the driver send END — never END at speed (docs/reference/melfa.md §4);
//! - the wrench's age ([`wrench_watch`]): with an F/T source, a sample older than
//!   [`wrench_stale_after_ns`] while engaged holds ([`HoldReason::WrenchStale`]); without one,
//!   `Snapshot.force_monitoring` is false and the recorder gets no wrench.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;

use crossbeam_queue::ArrayQueue;
use nalgebra::Isometry3;
use teleop_protocol::Valid;
use teleop_protocol::messages::{DeltaCommand, SiteState};

use super::cycle::{ControlCycle, ControllerPort};
use crate::kinematics::Joints;
use crate::melfa::driver::DriverHandle;
use crate::melfa::mono_now_ns;
use crate::melfa::realtime::{RtPolicy, enter_realtime};
use crate::pipeline::intake::{CmdAge, Reject};
use crate::pipeline::supervisor::{EdgeLimit, FaultReason, HoldReason, PipelineEvent};
use crate::pipeline::{Pipeline, PipelineCounters};
use crate::record::RecordSink;

/// A command the async side admitted (decoded, validated, lease-checked).
#[derive(Debug)]
pub struct Inbound {
    /// The command.
    pub cmd: Valid<DeltaCommand>,
    /// Its age as judged on arrival (site clock, after the clock offset), or unsynced.
    pub age: CmdAge,
    /// When the site received it, site monotonic ns (the latency ledger's `network` end).
    pub rx_mono_ns: u64,
}

/// Requests from the async side.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Request {
    /// Hold (watchdog or lease).
    Hold(HoldReason),
    /// Emergency stop: the same as [`ControlShared::raise_estop`] (which does not queue, so it
    /// cannot be lost behind a full queue; prefer it).
    Estop,
    /// Clear fault / e-stop (also resets the controller's alarm). `estops_seen` is
    /// [`ControlShared::estops_raised`] when the reset was requested: a reset requested before an
    /// e-stop never clears it (docs/CONTRACT.md §6.1).
    Reset {
        /// E-stops raised before this reset was requested.
        estops_seen: u64,
    },
    /// A fault raised outside the control thread.
    Fault(FaultReason),
}

/// What the control thread reports.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ControlEvent {
    /// A pipeline transition or trip.
    Pipeline(PipelineEvent),
    /// A command the pipeline rejected (`op` is lost; `seq` kept).
    Rejected {
        /// Command sequence number.
        seq: u64,
        /// Why.
        reject: Reject,
        /// Site wall-clock time, ns.
        t_ns: u64,
    },
    /// The controller link was lost.
    LinkLost {
        /// Missed cycles.
        missed_cycles: u32,
        /// Site wall-clock time, ns.
        t_ns: u64,
    },
    /// The controller link came back.
    LinkRestored {
        /// Site wall-clock time, ns.
        t_ns: u64,
    },
    /// The controller reported an alarm.
    Alarm {
        /// Alarm number.
        number: u32,
        /// Site wall-clock time, ns.
        t_ns: u64,
    },
    /// A reset of the controller failed.
    ResetFailed {
        /// Site wall-clock time, ns.
        t_ns: u64,
    },
}

/// The newest state, for publishers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Snapshot {
    /// Site wall-clock time, ns since the Unix epoch.
    pub t_ns: u64,
    /// Cycle counter.
    pub cycle: u64,
    /// State after the step.
    pub state: SiteState,
    /// Measured joints, rad.
    pub q_meas_rad: Joints,
    /// Measured joint velocity, rad/s.
    pub qd_meas_rad_s: Joints,
    /// Joint command sent, rad.
    pub q_cmd_rad: Joints,
    /// Measured tool pose (FK of the encoders).
    pub measured: Isometry3<f64>,
    /// Operator target, while engaged.
    pub target: Option<Isometry3<f64>>,
    /// Pose of the command.
    pub commanded: Isometry3<f64>,
    /// Wrench in the tool frame, N and N·m.
    pub wrench_tool: [f64; 6],
    /// Pipeline counters.
    pub counters: PipelineCounters,
    /// Controller replies arriving.
    pub connected: bool,
    /// Controller replies missed since start.
    pub missed_replies: u64,
    /// A live wrench source feeds the force watchdog (false: no F/T monitor, or its samples
    /// are stale); `Wrench` is not published without one.
    pub force_monitoring: bool,
    /// Why the edge guard slowed or stopped the arm, if it did.
    pub limit: Option<EdgeLimit>,
    /// The controller's cycle as the driver measures it from reply times, ms (None until known).
    pub cycle_ms_measured: Option<f64>,
}

/// Shared between the control thread and the async side.
#[derive(Debug)]
pub struct ControlShared {
    /// Admitted commands (newest wins when full).
    pub inbox: ArrayQueue<Inbound>,
    /// Consumed commands, returned to be freed off the control thread.
    pub spent: ArrayQueue<Inbound>,
    /// Requests.
    pub requests: ArrayQueue<Request>,
    /// Operators whose session ended or restarted: forget their sequence counters (a restarted
    /// operator counts from 1 again). Rare; not on the per-cycle path.
    pub forget: ArrayQueue<String>,
    /// Events out (counted drops when full).
    pub events: ArrayQueue<ControlEvent>,
    /// Finished latency-ledger entries out (`site::ledger`; newest wins when full).
    pub ledger: ArrayQueue<super::ledger::LedgerEntry>,
    /// Control steps that ended after the driver's next send was due (their set-point waited a
    /// cycle).
    pub late_steps: AtomicU64,
    /// Histogram of the time from a step's end to the next send due, [`MARGIN_BUCKET_NS`] wide.
    pub margin_hist: [AtomicU64; MARGIN_BUCKETS],
    /// Newest snapshot (capacity 1, newest wins).
    pub snapshot: ArrayQueue<Snapshot>,
    /// Latency speed scale as f64 bits.
    speed_scale_bits: AtomicU64,
    /// Events dropped because the queue was full.
    pub events_dropped: AtomicU64,
    /// Commands dropped because the inbox was full.
    pub inbox_dropped: AtomicU64,
    /// Cycles in which no feedback arrived.
    pub cycles_without_feedback: AtomicU64,
    /// The e-stop latch: e-stops raised since start (any e-stop message adds one). The control
    /// thread checks it every cycle, ahead of every queued request (docs/CONTRACT.md §6.1).
    estops_raised: AtomicU64,
    /// When the current lease expires, site monotonic ns; 0 = no holder. Written by the Zenoh
    /// side on every grant, renew, touch and release; the control thread holds on expiry.
    lease_deadline_mono_ns: AtomicU64,
    /// The lease holder's link one-way latency from its clock exchange (median RTT/2), ns;
    /// `u64::MAX` = unknown (no clock sync yet).
    link_one_way_ns: AtomicU64,
    /// The lease holder's command latency p95 over the last second, ns; `u64::MAX` = unknown.
    latency_p95_ns: AtomicU64,
    stop: AtomicBool,
}

impl Default for ControlShared {
    fn default() -> Self {
        Self::new()
    }
}

impl ControlShared {
    /// Counts one step that ended `margin_ns` before the next send was due (negative: after).
    pub fn note_step_margin(&self, margin_ns: i64) {
        match u64::try_from(margin_ns) {
            Ok(m) => {
                let b = ((m / MARGIN_BUCKET_NS) as usize).min(MARGIN_BUCKETS - 1);
                self.margin_hist[b].fetch_add(1, Ordering::Relaxed);
            }
            Err(_) => {
                self.late_steps.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// The late steps and the margin histogram so far (the measured margin of [`PHASE_NUM`]).
    pub fn step_margins(&self) -> (u64, [u64; MARGIN_BUCKETS]) {
        (
            self.late_steps.load(Ordering::Relaxed),
            std::array::from_fn(|i| self.margin_hist[i].load(Ordering::Relaxed)),
        )
    }

    /// Empty queues, no lease holder, latencies unknown, the minimum speed scale.
    pub fn new() -> Self {
        Self {
            inbox: ArrayQueue::new(64),
            spent: ArrayQueue::new(64),
            requests: ArrayQueue::new(32),
            forget: ArrayQueue::new(16),
            events: ArrayQueue::new(1024),
            ledger: ArrayQueue::new(256),
            late_steps: AtomicU64::new(0),
            margin_hist: std::array::from_fn(|_| AtomicU64::new(0)),
            snapshot: ArrayQueue::new(1),
            speed_scale_bits: AtomicU64::new(0.25f64.to_bits()),
            events_dropped: AtomicU64::new(0),
            inbox_dropped: AtomicU64::new(0),
            cycles_without_feedback: AtomicU64::new(0),
            estops_raised: AtomicU64::new(0),
            lease_deadline_mono_ns: AtomicU64::new(0),
            link_one_way_ns: AtomicU64::new(u64::MAX),
            latency_p95_ns: AtomicU64::new(u64::MAX),
            stop: AtomicBool::new(false),
        }
    }

    /// Admits a command (newest wins when the inbox is full).
    pub fn admit(&self, inbound: Inbound) {
        if self.inbox.force_push(inbound).is_some() {
            self.inbox_dropped.fetch_add(1, Ordering::Relaxed);
        }
        // Free what the control thread handed back.
        while self.spent.pop().is_some() {}
    }

    /// Sends a request; false if the queue is full (requests are rare; never expected).
    pub fn request(&self, r: Request) -> bool {
        self.requests.push(r).is_ok()
    }

    /// Raises the e-stop latch (never blocks, never fails).
    pub fn raise_estop(&self) {
        self.estops_raised.fetch_add(1, Ordering::AcqRel);
    }

    /// E-stops raised since start.
    pub fn estops_raised(&self) -> u64 {
        self.estops_raised.load(Ordering::Acquire)
    }

    /// Requests a reset that may clear only the e-stops raised before now; false if the request
    /// queue is full.
    pub fn request_reset(&self) -> bool {
        self.request(Request::Reset {
            estops_seen: self.estops_raised(),
        })
    }

    /// Sets when the current lease expires (site monotonic ns), `None` = no holder.
    pub fn set_lease_deadline(&self, deadline_mono_ns: Option<u64>) {
        self.lease_deadline_mono_ns
            .store(deadline_mono_ns.unwrap_or(0), Ordering::Release);
    }

    /// When the current lease expires (site monotonic ns), `None` = no holder.
    pub fn lease_deadline(&self) -> Option<u64> {
        Some(self.lease_deadline_mono_ns.load(Ordering::Acquire)).filter(|&d| d != 0)
    }

    /// Sets the holder's link one-way latency (ns), `None` = unknown.
    pub fn set_link_one_way(&self, ns: Option<u64>) {
        self.link_one_way_ns.store(
            ns.map_or(u64::MAX, |v| v.min(u64::MAX - 1)),
            Ordering::Release,
        );
    }

    /// The holder's link one-way latency (ns), `None` = unknown.
    pub fn link_one_way(&self) -> Option<u64> {
        Some(self.link_one_way_ns.load(Ordering::Acquire)).filter(|&v| v != u64::MAX)
    }

    /// Sets the holder's command latency p95 (ns), `None` = unknown.
    pub fn set_latency_p95(&self, ns: Option<u64>) {
        self.latency_p95_ns.store(
            ns.map_or(u64::MAX, |v| v.min(u64::MAX - 1)),
            Ordering::Release,
        );
    }

    /// The holder's command latency p95 (ns), `None` = unknown.
    pub fn latency_p95(&self) -> Option<u64> {
        Some(self.latency_p95_ns.load(Ordering::Acquire)).filter(|&v| v != u64::MAX)
    }

    /// Sets the latency speed scale in [0, 1].
    pub fn set_speed_scale(&self, s: f64) {
        self.speed_scale_bits
            .store(s.clamp(0.0, 1.0).to_bits(), Ordering::Relaxed);
    }

    /// The latency speed scale.
    pub fn speed_scale(&self) -> f64 {
        f64::from_bits(self.speed_scale_bits.load(Ordering::Relaxed))
    }

    /// The newest snapshot (peeked, kept for the next reader).
    pub fn latest(&self) -> Option<Snapshot> {
        let s = self.snapshot.pop()?;
        let _ = self.snapshot.force_push(s);
        Some(s)
    }

    /// Whether the controlled stop was requested ([`Control::begin_stop`]).
    pub fn stop_requested(&self) -> bool {
        self.stop.load(Ordering::Acquire)
    }

    /// Requests the controlled stop (what [`Control::begin_stop`] does; for a loop run
    /// without a `Control`, such as the eval's).
    pub fn request_stop(&self) {
        self.stop.store(true, Ordering::Release);
    }

    pub(crate) fn emit(&self, e: ControlEvent) {
        if self.events.push(e).is_err() {
            self.events_dropped.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// The running control thread.
#[derive(Debug)]
pub struct Control {
    shared: Arc<ControlShared>,
    thread: Option<JoinHandle<(DriverHandle, Option<StopOutcome>)>>,
}

/// Maps site monotonic time to wall-clock time with one offset taken at start, so recorded
/// stamps are both comparable with other machines and strictly monotonic.
#[derive(Debug, Clone, Copy)]
pub struct WallClock {
    offset_ns: i128,
}

impl WallClock {
    /// Captures the offset now.
    pub fn now_offset() -> Self {
        let wall = teleop_protocol::time::unix_now_ns() as i128;
        Self {
            offset_ns: wall - mono_now_ns() as i128,
        }
    }
    /// A fixed mapping: wall = monotonic + `offset_ns` (an injected clock: eval, tests).
    pub fn with_offset(offset_ns: i128) -> Self {
        Self { offset_ns }
    }
    /// Wall-clock ns for a monotonic stamp.
    pub fn wall_ns(&self, mono_ns: u64) -> u64 {
        (mono_ns as i128 + self.offset_ns).max(0) as u64
    }
}

impl Control {
    /// Starts the thread. The pipeline is seeded from the driver's first encoder reading.
    /// `realtime` is the scheduling the thread asks for (`(policy, SCHED_FIFO priority)`): the
    /// site asks for one step below the driver's, so the cycle keeper always wins, but the
    /// step is not starved by the rest of the process either (a shutdown's burst of tokio and
    /// Zenoh work made it late right at a stop request: the driver then coasted a cycle and
    /// caught up within its shaper's bound).
    pub fn start(
        pipeline: Pipeline,
        driver: DriverHandle,
        cycle_ns: u64,
        recorder: Option<RecordSink>,
        clock: WallClock,
        realtime: (RtPolicy, i32),
    ) -> std::io::Result<Self> {
        let shared = Arc::new(ControlShared::new());
        let s = shared.clone();
        let q0 = driver.initial_q_rad();
        let thread = std::thread::Builder::new()
            .name("site-control".into())
            .spawn(move || {
                // A refusal warns once and carries on with normal scheduling.
                let _ = enter_realtime("site-control", realtime.0, realtime.1);
                let mut l = Loop {
                    cycle: ControlCycle::new(pipeline, &q0, cycle_ns, recorder),
                    port: driver,
                    shared: s,
                    clock,
                    ticker: MonoTicker,
                    cycle_ns,
                };
                let outcome = l.run();
                (l.port, outcome)
            })?;
        Ok(Self {
            shared,
            thread: Some(thread),
        })
    }

    /// The shared queues.
    pub fn shared(&self) -> &Arc<ControlShared> {
        &self.shared
    }

    /// Starts the controlled stop without waiting (docs/CONTRACT.md §6.1, "stopping the process is
    /// a hold"): from the next cycle the pipeline holds, operators' commands are discarded, and
    /// the loop keeps braking until the commanded joints are at rest. Idempotent.
    pub fn begin_stop(&self) {
        self.shared.request_stop();
    }

    /// Stops the thread after the controlled stop (at rest, the controller stopped, or
    /// [`STOP_BOUND_NS`] passed, logged); the driver is handed back (shut it down to send END).
    pub fn stop(mut self) -> Option<DriverHandle> {
        self.stop_inner()
    }

    fn stop_inner(&mut self) -> Option<DriverHandle> {
        self.begin_stop();
        let (driver, outcome) = self.thread.take()?.join().ok()?;
        match outcome {
            Some(StopOutcome::AtRest { cycles }) => {
                tracing::info!("control stopped: arm at rest after {cycles} braking cycles");
            }
            Some(StopOutcome::ControllerStopped) => {
                tracing::info!("control stopped: the controller had already stopped (fault)");
            }
            Some(StopOutcome::GaveUp { step_rad }) => tracing::warn!(
                "control stopped: still moving after {} s of braking (last commanded step \
                 {step_rad:.2e} rad); sending END anyway",
                STOP_BOUND_NS as f64 * 1e-9
            ),
            None => {}
        }
        Some(driver)
    }
}

impl Drop for Control {
    fn drop(&mut self) {
        if let Some(d) = self.stop_inner() {
            let _ = d.shutdown();
        }
    }
}

/// Where in the driver's cycle the control thread runs: 70 % after a MOVE went out (as late
/// as is safe, so a command that arrived before the step reaches the next MOVE
/// 30 % of a cycle later instead of 60 %), leaving 1.05 ms of a 3.5 ms cycle for the step (tens
/// of µs in a release build) and the thread's wake-up before the next send takes the set-point.
/// The margin is measured ([`ControlShared::step_margins`]) and benchmarked
/// (`tests/benches/latency.rs`, hand → first MOVE); a step that misses it is not a fault, the driver re-sends the previous
/// set-point (the shaper's coast) and the next send takes the newer one.
pub(crate) const PHASE_NUM: u64 = 7;
/// See [`PHASE_NUM`].
pub(crate) const PHASE_DEN: u64 = 10;

/// Buckets of [`ControlShared::step_margins`], 100 µs each from 0.
pub const MARGIN_BUCKETS: usize = 40;
/// Width of a margin bucket, ns.
pub const MARGIN_BUCKET_NS: u64 = 100_000;

/// The next wake-up, phase-locked to the driver: the first instant `last_send + phase + n·cycle`
/// at least half a cycle after the previous wake-up. Two free-running 3.5 ms loops drift, and
/// near the crossing the driver would see zero set-points one cycle and two the next; locked,
/// it takes exactly one per cycle. Before the first send it free-runs.
fn next_wake_ns(prev_wake_ns: u64, last_send_ns: u64, cycle_ns: u64) -> u64 {
    if last_send_ns == 0 {
        return prev_wake_ns + cycle_ns;
    }
    let anchor = last_send_ns + cycle_ns * PHASE_NUM / PHASE_DEN;
    let earliest = prev_wake_ns + cycle_ns / 2;
    if anchor >= earliest {
        // The driver is ahead of us (we stalled, or it just re-anchored): never wait more than
        // one cycle past `earliest`.
        let behind = (anchor - earliest) / cycle_ns;
        anchor - behind * cycle_ns
    } else {
        anchor + (earliest - anchor).div_ceil(cycle_ns) * cycle_ns
    }
}

/// Sleeps until the monotonic deadline (returns at once if it has passed).
fn sleep_until_ns(deadline_ns: u64) {
    let now = mono_now_ns();
    if deadline_ns > now {
        std::thread::sleep(std::time::Duration::from_nanos(deadline_ns - now));
    }
}

/// Offers one admitted command to the pipeline; a refusal is reported (`/site/rejects`) and,
/// when it must be announced (`epoch_not_at_origin`, docs/CONTRACT.md §6.1), announced as a
/// pipeline event (a `SiteEvent`).
pub(crate) fn offer_inbound(
    pipeline: &mut Pipeline,
    inb: &Inbound,
    now_ns: u64,
    t_wall_ns: u64,
    mut emit: impl FnMut(ControlEvent),
) -> bool {
    let r = pipeline.offer(&inb.cmd, inb.age, now_ns);
    if let Err(reject) = r {
        emit(ControlEvent::Rejected {
            seq: inb.cmd.seq,
            reject,
            t_ns: t_wall_ns,
        });
        if let Some(e) = pipeline.announcement(&reject, now_ns) {
            emit(ControlEvent::Pipeline(e));
        }
    }
    r.is_ok()
}

/// The e-stop latch as the control thread keeps it (docs/CONTRACT.md §6.1): every e-stop message
/// adds one to [`ControlShared::raise_estop`]'s counter; the thread acts on it first every cycle,
/// and only a reset requested *after* the newest e-stop clears it. Pure (the counter is passed in),
/// so the decisions are unit-tested without threads.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub(crate) struct EstopLatch {
    /// E-stops acted on (the counter when last observed).
    acted: u64,
    /// E-stops cleared by a reset (≤ `acted`).
    cleared: u64,
    /// `estops_seen` of the reset deferred until the controller link is back.
    deferred_seen: u64,
}

impl EstopLatch {
    /// Observes the counter `raised`; while latched, puts the pipeline in `estop` from any state
    /// (`fault` included) and keeps it there.
    pub(crate) fn enforce(
        &mut self,
        raised: u64,
        pipeline: &mut Pipeline,
        now_ns: u64,
    ) -> Option<PipelineEvent> {
        self.acted = self.acted.max(raised);
        if self.latched() && pipeline.state() != SiteState::Estop {
            return pipeline.estop(now_ns);
        }
        None
    }

    /// An e-stop is latched (raised and not cleared).
    pub(crate) fn latched(&self) -> bool {
        self.acted > self.cleared
    }

    /// A reset requested when `estops_seen` e-stops had been raised ([`Request::Reset`]); call
    /// [`EstopLatch::enforce`] first. If an e-stop came after the request, nothing is reset (the
    /// site stays in `estop`); else the latch clears and the pipeline resets (→ `idle`).
    pub(crate) fn reset(
        &mut self,
        estops_seen: u64,
        pipeline: &mut Pipeline,
        now_ns: u64,
    ) -> Option<PipelineEvent> {
        if self.latched() && estops_seen < self.acted {
            return None;
        }
        self.cleared = self.acted;
        pipeline.reset(now_ns)
    }

    /// Remembers a reset whose pipeline part waits for the controller link (the newest wins).
    pub(crate) fn defer(&mut self, estops_seen: u64) {
        self.deferred_seen = self.deferred_seen.max(estops_seen);
    }

    /// The deferred reset, now that fresh feedback arrived: as [`EstopLatch::reset`].
    pub(crate) fn reset_deferred(
        &mut self,
        pipeline: &mut Pipeline,
        now_ns: u64,
    ) -> Option<PipelineEvent> {
        self.reset(self.deferred_seen, pipeline, now_ns)
    }
}

/// The controlled stop gives up after this long and ENDs anyway (docs/CONTRACT.md §6.1: bounded, 2
/// s).
pub const STOP_BOUND_NS: u64 = 2_000_000_000;
/// The commanded joint speed below which the arm counts as at rest, rad/s (every joint). The
/// jerk-limited brake ends at exactly zero; this only absorbs rounding.
pub const STOP_REST_SPEED_RAD_S: f64 = 1e-3;
/// Consecutive cycles at rest before the stop ends (one quiet cycle could be a brake's
/// turning point; three cannot).
pub const STOP_REST_CYCLES: u32 = 3;

/// How the controlled stop ended.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StopOutcome {
    /// The commanded joints came to rest.
    AtRest {
        /// Cycles from the stop request to rest.
        cycles: u32,
    },
    /// The pipeline is in `fault`: the controller has stopped, nothing is commanded.
    ControllerStopped,
    /// [`STOP_BOUND_NS`] passed while still moving.
    GaveUp {
        /// The last commanded step, largest joint, rad.
        step_rad: f64,
    },
}

/// State of the controlled stop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StopWatch {
    since_ns: u64,
    q_cmd_prev: Joints,
    cycles: u32,
    quiet_cycles: u32,
}

impl StopWatch {
    /// The stop begins at `now_ns` with the command `q_cmd` just sent.
    pub fn new(now_ns: u64, q_cmd: &Joints) -> Self {
        Self {
            since_ns: now_ns,
            q_cmd_prev: *q_cmd,
            cycles: 0,
            quiet_cycles: 0,
        }
    }
}

/// The "at rest / give up" decision of the controlled stop, once per cycle with the command of
/// that cycle: `Some` ends the loop (then the driver sends END). Pure: the clock is injected.
pub fn stop_verdict(
    w: &mut StopWatch,
    now_ns: u64,
    state: SiteState,
    q_cmd: &Joints,
    cycle_ns: u64,
) -> Option<StopOutcome> {
    // `f64::max` drops a NaN: a non-finite command counts as moving, never as rest.
    let step_rad = (0..6)
        .map(|i| (q_cmd[i] - w.q_cmd_prev[i]).abs())
        .map(|d| if d.is_finite() { d } else { f64::INFINITY })
        .fold(0.0, f64::max);
    w.q_cmd_prev = *q_cmd;
    w.cycles = w.cycles.saturating_add(1);
    if state == SiteState::Fault {
        return Some(StopOutcome::ControllerStopped);
    }
    let rest_step_rad = STOP_REST_SPEED_RAD_S * cycle_ns as f64 * 1e-9;
    if step_rad <= rest_step_rad {
        w.quiet_cycles += 1;
    } else {
        w.quiet_cycles = 0;
    }
    if w.quiet_cycles >= STOP_REST_CYCLES {
        return Some(StopOutcome::AtRest { cycles: w.cycles });
    }
    if now_ns.saturating_sub(w.since_ns) >= STOP_BOUND_NS {
        return Some(StopOutcome::GaveUp { step_rad });
    }
    None
}

/// The youngest a wrench sample must be while engaged: 50 ms, and never under 4 controller
/// cycles. The driver polls the F/T monitor once per cycle and a healthy sample is one to two
/// cycles old (3.5–7 ms on a CR800-D); 50 ms (≈ 14 cycles) lets a loaded PC miss a few polls
/// without a spurious hold, and is still well inside the 70 ms link-loss window — at the
/// smooth filter's 0.35 m/s the arm moves at most 17.5 mm with the force watchdog blind. The
/// 4-cycle floor keeps slow test cycles (32 ms) from holding on every poll.
pub const WRENCH_STALE_MIN_NS: u64 = 50_000_000;

/// See [`WRENCH_STALE_MIN_NS`].
pub fn wrench_stale_after_ns(cycle_ns: u64) -> u64 {
    WRENCH_STALE_MIN_NS.max(cycle_ns.saturating_mul(4))
}

/// Whether the force watchdog can see.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WrenchWatch {
    /// No F/T source configured: force monitoring is off.
    Off,
    /// A sample younger than the limit.
    Fresh,
    /// No sample yet, or the newest is too old.
    Stale,
}

/// Judges the newest wrench sample (arrival `rx_mono_ns`) at `now_ns`. Pure.
pub fn wrench_watch(
    ft_configured: bool,
    rx_mono_ns: Option<u64>,
    now_ns: u64,
    stale_after_ns: u64,
) -> WrenchWatch {
    match (ft_configured, rx_mono_ns) {
        (false, _) => WrenchWatch::Off,
        (true, Some(rx)) if now_ns.saturating_sub(rx) <= stale_after_ns => WrenchWatch::Fresh,
        (true, _) => WrenchWatch::Stale,
    }
}

/// How the control thread's shell waits: the live one reads CLOCK_MONOTONIC and sleeps; a test
/// injects its own clock (and runs the controller's exchanges while "sleeping").
pub(crate) trait Ticker {
    /// Site monotonic time now, ns.
    fn now_ns(&mut self) -> u64;
    /// Waits until `deadline_ns` (returns at once if it has passed).
    fn sleep_until_ns(&mut self, deadline_ns: u64);
}

/// The live clock.
struct MonoTicker;

impl Ticker for MonoTicker {
    fn now_ns(&mut self) -> u64 {
        mono_now_ns()
    }
    fn sleep_until_ns(&mut self, deadline_ns: u64) {
        sleep_until_ns(deadline_ns);
    }
}

/// The control thread's shell: wake (phase-locked to the driver's sends), run one
/// [`ControlCycle::step`], sleep. Everything the cycle does is in `site::cycle`.
pub(crate) struct Loop<P: ControllerPort, T: Ticker> {
    pub(crate) cycle: ControlCycle,
    pub(crate) port: P,
    pub(crate) shared: Arc<ControlShared>,
    pub(crate) clock: WallClock,
    pub(crate) ticker: T,
    pub(crate) cycle_ns: u64,
}

impl<P: ControllerPort, T: Ticker> Loop<P, T> {
    /// Runs until the controlled stop ends; returns how it ended.
    pub(crate) fn run(&mut self) -> Option<StopOutcome> {
        let mut next = self.ticker.now_ns();
        loop {
            next = next_wake_ns(next, self.port.last_send_mono_ns(), self.cycle_ns);
            self.ticker.sleep_until_ns(next);
            let now = self.ticker.now_ns();
            if now > next + self.cycle_ns / 2 {
                next = now; // a stall: never catch up with a burst of cycles; re-lock next time
            }
            let t_wall = self.clock.wall_ns(now);
            let send_before = self.port.last_send_mono_ns();
            let out = self.cycle.step(now, t_wall, &mut self.port, &self.shared);
            if send_before != 0 {
                // The step's margin: from its end to the send that takes its set-point.
                let due = send_before.saturating_add(self.cycle_ns);
                let end = self.ticker.now_ns();
                self.shared
                    .note_step_margin(due as i64 - end.min(i64::MAX as u64) as i64);
            }
            if let Some(outcome) = out.stop {
                return Some(outcome);
            }
        }
    }
}

#[cfg(test)]
mod stop_tests {
    //! The controlled stop's decision and the wrench's age, with an injected clock.
    use super::*;

    const C: u64 = 3_500_000;

    fn at(step_rad: f64, k: u64) -> Joints {
        [step_rad * k as f64, 1.0, -1.0, 0.0, 0.5, 0.0]
    }

    #[test]
    fn the_stop_ends_only_after_three_cycles_at_rest() {
        let mut w = StopWatch::new(0, &at(0.0, 0));
        // Braking: the command still moves (1e-4 rad per cycle ≈ 0.03 rad/s) — keep going.
        let mut q = [0.0; 6];
        for k in 1..=50u64 {
            q = at(1e-4, k);
            assert_eq!(stop_verdict(&mut w, k * C, SiteState::Holding, &q, C), None);
        }
        // Two quiet cycles, then a step (a brake's turning point is not rest), then three.
        assert_eq!(
            stop_verdict(&mut w, 51 * C, SiteState::Holding, &q, C),
            None
        );
        assert_eq!(
            stop_verdict(&mut w, 52 * C, SiteState::Holding, &q, C),
            None
        );
        q[0] += 1e-5;
        assert_eq!(
            stop_verdict(&mut w, 53 * C, SiteState::Holding, &q, C),
            None
        );
        assert_eq!(
            stop_verdict(&mut w, 54 * C, SiteState::Stopped, &q, C),
            None
        );
        assert_eq!(
            stop_verdict(&mut w, 55 * C, SiteState::Stopped, &q, C),
            None
        );
        assert_eq!(
            stop_verdict(&mut w, 56 * C, SiteState::Stopped, &q, C),
            Some(StopOutcome::AtRest { cycles: 56 })
        );
    }

    #[test]
    fn rounding_below_the_rest_speed_is_rest() {
        let mut w = StopWatch::new(0, &at(0.0, 0));
        let tiny = 0.5 * STOP_REST_SPEED_RAD_S * C as f64 * 1e-9;
        let mut out = None;
        for k in 1..=3u64 {
            out = stop_verdict(&mut w, k * C, SiteState::Idle, &at(tiny, k), C);
        }
        assert_eq!(out, Some(StopOutcome::AtRest { cycles: 3 }));
    }

    #[test]
    fn a_fault_ends_the_stop_at_once_and_motion_is_given_up_on_after_two_seconds() {
        let mut w = StopWatch::new(0, &at(0.0, 0));
        assert_eq!(
            stop_verdict(&mut w, C, SiteState::Fault, &at(1e-3, 1), C),
            Some(StopOutcome::ControllerStopped)
        );
        let mut w = StopWatch::new(1_000, &at(0.0, 0));
        let mut k = 0u64;
        let out = loop {
            k += 1;
            let now = 1_000 + k * C;
            if let Some(o) = stop_verdict(&mut w, now, SiteState::Holding, &at(1e-3, k), C) {
                assert!(now - 1_000 >= STOP_BOUND_NS, "gave up early at {now}");
                break o;
            }
            assert!(now - 1_000 < STOP_BOUND_NS, "kept going past the bound");
        };
        assert!(
            matches!(out, StopOutcome::GaveUp { step_rad } if (step_rad - 1e-3).abs() < 1e-9),
            "{out:?}"
        );
        // A non-finite command is never rest.
        let mut w = StopWatch::new(0, &at(0.0, 0));
        let nan = [f64::NAN; 6];
        for k in 1..10u64 {
            assert_eq!(
                stop_verdict(&mut w, k * C, SiteState::Holding, &nan, C),
                None
            );
        }
    }

    #[test]
    fn a_wrench_has_an_age_and_no_source_means_monitoring_off() {
        let stale = wrench_stale_after_ns(C);
        assert_eq!(stale, 50_000_000);
        assert_eq!(
            wrench_stale_after_ns(32_000_000),
            128_000_000,
            "4 slow cycles"
        );
        assert_eq!(wrench_watch(false, Some(10), 10, stale), WrenchWatch::Off);
        assert_eq!(wrench_watch(false, None, 10, stale), WrenchWatch::Off);
        assert_eq!(wrench_watch(true, None, 10, stale), WrenchWatch::Stale);
        let rx = 1_000_000_000;
        assert_eq!(wrench_watch(true, Some(rx), rx, stale), WrenchWatch::Fresh);
        assert_eq!(
            wrench_watch(true, Some(rx), rx + stale, stale),
            WrenchWatch::Fresh
        );
        assert_eq!(
            wrench_watch(true, Some(rx), rx + stale + 1, stale),
            WrenchWatch::Stale
        );
        // A sample stamped after `now` (another thread's clock read) is fresh, not a panic.
        assert_eq!(
            wrench_watch(true, Some(rx), rx - 5, stale),
            WrenchWatch::Fresh
        );
    }
}

#[cfg(test)]
mod tests {
    //! The phase lock to the driver's send schedule.
    use super::next_wake_ns;

    const C: u64 = 3_500_000;

    #[test]
    fn wakes_at_a_fixed_phase_after_the_driver_send_once_per_cycle() {
        let send = 10 * C + 123_456;
        let phase = C * super::PHASE_NUM / super::PHASE_DEN;
        // From any previous wake-up, the next one is at the phase, half to one and a half cycles on.
        for prev in (9 * C..12 * C).step_by(97_001) {
            let next = next_wake_ns(prev, send, C);
            assert_eq!(
                (next + 10 * C - send - phase) % C,
                0,
                "prev {prev}: not at the phase"
            );
            assert!(
                next >= prev + C / 2 && next < prev + C + C / 2,
                "prev {prev} next {next}"
            );
        }
        // Locked: successive wake-ups are exactly one cycle apart while the driver keeps time.
        let mut w = 5 * C;
        let mut s = 5 * C + 1_000_000;
        let mut wakes = vec![];
        for _ in 0..10 {
            w = next_wake_ns(w, s, C);
            wakes.push(w);
            s += C;
        }
        assert!(
            wakes.windows(2).skip(1).all(|p| p[1] - p[0] == C),
            "{wakes:?}"
        );
    }

    #[test]
    fn free_runs_before_the_first_send() {
        assert_eq!(next_wake_ns(7, 0, C), 7 + C);
    }
}

#[cfg(test)]
mod latch_tests {
    //! The e-stop latch's decisions on a real pipeline, without threads (docs/CONTRACT.md §6.1).
    #![allow(clippy::unwrap_used)] // tests: a panic is a failure report

    use teleop_protocol::Validate;
    use teleop_protocol::messages::{Delta, DeltaCommand, SiteState};

    use super::{ControlEvent, EstopLatch, Inbound, offer_inbound};
    use crate::kinematics::{Chain, Joints};
    use crate::pipeline::intake::{CmdAge, Reject};
    use crate::pipeline::supervisor::{EventCode, FaultReason};
    use crate::pipeline::{Pipeline, PipelineConfig};

    const HOME: Joints = [0.0, 0.0, 1.571, 0.0, 1.571, 0.0];
    const DT_NS: u64 = 3_500_000;
    const FRESH: CmdAge = CmdAge::Judged {
        age_ns: 0,
        link_ns: 0,
    };

    fn pipeline() -> Pipeline {
        let mut p = Pipeline::new(PipelineConfig::default(), Chain::rv5as().unwrap()).unwrap();
        p.seed(&HOME);
        p
    }

    fn cmd(seq: u64, epoch: u64, x: f64) -> teleop_protocol::Valid<DeltaCommand> {
        DeltaCommand {
            op: "alice".into(),
            seq,
            t_ns: seq,
            epoch,
            engaged: true,
            delta: Delta {
                p: [x, 0.0, 0.0],
                r: [0.0; 3],
            },
            gripper: None,
            stamps: None,
        }
        .validate()
        .unwrap()
    }

    /// Engaged on epoch 1 and moving.
    fn driving(p: &mut Pipeline) -> u64 {
        let mut t = 0;
        for seq in 1..=60 {
            p.offer(&cmd(seq, 1, 0.0005 * seq as f64), FRESH, t)
                .unwrap();
            p.step(t, &HOME, &[0.0; 6], 1.0);
            t += DT_NS;
        }
        assert_eq!(p.state(), SiteState::Engaged);
        t
    }

    #[test]
    fn an_estop_during_fault_survives_the_reset_requested_before_it() {
        let mut p = pipeline();
        let mut l = EstopLatch::default();
        let t = driving(&mut p);
        let mut raised = 0;
        assert_eq!(l.enforce(raised, &mut p, t), None);
        p.fault(FaultReason::ControllerAlarm { number: 9010 }, t)
            .unwrap();
        // The operator asks for a reset (the R3 recovery starts)…
        let reset_seen = raised;
        l.defer(reset_seen);
        // …then someone hits the e-stop, while the control thread is busy in the R3 reset.
        raised += 1;
        let ev = l
            .enforce(raised, &mut p, t + 1)
            .expect("e-stop in fault acts");
        assert_eq!((ev.code, ev.state), (EventCode::Estop, SiteState::Estop));
        // The link is back: the deferred reset was requested before the e-stop.
        assert_eq!(l.reset_deferred(&mut p, t + 2), None);
        assert_eq!(p.state(), SiteState::Estop);
        // The same reset on the link-up path, queued before the e-stop.
        assert_eq!(l.reset(reset_seen, &mut p, t + 3), None);
        assert_eq!(p.state(), SiteState::Estop);
        // Every cycle after: still e-stopped, nothing emitted twice.
        for k in 0..10 {
            assert_eq!(l.enforce(raised, &mut p, t + 4 + k), None);
            assert_eq!(p.state(), SiteState::Estop);
        }
        // A reset requested after the e-stop clears it: idle, never motion.
        let ev = l.reset(raised, &mut p, t + 20).unwrap();
        assert_eq!((ev.code, ev.state), (EventCode::Reset, SiteState::Idle));
        assert!(!l.latched());
        let out = p.step(t + 21, &HOME, &[0.0; 6], 1.0);
        assert_eq!(out.state, SiteState::Idle);
        assert_eq!(
            out.q_cmd, HOME,
            "the reset after the fault re-seeds from the encoders"
        );
        assert_eq!(
            p.offer(&cmd(61, 1, 0.03), FRESH, t + 22),
            Err(Reject::EpochEnded { epoch: 1 })
        );
        // Only a new epoch moves.
        p.offer(&cmd(62, 2, 0.0), FRESH, t + 23).unwrap();
        assert_eq!(
            p.step(t + 24, &HOME, &[0.0; 6], 1.0).state,
            SiteState::Engaged
        );
    }

    #[test]
    fn the_latch_wins_over_every_state_until_a_later_reset() {
        let mut p = pipeline();
        let mut l = EstopLatch::default();
        let t = driving(&mut p);
        assert_eq!(
            l.enforce(1, &mut p, t).map(|e| e.state),
            Some(SiteState::Estop)
        );
        // Whatever happens to the pipeline meanwhile (a reset behind the latch's back, a fault),
        // the next cycle puts it back in `estop`.
        p.reset(t + 1).unwrap();
        assert_eq!(p.state(), SiteState::Idle);
        assert_eq!(
            l.enforce(1, &mut p, t + 2).map(|e| e.code),
            Some(EventCode::Estop)
        );
        assert_eq!(
            p.fault(FaultReason::LinkLost, t + 3).map(|e| e.state),
            Some(SiteState::Estop)
        );
        assert_eq!(l.enforce(1, &mut p, t + 4), None);
        assert_eq!(p.state(), SiteState::Estop);
        // Two e-stops; a reset that saw only the first does not clear the second.
        assert_eq!(l.enforce(2, &mut p, t + 5), None);
        assert_eq!(l.reset(1, &mut p, t + 6), None);
        assert!(l.latched());
        assert_eq!(
            l.reset(2, &mut p, t + 7).map(|e| e.state),
            Some(SiteState::Idle)
        );
        // A reset with nothing latched only clears a fault; a new e-stop latches again.
        assert_eq!(l.reset(2, &mut p, t + 8), None);
        assert_eq!(
            l.enforce(3, &mut p, t + 9).map(|e| e.state),
            Some(SiteState::Estop)
        );
    }

    #[test]
    fn a_far_first_command_is_reported_and_announced() {
        let mut p = pipeline();
        let mut seen = Vec::new();
        let far = Inbound {
            cmd: cmd(1, 1, 0.2),
            age: CmdAge::Unsynced,
            rx_mono_ns: 0,
        };
        offer_inbound(&mut p, &far, 5, 7, |e| seen.push(e));
        assert!(
            matches!(
                seen.as_slice(),
                [
                    ControlEvent::Rejected {
                        seq: 1,
                        reject: Reject::EpochNotAtOrigin { epoch: 1, .. },
                        t_ns: 7
                    },
                    ControlEvent::Pipeline(e)
                ] if e.code == EventCode::EpochNotAtOrigin && e.state == SiteState::Idle
            ),
            "{seen:?}"
        );
        // A plain refusal is only reported.
        seen.clear();
        let near = Inbound {
            cmd: cmd(2, 2, 0.0),
            age: CmdAge::Unsynced,
            rx_mono_ns: 0,
        };
        offer_inbound(&mut p, &near, 6, 8, |e| seen.push(e));
        assert!(
            matches!(
                seen.as_slice(),
                [ControlEvent::Rejected {
                    reject: Reject::Unsynced,
                    ..
                }]
            ),
            "{seen:?}"
        );
    }
}
