//! Plots as inline SVG: line and point charts against z, bar charts and sparklines. Drawn here
//! rather than by a plotting crate because those lay text out with font files; an SVG's text is
//! laid out by the browser, so the page stays small, sharp on a tablet and readable by a screen
//! reader (each chart has a title and a description).

use std::fmt::Write;

use maud::{Markup, PreEscaped, html};

/// Okabe–Ito colours, distinguishable with the common colour-vision deficiencies.
pub const COLOURS: [&str; 6] = [
    "#0072b2", "#e69f00", "#009e73", "#cc79a7", "#d55e00", "#56b4e9",
];

const WIDTH: f64 = 640.0;
const HEIGHT: f64 = 300.0;
const LEFT: f64 = 64.0;
const RIGHT: f64 = 16.0;
const TOP: f64 = 16.0;
const BOTTOM: f64 = 44.0;

/// How a series is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mark {
    /// A line through the points in order.
    Line,
    /// A dashed line.
    Dashed,
    /// A line with a dot at each point (few points, each one meaningful).
    LineDots,
    /// A filled dot at each point.
    Dots,
    /// A hollow ring at each point.
    Rings,
}

/// One named series.
#[derive(Debug, Clone)]
pub struct Series {
    /// Its legend text.
    pub label: String,
    /// (x, y) in data units.
    pub points: Vec<(f64, f64)>,
    /// How to draw it.
    pub mark: Mark,
    /// Index into [`COLOURS`].
    pub colour: usize,
}

/// A vertical marker line with a label (a peak, the focused height).
#[derive(Debug, Clone)]
pub struct Marker {
    /// Where, in x units.
    pub x: f64,
    /// What it marks.
    pub label: String,
}

/// A chart of series against a shared x axis.
#[derive(Debug, Clone, Default)]
pub struct Chart {
    /// Used as the SVG title and the element id's stem.
    pub title: String,
    /// A sentence for screen readers.
    pub description: String,
    /// X axis label with units.
    pub x_label: String,
    /// Y axis label with units.
    pub y_label: String,
    /// The data.
    pub series: Vec<Series>,
    /// Vertical markers.
    pub markers: Vec<Marker>,
    /// A shaded x range and its label (the final stack).
    pub band: Option<(f64, f64, String)>,
    /// A fixed y range (a fraction's 0–1) instead of one fitted to the data.
    pub y_range: Option<(f64, f64)>,
    /// The least y span drawn, in y units, so that noise in a nearly flat series (a lag that
    /// varies by 0.1 µm) is not stretched over the whole height as if it were a trend.
    pub min_y_span: f64,
    /// A fixed x range instead of one fitted to the data (scan numbers 1…n).
    pub x_range: Option<(f64, f64)>,
    /// Whole-number x ticks only (scan counts).
    pub whole_x: bool,
}

/// Marker lines cycle through darker tones than the series so they read as annotations.
fn marker_colour(k: usize) -> &'static str {
    ["#d55e00", "#5b2a86", "#1b1f24", "#8c510a"][k % 4]
}

/// Round tick positions covering `[lo, hi]`, about `n` of them.
pub fn ticks(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    if !(lo.is_finite() && hi.is_finite()) || hi <= lo || n == 0 {
        return vec![lo];
    }
    let raw = (hi - lo) / n as f64;
    let magnitude = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|m| m * magnitude)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * magnitude);
    let first = (lo / step).ceil() * step;
    let mut out = Vec::new();
    let mut k = 0.0;
    while first + k * step <= hi + step * 1e-9 {
        out.push(first + k * step);
        k += 1.0;
    }
    out
}

/// Decimals needed to write every multiple of `step` exactly (0.25 needs 2, 0.5 needs 1).
fn decimals(step: f64) -> usize {
    (0..=6)
        .find(|&d| {
            let scaled = step * 10f64.powi(d as i32);
            (scaled - scaled.round()).abs() < 1e-6 * scaled.abs().max(1.0)
        })
        .unwrap_or(6)
}

