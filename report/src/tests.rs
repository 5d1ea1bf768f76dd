//! Report tests: a recording from the truth model, calibrated with `calibrate_recording`, reported, and the
//! HTML checked for its panels and numbers.
#![allow(clippy::unwrap_used)]

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use compassd_truth::{MotionScript, MotionSettings, Station, TruthModule};

use super::*;
use compassd_core::calsetup::FieldSource;
use compassd_core::offline::calibrate_recording;

const MODULE_SEED: u64 = 3;

/// The settings `calibrate_recording` uses, for `cal`.
fn default_settings(cal: &CalibrationFile) -> PipelineSettings {
    pipeline_settings_of(cal, &compassd_config::CalibrationPolicy::default())
}

/// Hand-held poses, two of them with a magnet nearby.
fn write_raw(path: &Path, poses: usize, seed: u64) {
    // Spread over the sphere: a Fibonacci spiral of down directions, headings by the golden angle.
    let mut stations: Vec<Station> = (0..poses)
        .map(|k| {
            let k = k as f64;
            let z = 1.0 - 2.0 * (k + 0.5) / poses as f64;
            let pitch = z.asin().to_degrees() * 0.95;
            let roll = (k * 222.5 + seed as f64 * 17.0) % 360.0 - 180.0;
            Station::new((k * 137.5) % 360.0, pitch, roll, 2.5)
        })
        .collect();
    for i in [7, 23] {
        if let Some(s) = stations.get_mut(i) {
            s.disturbance_ut = [3.0, -2.0, 1.5];
        }
    }
    let mut f = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    write_raw_recording(
        &TruthModule::random(MODULE_SEED),
        &MotionScript::Stations { stations },
        MotionSettings {
            rate_hz: 50.0,
            ..MotionSettings::default()
        },
        seed,
        &mut f,
    )
    .unwrap();
    f.flush().unwrap();
}

struct Fixture {
    _dir: tempfile::TempDir,
    raw: PathBuf,
    cal_path: PathBuf,
    cal: CalibrationFile,
    dir: PathBuf,
}

fn fixture() -> Fixture {
    let dir = tempfile::tempdir().unwrap();
    let raw = dir.path().join("raw.csv");
    write_raw(&raw, 40, 11);
    let outcome = calibrate_recording(
        &raw,
        &FieldSource {
            field_ut: Some(50.0),
            ..FieldSource::default()
        },
    )
    .unwrap();
    let cal_path = dir.path().join("cal.toml");
    std::fs::write(&cal_path, outcome.file.to_toml().unwrap()).unwrap();
    Fixture {
        dir: dir.path().to_owned(),
        _dir: dir,
        raw,
        cal_path,
        cal: outcome.file,
    }
}

/// Every `data-key="…" data-value="…"` pair.
fn values(html: &str) -> HashMap<String, Vec<f64>> {
    let mut out: HashMap<String, Vec<f64>> = HashMap::new();
    for chunk in html.split("data-key=\"").skip(1) {
        let Some((key, rest)) = chunk.split_once('"') else {
            continue;
        };
        let Some(rest) = rest.strip_prefix(" data-value=\"") else {
            continue;
        };
        let Some((v, _)) = rest.split_once('"') else {
            continue;
        };
        out.entry(key.to_owned())
            .or_default()
            .push(v.parse().unwrap());
    }
    out
}

fn one(v: &HashMap<String, Vec<f64>>, key: &str) -> f64 {
    let all = v
        .get(key)
        .unwrap_or_else(|| panic!("no data-value for {key}"));
    assert_eq!(all.len(), 1, "{key} appears {} times", all.len());
    all[0]
}

/// The part of the HTML inside `<section id="…">`.
fn section<'a>(html: &'a str, id: &str) -> &'a str {
    let open = format!("<section id=\"{id}\">");
    let start = html
        .find(&open)
        .unwrap_or_else(|| panic!("no section {id}"));
    let rest = &html[start..];
    &rest[..rest.find("</section>").unwrap()]
}

