//! The report's HTML: sections, tables and the charts of [`super::plots`].

use compassd_model::pose::Pose;
use compassd_model::triad::ScalarParams;
use maud::{html, Markup, PreEscaped, DOCTYPE};
use nalgebra::Vector3;

use super::plots::{self, legend_marker, Marker, Projection};
use super::turntable::{evaluate_turntable, TurntableStation};
use super::{classify, PoseClass, RawPoint, ReportError, HOLD_OUT_EVERY, MAX_PLOTTED_SAMPLES};
use compassd_core::calfile::{CalibrationFile, TriadSection};
use compassd_core::offline::TemperatureHeadingErrors;
use compassd_model::temperature_error::{HEADINGS, TILT_DEG};
use compassd_model::temperature_model::corrector_at_temperature;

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

/// A number as a cell shows it: `decimals` places, `n/a` when not finite.
fn shown(v: f64, decimals: usize) -> String {
    if v.is_finite() {
        format!("{v:.decimals$}")
    } else {
        "n/a".into()
    }
}

/// A numeric cell holding the exact value in `data-value`.
fn num(key: &str, v: f64, decimals: usize) -> Markup {
    html! { td.num data-key=(key) data-value=(v) { (shown(v, decimals)) } }
}

/// A numeric cell with its unit after the number.
fn num_unit(key: &str, v: f64, decimals: usize, unit: &str) -> Markup {
    html! { td.num data-key=(key) data-value=(v) { (shown(v, decimals)) " " (unit) } }
}

fn opt_num(key: &str, v: Option<f64>, decimals: usize) -> Markup {
    match v {
        Some(v) => num(key, v, decimals),
        None => html! { td.num { "—" } },
    }
}

fn opt_num_unit(key: &str, v: Option<f64>, decimals: usize, unit: &str) -> Markup {
    match v {
        Some(v) => num_unit(key, v, decimals, unit),
        None => html! { td.num { "— " (unit) } },
    }
}

