//! PNG figures of a study, drawn with `plotters`:
//!
//! * [`learning_curves`] — the four panels of the thesis's Fig 6.3/6.5: total reward, success
//!   rate, obstacle cost and action cost over episodes, each a moving average of 10, mean over
//!   seeds with a 95 % confidence band, one colour per method;
//! * [`exploration`] — Fig 6.1/6.2/6.4: a few episodes before and after training (executed points
//!   coloured before / after `t_s`), the null trajectory, the sampled goals, `μ_g` with its 1σ/2σ
//!   ellipses, the walls, the obstacle (and its cost radius) and the restricted zone's boundary.
//!
//! Text needs a TrueType font: DejaVu Sans from Debian's `fonts-dejavu-core` (installed by
//! `scripts/setup.sh`), or the file named by `KGRL_PLOT_FONT`.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::OnceLock;

use anyhow::{anyhow, Context};
use plotters::prelude::*;

use crate::stats::{band, moving_average};
use kgrl_log::records::{EpisodeRow, Scene, Trajectories};

const FONT_PATHS: [&str; 2] =
    ["/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf", "/usr/share/fonts/dejavu/DejaVuSans.ttf"];

/// Registers the plot font once (a clear error when none is installed).
fn ensure_font() -> anyhow::Result<()> {
    static FONT: OnceLock<Result<(), String>> = OnceLock::new();
    FONT.get_or_init(|| {
        let candidates: Vec<String> = std::env::var("KGRL_PLOT_FONT")
            .ok()
            .into_iter()
            .chain(FONT_PATHS.iter().map(|s| s.to_string()))
            .collect();
        for path in &candidates {
            if let Ok(bytes) = std::fs::read(path) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                return plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
                    .map_err(|_| format!("{path} is not a usable TrueType font"));
            }
        }
        Err(format!(
            "no plot font found (tried {}); install Debian's fonts-dejavu-core (scripts/setup.sh does) or set KGRL_PLOT_FONT",
            candidates.join(", ")
        ))
    })
    .clone()
    .map_err(|e| anyhow!(e))
}

/// Method colours, in the order methods are listed.
pub const PALETTE: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

type Curves = BTreeMap<String, Vec<Vec<f64>>>;

/// Per method (display name) the runs' episode rows (one `Vec` per seed), in legend order.
pub type StudyRows = Vec<(String, Vec<Vec<EpisodeRow>>)>;