#[test]
fn report_has_every_panel_and_the_calibration_files_numbers() {
    let fx = fixture();
    let cal = &fx.cal;
    assert!(
        !cal.rejected.is_empty(),
        "the disturbed poses should be rejected"
    );
    let turntable = fx.dir.join("turntable.csv");
    let mut f = std::io::BufWriter::new(std::fs::File::create(&turntable).unwrap());
    let rows = write_turntable_recording(
        paper_turntable(&TruthModule::random(MODULE_SEED), 5),
        &mut f,
    )
    .unwrap();
    f.flush().unwrap();
    drop(f);
    assert!(rows > 10_000);
    let output = fx.dir.join("report.html");
    let summary = write_report(&ReportOptions {
        calibration: fx.cal_path.clone(),
        input: fx.raw.clone(),
        turntable: Some(turntable),
        output: output.clone(),
    })
    .unwrap();
    let html = std::fs::read_to_string(&output).unwrap();
    assert_eq!(summary.bytes, html.len());
    assert_eq!(summary.poses, cal.conditions.poses_total);
    assert!(summary.samples_plotted <= MAX_PLOTTED_SAMPLES && summary.samples_plotted > 500);

    // Panels.
    for id in [
        "field-projections",
        "accel-projections",
        "pose-map",
        "rejected-poses",
        "residuals",
        "parameters",
        "turntable",
    ] {
        assert!(html.contains(&format!("<section id=\"{id}\">")), "{id}");
    }
    assert!(html.contains("<header id=\"summary\">"));
    let opens = html.matches("<svg").count();
    assert_eq!(opens, html.matches("</svg>").count());
    // 12 projections, the map, 2 residual charts, 2 histograms, 2 turntable charts (plus legend keys).
    assert!(opens >= 19, "{opens} svg elements");
    assert_eq!(
        section(&html, "field-projections")
            .matches("<svg width")
            .count(),
        6
    );
    assert_eq!(
        section(&html, "accel-projections")
            .matches("<svg width")
            .count(),
        6
    );
    // Self-contained: no scripts, nothing loaded.
    assert!(!html.contains("<script"));
    assert!(!html.contains(" src=") && !html.contains(" href="));
    assert!(html.contains("µT") && html.contains("m/s²") && html.contains("counts"));

    // The numbers are the file's, exactly.
    let v = values(&html);
    for (prefix, t) in [("accel", &cal.accel), ("mag", &cal.mag)] {
        for k in 0..3 {
            assert_eq!(one(&v, &format!("{prefix}.scale.{k}")), t.scale[k]);
            assert_eq!(
                one(&v, &format!("{prefix}.scale.{k}.sigma")),
                t.sigma.scale[k]
            );
            assert_eq!(
                one(&v, &format!("{prefix}.angle.{k}")),
                t.nonorthogonality_deg[k]
            );
            assert_eq!(
                one(&v, &format!("{prefix}.angle.{k}.sigma")),
                t.sigma.nonorthogonality_deg[k]
            );
            assert_eq!(one(&v, &format!("{prefix}.bias.{k}")), t.bias_counts[k]);
            assert_eq!(
                one(&v, &format!("{prefix}.bias.{k}.sigma")),
                t.sigma.bias_counts[k]
            );
            for c in 0..3 {
                assert_eq!(
                    one(&v, &format!("{prefix}.c.{k}.{c}")),
                    t.correction_matrix[k][c]
                );
            }
        }
    }
    let a = &cal.alignment;
    for k in 0..3 {
        assert_eq!(
            one(&v, &format!("alignment.angle.{k}")),
            a.misalignment_deg[k]
        );
        assert_eq!(
            one(&v, &format!("alignment.angle.{k}.sigma")),
            a.misalignment_sigma_deg[k]
        );
    }
    assert_eq!(one(&v, "alignment.dip"), a.dip_deg);
    assert_eq!(one(&v, "alignment.dip.sigma"), a.dip_sigma_deg);
    let q = &cal.quality;
    assert_eq!(
        one(&v, "quality.heading_error"),
        q.predicted_heading_error_deg
    );
    assert_eq!(
        one(&v, "quality.heading_error_level"),
        q.predicted_heading_error_level_deg
    );
    assert_eq!(one(&v, "quality.mag.rms"), q.mag.rms_residual);
    assert_eq!(one(&v, "quality.accel.rms"), q.accel.rms_residual);
    assert_eq!(one(&v, "quality.mag.reference"), 50.0);
    assert_eq!(one(&v, "conditions.gravity"), cal.conditions.gravity_mps2);
    assert_eq!(one(&v, "conditions.field"), 50.0);
    assert_eq!(
        one(&v, "conditions.poses_used"),
        cal.conditions.poses_used as f64
    );
    assert!(html.contains(&format!("data-text=\"{}\"", cal.id)));
    assert!(html.contains(&format!("data-text=\"{}\"", cal.created_utc)));

    // Rejected poses: in the table with their reasons, and marked on the map.
    let rejected = section(&html, "rejected-poses");
    assert_eq!(
        rejected.matches("<tr class=\"rejected\"").count(),
        cal.rejected.len()
    );
    let map = section(&html, "pose-map");
    for r in &cal.rejected {
        assert!(rejected.contains(&maud::html! { (r.reason) }.into_string()));
        assert!(map.contains(&format!(
            "<g class=\"pose rejected\" data-pose=\"{}\">",
            r.pose_index
        )));
    }
    assert_eq!(
        map.matches("<g class=\"pose ").count(),
        cal.conditions.poses_total
    );
    assert_eq!(
        map.matches("<g class=\"pose held-out\"").count(),
        q.mag.held_out_poses
    );
    assert_eq!(
        map.matches("<g class=\"pose rejected\"").count(),
        cal.rejected.len()
    );
    assert!(map.contains("+z down (level)") && map.contains("−y down (left side down)"));
    // Residuals of used poses are the file's quality figures.
    let used_max = section(&html, "residuals")
        .split("|u| − Q = ")
        .skip(1)
        .count();
    assert_eq!(used_max, 2 * cal.conditions.poses_total);

    // Turntable: after calibration well under half a degree, much better than before.
    let tt = summary.turntable.unwrap();
    assert_eq!(tt.stations, 32);
    assert_eq!(one(&v, "turntable.rms_after"), tt.rms_after_deg);
    assert!(tt.rms_after_deg < 0.5, "{}", tt.rms_after_deg);
    assert!(tt.rms_before_deg > 5.0 * tt.rms_after_deg);
    for k in 0..4 {
        assert_eq!(one(&v, &format!("turntable.{k}.stations")), 8.0);
        assert_eq!(one(&v, &format!("turntable.{k}.roll")), 10.0 * k as f64);
        assert!(one(&v, &format!("turntable.{k}.rms_after")) < 0.5);
    }
    if let Ok(dst) = std::env::var("COMPASSD_REPORT_SAMPLE") {
        std::fs::copy(&output, dst).unwrap();
    }
}