fn tick_text(v: f64, step: f64) -> String {
    let digits = decimals(step);
    // Anything that rounds to zero is written as zero, not "-0.0".
    let v = if v.abs() < 0.5 * 10f64.powi(-(digits as i32)) {
        0.0
    } else {
        v
    };
    if v.abs() >= 1e5 {
        format!("{:.0}k", v / 1000.0)
    } else {
        format!("{v:.digits$}")
    }
}

/// Widens `[lo, hi]` about its middle to at least `span`.
fn at_least(lo: f64, hi: f64, span: f64) -> (f64, f64) {
    if lo.is_finite() && hi.is_finite() && hi - lo < span {
        let mid = (lo + hi) / 2.0;
        (mid - span / 2.0, mid + span / 2.0)
    } else {
        (lo, hi)
    }
}

fn padded(lo: f64, hi: f64) -> (f64, f64) {
    if !(lo.is_finite() && hi.is_finite()) {
        return (0.0, 1.0);
    }
    if hi - lo <= f64::EPSILON * hi.abs().max(1.0) {
        return (lo - 1.0, hi + 1.0);
    }
    let pad = (hi - lo) * 0.05;
    (lo - pad, hi + pad)
}

fn slug(s: &str) -> String {
    s.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() {
                c.to_ascii_lowercase()
            } else {
                '-'
            }
        })
        .collect()
}

/// An accessible chart's opening: the `<svg>` element named by its title and description.
fn svg_open(title: &str, description: &str) -> String {
    let id = slug(title);
    format!(
        r#"<svg class="chart" viewBox="0 0 {WIDTH} {HEIGHT}" role="img" aria-labelledby="{id}-t {id}-d" data-chart="{id}"><title id="{id}-t">{}</title><desc id="{id}-d">{}</desc>"#,
        html! { (title) }.into_string(),
        html! { (description) }.into_string(),
    )
}

