//! Benchmarks of the `melfa` module (harness = false, std::time::Instant only).
//!
//! 1. Codec: `packet::encode` and `packet::decode` of one 196-byte packet against a 196-byte
//!    copy baseline, in the same run (target < 200 ns each).
//! 2. Send period at 3.5 ms: the driver streaming to the simulator on loopback, against a bare
//!    `Instant` + `thread::sleep` sleep-until loop measured in the same run, both while a busy
//!    thread spins (the other core busy). Reports p50/p99/max |interval − 3.5 ms| and counts
//!    stalls (send intervals longer than 5 ms) separately.
//!
//! 3. Pacing (docs/CONTRACT.md §6.4): the driver against the simulator running its own cycle
//!    of 3.5 ms, 32/9 ms, and 3.5 ms ± 0.5 % drift, with a producer locked to the driver's sends:
//!    held + overwritten cycles as % of the simulator's cycles, reply pacing (the default)
//!    against the former timer pacing (`Pacing::Timer`) as the baseline in the same run.
//!
//! Run: `cargo bench -p teleop-robot-site --bench melfa -- [SECONDS]` (or `MELFA_BENCH_SECS`).
//! Default 10 s per loop; use 60 s for numbers that go on the record. Section 3 runs
//! `MELFA_BENCH_PACING_SECS` per case (default 20 s; 60 s for the record), without the busy
//! thread of section 2 (`MELFA_BENCH_PACING_BUSY=1` adds it); `MELFA_BENCH_RT=1` asks for
//! SCHED_FIFO + mlockall on the driver and simulator threads (`RtPolicy::Auto`).

use std::hint::black_box;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use teleop_robot_site::melfa::driver::{Driver, DriverConfig, JointCommand, Pacing};
use teleop_robot_site::melfa::packet::{self, Command, DataType, PACKET_LEN, Packet, Payload};
use teleop_robot_site::melfa::realtime::RtPolicy;
use teleop_robot_site::melfa::sim::{SimServer, SimServerConfig};
use teleop_robot_site::melfa::stats::{Histogram, HistogramSummary};

const PERIOD_NS: u64 = 3_500_000;
const STALL_NS: u128 = 5_000_000;

fn sample_packet() -> Packet {
    Packet {
        command: Command::Move,
        send_type: DataType::Joint,
        recv_type: DataType::FbJoint,
        dat: Payload::from_joint(&[0.1, 0.2, 1.5, 0.0, 1.5, 0.3, 0.0, 0.0]),
        recv_type1: DataType::FbPose,
        recv_type2: DataType::FJoint,
        recv_type3: DataType::FbkCur,
        c_count: 12345,
        bit_top: 900,
        bit_mask: 0xFF,
        io_data: 2,
        ..Packet::null()
    }
}

fn time_ns_per_op(iters: u64, mut f: impl FnMut()) -> f64 {
    // Warm-up, then the best of 5 runs (least disturbed by the busy machine).
    for _ in 0..iters / 10 {
        f();
    }
    (0..5)
        .map(|_| {
            let t0 = Instant::now();
            for _ in 0..iters {
                f();
            }
            t0.elapsed().as_nanos() as f64 / iters as f64
        })
        .fold(f64::INFINITY, f64::min)
}

fn bench_codec() {
    let iters = 2_000_000;
    let p = sample_packet();
    let mut buf = [0u8; PACKET_LEN];
    packet::encode(&p, &mut buf);
    let src = buf;
    let mut dst = [0u8; PACKET_LEN];
    let copy = time_ns_per_op(iters, || {
        dst.copy_from_slice(black_box(&src));
        black_box(&mut dst);
    });
    let enc = time_ns_per_op(iters, || {
        packet::encode(black_box(&p), &mut buf);
        black_box(&mut buf);
    });
    let dec = time_ns_per_op(iters, || {
        let r = packet::decode(black_box(&src));
        let _ = black_box(r);
    });
    println!("codec (best of 5 × {iters} iterations):");
    println!("  baseline 196-byte copy  {copy:8.1} ns");
    println!(
        "  encode                  {enc:8.1} ns   ({:.1}× copy)  {}",
        enc / copy,
        verdict(enc)
    );
    println!(
        "  decode                  {dec:8.1} ns   ({:.1}× copy)  {}",
        dec / copy,
        verdict(dec)
    );
}

fn verdict(ns: f64) -> &'static str {
    if ns < 200.0 {
        "< 200 ns: ok"
    } else {
        "ABOVE the 200 ns target"
    }
}