/// One panel of a learning-curve figure: title, the value per episode, a fixed y range.
pub type CurvePanel = (&'static str, fn(&EpisodeRow) -> f64, Option<(f64, f64)>);

/// The four-panel learning-curve figure of the 2-D simulation.
pub fn learning_curves(study: &StudyRows, path: &Path) -> anyhow::Result<()> {
    let panels: [CurvePanel; 4] = [
        ("total reward", |r| r.episode_return, None),
        ("success rate", |r| r.success as u8 as f64, Some((0.0, 1.0))),
        ("obstacle cost", |r| r.obstacle_cost, None),
        ("action cost", |r| r.action_cost, None),
    ];
    curve_figure(study, path, &panels, (2, 2))
}

/// The insertion's learning curves (thesis Fig 6.15/6.16): total reward, success rate, force
/// cost and action cost.
pub fn insertion_curves(study: &StudyRows, path: &Path) -> anyhow::Result<()> {
    let panels: [CurvePanel; 4] = [
        ("total reward", |r| r.episode_return, None),
        ("success rate", |r| r.success as u8 as f64, Some((0.0, 1.0))),
        ("force cost", |r| r.force_cost, None),
        ("action cost", |r| r.action_cost, None),
    ];
    curve_figure(study, path, &panels, (2, 2))
}

/// Panels of moving averages (10 episodes) over episodes, mean over seeds with a 95 % band, one
/// colour per method, on a `grid` of (rows, columns).
pub fn curve_figure(
    study: &StudyRows,
    path: &Path,
    panels: &[CurvePanel],
    grid: (usize, usize),
) -> anyhow::Result<()> {
    ensure_font()?;
    let root = BitMapBackend::new(path, (800 * grid.1 as u32, 550 * grid.0 as u32)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
    let areas = root.split_evenly(grid);
    for ((title, metric, range), area) in panels.iter().zip(areas.iter()) {
        let mut curves: Curves = BTreeMap::new();
        for (method, runs) in study {
            let c: Vec<Vec<f64>> = runs
                .iter()
                .map(|rows| moving_average(&rows.iter().map(metric).collect::<Vec<_>>(), 10))
                .collect();
            curves.insert(method.clone(), c);
        }
        draw_panel(area, title, *range, study, &curves)
            .with_context(|| format!("drawing the {title} panel"))?;
    }
    root.present().map_err(|e| anyhow!("writing {}: {e}", path.display()))?;
    Ok(())
}

/// One method's curve of [`success_vs_error`]: legend name and points `(error mm, mean, 95 %
/// half-width)`.
pub type ErrorSeries = (String, Vec<(f64, f64, f64)>);

/// Success against the estimate's error, one curve per method.
pub fn success_vs_error(series: &[ErrorSeries], title: &str, path: &Path) -> anyhow::Result<()> {
    ensure_font()?;
    let root = BitMapBackend::new(path, (1000, 650)).into_drawing_area();
    de(root.fill(&WHITE))?;
    let xmax = series.iter().flat_map(|(_, p)| p.iter().map(|q| q.0)).fold(0.0f64, f64::max).max(0.5);
    let mut chart = de(ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 26))
        .margin(16)
        .x_label_area_size(46)
        .y_label_area_size(70)
        .build_cartesian_2d(-0.1..xmax + 0.1, -0.05f64..1.05))?;
    de(chart
        .configure_mesh()
        .x_desc("|estimate error| along the uncertain axis (mm)")
        .y_desc("success rate")
        .label_style(("sans-serif", 16))
        .draw())?;
    for (i, (name, pts)) in series.iter().enumerate() {
        let color = PALETTE[i % PALETTE.len()];
        let upper = pts.iter().map(|&(x, m, h)| (x, (m + h).min(1.05)));
        let lower = pts.iter().rev().map(|&(x, m, h)| (x, (m - h).max(-0.05)));
        let poly: Vec<(f64, f64)> = upper.chain(lower).filter(|p| p.1.is_finite()).collect();
        de(chart.draw_series(std::iter::once(Polygon::new(poly, color.mix(0.18)))))?;
        de(chart.draw_series(LineSeries::new(pts.iter().map(|&(x, m, _)| (x, m)), color.stroke_width(2))))?
            .label(name.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], color.stroke_width(3)));
        de(chart.draw_series(pts.iter().map(|&(x, m, _)| Circle::new((x, m), 5, color.filled()))))?;
    }
    de(chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerLeft)
        .label_font(("sans-serif", 18))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw())?;
    de(root.present()).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// plotters' errors as anyhow errors.
fn de<T, E: std::fmt::Display>(r: Result<T, E>) -> anyhow::Result<T> {
    r.map_err(|e| anyhow!("{e}"))
}