/// Draws a chart; series without points are listed in the legend as "no data".
pub fn chart(c: &Chart) -> Markup {
    let all = c.series.iter().flat_map(|s| s.points.iter());
    let (mut x_lo, mut x_hi, mut y_lo, mut y_hi) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for &(x, y) in all {
        if x.is_finite() && y.is_finite() {
            x_lo = x_lo.min(x);
            x_hi = x_hi.max(x);
            y_lo = y_lo.min(y);
            y_hi = y_hi.max(y);
        }
    }
    for m in &c.markers {
        x_lo = x_lo.min(m.x);
        x_hi = x_hi.max(m.x);
    }
    if let Some((a, b, _)) = &c.band {
        x_lo = x_lo.min(*a);
        x_hi = x_hi.max(*b);
    }
    let (x_lo, x_hi) = match c.x_range {
        Some((lo, hi)) if hi > lo => (lo, hi),
        _ => padded(x_lo, x_hi),
    };
    let (y_lo, y_hi) = match c.y_range {
        Some((lo, hi)) if hi > lo => padded(lo.min(y_lo), hi.max(y_hi)),
        _ => {
            let (lo, hi) = at_least(y_lo, y_hi, c.min_y_span);
            padded(lo, hi)
        }
    };
    let plot_w = WIDTH - LEFT - RIGHT;
    let plot_h = HEIGHT - TOP - BOTTOM;
    let sx = |x: f64| LEFT + (x - x_lo) / (x_hi - x_lo) * plot_w;
    let sy = |y: f64| TOP + plot_h - (y - y_lo) / (y_hi - y_lo) * plot_h;
    let mut svg = svg_open(&c.title, &c.description);
    if let Some((a, b, label)) = &c.band {
        let _ = write!(
            svg,
            r#"<rect class="band" x="{:.1}" y="{TOP}" width="{:.1}" height="{plot_h}"><title>{}</title></rect>"#,
            sx(*a),
            (sx(*b) - sx(*a)).max(1.0),
            html! { (label) }.into_string()
        );
    }
    // Axes and grid.
    let mut xt = ticks(x_lo, x_hi, 6);
    if c.whole_x {
        xt.retain(|t| t.fract() == 0.0);
    }
    let yt = ticks(y_lo, y_hi, 5);
    let x_step = xt.get(1).map_or(1.0, |b| b - xt[0]);
    let y_step = yt.get(1).map_or(1.0, |b| b - yt[0]);
    for &t in &xt {
        let x = sx(t);
        let _ = write!(
            svg,
            r#"<line class="grid" x1="{x:.1}" y1="{TOP}" x2="{x:.1}" y2="{:.1}"/><text class="tick" x="{x:.1}" y="{:.1}" text-anchor="middle">{}</text>"#,
            TOP + plot_h,
            TOP + plot_h + 16.0,
            tick_text(t, x_step)
        );
    }
    for &t in &yt {
        let y = sy(t);
        let _ = write!(
            svg,
            r#"<line class="grid" x1="{LEFT}" y1="{y:.1}" x2="{:.1}" y2="{y:.1}"/><text class="tick" x="{:.1}" y="{:.1}" text-anchor="end">{}</text>"#,
            LEFT + plot_w,
            LEFT - 6.0,
            y + 4.0,
            tick_text(t, y_step)
        );
    }
    let _ = write!(
        svg,
        r#"<rect class="frame" x="{LEFT}" y="{TOP}" width="{plot_w}" height="{plot_h}"/><text class="axis" x="{:.1}" y="{:.1}" text-anchor="middle">{}</text><text class="axis" transform="translate(14 {:.1}) rotate(-90)" text-anchor="middle">{}</text>"#,
        LEFT + plot_w / 2.0,
        HEIGHT - 6.0,
        html! { (c.x_label) }.into_string(),
        TOP + plot_h / 2.0,
        html! { (c.y_label) }.into_string(),
    );
    for (k, m) in c.markers.iter().enumerate() {
        let x = sx(m.x);
        let _ = write!(
            svg,
            r#"<line class="marker" stroke="{}" x1="{x:.1}" y1="{TOP}" x2="{x:.1}" y2="{:.1}"><title>{}</title></line>"#,
            marker_colour(k),
            TOP + plot_h,
            html! { (m.label) }.into_string()
        );
    }
    for s in &c.series {
        let colour = COLOURS[s.colour % COLOURS.len()];
        let label = html! { (s.label) }.into_string();
        let pts: Vec<(f64, f64)> = s
            .points
            .iter()
            .copied()
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .collect();
        let _ = write!(
            svg,
            r#"<g class="series" data-series="{}" data-points="{}">"#,
            slug(&s.label),
            pts.len()
        );
        match s.mark {
            Mark::Line | Mark::Dashed | Mark::LineDots => {
                let path: Vec<String> = pts
                    .iter()
                    .map(|&(x, y)| format!("{:.1},{:.1}", sx(x), sy(y)))
                    .collect();
                let dash = if s.mark == Mark::Dashed {
                    r#" stroke-dasharray="6 4""#
                } else {
                    ""
                };
                let _ = write!(
                    svg,
                    r#"<polyline fill="none" stroke="{colour}" stroke-width="2"{dash} points="{}"><title>{label}</title></polyline>"#,
                    path.join(" ")
                );
                if s.mark == Mark::LineDots {
                    for &(x, y) in &pts {
                        let _ = write!(
                            svg,
                            r#"<circle cx="{:.1}" cy="{:.1}" r="3.5" fill="{colour}"/>"#,
                            sx(x),
                            sy(y)
                        );
                    }
                }
            }
            Mark::Dots | Mark::Rings => {
                let fill = if s.mark == Mark::Dots {
                    colour
                } else {
                    "white"
                };
                for &(x, y) in &pts {
                    let _ = write!(
                        svg,
                        r#"<circle cx="{:.1}" cy="{:.1}" r="4" fill="{fill}" stroke="{colour}" stroke-width="1.5"/>"#,
                        sx(x),
                        sy(y)
                    );
                }
            }
        }
        svg.push_str("</g>");
    }
    svg.push_str("</svg>");
    html! {
        figure.plot {
            (PreEscaped(svg))
            figcaption {
                ul.legend {
                    @for s in &c.series {
                        li {
                            span.swatch style={ "background:" (COLOURS[s.colour % COLOURS.len()]) } {}
                            (s.label)
                            @if s.points.is_empty() { " (no data)" }
                        }
                    }
                    @for (k, m) in c.markers.iter().enumerate() {
                        li { span.swatch.marker-swatch style={ "color:" (marker_colour(k)) } {} (m.label) }
                    }
                    @if let Some((_, _, label)) = &c.band { li { span.swatch.band-swatch {} (label) } }
                }
            }
        }
    }
}

