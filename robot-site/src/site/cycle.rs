//! One control cycle: the whole per-cycle step of the control thread, pure,
//! with the clock injected and the controller behind a [`ControllerPort`]. The live site's
//! control thread (`site::control`) wakes, calls [`ControlCycle::step`] and sleeps; `eval` calls
//! the same step on its own clock against an in-process port (`eval::plant`), so what is
//! measured is what ships.
//!
//! Order inside a cycle (docs/CONTRACT.md §6.1, §6.2): the e-stop latch first; driver events;
//! requests; forgotten operators; encoder feedback (a deferred reset acts on the first fresh
//! reading); while stopping, commands are discarded; admitted commands are offered to the pipeline;
//! the link watch (lease expiry, latency hold, speed scale: `site::watch::decide`); the wrench's
//! age; the pipeline step; the set-point to the driver (only while the command is live); the
//! snapshot and the recorder sample; the controlled stop's verdict.
//!
//! Owns: [`ControlCycle`] (the pipeline and every piece of per-cycle state of the control
//! thread) and [`ControllerPort`] (what the cycle uses of the driver).
//! Must never: read a clock (except [`ControllerPort::clock_ns`] after a blocking reset), sleep,
//! allocate, lock, log or await on the per-cycle path.

use std::sync::atomic::Ordering;

use teleop_protocol::messages::SiteState;
use teleop_protocol::pose::iso_to_pose;

use super::control::{
    ControlEvent, ControlShared, EstopLatch, Request, Snapshot, StopOutcome, StopWatch,
    WrenchWatch, offer_inbound, stop_verdict, wrench_stale_after_ns, wrench_watch,
};
use super::ledger::Ledger;
use crate::kinematics::Joints;
use crate::melfa::driver::{
    DriverError, DriverEvent, DriverHandle, Feedback, JointCommand, LinkState,
};
use crate::pipeline::Pipeline;
use crate::pipeline::supervisor::{FEEDBACK_STALE_AFTER_CYCLES, FaultReason, HoldReason};
use crate::record::{CycleSample, Record, RecordSink};

/// What the control cycle uses of the controller driver. [`DriverHandle`] is the live one; the
/// eval has an in-process one on its own clock. One method per exchange with the driver.
pub trait ControllerPort {
    /// The next driver event, if any.
    fn pop_event(&mut self) -> Option<DriverEvent>;
    /// The next encoder reading, if any (oldest first).
    fn pop_feedback(&mut self) -> Option<Feedback>;
    /// Publishes the newest set-point (the driver takes it at its next send).
    fn set_command(&mut self, cmd: JointCommand);
    /// The driver's link state.
    fn link_state(&self) -> LinkState;
    /// Clears the controller's alarm and restarts its program (slow, blocking I/O on a real
    /// controller: R3 over TCP).
    fn reset_controller(&mut self) -> Result<(), DriverError>;
    /// Asks the driver to repeat the NULL handshake.
    fn reconnect(&mut self);
    /// Controller replies missed since start.
    fn missed_replies(&self) -> u64;
    /// Whether an F/T monitor is configured (the force watchdog's source).
    fn ft_configured(&self) -> bool;
    /// The encoder joints read at the handshake, rad.
    fn initial_q_rad(&self) -> Joints;
    /// The controller's cycle as the driver measures it, ms (`None` until known).
    fn cycle_ms_measured(&self) -> Option<f64>;
    /// When the driver last sent a MOVE, site monotonic ns (0 = never): the control thread's
    /// phase lock.
    fn last_send_mono_ns(&self) -> u64;
    /// Site monotonic time after a blocking call ([`ControllerPort::reset_controller`]) that
    /// started at `before_ns`: the live port reads the clock, an injected one returns its time.
    fn clock_ns(&self, before_ns: u64) -> u64;
}

