//! Plots of one run, each as SVG and PNG (plotters):
//! - `{stem}_traj`: commanded (`/site/target`) and executed (`/site/measured`) 3D position
//!   trajectories in mm, start points marked with triangles (as in the paper's figure);
//! - `{stem}_speed`: commanded and executed speed over time (m/s; 100 Hz resampling and the
//!   10 Hz zero-phase pre-filter of the smoothness metrics);
//! - `{stem}_error`: tracking error ‖p_target − p_measured‖ over time (mm), raw and at the
//!   best-fit lag.
//!
//! `{stem}` is `{task}_{filter}` for [`plot_run`]. Text (captions, axis labels, legends) needs a
//! font registered with plotters' `ab_glyph` backend, also for SVG (label layout is measured);
//! [`ensure_font`] looks for a TTF under `/usr/share/fonts` once per process. Without one the
//! plots are drawn without text instead of failing.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;
use thiserror::Error;

use super::report::{self, PoseSample, Series, TaskMetrics};
use super::signal;

/// Pixel size of every plot.
const SIZE_PX: (u32, u32) = (1000, 750);
/// Most points drawn per line (longer series are decimated by a fixed stride).
const MAX_POINTS: usize = 4000;
/// Font family name registered with plotters.
const FONT_FAMILY: &str = "sans-serif";

/// Why a plot could not be written.
#[derive(Debug, Error)]
pub enum PlotError {
    /// The output directory could not be created.
    #[error("cannot create plot directory {}: {source}", dir.display())]
    Dir {
        /// The directory.
        dir: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// plotters failed while drawing or writing a file.
    #[error("cannot draw {}: {message}", file.display())]
    Draw {
        /// The file.
        file: PathBuf,
        /// plotters' message.
        message: String,
    },
}

/// Registers a sans-serif TTF from `/usr/share/fonts` with plotters (once per process); `true`
/// if text can be drawn. Prefers DejaVuSans, else the first `.ttf` found (depth ≤ 4).
pub fn ensure_font() -> bool {
    static FONT: OnceLock<bool> = OnceLock::new();
    *FONT.get_or_init(|| {
        let preferred = [
            "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
            "/usr/share/fonts/TTF/DejaVuSans.ttf",
            "/usr/share/fonts/dejavu/DejaVuSans.ttf",
        ];
        let found = preferred
            .iter()
            .map(PathBuf::from)
            .find(|p| p.is_file())
            .or_else(|| find_ttf(Path::new("/usr/share/fonts"), 4));
        let Some(path) = found else { return false };
        let Ok(bytes) = std::fs::read(&path) else {
            return false;
        };
        // plotters keeps fonts for the process lifetime ('static); this runs at most once.
        let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
        plotters::style::register_font(FONT_FAMILY, FontStyle::Normal, bytes).is_ok()
    })
}

fn find_ttf(dir: &Path, depth: usize) -> Option<PathBuf> {
    let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    entries.sort();
    for p in &entries {
        if p.extension().is_some_and(|e| e.eq_ignore_ascii_case("ttf")) && p.is_file() {
            return Some(p.clone());
        }
    }
    if depth == 0 {
        return None;
    }
    entries
        .iter()
        .filter(|p| p.is_dir())
        .find_map(|p| find_ttf(p, depth - 1))
}

/// `[A-Za-z0-9_-]` kept, anything else becomes `-` (file-name safe).
fn sanitize(s: &str) -> String {
    s.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '_' || c == '-' {
                c
            } else {
                '-'
            }
        })
        .collect()
}

/// Everything drawn, precomputed (mm, s).
struct PlotData {
    title: String,
    /// Commanded 3D lines per engaged segment, mm.
    cmd3: Vec<Vec<(f64, f64, f64)>>,
    /// Executed 3D line over the engaged span, mm.
    exe3: Vec<(f64, f64, f64)>,
    /// Speed lines (t s, m/s) per segment.
    cmd_speed: Vec<Vec<(f64, f64)>>,
    exe_speed: Vec<Vec<(f64, f64)>>,
    /// Tracking error lines (t s, mm) per segment, raw and lag-compensated.
    err: Vec<Vec<(f64, f64)>>,
    err_lag: Vec<Vec<(f64, f64)>>,
    lag_ms: Option<f64>,
}