/// One bar of a bar chart.
#[derive(Debug, Clone)]
pub struct Bar {
    /// Its label under the axis.
    pub label: String,
    /// Its height.
    pub value: f64,
    /// Drawn in the accent colour.
    pub highlight: bool,
}

/// A vertical bar chart with the value over each bar.
pub fn bars(title: &str, description: &str, x_label: &str, y_label: &str, bars: &[Bar]) -> Markup {
    let tallest = bars.iter().map(|b| b.value).fold(0.0, f64::max).max(1.0);
    // Room above the tallest bar for its value, so no label is drawn on a bar.
    let top = tallest * 1.15;
    let plot_w = WIDTH - LEFT - RIGHT;
    let plot_h = HEIGHT - TOP - BOTTOM;
    let slot = plot_w / bars.len().max(1) as f64;
    let mut svg = svg_open(title, description);
    // Counts: whole-number ticks only.
    let yt: Vec<f64> = ticks(0.0, top, 4)
        .into_iter()
        .filter(|t| t.fract() == 0.0)
        .collect();
    let y_step = yt.get(1).map_or(1.0, |b| b - yt[0]);
    for &t in &yt {
        let y = TOP + plot_h - t / top * plot_h;
        let _ = write!(
            svg,
            r#"<line class="grid" x1="{LEFT}" y1="{y:.1}" x2="{:.1}" y2="{y:.1}"/><text class="tick" x="{:.1}" y="{:.1}" text-anchor="end">{}</text>"#,
            LEFT + plot_w,
            LEFT - 6.0,
            y + 4.0,
            tick_text(t, y_step)
        );
    }
    for (k, b) in bars.iter().enumerate() {
        let h = b.value / top * plot_h;
        let x = LEFT + k as f64 * slot + slot * 0.15;
        let colour = if b.highlight { COLOURS[0] } else { "#9aa5b1" };
        let _ = write!(
            svg,
            r#"<rect class="bar" data-value="{}" x="{x:.1}" y="{:.1}" width="{:.1}" height="{h:.1}" fill="{colour}"><title>{}: {}</title></rect><text class="tick" x="{:.1}" y="{:.1}" text-anchor="middle">{}</text><text class="value" x="{:.1}" y="{:.1}" text-anchor="middle">{}</text>"#,
            b.value,
            TOP + plot_h - h,
            slot * 0.7,
            html! { (b.label) }.into_string(),
            b.value,
            x + slot * 0.35,
            TOP + plot_h + 16.0,
            html! { (b.label) }.into_string(),
            x + slot * 0.35,
            TOP + plot_h - h - 5.0,
            b.value
        );
    }
    let _ = write!(
        svg,
        r#"<line class="axis-line" x1="{LEFT}" y1="{:.1}" x2="{:.1}" y2="{:.1}"/><text class="axis" x="{:.1}" y="{:.1}" text-anchor="middle">{}</text><text class="axis" transform="translate(14 {:.1}) rotate(-90)" text-anchor="middle">{}</text></svg>"#,
        TOP + plot_h,
        LEFT + plot_w,
        TOP + plot_h,
        LEFT + plot_w / 2.0,
        HEIGHT - 6.0,
        html! { (x_label) }.into_string(),
        TOP + plot_h / 2.0,
        html! { (y_label) }.into_string(),
    );
    html! { figure.plot { (PreEscaped(svg)) } }
}