#[test]
fn no_turntable_panel_without_a_turntable_and_render_is_pure() {
    let fx = fixture();
    let rec = read_recording(&fx.raw, &default_settings(&fx.cal)).unwrap();
    assert_eq!(rec.poses.len(), fx.cal.conditions.poses_total);
    assert!(rec.samples.len() <= MAX_PLOTTED_SAMPLES);
    let a = render_report(&fx.cal, &rec.poses, &rec.samples, None, [-30.0, 70.0]).unwrap();
    let b = render_report(&fx.cal, &rec.poses, &rec.samples, None, [-30.0, 70.0]).unwrap();
    assert_eq!(a, b);
    assert!(!a.contains("id=\"turntable\""));
    assert!(a.contains("<section id=\"parameters\">"));
    assert_eq!(a.matches("<svg").count(), a.matches("</svg>").count());
}

#[test]
fn errors_name_the_file_and_what_to_do() {
    let fx = fixture();
    let missing = fx.dir.join("nope.toml");
    let e = write_report(&ReportOptions {
        calibration: missing.clone(),
        input: fx.raw.clone(),
        turntable: None,
        output: fx.dir.join("r.html"),
    })
    .unwrap_err();
    let text = chain(&e);
    assert!(
        text.contains("nope.toml") && text.contains("compassd calibrate"),
        "{text}"
    );

    // A recording the calibration was not computed from.
    let other = fx.dir.join("other.csv");
    write_raw(&other, 25, 12);
    let e = write_report(&ReportOptions {
        calibration: fx.cal_path.clone(),
        input: other,
        turntable: None,
        output: fx.dir.join("r.html"),
    })
    .unwrap_err();
    assert!(matches!(e, ReportError::Mismatch { .. }), "{e}");
    assert!(e.to_string().contains("other.csv"));

    // A turntable file without the reference columns.
    let e = write_report(&ReportOptions {
        calibration: fx.cal_path.clone(),
        input: fx.raw.clone(),
        turntable: Some(fx.raw.clone()),
        output: fx.dir.join("r.html"),
    })
    .unwrap_err();
    let text = chain(&e);
    assert!(
        text.contains("raw.csv") && text.contains("ref_heading_deg"),
        "{text}"
    );
}