fn decimate<T: Copy>(v: &[T]) -> Vec<T> {
    let stride = v.len().div_ceil(MAX_POINTS).max(1);
    let mut out: Vec<T> = v.iter().step_by(stride).copied().collect();
    if let Some(&last) = v.last()
        && (v.len() - 1) % stride != 0
    {
        out.push(last);
    }
    out
}

fn mm3(p: &[f64; 3]) -> (f64, f64, f64) {
    (p[0] * 1e3, p[1] * 1e3, p[2] * 1e3)
}

fn speed_lines(samples: &[PoseSample], windows: &[(f64, f64)]) -> Vec<Vec<(f64, f64)>> {
    if samples.len() < 2 {
        return Vec::new();
    }
    let t: Vec<f64> = samples.iter().map(|s| s.t_s).collect();
    let p: Vec<[f64; 3]> = samples.iter().map(|s| s.p_m).collect();
    let dt = 1.0 / report::F_REF_HZ;
    windows
        .iter()
        .filter_map(|&(a, b)| {
            let grid = signal::uniform_grid(a.max(t[0]), b.min(t[t.len() - 1]), report::F_REF_HZ);
            if grid.len() < 3 {
                return None;
            }
            let pos = signal::interp_vec3(&t, &p, &grid);
            let filt =
                signal::butterworth4_zero_phase_vec3(&pos, report::F_REF_HZ, report::PREFILTER_HZ);
            let s = signal::speed_profile(&filt, dt);
            Some(decimate(&grid.iter().copied().zip(s).collect::<Vec<_>>()))
        })
        .collect()
}

/// Splits `(t, y)` points where consecutive times are further apart than `gap_s`.
fn split_at_gaps(points: Vec<(f64, f64)>, gap_s: f64) -> Vec<Vec<(f64, f64)>> {
    let mut out: Vec<Vec<(f64, f64)>> = Vec::new();
    for pt in points {
        match out.last_mut() {
            Some(line) if line.last().is_some_and(|l| pt.0 - l.0 <= gap_s) => line.push(pt),
            _ => out.push(vec![pt]),
        }
    }
    out.into_iter().map(|l| decimate(&l)).collect()
}