/// The range a sparkline of `values` is drawn over: their own, widened to at least `min_span`
/// about its middle (so a flat series stays flat).
pub fn range_of(values: &[f64], min_span: f64) -> (f64, f64) {
    let (lo, hi) = values
        .iter()
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
    if lo.is_finite() {
        at_least(lo, hi, min_span)
    } else {
        (0.0, 1.0)
    }
}

/// The fewest values a sparkline's width is divided into.
const SPARK_SLOTS: usize = 10;

/// A small line over `values` in order (older to newer), for a table cell.
pub fn sparkline(label: &str, values: &[f64], lo: f64, hi: f64) -> Markup {
    let (w, h) = (120.0, 28.0);
    let finite: Vec<(usize, f64)> = values
        .iter()
        .copied()
        .enumerate()
        .filter(|(_, v)| v.is_finite())
        .collect();
    let span = if hi > lo { hi - lo } else { 1.0 };
    // One slot per value, the newest at the right edge, at least SPARK_SLOTS wide: rows of a
    // table line up by age, and a microscope with few scans shows a short line, not a stretched one.
    let slots = values.len().max(SPARK_SLOTS) - 1;
    let offset = slots + 1 - values.len();
    let points: Vec<String> = finite
        .iter()
        .map(|&(k, v)| {
            format!(
                "{:.1},{:.1}",
                2.0 + (offset + k) as f64 / slots as f64 * (w - 4.0),
                h - 2.0 - ((v - lo) / span).clamp(0.0, 1.0) * (h - 4.0)
            )
        })
        .collect();
    // The newest value as a dot, so a single scan still shows.
    let last = points
        .last()
        .and_then(|p| p.split_once(','))
        .map_or(String::new(), |(x, y)| {
            format!(r#"<circle cx="{x}" cy="{y}" r="3" fill="{}"/>"#, COLOURS[0])
        });
    let svg = format!(
        r#"<svg class="spark" viewBox="0 0 {w} {h}" width="{w}" height="{h}" role="img" aria-label="{}" data-points="{}"><polyline fill="none" stroke="{}" stroke-width="2" points="{}"/>{last}</svg>"#,
        html! { (label) }.into_string(),
        finite.len(),
        COLOURS[0],
        points.join(" ")
    );
    PreEscaped(svg)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_round_and_cover_the_range() {
        assert_eq!(ticks(0.0, 10.0, 5), vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]);
        // 50.3 / 5 is just over 10, so the next round step, 20.
        assert_eq!(ticks(-3.3, 47.0, 5), vec![0.0, 20.0, 40.0]);
        let t = ticks(101.2, 104.9, 8);
        assert!(
            t.windows(2).all(|w| (w[1] - w[0] - 0.5).abs() < 1e-9),
            "{t:?}"
        );
        assert!(t.iter().all(|v| (101.2..=104.9).contains(v)), "{t:?}");
        assert_eq!(ticks(1.0, 1.0, 5), vec![1.0]);
    }

    #[test]
    fn a_chart_names_its_series_and_escapes_text() {
        let c = Chart {
            title: "Sweep <1>".into(),
            description: "d".into(),
            x_label: "z (µm)".into(),
            y_label: "JPEG size (bytes)".into(),
            series: vec![
                Series {
                    label: "initial sweep".into(),
                    points: vec![(0.0, 1.0), (1.0, 3.0), (2.0, 2.0)],
                    mark: Mark::Line,
                    colour: 0,
                },
                Series {
                    label: "empty".into(),
                    points: vec![],
                    mark: Mark::Dots,
                    colour: 1,
                },
            ],
            markers: vec![Marker {
                x: 1.0,
                label: "peak".into(),
            }],
            band: Some((0.5, 1.5, "final stack".into())),
            ..Chart::default()
        };
        let html = chart(&c).into_string();
        assert!(html.contains(r#"data-series="initial-sweep" data-points="3""#));
        assert!(html.contains("empty (no data)"));
        assert!(html.contains("Sweep &lt;1&gt;"));
        assert!(!html.contains("Sweep <1>"));
    }

    #[test]
    fn tick_labels_show_every_digit_their_step_needs() {
        assert_eq!(decimals(0.25), 2);
        assert_eq!(decimals(0.5), 1);
        assert_eq!(decimals(20.0), 0);
        assert_eq!(tick_text(0.25, 0.25), "0.25");
        assert_eq!(tick_text(0.75, 0.25), "0.75");
        assert_eq!(tick_text(-0.0000001, 0.5), "0.0");
    }

    fn y_ticks(html: &str) -> Vec<f64> {
        html.split(r#"text-anchor="end">"#)
            .skip(1)
            .filter_map(|t| t.split('<').next()?.parse().ok())
            .collect()
    }

    #[test]
    fn a_nearly_flat_series_is_drawn_flat() {
        let series = |points: Vec<(f64, f64)>| Series {
            label: "lag".into(),
            points,
            mark: Mark::LineDots,
            colour: 0,
        };
        let c = Chart {
            title: "Lag".into(),
            series: vec![series(vec![(1.0, 6.9), (2.0, 7.1), (3.0, 7.2)])],
            min_y_span: 2.0,
            x_range: Some((0.5, 3.5)),
            whole_x: true,
            ..Chart::default()
        };
        let t = y_ticks(&chart(&c).into_string());
        let span = t.last().unwrap() - t.first().unwrap();
        assert!(span >= 1.5, "a 0.3 µm span drawn over {t:?}");
        // Without the minimum the same data fills the chart with tenths.
        let t = y_ticks(
            &chart(&Chart {
                min_y_span: 0.0,
                ..c
            })
            .into_string(),
        );
        assert!(t.last().unwrap() - t.first().unwrap() < 0.5, "{t:?}");
    }

    #[test]
    fn one_scan_sits_on_its_own_number() {
        let c = Chart {
            title: "t".into(),
            series: vec![Series {
                label: "s".into(),
                points: vec![(1.0, 0.5)],
                mark: Mark::LineDots,
                colour: 0,
            }],
            x_range: Some((0.5, 1.5)),
            whole_x: true,
            ..Chart::default()
        };
        let html = chart(&c).into_string();
        let x_ticks: Vec<&str> = html
            .split(r#"text-anchor="middle">"#)
            .skip(1)
            .filter_map(|t| t.split('<').next())
            .filter(|t| t.parse::<f64>().is_ok())
            .collect();
        assert_eq!(x_ticks, vec!["1"]);
    }

    #[test]
    fn the_tallest_bar_has_its_value_above_it() {
        let b = bars(
            "h",
            "d",
            "x",
            "y",
            &[Bar {
                label: "5".into(),
                value: 12.0,
                highlight: true,
            }],
        )
        .into_string();
        let attr = |after: &str, name: &str| -> f64 {
            let rest = &b[b.find(after).unwrap()..];
            let v = &rest[rest.find(&format!(" {name}=\"")).unwrap() + name.len() + 3..];
            v[..v.find('"').unwrap()].parse().unwrap()
        };
        let bar_top = attr(r#"class="bar""#, "y");
        let label_y = attr(r#"class="value""#, "y");
        // The label's baseline is above the bar, with room for its 11 px text above that.
        assert!(
            label_y < bar_top && label_y > TOP + 10.0,
            "{label_y} vs {bar_top}"
        );
    }

    #[test]
    fn sparkline_ranges_keep_a_minimum_span() {
        assert_eq!(range_of(&[7.0, 7.0], 2.0), (6.0, 8.0));
        assert_eq!(range_of(&[0.0, 5.0], 2.0), (0.0, 5.0));
        assert_eq!(range_of(&[f64::NAN], 2.0), (0.0, 1.0));
    }

    #[test]
    fn bars_carry_their_values() {
        let b = bars(
            "h",
            "d",
            "x",
            "y",
            &[
                Bar {
                    label: "1".into(),
                    value: 2.0,
                    highlight: false,
                },
                Bar {
                    label: "2".into(),
                    value: 7.0,
                    highlight: true,
                },
            ],
        )
        .into_string();
        assert_eq!(b.matches(r#"class="bar""#).count(), 2);
        assert!(b.contains(r#"data-value="7""#));
    }
}
