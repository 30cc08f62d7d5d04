//! Line charts as inline SVG, built with maud (so series names and labels
//! are escaped like any other text): lines, optional points, and bands
//! (e.g. a prediction's mean ± 2 sd) on linear axes with "nice" ticks.
//! The browser draws the text with its own fonts, so nothing here needs a
//! font file.

use maud::{Markup, html};

/// Colours of the series, in order (colour-blind safe: Okabe–Ito).
const PALETTE: [&str; 8] = [
    "#0072b2", "#d55e00", "#009e73", "#cc79a7", "#e69f00", "#56b4e9", "#000000", "#f0e442",
];

/// One series: a line through `points`, optionally a band around it.
#[derive(Debug, Clone, Default)]
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
    /// (x, lower, upper) of a shaded band.
    pub band: Vec<(f64, f64, f64)>,
    pub dashed: bool,
    /// Mark each point with a dot.
    pub dots: bool,
    /// The palette index (series of one quantity share a colour).
    pub colour: usize,
}

impl Series {
    pub fn line(name: impl Into<String>, colour: usize, points: Vec<(f64, f64)>) -> Self {
        Self {
            name: name.into(),
            points,
            colour,
            ..Default::default()
        }
    }

    /// A mean line with its band mean ± k·sd.
    pub fn band(
        name: impl Into<String>,
        colour: usize,
        x: &[f64],
        mean: &[f64],
        sd: &[f64],
        k: f64,
    ) -> Self {
        let points = x.iter().zip(mean).map(|(&x, &m)| (x, m)).collect();
        let band = x
            .iter()
            .zip(mean.iter().zip(sd))
            .map(|(&x, (&m, &s))| (x, m - k * s, m + k * s))
            .collect();
        Self {
            name: name.into(),
            points,
            band,
            colour,
            dashed: true,
            ..Default::default()
        }
    }

    pub fn dashed(mut self) -> Self {
        self.dashed = true;
        self
    }

    pub fn dots(mut self) -> Self {
        self.dots = true;
        self
    }
}

/// A chart: title, axis labels, series.
#[derive(Debug, Clone)]
pub struct Chart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
    pub width: f64,
    pub height: f64,
}

impl Chart {
    pub fn new(
        title: impl Into<String>,
        x_label: impl Into<String>,
        y_label: impl Into<String>,
    ) -> Self {
        Self {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            series: Vec::new(),
            width: 1180.0,
            height: 320.0,
        }
    }

    pub fn with(mut self, s: Series) -> Self {
        self.series.push(s);
        self
    }

    pub fn size(mut self, width: f64, height: f64) -> Self {
        self.width = width;
        self.height = height;
        self
    }

    /// The data's extent over every finite point and band edge.
    fn extent(&self) -> Option<((f64, f64), (f64, f64))> {
        let mut xs = (f64::INFINITY, f64::NEG_INFINITY);
        let mut ys = (f64::INFINITY, f64::NEG_INFINITY);
        let mut take = |x: f64, y: f64| {
            if x.is_finite() && y.is_finite() {
                xs = (xs.0.min(x), xs.1.max(x));
                ys = (ys.0.min(y), ys.1.max(y));
            }
        };
        for s in &self.series {
            for &(x, y) in &s.points {
                take(x, y);
            }
            for &(x, lo, hi) in &s.band {
                take(x, lo);
                take(x, hi);
            }
        }
        (xs.0 <= xs.1).then_some((xs, ys))
    }