fn text_cell(key: &str, v: &str) -> Markup {
    html! { td data-key=(key) data-text=(v) { (v) } }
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
) -> Result<Markup, ReportError> {
    let unit = short_unit(&t.section.unit);
    let n = scalar_params(t.section).sensitivity();
    let b = Vector3::from(t.section.bias_counts);
    let mut blocks = Vec::new();
    for corrected in [false, true] {
        let heading = if corrected {
            format!(
                "corrected, u = C·(y − b), {} — circle: |u| = Q = {:.4} {unit}",
                unit_label(&t.section.unit),
                t.q
            )
        } else {
            "raw, counts — ellipse: outline of the fitted ellipsoid y = b + S·T·v, |v| = Q"
                .to_owned()
        };
        let mut charts = Vec::new();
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
            charts.push(plots::projection(&Projection {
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
        blocks.push(html! {
            h3 { (t.name) " " (heading) }
            div.grid3 { @for c in &charts { (PreEscaped(c)) } }
        });
    }
    Ok(html! { @for b in &blocks { (b) } })
}

/// The marker legend; with the number of samples drawn for the projections.
fn legend(samples: Option<usize>) -> Markup {
    let dots = samples.map_or(String::new(), |n| {
        format!(
            " — small grey dots: {n} raw samples (at most {MAX_PLOTTED_SAMPLES}); black line: the fit"
        )
    });
    html! {
        p.legend {
            (PreEscaped(legend_marker(PoseClass::Used))) " used pose "
            (PreEscaped(legend_marker(PoseClass::HeldOut)))
            " held-out pose (used; also left out of the check fit) "
            (PreEscaped(legend_marker(PoseClass::Rejected(0)))) " rejected pose"
            (dots) ". Hover a marker for the pose's details."
        }
    }
}

/// The calibration file's numbers: the paper's form, the matrix form, the alignment, the quality figures and
/// the conditions.
fn parameter_tables(cal: &CalibrationFile) -> Markup {
    html! {
        (paper_form_table(cal))
        (matrix_table(cal))
        (alignment_table(cal))
        (quality_table(cal))
        (conditions_table(cal))
    }
}

/// Eq. 2's parameters of both triads with their 1σ.
fn paper_form_table(cal: &CalibrationFile) -> Markup {
    let (a, m) = (&cal.accel, &cal.mag);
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
    let param_cells = |kind: usize, k: usize, prefix: &str, t: &TriadSection| -> Markup {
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
        html! {
            (num(&format!("{prefix}.{name}.{k}"), v, d))
            (num(
                &format!("{prefix}.{name}.{k}.sigma"),
                sigma,
                decimals_for(sigma / 10.0).min(d + 1)
            ))
            td.unit { (unit) }
        }
    };
    html! {
        h3 { "Paper form (eq. 2): y = S·T·M·u + b" }
        table #param-table {
            tr {
                th { "parameter" } th { "accelerometer" } th { "±1σ" } th { "unit" }
                th { "magnetometer" } th { "±1σ" } th { "unit" }
            }
            @for (label, kind, k) in rows {
                tr {
                    th { (PreEscaped(label)) }
                    (param_cells(kind, k, "accel", a))
                    (param_cells(kind, k, "mag", m))
                }
            }
        }
    }
}

/// The correction matrices `C` of `u = C·(y − b)`.
fn matrix_table(cal: &CalibrationFile) -> Markup {
    let (a, m) = (&cal.accel, &cal.mag);
    html! {
        h3 { "Matrix form: u = C·(y − b) (magnetometer C includes the alignment into body axes)" }
        table #matrix-table {
            tr {
                th { "row" }
                th colspan="3" { "accelerometer C, m/s² per count" }
                th colspan="3" { "magnetometer C, " (short_unit(&m.unit)) " per count" }
            }
            @for (r, axis) in AXES.iter().enumerate() {
                tr {
                    th { (axis) }
                    @for (prefix, t) in [("accel", a), ("mag", m)] {
                        @for col in 0..3 {
                            // `+ 0.0` shows an exact zero as 0, never -0.
                            @let v = t.correction_matrix[r][col] + 0.0;
                            td.num data-key=(format!("{prefix}.c.{r}.{col}")) data-value=(v) {
                                (format!("{v:.6e}"))
                            }
                        }
                    }
                }
            }
        }
    }
}

/// The magnetometer's alignment to the accelerometer (eq. 4), the dip and the predicted heading error.
fn alignment_table(cal: &CalibrationFile) -> Markup {
    let al = &cal.alignment;
    let q = &cal.quality;
    let c = &cal.conditions;
    let dip_d = decimals_for(al.dip_sigma_deg);
    html! {
        h3 { "Alignment of the magnetometer to the accelerometer (eq. 4), dip and heading" }
        table #alignment-table {
            tr { th { "quantity" } th { "value" } th { "±1σ" } th { "unit" } }
            @for (k, label) in ["φ", "θ", "ψ"].iter().enumerate() {
                @let sd = al.misalignment_sigma_deg[k];
                @let d = decimals_for(sd);
                tr {
                    th { (label) }
                    (num(&format!("alignment.angle.{k}"), al.misalignment_deg[k], d))
                    (num(&format!("alignment.angle.{k}.sigma"), sd, d + 1))
                    td.unit { "degrees" }
                }
            }
            tr {
                th { "dip (from the calibration)" }
                (num("alignment.dip", al.dip_deg, dip_d))
                (num("alignment.dip.sigma", al.dip_sigma_deg, dip_d + 1))
                td.unit { "degrees" }
            }
            tr {
                th { "dip predicted by the WMM" }
                (opt_num("conditions.wmm_dip", c.wmm_dip_deg, 3))
                td {} td.unit { "degrees" }
            }
            tr {
                th { "RMS of the poses' dip about the dip" }
                (num("quality.dip_rms", q.dip_rms_residual_deg, 4))
                td {} td.unit { "degrees" }
            }
            tr {
                th { "predicted heading error (1σ), level" }
                (num("quality.heading_error_level", q.predicted_heading_error_level_deg, 4))
                td {} td.unit { "degrees" }
            }
            tr {
                th { "predicted heading error (1σ), level and ±30° roll/pitch" }
                (num("quality.heading_error", q.predicted_heading_error_deg, 4))
                td {} td.unit { "degrees" }
            }
            tr { th { "method" } (text_cell("alignment.method", &al.method)) td {} td {} }
        }
    }
}

