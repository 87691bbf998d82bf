//! The control thread: one named `std::thread` that, every controller cycle, takes the newest
//! encoder feedback from the driver, feeds admitted commands and requests into the
//! [`Pipeline`], steps it, and writes the joint command into the driver's latest-value cell.
//!
//! It owns the pipeline. It never awaits, never takes a lock, never logs and never allocates on
//! the per-cycle path: the async side talks to it only through bounded lock-free queues
//! (commands and requests in; snapshots, events and recorder samples out, newest wins or counted
//! drops) and atomics. Commands it has consumed go back to the async side to be freed there.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;

use crossbeam_queue::ArrayQueue;
use nalgebra::Isometry3;
use teleop_protocol::Valid;
use teleop_protocol::messages::{DeltaCommand, SiteState};
use teleop_protocol::pose::iso_to_pose;

use crate::kinematics::Joints;
use crate::melfa::driver::{DriverEvent, DriverHandle, JointCommand, LinkState};
use crate::melfa::mono_now_ns;
use crate::pipeline::intake::{CmdAge, Reject};
use crate::pipeline::supervisor::{EdgeLimit, FaultReason, HoldReason, PipelineEvent};
use crate::pipeline::{Pipeline, PipelineCounters};
use crate::record::{CycleSample, Record, RecordSink};

/// A command the async side admitted (decoded, validated, lease-checked).
#[derive(Debug)]
pub struct Inbound {
    /// The command.
    pub cmd: Valid<DeltaCommand>,
    /// Its age as judged on arrival (site clock, after the clock offset), or unsynced.
    pub age: CmdAge,
}

/// Requests from the async side.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Request {
    /// Hold (watchdog or lease).
    Hold(HoldReason),
    /// Emergency stop.
    Estop,
    /// Clear fault / e-stop (also resets the controller's alarm). `estops_seen` is
    /// [`ControlShared::estops_raised`] when the reset was requested: a reset requested before an
    /// e-stop never clears it (DESIGN §6.1).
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
    /// thread checks it every cycle, ahead of every queued request (DESIGN §6.1).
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

