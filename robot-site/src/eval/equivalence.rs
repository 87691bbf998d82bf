//! The eval and the live site command the same joints for the same input.
//!
//! One recorded input — a task's operator, its link profile, the site's desk — drives both:
//! - the live control thread's shell (`site::control::Loop`: phase-locked wake-ups, one
//!   `ControlCycle::step` per wake) on an injected clock, its driver wake-ups run by the ticker
//!   against the plant (the driver's own core, `melfa::driver::Streamer`, on the strict simulator
//!   core);
//! - `eval`'s lockstep loop, which sequences the same plant on its own.
//!
//! The joints of every MOVE sent must be equal bit for bit. The comparison is sensitive: the
//! same eval run with the driver's shaper switched off differs.
#![allow(clippy::unwrap_used, clippy::expect_used)] // tests: a panic is a failure report

use std::cell::RefCell;
use std::rc::Rc;
use std::sync::Arc;

use teleop_operator::tasks::TaskName;
use teleop_protocol::messages::FilterKind;

use super::link::Profile;
use super::plant::EvalPlant;
use super::world::World;
use super::{RunSpec, Setup, Variant, eval_driver_config, run_traced, send_after_wake_ns};
use crate::kinematics::Joints;
use crate::melfa::driver::{DriverError, DriverEvent, Feedback, JointCommand, LinkState};
use crate::pipeline::PipelineConfig;
use crate::site::control::{ControlShared, Loop, Ticker};
use crate::site::cycle::ControllerPort;

/// The live loop's port: the eval's plant (the driver's own core, `melfa::driver::Streamer`, on
/// the simulator core), shared with the ticker that runs the driver's wake-ups.
struct Port(Rc<RefCell<EvalPlant>>);

impl ControllerPort for Port {
    fn pop_event(&mut self) -> Option<DriverEvent> {
        self.0.borrow_mut().pop_event()
    }
    fn pop_feedback(&mut self) -> Option<Feedback> {
        self.0.borrow_mut().pop_feedback()
    }
    fn set_command(&mut self, cmd: JointCommand) {
        self.0.borrow_mut().set_command(cmd);
    }
    fn link_state(&self) -> LinkState {
        self.0.borrow().link_state()
    }
    fn reset_controller(&mut self) -> Result<(), DriverError> {
        self.0.borrow_mut().reset_controller()
    }
    fn reconnect(&mut self) {
        self.0.borrow_mut().reconnect();
    }
    fn missed_replies(&self) -> u64 {
        self.0.borrow().missed_replies()
    }
    fn ft_configured(&self) -> bool {
        self.0.borrow().ft_configured()
    }
    fn initial_q_rad(&self) -> Joints {
        self.0.borrow().initial_q_rad()
    }
    fn cycle_ms_measured(&self) -> Option<f64> {
        self.0.borrow().cycle_ms_measured()
    }
    fn last_send_mono_ns(&self) -> u64 {
        self.0.borrow().last_send_mono_ns()
    }
    fn clock_ns(&self, before_ns: u64) -> u64 {
        self.0.borrow().clock_ns(before_ns)
    }
}

/// The injected clock of the live shell: while "sleeping" the driver thread runs its cycles
/// (every `cycle_ns` from `next_send_ns`) and the async side delivers what is due; past
/// `stop_at_ns` the controlled stop is requested.
struct SimTicker {
    now_ns: u64,
    next_send_ns: u64,
    cycle_ns: u64,
    stop_at_ns: u64,
    driver: Rc<RefCell<EvalPlant>>,
    /// The joints of every MOVE the driver sent.
    sent: Vec<[f32; 6]>,
    world: World,
    shared: Arc<ControlShared>,
}

impl Ticker for SimTicker {
    fn now_ns(&mut self) -> u64 {
        self.now_ns
    }
    fn sleep_until_ns(&mut self, deadline_ns: u64) {
        while self.next_send_ns <= deadline_ns {
            if let Some(q) = self.driver.borrow_mut().exchange(self.next_send_ns) {
                self.sent.push(q);
            }
            self.next_send_ns += self.cycle_ns;
        }
        if deadline_ns >= self.stop_at_ns {
            self.shared.request_stop();
        }
        self.world.advance_to(deadline_ns, &self.shared);
        self.now_ns = self.now_ns.max(deadline_ns);
    }
}

