//! The report's charts: `plotters` SVG rendered into strings, with pose markers added as SVG groups that carry
//! a `<title>` tooltip (plotters has none).

use std::ops::Range;

use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;

use super::{PoseClass, ReportError};

pub(super) const FONT: &str = "sans-serif";
const BLUE_: RGBColor = RGBColor(31, 119, 180);
const ORANGE_: RGBColor = RGBColor(230, 120, 20);
const RED_: RGBColor = RGBColor(214, 39, 40);
const GREY_: RGBColor = RGBColor(120, 120, 120);
/// One colour per turntable roll.
const SERIES: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(44, 160, 44),
    RGBColor(230, 120, 20),
    RGBColor(148, 103, 189),
    RGBColor(214, 39, 40),
    RGBColor(140, 86, 75),
];

/// A pose marker: where, what kind, and its tooltip.
#[derive(Debug, Clone)]
pub(super) struct Marker {
    pub(super) x: f64,
    pub(super) y: f64,
    pub(super) class: PoseClass,
    pub(super) index: usize,
    pub(super) title: String,
}

fn draw_err(
    panel: &'static str,
) -> impl Fn(plotters::drawing::DrawingAreaErrorKind<std::io::Error>) -> ReportError {
    move |source| ReportError::Render { panel, source }
}

/// SVG of one pose marker centred on pixel `(x, y)`.
pub(super) fn marker_svg(class: PoseClass, x: i32, y: i32) -> String {
    match class {
        PoseClass::Used => format!(
            r##"<circle cx="{x}" cy="{y}" r="5" fill="#1f77b4" stroke="#ffffff" stroke-width="1"/>"##
        ),
        PoseClass::HeldOut => format!(
            r##"<rect x="{}" y="{}" width="10" height="10" fill="#e67814" stroke="#ffffff" stroke-width="1" transform="rotate(45 {x} {y})"/>"##,
            x - 5,
            y - 5
        ),
        PoseClass::Rejected(_) => format!(
            r##"<path d="M{} {} L{} {} M{} {} L{} {}" stroke="#d62728" stroke-width="3" stroke-linecap="round"/>"##,
            x - 5,
            y - 5,
            x + 5,
            y + 5,
            x - 5,
            y + 5,
            x + 5,
            y - 5
        ),
    }
}

fn class_name(c: PoseClass) -> &'static str {
    match c {
        PoseClass::Used => "used",
        PoseClass::HeldOut => "held-out",
        PoseClass::Rejected(_) => "rejected",
    }
}

/// Inserts the markers' SVG before the closing tag; used poses first so rejected ones stay on top.
fn inject_markers(svg: &mut String, markers: &[(i32, i32, &Marker)]) {
    let mut extra = String::new();
    let order = |m: &Marker| match m.class {
        PoseClass::Used => 0,
        PoseClass::HeldOut => 1,
        PoseClass::Rejected(_) => 2,
    };
    let mut sorted: Vec<&(i32, i32, &Marker)> = markers.iter().collect();
    sorted.sort_by_key(|m| order(m.2));
    for (x, y, m) in sorted {
        let g = maud::html! {
            g class={ "pose " (class_name(m.class)) } data-pose=(m.index) {
                title { (m.title) }
                (maud::PreEscaped(marker_svg(m.class, *x, *y)))
            }
        };
        extra.push_str(&g.into_string());
    }
    match svg.rfind("</svg>") {
        Some(at) => svg.insert_str(at, &extra),
        None => svg.push_str(&extra),
    }
}

/// Range of values with a margin; never empty.
fn padded(values: impl Iterator<Item = f64>, pad: f64) -> Range<f64> {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    if lo
        .partial_cmp(&hi)
        .is_none_or(|o| o == std::cmp::Ordering::Greater)
    {
        return -1.0..1.0;
    }
    let span = (hi - lo).max(1e-9 * (1.0 + hi.abs()));
    (lo - pad * span)..(hi + pad * span)
}