impl ControllerPort for DriverHandle {
    fn pop_event(&mut self) -> Option<DriverEvent> {
        DriverHandle::pop_event(self)
    }
    fn pop_feedback(&mut self) -> Option<Feedback> {
        DriverHandle::pop_feedback(self)
    }
    fn set_command(&mut self, cmd: JointCommand) {
        DriverHandle::set_command(self, cmd);
    }
    fn link_state(&self) -> LinkState {
        DriverHandle::link_state(self)
    }
    fn reset_controller(&mut self) -> Result<(), DriverError> {
        DriverHandle::reset_controller(self)
    }
    fn reconnect(&mut self) {
        DriverHandle::reconnect(self);
    }
    fn missed_replies(&self) -> u64 {
        self.counters().missed
    }
    fn ft_configured(&self) -> bool {
        self.config().ft_addr.is_some()
    }
    fn initial_q_rad(&self) -> Joints {
        DriverHandle::initial_q_rad(self)
    }
    fn cycle_ms_measured(&self) -> Option<f64> {
        DriverHandle::cycle_ms_measured(self)
    }
    fn last_send_mono_ns(&self) -> u64 {
        DriverHandle::last_send_mono_ns(self)
    }
    fn clock_ns(&self, _before_ns: u64) -> u64 {
        crate::melfa::mono_now_ns()
    }
}

/// What one cycle produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CycleOut {
    /// The snapshot published for this cycle.
    pub snapshot: Snapshot,
    /// Whether the joint command went to the driver (false in `fault`).
    pub command_sent: bool,
    /// The force watchdog's view of the wrench this cycle.
    pub wrench: WrenchWatch,
    /// The controlled stop ended (the loop ends; the driver then sends END).
    pub stop: Option<StopOutcome>,
}

/// The control thread's state between cycles: the pipeline and everything the step keeps.
#[derive(Debug)]
pub struct ControlCycle {
    /// The e-stop latch (docs/CONTRACT.md §6.1), checked first every cycle.
    estop: EstopLatch,
    /// A reset was requested while the link was down: wait for the re-handshake.
    awaiting_restore: bool,
    /// The link is back after a requested reset: reset on the next fresh encoder reading, so
    /// the pipeline re-seeds from where the arm really is (it may have braked after the alarm).
    reset_on_fresh: bool,
    pipeline: Pipeline,
    recorder: Option<RecordSink>,
    cycle_ns: u64,
    dt_s: f64,
    /// The controlled stop, once a stop was requested.
    stopping: Option<StopWatch>,
    q_meas: Joints,
    q_prev: Joints,
    q_cmd_prev: Joints,
    wrench: [f64; 6],
    wrench_rx_ns: Option<u64>,
    cycle: u64,
    connected: bool,
    /// Consecutive cycles without an encoder reading.
    cycles_stale: u32,
    /// The latency ledger's pending stamps.
    ledger: Ledger,
}

impl ControlCycle {
    /// A cycle on `pipeline`, seeded from the driver's first encoder reading `q0_rad`.
    pub fn new(
        mut pipeline: Pipeline,
        q0_rad: &Joints,
        cycle_ns: u64,
        recorder: Option<RecordSink>,
    ) -> Self {
        pipeline.seed(q0_rad);
        Self {
            estop: EstopLatch::default(),
            awaiting_restore: false,
            reset_on_fresh: false,
            pipeline,
            recorder,
            cycle_ns,
            dt_s: cycle_ns as f64 * 1e-9,
            stopping: None,
            q_meas: *q0_rad,
            q_prev: *q0_rad,
            q_cmd_prev: *q0_rad,
            wrench: [0.0; 6],
            wrench_rx_ns: None,
            cycle: 0,
            connected: true,
            cycles_stale: 0,
            ledger: Ledger::default(),
        }
    }

    /// The pipeline.
    pub fn pipeline(&self) -> &Pipeline {
        &self.pipeline
    }