impl PlotData {
    fn new(series: &Series, metrics: &TaskMetrics) -> Self {
        let segs = report::engaged_segments(&series.target);
        let windows: Vec<(f64, f64)> = segs
            .iter()
            .map(|r| (series.target[r.start].t_s, series.target[r.end - 1].t_s))
            .collect();
        let cmd3 = segs
            .iter()
            .map(|r| {
                decimate(
                    &series.target[r.clone()]
                        .iter()
                        .map(|s| mm3(&s.p_m))
                        .collect::<Vec<_>>(),
                )
            })
            .collect();
        let span = windows
            .first()
            .map(|w| w.0)
            .zip(windows.last().map(|w| w.1));
        let exe3 = match span {
            Some((a, b)) => decimate(
                &series
                    .measured
                    .iter()
                    .filter(|s| s.t_s >= a && s.t_s <= b)
                    .map(|s| mm3(&s.p_m))
                    .collect::<Vec<_>>(),
            ),
            None => decimate(
                &series
                    .measured
                    .iter()
                    .map(|s| mm3(&s.p_m))
                    .collect::<Vec<_>>(),
            ),
        };
        let grid = report::eval_grid(series);
        let tt: Vec<f64> = series.target.iter().map(|s| s.t_s).collect();
        let pt: Vec<[f64; 3]> = series.target.iter().map(|s| s.p_m).collect();
        let tm: Vec<f64> = series.measured.iter().map(|s| s.t_s).collect();
        let pm: Vec<[f64; 3]> = series.measured.iter().map(|s| s.p_m).collect();
        let err_at = |lag_s: f64| -> Vec<Vec<(f64, f64)>> {
            if tt.len() < 2 || tm.len() < 2 {
                return Vec::new();
            }
            let t_last = tm[tm.len() - 1];
            let g: Vec<f64> = grid
                .iter()
                .copied()
                .filter(|t| t + lag_s <= t_last)
                .collect();
            let shifted: Vec<f64> = g.iter().map(|t| t + lag_s).collect();
            let a = signal::interp_vec3(&tt, &pt, &g);
            let b = signal::interp_vec3(&tm, &pm, &shifted);
            let pts: Vec<(f64, f64)> = g
                .iter()
                .zip(a.iter().zip(&b))
                .map(|(t, (a, b))| {
                    let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
                    (*t, (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt() * 1e3)
                })
                .collect();
            split_at_gaps(pts, 2.5 / report::EVAL_RATE_HZ)
        };
        let lag_s = metrics.lag_ms.map(|l| l * 1e-3);
        Self {
            title: format!(
                "{} / {}",
                report::paper_task_name(&metrics.task),
                metrics.filter
            ),
            cmd3,
            exe3,
            cmd_speed: speed_lines(&series.target, &windows),
            exe_speed: speed_lines(&series.measured, &windows),
            err: err_at(0.0),
            err_lag: lag_s.map(err_at).unwrap_or_default(),
            lag_ms: metrics.lag_ms,
        }
    }
}

/// `(min, max)` padded by 5 % (at least `min_span`) so a flat series still gets an axis.
fn padded(vals: impl Iterator<Item = f64>, min_span: f64) -> (f64, f64) {
    let (lo, hi) = vals
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
    if !lo.is_finite() {
        return (0.0, min_span);
    }
    let span = (hi - lo).max(min_span);
    let mid = 0.5 * (lo + hi);
    (mid - 0.55 * span, mid + 0.55 * span)
}

const CMD_COLOR: RGBColor = RGBColor(31, 119, 180);
const EXE_COLOR: RGBColor = RGBColor(214, 39, 40);
const LAG_COLOR: RGBColor = RGBColor(44, 160, 44);

type DrawResult<E> = Result<(), DrawingAreaErrorKind<E>>;

fn draw_traj<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    d: &PlotData,
    text: bool,
) -> DrawResult<DB::ErrorType> {
    root.fill(&WHITE)?;
    let all = || d.cmd3.iter().flatten().chain(&d.exe3);
    let xr = padded(all().map(|p| p.0), 10.0);
    let yr = padded(all().map(|p| p.1), 10.0);
    let zr = padded(all().map(|p| p.2), 10.0);
    let mut b = ChartBuilder::on(root);
    b.margin(20);
    if text {
        b.caption(format!("{}: trajectory (mm)", d.title), (FONT_FAMILY, 24));
    }
    let mut chart = b.build_cartesian_3d(xr.0..xr.1, yr.0..yr.1, zr.0..zr.1)?;
    chart.with_projection(|mut pb| {
        pb.yaw = 0.6;
        pb.pitch = 0.35;
        pb.scale = 0.85;
        pb.into_matrix()
    });
    if text {
        chart
            .configure_axes()
            .light_grid_style(BLACK.mix(0.1))
            .max_light_lines(3)
            .draw()?;
    }
    for (i, line) in d.cmd3.iter().enumerate() {
        let s = chart.draw_series(LineSeries::new(
            line.iter().copied(),
            CMD_COLOR.stroke_width(2),
        ))?;
        if i == 0 && text {
            s.label("commanded (/site/target)").legend(|(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], CMD_COLOR.stroke_width(2))
            });
        }
    }
    let s = chart.draw_series(LineSeries::new(
        d.exe3.iter().copied(),
        EXE_COLOR.stroke_width(2),
    ))?;
    if text {
        s.label("executed (/site/measured)").legend(|(x, y)| {
            PathElement::new(vec![(x, y), (x + 20, y)], EXE_COLOR.stroke_width(2))
        });
    }
    let starts = d
        .cmd3
        .first()
        .and_then(|l| l.first())
        .map(|p| (*p, CMD_COLOR))
        .into_iter()
        .chain(d.exe3.first().map(|p| (*p, EXE_COLOR)));
    chart.draw_series(starts.map(|(p, c)| TriangleMarker::new(p, 10, c.filled())))?;
    if text {
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font((FONT_FAMILY, 16))
            .draw()?;
    }
    root.present()
}

/// A named, coloured group of `(t s, value)` polylines.
type LineGroup<'a> = (&'a str, RGBColor, &'a [Vec<(f64, f64)>]);

