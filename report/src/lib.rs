#![warn(missing_docs)]

//! The calibration report: one self-contained HTML file (inline SVG and CSS, no scripts, nothing fetched) that
//! shows what a calibration did and how good it is.
//!
//! `compassd report --calibration cal.toml --input raw.csv [--turntable turntable.csv] --output report.html`
//!
//! Panels (each a `<section id=…>`):
//! * `field-projections`, `accel-projections`: raw and corrected readings in the xy, xz and yz planes. Raw:
//!   the outline of the fitted ellipsoid `y = b + S·T·v, |v| = Q` (its shadow on the plane); corrected: the
//!   circle of radius `Q`. Poses (averaged static readings) are big markers, a subsample of at most
//!   [`MAX_PLOTTED_SAMPLES`] raw samples small dots.
//! * `pose-map`: the down direction of each pose in sensor axes (azimuth and elevation, equirectangular), used,
//!   held-out and rejected poses with different markers; each marker's SVG `<title>` says why.
//! * `rejected-poses`: the table of poses left out, with the calibration file's reasons.
//! * `residuals`: `|u| − Q` per pose for both triads, and their histograms.
//! * `parameters`: both triads' paper-form parameters with 1σ, the matrix form, the alignment, dip, quality
//!   figures and the conditions; every number carries `data-key`/`data-value` attributes holding the calibration
//!   file's value exactly.
//! * `turntable` (only with a turntable recording): heading error against the reference heading, one series per
//!   roll, before calibration (nominal scale, no bias) and after, with RMS and maximum per roll.
//!
//! The poses are detected again from the raw recording exactly as `compassd calibrate` and `--calibrate` do
//! (through a [`Calibrator`] with the file's references, see [`read_recording`]), so pose indices match the
//! file's `rejected[].pose_index`. The turntable format is described in [`turntable`].

mod html;
mod plots;
#[cfg(test)]
mod tests;
pub mod turntable;

use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use compassd_model::calibrate::{CalibrationSettings, FieldReference};
use compassd_model::pipeline::{Calibrator, PipelineSettings};
use compassd_model::pose::{DetectorSettings, Pose, PoseDetector, PoseEvent};
use nalgebra::Vector3;
use thiserror::Error;

use compassd_core::calfile::{CalFileError, CalibrationFile};
use compassd_core::calsetup::{load_calibration, write_atomic, SetupError};
use compassd_core::csvio::{CsvError, RawReader};

pub use turntable::TurntableError;
pub use turntable::{
    evaluate_turntable, read_turntable, write_turntable_recording, TurntableRow, TurntableStation,
};

/// Raw samples drawn as dots at most.
pub const MAX_PLOTTED_SAMPLES: usize = 2000;

/// Every n-th used pose is held out of the calibration's second fit (`CalibrationSettings::hold_out_every`).
pub const HOLD_OUT_EVERY: usize = 5;

/// What `compassd report` is given.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ReportOptions {
    /// The calibration file (TOML written by `compassd calibrate`).
    pub calibration: PathBuf,
    /// The raw recording it was computed from.
    pub input: PathBuf,
    /// A turntable recording (see [`turntable`]), optional.
    pub turntable: Option<PathBuf>,
    /// The HTML file to write.
    pub output: PathBuf,
}

/// What the report shows, for the command's summary line.
#[derive(Debug, Clone, PartialEq)]
pub struct ReportSummary {
    /// The file written.
    pub output: PathBuf,
    /// Its size, bytes.
    pub bytes: usize,
    /// Rows of the raw recording.
    pub rows: u64,
    /// Static poses found (equal to the calibration's `poses_total`).
    pub poses: usize,
    /// Poses the calibration rejected.
    pub rejected: usize,
    /// Raw samples drawn as dots.
    pub samples_plotted: usize,
    /// The turntable figures, with `--turntable`.
    pub turntable: Option<TurntableSummary>,
}

