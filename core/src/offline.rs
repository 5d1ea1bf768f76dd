//! Offline commands on recorded CSV: `calibrate`, `apply` and `score` (recordings from the truth model are
//! [`crate::synth`]'s). The set-up they share with the live commands is [`crate::calsetup`].

use std::fs::File;
use std::io::{BufReader, Write};
use std::path::{Path, PathBuf};

use compassd_config::CalibrationPolicy;
use compassd_model::attitude::{AttitudeEstimator, AttitudeSample};
use compassd_model::calibrate::{Calibration, CalibrationError};
use compassd_model::pipeline::{Calibrator, GateFailure, Missing};
use compassd_model::pose::PoseEvent;
use compassd_model::temperature_error::{
    heading_error_at, report_temperatures_c, HeadingGeometry, TemperatureHeadingError,
    TemperatureHeadingErrorError, HEADINGS, TILT_DEG,
};
use thiserror::Error;

use crate::calfile::CalibrationFile;
use crate::calsetup::{pipeline_settings, references, FieldSource, SetupError};
use crate::csvio::{
    applied_header, io_error, writer_with_header, AppliedRecord, CsvError, Fixed, RawReader, Shown,
};

/// Errors of the offline commands.
#[derive(Debug, Error)]
pub enum OfflineError {
    /// A file could not be opened, read or written.
    #[error("{path}: {action}")]
    File {
        /// The file.
        path: PathBuf,
        /// What was tried: "cannot open", "cannot write".
        action: &'static str,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// A CSV to score is not what `apply` and the truth log write.
    #[error("{path}: {problem}")]
    Score {
        /// The file.
        path: PathBuf,
        /// What is wrong, with its line.
        problem: ScoreProblem,
    },
    /// A bad recording.
    #[error("{path}")]
    Csv {
        /// The file.
        path: PathBuf,
        /// What is wrong, with its line.
        source: CsvError,
    },
    /// The set-up failed (references, a calibration file, writing a file).
    #[error(transparent)]
    Setup(#[from] SetupError),
    /// The calibration fails quality gates; nothing was written.
    #[error(
        "the calibration fails {} quality gate(s), so {} was not written: {}; calibrate again from \
         better poses, or pass --force to write it anyway (the file then records the failed gates)",
        .gates.len(),
        .output.display(),
        .gates.iter().map(ToString::to_string).collect::<Vec<_>>().join("; ")
    )]
    GatesFailed {
        /// The gates failed.
        gates: Vec<GateFailure>,
        /// The file not written.
        output: PathBuf,
    },
    /// The calibration was refused.
    #[error(transparent)]
    Calibration(#[from] CalibrationError),
    /// The attitude estimator's settings from the calibration are out of range.
    #[error("the calibration's references cannot set up the attitude estimator")]
    Attitude(#[source] compassd_model::attitude::AttitudeError),
    /// A bad GNSS recording.
    #[error(transparent)]
    Gnss(#[from] crate::gnss_csv::GnssCsvError),
    /// Too few poses, and the detector can tell which orientation is missing: what to do next.
    #[error("{refusal}; next: {}", .next.instruction())]
    TooFewPoses {
        /// The calibration's refusal ([`CalibrationError::TooFewPoses`]; the message, not a cause).
        refusal: CalibrationError,
        /// The orientation still missing.
        next: compassd_model::pose::Orientation,
    },
    /// The calibration's matrices cannot be inverted.
    #[error(
        "the calibration is singular (its matrices cannot be inverted); record again, turning the module \
         through many different orientations"
    )]
    Singular,
}

fn file_err<'a>(
    path: &'a Path,
    action: &'static str,
) -> impl FnOnce(std::io::Error) -> OfflineError + 'a {
    move |source| OfflineError::File {
        path: path.to_owned(),
        action,
        source,
    }
}

/// What is wrong with a file `score` reads (shown inside [`OfflineError::Score`]).
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ScoreProblem {
    /// The CSV reader failed on the header (an OS error, bytes that are not UTF-8).
    #[error("the header: {failure}")]
    Header {
        /// The reader's error.
        failure: crate::csvio::ReadFailure,
    },
    /// The CSV reader failed on a row (an OS error, a row of another length, bytes that are not UTF-8).
    #[error("line {line}: {failure}")]
    Row {
        /// The line.
        line: usize,
        /// The reader's error.
        failure: crate::csvio::ReadFailure,
    },
    /// A column the score needs is missing.
    #[error("no `{name}` column in the header")]
    NoColumn {
        /// The column.
        name: &'static str,
    },
    /// A row's time is not a number.
    #[error("line {line}: `t` is not a number")]
    Time {
        /// The line.
        line: usize,
    },
    /// The two files' times differ.
    #[error("line {line}: t = {applied_s} s but the truth has {truth_s} s: the files are not from the same recording")]
    Mismatch {
        /// The line.
        line: usize,
        /// The applied row's time, s.
        applied_s: f64,
        /// The truth row's time, s.
        truth_s: f64,
    },
    /// Nothing to score.
    #[error("no still rows with a heading to score")]
    NoStillRows,
    /// The truth's motion contradicts the recording's own vectors: it is another recording's truth.
    #[error(
        "not this recording's truth: at {contradictions} of {pairs} pairs of rows 1 s apart the truth's attitude \
         and the recording's own field and gravity contradict each other (the module did not turn by the \
         truth, but its field moved by more than 5 % of its magnitude; or it turned by more than 20° by the \
         truth, while neither its field nor its gravity moved), first at t = {first_s:.2} s; nothing was \
         scored: give the truth written with this recording (`compassd synth --truth FILE` writes both with \
         one --seed), and `compassd apply` that recording"
    )]
    OtherRecording {
        /// Pairs of rows the truth and the recording contradict each other at.
        contradictions: usize,
        /// Pairs of rows checked.
        pairs: usize,
        /// The first contradiction's time, s.
        first_s: f64,
    },
}

fn score_err(path: &Path, problem: ScoreProblem) -> OfflineError {
    OfflineError::Score {
        path: path.to_owned(),
        problem,
    }
}

/// A recording's rows as [`RawReader`] reads them, each failure naming the file.
struct RawRows {
    rows: RawReader<BufReader<File>>,
    path: PathBuf,
    /// The file's size, bytes (0 when unknown).
    len: u64,
}

impl RawRows {
    /// Bytes read so far.
    fn position_bytes(&self) -> u64 {
        self.rows.position_bytes()
    }
}

impl Iterator for RawRows {
    type Item = Result<crate::csvio::RawRow, OfflineError>;

    fn next(&mut self) -> Option<Self::Item> {
        let row = self.rows.next()?;
        Some(row.map_err(|source| OfflineError::Csv {
            path: self.path.clone(),
            source,
        }))
    }
}

/// The recording `input` opened and its header checked.
fn raw_rows(input: &Path) -> Result<RawRows, OfflineError> {
    let f = File::open(input).map_err(file_err(input, "cannot open"))?;
    let len = f.metadata().map(|m| m.len()).unwrap_or(0);
    let rows = RawReader::new(BufReader::new(f)).map_err(|source| OfflineError::Csv {
        path: input.to_owned(),
        source,
    })?;
    Ok(RawRows {
        rows,
        path: input.to_owned(),
        len,
    })
}

/// How far `calibrate` has read its recording, every 4096 rows: the caller shows it (core prints nothing).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReadProgress {
    /// Bytes read.
    pub bytes: u64,
    /// The recording's size, bytes (0 when unknown).
    pub total_bytes: u64,
    /// Static poses found so far.
    pub poses: usize,
}

/// What `calibrate` found in a recording.
#[derive(Debug)]
pub struct CalibrateOutcome {
    /// The calibration file (its `[quality] failed_gates` empty until a caller writes it with `--force`).
    pub file: CalibrationFile,
    /// The calibration.
    pub calibration: Calibration,
    /// The quality gates it failed (the same gates as `--calibrate`'s).
    pub failed_gates: Vec<GateFailure>,
    /// Rows read.
    pub rows: u64,
    /// Duration of the recording, seconds.
    pub duration_s: f64,
    /// Static intervals that repeated a pose, moved, or were too short.
    pub duplicates: u64,
    /// Static intervals found to be motion.
    pub moving: u64,
}

/// [`calibrate_recording_with`] with the `[calibration]` table's defaults.
pub fn calibrate_recording(
    input: &Path,
    source: &FieldSource,
) -> Result<CalibrateOutcome, OfflineError> {
    calibrate_recording_with(input, source, &CalibrationPolicy::default())
}

/// Streams a recording through the one calibration pipeline (pose detector, robust calibration, gates) with
/// the stop rule and gates of `cfg`.
pub fn calibrate_recording_with(
    input: &Path,
    source: &FieldSource,
    cfg: &CalibrationPolicy,
) -> Result<CalibrateOutcome, OfflineError> {
    calibrate_recording_observed(input, source, cfg, &mut |_| {})
}