    /// One control cycle at site monotonic `now` (wall-clock `t_wall`).
    pub fn step(
        &mut self,
        now: u64,
        t_wall: u64,
        port: &mut impl ControllerPort,
        shared: &ControlShared,
    ) -> CycleOut {
        self.cycle += 1;
        // E-stop wins: ahead of every event, request and command (docs/CONTRACT.md §6.1).
        self.apply_estop_latch(now, shared);

        while let Some(ev) = port.pop_event() {
            self.on_driver_event(ev, now, t_wall, shared);
        }
        while let Some(r) = shared.requests.pop() {
            self.on_request(r, now, t_wall, port, shared);
        }
        while let Some(op) = shared.forget.pop() {
            self.pipeline.forget_operator(&op);
        }
        let mut fresh = false;
        while let Some(fb) = port.pop_feedback() {
            self.q_meas = fb.q_rad;
            if let Some(w) = fb.wrench_tool {
                self.wrench = w;
            }
            self.wrench_rx_ns = fb.wrench_rx_mono_ns.or(self.wrench_rx_ns);
            fresh = true;
        }
        // The ledger: did the driver send the last step's set-point, has the arm caught up?
        let q_fresh = fresh.then_some(self.q_meas);
        self.ledger
            .observe(now, port.last_send_mono_ns(), q_fresh.as_ref(), |e| {
                let _ = shared.ledger.force_push(e);
            });
        if fresh {
            self.cycles_stale = 0;
        } else {
            self.cycles_stale = self.cycles_stale.saturating_add(1);
        }
        if !fresh {
            shared
                .cycles_without_feedback
                .fetch_add(1, Ordering::Relaxed);
            // The driver coasts once replies stop; stepping on stale feedback would run the
            // command ahead of the arm, to be caught up at the shaper's bounds if replies came
            // back. Hold instead (also forbids engaging meanwhile).
            if self.cycles_stale >= FEEDBACK_STALE_AFTER_CYCLES
                && let Some(e) = self.pipeline.hold(HoldReason::FeedbackStale, now)
            {
                shared.emit(ControlEvent::Pipeline(e));
            }
        } else if self.reset_on_fresh {
            self.reset_on_fresh = false;
            if let Some(e) = self.estop.reset_deferred(&mut self.pipeline, now) {
                shared.emit(ControlEvent::Pipeline(e));
            }
        }
        self.discard_commands_while_stopping(shared);
        while let Some(inb) = shared.inbox.pop() {
            if offer_inbound(&mut self.pipeline, &inb, now, t_wall, |e| shared.emit(e)) {
                self.ledger.accepted(&inb.cmd, inb.age, inb.rx_mono_ns, now);
            }
            if let Err(back) = shared.spent.push(inb) {
                drop(back); // the async side is not draining; free here (rare)
            }
        }

        self.watch_link(now, shared);
        let ft = self.watch_wrench(now, port.ft_configured(), shared);
        let q_meas = self.q_meas;
        let out = self
            .pipeline
            .step(now, &q_meas, &self.wrench, shared.speed_scale());
        // No gripper command since the seed: leave the hand outputs as they are.
        let hand_out = out.gripper.map(|g| u16::from(g >= 0.5));
        // In `fault` (and in an e-stop entered from it) nothing is published: after a
        // re-handshake the driver holds the encoder position until a newer command arrives,
        // and the first one comes from a pipeline re-seeded from fresh feedback — never a
        // pre-fault set-point.
        let command_sent = self.pipeline.command_is_live();
        if command_sent {
            port.set_command(JointCommand {
                q_rad: out.q_cmd,
                hand_out,
                seq: self.cycle,
            });
        }
        if let Some(e) = out.event {
            shared.emit(ControlEvent::Pipeline(e));
        }
        self.ledger.stepped(
            now,
            t_wall,
            command_sent,
            &out.q_cmd,
            &self.q_cmd_prev,
            &out.commanded,
            out.target.as_ref(),
        );

        let mut qd = [0.0; 6];
        let mut qd_cmd = [0.0; 6];
        for i in 0..6 {
            qd[i] = (q_meas[i] - self.q_prev[i]) / self.dt_s;
            qd_cmd[i] = (out.q_cmd[i] - self.q_cmd_prev[i]) / self.dt_s;
        }
        self.q_prev = q_meas;
        self.q_cmd_prev = out.q_cmd;
        let measured = self.pipeline.chain().fk_tool(&q_meas);
        let snapshot = Snapshot {
            t_ns: t_wall,
            cycle: self.cycle,
            state: out.state,
            q_meas_rad: q_meas,
            qd_meas_rad_s: qd,
            q_cmd_rad: out.q_cmd,
            measured,
            target: out.target,
            commanded: out.commanded,
            wrench_tool: self.wrench,
            counters: *self.pipeline.counters(),
            connected: self.connected,
            missed_replies: port.missed_replies(),
            force_monitoring: ft == WrenchWatch::Fresh,
            limit: out.limit,
            cycle_ms_measured: port.cycle_ms_measured(),
        };
        let _ = shared.snapshot.force_push(snapshot);
        if let Some(rec) = &self.recorder {
            rec.push(Record::Cycle(CycleSample {
                t_ns: t_wall,
                seq: self.cycle,
                target: out.target.as_ref().map(iso_to_pose),
                commanded: iso_to_pose(&out.commanded),
                measured: iso_to_pose(&measured),
                q_cmd_rad: out.q_cmd,
                qd_cmd_rad_s: qd_cmd,
                q_meas_rad: q_meas,
                qd_meas_rad_s: qd,
                wrench_tool: (ft != WrenchWatch::Off).then_some(self.wrench),
                hand_out: hand_out.filter(|_| command_sent),
            }));
        }
        let stop = self.stop_step(now, out.state, &out.q_cmd, shared);
        CycleOut {
            snapshot,
            command_sent,
            wrench: ft,
            stop,
        }
    }