fn spec(filter: FilterKind, safety: bool) -> RunSpec {
    RunSpec {
        task: TaskName::Handover,
        seed: 2,
        variant: Variant::new(filter, safety),
        max_s: Some(6.0),
        latency_ns: 0,
        contact: Default::default(),
        fixtures: true,
    }
}

/// The joints the live shell sends for `spec` over `profile`.
fn live_shell(spec: &RunSpec, profile: Profile) -> Vec<[f32; 6]> {
    let base = PipelineConfig::default();
    let setup = Setup::new(spec, profile, &base, &eval_driver_config()).unwrap();
    let driver = Rc::new(RefCell::new(setup.plant));
    let shared = Arc::new(setup.shared);
    let cycle_ns = setup.cycle_ns;
    let t0 = setup.t0_mono_ns;
    let ticker = SimTicker {
        // The first wake-up (free-running before the first send) is at t0.
        now_ns: t0 - cycle_ns,
        next_send_ns: t0 + send_after_wake_ns(cycle_ns),
        cycle_ns,
        stop_at_ns: t0 + setup.n_cycles * cycle_ns,
        driver: driver.clone(),
        sent: Vec::new(),
        world: setup.world,
        shared: shared.clone(),
    };
    let mut l = Loop {
        cycle: setup.cycle,
        port: Port(driver.clone()),
        shared,
        clock: setup.clock,
        ticker,
        cycle_ns,
    };
    assert!(l.run().is_some(), "the controlled stop ends the loop");
    assert_eq!(
        driver.borrow().missed_replies(),
        0,
        "the scenario must not fault"
    );
    std::mem::take(&mut l.ticker.sent)
}

fn eval_path(spec: &RunSpec, profile: Profile, shaper: bool) -> (Vec<[f32; 6]>, u64) {
    let mut dcfg = eval_driver_config();
    dcfg.clamp_steps = shaper;
    let mut trace = Vec::new();
    let (m, _) = run_traced(
        spec,
        profile,
        &PipelineConfig::default(),
        &dcfg,
        Some(&mut trace),
        None,
    )
    .unwrap();
    (trace, m.faults)
}

#[test]
fn the_eval_and_the_live_shell_send_the_same_joints_bit_for_bit() {
    // Unfiltered and without the pipeline's safety layer: the driver's shaper has work to do,
    // so an eval that skipped it would differ. Over the lossy, reordering Wi-Fi profile.
    for (filter, safety) in [(FilterKind::None, false), (FilterKind::Smooth, true)] {
        let s = spec(filter, safety);
        let live = live_shell(&s, Profile::Wifi);
        let (eval, faults) = eval_path(&s, Profile::Wifi, true);
        assert_eq!(faults, 0, "{filter:?}");
        assert!(eval.len() > 1_500, "{} cycles", eval.len());
        assert!(
            live.len() >= eval.len(),
            "the live shell ran {} cycles",
            live.len()
        );
        let moved = eval
            .iter()
            .map(|q| (q[0] - eval[0][0]).abs() + (q[1] - eval[0][1]).abs())
            .fold(0.0f32, f32::max);
        assert!(moved > 0.02, "{filter:?}: the arm moved only {moved} rad");
        let first_diff = (0..eval.len()).find(|&k| eval[k] != live[k]);
        assert_eq!(first_diff, None, "{filter:?}: eval and live shell differ");
        if filter == FilterKind::None {
            // The comparison can fail: the same eval without the driver's shaper differs.
            let (unshaped, _) = eval_path(&s, Profile::Wifi, false);
            assert!(
                (0..eval.len().min(unshaped.len())).any(|k| unshaped[k] != live[k]),
                "the shaper never acted: the comparison would not see it skipped"
            );
        }
    }
}
