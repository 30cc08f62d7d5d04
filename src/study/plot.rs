//! SVG figures of a study (plotters' SVG backend): the paper's Fig. 4 / 5
//! layout, box plots of the actual (top row) and predicted mean (bottom row)
//! cost-to-go per iteration, one column per (method, Σ_κ option); and the
//! fraction of seeds solved per iteration.

use std::path::Path;

use plotters::prelude::*;

use super::stats::BoxStats;

/// One column of the figure.
pub struct Panel {
    pub label: String,
    /// Per iteration (index 0 = iteration 1), the runs' actual cost-to-go.
    pub actual: Vec<Vec<f64>>,
    /// Per iteration, the runs' predicted mean cost-to-go J(ψ).
    pub predicted: Vec<Vec<f64>>,
    /// Per iteration, the fraction of seeds solved.
    pub solved_fraction: Vec<f64>,
}

fn err(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("drawing: {e}")
}

const COLOURS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(140, 86, 75),
];

/// Draws box plots of `per_iteration` on `area` (x: iteration, y: cost-to-go).
fn box_panel(
    area: &DrawingArea<SVGBackend<'_>, plotters::coord::Shift>,
    caption: &str,
    per_iteration: &[Vec<f64>],
    y_max: f64,
    colour: RGBColor,
) -> anyhow::Result<()> {
    let n = per_iteration.len().max(1);
    let mut chart = ChartBuilder::on(area)
        .caption(caption, ("sans-serif", 15))
        .margin(8)
        .x_label_area_size(32)
        .y_label_area_size(44)
        .build_cartesian_2d(0.5f64..(n as f64 + 0.5), 0f64..y_max)
        .map_err(err)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(n.min(20))
        .x_label_formatter(&|x| format!("{x:.0}"))
        .x_desc("iteration")
        .y_desc("cost-to-go")
        .draw()
        .map_err(err)?;
    let half = 0.3;
    for (k, values) in per_iteration.iter().enumerate() {
        let Some(b) = BoxStats::of(values) else {
            continue;
        };
        let x = (k + 1) as f64;
        let clip = |y: f64| y.clamp(0.0, y_max);
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(x - half, clip(b.q1)), (x + half, clip(b.q3))],
                colour.mix(0.25).filled(),
            )))
            .map_err(err)?;
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(x - half, clip(b.q1)), (x + half, clip(b.q3))],
                colour.stroke_width(1),
            )))
            .map_err(err)?;
        let lines = [
            // median
            vec![(x - half, clip(b.median)), (x + half, clip(b.median))],
            // whiskers and their caps
            vec![(x, clip(b.q3)), (x, clip(b.whisker_high))],
            vec![(x, clip(b.q1)), (x, clip(b.whisker_low))],
            vec![
                (x - half / 2.0, clip(b.whisker_high)),
                (x + half / 2.0, clip(b.whisker_high)),
            ],
            vec![
                (x - half / 2.0, clip(b.whisker_low)),
                (x + half / 2.0, clip(b.whisker_low)),
            ],
        ];
        for (j, l) in lines.into_iter().enumerate() {
            let style = if j == 0 {
                BLACK.stroke_width(2)
            } else {
                colour.stroke_width(1)
            };
            chart
                .draw_series(std::iter::once(PathElement::new(l, style)))
                .map_err(err)?;
        }
        chart
            .draw_series(
                b.outliers
                    .iter()
                    .map(|&y| Circle::new((x, clip(y)), 3, colour.stroke_width(1))),
            )
            .map_err(err)?;
    }
    Ok(())
}

/// Fig. 4 / 5: a 2 × G grid of box-plot panels (module documentation).
pub fn cost_to_go_figure(
    path: &Path,
    title: &str,
    panels: &[Panel],
    y_max: f64,
) -> anyhow::Result<()> {
    let g = panels.len().max(1);
    // The largest value drawn, so that nothing is clipped unless it exceeds
    // the horizon (the largest possible cost-to-go).
    let data_max = panels
        .iter()
        .flat_map(|p| p.actual.iter().chain(&p.predicted))
        .flatten()
        .copied()
        .filter(|v| v.is_finite())
        .fold(0.0, f64::max);
    let y_max = if y_max > 0.0 {
        y_max
    } else {
        data_max.max(1.0)
    } * 1.02;
    let root = SVGBackend::new(path, (320 * g as u32 + 20, 700)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let root = root.titled(title, ("sans-serif", 18)).map_err(err)?;
    let cells = root.split_evenly((2, g));
    for (j, p) in panels.iter().enumerate() {
        let colour = COLOURS[j % COLOURS.len()];
        box_panel(
            &cells[j],
            &format!("{}: actual", p.label),
            &p.actual,
            y_max,
            colour,
        )?;
        box_panel(
            &cells[g + j],
            &format!("{}: predicted mean", p.label),
            &p.predicted,
            y_max,
            colour,
        )?;
    }
    root.present().map_err(err)?;
    Ok(())
}

/// The fraction of seeds solved per iteration, one line per panel.
pub fn solved_figure(path: &Path, title: &str, panels: &[Panel]) -> anyhow::Result<()> {
    let n = panels
        .iter()
        .map(|p| p.solved_fraction.len())
        .max()
        .unwrap_or(1)
        .max(1);
    let root = SVGBackend::new(path, (640, 420)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(format!("{title}: fraction solved"), ("sans-serif", 16))
        .margin(10)
        .x_label_area_size(32)
        .y_label_area_size(44)
        .build_cartesian_2d(0.5f64..(n as f64 + 0.5), 0f64..1.05)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_labels(n.min(20))
        .x_label_formatter(&|x| format!("{x:.0}"))
        .x_desc("iteration")
        .y_desc("fraction of seeds solved")
        .draw()
        .map_err(err)?;
    for (j, p) in panels.iter().enumerate() {
        let colour = COLOURS[j % COLOURS.len()];
        let pts: Vec<(f64, f64)> = p
            .solved_fraction
            .iter()
            .enumerate()
            .map(|(k, &f)| ((k + 1) as f64, f))
            .collect();
        chart
            .draw_series(LineSeries::new(pts.clone(), colour.stroke_width(2)))
            .map_err(err)?
            .label(p.label.clone())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 16, y)], colour.stroke_width(2))
            });
        chart
            .draw_series(pts.into_iter().map(|q| Circle::new(q, 3, colour.filled())))
            .map_err(err)?;
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .position(SeriesLabelPosition::UpperLeft)
        .draw()
        .map_err(err)?;
    root.present().map_err(err)?;
    Ok(())
}