/// A 2D time plot of several named groups of lines.
fn draw_lines<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    caption: &str,
    y_desc: &str,
    groups: &[LineGroup<'_>],
    text: bool,
) -> DrawResult<DB::ErrorType> {
    root.fill(&WHITE)?;
    let all = || groups.iter().flat_map(|g| g.2.iter().flatten());
    let (t0, t1) = padded(all().map(|p| p.0), 1.0);
    let (_, y1) = padded(all().map(|p| p.1), 1e-3);
    let y1 = y1.max(1e-3);
    let mut b = ChartBuilder::on(root);
    b.margin(20);
    if text {
        b.caption(caption, (FONT_FAMILY, 24))
            .x_label_area_size(45)
            .y_label_area_size(70);
    }
    let mut chart = b.build_cartesian_2d(t0.max(0.0)..t1, 0.0..y1)?;
    if text {
        chart
            .configure_mesh()
            .x_desc("time (s)")
            .y_desc(y_desc)
            .light_line_style(BLACK.mix(0.05))
            .draw()?;
    }
    for (name, color, lines) in groups {
        for (i, line) in lines.iter().enumerate() {
            let s =
                chart.draw_series(LineSeries::new(line.iter().copied(), color.stroke_width(2)))?;
            if i == 0 && text {
                let c = *color;
                s.label(*name).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2))
                });
            }
        }
    }
    if text {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font((FONT_FAMILY, 16))
            .draw()?;
    }
    root.present()
}

fn draw_kind<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    kind: Kind,
    d: &PlotData,
    text: bool,
) -> DrawResult<DB::ErrorType> {
    match kind {
        Kind::Traj => draw_traj(root, d, text),
        Kind::Speed => draw_lines(
            root,
            &format!("{}: speed", d.title),
            "speed (m/s)",
            &[
                (
                    "commanded (/site/target)",
                    CMD_COLOR,
                    d.cmd_speed.as_slice(),
                ),
                (
                    "executed (/site/measured)",
                    EXE_COLOR,
                    d.exe_speed.as_slice(),
                ),
            ],
            text,
        ),
        Kind::Error => {
            let lag_name = match d.lag_ms {
                Some(l) => format!("at best lag {l:.1} ms"),
                None => "at best lag".to_string(),
            };
            draw_lines(
                root,
                &format!("{}: tracking error", d.title),
                "|p_target - p_measured| (mm)",
                &[
                    ("raw", EXE_COLOR, d.err.as_slice()),
                    (lag_name.as_str(), LAG_COLOR, d.err_lag.as_slice()),
                ],
                text,
            )
        }
    }
}

#[derive(Debug, Clone, Copy)]
enum Kind {
    Traj,
    Speed,
    Error,
}

impl Kind {
    fn suffix(self) -> &'static str {
        match self {
            Kind::Traj => "traj",
            Kind::Speed => "speed",
            Kind::Error => "error",
        }
    }
}

/// Maps a plotters error to [`PlotError::Draw`] for `file`.
fn draw_error<E: std::error::Error + Send + Sync>(
    file: &Path,
) -> impl FnOnce(DrawingAreaErrorKind<E>) -> PlotError {
    let file = file.to_path_buf();
    move |e| PlotError::Draw {
        file,
        message: e.to_string(),
    }
}

fn render_all(d: &PlotData, dir: &Path, stem: &str, text: bool) -> Result<Vec<PathBuf>, PlotError> {
    std::fs::create_dir_all(dir).map_err(|source| PlotError::Dir {
        dir: dir.to_path_buf(),
        source,
    })?;
    let mut files = Vec::new();
    for kind in [Kind::Traj, Kind::Speed, Kind::Error] {
        let svg = dir.join(format!("{stem}_{}.svg", kind.suffix()));
        let png = dir.join(format!("{stem}_{}.png", kind.suffix()));
        {
            let root = SVGBackend::new(&svg, SIZE_PX).into_drawing_area();
            draw_kind(&root, kind, d, text).map_err(draw_error(&svg))?;
        }
        {
            let root = BitMapBackend::new(&png, SIZE_PX).into_drawing_area();
            draw_kind(&root, kind, d, text).map_err(draw_error(&png))?;
        }
        files.push(svg);
        files.push(png);
    }
    Ok(files)
}

/// Writes the six plots of a run to `dir` as `{task}_{filter}_{traj|speed|error}.{svg|png}`
/// (names sanitised to `[A-Za-z0-9_-]`), creating `dir` if needed. Returns the files written.
pub fn plot_run(
    series: &Series,
    metrics: &TaskMetrics,
    dir: &Path,
) -> Result<Vec<PathBuf>, PlotError> {
    let stem = format!("{}_{}", sanitize(&metrics.task), sanitize(&metrics.filter));
    plot_run_named(series, metrics, dir, &stem)
}