/// One projection of a triad: samples as dots, poses as markers, a closed outline (ellipse or circle).
pub(super) struct Projection<'a> {
    pub(super) title: String,
    pub(super) x_desc: String,
    pub(super) y_desc: String,
    pub(super) dots: &'a [(f64, f64)],
    pub(super) markers: &'a [Marker],
    pub(super) outline: &'a [(f64, f64)],
}

const PROJ_W: u32 = 440;
const PROJ_H: u32 = 440;

/// Draws a projection with equal scales on both axes.
pub(super) fn projection(p: &Projection<'_>) -> Result<String, ReportError> {
    let fail = draw_err("projection");
    let mut svg = String::new();
    let pixels: Vec<(i32, i32)>;
    {
        let root = SVGBackend::with_string(&mut svg, (PROJ_W, PROJ_H)).into_drawing_area();
        root.fill(&WHITE).map_err(&fail)?;
        let area = root.titled(&p.title, (FONT, 17)).map_err(&fail)?;
        let xs = p
            .dots
            .iter()
            .map(|d| d.0)
            .chain(p.markers.iter().map(|m| m.x))
            .chain(p.outline.iter().map(|o| o.0));
        let ys = p
            .dots
            .iter()
            .map(|d| d.1)
            .chain(p.markers.iter().map(|m| m.y))
            .chain(p.outline.iter().map(|o| o.1));
        let (mut xr, mut yr) = (padded(xs, 0.06), padded(ys, 0.06));
        // Equal scale: widen the axis with fewer units per pixel.
        let (margin, x_label, y_label) = (10u32, 45u32, 75u32);
        let (aw, ah) = area.dim_in_pixel();
        let pw = f64::from(aw.saturating_sub(2 * margin + y_label).max(1));
        let ph = f64::from(ah.saturating_sub(2 * margin + x_label).max(1));
        let (ux, uy) = ((xr.end - xr.start) / pw, (yr.end - yr.start) / ph);
        if ux > uy {
            let c = 0.5 * (yr.start + yr.end);
            yr = (c - 0.5 * ux * ph)..(c + 0.5 * ux * ph);
        } else {
            let c = 0.5 * (xr.start + xr.end);
            xr = (c - 0.5 * uy * pw)..(c + 0.5 * uy * pw);
        }
        let mut chart = ChartBuilder::on(&area)
            .margin(margin)
            .x_label_area_size(x_label)
            .y_label_area_size(y_label)
            .build_cartesian_2d(xr, yr)
            .map_err(&fail)?;
        chart
            .configure_mesh()
            .x_desc(p.x_desc.as_str())
            .y_desc(p.y_desc.as_str())
            .x_labels(6)
            .y_labels(6)
            .label_style((FONT, 13))
            .axis_desc_style((FONT, 14))
            .light_line_style(RGBColor(245, 245, 245))
            .bold_line_style(RGBColor(225, 225, 225))
            .x_label_formatter(&|v| tick(*v))
            .y_label_formatter(&|v| tick(*v))
            .draw()
            .map_err(&fail)?;
        chart
            .draw_series(
                p.dots
                    .iter()
                    .map(|&(x, y)| Circle::new((x, y), 1, GREY_.mix(0.7).filled())),
            )
            .map_err(&fail)?;
        if !p.outline.is_empty() {
            let mut closed = p.outline.to_vec();
            closed.push(p.outline[0]);
            chart
                .draw_series(LineSeries::new(closed, BLACK.stroke_width(2)))
                .map_err(&fail)?;
        }
        pixels = p
            .markers
            .iter()
            .map(|m| chart.backend_coord(&(m.x, m.y)))
            .collect();
        root.present().map_err(&fail)?;
    }
    let with: Vec<(i32, i32, &Marker)> = pixels
        .iter()
        .zip(p.markers)
        .map(|(&(x, y), m)| (x, y, m))
        .collect();
    inject_markers(&mut svg, &with);
    Ok(svg)
}