/// [`calibrate_recording_with`], telling `progress` how far it has read.
pub fn calibrate_recording_observed(
    input: &Path,
    source: &FieldSource,
    cfg: &CalibrationPolicy,
    progress: &mut dyn FnMut(ReadProgress),
) -> Result<CalibrateOutcome, OfflineError> {
    let refs = references(source, &input.display().to_string())?;
    let mut rows = raw_rows(input)?;
    let len = rows.len;
    let mut calibrator = Calibrator::new(pipeline_settings(&refs, cfg));
    let (mut n, mut first_t, mut last_t) = (0u64, None, 0.0);
    while let Some(row) = rows.next() {
        let row = row?;
        n += 1;
        first_t.get_or_insert(row.t_s);
        last_t = row.t_s;
        if let Some(p) = calibrator.push(row.sample()) {
            if let PoseEvent::Accepted(_) = p.event {
                tracing::debug!(target: "compassd::offline", poses = p.poses, t_s = row.t_s, "pose accepted");
            }
        }
        if n % 4096 == 0 {
            progress(ReadProgress {
                bytes: rows.position_bytes(),
                total_bytes: len,
                poses: calibrator.poses().len(),
            });
        }
    }
    let next = calibrator.missing().and_then(|m| match m {
        Missing::Poses { next, .. } => next,
        _ => None,
    });
    let outcome = calibrator.finish().map_err(|e| {
        // Add the orientation still missing when the detector can tell.
        match (&e, next) {
            (CalibrationError::TooFewPoses { .. }, Some(next)) => {
                OfflineError::TooFewPoses { refusal: e, next }
            }
            _ => OfflineError::Calibration(e),
        }
    })?;
    let file = CalibrationFile::stamped(&outcome.calibration, refs.conditions)
        .ok_or(OfflineError::Singular)?;
    Ok(CalibrateOutcome {
        file,
        calibration: outcome.calibration,
        failed_gates: outcome.failed_gates,
        rows: n,
        duration_s: first_t.map_or(0.0, |f| last_t - f),
        duplicates: outcome.detector.duplicates,
        moving: outcome.detector.moving,
    })
}

/// The predicted heading error (1σ) the temperature model's own uncertainty leaves, at the temperatures a
/// calibration is reported at ([`report_temperatures_c`]: the calibrated range's ends and the operating range's,
/// `[calibration] operating_range_c`). Information only: no gate depends on it.
#[derive(Debug, Clone, PartialEq)]
pub struct TemperatureHeadingErrors {
    /// No coefficient was fitted: every figure is the prior's uncertainty alone.
    pub prior_only: bool,
    /// Per temperature (°C, ascending), the figure or why there is none there.
    pub at: Vec<(
        f64,
        Result<TemperatureHeadingError, TemperatureHeadingErrorError>,
    )>,
}

impl TemperatureHeadingErrors {
    /// The figures of a calibration file (its corrector, installation layer included, `Q` values and dip), at
    /// the ends of its calibrated range and of `operating_range_c`; `None` when it has no temperature model.
    pub fn of(file: &CalibrationFile, operating_range_c: [f64; 2]) -> Option<Self> {
        let model = file.temperature_model()?;
        let geometry = HeadingGeometry {
            gravity_mps2: file.quality.accel.reference,
            field: file.quality.mag.reference,
            dip_deg: file.alignment.dip_deg,
        };
        let base = file.corrector();
        let at = report_temperatures_c(&model, (operating_range_c[0], operating_range_c[1]))
            .into_iter()
            .map(|t| (t, heading_error_at(&base, &model, &geometry, t)))
            .collect();
        Some(Self {
            prior_only: !model.any_fitted(),
            at,
        })
    }

    /// One line for the summaries: `predicted heading error from the temperature model's uncertainty (1σ, …):
    /// 0.00° at 25.0 °C, 3.14° at -30.0 °C (extrapolated), …`.
    pub fn line(&self) -> String {
        let figures: Vec<String> = self
            .at
            .iter()
            .map(|(t, r)| match r {
                Ok(e) => format!(
                    "{:.2}° at {t:.1} °C{}",
                    e.rms_deg,
                    if e.extrapolated {
                        " (extrapolated)"
                    } else {
                        ""
                    }
                ),
                Err(e) => format!("none at {t:.1} °C ({e})"),
            })
            .collect();
        format!(
            "predicted heading error from the temperature model's uncertainty (1σ, RMS over {HEADINGS} headings \
             level and ±{TILT_DEG:.0}° tilt): {}{}\n",
            figures.join(", "),
            if self.prior_only {
                "; prior only: calibrate over a wider temperature span to reduce it"
            } else {
                ""
            }
        )
    }

    /// The JSON object of `compassd calibrate --json` and `quality.json` (`temperature_heading_error`).
    pub fn json(&self) -> serde_json::Value {
        let at: Vec<serde_json::Value> = self
            .at
            .iter()
            .map(|(t, r)| match r {
                Ok(e) => serde_json::json!({
                    "temperature_c": t,
                    "heading_error_deg": e.rms_deg,
                    "level_heading_error_deg": e.level_rms_deg,
                    "max_heading_error_deg": e.max_deg,
                    "extrapolated": e.extrapolated,
                }),
                Err(e) => serde_json::json!({ "temperature_c": t, "error": e.to_string() }),
            })
            .collect();
        serde_json::json!({
            "basis": format!(
                "1σ from the temperature coefficients' 1σ, RMS over {HEADINGS} headings level and ±{TILT_DEG:.0}° \
                 of pitch and of roll; the calibration's own error at the reference temperature is \
                 quality.predicted_heading_error_deg"
            ),
            "prior_only": self.prior_only,
            "at": at,
        })
    }
}

/// The calibration file as JSON with [`TemperatureHeadingErrors::json`] added as `temperature_heading_error`
/// (when it has a temperature model): what `compassd calibrate --json` prints and `--calibrate` saves as
/// `quality.json`.
pub fn quality_json(
    file: &CalibrationFile,
    operating_range_c: [f64; 2],
) -> Result<serde_json::Value, serde_json::Error> {
    let mut v = serde_json::to_value(file)?;
    if let (Some(t), Some(obj)) = (
        TemperatureHeadingErrors::of(file, operating_range_c),
        v.as_object_mut(),
    ) {
        obj.insert("temperature_heading_error".into(), t.json());
    }
    Ok(v)
}

/// A human-readable summary of a calibration, every number with its unit; with a temperature model, the heading
/// error its uncertainty leaves at the ends of the calibrated range and of `operating_range_c` (°C).
pub fn summary(o: &CalibrateOutcome, operating_range_c: [f64; 2]) -> String {
    use std::fmt::Write as _;
    let c = &o.calibration;
    let f = &o.file;
    let mut s = String::new();
    let field_unit = if c.is_relative() { "(relative)" } else { "µT" };
    let _ = writeln!(
        s,
        "{} samples, {:.1} s; {} static poses ({} repeats and {} moving intervals skipped); {} used, {} rejected",
        o.rows,
        o.duration_s,
        c.poses_total,
        o.duplicates,
        o.moving,
        c.poses_used,
        c.rejected.len()
    );
    sensor_lines(&mut s, c, f, field_unit);
    heading_lines(&mut s, c, f, field_unit);
    if let Some(t) = &c.temperature {
        s.push_str(&temperature_summary(t, c));
    }
    if let Some(t) = TemperatureHeadingErrors::of(f, operating_range_c) {
        s.push_str(&t.line());
    }
    for r in &c.rejected {
        let _ = writeln!(
            s,
            "rejected pose {} at {:.1} s: {} ({:.1}σ of its own noise)",
            r.pose_index, r.t_start_s, r.reason, r.score_sigma
        );
    }
    for g in &o.failed_gates {
        let _ = writeln!(s, "FAILED GATE {}: {g}", g.key());
    }
    if c.is_relative() {
        let _ = writeln!(
            s,
            "note: the local field was not given, so the magnetometer calibration is RELATIVE: headings are \
             unaffected, field magnitudes are in units of the local field; give --field-ut or --lat/--lon for µT"
        );
    }
    s
}