/// Both triads' fit quality.
fn quality_table(cal: &CalibrationFile) -> Markup {
    let (a, m) = (&cal.accel, &cal.mag);
    let q = &cal.quality;
    let (qa, qm) = (&q.accel, &q.mag);
    let (ua, um) = (short_unit(&a.unit), short_unit(&m.unit));
    let quality_rows: [(&str, &str, f64, f64, usize, &str, &str); 7] = [
        (
            "Q (reference magnitude)",
            "reference",
            qa.reference,
            qm.reference,
            5,
            ua,
            um,
        ),
        (
            "RMS of |u| − Q",
            "rms",
            qa.rms_residual,
            qm.rms_residual,
            5,
            ua,
            um,
        ),
        (
            "RMS of |u| − Q, % of Q",
            "rms_pct",
            qa.rms_residual_pct,
            qm.rms_residual_pct,
            4,
            "%",
            "%",
        ),
        (
            "largest ||u| − Q|",
            "max",
            qa.max_residual,
            qm.max_residual,
            5,
            ua,
            um,
        ),
        (
            "χ² per degree of freedom",
            "chi2",
            qa.chi2_reduced,
            qm.chi2_reduced,
            2,
            "",
            "",
        ),
        (
            "condition number",
            "condition",
            qa.condition_number,
            qm.condition_number,
            1,
            "",
            "",
        ),
        (
            "held-out poses",
            "held_out_poses",
            qa.held_out_poses as f64,
            qm.held_out_poses as f64,
            0,
            "",
            "",
        ),
    ];
    html! {
        h3 { "Quality" }
        table #quality-table {
            tr { th { "figure" } th { "accelerometer" } th { "magnetometer" } }
            @for (label, key, va, vm, d, ua, um) in quality_rows {
                tr {
                    th { (label) }
                    (num_unit(&format!("quality.accel.{key}"), va, d, ua))
                    (num_unit(&format!("quality.mag.{key}"), vm, d, um))
                }
            }
            tr {
                th { "held-out RMS of |u| − Q" }
                (opt_num_unit("quality.accel.held_out_rms", qa.held_out_rms, 5, ua))
                (opt_num_unit("quality.mag.held_out_rms", qm.held_out_rms, 5, um))
            }
        }
    }
}

/// Where, when and from what the calibration was made.
fn conditions_table(cal: &CalibrationFile) -> Markup {
    let c = &cal.conditions;
    html! {
        h3 { "Conditions" }
        table #conditions-table {
            tr { th { "item" } th { "value" } th { "unit" } }
            tr { th { "calibration id" } (text_cell("id", &cal.id)) td {} }
            tr { th { "created" } (text_cell("created_utc", &cal.created_utc)) td { "UTC" } }
            tr { th { "source" } (text_cell("conditions.source", &c.source)) td {} }
            tr { th { "Q₁ (gravity)" } (num("conditions.gravity", c.gravity_mps2, 5)) td.unit { "m/s²" } }
            tr { th { "Q₂ (field)" } (opt_num("conditions.field", c.field_ut, 3)) td.unit { "µT" } }
            tr { th { "field source" } (text_cell("conditions.field_source", &c.field_source)) td {} }
            tr {
                th { "relative field (unit = local field)" }
                (text_cell("relative_field", if cal.relative_field { "yes" } else { "no" }))
                td {}
            }
            tr { th { "latitude" } (opt_num("conditions.latitude", c.latitude_deg, 5)) td.unit { "degrees N" } }
            tr { th { "longitude" } (opt_num("conditions.longitude", c.longitude_deg, 5)) td.unit { "degrees E" } }
            tr { th { "altitude" } (opt_num("conditions.altitude", c.altitude_m, 1)) td.unit { "m (WGS 84)" } }
            tr { th { "date (WMM)" } (text_cell("conditions.date", c.date.as_deref().unwrap_or("—"))) td {} }
            tr {
                th { "declination" }
                (opt_num("conditions.declination", c.declination_deg, 3))
                td.unit { "degrees E" }
            }
            tr { th { "poses found" } (num("conditions.poses_total", c.poses_total as f64, 0)) td {} }
            tr { th { "poses used" } (num("conditions.poses_used", c.poses_used as f64, 0)) td {} }
            tr {
                th { "poses rejected" }
                (num("conditions.poses_rejected", cal.rejected.len() as f64, 0))
                td {}
            }
        }
    }
}