/// [`plot_run`] with an explicit file stem (e.g. to keep several seeds apart).
pub fn plot_run_named(
    series: &Series,
    metrics: &TaskMetrics,
    dir: &Path,
    stem: &str,
) -> Result<Vec<PathBuf>, PlotError> {
    let d = PlotData::new(series, metrics);
    render_all(&d, dir, &sanitize(stem), ensure_font())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::report::{RV5AS_MAX_JOINT_VEL_RAD_S, compute};

    fn sample_series() -> Series {
        let path = |t: f64| {
            [
                0.4 + 0.1 * (0.8 * t).sin(),
                0.05 * t,
                0.3 + 0.02 * (1.7 * t).cos(),
            ]
        };
        let q = [0.0, 0.0, 0.0, 1.0];
        let target = (0..400)
            .map(|k| k as f64 * 0.011)
            .filter(|t| !(2.0..2.5).contains(t))
            .map(|t| PoseSample {
                t_s: t,
                p_m: path(t),
                q_xyzw: q,
            })
            .collect();
        let measured = (0..1400)
            .map(|k| k as f64 * 0.0035)
            .map(|t| PoseSample {
                t_s: t,
                p_m: path(t - 0.08),
                q_xyzw: q,
            })
            .collect();
        Series {
            info: report::RunInfo {
                task: Some("block-stacking".into()),
                filter: Some("smooth".into()),
                ..Default::default()
            },
            target,
            measured,
            ..Series::default()
        }
    }

    fn check_files(files: &[PathBuf]) {
        assert_eq!(files.len(), 6);
        for f in files {
            let bytes = std::fs::read(f).unwrap();
            assert!(!bytes.is_empty(), "{} empty", f.display());
            match f.extension().and_then(|e| e.to_str()) {
                Some("svg") => {
                    let s = String::from_utf8_lossy(&bytes);
                    assert!(s.contains("<svg"), "{} not svg", f.display());
                    assert!(
                        s.contains("<polyline") || s.contains("<path"),
                        "{} has no line",
                        f.display()
                    );
                }
                Some("png") => assert!(
                    bytes.starts_with(b"\x89PNG\r\n\x1a\n"),
                    "{} not png",
                    f.display()
                ),
                other => panic!("unexpected extension {other:?}"),
            }
        }
    }

    #[test]
    fn writes_svg_and_png_with_expected_names() {
        let s = sample_series();
        let m = compute(&s, &RV5AS_MAX_JOINT_VEL_RAD_S);
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("plots");
        let files = plot_run(&s, &m, &out).unwrap();
        check_files(&files);
        for name in ["traj", "speed", "error"] {
            for ext in ["svg", "png"] {
                assert!(
                    out.join(format!("block-stacking_smooth_{name}.{ext}"))
                        .is_file()
                );
            }
        }
        if ensure_font() {
            let svg = std::fs::read_to_string(out.join("block-stacking_smooth_error.svg")).unwrap();
            assert!(svg.contains("tracking error"));
        }
    }

    #[test]
    fn renders_without_text_when_no_font() {
        let s = sample_series();
        let m = compute(&s, &RV5AS_MAX_JOINT_VEL_RAD_S);
        let d = PlotData::new(&s, &m);
        let dir = tempfile::tempdir().unwrap();
        let files = render_all(&d, dir.path(), "notext", false).unwrap();
        check_files(&files);
        let svg = std::fs::read_to_string(dir.path().join("notext_speed.svg")).unwrap();
        assert!(!svg.contains("<text"));
    }

    #[test]
    fn empty_series_still_plots() {
        let s = Series::default();
        let m = compute(&s, &RV5AS_MAX_JOINT_VEL_RAD_S);
        let dir = tempfile::tempdir().unwrap();
        let files = plot_run(&s, &m, dir.path()).unwrap();
        assert_eq!(files.len(), 6);
        assert!(dir.path().join("unknown_unknown_traj.png").is_file());
    }

    #[test]
    fn names_are_sanitised_and_decimation_keeps_ends() {
        assert_eq!(sanitize("a/b c_d-1"), "a-b-c_d-1");
        let v: Vec<usize> = (0..10_001).collect();
        let d = decimate(&v);
        assert!(d.len() <= MAX_POINTS + 1);
        assert_eq!(d.first(), Some(&0));
        assert_eq!(d.last(), Some(&10_000));
    }
}
