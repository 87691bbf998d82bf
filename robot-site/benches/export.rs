//! Export throughput: `export --format lerobot` of a long recording against a plain MCAP read
//! of the same file, in the same run.
//!
//! `cargo bench -p teleop-robot-site --bench export [-- MINUTES [REPEATS]]` (default 30 minutes,
//! 3 repeats). Harness-free, `std::time::Instant`, one thread.
//!
//! The recording is synthesized by the site's own recorder (`record::Recorder`, lz4 chunks,
//! every docs/CONTRACT.md §9 cycle channel): MINUTES of 3.5 ms control cycles with a target
//! (engaged) on two thirds of them, a wrench and the hand output on each, a slow sinusoid on every
//! joint. Two timings per repeat, each from the file on disk (page cache warm after the first
//! pass):
//! - **plain read**: the file read into memory and every record walked, chunks decompressed and
//!   CRC-checked (`metrics::mcap_read::walk`, no message decoded): the floor of any reader.
//! - **export**: the whole `run_export` at 50 fps into an empty directory (read, decode the
//!   channels, resample, statistics, parquet and JSON written).
//!
//! Printed: frames/s (dataset rows per second), MB/s (MCAP bytes per second), and the ratio
//! export / plain read, median over the repeats.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant};

use teleop_protocol::messages::Pose;
use teleop_robot_site::export::{ExportOptions, Format, Split, run_export};
use teleop_robot_site::metrics::mcap_read::{self, ReadError};
use teleop_robot_site::record::{CycleSample, Record, Recorder};

type Res<T> = Result<T, Box<dyn std::error::Error + Send + Sync>>;

const CYCLE_NS: u64 = 3_500_000;

fn synthesize(path: &Path, cycles: u64) -> Res<()> {
    let mut meta = BTreeMap::new();
    meta.insert("task".to_owned(), "peg-in-hole".to_owned());
    let rec = Recorder::start(path, meta)?;
    let sink = rec.sink();
    let t0 = 1_765_530_000_000_000_000u64;
    for k in 0..cycles {
        let t = k as f64 * CYCLE_NS as f64 * 1e-9;
        let q: [f64; 6] = std::array::from_fn(|j| 0.3 * (0.2 * t + j as f64).sin());
        let pose = Pose {
            p: [0.4 + 0.05 * (0.3 * t).sin(), 0.1 * (0.2 * t).cos(), 0.5],
            q: [0.0, 1.0, 0.0, 0.0],
        };
        let sample = CycleSample {
            t_ns: t0 + k * CYCLE_NS,
            seq: k,
            target: (k % 3 != 0).then_some(pose),
            commanded: pose,
            measured: pose,
            q_cmd_rad: q,
            qd_cmd_rad_s: [0.0; 6],
            q_meas_rad: q,
            qd_meas_rad_s: [0.0; 6],
            wrench_tool: Some([1.0, 2.0, 3.0, 0.1, 0.2, 0.3]),
            hand_out: Some(u16::from((k / 10_000) % 2 == 1)),
        };
        while !sink.push(Record::Cycle(sample)) {
            std::thread::sleep(Duration::from_micros(200));
        }
    }
    rec.finish()?;
    Ok(())
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> Res<()> {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with('-'))
        .collect();
    let minutes: f64 = args.first().map_or(Ok(30.0), |s| s.parse())?;
    let repeats: usize = args.get(1).map_or(Ok(3), |s| s.parse())?;
    let tmp = tempfile::tempdir()?;
    let dir = tmp.path();
    let path = dir.join("long.mcap");
    let cycles = (minutes * 60.0 * 1e9 / CYCLE_NS as f64) as u64;
    let started = Instant::now();
    synthesize(&path, cycles)?;
    let mcap_mb = std::fs::metadata(&path)?.len() as f64 / 1e6;
    println!(
        "synthesized {minutes} min = {cycles} cycles, {mcap_mb:.1} MB in {:.1} s",
        started.elapsed().as_secs_f64()
    );
    let (mut plain, mut export) = (Vec::new(), Vec::new());
    let mut frames = 0;
    for r in 0..repeats {
        let t = Instant::now();
        let buf = std::fs::read(&path)?;
        let mut messages = 0u64;
        mcap_read::walk(&buf, false, |_| {
            messages += 1;
            Ok::<(), ReadError>(())
        })?;
        drop(buf);
        plain.push(t.elapsed().as_secs_f64());
        let out = dir.join(format!("out{r}"));
        let opts = ExportOptions {
            format: Format::LeRobot,
            out: out.clone(),
            fps: 50,
            task: None,
            split: Split::Recording,
            files: vec![path.clone()],
        };
        let t = Instant::now();
        let s = run_export(&opts, &mut std::io::sink())?;
        export.push(t.elapsed().as_secs_f64());
        frames = s.frames;
        println!(
            "repeat {r}: plain read {:.3} s ({messages} messages), export {:.3} s ({} frames, {:.1} MB written)",
            plain[r],
            export[r],
            s.frames,
            s.bytes as f64 / 1e6
        );
        std::fs::remove_dir_all(&out)?;
    }
    let (p, e) = (median(plain), median(export));
    println!("plain read: {:.3} s, {:.0} MB/s", p, mcap_mb / p);
    println!(
        "export:     {:.3} s, {:.0} MB/s, {:.0} frames/s",
        e,
        mcap_mb / e,
        frames as f64 / e
    );
    println!("ratio export / plain read: {:.2}", e / p);
    Ok(())
}
