//! The paper's two figures, redrawn from a run: `errors.svg` — the sup-norms of the estimation
//! and tracking errors against time on a log scale (paper Fig. 4) — and `tracking.svg` —
//! snapshots of the desired (dotted black) and actual (blue) arm in the yz-plane (paper Fig. 3).

use plotters::prelude::*;
use rodloop_controller::tracking::SupErrors;
use rodloop_controller::trajectory::ArcTrajectory;
use rodloop_shared::cosserat::{RodModel, RodState};
use std::path::Path;

/// The lowest a log axis goes (a log axis has no zero; values below its floor are drawn at it).
const LOWEST: f64 = 1e-15;

/// The highest a log axis goes: a diverged run's errors beyond it are drawn at it. With the
/// floor at most nine decades below the top, an axis has at most ten decades whatever the
/// values (the axis's key points are one allocation per decade).
const HIGHEST: f64 = 1e300;

/// The largest |coordinate| the arm's snapshots are drawn at, m (a diverged arm's nodes beyond
/// it are drawn at it; a non-finite node is left out).
const FARTHEST: f64 = 1e9;

/// Time series of the errors, kept at most [`Series::POINTS`] samples (evenly decimated).
pub struct Series {
    t: Vec<f64>,
    tracking: Vec<[f64; 4]>,
    estimation: Vec<[f64; 4]>,
    every: usize,
    seen: usize,
}

impl Series {
    const POINTS: usize = 2_000;

    pub fn with_capacity(samples: usize) -> Series {
        let every = samples.div_ceil(Self::POINTS).max(1);
        let keep = samples / every + 2;
        Series {
            t: Vec::with_capacity(keep),
            tracking: Vec::with_capacity(keep),
            estimation: Vec::with_capacity(keep),
            every,
            seen: 0,
        }
    }

    pub fn push(&mut self, t: f64, tracking: &SupErrors, estimation: &SupErrors) {
        if self.seen.is_multiple_of(self.every) {
            self.t.push(t);
            self.tracking
                .push([tracking.p, tracking.r, tracking.v, tracking.w]);
            self.estimation
                .push([estimation.p, estimation.r, estimation.v, estimation.w]);
        }
        self.seen += 1;
    }
}

/// The desired and actual arm at one time, in the yz-plane.
pub struct Snapshot {
    pub t: f64,
    actual: Vec<(f64, f64)>,
    desired: Vec<(f64, f64)>,
}

impl Snapshot {
    pub fn take(t: f64, x: &RodState, tr: &ArcTrajectory, model: &RodModel) -> Snapshot {
        let actual = (0..x.nodes())
            .filter_map(|i| drawn(x.position(i).y, x.position(i).z))
            .collect();
        let samples = 60;
        let desired = (0..=samples)
            .filter_map(|k| {
                let p = tr.at(model.grid.length * k as f64 / samples as f64, t).p;
                drawn(p.y, p.z)
            })
            .collect();
        Snapshot { t, actual, desired }
    }
}

/// A point of a snapshot as it is drawn: none when not finite, else within [`FARTHEST`].
fn drawn(y: f64, z: f64) -> Option<(f64, f64)> {
    (y.is_finite() && z.is_finite())
        .then(|| (y.clamp(-FARTHEST, FARTHEST), z.clamp(-FARTHEST, FARTHEST)))
}

fn err<E: std::fmt::Display>(e: E) -> String {
    e.to_string()
}

const NAMES: [&str; 4] = ["p", "R", "v", "ω"];
const COLORS: [RGBColor; 5] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    // `bench loop --realtime`'s fifth curve: a colour of its own, not the first's again
    RGBColor(255, 127, 14),
];

/// A figure of a stopped run carries how it ended across its top, in red (long reasons cut).
fn stopped_title<DB: DrawingBackend>(
    root: DrawingArea<DB, plotters::coord::Shift>,
    stopped: Option<&str>,
    size: u32,
) -> Result<DrawingArea<DB, plotters::coord::Shift>, String> {
    let Some(note) = stopped else {
        return Ok(root);
    };
    let mut line: String = note.chars().take(110).collect();
    if line.len() < note.len() {
        line.push('…');
    }
    root.titled(&line, ("sans-serif", size).into_font().color(&RED))
        .map_err(err)
}