/// Tick labels without float noise: up to 4 significant figures, no trailing zeros.
fn tick(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return "0".into();
    }
    let mag = v.abs().log10().floor() as i32;
    let decimals = (3 - mag).clamp(0, 6) as usize;
    let s = format!("{v:.decimals$}");
    let s = if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_owned()
    } else {
        s
    };
    if s == "-0" {
        "0".into()
    } else {
        s
    }
}

/// The pose map: azimuth (x) and elevation (y) of the down vector, degrees, with the six faces labelled.
pub(super) fn pose_map(markers: &[Marker]) -> Result<String, ReportError> {
    let fail = draw_err("pose map");
    let mut svg = String::new();
    let pixels: Vec<(i32, i32)>;
    {
        let root = SVGBackend::with_string(&mut svg, (980, 520)).into_drawing_area();
        root.fill(&WHITE).map_err(&fail)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(
                "Down direction of each pose in sensor axes (equirectangular)",
                (FONT, 17),
            )
            .margin(12)
            .x_label_area_size(45)
            .y_label_area_size(60)
            .build_cartesian_2d(-180.0..180.0, -90.0..90.0)
            .map_err(&fail)?;
        chart
            .configure_mesh()
            .x_desc("azimuth of down = atan2(d_y, d_x), degrees")
            .y_desc("elevation of down = asin(d_z), degrees")
            .x_labels(9)
            .y_labels(7)
            .label_style((FONT, 13))
            .axis_desc_style((FONT, 14))
            .light_line_style(RGBColor(245, 245, 245))
            .bold_line_style(RGBColor(220, 220, 220))
            .x_label_formatter(&|v| format!("{v:.0}°"))
            .y_label_formatter(&|v| format!("{v:.0}°"))
            .draw()
            .map_err(&fail)?;
        // The six faces: which sensor axis points down.
        let faces: [(&str, f64, f64); 7] = [
            ("+z down (level)", 0.0, 84.0),
            ("−z down (upside down)", 0.0, -84.0),
            ("+x down (nose down)", 0.0, 0.0),
            ("+y down (right side down)", 90.0, 0.0),
            ("−y down (left side down)", -90.0, 0.0),
            ("−x down (nose up)", 180.0, 0.0),
            ("−x down", -180.0, 0.0),
        ];
        let face_style = TextStyle::from((FONT, 13).into_font())
            .color(&RGBColor(90, 90, 90))
            .pos(plotters::style::text_anchor::Pos::new(
                plotters::style::text_anchor::HPos::Center,
                plotters::style::text_anchor::VPos::Center,
            ));
        for (i, &(label, x, y)) in faces.iter().enumerate() {
            chart
                .draw_series(std::iter::once(Cross::new(
                    (x, if y.abs() > 80.0 { y.signum() * 90.0 } else { y }),
                    6,
                    RGBColor(150, 150, 150).stroke_width(1),
                )))
                .map_err(&fail)?;
            // Labels at ±180° sit inside the plot.
            let (lx, anchor) = match i {
                5 => (178.0, plotters::style::text_anchor::HPos::Right),
                6 => (-178.0, plotters::style::text_anchor::HPos::Left),
                _ => (x, plotters::style::text_anchor::HPos::Center),
            };
            let ly = if y.abs() > 80.0 { y } else { y - 6.0 };
            let style = face_style.pos(plotters::style::text_anchor::Pos::new(
                anchor,
                plotters::style::text_anchor::VPos::Center,
            ));
            chart
                .draw_series(std::iter::once(Text::new(
                    label.to_owned(),
                    (lx, ly),
                    style,
                )))
                .map_err(&fail)?;
        }
        pixels = markers
            .iter()
            .map(|m| chart.backend_coord(&(m.x, m.y)))
            .collect();
        root.present().map_err(&fail)?;
    }
    let with: Vec<(i32, i32, &Marker)> = pixels
        .iter()
        .zip(markers)
        .map(|(&(x, y), m)| (x, y, m))
        .collect();
    inject_markers(&mut svg, &with);
    Ok(svg)
}