    pub fn render(&self) -> Markup {
        let (w, h) = (self.width, self.height);
        let (left, right, top, bottom) = (70.0, 190.0, 30.0, 45.0);
        let (pw, ph) = (w - left - right, h - top - bottom);
        let Some(((x0, x1), (y0, y1))) = self.extent() else {
            return html! {
                svg.chart xmlns="http://www.w3.org/2000/svg" viewBox={"0 0 " (w) " " (h / 3.0)} role="img" {
                    title { (self.title) }
                    text x="20" y="30" { (self.title) ": no data yet" }
                }
            };
        };
        let (x0, x1) = widen(x0, x1);
        let (y0, y1) = widen(y0, y1);
        let xt = ticks(x0, x1, 8);
        let yt = ticks(y0, y1, 6);
        let (x0, x1) = (x0.min(xt[0]), x1.max(*xt.last().unwrap_or(&x1)));
        let (y0, y1) = (y0.min(yt[0]), y1.max(*yt.last().unwrap_or(&y1)));
        let sx = |x: f64| left + (x - x0) / (x1 - x0) * pw;
        let sy = |y: f64| top + (1.0 - (y - y0) / (y1 - y0)) * ph;
        let trace = |pts: &mut dyn Iterator<Item = (f64, f64)>| -> String {
            let mut d = String::new();
            let mut pen_up = true;
            for (x, y) in pts {
                if !(x.is_finite() && y.is_finite()) {
                    pen_up = true;
                    continue;
                }
                d.push_str(&format!(
                    "{}{:.1},{:.1} ",
                    if pen_up { "M" } else { "L" },
                    sx(x),
                    sy(y)
                ));
                pen_up = false;
            }
            d
        };
        html! {
            svg.chart xmlns="http://www.w3.org/2000/svg" viewBox={"0 0 " (w) " " (h)} width=(w) height=(h)
                role="img" font-family="sans-serif" font-size="12" {
                title { (self.title) }
                text x=(left) y="18" font-size="14" font-weight="bold" { (self.title) }
                // Grid and ticks.
                @for t in &xt {
                    line x1=(fmt(sx(*t))) x2=(fmt(sx(*t))) y1=(top) y2=(top + ph) stroke="#eaeef2" {}
                    text x=(fmt(sx(*t))) y=(top + ph + 16.0) text-anchor="middle" { (label(*t)) }
                }
                @for t in &yt {
                    line x1=(left) x2=(left + pw) y1=(fmt(sy(*t))) y2=(fmt(sy(*t))) stroke="#eaeef2" {}
                    text x=(left - 6.0) y=(fmt(sy(*t) + 4.0)) text-anchor="end" { (label(*t)) }
                }
                rect x=(left) y=(top) width=(pw) height=(ph) fill="none" stroke="#8c959f" {}
                text x=(left + pw / 2.0) y=(h - 8.0) text-anchor="middle" { (self.x_label) }
                text transform={"translate(14," (top + ph / 2.0) ") rotate(-90)"} text-anchor="middle" { (self.y_label) }
                // Bands under the lines.
                @for s in &self.series {
                    @if !s.band.is_empty() {
                        @let fwd = trace(&mut s.band.iter().map(|&(x, _, hi)| (x, hi)));
                        @let back = trace(&mut s.band.iter().rev().map(|&(x, lo, _)| (x, lo)));
                        path.band d={(fwd) (back.replacen('M', "L", 1)) "Z"}
                            fill=(PALETTE[s.colour % PALETTE.len()]) fill-opacity="0.15" stroke="none" {}
                    }
                }
                @for s in &self.series {
                    @let colour = PALETTE[s.colour % PALETTE.len()];
                    path.series d=(trace(&mut s.points.iter().copied())) fill="none" stroke=(colour)
                        stroke-width="1.8" stroke-dasharray=[s.dashed.then_some("6 4")] {
                        title { (s.name) }
                    }
                    @if s.dots {
                        @for &(x, y) in s.points.iter().filter(|(x, y)| x.is_finite() && y.is_finite()) {
                            circle cx=(fmt(sx(x))) cy=(fmt(sy(y))) r="3" fill=(colour) {}
                        }
                    }
                }
                // Legend.
                @for (i, s) in self.series.iter().enumerate() {
                    @let y = top + 8.0 + 18.0 * i as f64;
                    @let colour = PALETTE[s.colour % PALETTE.len()];
                    line x1=(left + pw + 12.0) x2=(left + pw + 36.0) y1=(y) y2=(y) stroke=(colour)
                        stroke-width="2" stroke-dasharray=[s.dashed.then_some("6 4")] {}
                    text.legend x=(left + pw + 42.0) y=(y + 4.0) {
                        (s.name) @if !s.band.is_empty() { " ± 2 sd" }
                    }
                }
            }
        }
    }
}

fn fmt(v: f64) -> String {
    format!("{v:.1}")
}

/// A range that is not a point.
fn widen(lo: f64, hi: f64) -> (f64, f64) {
    if hi - lo > 1e-12 * (1.0 + lo.abs().max(hi.abs())) {
        (lo, hi)
    } else {
        let d = if lo == 0.0 { 1.0 } else { lo.abs() * 0.1 };
        (lo - d, hi + d)
    }
}

/// About `n` ticks at 1, 2 or 5 × 10^k spanning [lo, hi].
pub fn ticks(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    let raw = (hi - lo) / n.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .into_iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    let first = (lo / step).floor() * step;
    let mut out = Vec::new();
    let mut k = 0;
    loop {
        let t = first + k as f64 * step;
        out.push(if t.abs() < step * 1e-9 { 0.0 } else { t });
        if t >= hi - step * 1e-9 || k > 100 {
            break;
        }
        k += 1;
    }
    out
}

/// A tick label: short, without float noise.
fn label(v: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    let a = v.abs();
    if !(1e-3..1e5).contains(&a) {
        return format!("{v:.1e}");
    }
    let s = format!("{v:.4}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    s.to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    // Ticks cover the range at a 1-2-5 step.
    #[test]
    fn ticks_span_the_range_at_nice_steps() {
        let t = ticks(0.13, 9.7, 8);
        assert_eq!(t.first(), Some(&0.0));
        assert!(*t.last().unwrap() >= 9.7);
        assert!((t[1] - t[0] - 2.0).abs() < 1e-12, "{t:?}");
        let t = ticks(-0.031, 0.049, 6);
        assert!(t[0] <= -0.031 && *t.last().unwrap() >= 0.049, "{t:?}");
        assert!(t.contains(&0.0), "{t:?}");
        assert_eq!(label(0.30000000000000004), "0.3");
        assert_eq!(label(20.0), "20");
    }

    // Names are escaped; non-finite points break the line instead of
    // poisoning the axes; an empty chart says so.
    #[test]
    fn charts_escape_names_and_skip_non_finite_points() {
        let c = Chart::new("<b>t</b>", "t", "y")
            .with(Series::line(
                "<script>alert(1)</script>",
                0,
                vec![
                    (0.0, 1.0),
                    (1.0, f64::NAN),
                    (2.0, 3.0),
                    (3.0, f64::INFINITY),
                ],
            ))
            .with(Series::band(
                "pred",
                1,
                &[0.0, 1.0],
                &[1.0, 2.0],
                &[0.1, 0.2],
                2.0,
            ));
        let svg = c.render().into_string();
        assert!(!svg.contains("<script>"), "{svg}");
        assert!(svg.contains("&lt;script&gt;alert(1)&lt;/script&gt;"));
        assert!(svg.contains("&lt;b&gt;t&lt;/b&gt;"));
        assert!(!svg.contains("NaN") && !svg.contains("inf"), "{svg}");
        assert_eq!(svg.matches("class=\"band\"").count(), 1);
        let empty = Chart::new("nothing", "t", "y").render().into_string();
        assert!(empty.contains("no data yet"));
    }
}