/// errors.svg: estimation errors (top) and tracking errors (bottom), sup-norms over s.
/// `stopped`: how a run that did not complete ended, written across the top.
pub fn errors_svg(
    path: &Path,
    s: &Series,
    tracking: bool,
    estimation: bool,
    stopped: Option<&str>,
) -> Result<(), String> {
    let root = SVGBackend::new(path, (900, 700)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let root = stopped_title(root, stopped, 16)?;
    let panels = root.split_evenly((2, 1));
    let t_end = s.t.last().copied().unwrap_or(1.0).max(1e-9);
    let parts: [(&str, &Vec<[f64; 4]>, bool, &str); 2] = [
        (
            "Estimation errors  sup_s |ε|",
            &s.estimation,
            estimation,
            "ε",
        ),
        ("Tracking errors  sup_s |e|", &s.tracking, tracking, "e"),
    ];
    for (panel, (title, data, enabled, sym)) in panels.iter().zip(parts) {
        // the finite values only: a diverged run's NaN and infinities are left out of the
        // axis and of the curves
        let values = || {
            data.iter()
                .flat_map(|v| v.iter().copied())
                .filter(|v| v.is_finite())
        };
        let top = values().fold(LOWEST * 10.0, f64::max).min(HIGHEST) * 3.0;
        // the decade below the smallest positive value, so every curve is seen
        let smallest = values().filter(|&v| v > 0.0).fold(top / 10.0, f64::min);
        // (at most nine decades below the top: a velocity error that starts at 1e-17 is zero)
        let floor = 10f64
            .powf(smallest.log10().floor())
            .clamp((top * 1e-9).max(LOWEST), top / 10.0);
        let mut chart = ChartBuilder::on(panel)
            .caption(
                if enabled {
                    title.to_string()
                } else {
                    format!("{title} (role off)")
                },
                ("sans-serif", 20),
            )
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..t_end, (floor..top).log_scale())
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("t [s]")
            .y_desc("sup-norm")
            .y_label_formatter(&|v| format!("{v:.0e}"))
            .draw()
            .map_err(err)?;
        if !enabled {
            continue;
        }
        for k in 0..4 {
            let color = COLORS[k];
            chart
                .draw_series(LineSeries::new(
                    s.t.iter()
                        .zip(data.iter())
                        .filter(|(_, v)| v[k].is_finite())
                        .map(|(&t, v)| (t, v[k].clamp(floor, top))),
                    color.stroke_width(2),
                ))
                .map_err(err)?
                .label(format!("{sym}_{}", NAMES[k]))
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(err)?;
    }
    root.present().map_err(err)
}

/// tracking.svg: one panel per snapshot, desired arm dotted black, actual arm blue.
/// `stopped`: how a run that did not complete ended (its last panel is the arm then).
pub fn tracking_svg(
    path: &Path,
    snapshots: &[Snapshot],
    stopped: Option<&str>,
) -> Result<(), String> {
    let count = snapshots.len().max(1);
    let height = if stopped.is_some() { 350 } else { 320 };
    let root = SVGBackend::new(path, ((230 * count as u32).max(700), height)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let root = stopped_title(root, stopped, 14)?;
    // one common frame for every panel so the motion reads across them
    let (mut y0, mut y1, mut z0, mut z1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for s in snapshots {
        for &(y, z) in s.actual.iter().chain(s.desired.iter()) {
            y0 = y0.min(y);
            y1 = y1.max(y);
            z0 = z0.min(z);
            z1 = z1.max(z);
        }
    }
    if y0 > y1 || z0 > z1 {
        // no finite point at all: a frame of its own
        (y0, y1, z0, z1) = (-1.0, 1.0, -1.0, 1.0);
    }
    let pad = 0.05 * (y1 - y0).max(z1 - z0).max(1e-3);
    let panels = root.split_evenly((1, count));
    for (panel, s) in panels.iter().zip(snapshots) {
        let mut chart = ChartBuilder::on(panel)
            .caption(format!("t = {:.2} s", s.t), ("sans-serif", 18))
            .margin(8)
            .x_label_area_size(30)
            .y_label_area_size(40)
            .build_cartesian_2d((y0 - pad)..(y1 + pad), (z0 - pad)..(z1 + pad))
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("y [m]")
            .y_desc("z [m]")
            .x_labels(4)
            .y_labels(5)
            .draw()
            .map_err(err)?;
        chart
            .draw_series(
                s.desired
                    .iter()
                    .step_by(2)
                    .map(|&(y, z)| Circle::new((y, z), 1, BLACK.filled())),
            )
            .map_err(err)?;
        chart
            .draw_series(LineSeries::new(
                s.actual.iter().copied(),
                BLUE.stroke_width(2),
            ))
            .map_err(err)?;
    }
    root.present().map_err(err)
}

/// A percentile plot of latency distributions (as HdrHistogram's plotter draws them): x the
/// percentile on a 1/(1 − q) log axis (50 %, 90 %, 99 %, 99.9 %, …), y the latency in µs, log.
/// Each entry: label, histogram (ns), and a scale on its values (0.5: a round trip's one hop).
pub fn latency_svg(
    path: &Path,
    series: &[(&str, &hdrhistogram::Histogram<u64>, f64)],
) -> Result<(), String> {
    let root = SVGBackend::new(path, (900, 560)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let curves: Vec<Vec<(f64, f64)>> = series
        .iter()
        .map(|(_, h, scale)| {
            h.iter_quantiles(2)
                .map(|v| {
                    let q = v.quantile_iterated_to().min(1.0 - 1e-6);
                    (
                        1.0 / (1.0 - q),
                        (v.value_iterated_to() as f64 / 1e3 * scale).max(0.01),
                    )
                })
                .collect()
        })
        .collect();
    let x_max = curves.iter().flatten().map(|p| p.0).fold(10.0, f64::max);
    let y_max = curves.iter().flatten().map(|p| p.1).fold(1.0, f64::max) * 2.0;
    let y_min = curves.iter().flatten().map(|p| p.1).fold(y_max, f64::min) / 2.0;
    let mut chart = ChartBuilder::on(&root)
        .caption("Latency by percentile", ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d((1.0..x_max).log_scale(), (y_min..y_max).log_scale())
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("percentile")
        .y_desc("latency [µs]")
        .x_label_formatter(&|x| format!("{:.4}%", 100.0 * (1.0 - 1.0 / x)))
        .y_label_formatter(&|v| format!("{v:.3}"))
        .draw()
        .map_err(err)?;
    for (k, ((label, _, _), curve)) in series.iter().zip(&curves).enumerate() {
        let color = COLORS[k % COLORS.len()];
        chart
            .draw_series(LineSeries::new(
                curve.iter().copied(),
                color.stroke_width(2),
            ))
            .map_err(err)?
            .label(label.to_string())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(err)?;
    root.present().map_err(err)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn errors(x: f64) -> SupErrors {
        SupErrors {
            p: x,
            r: x,
            v: x,
            w: x,
        }
    }

    /// A diverged run's errors — huge, infinite, NaN, and tiny beside them — draw an axis of a
    /// few decades and curves of the finite values only: the figure is written at once, small,
    /// with no non-finite coordinate (an axis over the raw range would have a key point per
    /// decade of 1e-300 to inf).
    #[test]
    fn a_diverged_runs_errors_draw_a_bounded_figure() {
        let values = [
            1e-300,
            1e-3,
            1.0,
            1e150,
            1e300,
            f64::MAX,
            f64::INFINITY,
            f64::NAN,
        ];
        let mut s = Series::with_capacity(values.len() * 10);
        for (k, x) in values.iter().cycle().take(values.len() * 10).enumerate() {
            s.push(k as f64 * 1e-3, &errors(*x), &errors(-*x));
        }
        let path = std::env::temp_dir().join(format!("rodloop-fig-{}.svg", std::process::id()));
        let start = std::time::Instant::now();
        errors_svg(
            &path,
            &s,
            true,
            true,
            Some("stopped: the plant's state is non-finite"),
        )
        .expect("drawn");
        assert!(start.elapsed().as_secs() < 10, "{:?}", start.elapsed());
        let svg = std::fs::read_to_string(&path).expect("written");
        let _ = std::fs::remove_file(&path);
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        assert!(svg.len() < 1_000_000, "{} bytes", svg.len());
        assert!(
            !svg.contains("NaN") && !svg.contains("inf"),
            "a non-finite coordinate"
        );
    }

    /// A diverged arm's snapshot — a node at 1e300 m, one infinite, one NaN — is drawn within
    /// bounds, its non-finite nodes left out.
    #[test]
    fn a_diverged_arm_draws_a_bounded_snapshot() {
        let far = Snapshot {
            t: 0.1,
            actual: [
                (0.0, 0.0),
                (1e300, -1e300),
                (f64::INFINITY, 0.0),
                (f64::NAN, 1.0),
            ]
            .into_iter()
            .filter_map(|(y, z)| drawn(y, z))
            .collect(),
            desired: vec![(0.0, 0.5)],
        };
        assert_eq!(far.actual.len(), 2);
        let path = std::env::temp_dir().join(format!("rodloop-arm-{}.svg", std::process::id()));
        tracking_svg(&path, &[far], Some("stopped")).expect("drawn");
        let svg = std::fs::read_to_string(&path).expect("written");
        let _ = std::fs::remove_file(&path);
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        assert!(!svg.contains("NaN") && !svg.contains("inf"));
        assert!(svg.len() < 1_000_000);
    }
}