#[test]
fn turntable_recording_round_trips_into_its_stations() {
    let mut buf = Vec::new();
    let rows =
        write_turntable_recording(paper_turntable(&TruthModule::ideal(), 1), &mut buf).unwrap();
    let text = String::from_utf8(buf).unwrap();
    assert_eq!(text.lines().count() as u64, rows + 1);
    assert!(text.starts_with(
        "t,ax,ay,az,mx_set,my_set,mz_set,mx_reset,my_reset,mz_reset,ref_heading_deg,ref_roll_deg,ref_pitch_deg\n"
    ));
    assert!(text.lines().any(|l| l.ends_with(",,,")));
    let stations = read_turntable(text.as_bytes()).unwrap();
    assert_eq!(stations.len(), 32);
    for (i, s) in stations.iter().enumerate() {
        assert_eq!(s.ref_heading_deg, (i % 8) as f64 * 45.0, "{i}");
        assert_eq!(s.ref_roll_deg, (i / 8) as f64 * 10.0);
        assert_eq!(s.ref_pitch_deg, 0.0);
        assert_eq!(s.samples, 300);
    }
}

#[test]
fn turntable_parser_names_the_line() {
    let head = "t,ax,ay,az,mx,my,mz,ref_heading_deg,ref_roll_deg,ref_pitch_deg\n";
    let ok = format!("{head}0,0,0,-1,1,0,1,0,0,0\n0.1,0,0,-1,1,0,1,0,0,0\n0.2,0,0,-1,1,0,1,,,\n");
    let s = read_turntable(ok.as_bytes()).unwrap();
    assert_eq!(s.len(), 1);
    assert_eq!(s[0].samples, 2);
    let bad = format!("{head}0,0,0,-1,1,0,1,0,,0\n");
    let e = read_turntable(bad.as_bytes()).unwrap_err();
    assert!(matches!(e, TurntableError::Row { line: 2, .. }), "{e}");
    let bad = format!("{head}0,0,0,-1,1,x,1,0,0,0\n");
    let e = read_turntable(bad.as_bytes()).unwrap_err();
    assert!(e.to_string().contains("line 2") && e.to_string().contains("`my`"));
    let bad = format!("{head}0,0,0,-1,1,0,1,,,\n");
    assert_eq!(
        read_turntable(bad.as_bytes()).unwrap_err(),
        TurntableError::NoStations
    );
    let e = read_turntable("t,ax,ay,az,mx,my,mz\n".as_bytes()).unwrap_err();
    assert!(matches!(e, TurntableError::Header { .. }));
}

#[test]
fn subsampler_keeps_at_most_the_cap_evenly() {
    let mut s = Subsampler::new(100);
    for i in 0..10_000 {
        s.push(RawPoint {
            t_s: f64::from(i),
            accel: nalgebra::Vector3::zeros(),
            mag: nalgebra::Vector3::zeros(),
        });
    }
    assert!(
        s.kept.len() <= 100 && s.kept.len() >= 50,
        "{}",
        s.kept.len()
    );
    let dt: Vec<f64> = s.kept.windows(2).map(|w| w[1].t_s - w[0].t_s).collect();
    assert!(dt.iter().all(|&d| d == dt[0]));
}