/// Residual per pose (x = pose index). Markers beyond the range of the used poses are drawn at the edge.
pub(super) fn residuals(
    title: &str,
    y_desc: &str,
    markers: &[Marker],
    n_poses: usize,
) -> Result<String, ReportError> {
    let fail = draw_err("residuals");
    let used_max = markers
        .iter()
        .filter(|m| !matches!(m.class, PoseClass::Rejected(_)))
        .map(|m| m.y.abs())
        .fold(0.0, f64::max);
    let lim = if used_max > 0.0 { 1.35 * used_max } else { 1.0 };
    let mut svg = String::new();
    let pixels: Vec<(i32, i32)>;
    {
        let root = SVGBackend::with_string(&mut svg, (660, 380)).into_drawing_area();
        root.fill(&WHITE).map_err(&fail)?;
        let x_max = (n_poses.max(1) as f64) - 0.5;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, (FONT, 17))
            .margin(12)
            .x_label_area_size(45)
            .y_label_area_size(80)
            .build_cartesian_2d(-0.5..x_max, -lim..lim)
            .map_err(&fail)?;
        chart
            .configure_mesh()
            .x_desc("pose index")
            .y_desc(y_desc)
            .label_style((FONT, 13))
            .axis_desc_style((FONT, 14))
            .light_line_style(RGBColor(245, 245, 245))
            .bold_line_style(RGBColor(225, 225, 225))
            .x_label_formatter(&|v| format!("{v:.0}"))
            .y_label_formatter(&|v| tick(*v))
            .draw()
            .map_err(&fail)?;
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(-0.5, 0.0), (x_max, 0.0)],
                BLACK.stroke_width(1),
            )))
            .map_err(&fail)?;
        // Stems from zero, so the sign and size read at a glance.
        chart
            .draw_series(markers.iter().map(|m| {
                let y = m.y.clamp(-lim, lim);
                let colour = match m.class {
                    PoseClass::Used => BLUE_.mix(0.5),
                    PoseClass::HeldOut => ORANGE_.mix(0.6),
                    PoseClass::Rejected(_) => RED_.mix(0.6),
                };
                PathElement::new(vec![(m.x, 0.0), (m.x, y)], colour.stroke_width(2))
            }))
            .map_err(&fail)?;
        pixels = markers
            .iter()
            .map(|m| chart.backend_coord(&(m.x, m.y.clamp(-lim, lim))))
            .collect();
        root.present().map_err(&fail)?;
    }
    let with: Vec<(i32, i32, &Marker)> = pixels
        .iter()
        .zip(markers)
        .map(|(&(x, y), m)| (x, y, m))
        .collect();
    inject_markers(&mut svg, &with);
    Ok(svg)
}