/// [`summary`]'s lines of each sensor: its residuals, scale, axes and bias with their 1σ.
fn sensor_lines(s: &mut String, c: &Calibration, f: &CalibrationFile, field_unit: &str) {
    use std::fmt::Write as _;
    for (name, t, unit, count_unit) in [
        ("accelerometer", &c.accel, "m/s²", "counts/(m/s²)"),
        ("magnetometer", &c.mag, field_unit, "counts/µT"),
    ] {
        let q = &t.quality;
        let held = q.held_out_rms.map_or("n/a".to_owned(), |h| {
            format!("{h:.4} {unit} ({} poses)", q.held_out_poses)
        });
        let _ = writeln!(
            s,
            "{name}: |u| − Q RMS {:.4} {unit} ({:.3} % of Q = {:.4} {unit}), max {:.4} {unit}, held-out {held}, χ²/dof {:.2}, condition {:.1}",
            q.rms_residual, q.rms_residual_pct, q.reference, q.max_residual, q.chi2_reduced, q.condition_number
        );
        let p = t.params.to_vector();
        let deg = t.params.nonorthogonality_deg();
        let sec = if name == "accelerometer" {
            &f.accel
        } else {
            &f.mag
        };
        let _ = writeln!(
            s,
            "  scale {:.3} ± {:.3}, {:.3} ± {:.3}, {:.3} ± {:.3} {count_unit}",
            p[0], q.sigma[0], p[1], q.sigma[1], p[2], q.sigma[2]
        );
        let _ = writeln!(
            s,
            "  axes α {:.3} ± {:.3}°, β {:.3} ± {:.3}°, γ {:.3} ± {:.3}° (90° = orthogonal)",
            deg.x,
            sec.sigma.nonorthogonality_deg[0],
            deg.y,
            sec.sigma.nonorthogonality_deg[1],
            deg.z,
            sec.sigma.nonorthogonality_deg[2]
        );
        let _ = writeln!(
            s,
            "  bias {:.2} ± {:.2}, {:.2} ± {:.2}, {:.2} ± {:.2} counts",
            p[6], q.sigma[6], p[7], q.sigma[7], p[8], q.sigma[8]
        );
    }
}

/// [`summary`]'s lines of the alignment, the dip, the predicted heading error, what rejection catches and
/// the consistency.
fn heading_lines(s: &mut String, c: &Calibration, f: &CalibrationFile, field_unit: &str) {
    use std::fmt::Write as _;
    let a = &f.alignment;
    let _ = writeln!(
        s,
        "alignment (magnetometer → accelerometer): φ {:.3} ± {:.3}°, θ {:.3} ± {:.3}°, ψ {:.3} ± {:.3}°",
        a.misalignment_deg[0],
        a.misalignment_sigma_deg[0],
        a.misalignment_deg[1],
        a.misalignment_sigma_deg[1],
        a.misalignment_deg[2],
        a.misalignment_sigma_deg[2]
    );
    let wmm = f
        .conditions
        .wmm_dip_deg
        .map_or(String::new(), |d| format!(" (WMM {d:.2}°)"));
    let _ = writeln!(
        s,
        "dip {:.3} ± {:.3}°{wmm}, pose dip RMS {:.3}°",
        a.dip_deg, a.dip_sigma_deg, c.dip_rms_residual_deg
    );
    let _ = writeln!(
        s,
        "predicted heading error (1σ): {:.3}° level, {:.3}° over level and ±30° tilt",
        c.predicted_heading_error_level_deg, c.predicted_heading_error_deg
    );
    let _ = writeln!(
        s,
        "rejection catches at every pose used: {:.3} {field_unit} of |m|, {:.4} m/s² of |a|, {:.3}° of dip; a \
         disturbance it misses one time in five could move the heading by {:.3}° at most",
        c.detectable.field, c.detectable.gravity_mps2, c.detectable.dip_deg, c.undetected_heading_effect_deg
    );
    let _ = writeln!(
        s,
        "consistency with the poses' own noise (χ²/dof, limit): gravity {:.2} ({:.2}), field {:.2} ({:.2}), dip {:.2} ({:.2})",
        c.accel.quality.chi2_reduced,
        c.chi2_threshold[0],
        c.mag.quality.chi2_reduced,
        c.chi2_threshold[1],
        c.dip_chi2_reduced,
        c.chi2_threshold[2]
    );
}

/// The temperature model's lines of [`summary`]: every coefficient with its 1σ and where it comes from, and
/// for those held at the prior the temperature span that would determine them.
pub fn temperature_summary(
    t: &compassd_model::temperature::TemperatureModel,
    c: &Calibration,
) -> String {
    use compassd_model::temperature::{CoefficientSource, TriadTemperature};
    use std::fmt::Write as _;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "temperature model: parameters above at {:.1} °C, calibrated over {:.1} … {:.1} °C (outside: extrapolated); {}",
        t.reference_c,
        t.range_c.0,
        t.range_c.1,
        if t.any_fitted() {
            "coefficients fitted where the poses determine them"
        } else {
            "the poses do not span enough temperature: every coefficient is the prior"
        }
    );
    let field_unit = if c.is_relative() { "(relative)" } else { "µT" };
    let triads: [(&str, &TriadTemperature, nalgebra::Vector3<f64>, f64, &str); 2] = [
        (
            "accelerometer",
            &t.accel,
            c.accel.params.scale,
            1e3 / compassd_model::geo::STANDARD_GRAVITY_MPS2,
            "mg",
        ),
        ("magnetometer", &t.mag, c.mag.params.scale, 1.0, field_unit),
    ];
    // One line, not twelve, when no coefficient can be told from these poses (one temperature).
    let uninformed = |tt: &TriadTemperature| {
        tt.scale_per_c
            .iter()
            .chain(tt.bias_counts_per_c.iter())
            .all(|co| {
                co.source == CoefficientSource::Prior
                    && !co.span_needed_c.is_some_and(f64::is_finite)
            })
    };
    if uninformed(&t.accel) && uninformed(&t.mag) {
        let _ = writeln!(
            s,
            "  all 12 tempcos (sensitivity and bias, both sensors) are the prior: these poses carry no \
             information on them; record over a span of temperatures to fit them"
        );
        return s;
    }
    for (name, tt, scale, unit_factor, unit) in triads {
        let describe =
            |co: &compassd_model::temperature::Coefficient, value: f64, sigma: f64, u: &str| {
                let src = match co.source {
                    CoefficientSource::Fitted => "fitted".to_owned(),
                    CoefficientSource::Prior => match co.span_needed_c {
                        Some(span) if span.is_finite() => {
                            format!("prior; a span of about {span:.0} °C would determine it")
                        }
                        _ => "prior; these poses carry no information on it".to_owned(),
                    },
                };
                format!("{value:+.4} ± {sigma:.4} {u} ({src})")
            };
        let axes = ["x", "y", "z"];
        let sens: Vec<String> = (0..3)
            .map(|i| {
                let co = &tt.scale_per_c[i];
                format!(
                    "{} {}",
                    axes[i],
                    describe(co, co.value * 100.0, co.sigma * 100.0, "%/°C")
                )
            })
            .collect();
        let bias: Vec<String> = (0..3)
            .map(|i| {
                let co = &tt.bias_counts_per_c[i];
                let k = unit_factor / scale[i];
                format!(
                    "{} {}",
                    axes[i],
                    describe(co, co.value * k, co.sigma * k, &format!("{unit}/°C"))
                )
            })
            .collect();
        let _ = writeln!(s, "  {name} sensitivity tempco: {}", sens.join("; "));
        let _ = writeln!(
            s,
            "  {name} bias tempco (beyond the sensitivity's): {}",
            bias.join("; ")
        );
    }
    s
}

/// The column `apply` adds when the calibration has a temperature model: 1 when the row's temperature is
/// outside the calibrated range (the correction is an extrapolation), 0 inside, empty without a temperature.
pub const EXTRAPOLATED_COLUMN: &str = "temperature_extrapolated";

/// The columns `apply` adds after the others: the attitude estimator's 1σ and how the heading was made
/// (`compassd_model::attitude`): `heading_sigma_deg`, `pitch_sigma_deg`, `roll_sigma_deg` (degrees),
/// `attitude_quality` (`initialising`, `still`, `gnss_aided`, `unaided`, `carried`, `seaway`), `dynamic` and
/// `gnss_aided` (0 or 1).
pub const ATTITUDE_COLUMNS: [&str; 6] = [
    "heading_sigma_deg",
    "pitch_sigma_deg",
    "roll_sigma_deg",
    "attitude_quality",
    "dynamic",
    "gnss_aided",
];

/// `attitude_quality` of a row `apply` solved on its own (no estimator): see [`AttitudeMode::Plain`].
pub const PLAIN_QUALITY: &str = "plain";

/// The estimator's columns of one row (empty where the heading is undefined).
#[derive(Debug, Clone, Copy, serde::Serialize)]
struct AttitudeColumns {
    heading_sigma_deg: Option<Fixed>,
    pitch_sigma_deg: Option<Fixed>,
    roll_sigma_deg: Option<Fixed>,
    attitude_quality: Option<&'static str>,
    dynamic: Option<u8>,
    gnss_aided: Option<u8>,
}

/// Who makes `apply`'s heading, roll and pitch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum AttitudeMode {
    /// The estimator on a vehicle (the calibration has an installation layer, or GNSS is given), else
    /// the plain tilt compensation.
    #[default]
    Auto,
    /// The attitude estimator (a road vehicle's model).
    Estimator,
    /// Each row's own tilt compensation (a module turned by hand, a turntable): the estimator's road model
    /// would lag a hand's rotation.
    Plain,
}