fn draw_panel(
    area: &Area<'_>,
    title: &str,
    range: Option<(f64, f64)>,
    study: &StudyRows,
    curves: &Curves,
) -> anyhow::Result<()> {
    let bands: Vec<(usize, Vec<(f64, f64)>)> =
        study.iter().enumerate().map(|(i, (m, _))| (i, band(&curves[m]))).collect();
    let len = bands.iter().map(|(_, b)| b.len()).max().unwrap_or(1).max(2);
    // The y range follows the means (bands are clipped to it): with few seeds the t-based band
    // is very wide and would flatten every curve.
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for (_, b) in &bands {
        for &(m, _) in b {
            if m.is_finite() {
                lo = lo.min(m);
                hi = hi.max(m);
            }
        }
    }
    let widen = 0.25 * (hi - lo).max(1e-3);
    (lo, hi) = (lo - widen, hi + widen);
    if !lo.is_finite() || !hi.is_finite() {
        (lo, hi) = (0.0, 1.0);
    }
    if let Some(r) = range {
        (lo, hi) = r;
    }
    let pad = 0.05 * (hi - lo);
    let mut chart = ChartBuilder::on(area)
        .caption(format!("{title} (MA 10, mean ± 95 % CI)"), ("sans-serif", 26))
        .margin(14)
        .x_label_area_size(42)
        .y_label_area_size(70)
        .build_cartesian_2d(0f64..(len - 1) as f64, (lo - pad)..(hi + pad))
        .map_err(|e| anyhow!("{e}"))?;
    chart
        .configure_mesh()
        .x_desc("episode")
        .y_desc(title)
        .label_style(("sans-serif", 16))
        .draw()
        .map_err(|e| anyhow!("{e}"))?;
    for (i, b) in &bands {
        let color = PALETTE[i % PALETTE.len()];
        let upper = b.iter().enumerate().map(|(x, &(m, h))| (x as f64, m + h));
        let lower = b.iter().enumerate().rev().map(|(x, &(m, h))| (x as f64, m - h));
        let poly: Vec<(f64, f64)> = upper.chain(lower).filter(|p| p.1.is_finite()).collect();
        chart
            .draw_series(std::iter::once(Polygon::new(poly, color.mix(0.18))))
            .map_err(|e| anyhow!("{e}"))?;
        let (name, _) = &study[*i];
        chart
            .draw_series(LineSeries::new(
                b.iter().enumerate().map(|(x, &(m, _))| (x as f64, m)),
                color.stroke_width(2),
            ))
            .map_err(|e| anyhow!("{e}"))?
            .label(name.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], color.stroke_width(3)));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .label_font(("sans-serif", 18))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(|e| anyhow!("{e}"))?;
    Ok(())
}

/// Episodes of one panel of the exploration figure.
pub struct ExplorationPanel<'a> {
    pub title: String,
    pub episodes: Vec<u64>,
    pub trajectories: &'a Trajectories,
    pub rows: &'a [EpisodeRow],
}