/// An error with its causes, as `compassd` prints it (`{:#}`).
fn chain(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        text.push_str(": ");
        text.push_str(&s.to_string());
        source = s.source();
    }
    text
}

/// A recording made while the module warmed from 5 °C to about 45 °C: the report has a temperature section with
/// the calibrated range and both residual charts, and the residuals after the model are at the noise level.
#[test]
fn temperature_section_shows_the_range_and_the_residuals_before_and_after() {
    let dir = tempfile::tempdir().unwrap();
    let raw = dir.path().join("warm.csv");
    let stations: Vec<Station> = (0..40)
        .map(|k| {
            let k = k as f64;
            let z = 1.0 - 2.0 * (k + 0.5) / 40.0;
            Station::new(
                (k * 137.5) % 360.0,
                z.asin().to_degrees() * 0.95,
                (k * 222.5) % 360.0 - 180.0,
                2.5,
            )
        })
        .collect();
    let mut f = std::io::BufWriter::new(std::fs::File::create(&raw).unwrap());
    write_raw_recording(
        &TruthModule::random(MODULE_SEED),
        &MotionScript::Stations { stations },
        MotionSettings {
            rate_hz: 50.0,
            temperature_c: 5.0,
            temperature_ramp_c_per_s: 0.25,
            ..MotionSettings::default()
        },
        4,
        &mut f,
    )
    .unwrap();
    f.flush().unwrap();
    let outcome = calibrate_recording(
        &raw,
        &FieldSource {
            field_ut: Some(50.0),
            ..FieldSource::default()
        },
    )
    .unwrap();
    let t = outcome.file.temperature.clone().unwrap();
    assert!(t.range_c[0] < 8.0 && t.range_c[1] > 40.0, "{:?}", t.range_c);
    let recording = read_recording(&raw, &default_settings(&outcome.file)).unwrap();
    let html = render_report(
        &outcome.file,
        &recording.poses,
        &recording.samples,
        None,
        [-30.0, 70.0],
    )
    .unwrap();
    let sec = section(&html, "temperature");
    let v = values(sec);
    assert!((one(&v, "temperature.range_low_c") - t.range_c[0]).abs() < 1e-9);
    assert!((one(&v, "temperature.range_high_c") - t.range_c[1]).abs() < 1e-9);
    assert_eq!(sec.matches("<svg").count(), 2);
    assert!(
        sec.contains("before (no temperature model)") && sec.contains("after (temperature model)")
    );
    // After the model the per-pose residuals (the residual panels) are at the noise level.
    let rms = outcome.calibration.mag.quality.rms_residual_pct;
    assert!(rms < 0.1, "magnetometer RMS residual {rms} % of Q");
}

/// A calibration at one temperature (the fixture's poses are all at 25 °C: the prior only): the temperature
/// section tabulates the heading error the model's uncertainty leaves, in degrees at each temperature in °C,
/// much larger at −30 °C than at the reference, and says what would reduce it.
#[test]
fn temperature_section_gives_the_heading_error_of_the_models_uncertainty() {
    let fx = fixture();
    let model = fx.cal.temperature_model().unwrap();
    assert!(!model.any_fitted());
    let recording = read_recording(&fx.raw, &default_settings(&fx.cal)).unwrap();
    let html = render_report(
        &fx.cal,
        &recording.poses,
        &recording.samples,
        None,
        [-30.0, 70.0],
    )
    .unwrap();
    let sec = section(&html, "temperature");
    let v = values(sec);
    assert_eq!(one(&v, "temperature.heading_error.0.temperature_c"), -30.0);
    assert!((one(&v, "temperature.heading_error.1.temperature_c") - model.reference_c).abs() < 0.1);
    assert_eq!(one(&v, "temperature.heading_error.2.temperature_c"), 70.0);
    let cold = one(&v, "temperature.heading_error.0.heading_error_deg");
    let reference = one(&v, "temperature.heading_error.1.heading_error_deg");
    assert!(cold > 0.5 && reference < 0.01, "{cold} {reference}");
    assert!(sec.contains(&format!("{cold:.2} °")) && sec.contains("-30.0 °C"));
    assert!(sec.contains("extrapolated (outside the calibrated range)"));
    assert!(sec.contains("Prior only: calibrate over a wider temperature span to reduce it."));
}