    /// The controlled stop, once per cycle after the step (docs/CONTRACT.md §6.1): on the first
    /// cycle after a stop request, hold ([`HoldReason::Shutdown`]; `hold` acts only while engaged —
    /// in holding / e-stop the brake already runs, idle / stopped are at rest); then judge the
    /// commanded joints with [`stop_verdict`]. `Some` ends the loop.
    fn stop_step(
        &mut self,
        now: u64,
        state: SiteState,
        q_cmd: &Joints,
        shared: &ControlShared,
    ) -> Option<StopOutcome> {
        if self.stopping.is_none() {
            if !shared.stop_requested() {
                return None;
            }
            self.stopping = Some(StopWatch::new(now, q_cmd));
            if let Some(e) = self.pipeline.hold(HoldReason::Shutdown, now) {
                shared.emit(ControlEvent::Pipeline(e));
            }
            return None;
        }
        let w = self.stopping.as_mut()?;
        stop_verdict(w, now, state, q_cmd, self.cycle_ns)
    }

    /// While stopping, nobody drives: admitted commands are returned unread (a new clutch
    /// epoch would otherwise leave the shutdown hold).
    fn discard_commands_while_stopping(&mut self, shared: &ControlShared) {
        if self.stopping.is_none() {
            return;
        }
        while let Some(inb) = shared.inbox.pop() {
            if let Err(back) = shared.spent.push(inb) {
                drop(back);
            }
        }
    }

    /// Judges the wrench's age (docs/CONTRACT.md §6.2, force limit): with an F/T source, a sample
    /// older than [`wrench_stale_after_ns`] while engaged holds ([`HoldReason::WrenchStale`]),
    /// since the force watchdog would be blind. Without one, force monitoring is off (reported,
    /// never a hold: the site still runs without an F/T monitor).
    fn watch_wrench(
        &mut self,
        now: u64,
        ft_configured: bool,
        shared: &ControlShared,
    ) -> WrenchWatch {
        let w = wrench_watch(
            ft_configured,
            self.wrench_rx_ns,
            now,
            wrench_stale_after_ns(self.cycle_ns),
        );
        if w == WrenchWatch::Stale
            && let Some(e) = self.pipeline.hold(HoldReason::WrenchStale, now)
        {
            shared.emit(ControlEvent::Pipeline(e));
        }
        w
    }

    /// The lease-expiry hold, the latency hold and the latency speed scale, from the atomics
    /// the Zenoh side writes (`site::watch::decide`): decided here every cycle,
    /// where no publisher can stall them.
    fn watch_link(&mut self, now: u64, shared: &ControlShared) {
        let d = super::watch::decide(
            now,
            shared.lease_deadline(),
            shared.latency_p95(),
            shared.link_one_way(),
        );
        shared.set_speed_scale(d.speed_scale);
        if let Some(reason) = d.hold
            && let Some(e) = self.pipeline.hold(reason, now)
        {
            shared.emit(ControlEvent::Pipeline(e));
        }
    }

