//! The report's HTML: sections, tables and the charts of [`super::plots`].

use std::fmt::Write as _;

use compassd_model::pose::Pose;
use compassd_model::triad::ScalarParams;
use nalgebra::Vector3;

use super::plots::{self, esc, legend_marker, Marker, Projection};
use super::turntable::{evaluate_turntable, TurntableStation};
use super::{classify, PoseClass, RawPoint, ReportError, HOLD_OUT_EVERY, MAX_PLOTTED_SAMPLES};
use crate::calfile::{CalibrationFile, TriadSection};

const CSS: &str = r#"
body { font-family: system-ui, -apple-system, "Segoe UI", Roboto, Helvetica, Arial, sans-serif; margin: 0 auto;
  max-width: 1380px; padding: 16px 24px 48px; color: #222; background: #fafafa; line-height: 1.4; }
h1 { font-size: 26px; margin: 8px 0 4px; }
h2 { font-size: 20px; margin: 0 0 6px; border-bottom: 2px solid #1f77b4; padding-bottom: 4px; }
h3 { font-size: 16px; margin: 14px 0 6px; }
section { background: #fff; border: 1px solid #ddd; border-radius: 6px; padding: 14px 18px; margin: 18px 0; }
.meta { color: #555; margin: 0 0 8px; }
.note { background: #fff7e0; border-left: 4px solid #e6a700; padding: 6px 10px; }
.grid { display: flex; flex-wrap: wrap; gap: 10px; }
.grid svg { max-width: 100%; height: auto; border: 1px solid #eee; }
.grid3, .grid2 { display: grid; gap: 10px; }
.grid3 { grid-template-columns: repeat(3, minmax(0, 1fr)); }
.grid2 { grid-template-columns: repeat(2, minmax(0, 1fr)); }
.grid3 svg, .grid2 svg { width: 100%; height: auto; border: 1px solid #eee; }
.cards { display: flex; flex-wrap: wrap; gap: 10px; margin: 10px 0; }
.card { background: #fff; border: 1px solid #ddd; border-radius: 6px; padding: 8px 14px; min-width: 170px; }
.card .label { font-size: 12px; color: #666; }
.card .big { font-size: 22px; font-weight: 600; }
table { border-collapse: collapse; margin: 6px 0 12px; font-size: 14px; }
th, td { border: 1px solid #ddd; padding: 3px 8px; text-align: left; vertical-align: top; }
th { background: #f0f4f8; }
td.num { text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }
td.unit { color: #555; white-space: nowrap; }
.legend { font-size: 14px; color: #333; }
.legend svg.key { vertical-align: middle; margin: 0 2px 0 10px; }
.rejected td { background: #fff0f0; }
footer { color: #666; font-size: 13px; }
"#;

/// Display unit of a triad section's unit string.
fn unit_label(unit: &str) -> &str {
    match unit {
        "uT" => "µT",
        "m/s^2" => "m/s²",
        "relative" => "relative (1 = local field)",
        other => other,
    }
}

fn short_unit(unit: &str) -> &str {
    match unit {
        "uT" => "µT",
        "m/s^2" => "m/s²",
        "relative" => "rel.",
        other => other,
    }
}

fn scale_unit(unit: &str) -> String {
    match unit {
        "uT" => "counts/µT".into(),
        "m/s^2" => "counts/(m/s²)".into(),
        "relative" => "counts/(local field)".into(),
        other => format!("counts/{other}"),
    }
}

/// Decimals that show a value to the precision of its 1σ (two significant figures of σ).
fn decimals_for(sigma: f64) -> usize {
    if !(sigma.is_finite() && sigma > 0.0) {
        return 4;
    }
    (1 - sigma.log10().floor() as i32).clamp(0, 8) as usize
}

/// A numeric cell holding the exact value in `data-value`.
fn num(key: &str, v: f64, decimals: usize) -> String {
    let shown = if v.is_finite() {
        format!("{v:.decimals$}")
    } else {
        "n/a".into()
    };
    format!(r#"<td class="num" data-key="{key}" data-value="{v}">{shown}</td>"#)
}

fn opt_num(key: &str, v: Option<f64>, decimals: usize) -> String {
    match v {
        Some(v) => num(key, v, decimals),
        None => r#"<td class="num">—</td>"#.to_owned(),
    }
}

fn text_cell(key: &str, v: &str) -> String {
    format!(r#"<td data-key="{key}" data-text="{0}">{0}</td>"#, esc(v))
}

fn scalar_params(t: &TriadSection) -> ScalarParams {
    ScalarParams {
        scale: Vector3::from(t.scale),
        nonorthogonality_cos: Vector3::from(t.nonorthogonality_deg).map(|d| d.to_radians().cos()),
        bias: Vector3::from(t.bias_counts),
    }
}

/// Per-pose figures both triads share.
struct PoseView<'a> {
    pose: &'a Pose,
    index: usize,
    class: PoseClass,
    accel: Vector3<f64>,
    mag: Vector3<f64>,
    accel_residual: f64,
    mag_residual: f64,
}

fn class_text(cal: &CalibrationFile, c: PoseClass) -> String {
    match c {
        PoseClass::Used => "used".into(),
        PoseClass::HeldOut => {
            format!("used; held out of the check fit (every {HOLD_OUT_EVERY}th used pose)")
        }
        PoseClass::Rejected(r) => cal
            .rejected
            .get(r)
            .map_or("rejected".into(), |r| format!("rejected: {}", r.reason)),
    }
}

fn marker_title(cal: &CalibrationFile, v: &PoseView<'_>, extra: &str) -> String {
    format!(
        "pose {} at {:.1}–{:.1} s ({} samples), {}\n{extra}",
        v.index,
        v.pose.t_start_s,
        v.pose.t_end_s,
        v.pose.samples,
        class_text(cal, v.class)
    )
}

const PLANES: [(usize, usize, &str); 3] = [(0, 1, "xy"), (0, 2, "xz"), (1, 2, "yz")];
const AXES: [&str; 3] = ["x", "y", "z"];

struct TriadView<'a> {
    name: &'a str,
    prefix: &'a str,
    section: &'a TriadSection,
    q: f64,
    raw_poses: Vec<Vector3<f64>>,
    corrected_poses: Vec<Vector3<f64>>,
    raw_samples: Vec<Vector3<f64>>,
    corrected_samples: Vec<Vector3<f64>>,
}

fn projections(
    cal: &CalibrationFile,
    views: &[PoseView<'_>],
    t: &TriadView<'_>,
) -> Result<String, ReportError> {
    let unit = short_unit(&t.section.unit);
    let n = scalar_params(t.section).sensitivity();
    let b = Vector3::from(t.section.bias_counts);
    let mut out = String::new();
    for corrected in [false, true] {
        let _ = write!(
            out,
            "<h3>{} {}</h3><div class=\"grid3\">",
            t.name,
            if corrected {
                format!(
                    "corrected, u = C·(y − b), {} — circle: |u| = Q = {:.4} {unit}",
                    unit_label(&t.section.unit),
                    t.q
                )
            } else {
                "raw, counts — ellipse: outline of the fitted ellipsoid y = b + S·T·v, |v| = Q"
                    .to_owned()
            }
        );
        for &(i, j, plane) in &PLANES {
            let (pts, samples) = if corrected {
                (&t.corrected_poses, &t.corrected_samples)
            } else {
                (&t.raw_poses, &t.raw_samples)
            };
            let dots: Vec<(f64, f64)> = samples.iter().map(|s| (s[i], s[j])).collect();
            let markers: Vec<Marker> = views
                .iter()
                .zip(pts)
                .map(|(v, p)| Marker {
                    x: p[i],
                    y: p[j],
                    class: v.class,
                    index: v.index,
                    title: marker_title(
                        cal,
                        v,
                        &format!(
                            "{} ({:.4}, {:.4}, {:.4}) {}",
                            if corrected { "corrected" } else { "raw" },
                            p.x,
                            p.y,
                            p.z,
                            if corrected { unit } else { "counts" }
                        ),
                    ),
                })
                .collect();
            let outline = if corrected {
                plots::ellipse((0.0, 0.0), [[t.q * t.q, 0.0], [0.0, t.q * t.q]], 180)
            } else {
                let a = |r: usize| n.row(r).transpose();
                let (ai, aj) = (a(i), a(j));
                let q2 = t.q * t.q;
                plots::ellipse(
                    (b[i], b[j]),
                    [
                        [q2 * ai.dot(&ai), q2 * ai.dot(&aj)],
                        [q2 * aj.dot(&ai), q2 * aj.dot(&aj)],
                    ],
                    180,
                )
            };
            let (xu, yu) = if corrected {
                (
                    format!("{}{} ({unit})", t.prefix, AXES[i]),
                    format!("{}{} ({unit})", t.prefix, AXES[j]),
                )
            } else {
                (
                    format!("{}{} (counts)", t.prefix, AXES[i]),
                    format!("{}{} (counts)", t.prefix, AXES[j]),
                )
            };
            out.push_str(&plots::projection(&Projection {
                title: format!(
                    "{} {}, {plane}",
                    t.name,
                    if corrected { "corrected" } else { "raw" }
                ),
                x_desc: xu,
                y_desc: yu,
                dots: &dots,
                markers: &markers,
                outline: &outline,
            })?);
        }
        out.push_str("</div>");
    }
    Ok(out)
}

/// The marker legend; with the number of samples drawn for the projections.
fn legend(samples: Option<usize>) -> String {
    let dots = samples.map_or(String::new(), |n| {
        format!(
            " — small grey dots: {n} raw samples (at most {MAX_PLOTTED_SAMPLES}); black line: the fit"
        )
    });
    format!(
        "<p class=\"legend\">{} used pose {} held-out pose (used; also left out of the check fit) {} rejected pose\
         {dots}. Hover a marker for the pose's details.</p>",
        legend_marker(PoseClass::Used),
        legend_marker(PoseClass::HeldOut),
        legend_marker(PoseClass::Rejected(0)),
    )
}

fn parameter_tables(cal: &CalibrationFile) -> String {
    let mut s = String::new();
    let (a, m) = (&cal.accel, &cal.mag);
    let _ = write!(
        s,
        "<h3>Paper form (eq. 2): y = S·T·M·u + b</h3><table id=\"param-table\"><tr><th>parameter</th>\
         <th>accelerometer</th><th>±1σ</th><th>unit</th><th>magnetometer</th><th>±1σ</th><th>unit</th></tr>"
    );
    let rows: [(&str, usize, usize); 9] = [
        ("scale S<sub>x</sub>", 0, 0),
        ("scale S<sub>y</sub>", 0, 1),
        ("scale S<sub>z</sub>", 0, 2),
        ("α = ∠(x, y)", 1, 0),
        ("β = ∠(x, z)", 1, 1),
        ("γ = ∠(y, z)", 1, 2),
        ("bias b<sub>x</sub>", 2, 0),
        ("bias b<sub>y</sub>", 2, 1),
        ("bias b<sub>z</sub>", 2, 2),
    ];
    for (label, kind, k) in rows {
        let _ = write!(s, "<tr><th>{label}</th>");
        for (prefix, t) in [("accel", a), ("mag", m)] {
            let (name, v, sigma, unit) = match kind {
                0 => ("scale", t.scale[k], t.sigma.scale[k], scale_unit(&t.unit)),
                1 => (
                    "angle",
                    t.nonorthogonality_deg[k],
                    t.sigma.nonorthogonality_deg[k],
                    "degrees (90 = orthogonal)".to_owned(),
                ),
                _ => (
                    "bias",
                    t.bias_counts[k],
                    t.sigma.bias_counts[k],
                    "counts".to_owned(),
                ),
            };
            let d = decimals_for(sigma);
            let _ = write!(
                s,
                "{}{}<td class=\"unit\">{unit}</td>",
                num(&format!("{prefix}.{name}.{k}"), v, d),
                num(
                    &format!("{prefix}.{name}.{k}.sigma"),
                    sigma,
                    decimals_for(sigma / 10.0).min(d + 1)
                )
            );
        }
        s.push_str("</tr>");
    }
    s.push_str("</table>");

    let _ = write!(
        s,
        "<h3>Matrix form: u = C·(y − b) (magnetometer C includes the alignment into body axes)</h3><table id=\"matrix-table\">\
         <tr><th>row</th><th colspan=\"3\">accelerometer C, m/s² per count</th><th colspan=\"3\">magnetometer C, {} per count</th></tr>",
        short_unit(&m.unit)
    );
    for (r, axis) in AXES.iter().enumerate() {
        let _ = write!(s, "<tr><th>{axis}</th>");
        for (prefix, t) in [("accel", a), ("mag", m)] {
            for c in 0..3 {
                // `+ 0.0` shows an exact zero as 0, never -0.
                let v = t.correction_matrix[r][c] + 0.0;
                let _ = write!(s, "<td class=\"num\" data-key=\"{prefix}.c.{r}.{c}\" data-value=\"{v}\">{v:.6e}</td>");
            }
        }
        s.push_str("</tr>");
    }
    s.push_str("</table>");

    let al = &cal.alignment;
    let _ = write!(
        s,
        "<h3>Alignment of the magnetometer to the accelerometer (eq. 4), dip and heading</h3><table id=\"alignment-table\">\
         <tr><th>quantity</th><th>value</th><th>±1σ</th><th>unit</th></tr>"
    );
    for (k, label) in ["φ", "θ", "ψ"].iter().enumerate() {
        let sd = al.misalignment_sigma_deg[k];
        let d = decimals_for(sd);
        let _ = write!(
            s,
            "<tr><th>{label}</th>{}{}<td class=\"unit\">degrees</td></tr>",
            num(&format!("alignment.angle.{k}"), al.misalignment_deg[k], d),
            num(&format!("alignment.angle.{k}.sigma"), sd, d + 1)
        );
    }
    let d = decimals_for(al.dip_sigma_deg);
    let _ = write!(
        s,
        "<tr><th>dip (from the calibration)</th>{}{}<td class=\"unit\">degrees</td></tr>",
        num("alignment.dip", al.dip_deg, d),
        num("alignment.dip.sigma", al.dip_sigma_deg, d + 1)
    );
    let _ = write!(
        s,
        "<tr><th>dip predicted by the WMM</th>{}<td></td><td class=\"unit\">degrees</td></tr>",
        opt_num("conditions.wmm_dip", cal.conditions.wmm_dip_deg, 3)
    );
    let q = &cal.quality;
    let _ = write!(
        s,
        "<tr><th>RMS of the poses' dip about the dip</th>{}<td></td><td class=\"unit\">degrees</td></tr>\
         <tr><th>predicted heading error (1σ), level</th>{}<td></td><td class=\"unit\">degrees</td></tr>\
         <tr><th>predicted heading error (1σ), level and ±30° roll/pitch</th>{}<td></td><td class=\"unit\">degrees</td></tr>\
         <tr><th>method</th>{}<td></td><td></td></tr></table>",
        num("quality.dip_rms", q.dip_rms_residual_deg, 4),
        num("quality.heading_error_level", q.predicted_heading_error_level_deg, 4),
        num("quality.heading_error", q.predicted_heading_error_deg, 4),
        text_cell("alignment.method", &al.method)
    );

    let _ = write!(
        s,
        "<h3>Quality</h3><table id=\"quality-table\"><tr><th>figure</th><th>accelerometer</th><th>magnetometer</th></tr>"
    );
    let (qa, qm) = (&q.accel, &q.mag);
    let (ua, um) = (short_unit(&a.unit), short_unit(&m.unit));
    let rows: [(&str, &str, f64, f64, usize, String, String); 7] = [
        (
            "Q (reference magnitude)",
            "reference",
            qa.reference,
            qm.reference,
            5,
            ua.to_owned(),
            um.to_owned(),
        ),
        (
            "RMS of |u| − Q",
            "rms",
            qa.rms_residual,
            qm.rms_residual,
            5,
            ua.to_owned(),
            um.to_owned(),
        ),
        (
            "RMS of |u| − Q, % of Q",
            "rms_pct",
            qa.rms_residual_pct,
            qm.rms_residual_pct,
            4,
            "%".into(),
            "%".into(),
        ),
        (
            "largest ||u| − Q|",
            "max",
            qa.max_residual,
            qm.max_residual,
            5,
            ua.to_owned(),
            um.to_owned(),
        ),
        (
            "χ² per degree of freedom",
            "chi2",
            qa.chi2_reduced,
            qm.chi2_reduced,
            2,
            String::new(),
            String::new(),
        ),
        (
            "condition number",
            "condition",
            qa.condition_number,
            qm.condition_number,
            1,
            String::new(),
            String::new(),
        ),
        (
            "held-out poses",
            "held_out_poses",
            qa.held_out_poses as f64,
            qm.held_out_poses as f64,
            0,
            String::new(),
            String::new(),
        ),
    ];
    for (label, key, va, vm, d, ua, um) in rows {
        let _ = write!(
            s,
            "<tr><th>{label}</th>{}{}</tr>",
            num(&format!("quality.accel.{key}"), va, d).replace("</td>", &format!(" {ua}</td>")),
            num(&format!("quality.mag.{key}"), vm, d).replace("</td>", &format!(" {um}</td>")),
        );
    }
    let _ = write!(
        s,
        "<tr><th>held-out RMS of |u| − Q</th>{}{}</tr></table>",
        opt_num("quality.accel.held_out_rms", qa.held_out_rms, 5)
            .replace("</td>", &format!(" {ua}</td>")),
        opt_num("quality.mag.held_out_rms", qm.held_out_rms, 5)
            .replace("</td>", &format!(" {um}</td>")),
    );

    let c = &cal.conditions;
    let _ = write!(
        s,
        "<h3>Conditions</h3><table id=\"conditions-table\"><tr><th>item</th><th>value</th><th>unit</th></tr>\
         <tr><th>calibration id</th>{}<td></td></tr>\
         <tr><th>created</th>{}<td>UTC</td></tr>\
         <tr><th>source</th>{}<td></td></tr>\
         <tr><th>Q₁ (gravity)</th>{}<td class=\"unit\">m/s²</td></tr>\
         <tr><th>Q₂ (field)</th>{}<td class=\"unit\">µT</td></tr>\
         <tr><th>field source</th>{}<td></td></tr>\
         <tr><th>relative field (unit = local field)</th>{}<td></td></tr>\
         <tr><th>latitude</th>{}<td class=\"unit\">degrees N</td></tr>\
         <tr><th>longitude</th>{}<td class=\"unit\">degrees E</td></tr>\
         <tr><th>altitude</th>{}<td class=\"unit\">m (WGS 84)</td></tr>\
         <tr><th>date (WMM)</th>{}<td></td></tr>\
         <tr><th>declination</th>{}<td class=\"unit\">degrees E</td></tr>\
         <tr><th>poses found</th>{}<td></td></tr>\
         <tr><th>poses used</th>{}<td></td></tr>\
         <tr><th>poses rejected</th>{}<td></td></tr></table>",
        text_cell("id", &cal.id),
        text_cell("created_utc", &cal.created_utc),
        text_cell("conditions.source", &c.source),
        num("conditions.gravity", c.gravity_mps2, 5),
        opt_num("conditions.field", c.field_ut, 3),
        text_cell("conditions.field_source", &c.field_source),
        text_cell("relative_field", if cal.relative_field { "yes" } else { "no" }),
        opt_num("conditions.latitude", c.latitude_deg, 5),
        opt_num("conditions.longitude", c.longitude_deg, 5),
        opt_num("conditions.altitude", c.altitude_m, 1),
        text_cell("conditions.date", c.date.as_deref().unwrap_or("—")),
        opt_num("conditions.declination", c.declination_deg, 3),
        num("conditions.poses_total", c.poses_total as f64, 0),
        num("conditions.poses_used", c.poses_used as f64, 0),
        num("conditions.poses_rejected", cal.rejected.len() as f64, 0),
    );
    s
}

fn rejected_table(cal: &CalibrationFile) -> String {
    if cal.rejected.is_empty() {
        return "<p>No pose was rejected.</p>".into();
    }
    let mut s = String::from(
        "<table id=\"rejected-table\"><tr><th>pose</th><th>start, s</th><th>criterion</th><th>residual</th><th>reason</th></tr>",
    );
    for r in &cal.rejected {
        let unit = match r.criterion.as_str() {
            "gravity_magnitude" => "m/s²",
            "field_magnitude" => short_unit(&cal.mag.unit),
            "dip" => "degrees",
            _ => "",
        };
        let _ = write!(
            s,
            "<tr class=\"rejected\" data-pose=\"{}\">{}{}{}{}{}</tr>",
            r.pose_index,
            num("rejected.pose_index", r.pose_index as f64, 0),
            num("rejected.t_start", r.t_start_s, 2),
            text_cell("rejected.criterion", &r.criterion),
            num("rejected.residual", r.residual, 4).replace("</td>", &format!(" {unit}</td>")),
            text_cell("rejected.reason", &r.reason),
        );
    }
    s.push_str("</table>");
    s
}

fn turntable_section(
    cal: &CalibrationFile,
    stations: &[TurntableStation],
) -> Result<String, ReportError> {
    let ev = evaluate_turntable(cal, stations);
    let series = |after: bool| -> Vec<(f64, Vec<(f64, f64)>)> {
        ev.per_roll
            .iter()
            .map(|r| {
                let pts = ev
                    .points
                    .iter()
                    .filter(|p| (p.station.ref_roll_deg * 10.0).round() / 10.0 == r.roll_deg)
                    .filter_map(|p| {
                        let e = if after {
                            p.error_after_deg
                        } else {
                            p.error_before_deg
                        };
                        e.map(|e| (p.station.ref_heading_deg, e))
                    })
                    .collect();
                (r.roll_deg, pts)
            })
            .collect()
    };
    let mut s = String::from(
        "<section id=\"turntable\"><h2>Turntable: heading error against the reference</h2>\
         <p>Each station's readings are averaged, then heading = tilt-compensated magnetic heading. \
         <b>Before</b>: counts divided by the nominal scale (",
    );
    let _ = write!(
        s,
        "{:.2} counts/(m/s²), {:.1} counts/µT), no bias, no alignment. <b>After</b>: this calibration's matrix form. \
         Error = measured − reference, degrees (as in the paper's Figs. 4 and 5).</p><div class=\"grid2\">",
        compassd_model::truth::NOMINAL_ACCEL_COUNTS_PER_MPS2,
        compassd_model::truth::NOMINAL_MAG_COUNTS_PER_UT
    );
    s.push_str(&plots::turntable_chart(
        "Before calibration (nominal scale)",
        &series(false),
    )?);
    s.push_str(&plots::turntable_chart("After calibration", &series(true))?);
    s.push_str(
        "</div><table id=\"turntable-table\"><tr><th>roll, degrees</th><th>stations</th><th>RMS before, degrees</th>\
         <th>max before, degrees</th><th>RMS after, degrees</th><th>max after, degrees</th></tr>",
    );
    for (k, r) in ev.per_roll.iter().enumerate() {
        let _ = write!(
            s,
            "<tr>{}{}{}{}{}{}</tr>",
            num(&format!("turntable.{k}.roll"), r.roll_deg, 1),
            num(&format!("turntable.{k}.stations"), r.stations as f64, 0),
            num(&format!("turntable.{k}.rms_before"), r.rms_before_deg, 2),
            num(&format!("turntable.{k}.max_before"), r.max_before_deg, 2),
            num(&format!("turntable.{k}.rms_after"), r.rms_after_deg, 3),
            num(&format!("turntable.{k}.max_after"), r.max_after_deg, 3),
        );
    }
    let _ = write!(
        s,
        "<tr><th>all</th>{}{}{}{}{}</tr></table></section>",
        num("turntable.stations", stations.len() as f64, 0),
        num("turntable.rms_before", ev.rms_before_deg, 2),
        num("turntable.max_before", ev.max_before_deg, 2),
        num("turntable.rms_after", ev.rms_after_deg, 3),
        num("turntable.max_after", ev.max_after_deg, 3),
    );
    Ok(s)
}

fn card(label: &str, key: &str, v: f64, decimals: usize, unit: &str) -> String {
    format!(
        "<div class=\"card\"><div class=\"label\">{label}</div><div class=\"big\" data-key=\"{key}\" data-value=\"{v}\">{v:.decimals$} <small>{unit}</small></div></div>"
    )
}

pub(super) fn render(
    cal: &CalibrationFile,
    poses: &[Pose],
    samples: &[RawPoint],
    turntable: Option<&[TurntableStation]>,
) -> Result<String, ReportError> {
    let corrector = cal.corrector();
    let classes = classify(cal, poses.len());
    let (qa, qm) = (cal.quality.accel.reference, cal.quality.mag.reference);
    let views: Vec<PoseView<'_>> = poses
        .iter()
        .zip(&classes)
        .enumerate()
        .map(|(index, (pose, &class))| {
            let accel = corrector.accel(&pose.accel);
            let mag = corrector.mag(&pose.mag);
            PoseView {
                pose,
                index,
                class,
                accel,
                mag,
                accel_residual: accel.norm() - qa,
                mag_residual: mag.norm() - qm,
            }
        })
        .collect();
    let (ua, um) = (short_unit(&cal.accel.unit), short_unit(&cal.mag.unit));

    let mut h = String::new();
    let _ = write!(
        h,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\
         <meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\
         <title>compassd calibration report {}</title><style>{CSS}</style></head><body>\
         <header id=\"summary\"><h1>compassd calibration report</h1>\
         <p class=\"meta\">calibration <b data-key=\"id\">{}</b>, created {} UTC, from <code>{}</code></p>",
        esc(&cal.id),
        esc(&cal.id),
        esc(&cal.created_utc),
        esc(&cal.conditions.source)
    );
    if cal.relative_field {
        h.push_str(
            "<p class=\"note\">The local field was not given, so the magnetometer calibration is <b>relative</b>: \
             field values are in units of the local field (Q₂ = 1); headings are not affected.</p>",
        );
    }
    let q = &cal.quality;
    let _ = write!(
        h,
        "<div class=\"cards\"><div class=\"card\"><div class=\"label\">poses used / found</div><div class=\"big\">{} / {}</div></div>\
         <div class=\"card\"><div class=\"label\">poses rejected</div><div class=\"big\">{}</div></div>{}{}{}{}</div></header>",
        cal.conditions.poses_used,
        cal.conditions.poses_total,
        cal.rejected.len(),
        card("accelerometer |u| − Q RMS", "card.accel_rms", q.accel.rms_residual, 4, ua),
        card("magnetometer |u| − Q RMS", "card.mag_rms", q.mag.rms_residual, 4, um),
        card("predicted heading error 1σ (level, ±30° tilt)", "card.heading_error", q.predicted_heading_error_deg, 3, "°"),
        card("dip", "card.dip", cal.alignment.dip_deg, 2, "°"),
    );

    let triads = [
        TriadView {
            name: "Magnetometer",
            prefix: "m",
            section: &cal.mag,
            q: qm,
            raw_poses: poses.iter().map(|p| p.mag).collect(),
            corrected_poses: views.iter().map(|v| v.mag).collect(),
            raw_samples: samples.iter().map(|s| s.mag).collect(),
            corrected_samples: samples.iter().map(|s| corrector.mag(&s.mag)).collect(),
        },
        TriadView {
            name: "Accelerometer",
            prefix: "a",
            section: &cal.accel,
            q: qa,
            raw_poses: poses.iter().map(|p| p.accel).collect(),
            corrected_poses: views.iter().map(|v| v.accel).collect(),
            raw_samples: samples.iter().map(|s| s.accel).collect(),
            corrected_samples: samples.iter().map(|s| corrector.accel(&s.accel)).collect(),
        },
    ];
    for (t, id) in triads
        .iter()
        .zip(["field-projections", "accel-projections"])
    {
        let _ = write!(
            h,
            "<section id=\"{id}\"><h2>{} readings in three projections</h2>{}",
            t.name,
            legend(Some(samples.len()))
        );
        h.push_str(&projections(cal, &views, t)?);
        h.push_str("</section>");
    }

    // Pose map.
    let map_markers: Vec<Marker> = views
        .iter()
        .filter_map(|v| {
            let d = (-v.accel).try_normalize(1e-300)?;
            Some(Marker {
                x: d.y.atan2(d.x).to_degrees(),
                y: d.z.clamp(-1.0, 1.0).asin().to_degrees(),
                class: v.class,
                index: v.index,
                title: marker_title(
                    cal,
                    v,
                    &format!("down = ({:.3}, {:.3}, {:.3}) in sensor axes", d.x, d.y, d.z),
                ),
            })
        })
        .collect();
    let _ = write!(
        h,
        "<section id=\"pose-map\"><h2>Poses on the sphere</h2>\
         <p>Where gravity pointed in each pose: the down vector d = −a/|a| of the corrected accelerometer, in sensor \
         axes. Well-spread poses cover the whole map; the labels mark the six faces.</p>{}<div class=\"grid\">{}</div></section>",
        legend(None),
        plots::pose_map(&map_markers)?
    );
    let _ = write!(
        h,
        "<section id=\"rejected-poses\"><h2>Rejected poses</h2>{}</section>",
        rejected_table(cal)
    );

    // Residuals.
    let res_markers = |accel: bool| -> Vec<Marker> {
        views
            .iter()
            .map(|v| {
                let (r, unit) = if accel {
                    (v.accel_residual, ua)
                } else {
                    (v.mag_residual, um)
                };
                Marker {
                    x: v.index as f64,
                    y: r,
                    class: v.class,
                    index: v.index,
                    title: marker_title(cal, v, &format!("|u| − Q = {r:+.5} {unit}")),
                }
            })
            .collect()
    };
    let used = |accel: bool| -> Vec<f64> {
        views
            .iter()
            .filter(|v| !matches!(v.class, PoseClass::Rejected(_)))
            .map(|v| {
                if accel {
                    v.accel_residual
                } else {
                    v.mag_residual
                }
            })
            .collect()
    };
    let _ = write!(
        h,
        "<section id=\"residuals\"><h2>Residuals |u| − Q per pose</h2>\
         <p>The paper's constraint: a corrected vector has the reference magnitude Q. Rejected poses off the scale of \
         the used ones are drawn at the edge (hover for the value). Histograms: used poses only.</p>{}\
         <div class=\"grid\">{}{}</div><div class=\"grid\">{}{}</div></section>",
        legend(None),
        plots::residuals(
            "Accelerometer |u| − Q per pose",
            &format!("|u| − Q, {ua}"),
            &res_markers(true),
            poses.len()
        )?,
        plots::histogram("Accelerometer |u| − Q, used poses", &format!("|u| − Q, {ua}"), &used(true))?,
        plots::residuals(
            "Magnetometer |u| − Q per pose",
            &format!("|u| − Q, {um}"),
            &res_markers(false),
            poses.len()
        )?,
        plots::histogram("Magnetometer |u| − Q, used poses", &format!("|u| − Q, {um}"), &used(false))?,
    );

    let _ = write!(
        h,
        "<section id=\"parameters\"><h2>Parameters</h2>{}</section>",
        parameter_tables(cal)
    );
    if let Some(stations) = turntable {
        h.push_str(&turntable_section(cal, stations)?);
    }
    let _ = writeln!(
        h,
        "<footer>Written by compassd {}. Units: accelerometer m/s², magnetometer {}, raw readings counts, angles degrees. \
         The numbers are the calibration file's; data-value attributes hold them exactly.</footer></body></html>",
        env!("CARGO_PKG_VERSION"),
        unit_label(&cal.mag.unit)
    );
    Ok(h)
}