fn rejected_table(cal: &CalibrationFile) -> Markup {
    if cal.rejected.is_empty() {
        return html! { p { "No pose was rejected." } };
    }
    html! {
        table #rejected-table {
            tr { th { "pose" } th { "start, s" } th { "criterion" } th { "residual" } th { "reason" } }
            @for r in &cal.rejected {
                @let unit = match r.criterion.as_str() {
                    "gravity_magnitude" => "m/s²",
                    "field_magnitude" => short_unit(&cal.mag.unit),
                    "dip" => "degrees",
                    _ => "",
                };
                tr.rejected data-pose=(r.pose_index) {
                    (num("rejected.pose_index", r.pose_index as f64, 0))
                    (num("rejected.t_start", r.t_start_s, 2))
                    (text_cell("rejected.criterion", &r.criterion))
                    (num_unit("rejected.residual", r.residual, 4, unit))
                    (text_cell("rejected.reason", &r.reason))
                }
            }
        }
    }
}

fn turntable_section(
    cal: &CalibrationFile,
    stations: &[TurntableStation],
) -> Result<Markup, ReportError> {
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
    let before = plots::turntable_chart("Before calibration (nominal scale)", &series(false))?;
    let after = plots::turntable_chart("After calibration", &series(true))?;
    Ok(html! {
        section #turntable {
            h2 { "Turntable: heading error against the reference" }
            p {
                "Each station's readings are averaged, then heading = tilt-compensated magnetic heading. "
                b { "Before" } ": counts divided by the nominal scale ("
                (format!(
                    "{:.2} counts/(m/s²), {:.1} counts/µT",
                    compassd_model::triad::NOMINAL_ACCEL_COUNTS_PER_MPS2,
                    compassd_model::triad::NOMINAL_MAG_COUNTS_PER_UT
                ))
                "), no bias, no alignment. " b { "After" } ": this calibration's matrix form. \
                 Error = measured − reference, degrees (as in the paper's Figs. 4 and 5)."
            }
            div.grid2 { (PreEscaped(before)) (PreEscaped(after)) }
            table #turntable-table {
                tr {
                    th { "roll, degrees" } th { "stations" } th { "RMS before, degrees" }
                    th { "max before, degrees" } th { "RMS after, degrees" } th { "max after, degrees" }
                }
                @for (k, r) in ev.per_roll.iter().enumerate() {
                    tr {
                        (num(&format!("turntable.{k}.roll"), r.roll_deg, 1))
                        (num(&format!("turntable.{k}.stations"), r.stations as f64, 0))
                        (num(&format!("turntable.{k}.rms_before"), r.rms_before_deg, 2))
                        (num(&format!("turntable.{k}.max_before"), r.max_before_deg, 2))
                        (num(&format!("turntable.{k}.rms_after"), r.rms_after_deg, 3))
                        (num(&format!("turntable.{k}.max_after"), r.max_after_deg, 3))
                    }
                }
                tr {
                    th { "all" }
                    (num("turntable.stations", stations.len() as f64, 0))
                    (num("turntable.rms_before", ev.rms_before_deg, 2))
                    (num("turntable.max_before", ev.max_before_deg, 2))
                    (num("turntable.rms_after", ev.rms_after_deg, 3))
                    (num("turntable.max_after", ev.max_after_deg, 3))
                }
            }
        }
    })
}