impl ControlShared {
    fn new() -> Self {
        Self {
            inbox: ArrayQueue::new(64),
            spent: ArrayQueue::new(64),
            requests: ArrayQueue::new(32),
            forget: ArrayQueue::new(16),
            events: ArrayQueue::new(1024),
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
        self.link_one_way_ns
            .store(ns.map_or(u64::MAX, |v| v.min(u64::MAX - 1)), Ordering::Release);
    }

    /// The holder's link one-way latency (ns), `None` = unknown.
    pub fn link_one_way(&self) -> Option<u64> {
        Some(self.link_one_way_ns.load(Ordering::Acquire)).filter(|&v| v != u64::MAX)
    }

    /// Sets the holder's command latency p95 (ns), `None` = unknown.
    pub fn set_latency_p95(&self, ns: Option<u64>) {
        self.latency_p95_ns
            .store(ns.map_or(u64::MAX, |v| v.min(u64::MAX - 1)), Ordering::Release);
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

    fn emit(&self, e: ControlEvent) {
        if self.events.push(e).is_err() {
            self.events_dropped.fetch_add(1, Ordering::Relaxed);
        }
    }
}

/// The running control thread.
#[derive(Debug)]
pub struct Control {
    shared: Arc<ControlShared>,
    thread: Option<JoinHandle<DriverHandle>>,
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
    /// Wall-clock ns for a monotonic stamp.
    pub fn wall_ns(&self, mono_ns: u64) -> u64 {
        (mono_ns as i128 + self.offset_ns).max(0) as u64
    }
}

impl Control {
    /// Starts the thread. The pipeline is seeded from the driver's first encoder reading.
    pub fn start(
        mut pipeline: Pipeline,
        driver: DriverHandle,
        cycle_ns: u64,
        recorder: Option<RecordSink>,
        clock: WallClock,
    ) -> std::io::Result<Self> {
        let shared = Arc::new(ControlShared::new());
        let s = shared.clone();
        pipeline.seed(&driver.initial_q_rad());
        let thread = std::thread::Builder::new()
            .name("site-control".into())
            .spawn(move || {
                let mut l = Loop {
                    awaiting_restore: false,
                    reset_on_fresh: false,
                    pipeline,
                    driver,
                    shared: s,
                    recorder,
                    clock,
                    cycle_ns,
                };
                l.run();
                l.driver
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

    /// Stops the thread; the driver is handed back (shut it down to send END).
    pub fn stop(mut self) -> Option<DriverHandle> {
        self.stop_inner()
    }

    fn stop_inner(&mut self) -> Option<DriverHandle> {
        self.shared.stop.store(true, Ordering::Release);
        self.thread.take().and_then(|t| t.join().ok())
    }
}

impl Drop for Control {
    fn drop(&mut self) {
        if let Some(d) = self.stop_inner() {
            let _ = d.shutdown();
        }
    }
}

/// Where in the driver's cycle the control thread runs: 40 % after a MOVE went out, when that
/// cycle's reply has normally arrived, leaving 60 % of the cycle for the step before the next
/// send takes the set-point.
const PHASE_NUM: u64 = 2;
const PHASE_DEN: u64 = 5;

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

struct Loop {
    /// A reset was requested while the link was down: wait for the re-handshake.
    awaiting_restore: bool,
    /// The link is back after a requested reset: reset on the next fresh encoder reading, so
    /// the pipeline re-seeds from where the arm really is (it may have braked after the alarm).
    reset_on_fresh: bool,
    pipeline: Pipeline,
    driver: DriverHandle,
    shared: Arc<ControlShared>,
    recorder: Option<RecordSink>,
    clock: WallClock,
    cycle_ns: u64,
}

impl Loop {
    fn run(&mut self) {
        let mut q_meas = self.driver.initial_q_rad();
        let mut q_prev = q_meas;
        let mut q_cmd_prev = q_meas;
        let mut wrench = [0.0; 6];
        let mut cycle: u64 = 0;
        let mut connected = true;
        let dt_s = self.cycle_ns as f64 * 1e-9;
        let mut next = mono_now_ns();
        while !self.shared.stop.load(Ordering::Acquire) {
            next = next_wake_ns(next, self.driver.last_send_mono_ns(), self.cycle_ns);
            sleep_until_ns(next);
            let now = mono_now_ns();
            if now > next + self.cycle_ns / 2 {
                next = now; // a stall: never catch up with a burst of cycles; re-lock next time
            }
            let t_wall = self.clock.wall_ns(now);
            cycle += 1;

            while let Some(ev) = self.driver.pop_event() {
                self.on_driver_event(ev, now, t_wall, &mut connected);
            }
            while let Some(r) = self.shared.requests.pop() {
                self.on_request(r, now, t_wall);
            }
            while let Some(op) = self.shared.forget.pop() {
                self.pipeline.forget_operator(&op);
            }
            let mut fresh = false;
            while let Some(fb) = self.driver.pop_feedback() {
                q_meas = fb.q_rad;
                if let Some(w) = fb.wrench_tool {
                    wrench = w;
                }
                fresh = true;
            }
            if !fresh {
                self.shared
                    .cycles_without_feedback
                    .fetch_add(1, Ordering::Relaxed);
            } else if self.reset_on_fresh {
                self.reset_on_fresh = false;
                if let Some(e) = self.pipeline.reset(now) {
                    self.shared.emit(ControlEvent::Pipeline(e));
                }
            }
            while let Some(inb) = self.shared.inbox.pop() {
                // Until the pipeline judges `CmdAge` itself (issue 12), keep today's behaviour.
                let age_ns = match inb.age {
                    CmdAge::Judged { age_ns, .. } => age_ns,
                    CmdAge::Unsynced => 0,
                };
                if let Err(reject) = self.pipeline.offer(&inb.cmd, age_ns, now) {
                    self.shared.emit(ControlEvent::Rejected {
                        seq: inb.cmd.seq,
                        reject,
                        t_ns: t_wall,
                    });
                }
                if let Err(back) = self.shared.spent.push(inb) {
                    drop(back); // the async side is not draining; free here (rare)
                }
            }

            let out = self
                .pipeline
                .step(now, &q_meas, &wrench, self.shared.speed_scale());
            let hand_out = match out.gripper {
                Some(g) if g >= 0.5 => 1,
                _ => 0,
            };
            // In `fault` nothing is published: after a re-handshake the driver holds the encoder
            // position until a newer command arrives, and the first one comes from a pipeline
            // re-seeded from fresh feedback — never a pre-fault set-point.
            if out.state != SiteState::Fault {
                self.driver.set_command(JointCommand {
                    q_rad: out.q_cmd,
                    hand_out,
                    seq: cycle,
                });
            }
            if let Some(e) = out.event {
                self.shared.emit(ControlEvent::Pipeline(e));
            }

            let mut qd = [0.0; 6];
            let mut qd_cmd = [0.0; 6];
            for i in 0..6 {
                qd[i] = (q_meas[i] - q_prev[i]) / dt_s;
                qd_cmd[i] = (out.q_cmd[i] - q_cmd_prev[i]) / dt_s;
            }
            q_prev = q_meas;
            q_cmd_prev = out.q_cmd;
            let measured = self.pipeline.chain().fk_tool(&q_meas);
            let snap = Snapshot {
                t_ns: t_wall,
                cycle,
                state: out.state,
                q_meas_rad: q_meas,
                qd_meas_rad_s: qd,
                q_cmd_rad: out.q_cmd,
                measured,
                target: out.target,
                commanded: out.commanded,
                wrench_tool: wrench,
                counters: *self.pipeline.counters(),
                connected,
                missed_replies: self.driver.counters().missed,
                // Until the driver reports the wrench's age (issue 12 item 6).
                force_monitoring: true,
                limit: out.limit,
            };
            let _ = self.shared.snapshot.force_push(snap);
            if let Some(rec) = &self.recorder {
                rec.push(Record::Cycle(CycleSample {
                    t_ns: t_wall,
                    seq: cycle,
                    target: out.target.as_ref().map(iso_to_pose),
                    commanded: iso_to_pose(&out.commanded),
                    measured: iso_to_pose(&measured),
                    q_cmd_rad: out.q_cmd,
                    qd_cmd_rad_s: qd_cmd,
                    q_meas_rad: q_meas,
                    qd_meas_rad_s: qd,
                    wrench_tool: Some(wrench),
                }));
            }
        }
    }

    fn on_driver_event(&mut self, ev: DriverEvent, now: u64, t_wall: u64, connected: &mut bool) {
        match ev {
            DriverEvent::LinkLost { missed_cycles } => {
                *connected = false;
                self.shared.emit(ControlEvent::LinkLost {
                    missed_cycles,
                    t_ns: t_wall,
                });
                if let Some(e) = self.pipeline.fault(FaultReason::LinkLost, now) {
                    self.shared.emit(ControlEvent::Pipeline(e));
                }
            }
            DriverEvent::Alarm(a) => {
                self.shared.emit(ControlEvent::Alarm {
                    number: a.code,
                    t_ns: t_wall,
                });
                if let Some(e) = self
                    .pipeline
                    .fault(FaultReason::ControllerAlarm { number: a.code }, now)
                {
                    self.shared.emit(ControlEvent::Pipeline(e));
                }
            }
            DriverEvent::LinkRestored => {
                *connected = true;
                if self.awaiting_restore {
                    self.awaiting_restore = false;
                    self.reset_on_fresh = true;
                }
                self.shared
                    .emit(ControlEvent::LinkRestored { t_ns: t_wall });
            }
            _ => {}
        }
    }

    fn on_request(&mut self, r: Request, now: u64, t_wall: u64) {
        let e = match r {
            Request::Hold(reason) => self.pipeline.hold(reason, now),
            Request::Estop => self.pipeline.estop(now),
            Request::Fault(f) => self.pipeline.fault(f, now),
            Request::Reset { .. } if self.driver.link_state() == LinkState::Lost => {
                // The controller program stopped (alarm) or the link dropped. Clearing the alarm
                // is slow I/O (R3 over TCP); it is rare, operator-initiated, and nothing moves in
                // `fault`, so the cycle may stretch here. Then re-handshake; the pipeline resets
                // only once fresh feedback arrives (see `reset_on_fresh`).
                if self.driver.reset_controller().is_err() {
                    self.shared.emit(ControlEvent::ResetFailed { t_ns: t_wall });
                }
                self.driver.reconnect();
                self.awaiting_restore = true;
                None
            }
            // Link up (e-stop, or a fault raised by the site): reset now; the pipeline re-seeds
            // from the next encoder reading.
            Request::Reset { .. } => self.pipeline.reset(now),
        };
        if let Some(e) = e {
            self.shared.emit(ControlEvent::Pipeline(e));
        }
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
        let phase = C * 2 / 5;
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