/// How [`apply`] makes its rows' attitude, besides the calibration.
#[derive(Debug, Clone, Copy, Default)]
pub struct ApplySettings<'g> {
    /// Magnetic declination, degrees east, for the true heading (the calibration's when `None`).
    pub declination_deg: Option<f64>,
    /// GNSS velocity fixes on the recording's clock that aid the estimator (none: unaided).
    pub gnss: &'g [compassd_model::gnss::GnssFix],
    /// Who makes the heading, roll and pitch.
    pub mode: AttitudeMode,
    /// Where the GNSS antenna is from the module, vehicle axes, m (`installation.antenna_m`); `None`: not
    /// declared, the estimator estimates it.
    pub antenna_m: Option<[f64; 3]>,
    /// What the vehicle is (`installation.vehicle`): land keeps the seaway's detection (undecided until the
    /// fixes or the swing say a hull); a declared boat gets the marine model from the first sample, and the
    /// estimator in `Auto` whatever the file and the fixes, as the service serves it.
    pub vehicle: compassd_config::VehicleKind,
}

/// A stretch of an aided recording with no GNSS fix for longer than the estimator waits for one
/// (`gnss_timeout_s`): its rows are served without GNSS, as the service serves them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GnssGap {
    /// The last fix before it (or the recording's first row), s on the recording's clock.
    pub start_s: f64,
    /// Until the next fix (or the recording's last row), s.
    pub length_s: f64,
}

/// What [`apply`] did besides writing the rows.
#[derive(Debug, Clone, PartialEq)]
pub struct Applied {
    /// Rows written.
    pub rows: u64,
    /// What the estimator held at the end (`None` when the rows were the plain tilt compensation's).
    pub estimator: Option<EstimatorEnd>,
    /// The recording's field is not the calibration's (the median over its rows, for the warning).
    pub field: Option<FieldMismatch>,
    /// The largest a row's 1σ was widened by for the field (the service's rule,
    /// [`crate::health::FieldCheck`]), degrees; `None` when none was.
    pub field_sigma_deg: Option<f64>,
    /// Stretches without a GNSS fix (only with fixes given and the estimator making the rows).
    pub gnss_gaps: Vec<GnssGap>,
    /// Rows written with quality `course_mismatch`: the GNSS course disagreed with the heading on the
    /// straights (a module turned in its mount that the swing was not told), counted as they are made.
    pub course_mismatch: u64,
    /// A land vehicle's installation with A not measured and fixes given: what the course while straight says A
    /// is ([`CourseOffset`]).
    pub course_offset: Option<CourseOffset>,
}

/// The heading offset A that an aided land drive's GNSS course shows, when the installation's is not measured
/// (`swing --gnss`'s estimate, [`compassd_model::heading_offset::estimate_heading_offset_weighted`], on the rows'
/// own headings).
#[derive(Debug, Clone, PartialEq)]
pub enum CourseOffset {
    /// Good enough to say: its 1σ at most [`COURSE_OFFSET_MAX_SIGMA_DEG`].
    Measured(compassd_model::heading_offset::HeadingOffset),
    /// Too little straight driving, or too scattered a result (its 1σ beyond the limit).
    Unclear(String),
}

/// Largest 1σ of A from an `apply` drive's course worth telling: the service's learning writes none less sure
/// ([`crate::heading_offset_learning::HeadingOffsetLearning::max_sigma_deg`]).
pub const COURSE_OFFSET_MAX_SIGMA_DEG: f64 = 0.3;

/// The service's default `health.field_residual_warn_pct`: a field further than this from the calibration's
/// reference is iron (or a place) the calibration does not correct.
const FIELD_MISMATCH_WARN_PCT: f64 = 3.0;

/// A recording whose field does not have the calibration's magnitude (the median over its rows, beyond
/// [`FIELD_MISMATCH_WARN_PCT`]): iron the calibration does not correct (a vehicle never swung) or another place's
/// field. The field's magnitude is all `apply` sees of it: the iron is at least that large, so the heading error
/// it implies ([`FieldMismatch::heading_sigma_deg`], the service's rule) widens every row's 1σ.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FieldMismatch {
    /// The median of the rows' field magnitude (µT, or relative to the calibration's when it has none).
    pub median_field: f64,
    /// The calibration's reference field, the same unit.
    pub reference_field: f64,
    /// The median of the rows' dip, degrees.
    pub median_dip_deg: f64,
    /// Whether the field is relative (no µT).
    pub relative: bool,
}

impl FieldMismatch {
    /// The field's distance from the calibration's, percent of the calibration's.
    pub fn off_pct(&self) -> f64 {
        100.0 * (self.median_field / self.reference_field - 1.0)
    }

    /// The 1σ heading error the mismatch implies, degrees: the service's for an installation never swung
    /// ([`crate::health::unswung_heading_sigma_deg`], from the intensity alone: a dip needs a stop to compare).
    pub fn heading_sigma_deg(&self) -> f64 {
        crate::health::unswung_heading_sigma_deg(
            self.reference_field,
            self.median_dip_deg,
            self.off_pct(),
            0.0,
        )
    }

    /// A first pass over the recording: its corrected rows' field and dip, judged against the calibration.
    fn of_recording(
        calibration: &CalibrationFile,
        input: &Path,
    ) -> Result<Option<Self>, OfflineError> {
        let (mut fields, mut dips) = (Vec::new(), Vec::new());
        for row in raw_rows(input)? {
            let row = row?;
            let at = calibration
                .corrector_at(row.temperature_c)
                .and_then(|(c, _)| {
                    compassd_model::heading::attitude(
                        &c.accel(&row.accel),
                        &c.mag(&row.field_reading()),
                    )
                });
            if let Some(at) = at.filter(|at| at.field.is_finite() && at.dip_deg.is_finite()) {
                fields.push(at.field);
                dips.push(at.dip_deg);
            }
        }
        Ok(Self::judge(
            &mut fields,
            &mut dips,
            calibration.quality.mag.reference,
            calibration.relative_field,
        ))
    }

    fn judge(fields: &mut [f64], dips: &mut [f64], reference: f64, relative: bool) -> Option<Self> {
        let median = |v: &mut [f64]| {
            v.sort_by(f64::total_cmp);
            v.get(v.len() / 2).copied()
        };
        let m = FieldMismatch {
            median_field: median(fields)?,
            reference_field: reference,
            median_dip_deg: median(dips)?,
            relative,
        };
        (reference > 0.0 && m.off_pct().abs() > FIELD_MISMATCH_WARN_PCT).then_some(m)
    }
}

/// What the attitude estimator of an [`apply`] run held at its end (read back from it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EstimatorEnd {
    /// The GNSS antenna's offset from the module and its 1σ per axis, m ([`AttitudeEstimator::antenna_m`]),
    /// when the estimator estimated it (not declared, not a declared boat).
    pub antenna_m: Option<([f64; 3], [f64; 3])>,
    /// What it did with the fixes.
    pub fixes: compassd_model::attitude::FixCounts,
}

