//! The paper's metrics table, smoothness metrics and plots from a recording (docs/CONTRACT.md §9).
//!
//! - [`signal`]: pure numerics (resampling, derivatives, jerk, DJ/LDLJ, SPARC, RMS, lag search).
//! - [`report`]: [`Series`] → [`TaskMetrics`]; the paper-format table; the JSON report.
//! - [`mcap_read`]: an MCAP recording → [`Series`], with typed errors.
//! - [`plot`]: trajectory / speed / error plots, SVG and PNG.
//!
//! [`run_metrics`] is what `teleop-robot-site metrics FILE.mcap [--json] [--plot DIR]` calls.
//! Metric definitions (filtering.md §4) are documented in [`report`] and printed with every
//! output: commanded = `/site/target`, executed = `/site/measured`, jerk = the paper's mean
//! ‖Δ³p‖ in metres at a stated `f_ref`.

pub mod mcap_read;
pub mod plot;
pub mod report;
pub mod signal;

use std::io::Write;
use std::path::{Path, PathBuf};

use thiserror::Error;

pub use mcap_read::{ReadError, read_bytes, read_file};
pub use plot::{PlotError, plot_run};
pub use report::{
    RV5AS_MAX_JOINT_VEL_RAD_S, Report, Series, Summary, TaskMetrics, compute, summarize,
    write_json, write_table,
};