/// A naive real-time loop: `Instant` deadlines and `thread::sleep` for the remainder.
fn bare_sleep_until(seconds: f64) -> (HistogramSummary, u64) {
    let h = Histogram::new();
    let period = Duration::from_nanos(PERIOD_NS);
    let t_end = Instant::now() + Duration::from_secs_f64(seconds);
    let mut deadline = Instant::now() + period;
    let mut last: Option<Instant> = None;
    let mut stalls = 0;
    while Instant::now() < t_end {
        let now = Instant::now();
        if deadline > now {
            std::thread::sleep(deadline - now);
        }
        let t = Instant::now();
        if let Some(prev) = last {
            let dt = (t - prev).as_nanos();
            h.record(dt.abs_diff(u128::from(PERIOD_NS)) as u64);
            if dt > STALL_NS {
                stalls += 1;
            }
        }
        last = Some(t);
        deadline += period;
    }
    (h.summary(), stalls)
}

fn driver_against_sim(seconds: f64) -> Result<(HistogramSummary, u64, String), String> {
    let mut sc = SimServerConfig::loopback_ephemeral();
    // The producer below is a plain sleeping thread on a loaded machine; its stalls would make
    // velocity steps that trip the acceleration check. Timing is measured here, not faults.
    sc.sim.acc_limit_rad_s2 = None;
    let sim = SimServer::spawn(sc).map_err(|e| e.to_string())?;
    let mut cfg = DriverConfig::new(sim.local_addr());
    cfg.r3_addr = sim.r3_addr();
    cfg.link_lost_after = 1_000_000; // measure timing, never stop streaming
    let drv = Driver::start(cfg).map_err(|e| e.to_string())?;
    let q0 = drv.initial_q_rad();
    // Warm-up, then measure.
    std::thread::sleep(Duration::from_millis(500));
    drv.clear_period_stats();
    let stalls_before = drv.counters().long_intervals;
    let t0 = Instant::now();
    let mut seq = 0;
    while t0.elapsed().as_secs_f64() < seconds {
        seq += 1;
        let t = t0.elapsed().as_secs_f64();
        let q = std::array::from_fn(|i| q0[i] + 0.05 * (std::f64::consts::PI * t).sin());
        drv.set_command(JointCommand {
            q_rad: q,
            hand_out: Some(0),
            seq,
        });
        std::thread::sleep(Duration::from_millis(2));
    }
    let summary = drv.period_stats();
    let stalls = drv.counters().long_intervals - stalls_before;
    let c = drv.counters();
    let extra = format!(
        "sent {} received {} missed {} late {} overruns {} (sim alarm: {:?})",
        c.sent,
        c.received,
        c.missed,
        c.late,
        c.overruns,
        sim.alarm()
    );
    drv.shutdown().map_err(|e| e.to_string())?;
    Ok((summary, stalls, extra))
}

/// One pacing case: held and overwritten controller cycles over `seconds` of streaming.
struct PacingRow {
    cycles: u64,
    held: u64,
    overwritten: u64,
    missed: u64,
    late: u64,
    sim_late_cycles: u64,
    measured_ms: Option<f64>,
}

fn pacing_case(
    cycle: Duration,
    drift_ppm: f64,
    pacing: Pacing,
    seconds: f64,
) -> Result<PacingRow, String> {
    let mut sc = SimServerConfig::loopback_ephemeral();
    sc.sim.cycle = cycle;
    sc.drift_ppm = drift_ppm;
    // Timing is measured here, not faults: a producer stall must not end the run.
    sc.sim.acc_limit_rad_s2 = None;
    sc.sim.following_error_rad = None;
    let rt = if std::env::var("MELFA_BENCH_RT").is_ok_and(|v| v == "1") {
        RtPolicy::Auto
    } else {
        RtPolicy::Off
    };
    sc.realtime = rt;
    let sim = SimServer::spawn(sc).map_err(|e| e.to_string())?;
    let mut cfg = DriverConfig::new(sim.local_addr());
    cfg.r3_addr = None;
    cfg.pacing = pacing;
    cfg.realtime = rt;
    cfg.link_lost_after = 1_000_000;
    let drv = Driver::start(cfg).map_err(|e| e.to_string())?;
    let q0 = drv.initial_q_rad();
    let t0 = Instant::now();
    let mut seq = 0;
    let mut seen = 0;
    let mut before = None;
    let warm_up_s = 1.0;
    loop {
        let t = t0.elapsed().as_secs_f64();
        if t > warm_up_s + seconds {
            break;
        }
        if before.is_none() && t > warm_up_s {
            before = Some((sim.stats(), drv.counters(), sim.counters()));
        }
        // Locked to the driver's sends, as the site's control thread is.
        let last = drv.last_send_mono_ns();
        if last == seen {
            std::thread::sleep(Duration::from_micros(200));
            continue;
        }
        seen = last;
        seq += 1;
        let q = std::array::from_fn(|i| q0[i] + 0.05 * (std::f64::consts::PI * t).sin());
        drv.set_command(JointCommand {
            q_rad: q,
            hand_out: Some(0),
            seq,
        });
    }
    let (s0, c0, k0) = before.ok_or("no warm-up")?;
    let (s1, c1, k1) = (sim.stats(), drv.counters(), sim.counters());
    let measured_ms = drv.cycle_ms_measured();
    drv.shutdown().map_err(|e| e.to_string())?;
    Ok(PacingRow {
        cycles: s1.cycles - s0.cycles,
        held: s1.held - s0.held,
        overwritten: s1.overwritten - s0.overwritten,
        missed: c1.missed - c0.missed,
        late: c1.late - c0.late,
        sim_late_cycles: k1.late_cycles - k0.late_cycles,
        measured_ms,
    })
}