/// Applies a calibration to a recording, streaming. With a temperature model in the file, each row is
/// corrected at its `temperature_c` (see [`EXTRAPOLATED_COLUMN`]).
///
/// On a vehicle (see [`AttitudeMode`]) heading, roll and pitch are the attitude estimator's
/// (`compassd_model::attitude`, the service's own), run over the rows in order and aided by `settings.gnss`
/// when given; its 1σ and quality follow in [`ATTITUDE_COLUMNS`]. Otherwise each row's own tilt compensation,
/// with the calibration's predicted heading error as its 1σ and quality `plain`. Dip and field stay each row's
/// own.
pub fn apply(
    calibration: &CalibrationFile,
    input: &Path,
    output: &mut dyn Write,
    settings: &ApplySettings,
) -> Result<Applied, OfflineError> {
    let ApplySettings {
        declination_deg,
        gnss,
        mode,
        antenna_m,
        vehicle,
    } = *settings;
    let boat = vehicle == compassd_config::VehicleKind::Boat;
    let use_estimator = match mode {
        AttitudeMode::Estimator => true,
        AttitudeMode::Plain => false,
        AttitudeMode::Auto => boat || calibration.installation.is_some() || !gnss.is_empty(),
    };
    let field = FieldMismatch::of_recording(calibration, input)?;
    let rows = raw_rows(input)?;
    let declination = declination_deg.or(calibration.conditions.declination_deg);
    // With a temperature model, each row is corrected at its own temperature and flagged when that is
    // outside the calibrated range.
    let tempered = calibration.temperature.is_some();
    let mut header = applied_header(calibration.relative_field, declination.is_some());
    if tempered {
        header.push(EXTRAPOLATED_COLUMN.into());
    }
    header.extend(ATTITUDE_COLUMNS.map(String::from));
    let out = writer_with_header(output, header).map_err(|e| output_err(io_error(e)))?;
    let settings = compassd_model::attitude::AttitudeSettings {
        antenna_m: antenna_m.map(nalgebra::Vector3::from),
        ..crate::attitude_setup::attitude_settings_for(calibration, declination, vehicle)
    };
    let gaps =
        (use_estimator && !gnss.is_empty()).then(|| GapTracker::new(settings.gnss_timeout_s));
    // A land drive with fixes, on an installation whose A nobody measured: the course can tell A (with a
    // declination: the course is true north, the heading magnetic).
    let a_unknown = use_estimator
        && !boat
        && !gnss.is_empty()
        && calibration
            .installation
            .as_ref()
            .is_some_and(|i| matches!(i.heading_offset_source.as_deref(), None | Some("unknown")));
    let mut applier = Applier {
        calibration,
        declination,
        tempered,
        use_estimator,
        estimator: AttitudeEstimator::new(settings).map_err(OfflineError::Attitude)?,
        fixes: gnss.iter().peekable(),
        last_t: None,
        // The spread over half a second before a plain row (a few samples' noise, short enough to end soon
        // after a turn), the acceleration's RMS over a second (a brake or a sway's orbit turning across f).
        plain_sigma: compassd_model::plain_sigma::PlainSigma::new(
            0.5,
            1.0,
            calibration.quality.accel.reference,
        ),
        // The service's rule on the same samples: in a vehicle (the estimator makes the rows) never swung, the
        // floor of iron the limits would not show; the field off the calibration's, what it shows.
        field_check: crate::health::RecordingFieldCheck::new(
            &crate::health::HealthSettings::new(&compassd_config::Settings::default().health)
                .in_vehicle(use_estimator, calibration.installation.is_some()),
        ),
        active: crate::active::ActiveCalibration::from_file(calibration, declination),
        field_sigma_deg: None,
        gaps,
        course_mismatch: 0,
        course_headings: (a_unknown && declination.is_some()).then(Vec::new),
        heading_offset_sigma_deg: calibration
            .installation
            .as_ref()
            .map_or(0.0, |i| i.heading_offset_heading_sigma_deg()),
        seaway_seen: false,
        out,
    };
    let mut n = 0;
    for row in rows {
        applier.row(&row?)?;
        n += 1;
    }
    applier.out.flush().map_err(output_err)?;
    let course_offset = match (applier.course_headings.take(), declination) {
        (Some(headings), Some(d)) if !applier.seaway_seen => Some(course_offset(
            gnss,
            &headings,
            d,
            applier.estimator.settings().gnss_velocity_sigma_mps,
        )),
        // The course is true, the heading magnetic: without a declination they cannot be compared (qa6's
        // drive said nothing of why no A was reported).
        (None, None) if a_unknown && !applier.seaway_seen => Some(CourseOffset::Unclear(
            "no declination is known (the course is true north, the heading magnetic): give --declination-deg \
             or a calibration made with one"
                .to_owned(),
        )),
        _ => None,
    };
    let end = applier.use_estimator.then(|| {
        let (held, sigma) = applier.estimator.antenna_m();
        EstimatorEnd {
            antenna_m: applier
                .estimator
                .antenna_estimated()
                .then(|| (held.into(), sigma.into())),
            fixes: applier.estimator.fix_counts(),
        }
    });
    Ok(Applied {
        rows: n,
        estimator: end,
        field,
        field_sigma_deg: applier.field_sigma_deg,
        gnss_gaps: applier.gaps.map(GapTracker::finish).unwrap_or_default(),
        course_mismatch: applier.course_mismatch,
        course_offset,
    })
}

/// A from the course while straight against the rows' headings, as `swing --gnss` weighs it (the receiver's
/// velocity noise, never below the estimator's).
fn course_offset(
    fixes: &[compassd_model::gnss::GnssFix],
    headings: &[(f64, f64, f64)],
    declination_deg: f64,
    default_velocity_sigma_mps: f64,
) -> CourseOffset {
    use compassd_model::heading_offset::{
        estimate_heading_offset_weighted, receiver_velocity_noise_mps, HeadingOffsetSettings,
    };
    let straight = HeadingOffsetSettings::default();
    let velocity_sigma_mps = receiver_velocity_noise_mps(fixes, straight.min_speed_mps)
        .map_or(default_velocity_sigma_mps, |s| {
            s.max(default_velocity_sigma_mps)
        });
    match estimate_heading_offset_weighted(
        fixes,
        headings,
        declination_deg,
        &straight,
        velocity_sigma_mps,
    ) {
        Ok(e) if e.sigma_deg <= COURSE_OFFSET_MAX_SIGMA_DEG => CourseOffset::Measured(e),
        Ok(e) => CourseOffset::Unclear(format!(
            "its course says A = {:+.2}° ± {:.2}° (1σ) over {} straight fixes in {} stretches, too scattered \
             to tell (at most {COURSE_OFFSET_MAX_SIGMA_DEG:.1}°)",
            e.offset_deg, e.sigma_deg, e.fixes, e.stretches
        )),
        Err(e) => CourseOffset::Unclear(e.to_string()),
    }
}

/// Finds the [`GnssGap`]s as the rows and fixes go by.
#[derive(Debug)]
struct GapTracker {
    timeout_s: f64,
    /// The last fix handed over, else the first row.
    since_s: Option<f64>,
    /// A gap under way since this time.
    open: Option<f64>,
    last_row_s: f64,
    gaps: Vec<GnssGap>,
}

impl GapTracker {
    fn new(timeout_s: f64) -> Self {
        Self {
            timeout_s,
            since_s: None,
            open: None,
            last_row_s: f64::NAN,
            gaps: Vec::new(),
        }
    }

    fn fix(&mut self, t_s: f64) {
        if let Some(start_s) = self.open.take() {
            self.gaps.push(GnssGap {
                start_s,
                length_s: t_s - start_s,
            });
        }
        self.since_s = Some(t_s);
    }

    fn row(&mut self, t_s: f64) {
        let since = *self.since_s.get_or_insert(t_s);
        if self.open.is_none() && t_s - since > self.timeout_s {
            self.open = Some(since);
        }
        self.last_row_s = t_s;
    }

    fn finish(mut self) -> Vec<GnssGap> {
        if let Some(start_s) = self.open.take() {
            self.gaps.push(GnssGap {
                start_s,
                length_s: self.last_row_s - start_s,
            });
        }
        self.gaps
    }
}

/// The estimator's inputs and outputs as trace events (target `compassd_core::estimator_input`), the same from
/// the service's session and from `apply`, so that a run and its replay can be diffed line by line
/// (`RUST_LOG=compassd_core::estimator_input=trace`).
pub(crate) fn trace_sample(t_s: f64, e: Option<&compassd_model::attitude::AttitudeEstimate>) {
    tracing::trace!(
        target: "compassd_core::estimator_input",
        t_s,
        heading_deg = e.map(|e| e.heading_deg),
        quality = e.map(|e| e.quality.as_str()),
        "sample"
    );
}

/// A fix handed to the estimator (see [`trace_sample`]), after the sample of device time `after_s`.
pub(crate) fn trace_fix(
    f: &compassd_model::gnss::GnssFix,
    after_s: Option<f64>,
    d: &compassd_model::attitude::FixDisposition,
) {
    tracing::trace!(
        target: "compassd_core::estimator_input",
        t_s = f.t_s,
        speed_mps = f.speed_mps,
        track_deg = f.track_deg,
        climb_mps = f.climb_mps,
        after_s,
        disposition = ?d,
        "fix"
    );
}

/// An output that cannot be written.
fn output_err(e: std::io::Error) -> OfflineError {
    file_err(Path::new("output"), "cannot write")(e)
}

/// `apply`'s state over the rows: the estimator, the fixes not yet handed over, the output.
struct Applier<'a, 'g, W: Write> {
    calibration: &'a CalibrationFile,
    declination: Option<f64>,
    tempered: bool,
    use_estimator: bool,
    estimator: AttitudeEstimator,
    fixes: std::iter::Peekable<std::slice::Iter<'g, compassd_model::gnss::GnssFix>>,
    /// The previous row's time (for the trace of the estimator's inputs).
    last_t: Option<f64>,
    /// A plain row's 1σ from the calibration, the sample's noise and an unseen acceleration.
    plain_sigma: compassd_model::plain_sigma::PlainSigma,
    /// The field against the calibration's, as the service judges it: each heading's 1σ widened by it.
    field_check: crate::health::RecordingFieldCheck,
    /// The calibration as the service holds it (its field and dip).
    active: crate::active::ActiveCalibration,
    /// The largest widening so far, degrees.
    field_sigma_deg: Option<f64>,
    /// The stretches without GNSS, when fixes aid the estimator.
    gaps: Option<GapTracker>,
    /// Rows written as `course_mismatch` so far.
    course_mismatch: u64,
    /// The estimator's headings with their 1σ (A's own left out), for A from the course: `Some` on a land
    /// vehicle's installation with A not measured and fixes given.
    course_headings: Option<Vec<(f64, f64, f64)>>,
    /// A's 1σ in every heading's, degrees (left out of the weights of A's estimate).
    heading_offset_sigma_deg: f64,
    /// The seaway model served a row: the course is not the heading.
    seaway_seen: bool,
    out: csv::Writer<W>,
}