/// The installation layer's deviation card: the deviation the vehicle's iron causes (before), from the
/// coefficients A-E, and the residual's 1σ band after.
fn deviation_section(
    inst: &compassd_core::calfile::InstallationSection,
) -> Result<Markup, ReportError> {
    let c = inst.deviation_before_deg;
    let curve = |f: &dyn Fn(f64) -> f64| -> Vec<(f64, f64)> {
        (0..=72)
            .map(|k| f64::from(k) * 5.0)
            .map(|h| (h, f(h)))
            .collect()
    };
    let before = curve(&|h: f64| {
        let p = h.to_radians();
        c[0] + c[1] * p.sin() + c[2] * p.cos() + c[3] * (2.0 * p).sin() + c[4] * (2.0 * p).cos()
    });
    let s = inst.residual_deviation_sigma_deg;
    let chart = plots::heading_chart(
        "Deviation against compass heading (level)",
        "compass heading, degrees",
        "deviation δ = magnetic − compass, degrees",
        &[
            // NaN coefficients: a hard iron beyond the horizontal field, whose compass never goes round.
            (
                "before (module layer alone)".to_owned(),
                before.into_iter().filter(|p| p.1.is_finite()).collect(),
            ),
            ("after, +1σ".to_owned(), curve(&|_| s)),
            ("after, −1σ".to_owned(), curve(&|_| -s)),
        ],
    )?;
    let names = ["A", "B", "C", "D", "E"];
    Ok(html! {
        section #deviation {
            h2 { "Installation layer: deviation card" }
            p {
                "Method " b { (inst.method) } ", " (inst.poses) " stops, largest tilt "
                (format!("{:.1}", inst.max_tilt_deg)) " degrees, against "
                (format!("{:.2}", inst.reference_field_ut)) " µT and a dip of "
                (format!("{:.2}", inst.reference_dip_deg)) " degrees. Held: "
                @if inst.held.is_empty() { "nothing" } @else { (inst.held.join("; ")) }
            }
            p #mounting {
                "Mount " b #mount { (inst.mount().to_string()) } " (module axes → vehicle axes, ArduPilot \
                AHRS_ORIENTATION names); heading offset A " b #heading-offset { (inst.heading_offset_text()) }
                "; residual deviation after, largest 1σ " (format!("{:.2}", s)) " degrees."
            }
            (PreEscaped(chart))
            table #deviation-table {
                tr { th { "coefficient" } th { "before, degrees" } th { "1σ, degrees" } }
                @for (k, name) in names.iter().enumerate() {
                    tr {
                        td { (name) }
                        (num(&format!("deviation.{name}"), c[k], 2))
                        (num(&format!("deviation.{name}.sigma"), inst.deviation_before_sigma_deg[k], 2))
                    }
                }
            }
        }
    })
}