/// Residual per pose against its temperature, before (the calibration at its reference temperature, grey
/// rings) and after the temperature model (blue dots), with the calibrated range shaded.
pub(super) fn temperature_residuals(
    title: &str,
    y_desc: &str,
    points: &[(f64, f64, f64)],
    range_c: (f64, f64),
) -> Result<String, ReportError> {
    let fail = draw_err("temperature residuals");
    let x = padded(
        points.iter().map(|p| p.0).chain([range_c.0, range_c.1]),
        0.05,
    );
    // Poses at one temperature: a few degrees either side, so the axis reads in °C.
    let x = if x.end - x.start < 2.0 {
        let mid = 0.5 * (x.start + x.end);
        (mid - 2.0)..(mid + 2.0)
    } else {
        x
    };
    let lim = points
        .iter()
        .flat_map(|p| [p.1.abs(), p.2.abs()])
        .filter(|v| v.is_finite())
        .fold(0.0, f64::max);
    let lim = if lim > 0.0 { 1.15 * lim } else { 1.0 };
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (660, 380)).into_drawing_area();
        root.fill(&WHITE).map_err(&fail)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, (FONT, 17))
            .margin(12)
            .x_label_area_size(45)
            .y_label_area_size(80)
            .build_cartesian_2d(x.clone(), -lim..lim)
            .map_err(&fail)?;
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(range_c.0, -lim), (range_c.1, lim)],
                RGBColor(230, 240, 250).filled(),
            )))
            .map_err(&fail)?;
        chart
            .configure_mesh()
            .x_desc("temperature, °C")
            .y_desc(y_desc)
            .label_style((FONT, 13))
            .axis_desc_style((FONT, 14))
            .light_line_style(RGBColor(245, 245, 245))
            .bold_line_style(RGBColor(225, 225, 225))
            // Whole degrees would repeat ("23,24,24,24,25") over a span of a few °C.
            .x_label_formatter(&|v| tick(*v))
            .y_label_formatter(&|v| tick(*v))
            .draw()
            .map_err(&fail)?;
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(x.start, 0.0), (x.end, 0.0)],
                BLACK.stroke_width(1),
            )))
            .map_err(&fail)?;
        chart
            .draw_series(
                points
                    .iter()
                    .map(|p| Circle::new((p.0, p.1.clamp(-lim, lim)), 4, GREY_.stroke_width(1))),
            )
            .map_err(&fail)?
            .label("before (no temperature model)")
            .legend(|(x, y)| Circle::new((x, y), 4, GREY_.stroke_width(1)));
        chart
            .draw_series(
                points
                    .iter()
                    .map(|p| Circle::new((p.0, p.2.clamp(-lim, lim)), 3, BLUE_.filled())),
            )
            .map_err(&fail)?
            .label("after (temperature model)")
            .legend(|(x, y)| Circle::new((x, y), 3, BLUE_.filled()));
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(200, 200, 200))
            .label_font((FONT, 13))
            .draw()
            .map_err(&fail)?;
        root.present().map_err(&fail)?;
    }
    Ok(svg)
}

/// Histogram of values (the used poses' residuals).
pub(super) fn histogram(title: &str, x_desc: &str, values: &[f64]) -> Result<String, ReportError> {
    let fail = draw_err("histogram");
    let lim = values.iter().map(|v| v.abs()).fold(0.0, f64::max);
    let lim = if lim > 0.0 { 1.05 * lim } else { 1.0 };
    let bins = 15usize;
    let width = 2.0 * lim / bins as f64;
    let mut counts = vec![0usize; bins];
    for v in values.iter().filter(|v| v.is_finite()) {
        let k = (((v + lim) / width).floor().max(0.0) as usize).min(bins - 1);
        counts[k] += 1;
    }
    let top = counts.iter().copied().max().unwrap_or(0).max(1) as f64 * 1.15;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (440, 380)).into_drawing_area();
        root.fill(&WHITE).map_err(&fail)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, (FONT, 17))
            .margin(12)
            .x_label_area_size(45)
            .y_label_area_size(50)
            .build_cartesian_2d(-lim..lim, 0.0..top)
            .map_err(&fail)?;
        chart
            .configure_mesh()
            .x_desc(x_desc)
            .y_desc("poses")
            .x_labels(5)
            .label_style((FONT, 13))
            .axis_desc_style((FONT, 14))
            .light_line_style(RGBColor(245, 245, 245))
            .bold_line_style(RGBColor(225, 225, 225))
            .x_label_formatter(&|v| tick(*v))
            .y_label_formatter(&|v| format!("{v:.0}"))
            .draw()
            .map_err(&fail)?;
        chart
            .draw_series(counts.iter().enumerate().map(|(k, &c)| {
                let x0 = -lim + k as f64 * width;
                Rectangle::new(
                    [(x0 + 0.04 * width, 0.0), (x0 + 0.96 * width, c as f64)],
                    BLUE_.mix(0.75).filled(),
                )
            }))
            .map_err(&fail)?;
        root.present().map_err(&fail)?;
    }
    Ok(svg)
}