impl<W: Write> Applier<'_, '_, W> {
    /// One row corrected, its attitude made and written.
    fn row(&mut self, row: &crate::csvio::RawRow) -> Result<(), OfflineError> {
        // No solution at the row's temperature (docs/protocol.md 5.6): empty corrected fields and no heading,
        // as the service serves none; the estimator does not see the row.
        let corrected =
            self.calibration
                .corrector_at(row.temperature_c)
                .map(|(c, extrapolated)| {
                    (
                        c.accel(&row.accel),
                        c.mag(&row.field_reading()),
                        extrapolated,
                    )
                });
        // Fixes are handed over once their time has come, as a receiver would give them.
        while let Some(f) = self.fixes.next_if(|f| f.t_s <= row.t_s) {
            let d = self.estimator.push_fix(*f);
            trace_fix(f, self.last_t, &d);
            if let Some(g) = &mut self.gaps {
                g.fix(f.t_s);
            }
        }
        if let Some(g) = &mut self.gaps {
            g.row(row.t_s);
        }
        self.last_t = Some(row.t_s);
        // Heading undefined (zero vector, or field along gravity): empty fields, never a made-up number. A
        // row the estimator refuses (out of order, not finite) is written with its own plain attitude's
        // dip and field only.
        let at = corrected.and_then(|(a, m, _)| compassd_model::heading::attitude(&a, &m));
        let est = if self.use_estimator {
            corrected
                .and_then(|(a, m, _)| {
                    self.estimator
                        .push_sample(AttitudeSample {
                            t_s: row.t_s,
                            accel_mps2: a,
                            field: m,
                        })
                        .ok()
                })
                .filter(|_| at.is_some())
                .inspect(|e| {
                    trace_sample(row.t_s, Some(e));
                })
                .inspect(|e| {
                    self.seaway_seen |= self.estimator.seaway();
                    if let Some(h) = &mut self.course_headings {
                        // A's own 1σ is common to every heading: not a weight between them.
                        let a = self.heading_offset_sigma_deg;
                        let sigma = (e.heading_sigma_deg.powi(2) - a * a).max(0.0).sqrt();
                        h.push((row.t_s, e.heading_deg, sigma));
                    }
                })
        } else {
            corrected
                .zip(at.as_ref())
                .map(|((a, m, _), at)| self.plain(row.t_s, &a, &m, at))
        };
        // Iron the calibration does not correct: no heading is better known than the field says (the
        // service's rule, judged on this row too as the service judges a sample before serving it).
        self.field_check.push(row.sample(), &self.active);
        let check = self.field_check.check();
        if let Some(u) = check.sigma_deg() {
            self.field_sigma_deg = Some(self.field_sigma_deg.map_or(u, |w| w.max(u)));
        }
        let est = est.map(|mut e| {
            e.heading_sigma_deg = check.widened_deg(e.heading_sigma_deg);
            e
        });
        let record = AppliedRecord {
            t: Shown(row.t_s),
            ax: corrected.map(|(a, _, _)| Fixed(a.x, 5)),
            ay: corrected.map(|(a, _, _)| Fixed(a.y, 5)),
            az: corrected.map(|(a, _, _)| Fixed(a.z, 5)),
            mx: corrected.map(|(_, m, _)| Fixed(m.x, 4)),
            my: corrected.map(|(_, m, _)| Fixed(m.y, 4)),
            mz: corrected.map(|(_, m, _)| Fixed(m.z, 4)),
            heading_deg: est.map(|e| Fixed(e.heading_deg, 3)),
            roll_deg: est.map(|e| Fixed(e.roll_deg, 3)),
            pitch_deg: est.map(|e| Fixed(e.pitch_deg, 3)),
            dip_deg: at.as_ref().map(|at| Fixed(at.dip_deg, 3)),
            field: at.as_ref().map(|at| Fixed(at.field, 4)),
        };
        // 1 outside the calibrated range, 0 inside, empty when the row has no temperature. A row without a
        // solution is far outside it.
        let flag = match corrected {
            Some((_, _, extrapolated)) => extrapolated.map(u8::from),
            None => Some(1),
        };
        self.write(record, est.as_ref(), flag)
    }

    /// The row's own solution; its 1σ is the calibration's predicted heading error with the sample's noise
    /// and an unseen acceleration's tilt added ([`compassd_model::plain_sigma`]).
    fn plain(
        &mut self,
        t_s: f64,
        accel: &nalgebra::Vector3<f64>,
        field: &nalgebra::Vector3<f64>,
        at: &compassd_model::heading::Attitude,
    ) -> compassd_model::attitude::AttitudeEstimate {
        let sigma = self.plain_sigma.push(
            t_s,
            accel,
            field,
            at.dip_deg,
            self.calibration.quality.predicted_heading_error_deg,
        );
        compassd_model::attitude::AttitudeEstimate {
            t_s,
            heading_deg: at.heading_deg,
            pitch_deg: at.pitch_deg,
            roll_deg: at.roll_deg,
            heading_sigma_deg: sigma.heading_sigma_deg,
            pitch_sigma_deg: f64::NAN,
            roll_sigma_deg: f64::NAN,
            quality: compassd_model::attitude::AttitudeQuality::Still,
            dynamic: false,
            gnss_aided: false,
        }
    }

    /// The row's record with its true heading, extrapolation flag and attitude columns, as the header has
    /// them.
    fn write(
        &mut self,
        record: AppliedRecord,
        est: Option<&compassd_model::attitude::AttitudeEstimate>,
        flag: Option<u8>,
    ) -> Result<(), OfflineError> {
        let finite = |v: f64| v.is_finite().then_some(Fixed(v, 3));
        let use_estimator = self.use_estimator;
        let columns = AttitudeColumns {
            heading_sigma_deg: est.and_then(|e| finite(e.heading_sigma_deg)),
            pitch_sigma_deg: est.and_then(|e| finite(e.pitch_sigma_deg)),
            roll_sigma_deg: est.and_then(|e| finite(e.roll_sigma_deg)),
            attitude_quality: est.map(|e| {
                if use_estimator {
                    e.quality.as_str()
                } else {
                    PLAIN_QUALITY
                }
            }),
            dynamic: est.filter(|_| use_estimator).map(|e| u8::from(e.dynamic)),
            gnss_aided: est.map(|e| u8::from(e.gnss_aided)),
        };
        if use_estimator
            && est.is_some_and(|e| {
                e.quality == compassd_model::attitude::AttitudeQuality::CourseMismatch
            })
        {
            self.course_mismatch += 1;
        }
        let true_heading = self
            .declination
            .map(|d| est.map(|e| Fixed(compassd_model::heading::wrap_360(e.heading_deg + d), 3)));
        let written = match (true_heading, self.tempered) {
            (Some(h), true) => self.out.serialize((record, h, flag, columns)),
            (Some(h), false) => self.out.serialize((record, h, columns)),
            (None, true) => self.out.serialize((record, flag, columns)),
            (None, false) => self.out.serialize((record, columns)),
        };
        written.map_err(|e| output_err(io_error(e)))
    }
}

/// Heading error of an `apply` output against a truth CSV (`t,heading_deg,...,still`), on still rows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Score {
    /// Rows scored.
    pub rows: usize,
    /// RMS heading error, degrees.
    pub rms_deg: f64,
    /// Largest heading error, degrees.
    pub max_deg: f64,
    /// The 95th percentile of the absolute heading error, degrees (`compassd_model::score`'s rank).
    pub p95_deg: f64,
    /// Mean heading error, degrees.
    pub mean_deg: f64,
}

/// Scores `apply` output against truth, row by row (both files come from the same recording, so the times match).
pub fn score(applied: &Path, truth: &Path) -> Result<Score, OfflineError> {
    let open_csv = |p: &Path| -> Result<csv::Reader<File>, OfflineError> {
        let f = File::open(p).map_err(file_err(p, "cannot open"))?;
        Ok(csv::ReaderBuilder::new()
            .trim(csv::Trim::All)
            .from_reader(f))
    };
    fn read(p: &Path, line: Option<usize>, e: csv::Error) -> OfflineError {
        let failure = crate::csvio::ReadFailure::new(e);
        score_err(
            p,
            match line {
                Some(line) => ScoreProblem::Row { line, failure },
                None => ScoreProblem::Header { failure },
            },
        )
    }
    let column =
        |r: &mut csv::Reader<File>, p: &Path, name: &'static str| -> Result<usize, OfflineError> {
            let h = r.headers().map_err(|e| read(p, None, e))?;
            h.iter()
                .position(|c| c == name)
                .ok_or_else(|| score_err(p, ScoreProblem::NoColumn { name }))
        };
    let (mut a, mut t) = (open_csv(applied)?, open_csv(truth)?);
    let (a_t, a_h) = (
        column(&mut a, applied, "t")?,
        column(&mut a, applied, "heading_deg")?,
    );
    let (t_t, t_h, t_s) = (
        column(&mut t, truth, "t")?,
        column(&mut t, truth, "heading_deg")?,
        column(&mut t, truth, "still")?,
    );
    let mut errors = Vec::new();
    for (line, pair) in a.records().zip(t.records()).enumerate() {
        let line = line + 2;
        let (ra, rt) = match pair {
            (Ok(ra), Ok(rt)) => (ra, rt),
            (Err(e), _) => return Err(read(applied, Some(line), e)),
            (_, Err(e)) => return Err(read(truth, Some(line), e)),
        };
        let num = |r: &csv::StringRecord, i: usize| r.get(i).and_then(|v| v.parse::<f64>().ok());
        let (Some(ta), Some(tt)) = (num(&ra, a_t), num(&rt, t_t)) else {
            return Err(score_err(applied, ScoreProblem::Time { line }));
        };
        if (ta - tt).abs() > 1e-3 {
            return Err(score_err(
                applied,
                ScoreProblem::Mismatch {
                    line,
                    applied_s: ta,
                    truth_s: tt,
                },
            ));
        }
        if rt.get(t_s) != Some("1") {
            continue;
        }
        if let (Some(h), Some(truth_h)) = (num(&ra, a_h), num(&rt, t_h)) {
            errors.push(compassd_model::heading::heading_difference_deg(h, truth_h));
        }
    }
    if errors.is_empty() {
        return Err(score_err(truth, ScoreProblem::NoStillRows));
    }
    let n = errors.len() as f64;
    let p95_deg = compassd_model::score::ErrorStats::of(&errors).map_or(f64::NAN, |s| s.p95_deg);
    Ok(Score {
        rows: errors.len(),
        rms_deg: (errors.iter().map(|e| e * e).sum::<f64>() / n).sqrt(),
        max_deg: errors.iter().fold(0.0, |m, e| m.max(e.abs())),
        p95_deg,
        mean_deg: errors.iter().sum::<f64>() / n,
    })
}