    fn on_driver_event(&mut self, ev: DriverEvent, now: u64, t_wall: u64, shared: &ControlShared) {
        match ev {
            DriverEvent::LinkLost { missed_cycles } => {
                self.connected = false;
                shared.emit(ControlEvent::LinkLost {
                    missed_cycles,
                    t_ns: t_wall,
                });
                if let Some(e) = self.pipeline.fault(FaultReason::LinkLost, now) {
                    shared.emit(ControlEvent::Pipeline(e));
                }
            }
            DriverEvent::Alarm(a) => {
                shared.emit(ControlEvent::Alarm {
                    number: a.code,
                    t_ns: t_wall,
                });
                if let Some(e) = self
                    .pipeline
                    .fault(FaultReason::ControllerAlarm { number: a.code }, now)
                {
                    shared.emit(ControlEvent::Pipeline(e));
                }
            }
            DriverEvent::LinkRestored => {
                self.connected = true;
                if self.awaiting_restore {
                    self.awaiting_restore = false;
                    self.reset_on_fresh = true;
                }
                shared.emit(ControlEvent::LinkRestored { t_ns: t_wall });
            }
            _ => {}
        }
    }

    /// The e-stop latch, first thing every cycle and after any slow operation: an e-stop raised
    /// since the last look (or still latched) puts the pipeline in `estop`, whatever its state.
    fn apply_estop_latch(&mut self, now: u64, shared: &ControlShared) {
        let raised = shared.estops_raised();
        if let Some(e) = self.estop.enforce(raised, &mut self.pipeline, now) {
            shared.emit(ControlEvent::Pipeline(e));
        }
    }

    fn on_request(
        &mut self,
        r: Request,
        now: u64,
        t_wall: u64,
        port: &mut impl ControllerPort,
        shared: &ControlShared,
    ) {
        let e = match r {
            Request::Hold(reason) => self.pipeline.hold(reason, now),
            Request::Estop => {
                shared.raise_estop();
                self.apply_estop_latch(now, shared);
                None
            }
            Request::Fault(f) => self.pipeline.fault(f, now),
            Request::Reset { estops_seen } if port.link_state() == LinkState::Lost => {
                // The controller program stopped (alarm) or the link dropped. Clearing the alarm
                // is slow I/O (R3 over TCP); it is rare, operator-initiated, and nothing moves in
                // `fault`, so the cycle may stretch here. Then re-handshake; the pipeline resets
                // only once fresh feedback arrives (see `reset_on_fresh`), and only if no e-stop
                // came after this reset was requested.
                if port.reset_controller().is_err() {
                    shared.emit(ControlEvent::ResetFailed { t_ns: t_wall });
                }
                // An e-stop raised while the R3 reset blocked is acted on now.
                let after = port.clock_ns(now);
                self.apply_estop_latch(after, shared);
                port.reconnect();
                self.awaiting_restore = true;
                self.estop.defer(estops_seen);
                None
            }
            // Link up (e-stop, or a fault raised by the site): reset now; the pipeline re-seeds
            // from the next encoder reading.
            Request::Reset { estops_seen } => {
                // Every e-stop raised before this reset was requested is acted on first.
                self.apply_estop_latch(now, shared);
                self.estop.reset(estops_seen, &mut self.pipeline, now)
            }
        };
        if let Some(e) = e {
            shared.emit(ControlEvent::Pipeline(e));
        }
    }
}

#[cfg(test)]
mod tests {
    //! The cycle's own rules, on a fake driver port and an injected clock.
    #![allow(clippy::unwrap_used)] // tests: a panic is a failure report

    use teleop_protocol::Validate;
    use teleop_protocol::messages::{Delta, DeltaCommand, SiteState};

    use super::*;
    use crate::kinematics::Chain;
    use crate::pipeline::PipelineConfig;
    use crate::pipeline::intake::CmdAge;
    use crate::site::control::{ControlShared, Inbound};