/// The truth model's paper turntable as rows of a turntable recording (as `compassd synth turntable` writes it).
fn paper_turntable(module: &TruthModule, seed: u64) -> impl Iterator<Item = crate::TurntableRow> {
    compassd_truth::SampleStream::new(
        module.clone(),
        &MotionScript::paper_turntable(),
        MotionSettings::default(),
        seed,
    )
    .map(|s| crate::TurntableRow {
        t_s: s.raw.t_s,
        accel: s.raw.accel,
        mag: s.raw.mag,
        reference_deg: s.still.then_some([s.heading_deg, s.roll_deg, s.pitch_deg]),
    })
}

/// A raw recording (set/reset form with temperature) of `module` following `script`, as `compassd synth`
/// writes it (without the truth file: the report reads only the recording).
fn write_raw_recording(
    module: &TruthModule,
    script: &MotionScript,
    settings: MotionSettings,
    seed: u64,
    out: &mut dyn Write,
) -> std::io::Result<u64> {
    let stream = compassd_truth::SampleStream::new(module.clone(), script, settings, seed);
    compassd_core::csvio::write_set_reset_recording(
        stream.map(|s| {
            let r = s.raw;
            compassd_core::csvio::SetResetSample {
                t_s: r.t_s,
                accel: r.accel,
                mag: r.mag,
                temperature_c: r.temperature_c,
            }
        }),
        out,
    )
}

/// `compassd synth --script hand-held` modules with much hard iron (seeds 8, 9, 14, 15 of 1-16 looked at, the
/// ones a bare detector got wrong): the report finds the poses the calibration was computed from, because it
/// judges repeated poses around the provisional calibrations' centres as the calibration did. The old report's
/// bare `PoseDetector` (centres at zero) found another number of poses, and no report was written.
#[test]
fn the_report_finds_the_calibrations_poses_when_a_bare_detector_would_not() {
    for seed in [8, 9, 14, 15] {
        let dir = tempfile::tempdir().unwrap();
        let raw = dir.path().join("raw.csv");
        let mut f = std::io::BufWriter::new(std::fs::File::create(&raw).unwrap());
        write_raw_recording(
            &TruthModule::random(seed),
            &MotionScript::HandHeld { poses: 60 },
            MotionSettings {
                rate_hz: 50.0,
                ..MotionSettings::default()
            },
            seed,
            &mut f,
        )
        .unwrap();
        f.flush().unwrap();
        drop(f);
        let outcome = calibrate_recording(
            &raw,
            &FieldSource {
                field_ut: Some(50.0),
                ..FieldSource::default()
            },
        )
        .unwrap();
        let cal_path = dir.path().join("cal.toml");
        std::fs::write(&cal_path, outcome.file.to_toml().unwrap()).unwrap();
        // The bare detector of the old report: a different count, or the same count of other poses.
        let mut bare = PoseDetector::new(DetectorSettings::default());
        for row in RawReader::new(BufReader::new(File::open(&raw).unwrap())).unwrap() {
            let _ = bare.push(row.unwrap().sample());
        }
        bare.finish();
        let rec = read_recording(&raw, &default_settings(&outcome.file)).unwrap();
        assert_eq!(
            rec.poses.len(),
            outcome.file.conditions.poses_total,
            "seed {seed}"
        );
        // What the old report did: it refused with "N static poses found, but … computed from M poses".
        assert_ne!(
            bare.poses().len(),
            outcome.file.conditions.poses_total,
            "seed {seed}: the bare detector agrees"
        );
        let summary = write_report(&ReportOptions {
            calibration: cal_path,
            input: raw,
            turntable: None,
            output: dir.path().join("report.html"),
        });
        assert!(summary.is_ok(), "seed {seed}: {:?}", summary.err());
    }
}