/// Heading error against reference heading, one series per roll.
pub(super) fn turntable_chart(
    title: &str,
    series: &[(f64, Vec<(f64, f64)>)],
) -> Result<String, ReportError> {
    let labelled: Vec<(String, Vec<(f64, f64)>)> = series
        .iter()
        .map(|(roll, pts)| (format!("roll {roll:.0}°"), pts.clone()))
        .collect();
    heading_chart(
        title,
        "reference heading, degrees",
        "heading error, degrees",
        &labelled,
    )
}

/// Lines (with markers) of a quantity in degrees against a heading in degrees, one per labelled series.
pub(super) fn heading_chart(
    title: &str,
    x_desc: &str,
    y_desc: &str,
    series: &[(String, Vec<(f64, f64)>)],
) -> Result<String, ReportError> {
    let fail = draw_err("heading chart");
    let lim = series
        .iter()
        .flat_map(|s| s.1.iter().map(|p| p.1.abs()))
        .fold(0.0, f64::max);
    let lim = if lim > 0.0 { 1.2 * lim } else { 1.0 };
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (660, 420)).into_drawing_area();
        root.fill(&WHITE).map_err(&fail)?;
        let mut chart: ChartContext<
            '_,
            SVGBackend<'_>,
            Cartesian2d<RangedCoordf64, RangedCoordf64>,
        > = ChartBuilder::on(&root)
            .caption(title, (FONT, 17))
            .margin(12)
            .x_label_area_size(45)
            .y_label_area_size(70)
            // Room on the right for the legend, clear of the data.
            .build_cartesian_2d(-10.0..445.0, -lim..lim)
            .map_err(&fail)?;
        chart
            .configure_mesh()
            .x_desc(x_desc)
            .y_desc(y_desc)
            .x_labels(10)
            .label_style((FONT, 13))
            .axis_desc_style((FONT, 14))
            .light_line_style(RGBColor(245, 245, 245))
            .bold_line_style(RGBColor(225, 225, 225))
            .x_label_formatter(&|v| {
                if *v > 360.0 {
                    String::new()
                } else {
                    format!("{v:.0}")
                }
            })
            .y_label_formatter(&|v| tick(*v))
            .draw()
            .map_err(&fail)?;
        for (k, (label, points)) in series.iter().enumerate() {
            let colour = SERIES[k % SERIES.len()];
            let mut sorted = points.clone();
            sorted.sort_by(|a, b| a.0.total_cmp(&b.0));
            chart
                .draw_series(LineSeries::new(sorted.clone(), colour.stroke_width(2)))
                .map_err(&fail)?
                .label(label.clone())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
                });
            chart
                .draw_series(
                    sorted
                        .iter()
                        .map(|&(x, y)| Circle::new((x, y), 4, colour.filled())),
                )
                .map_err(&fail)?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .label_font((FONT, 13))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(180, 180, 180))
            .draw()
            .map_err(&fail)?;
        root.present().map_err(&fail)?;
    }
    Ok(svg)
}

/// A small inline SVG of a marker, for legends.
pub(super) fn legend_marker(class: PoseClass) -> String {
    format!(
        r#"<svg class="key" width="14" height="14" viewBox="0 0 14 14">{}</svg>"#,
        marker_svg(class, 7, 7)
    )
}

/// A closed outline of `n` points of the ellipse `c + V·diag(√λ)·(cos t, sin t)` for the 2×2 symmetric
/// `g = V·Λ·Vᵀ`.
pub(super) fn ellipse(c: (f64, f64), g: [[f64; 2]; 2], n: usize) -> Vec<(f64, f64)> {
    let m = nalgebra::Matrix2::new(g[0][0], g[0][1], g[1][0], g[1][1]);
    let eig = m.symmetric_eigen();
    let l = eig.eigenvalues.map(|v| v.max(0.0).sqrt());
    let v = eig.eigenvectors;
    (0..n)
        .map(|k| {
            let t = std::f64::consts::TAU * k as f64 / n as f64;
            let (s, co) = t.sin_cos();
            let p = v * nalgebra::Vector2::new(l[0] * co, l[1] * s);
            (c.0 + p[0], c.1 + p[1])
        })
        .collect()
}