    const HOME: Joints = [0.0, 0.0, 1.571, 0.0, 1.571, 0.0];
    const DT_NS: u64 = 3_500_000;

    /// A driver that reports the last set-point as the encoder reading (a perfect servo) once
    /// when `replying` is armed, and nothing otherwise.
    struct FakePort {
        replying: bool,
        q: Joints,
    }

    impl ControllerPort for FakePort {
        fn pop_event(&mut self) -> Option<DriverEvent> {
            None
        }
        fn pop_feedback(&mut self) -> Option<Feedback> {
            // One reading per cycle (the cycle drains until `None`): answer once, then wait
            // for the test to arm the next.
            if !std::mem::take(&mut self.replying) {
                return None;
            }
            Some(Feedback {
                cycle: 0,
                t_mono_ns: 0,
                q_rad: self.q,
                q_extra: [0.0; 2],
                pose: None,
                q_filtered_rad: None,
                current_pct: None,
                q_sent_rad: self.q,
                t_count: 0,
                c_count: 0,
                io_window: 0,
                wrench_tool: None,
                wrench_rx_mono_ns: None,
                late: false,
            })
        }
        fn set_command(&mut self, cmd: JointCommand) {
            self.q = cmd.q_rad;
        }
        fn link_state(&self) -> LinkState {
            LinkState::Streaming
        }
        fn reset_controller(&mut self) -> Result<(), DriverError> {
            Ok(())
        }
        fn reconnect(&mut self) {}
        fn missed_replies(&self) -> u64 {
            0
        }
        fn ft_configured(&self) -> bool {
            false
        }
        fn initial_q_rad(&self) -> Joints {
            HOME
        }
        fn cycle_ms_measured(&self) -> Option<f64> {
            None
        }
        fn last_send_mono_ns(&self) -> u64 {
            0
        }
        fn clock_ns(&self, before_ns: u64) -> u64 {
            before_ns
        }
    }

    fn cmd(seq: u64, x: f64) -> Inbound {
        Inbound {
            cmd: DeltaCommand {
                op: "alice".into(),
                seq,
                t_ns: seq,
                epoch: 1,
                engaged: true,
                delta: Delta {
                    p: [x, 0.0, 0.0],
                    r: [0.0; 3],
                },
                gripper: None,
                stamps: None,
            }
            .validate()
            .unwrap(),
            age: CmdAge::Judged {
                age_ns: 0,
                link_ns: 0,
            },
            rx_mono_ns: seq,
        }
    }

    #[test]
    fn replies_stopping_hold_the_pipeline_after_three_cycles_and_not_before() {
        let pipeline = Pipeline::new(PipelineConfig::default(), Chain::rv5as().unwrap()).unwrap();
        let mut c = ControlCycle::new(pipeline, &HOME, DT_NS, None);
        let shared = ControlShared::new();
        let mut t = 1_000_000_000u64;
        // alice holds the lease (without one, nothing engages: `watch::decide`).
        shared.set_lease_deadline(Some(t + 60_000_000_000));
        let mut port = FakePort {
            replying: true,
            q: HOME,
        };
        let mut seq = 0;
        for _ in 0..40 {
            seq += 1;
            shared.admit(cmd(seq, 0.0005 * seq as f64));
            port.replying = true;
            c.step(t, t, &mut port, &shared);
            t += DT_NS;
        }
        assert_eq!(c.pipeline().state(), SiteState::Engaged);
        // The replies stop; the operator keeps driving.
        for k in 1..=FEEDBACK_STALE_AFTER_CYCLES {
            seq += 1;
            shared.admit(cmd(seq, 0.0005 * seq as f64));
            let out = c.step(t, t, &mut port, &shared);
            t += DT_NS;
            let want = if k < FEEDBACK_STALE_AFTER_CYCLES {
                SiteState::Engaged
            } else {
                SiteState::Holding
            };
            assert_eq!(out.snapshot.state, want, "cycle {k} without a reading");
        }
        let mut held = false;
        while let Some(e) = shared.events.pop() {
            if let ControlEvent::Pipeline(p) = e {
                held |= p.code.as_str() == "feedback_stale";
            }
        }
        assert!(held, "the hold says why");
    }
}
