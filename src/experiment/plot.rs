//! The experiment's SVG plot (`--plot`, the API's `plot.svg`).

use std::path::Path;

use super::report::ExperimentReport;
use crate::sim::System;

/// Writes the SVG: (top) actual cost-to-go per iteration against the
/// predicted mean ± 2 std; (bottom) the last rollout's trajectory of
/// `state` (the first angle, else the first position of a known pair)
/// against its predicted mean ± 2 std.
pub fn write_plot(path: &Path, report: &ExperimentReport, state: usize) -> anyhow::Result<()> {
    use plotters::prelude::*;
    let root = SVGBackend::new(path, (900, 900)).into_drawing_area();
    root.fill(&WHITE)?;
    let (top, bottom) = root.split_vertically(450);
    let its = &report.iterations;
    let n = its.len().max(1) as f64;
    let hi = its
        .iter()
        .map(|i| {
            i.actual_cost_to_go
                .max(i.predicted_cost_to_go + 2.0 * i.predicted_cost_to_go_std)
        })
        .chain(std::iter::once(report.random_cost_to_go))
        .fold(1e-9, f64::max)
        * 1.05;
    let lo = its
        .iter()
        .map(|i| {
            (i.predicted_cost_to_go - 2.0 * i.predicted_cost_to_go_std).min(i.actual_cost_to_go)
        })
        .fold(0.0, f64::min);
    let mut chart = ChartBuilder::on(&top)
        .caption(
            format!(
                "{} ({}): cost-to-go per iteration",
                report.system, report.method
            ),
            ("sans-serif", 20),
        )
        .margin(15)
        .x_label_area_size(35)
        .y_label_area_size(50)
        .build_cartesian_2d(0.5..n + 0.5, lo..hi)?;
    chart
        .configure_mesh()
        .x_desc("iteration")
        .y_desc("cost-to-go")
        .draw()?;
    chart
        .draw_series(LineSeries::new(
            [
                (0.5, report.random_cost_to_go),
                (n + 0.5, report.random_cost_to_go),
            ],
            BLACK.mix(0.4),
        ))?
        .label("random rollout")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLACK.mix(0.4)));
    let pred: Vec<(f64, f64)> = its
        .iter()
        .map(|i| (i.iteration as f64, i.predicted_cost_to_go))
        .collect();
    for i in its {
        let x = i.iteration as f64;
        let (m, s) = (i.predicted_cost_to_go, i.predicted_cost_to_go_std);
        chart.draw_series(std::iter::once(PathElement::new(
            [(x, m - 2.0 * s), (x, m + 2.0 * s)],
            BLUE.mix(0.5).stroke_width(2),
        )))?;
    }
    chart
        .draw_series(LineSeries::new(pred.clone(), BLUE))?
        .label("predicted (mean ± 2 std bound)")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLUE));
    chart.draw_series(pred.iter().map(|&p| Circle::new(p, 4, BLUE.filled())))?;
    let act: Vec<(f64, f64)> = its
        .iter()
        .map(|i| (i.iteration as f64, i.actual_cost_to_go))
        .collect();
    chart
        .draw_series(LineSeries::new(act.clone(), RED))?
        .label("actual")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], RED));
    chart.draw_series(act.iter().map(|&p| Cross::new(p, 5, RED.stroke_width(2))))?;
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()?;

    if let Some(last) = its.last() {
        let dt = report.dt;
        let name = report
            .state_names
            .get(state)
            .cloned()
            .unwrap_or_else(|| format!("x[{state}]"));
        let actual: Vec<(f64, f64)> = last
            .actual_states
            .iter()
            .enumerate()
            .filter_map(|(t, x)| x.get(state).map(|v| (t as f64 * dt, *v)))
            .collect();
        let band: Vec<(f64, f64, f64)> = last
            .predicted_state_mean
            .iter()
            .zip(&last.predicted_state_std)
            .enumerate()
            .filter_map(|(t, (m, s))| Some((t as f64 * dt, *m.get(state)?, *s.get(state)?)))
            .collect();
        let ys = actual
            .iter()
            .map(|p| p.1)
            .chain(band.iter().flat_map(|b| [b.1 - 2.0 * b.2, b.1 + 2.0 * b.2]));
        let (ymin, ymax) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), y| {
            (a.min(y), b.max(y))
        });
        let (ymin, ymax) = if ymin.is_finite() && ymax > ymin {
            (ymin - 0.05 * (ymax - ymin), ymax + 0.05 * (ymax - ymin))
        } else {
            (-1.0, 1.0)
        };
        let tmax = band.last().map_or(1.0, |b| b.0).max(dt);
        let mut chart = ChartBuilder::on(&bottom)
            .caption(
                format!(
                    "iteration {}: {name}, rollout vs prediction",
                    last.iteration
                ),
                ("sans-serif", 20),
            )
            .margin(15)
            .x_label_area_size(35)
            .y_label_area_size(50)
            .build_cartesian_2d(0.0..tmax, ymin..ymax)?;
        chart
            .configure_mesh()
            .x_desc("time (s)")
            .y_desc(name.as_str())
            .draw()?;
        let mut poly: Vec<(f64, f64)> = band.iter().map(|b| (b.0, b.1 + 2.0 * b.2)).collect();
        poly.extend(band.iter().rev().map(|b| (b.0, b.1 - 2.0 * b.2)));
        chart
            .draw_series(std::iter::once(Polygon::new(poly, BLUE.mix(0.2))))?
            .label("predicted ± 2 std")
            .legend(|(x, y)| Rectangle::new([(x, y - 5), (x + 20, y + 5)], BLUE.mix(0.2).filled()));
        chart
            .draw_series(LineSeries::new(band.iter().map(|b| (b.0, b.1)), BLUE))?
            .label("predicted mean")
            .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLUE));
        chart
            .draw_series(LineSeries::new(actual, RED))?
            .label("actual")
            .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], RED));
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
    }
    root.present()?;
    Ok(())
}

/// The state whose trajectory the plot shows: the first angle, else the
/// first position of a known pair, else state 0.
pub fn plotted_state(system: &dyn System) -> usize {
    system
        .angle_states()
        .first()
        .copied()
        .or_else(|| system.position_velocity_pairs().first().map(|p| p.0))
        .unwrap_or(0)
}