/// The exploration figure: one panel per entry of `panels` side by side.
pub fn exploration(
    scene: &Scene,
    null: &[[f64; 2]],
    t_s: usize,
    panels: &[ExplorationPanel<'_>],
    title: &str,
    path: &Path,
) -> anyhow::Result<()> {
    ensure_font()?;
    let width = 820 * panels.len().max(1) as u32;
    let root = BitMapBackend::new(path, (width, 860)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
    let root = root.titled(title, ("sans-serif", 28)).map_err(|e| anyhow!("{e}"))?;
    let areas = root.split_evenly((1, panels.len().max(1)));
    for (panel, area) in panels.iter().zip(areas.iter()) {
        draw_scene(area, scene, null, t_s, panel).with_context(|| format!("drawing `{}`", panel.title))?;
    }
    root.present().map_err(|e| anyhow!("writing {}: {e}", path.display()))?;
    Ok(())
}

fn ellipse(mu: [f64; 2], cov: [f64; 4], k: f64) -> Vec<(f64, f64)> {
    // Principal axes of the symmetric 2×2 covariance.
    let (a, b, d) = (cov[0], 0.5 * (cov[1] + cov[2]), cov[3]);
    let tr = 0.5 * (a + d);
    let disc = (0.25 * (a - d).powi(2) + b * b).sqrt();
    let (l1, l2) = ((tr + disc).max(0.0), (tr - disc).max(0.0));
    let theta = 0.5 * (2.0 * b).atan2(a - d);
    (0..=96)
        .map(|i| {
            let t = i as f64 / 96.0 * std::f64::consts::TAU;
            let (u, v) = (k * l1.sqrt() * t.cos(), k * l2.sqrt() * t.sin());
            (mu[0] + u * theta.cos() - v * theta.sin(), mu[1] + u * theta.sin() + v * theta.cos())
        })
        .collect()
}

fn draw_scene(
    area: &Area<'_>,
    scene: &Scene,
    null: &[[f64; 2]],
    t_s: usize,
    panel: &ExplorationPanel<'_>,
) -> anyhow::Result<()> {
    // Extent: scene, null trajectory and executed points, square-ish.
    let mut xs: Vec<f64> = null.iter().map(|p| p[0]).collect();
    let mut ys: Vec<f64> = null.iter().map(|p| p[1]).collect();
    for ep in &panel.episodes {
        for (_, p, _) in panel.trajectories.points.get(ep).into_iter().flatten() {
            xs.push(p[0]);
            ys.push(p[1]);
        }
    }
    xs.extend([scene.obstacle[0], scene.mu_g[0]]);
    ys.extend([scene.obstacle[1], scene.mu_g[1], scene.walls.first().map_or(0.25, |w| w.a[1])]);
    let (x0, x1) = (
        xs.iter().cloned().fold(f64::INFINITY, f64::min),
        xs.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
    );
    let (y0, y1) = (
        ys.iter().cloned().fold(f64::INFINITY, f64::min),
        ys.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
    );
    let span = (x1 - x0).max(y1 - y0) * 0.55 + 0.05;
    let (cx, cy) = (0.5 * (x0 + x1), 0.5 * (y0 + y1));
    let (xr, yr) = ((cx - span)..(cx + span), (cy - span)..(cy + span));
    let mut chart = de(ChartBuilder::on(area)
        .caption(&panel.title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(56)
        .build_cartesian_2d(xr.clone(), yr.clone()))?;
    de(chart.configure_mesh().x_desc("x [m]").y_desc("y [m]").label_style(("sans-serif", 15)).draw())?;

    // Restricted zone gᵀp < c. It binds on steps first..=last only, which the path spends above
    // the walls, so it is shaded above the walls' height; its boundary line is drawn across.
    let z = &scene.zone;
    let wall_y = scene.walls.iter().map(|w| w.a[1].max(w.b[1])).fold(f64::NEG_INFINITY, f64::max);
    if z.g[1].abs() > 1e-12 {
        let line: Vec<(f64, f64)> =
            [xr.start, xr.end].iter().map(|&x| (x, (z.c - z.g[0] * x) / z.g[1])).collect();
        let floor = if wall_y.is_finite() { wall_y } else { yr.start };
        // The half-plane below the line, clipped to y ≥ floor: sample the line and close along floor.
        let mut zone: Vec<(f64, f64)> = (0..=64)
            .map(|i| xr.start + (xr.end - xr.start) * i as f64 / 64.0)
            .map(|x| (x, ((z.c - z.g[0] * x) / z.g[1]).max(floor)))
            .collect();
        zone.push((xr.end, floor));
        zone.push((xr.start, floor));
        de(chart.draw_series(std::iter::once(Polygon::new(zone, RGBColor(160, 160, 160).mix(0.25)))))?
            .label(format!("restricted zone (steps {}–{})", z.first, z.last))
            .legend(|(x, y)| {
                Rectangle::new([(x, y - 6), (x + 20, y + 6)], RGBColor(160, 160, 160).mix(0.4).filled())
            });
        de(chart.draw_series(LineSeries::new(line, RGBColor(120, 120, 120).stroke_width(1))))?;
    }
    for w in &scene.walls {
        de(chart
            .draw_series(LineSeries::new(vec![(w.a[0], w.a[1]), (w.b[0], w.b[1])], BLACK.stroke_width(4))))?;
    }
    let obstacle_ring = ellipse(
        scene.obstacle,
        [scene.obstacle_cost_radius.powi(2), 0.0, 0.0, scene.obstacle_cost_radius.powi(2)],
        1.0,
    );
    de(chart.draw_series(std::iter::once(Polygon::new(obstacle_ring, RGBColor(128, 0, 0).mix(0.25)))))?;
    de(chart.draw_series(std::iter::once(Circle::new(
        (scene.obstacle[0], scene.obstacle[1]),
        6,
        RGBColor(128, 0, 0).filled(),
    ))))?
    .label("obstacle (cost radius)")
    .legend(|(x, y)| Circle::new((x + 10, y), 5, RGBColor(128, 0, 0).filled()));

    // Executed points, coloured before / after t_s.
    let (before, after) = (RGBColor(31, 119, 180), RGBColor(255, 127, 14));
    for (k, ep) in panel.episodes.iter().enumerate() {
        let Some(pts) = panel.trajectories.points.get(ep) else { continue };
        let pre = pts
            .iter()
            .filter(|p| (p.0 as usize) <= t_s)
            .map(|p| Circle::new((p.1[0], p.1[1]), 2, before.mix(0.6).filled()));
        let s = de(chart.draw_series(pre))?;
        if k == 0 {
            s.label(format!("executed, step ≤ t_s = {t_s}"))
                .legend(move |(x, y)| Circle::new((x + 10, y), 4, before.filled()));
        }
        let post = pts
            .iter()
            .filter(|p| (p.0 as usize) > t_s)
            .map(|p| Circle::new((p.1[0], p.1[1]), 2, after.mix(0.6).filled()));
        let s = de(chart.draw_series(post))?;
        if k == 0 {
            s.label("executed, step > t_s").legend(move |(x, y)| Circle::new((x + 10, y), 4, after.filled()));
        }
    }
    if !null.is_empty() {
        de(chart.draw_series(LineSeries::new(null.iter().map(|p| (p[0], p[1])), BLACK.stroke_width(2))))?
            .label("null trajectory (ζ ≡ 0)")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], BLACK.stroke_width(2)));
    }
    // Goal distribution and the sampled goals of these episodes.
    let green = RGBColor(0, 140, 70);
    for (k, style) in [(1.0, green.stroke_width(2)), (2.0, green.mix(0.6).stroke_width(1))] {
        de(chart.draw_series(LineSeries::new(ellipse(scene.mu_g, scene.sigma_g, k), style)))?;
    }
    de(chart.draw_series(std::iter::once(Cross::new(
        (scene.mu_g[0], scene.mu_g[1]),
        8,
        green.stroke_width(3),
    ))))?
    .label("μ_g, 1σ / 2σ of Σ_g")
    .legend(move |(x, y)| Cross::new((x + 10, y), 5, green.stroke_width(2)));
    let goals: Vec<(f64, f64)> = panel
        .rows
        .iter()
        .filter(|r| panel.episodes.contains(&r.episode))
        .map(|r| (r.goal_x, r.goal_y))
        .collect();
    de(chart.draw_series(goals.iter().map(|&g| TriangleMarker::new(g, 7, RGBColor(148, 0, 211).filled()))))?
        .label("sampled goals")
        .legend(|(x, y)| TriangleMarker::new((x + 10, y), 5, RGBColor(148, 0, 211).filled()));
    de(chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .label_font(("sans-serif", 15))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ellipse_of_a_diagonal_covariance_has_its_axes() {
        let pts = ellipse([1.0, 2.0], [4.0, 0.0, 0.0, 1.0], 1.0);
        let max_x = pts.iter().map(|p| (p.0 - 1.0).abs()).fold(0.0, f64::max);
        let max_y = pts.iter().map(|p| (p.1 - 2.0).abs()).fold(0.0, f64::max);
        assert!((max_x - 2.0).abs() < 1e-9 && (max_y - 1.0).abs() < 2e-3, "{max_x} {max_y}");
    }
}