/// Heading error on the turntable, degrees.
#[derive(Debug, Clone, PartialEq)]
pub struct TurntableSummary {
    /// Stations (static positions with a reference).
    pub stations: usize,
    /// RMS heading error before calibration (nominal scale, no bias), degrees.
    pub rms_before_deg: f64,
    /// RMS heading error after calibration, degrees.
    pub rms_after_deg: f64,
    /// Largest heading error after calibration, degrees.
    pub max_after_deg: f64,
}

/// Why a report could not be made.
#[derive(Debug, Error)]
pub enum ReportError {
    /// The calibration file cannot be read.
    #[error("{path}: cannot read the calibration file (give the TOML file written by `compassd calibrate`)")]
    CalibrationRead {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// The calibration file cannot be used.
    #[error(
        "{path}: not a usable calibration file (give the TOML file written by `compassd calibrate`)"
    )]
    Calibration {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        #[source]
        source: CalFileError,
    },
    /// The raw recording cannot be opened.
    #[error("{path}: cannot open the raw recording")]
    InputOpen {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// The raw recording cannot be read.
    #[error(
        "{path}: not a raw recording the report can read (give the raw recording, CSV, the calibration was \
         computed from)"
    )]
    Input {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        #[source]
        source: CsvError,
    },
    /// The raw recording has no rows.
    #[error("{path}: the recording has no rows; give the raw recording (CSV) the calibration was computed from")]
    EmptyInput {
        /// The file.
        path: PathBuf,
    },
    /// The raw recording is not the one the calibration was computed from.
    #[error(
        "{input}: {found} static poses found, but {calibration} was computed from {expected} poses (of {source_name}); \
         give the recording the calibration was computed from"
    )]
    Mismatch {
        /// The raw recording.
        input: PathBuf,
        /// The calibration file.
        calibration: PathBuf,
        /// Poses found in the recording.
        found: usize,
        /// Poses the calibration was computed from.
        expected: usize,
        /// The calibration's `conditions.source`.
        source_name: String,
    },
    /// The turntable recording cannot be opened.
    #[error("{path}: cannot open the turntable recording")]
    TurntableOpen {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// The turntable recording cannot be read.
    #[error("{path}")]
    Turntable {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        source: TurntableError,
    },
    /// The report cannot be written.
    #[error("{path}: cannot write the report (check that the directory exists and is writable)")]
    Output {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// Another failure of the set-up (reading the calibration, writing the file).
    #[error(transparent)]
    Setup(SetupError),
    /// A panel could not be drawn (a bug: please report it with the calibration file).
    #[error("cannot draw the {panel} panel (a bug in compassd: please report it with the calibration file)")]
    Render {
        /// The panel.
        panel: &'static str,
        /// What went wrong.
        #[source]
        source: plotters::drawing::DrawingAreaErrorKind<std::io::Error>,
    },
}

/// One raw sample as plotted: counts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RawPoint {
    /// Time, seconds.
    pub t_s: f64,
    /// Accelerometer, counts.
    pub accel: Vector3<f64>,
    /// Offset-free magnetometer reading (set/reset half-difference), counts.
    pub mag: Vector3<f64>,
}

/// A raw recording as the report needs it: the poses and a subsample.
#[derive(Debug, Clone, PartialEq)]
pub struct Recording {
    /// Rows read.
    pub rows: u64,
    /// Static poses, as `compassd calibrate` finds them.
    pub poses: Vec<Pose>,
    /// At most [`MAX_PLOTTED_SAMPLES`] raw samples, evenly spaced.
    pub samples: Vec<RawPoint>,
}

/// Keeps every n-th item, doubling n whenever more than the cap are kept: bounded memory, evenly spaced.
#[derive(Debug)]
struct Subsampler {
    cap: usize,
    every: u64,
    seen: u64,
    kept: Vec<RawPoint>,
}

impl Subsampler {
    fn new(cap: usize) -> Self {
        Self {
            cap: cap.max(2),
            every: 1,
            seen: 0,
            kept: Vec::new(),
        }
    }

    fn push(&mut self, p: RawPoint) {
        if self.seen % self.every == 0 {
            self.kept.push(p);
            if self.kept.len() > self.cap {
                let mut i = 0;
                self.kept.retain(|_| {
                    i += 1;
                    i % 2 == 1
                });
                self.every *= 2;
            }
        }
        self.seen += 1;
    }
}