/// The temperature section: the calibrated range, every coefficient with its 1σ and source, and the residuals
/// of the poses against temperature before and after the model.
fn temperature_section(
    cal: &CalibrationFile,
    model: &compassd_model::temperature::TemperatureModel,
    poses: &[Pose],
    base: &compassd_model::calibrate::Corrector,
    (ua, um): (&str, &str),
    operating_range_c: [f64; 2],
) -> Result<Markup, ReportError> {
    let heading = TemperatureHeadingErrors::of(cal, operating_range_c);
    let (qa, qm) = (cal.quality.accel.reference, cal.quality.mag.reference);
    let points = |accel: bool| -> Vec<(f64, f64, f64)> {
        poses
            .iter()
            .filter_map(|p| {
                let t = p.temperature_c?;
                let after = corrector_at_temperature(base, Some(model), Some(t))?.corrector;
                Some(if accel {
                    (
                        t,
                        base.accel(&p.accel).norm() - qa,
                        after.accel(&p.accel).norm() - qa,
                    )
                } else {
                    (
                        t,
                        base.mag(&p.mag).norm() - qm,
                        after.mag(&p.mag).norm() - qm,
                    )
                })
            })
            .collect()
    };
    let charts = [
        plots::temperature_residuals(
            "Magnetometer |u| − Q against temperature",
            &format!("|u| − Q, {um}"),
            &points(false),
            model.range_c,
        )?,
        plots::temperature_residuals(
            "Accelerometer |u| − Q against temperature",
            &format!("|u| − Q, {ua}"),
            &points(true),
            model.range_c,
        )?,
    ];
    let rows = [
        ("accelerometer", cal.temperature.as_ref().map(|t| &t.accel)),
        ("magnetometer", cal.temperature.as_ref().map(|t| &t.mag)),
    ];
    Ok(html! {
        section #temperature {
            h2 { "Temperature" }
            p {
                "The parameters hold at "
                b data-key="temperature.reference_c" data-value=(model.reference_c) { (shown(model.reference_c, 1)) " °C" }
                "; the poses used span "
                b data-key="temperature.range_low_c" data-value=(model.range_c.0) { (shown(model.range_c.0, 1)) " °C" }
                " … "
                b data-key="temperature.range_high_c" data-value=(model.range_c.1) { (shown(model.range_c.1, 1)) " °C" }
                " (shaded): outside it the correction is an extrapolation. "
                @if model.any_fitted() {
                    "Coefficients marked prior were not determined by these poses and hold the configured prior."
                } @else {
                    "The poses do not span enough temperature: every coefficient is the configured prior."
                }
            }
            table {
                tr { th { "triad" } th { "axis" } th { "sensitivity tempco, ppm/°C" } th { "source" } th { "bias tempco, counts/°C" } th { "source" } }
                @for (name, sec) in rows {
                    @if let Some(sec) = sec {
                        @for i in 0..3 {
                            tr {
                                td { (name) } td { (["x", "y", "z"][i]) }
                                td.num { (format!("{:+.1} ± {:.1}", sec.scale_ppm_per_c[i], sec.scale_sigma_ppm_per_c[i])) }
                                td { (sec.scale_source[i]) }
                                td.num { (format!("{:+.4} ± {:.4}", sec.bias_counts_per_c[i], sec.bias_sigma_counts_per_c[i])) }
                                td { (sec.bias_source[i]) }
                            }
                        }
                    }
                }
            }
            @if let Some(h) = &heading {
                h3 { "Heading error from the temperature model's uncertainty" }
                p {
                    "Predicted 1σ heading error that the coefficients' own 1σ (fitted or prior) leaves at each \
                     temperature, RMS over " (HEADINGS) " headings at level and ±" (TILT_DEG) "° of pitch and of \
                     roll. It is zero at the reference temperature and everywhere adds to the calibration's own \
                     predicted heading error. Information only: no gate depends on it."
                    @if h.prior_only {
                        " " b.note { "Prior only: calibrate over a wider temperature span to reduce it." }
                    }
                }
                table #temperature-heading-error {
                    tr { th { "temperature" } th { "heading error (1σ), RMS" } th { "level only" } th { "largest" } th { "" } }
                    @for (k, (t, r)) in h.at.iter().enumerate() {
                        tr {
                            (num_unit(&format!("temperature.heading_error.{k}.temperature_c"), *t, 1, "°C"))
                            @match r {
                                Ok(e) => {
                                    (num_unit(&format!("temperature.heading_error.{k}.heading_error_deg"), e.rms_deg, 2, "°"))
                                    (num_unit(&format!("temperature.heading_error.{k}.level_heading_error_deg"), e.level_rms_deg, 2, "°"))
                                    (num_unit(&format!("temperature.heading_error.{k}.max_heading_error_deg"), e.max_deg, 2, "°"))
                                    td { @if e.extrapolated { "extrapolated (outside the calibrated range)" } @else { "within the calibrated range" } }
                                }
                                Err(e) => { td colspan="4" { "none: " (e.to_string()) } }
                            }
                        }
                    }
                }
            }
            div.grid { (PreEscaped(&charts[0])) (PreEscaped(&charts[1])) }
        }
    })
}

fn card(label: &str, key: &str, v: f64, decimals: usize, unit: &str) -> Markup {
    html! {
        div.card {
            div.label { (label) }
            div.big data-key=(key) data-value=(v) { (format!("{v:.decimals$}")) " " small { (unit) } }
        }
    }
}