/// Why `metrics` failed.
#[derive(Debug, Error)]
pub enum MetricsError {
    /// The recording could not be read.
    #[error(transparent)]
    Read(#[from] ReadError),
    /// A plot could not be written.
    #[error(transparent)]
    Plot(#[from] PlotError),
    /// Writing the table or JSON failed.
    #[error("cannot write output: {0}")]
    Output(#[from] std::io::Error),
}

/// What [`run_metrics`] produced besides the text on `out`.
#[derive(Debug, Clone, PartialEq)]
pub struct MetricsOutput {
    /// The run's metrics.
    pub metrics: TaskMetrics,
    /// Plot files written (empty without a plot directory).
    pub plots: Vec<PathBuf>,
}

/// Reads `path`, computes its metrics with the RV-5AS joint speed limits, writes the table (or
/// with `json` the `{"runs":[…],"summary":{…}}` object) to `out`, and with `plot_dir` writes the
/// plots there (`{task}_{filter}_{traj|speed|error}.{svg|png}`).
pub fn run_metrics(
    path: &Path,
    json: bool,
    plot_dir: Option<&Path>,
    out: &mut impl Write,
) -> Result<MetricsOutput, MetricsError> {
    run_metrics_with_limits(path, json, plot_dir, &RV5AS_MAX_JOINT_VEL_RAD_S, out)
}

/// [`run_metrics`] with explicit joint speed limits (rad/s).
pub fn run_metrics_with_limits(
    path: &Path,
    json: bool,
    plot_dir: Option<&Path>,
    limits: &[f64; 6],
    out: &mut impl Write,
) -> Result<MetricsOutput, MetricsError> {
    let series = read_file(path)?;
    let (ledger, camera_ledger) = match std::fs::read(path) {
        Ok(buf) => (
            mcap_read::read_ledger_bytes(&buf)?,
            mcap_read::read_camera_ledger_bytes(&buf)?,
        ),
        Err(source) => {
            return Err(MetricsError::Read(ReadError::Io {
                path: path.to_path_buf(),
                source,
            }));
        }
    };
    let metrics = compute(&series, limits);
    let plots = match plot_dir {
        Some(dir) => plot_run(&series, &metrics, dir)?,
        None => Vec::new(),
    };
    let runs = std::slice::from_ref(&metrics);
    if json {
        write_json(runs, out)?;
    } else {
        write_table(runs, out)?;
        write_ledger(&ledger, out)?;
        write_camera_ledger(&camera_ledger, out)?;
        for p in &plots {
            writeln!(out, "wrote {}", p.display())?;
        }
    }
    Ok(MetricsOutput { metrics, plots })
}

/// The latency ledger of a recording (`/site/ledger`): per stage from the hand to the
/// arm, p50 / p99 / mean over every entry, and the whole; nothing for a recording without one.
pub fn write_ledger(rows: &[mcap_read::LedgerRow], out: &mut impl Write) -> std::io::Result<()> {
    if rows.is_empty() {
        return Ok(());
    }
    let title = format!("Latency ledger ({} commands, ms)", rows.len());
    let entries: Vec<_> = rows
        .iter()
        .map(|r| (&r.stages_ms, Some(r.whole_ms)))
        .collect();
    write_stage_table(
        &title,
        &crate::site::ledger::STAGES,
        &entries,
        "whole (sample → end)",
        out,
    )
}

/// The camera delay ledger of a recording (`/site/camera_ledger`): per camera, per stage from
/// capture to a viewer's draw, p50 / p99 / mean; nothing for a recording without one.
pub fn write_camera_ledger(
    rows: &[mcap_read::CameraLedgerRow],
    out: &mut impl Write,
) -> std::io::Result<()> {
    let names: std::collections::BTreeSet<&str> = rows.iter().map(|r| r.name.as_str()).collect();
    for name in names {
        let entries: Vec<_> = rows
            .iter()
            .filter(|r| r.name == name)
            .map(|r| (&r.stages_ms, r.whole_ms))
            .collect();
        let title = format!(
            "Camera {name}: capture → drawn ({} frames, ms)",
            entries.len()
        );
        write_stage_table(
            &title,
            &teleop_protocol::camera::CAMERA_STAGES,
            &entries,
            "whole (capture → drawn)",
            out,
        )?;
    }
    Ok(())
}

type StageEntry<'a> = (
    &'a std::collections::BTreeMap<String, Option<f64>>,
    Option<f64>,
);

/// A table of p50 / p99 / mean per stage of `stages` and of the whole, over `entries`.
fn write_stage_table(
    title: &str,
    stages: &[&str],
    entries: &[StageEntry<'_>],
    whole: &str,
    out: &mut impl Write,
) -> std::io::Result<()> {
    let stats = |mut v: Vec<f64>| -> Option<(f64, f64, f64, usize)> {
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        let at = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        Some((at(0.5), at(0.99), mean, v.len()))
    };
    writeln!(out, "\n{title}\n")?;
    writeln!(out, "| stage | n | p50 | p99 | mean |")?;
    writeln!(out, "|---|---|---|---|---|")?;
    let mut line = |name: &str, v: Vec<f64>| -> std::io::Result<()> {
        if let Some((p50, p99, mean, n)) = stats(v) {
            writeln!(out, "| {name} | {n} | {p50:.2} | {p99:.2} | {mean:.2} |")?;
        }
        Ok(())
    };
    for stage in stages {
        line(
            stage,
            entries
                .iter()
                .filter_map(|(s, _)| s.get(*stage).copied().flatten())
                .collect(),
        )?;
    }
    line(whole, entries.iter().filter_map(|(_, w)| *w).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use mcap_read::tests::{Fixture, write_fixture};

    #[test]
    fn the_camera_ledger_table_has_each_camera_and_stage() {
        let row = |name: &str, drawn_ms: f64, whole: Option<f64>| mcap_read::CameraLedgerRow {
            name: name.into(),
            seq: 1,
            stages_ms: [
                ("capture_to_encoded".to_owned(), Some(4.0)),
                ("published_to_operator".to_owned(), whole.map(|_| 2.0)),
                ("operator_to_drawn".to_owned(), Some(drawn_ms)),
            ]
            .into_iter()
            .collect(),
            whole_ms: whole,
        };
        let rows = [
            row("sim", 10.0, Some(17.0)),
            row("sim", 30.0, Some(37.0)),
            row("wrist", 5.0, None),
        ];
        let mut out = Vec::new();
        write_camera_ledger(&rows, &mut out).unwrap();
        let t = String::from_utf8(out).unwrap();
        assert!(
            t.contains("Camera sim: capture → drawn (2 frames, ms)"),
            "{t}"
        );
        assert!(
            t.contains("| operator_to_drawn | 2 | 30.00 | 30.00 | 20.00 |"),
            "{t}"
        );
        assert!(t.contains("Camera wrist"), "{t}");
        // The wrist viewer's clock offset was unknown: no whole row for it.
        let wrist = t.split("Camera wrist").nth(1).unwrap();
        assert!(!wrist.contains("whole"), "{t}");
    }

    #[test]
    fn run_metrics_end_to_end() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("run.mcap");
        std::fs::write(
            &file,
            write_fixture(&Fixture {
                with_target: true,
                bad_measured_at: None,
            }),
        )
        .unwrap();
        let mut out = Vec::new();
        let res = run_metrics(&file, true, None, &mut out).unwrap();
        let v: serde_json::Value = serde_json::from_slice(&out).unwrap();
        assert_eq!(v["runs"][0]["task"], "handover");
        assert_eq!(v["runs"][0]["faults"], 1);
        assert!(res.plots.is_empty());

        let plots = dir.path().join("plots");
        let mut out = Vec::new();
        let res = run_metrics(&file, false, Some(&plots), &mut out).unwrap();
        let text = String::from_utf8(out).unwrap();
        assert!(text.contains("Handover #7"), "{text}");
        assert_eq!(res.plots.len(), 6);
        assert!(plots.join("handover_paper_traj.svg").is_file());

        let missing = dir.path().join("nope.mcap");
        let err = run_metrics(&missing, false, None, &mut Vec::new()).unwrap_err();
        assert!(matches!(err, MetricsError::Read(ReadError::Io { .. })));
    }
}