/// The pipeline settings `cal` was computed with under the `[calibration]` policy `policy`: its gravity and
/// field references from its conditions. A calibration whose field came from the module's nominal scale
/// (`field_source = "nominal_scale"`) is taken as relative: the nominal scale is not in the file.
pub fn pipeline_settings_of(
    cal: &CalibrationFile,
    policy: &compassd_config::CalibrationPolicy,
) -> PipelineSettings {
    let field = match (
        cal.conditions.field_ut,
        cal.conditions.field_source.as_str(),
    ) {
        (Some(field_ut), source) if source != "nominal_scale" => {
            FieldReference::Absolute { field_ut }
        }
        _ => FieldReference::Relative,
    };
    let refs = compassd_core::calsetup::References {
        settings: CalibrationSettings {
            gravity_mps2: cal.conditions.gravity_mps2,
            field,
            ..CalibrationSettings::default()
        },
        conditions: cal.conditions.clone(),
    };
    compassd_core::calsetup::pipeline_settings(&refs, policy)
}

/// Reads a raw recording (streaming): detects the poses exactly as `compassd calibrate` does under `settings`
/// ([`pipeline_settings_of`]) and keeps a subsample of the samples.
///
/// The calibration's detector judges a repeated pose around the centres (biases) of its latest provisional
/// calibration, not around zero (`Calibrator::evaluate`): a bare [`PoseDetector`] takes a different set of
/// poses as duplicates when the module has much hard iron. So the still intervals are found by a detector
/// that judges no duplicates (that judgement changes nothing else in it) and go through a [`Calibrator`],
/// which judges them as the calibration's did.
pub fn read_recording(input: &Path, settings: &PipelineSettings) -> Result<Recording, ReportError> {
    let path = || input.to_owned();
    let csv = |source| ReportError::Input {
        path: path(),
        source,
    };
    let file = File::open(input).map_err(|source| ReportError::InputOpen {
        path: path(),
        source,
    })?;
    let rows = RawReader::new(BufReader::new(file)).map_err(csv)?;
    let mut intervals = PoseDetector::new(DetectorSettings {
        // Every comparison with NaN is false: no interval is judged a repeat here.
        min_separation_deg: f64::NAN,
        ..settings.detector
    });
    let mut calibrator = Calibrator::new(*settings);
    let mut sub = Subsampler::new(MAX_PLOTTED_SAMPLES);
    let mut n = 0;
    for row in rows {
        let row = row.map_err(csv)?;
        n += 1;
        if let Some(PoseEvent::Accepted(pose)) = intervals.push(row.sample()) {
            let _ = calibrator.push_pose(pose);
        }
        sub.push(RawPoint {
            t_s: row.t_s,
            accel: row.accel,
            mag: row.field_reading(),
        });
    }
    if let Some(PoseEvent::Accepted(pose)) = intervals.finish() {
        let _ = calibrator.push_pose(pose);
    }
    if n == 0 {
        return Err(ReportError::EmptyInput { path: path() });
    }
    Ok(Recording {
        rows: n,
        poses: calibrator.poses().to_vec(),
        samples: sub.kept,
    })
}

/// [`write_report_in`] with the default operating range (`[calibration] operating_range_c`).
pub fn write_report(opts: &ReportOptions) -> Result<ReportSummary, ReportError> {
    write_report_in(
        opts,
        compassd_config::CalibrationPolicy::default().operating_range_c,
    )
}

/// Reads the inputs, renders the report and writes it atomically; the temperature section gives the heading
/// error the temperature model's uncertainty leaves at the ends of the calibrated range and of
/// `operating_range_c` (°C).
pub fn write_report_in(
    opts: &ReportOptions,
    operating_range_c: [f64; 2],
) -> Result<ReportSummary, ReportError> {
    write_report_with(
        opts,
        &compassd_config::CalibrationPolicy {
            operating_range_c,
            ..compassd_config::CalibrationPolicy::default()
        },
    )
}