pub(super) fn render(
    cal: &CalibrationFile,
    poses: &[Pose],
    samples: &[RawPoint],
    turntable: Option<&[TurntableStation]>,
    operating_range_c: [f64; 2],
) -> Result<String, ReportError> {
    // The panels show the module layer, the one these poses calibrated (an installation layer is its own section);
    // with a temperature model, each pose is corrected at its own temperature (the samples at the reference).
    let corrector = cal.bench_corrector();
    let model = cal.temperature_model();
    let views = pose_views(cal, poses, &corrector, model.as_ref());
    let (ua, um) = (short_unit(&cal.accel.unit), short_unit(&cal.mag.unit));
    let deviation = cal
        .installation
        .as_ref()
        .map(deviation_section)
        .transpose()?;
    let projection_sections = projection_sections(cal, &views, samples, &corrector)?;
    let pose_map = pose_map_section(cal, &views)?;
    let residuals = residuals_section(cal, &views, poses.len(), (ua, um))?;
    let turntable = turntable
        .map(|stations| turntable_section(cal, stations))
        .transpose()?;
    let temperature = model
        .as_ref()
        .map(|m| temperature_section(cal, m, poses, &corrector, (ua, um), operating_range_c))
        .transpose()?;

    let page = html! {
        (DOCTYPE)
        html lang="en" {
            head {
                meta charset="utf-8";
                meta name="viewport" content="width=device-width, initial-scale=1";
                title { "compassd calibration report " (cal.id) }
                style { (PreEscaped(CSS)) }
            }
            body {
                (summary_header(cal, (ua, um)))
                @for s in &projection_sections { (s) }
                (pose_map)
                section #rejected-poses { h2 { "Rejected poses" } (rejected_table(cal)) }
                (residuals)
                @if let Some(t) = &temperature { (t) }
                section #parameters { h2 { "Parameters" } (parameter_tables(cal)) }
                @if let Some(d) = &deviation { (d) }
                @if let Some(t) = &turntable { (t) }
                footer {
                    "Written by compassd " (env!("CARGO_PKG_VERSION"))
                    ". Units: accelerometer m/s², magnetometer " (unit_label(&cal.mag.unit))
                    ", raw readings counts, angles degrees. The numbers are the calibration file's; data-value \
                     attributes hold them exactly."
                }
            }
        }
    };
    let mut h = page.into_string();
    h.push('\n');
    Ok(h)
}

/// Each pose corrected at its own temperature, with its class and residuals. A pose where the model has no
/// solution (docs/protocol.md 5.6) has no corrected reading: it is left out of the panels (the model was fitted
/// on these poses, so it takes one far outside its range).
fn pose_views<'a>(
    cal: &CalibrationFile,
    poses: &'a [Pose],
    corrector: &compassd_model::calibrate::Corrector,
    model: Option<&compassd_model::temperature::TemperatureModel>,
) -> Vec<PoseView<'a>> {
    let at_pose = |pose: &Pose| {
        corrector_at_temperature(corrector, model, pose.temperature_c).map(|at| at.corrector)
    };
    let classes = classify(cal, poses.len());
    let (qa, qm) = (cal.quality.accel.reference, cal.quality.mag.reference);
    poses
        .iter()
        .zip(&classes)
        .enumerate()
        .filter_map(|(index, (pose, &class))| {
            let c = at_pose(pose)?;
            let accel = c.accel(&pose.accel);
            let mag = c.mag(&pose.mag);
            Some(PoseView {
                pose,
                index,
                class,
                accel,
                mag,
                accel_residual: accel.norm() - qa,
                mag_residual: mag.norm() - qm,
            })
        })
        .collect()
}