fn bench_pacing(seconds: f64) {
    println!(
        "\npacing against the simulator's own cycle, {seconds} s per case \
         (held + overwritten as % of the simulator's cycles):"
    );
    let cases = [
        ("3.5 ms", Duration::from_nanos(3_500_000), 0.0),
        ("32/9 ms", Duration::from_nanos(3_555_556), 0.0),
        (
            "3.5 ms +0.5 % drift",
            Duration::from_nanos(3_500_000),
            5_000.0,
        ),
        (
            "3.5 ms -0.5 % drift",
            Duration::from_nanos(3_500_000),
            -5_000.0,
        ),
    ];
    for (name, cycle, drift_ppm) in cases {
        for (mode, pacing) in [
            ("reply", Pacing::Reply),
            ("timer (baseline)", Pacing::Timer),
        ] {
            match pacing_case(cycle, drift_ppm, pacing, seconds) {
                Ok(r) => {
                    let pct = 100.0 * (r.held + r.overwritten) as f64 / r.cycles.max(1) as f64;
                    println!(
                        "  {name:<20} {mode:<17} cycles {:>6}  held {:>5}  overwritten {:>5}  \
                         = {pct:6.3} %  missed {:>4}  late {:>4}  sim late cycles {:>4}  \
                         measured {}",
                        r.cycles,
                        r.held,
                        r.overwritten,
                        r.missed,
                        r.late,
                        r.sim_late_cycles,
                        r.measured_ms
                            .map_or("-".to_owned(), |ms| format!("{ms:.4} ms"))
                    );
                }
                Err(e) => println!("  {name:<20} {mode:<17} failed: {e}"),
            }
        }
    }
}

fn print_row(name: &str, s: &HistogramSummary, stalls: u64) {
    println!(
        "  {name:<28} n={:>6}  p50 {:>7.1} µs  p99 {:>7.1} µs  max {:>8.1} µs  stalls(>5 ms) {}",
        s.count,
        s.p50_ns as f64 * 1e-3,
        s.p99_ns as f64 * 1e-3,
        s.max_ns as f64 * 1e-3,
        stalls
    );
}

fn main() {
    let seconds: f64 = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .or_else(|| std::env::var("MELFA_BENCH_SECS").ok()?.parse().ok())
        .unwrap_or(10.0);

    let busy = Arc::new(AtomicBool::new(true));
    let b = busy.clone();
    let spinner = std::thread::Builder::new()
        .name("bench-busy".into())
        .spawn(move || {
            let mut x = 0u64;
            while b.load(Ordering::Relaxed) {
                x = black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
            }
        })
        .ok();

    bench_codec();

    println!(
        "\nsend period at 3.5 ms, {seconds} s each, with a busy spinning thread \
         (|interval − 3.5 ms|):"
    );
    let (bare, bare_stalls) = bare_sleep_until(seconds);
    print_row("bare sleep-until loop", &bare, bare_stalls);
    match driver_against_sim(seconds) {
        Ok((drv, drv_stalls, extra)) => {
            print_row("driver → simulator", &drv, drv_stalls);
            println!("  {extra}");
            if bare.p99_ns > 0 {
                println!(
                    "  p99 ratio driver / bare = {:.2}",
                    drv.p99_ns as f64 / bare.p99_ns as f64
                );
            }
        }
        Err(e) => println!("  driver run failed: {e}"),
    }
    let pacing_busy = std::env::var("MELFA_BENCH_PACING_BUSY").is_ok_and(|v| v == "1");
    if !pacing_busy {
        busy.store(false, Ordering::Relaxed);
    }
    let pacing_seconds: f64 = std::env::var("MELFA_BENCH_PACING_SECS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(20.0);
    bench_pacing(pacing_seconds);
    busy.store(false, Ordering::Relaxed);
    if let Some(s) = spinner {
        let _ = s.join();
    }
}