/// [`write_report_in`] for a calibration computed under the `[calibration]` policy `policy` (its temperature
/// prior shapes the provisional calibrations the pose detection follows), with its operating range.
pub fn write_report_with(
    opts: &ReportOptions,
    policy: &compassd_config::CalibrationPolicy,
) -> Result<ReportSummary, ReportError> {
    let operating_range_c = policy.operating_range_c;
    let path = opts.calibration.clone();
    let cal = load_calibration(&opts.calibration).map_err(|e| match e {
        SetupError::File { source, .. } => ReportError::CalibrationRead { path, source },
        SetupError::CalFile { source, .. } => ReportError::Calibration { path, source },
        other => ReportError::Setup(other),
    })?;
    let recording = read_recording(&opts.input, &pipeline_settings_of(&cal, policy))?;
    if recording.poses.len() != cal.conditions.poses_total {
        return Err(ReportError::Mismatch {
            input: opts.input.clone(),
            calibration: opts.calibration.clone(),
            found: recording.poses.len(),
            expected: cal.conditions.poses_total,
            source_name: cal.conditions.source.clone(),
        });
    }
    let stations = match &opts.turntable {
        Some(path) => {
            let turntable_err = |source| ReportError::Turntable {
                path: path.clone(),
                source,
            };
            let f = File::open(path).map_err(|source| ReportError::TurntableOpen {
                path: path.clone(),
                source,
            })?;
            Some(read_turntable(BufReader::new(f)).map_err(turntable_err)?)
        }
        None => None,
    };
    let html = render_report(
        &cal,
        &recording.poses,
        &recording.samples,
        stations.as_deref(),
        operating_range_c,
    )?;
    write_atomic(&opts.output, html.as_bytes()).map_err(|e| match e {
        SetupError::File { source, .. } => ReportError::Output {
            path: opts.output.clone(),
            source,
        },
        other => ReportError::Setup(other),
    })?;
    let turntable = stations.as_deref().map(|s| {
        let ev = evaluate_turntable(&cal, s);
        TurntableSummary {
            stations: s.len(),
            rms_before_deg: ev.rms_before_deg,
            rms_after_deg: ev.rms_after_deg,
            max_after_deg: ev.max_after_deg,
        }
    });
    Ok(ReportSummary {
        output: opts.output.clone(),
        bytes: html.len(),
        rows: recording.rows,
        poses: recording.poses.len(),
        rejected: cal.rejected.len(),
        samples_plotted: recording.samples.len().min(MAX_PLOTTED_SAMPLES),
        turntable,
    })
}

/// How a pose took part in the calibration.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PoseClass {
    /// Used in the fit.
    Used,
    /// Used, and held out of the second fit that gives the held-out residual.
    HeldOut,
    /// Left out; index into the file's `rejected`.
    Rejected(usize),
}

/// The class of each pose, from the file's rejected list and the hold-out rule of `calibrate`.
pub fn classify(cal: &CalibrationFile, n_poses: usize) -> Vec<PoseClass> {
    let held_out = cal.quality.accel.held_out_poses > 0 || cal.quality.mag.held_out_poses > 0;
    let mut used = 0;
    (0..n_poses)
        .map(|i| {
            if let Some(r) = cal.rejected.iter().position(|r| r.pose_index == i) {
                return PoseClass::Rejected(r);
            }
            let class = if held_out && used % HOLD_OUT_EVERY == HOLD_OUT_EVERY - 1 {
                PoseClass::HeldOut
            } else {
                PoseClass::Used
            };
            used += 1;
            class
        })
        .collect()
}

/// Renders the report (pure: no files). `samples` beyond [`MAX_PLOTTED_SAMPLES`] are thinned evenly.
pub fn render_report(
    cal: &CalibrationFile,
    poses: &[Pose],
    samples: &[RawPoint],
    turntable: Option<&[TurntableStation]>,
    operating_range_c: [f64; 2],
) -> Result<String, ReportError> {
    let stride = samples.len().div_ceil(MAX_PLOTTED_SAMPLES).max(1);
    let thinned: Vec<RawPoint> = samples.iter().step_by(stride).copied().collect();
    html::render(cal, poses, &thinned, turntable, operating_range_c)
}