/// The readings of each triad in three projections, raw and corrected (the samples at the reference
/// temperature, through `corrector`).
fn projection_sections(
    cal: &CalibrationFile,
    views: &[PoseView<'_>],
    samples: &[RawPoint],
    corrector: &compassd_model::calibrate::Corrector,
) -> Result<Vec<Markup>, ReportError> {
    let (qa, qm) = (cal.quality.accel.reference, cal.quality.mag.reference);
    let triads = [
        TriadView {
            name: "Magnetometer",
            prefix: "m",
            section: &cal.mag,
            q: qm,
            raw_poses: views.iter().map(|v| v.pose.mag).collect(),
            corrected_poses: views.iter().map(|v| v.mag).collect(),
            raw_samples: samples.iter().map(|s| s.mag).collect(),
            corrected_samples: samples.iter().map(|s| corrector.mag(&s.mag)).collect(),
        },
        TriadView {
            name: "Accelerometer",
            prefix: "a",
            section: &cal.accel,
            q: qa,
            raw_poses: views.iter().map(|v| v.pose.accel).collect(),
            corrected_poses: views.iter().map(|v| v.accel).collect(),
            raw_samples: samples.iter().map(|s| s.accel).collect(),
            corrected_samples: samples.iter().map(|s| corrector.accel(&s.accel)).collect(),
        },
    ];
    let mut sections = Vec::new();
    for (t, id) in triads
        .iter()
        .zip(["field-projections", "accel-projections"])
    {
        let charts = projections(cal, views, t)?;
        sections.push(html! {
            section id=(id) {
                h2 { (t.name) " readings in three projections" }
                (legend(Some(samples.len())))
                (charts)
            }
        });
    }
    Ok(sections)
}

/// Where gravity pointed in each pose, on a map of the sphere.
fn pose_map_section(cal: &CalibrationFile, views: &[PoseView<'_>]) -> Result<Markup, ReportError> {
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
    let pose_map = plots::pose_map(&map_markers)?;
    Ok(html! {
        section #pose-map {
            h2 { "Poses on the sphere" }
            p {
                "Where gravity pointed in each pose: the down vector d = −a/|a| of the corrected \
                 accelerometer, in sensor axes. Well-spread poses cover the whole map; the labels mark the \
                 six faces."
            }
            (legend(None))
            div.grid { (PreEscaped(pose_map)) }
        }
    })
}

/// `|u| − Q` per pose for both triads, and its histogram over the used poses (`n_poses` found in all).
fn residuals_section(
    cal: &CalibrationFile,
    views: &[PoseView<'_>],
    n_poses: usize,
    (ua, um): (&str, &str),
) -> Result<Markup, ReportError> {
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
    let residual_charts = [
        plots::residuals(
            "Accelerometer |u| − Q per pose",
            &format!("|u| − Q, {ua}"),
            &res_markers(true),
            n_poses,
        )?,
        plots::histogram(
            "Accelerometer |u| − Q, used poses",
            &format!("|u| − Q, {ua}"),
            &used(true),
        )?,
        plots::residuals(
            "Magnetometer |u| − Q per pose",
            &format!("|u| − Q, {um}"),
            &res_markers(false),
            n_poses,
        )?,
        plots::histogram(
            "Magnetometer |u| − Q, used poses",
            &format!("|u| − Q, {um}"),
            &used(false),
        )?,
    ];
    Ok(html! {
        section #residuals {
            h2 { "Residuals |u| − Q per pose" }
            p {
                "The paper's constraint: a corrected vector has the reference magnitude Q. Rejected poses \
                 off the scale of the used ones are drawn at the edge (hover for the value). Histograms: \
                 used poses only."
            }
            (legend(None))
            div.grid { (PreEscaped(&residual_charts[0])) (PreEscaped(&residual_charts[1])) }
            div.grid { (PreEscaped(&residual_charts[2])) (PreEscaped(&residual_charts[3])) }
        }
    })
}

/// The page's head: what was calibrated from what, and the figures a reader looks at first.
fn summary_header(cal: &CalibrationFile, (ua, um): (&str, &str)) -> Markup {
    let q = &cal.quality;
    html! {
        header #summary {
            h1 { "compassd calibration report" }
            p.meta {
                "calibration " b data-key="id" { (cal.id) } ", created " (cal.created_utc)
                " UTC, from " code { (cal.conditions.source) }
            }
            @if cal.relative_field {
                p.note {
                    "The local field was not given, so the magnetometer calibration is " b { "relative" }
                    ": field values are in units of the local field (Q₂ = 1); headings are not affected."
                }
            }
            div.cards {
                div.card {
                    div.label { "poses used / found" }
                    div.big { (cal.conditions.poses_used) " / " (cal.conditions.poses_total) }
                }
                div.card { div.label { "poses rejected" } div.big { (cal.rejected.len()) } }
                (card("accelerometer |u| − Q RMS", "card.accel_rms", q.accel.rms_residual, 4, ua))
                (card("magnetometer |u| − Q RMS", "card.mag_rms", q.mag.rms_residual, 4, um))
                (card(
                    "predicted heading error 1σ (level, ±30° tilt)",
                    "card.heading_error",
                    q.predicted_heading_error_deg,
                    3,
                    "°"
                ))
                (card("dip", "card.dip", cal.alignment.dip_deg, 2, "°"))
            }
        }
    }
}