/// The least share of the checked pairs of rows that contradict each other for a truth to be another
/// recording's, and their least number. The right truth has none (a contradiction is physics, not a
/// tolerance: the field does not move in a module that does not turn; measured 0 on drives swung and unswung,
/// hand-held, seaway and the example drive); a stray spike is two pairs. Another recording's truth: 0.17 % (a
/// drive against a seaway's truth, whose waves rarely leave the boat still) to 70 %.
const OTHER_RECORDING_SHARE: f64 = 0.001;
/// See [`OTHER_RECORDING_SHARE`].
const OTHER_RECORDING_MIN: usize = 10;

/// Whether `truth` (`t,heading_deg,roll_deg,pitch_deg,…[,disturbed]`) is the truth of the recording `applied`
/// (`apply`'s output) was made from; two files on the same time base (another seed of the same script, at
/// the same rate) pair row by row, so the time alone cannot tell. Neither file carries an identity, but both
/// carry the motion: a rotation by θ moves any vector in the module by at most 2·sin(θ/2) of its length, so
/// (1) where the truth says the module did not turn over 1 s, the recording's field cannot move, and (2) where
/// the truth says it turned by more than 20°, the field and gravity cannot both stand still (only a rotation
/// about an axis along both leaves both, and the field is not along gravity). Neither depends on the
/// calibration: an error in it scales and shifts the vectors, it does not make them move. Rows the truth marks
/// `disturbed` (a magnet near) are left out. A truth of another recording with the same motion (two still
/// recordings) is not told apart: nothing in the files could.
pub fn check_same_recording(applied: &Path, truth: &Path) -> Result<(), OfflineError> {
    use nalgebra::{Rotation3, Vector3};
    let open_csv = |p: &Path| -> Result<(csv::Reader<File>, csv::StringRecord), OfflineError> {
        let f = File::open(p).map_err(file_err(p, "cannot open"))?;
        let mut r = csv::ReaderBuilder::new()
            .trim(csv::Trim::All)
            .from_reader(f);
        let h = r
            .headers()
            .map_err(|e| {
                score_err(
                    p,
                    ScoreProblem::Header {
                        failure: crate::csvio::ReadFailure::new(e),
                    },
                )
            })?
            .clone();
        Ok((r, h))
    };
    let col = |h: &csv::StringRecord, names: &[&str]| {
        names.iter().find_map(|n| h.iter().position(|c| c == *n))
    };
    let (mut ra, ha) = open_csv(applied)?;
    let (mut rt, ht) = open_csv(truth)?;
    let a_cols = [
        col(&ha, &["t"]),
        col(&ha, &["ax"]),
        col(&ha, &["ay"]),
        col(&ha, &["az"]),
        col(&ha, &["mx", "mxrel"]),
        col(&ha, &["my", "myrel"]),
        col(&ha, &["mz", "mzrel"]),
    ];
    let t_cols = [
        col(&ht, &["t"]),
        col(&ht, &["heading_deg"]),
        col(&ht, &["roll_deg"]),
        col(&ht, &["pitch_deg"]),
    ];
    // Without the columns there is nothing to check; the score says what is missing.
    let (Some(a_cols), Some(t_cols)) = (
        a_cols.into_iter().collect::<Option<Vec<usize>>>(),
        t_cols.into_iter().collect::<Option<Vec<usize>>>(),
    ) else {
        return Ok(());
    };
    let disturbed = col(&ht, &["disturbed"]);
    let num = |r: &csv::StringRecord, i: usize| r.get(i).and_then(|v| v.parse::<f64>().ok());
    // (t, gravity, field) of the recording; (t, attitude) of the truth; unreadable rows are the score's to name.
    let mut rows_a = Vec::new();
    for r in ra.records().map_while(Result::ok) {
        let v: Option<Vec<f64>> = a_cols.iter().map(|&i| num(&r, i)).collect();
        if let Some(v) = v.filter(|v| v.iter().all(|x| x.is_finite())) {
            rows_a.push((
                v[0],
                Vector3::new(v[1], v[2], v[3]),
                Vector3::new(v[4], v[5], v[6]),
            ));
        }
    }
    let mut rows_t = Vec::new();
    for r in rt.records().map_while(Result::ok) {
        let v: Option<Vec<f64>> = t_cols.iter().map(|&i| num(&r, i)).collect();
        let quiet = disturbed.is_none_or(|i| r.get(i) != Some("1"));
        if let Some(v) = v.filter(|v| quiet && v.iter().all(|x| x.is_finite())) {
            let r = Rotation3::from_euler_angles(
                v[2].to_radians(),
                v[3].to_radians(),
                v[1].to_radians(),
            );
            rows_t.push((v[0], r));
        }
    }
    // Paired by time (within 1 ms), as the score pairs them.
    let mut pairs = Vec::new();
    let mut j = 0;
    for (t, g, m) in rows_a {
        while j < rows_t.len() && rows_t[j].0 < t - 1e-3 {
            j += 1;
        }
        if let Some((_, r)) = rows_t.get(j).filter(|(tt, _)| (tt - t).abs() <= 1e-3) {
            pairs.push((t, g, m, *r));
        }
    }
    let mut norms: Vec<f64> = pairs.iter().map(|p| p.2.norm()).collect();
    norms.sort_by(f64::total_cmp);
    let Some(&field) = norms.get(norms.len() / 2).filter(|f| **f > 0.0) else {
        return Ok(());
    };
    let chord = |theta_rad: f64| 2.0 * (theta_rad / 2.0).sin();
    let (mut checked, mut contradictions, mut first_s) = (0usize, 0usize, f64::NAN);
    let mut k = 0;
    for i in 0..pairs.len() {
        let (t0, g0, m0, r0) = &pairs[i];
        // The row 1 s later (pairs are in time order).
        while k < pairs.len() && pairs[k].0 < t0 + 1.0 {
            k += 1;
        }
        let Some((t1, g1, m1, r1)) = pairs.get(k).filter(|p| p.0 - t0 <= 1.5) else {
            continue;
        };
        let theta = (r0.inverse() * r1).angle();
        let moved_field = (m1 - m0).norm() / field;
        let moved_gravity = match (g0.try_normalize(1e-9), g1.try_normalize(1e-9)) {
            (Some(a), Some(b)) => (b - a).norm(),
            _ => continue,
        };
        checked += 1;
        // (1) Still by the truth, the field moved; (2) turned by the truth, nothing moved.
        let still_but_moved = theta < 2f64.to_radians() && moved_field > 3.0 * chord(theta) + 0.05;
        let turned_but_still =
            theta > 20f64.to_radians() && moved_field + moved_gravity < 0.1 * chord(theta);
        if still_but_moved || turned_but_still {
            contradictions += 1;
            if first_s.is_nan() {
                first_s = *t1;
            }
        }
    }
    if contradictions >= OTHER_RECORDING_MIN
        && contradictions as f64 > OTHER_RECORDING_SHARE * checked as f64
    {
        return Err(score_err(
            truth,
            ScoreProblem::OtherRecording {
                contradictions,
                pairs: checked,
                first_s,
            },
        ));
    }
    Ok(())
}

/// The calibration of the shipped `examples/handheld.csv` against 50 µT: a real calibration file for unit
/// tests.
#[cfg(any(test, feature = "test-support"))]
#[allow(clippy::unwrap_used)]
pub fn example_calibration() -> crate::calfile::CalibrationFile {
    let input = std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../examples/handheld.csv"
    ));
    let source = crate::calsetup::FieldSource {
        field_ut: Some(50.0),
        ..Default::default()
    };
    calibrate_recording(input, &source).unwrap().file
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn handheld() -> CalibrateOutcome {
        let input = Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../examples/handheld.csv"
        ));
        let source = FieldSource {
            field_ut: Some(50.0),
            ..Default::default()
        };
        calibrate_recording(input, &source).unwrap()
    }

    /// `compassd calibrate` of the shipped hand-held recording (every pose at 25 °C: the prior only): the text
    /// summary gives the heading error the temperature model leaves at 25 °C and at both ends of the operating
    /// range, in degrees, much larger at −30 °C than at the reference.
    #[test]
    fn the_text_summary_gives_the_temperature_models_heading_error() {
        let o = handheld();
        let model = o.calibration.temperature.unwrap();
        assert!(!model.any_fitted());
        let t = TemperatureHeadingErrors::of(&o.file, [-30.0, 70.0]).unwrap();
        let temps: Vec<f64> = t.at.iter().map(|(t, _)| *t).collect();
        assert_eq!(temps.len(), 3, "{temps:?}");
        assert!(
            (temps[1] - model.reference_c).abs() < 0.1 && temps[0] == -30.0 && temps[2] == 70.0
        );
        let figures: Vec<TemperatureHeadingError> =
            t.at.iter().map(|(_, r)| r.clone().unwrap()).collect();
        assert!(figures[0].rms_deg > 0.5, "{figures:?}");
        assert!(
            figures[1].rms_deg < 0.01 && !figures[1].extrapolated,
            "{figures:?}"
        );
        assert!(figures[0].extrapolated && figures[2].extrapolated);
        let text = summary(&o, [-30.0, 70.0]);
        let line = text
            .lines()
            .find(|l| {
                l.starts_with("predicted heading error from the temperature model's uncertainty")
            })
            .unwrap();
        assert!(
            line.contains(&format!(
                "{:.2}° at -30.0 °C (extrapolated)",
                figures[0].rms_deg
            )) && line.contains(&format!(
                "{:.2}° at {:.1} °C,",
                figures[1].rms_deg, temps[1]
            )) && line.contains(&format!(
                "{:.2}° at 70.0 °C (extrapolated)",
                figures[2].rms_deg
            )) && line
                .ends_with("prior only: calibrate over a wider temperature span to reduce it"),
            "{line}"
        );
    }

    /// `apply` counts its `course_mismatch` rows as it makes them (the CLI re-parsed its own CSV output for
    /// them): the shipped drive with its GNSS course turned 90° (a module turned in its mount) has many, each
    /// one a row of the output saying so; the course as recorded has none.
    #[test]
    fn apply_counts_the_rows_whose_course_disagrees_with_the_heading() {
        let examples = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../examples"));
        let cal = example_calibration();
        let fixes = crate::gnss_csv::read_gnss_file(&examples.join("drive-gnss.csv")).unwrap();
        let turned: Vec<_> = fixes
            .iter()
            .map(|f| compassd_model::gnss::GnssFix {
                track_deg: f.track_deg.map(|t| (t + 90.0).rem_euclid(360.0)),
                ..*f
            })
            .collect();
        let run = |gnss: &[compassd_model::gnss::GnssFix]| {
            let mut out = Vec::new();
            let settings = ApplySettings {
                gnss,
                ..Default::default()
            };
            let applied = apply(&cal, &examples.join("drive.csv"), &mut out, &settings).unwrap();
            let text = String::from_utf8(out).unwrap();
            let mut lines = text.lines();
            let col = lines
                .next()
                .unwrap()
                .split(',')
                .position(|c| c == "attitude_quality")
                .unwrap();
            let written = lines
                .filter(|l| l.split(',').nth(col) == Some("course_mismatch"))
                .count() as u64;
            (applied, written)
        };
        let (applied, written) = run(&turned);
        assert!(applied.course_mismatch > 1000, "{applied:?}");
        assert_eq!(applied.course_mismatch, written);
        let (applied, written) = run(&fixes);
        assert_eq!((applied.course_mismatch, written), (0, 0), "{applied:?}");
    }

    /// A 300 s hole in the fixes of an aided recording is one gap, with its start and length; fixes closer
    /// than the estimator's timeout are none; no fix after the last one leaves a gap to the end.
    #[test]
    fn gnss_gaps_are_found_once_with_their_start_and_length() {
        let mut g = GapTracker::new(2.5);
        for k in 0..=9000 {
            let t = f64::from(k) * 0.1;
            if k % 2 == 0 && !(300.0..600.0).contains(&t) && t < 850.0 {
                g.fix(t);
            }
            g.row(t);
        }
        let gaps = g.finish();
        assert_eq!(gaps.len(), 2, "{gaps:?}");
        assert!((gaps[0].start_s - 299.8).abs() < 1e-6 && (gaps[0].length_s - 300.2).abs() < 1e-6);
        assert!((gaps[1].start_s - 849.8).abs() < 1e-6 && (gaps[1].length_s - 50.2).abs() < 1e-6);
        let mut g = GapTracker::new(2.5);
        for k in 0..100 {
            let t = f64::from(k);
            if k % 2 == 0 {
                g.fix(t);
            }
            g.row(t);
        }
        assert!(g.finish().is_empty());
    }

    /// `score` against another recording's truth on the same time base scored it (94° RMS, exit 0): the
    /// recording's field moves where that truth says the module did not turn. Its own truth passes.
    #[test]
    fn a_truth_whose_motion_contradicts_the_recording_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        // The module still for 10 s, then turning at 30°/s for 10 s, four times over; the other truth turns
        // while this one is still.
        let heading = |t: f64, shift: bool| {
            let cycle = (t + if shift { 10.0 } else { 0.0 }) % 20.0;
            let turns = ((t + if shift { 10.0 } else { 0.0 }) / 20.0).floor();
            turns * 300.0
                + if cycle < 10.0 {
                    0.0
                } else {
                    30.0 * (cycle - 10.0)
                }
        };
        let (applied, own, other) = (
            dir.path().join("h.csv"),
            dir.path().join("own.csv"),
            dir.path().join("other.csv"),
        );
        let mut a = String::from("t,ax,ay,az,mx,my,mz,heading_deg\n");
        let (mut t_own, mut t_other) = (
            String::from("t,heading_deg,roll_deg,pitch_deg,still,disturbed\n"),
            String::from("t,heading_deg,roll_deg,pitch_deg,still,disturbed\n"),
        );
        let field_ned = nalgebra::Vector3::new(20.0, 0.0, 45.0);
        for k in 0..4000 {
            let t = f64::from(k) * 0.02;
            let h = heading(t, false);
            let r = nalgebra::Rotation3::from_euler_angles(0.0, 0.0, h.to_radians());
            let m = r.inverse() * field_ned;
            a.push_str(&format!(
                "{t:.2},0,0,-9.81,{:.4},{:.4},{:.4},{:.3}\n",
                m.x,
                m.y,
                m.z,
                h % 360.0
            ));
            t_own.push_str(&format!("{t:.2},{:.3},0,0,1,0\n", h % 360.0));
            t_other.push_str(&format!("{t:.2},{:.3},0,0,1,0\n", heading(t, true) % 360.0));
        }
        std::fs::write(&applied, a).unwrap();
        std::fs::write(&own, t_own).unwrap();
        std::fs::write(&other, t_other).unwrap();
        check_same_recording(&applied, &own).unwrap();
        let e = check_same_recording(&applied, &other).unwrap_err();
        assert!(
            matches!(
                e,
                OfflineError::Score {
                    problem: ScoreProblem::OtherRecording { .. },
                    ..
                }
            ),
            "{e}"
        );
        assert!(e.to_string().contains("not this recording's truth"), "{e}");
    }

    /// `compassd calibrate --json`: the same figures under `temperature_heading_error`, units in the names.
    #[test]
    fn the_json_report_gives_the_temperature_models_heading_error() {
        let o = handheld();
        let v = quality_json(&o.file, [-30.0, 70.0]).unwrap();
        let t = &v["temperature_heading_error"];
        assert_eq!(t["prior_only"], serde_json::json!(true));
        let at = t["at"].as_array().unwrap();
        assert_eq!(at.len(), 3);
        let cold = &at[0];
        assert_eq!(cold["temperature_c"].as_f64(), Some(-30.0));
        assert_eq!(cold["extrapolated"], serde_json::json!(true));
        let cold_deg = cold["heading_error_deg"].as_f64().unwrap();
        let reference_deg = at[1]["heading_error_deg"].as_f64().unwrap();
        assert!(cold_deg > 0.5 && reference_deg < 0.01, "{t}");
        assert_eq!(at[1]["extrapolated"], serde_json::json!(false));
        for key in ["level_heading_error_deg", "max_heading_error_deg"] {
            assert!(cold[key].as_f64().unwrap() > 0.0, "{key}");
        }
        // The file's own fields are all still there.
        assert_eq!(v["id"], serde_json::json!(o.file.id));
        assert!(v["temperature"].is_object());
    }
}
