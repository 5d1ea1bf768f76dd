//! One-shot live calibration: stream from the module, detect poses, stop when the predicted heading error
//! reaches the target, calibrate, check the quality gates, save everything, and write the calibration back
//! with the verified procedure of [`compassd_host::writeback`].

use std::io::IsTerminal;
use std::path::PathBuf;

use compassd_model::calibrate::{calibrate, Calibration, CalibrationError, MIN_CALIBRATION_POSES};
use compassd_model::pose::{DetectorSettings, PoseDetector, PoseEvent};
use compassd_protocol::{DeviceInfo, StreamSet};
use thiserror::Error;
use tokio_util::sync::CancellationToken;

use crate::calfile::{CalibrationFile, ImageError};
use crate::calsetup::{references, write_atomic, FieldSource, References, SetupError};
use crate::stream::{detector_sample, DeviceClock, RawRecorder};
use compassd_host::link::{DeviceEvent, DeviceLink, EventReceiver, LinkError};
use compassd_host::writeback::{write_image, Verified, WriteError};
use compassd_model::calibrate::FieldReference;
use compassd_model::scalar::baseline::sphere;

/// Settings of a live calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct LiveOptions {
    /// The local field.
    pub field: FieldSource,
    /// Do everything but the write to the module.
    pub dry_run: bool,
    /// Where the calibration file, the quality report and the raw recording go.
    pub output_dir: PathBuf,
    /// Stop collecting when the predicted heading error (1σ) is at most this, degrees.
    pub target_heading_error_deg: f64,
    /// Refuse to write when the predicted heading error is above this, degrees.
    pub max_heading_error_deg: f64,
    /// Refuse to write when either triad's RMS residual is above this, % of Q.
    pub max_residual_pct: f64,
    /// Minimum poses before stopping.
    pub min_poses: usize,
    /// Give up after this much device time, seconds.
    pub timeout_s: f64,
    /// Sample rate to ask for, Hz.
    pub rate_hz: u16,
    /// Name of the device for the file's conditions.
    pub source: String,
}

/// Why a live calibration ended without a calibration in the module.
#[derive(Debug, Error)]
pub enum LiveError {
    /// The link failed.
    #[error(transparent)]
    Link(#[from] LinkError),
    /// The module speaks another protocol or schema.
    #[error("the module is not compatible: {0}")]
    Incompatible(String),
    /// Not enough data before the timeout.
    #[error("no calibration after {elapsed_s:.0} s of data ({poses} poses): {missing}")]
    Timeout {
        /// Device time spent, seconds.
        elapsed_s: f64,
        /// Poses collected.
        poses: usize,
        /// What was still missing.
        missing: String,
    },
    /// The calibration was refused.
    #[error(transparent)]
    Calibration(#[from] CalibrationError),
    /// The calibration does not pass the quality gates; nothing was written.
    #[error(
        "the calibration does not pass the quality gates, nothing was written to the module: {0}"
    )]
    QualityGate(String),
    /// The calibration cannot become a device image (relative field, out of the module's range).
    #[error(transparent)]
    Image(#[from] ImageError),
    /// The write to the module did not put the calibration in force; the error says what the module holds,
    /// and carries everything else the calibration produced (to print its quality report anyway).
    #[error(transparent)]
    Write(Box<WriteFailed>),
    /// The references could not be resolved (a location, a date or a field out of range).
    #[error(transparent)]
    Setup(#[from] SetupError),
    /// A file in the output directory could not be written.
    #[error("{}: cannot write", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// The results could not be serialized (a bug: the file's types always serialize).
    #[error("cannot serialize the {what}")]
    Serialize {
        /// The calibration file or the quality report.
        what: &'static str,
        /// Why.
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// Stopped by the user or a signal.
    #[error("calibration cancelled; nothing was written to the module")]
    Cancelled,
}

/// A calibration whose write-back failed: the verdict and the calibration (`outcome.write` is `None`).
// The verdict is the source, not repeated in the message: `{:#}` prints each cause once.
#[derive(Debug, Error)]
#[error("the calibration was computed and saved, but the module did not take it")]
pub struct WriteFailed {
    /// What the module holds.
    #[source]
    pub error: WriteError,
    /// The calibration, its file and the data behind it.
    pub outcome: LiveOutcome,
}

/// What a live calibration produced.
#[derive(Debug)]
pub struct LiveOutcome {
    /// The calibration file (also saved in the output directory).
    pub file: CalibrationFile,
    /// The calibration.
    pub calibration: Calibration,
    /// The write, read back: the new calibration is in force (verified). `None` for a dry run; a write that
    /// failed is [`LiveError::Write`].
    pub write: Option<Verified>,
    /// Device time spent collecting, seconds.
    pub elapsed_s: f64,
    /// Samples received.
    pub samples: u64,
    /// Device info.
    pub device: DeviceInfo,
}

struct ProgressLine {
    terminal: bool,
}

impl ProgressLine {
    fn show(&self, poses: usize, predicted: Option<f64>, target: f64, faces: usize, next: &str) {
        let err = predicted.map_or("—".to_owned(), |p| format!("{p:.2}°"));
        if self.terminal {
            eprint!(
                "\r\x1b[Kposes {poses:3} | predicted heading error {err} (target {target:.2}°) | faces {faces}/6 | next: {next}"
            );
        } else {
            tracing::info!(poses, predicted_heading_error = %err, target_deg = target, faces, next, "calibration progress");
        }
    }

    fn done(&self) {
        if self.terminal {
            eprintln!();
        }
    }
}

fn io_err(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> LiveError + '_ {
    move |source| LiveError::Io {
        path: path.to_owned(),
        source,
    }
}

/// Runs a live calibration on an open link.
pub async fn calibrate_live(
    link: &mut DeviceLink,
    events: &mut EventReceiver,
    opts: &LiveOptions,
    shutdown: &CancellationToken,
) -> Result<LiveOutcome, LiveError> {
    let mut refs = references(&opts.field, &opts.source)?;
    let upgrade = "upgrade compassd or the module's firmware";
    let device = match link.device_info().await {
        Err(LinkError::ForeignVersion { version, .. }) => {
            return Err(LiveError::Incompatible(format!(
                "it answers in protocol {version}; this compassd speaks protocol {}.x: {upgrade}",
                compassd_protocol::Version::CURRENT.major()
            )))
        }
        r => r?,
    };
    if let Err(why) = device.check_compatible() {
        return Err(LiveError::Incompatible(format!(
            "{why} (it reports protocol {}, parameter schema {}, {} parameters): {upgrade}",
            device.protocol_version, device.param_schema_version, device.param_count
        )));
    }
    tracing::info!(
        model = device.model_str().unwrap_or("?"),
        serial = device.serial,
        "module found"
    );
    std::fs::create_dir_all(&opts.output_dir).map_err(io_err(&opts.output_dir))?;
    let raw_path = opts.output_dir.join("raw.csv");
    let mut recorder = RawRecorder::create(&raw_path).map_err(io_err(&raw_path))?;
    link.start_stream(StreamSet::SAMPLE, opts.rate_hz).await?;

    let mut detector = PoseDetector::new(DetectorSettings::default());
    let mut clock = DeviceClock::default();
    let progress = ProgressLine {
        terminal: std::io::stderr().is_terminal(),
    };
    let mut received: u32 = 0;
    let mut best: Option<Calibration> = None;
    let mut last_problem = String::from("hold the module still in a first orientation");
    loop {
        let event = tokio::select! {
            () = shutdown.cancelled() => {
                let _ = link.stop_stream().await;
                progress.done();
                return Err(LiveError::Cancelled);
            }
            e = events.recv() => e,
        };
        let sample = match event {
            Some(DeviceEvent::Sample(s, _)) => s,
            Some(DeviceEvent::Closed(why)) => {
                progress.done();
                return Err(LiveError::Link(LinkError::Closed(why)));
            }
            None => {
                progress.done();
                return Err(LiveError::Link(LinkError::Closed("link closed".into())));
            }
            Some(_) => continue,
        };
        let t_s = clock.seconds(sample.timestamp_us);
        // Time spent is counted in samples received, not timestamps: a backlog the port buffered before we
        // opened it, or a gap, must not use up the timeout.
        received += 1;
        let streamed_s = f64::from(received) / f64::from(opts.rate_hz.max(1));
        recorder.write(t_s, &sample).map_err(io_err(&raw_path))?;
        let accepted = matches!(
            detector.push(detector_sample(&sample, t_s)),
            Some(PoseEvent::Accepted(_))
        );
        if accepted {
            {
                let n_poses = detector.poses().len();
                if n_poses >= MIN_CALIBRATION_POSES {
                    if matches!(refs.settings.field, FieldReference::Relative) {
                        estimate_field(&mut refs, detector.poses(), &device);
                    }
                    match calibrate(detector.poses(), &refs.settings) {
                        Ok(c) => {
                            detector.set_centers(c.accel.params.bias, c.mag.params.bias);
                            let done = c.predicted_heading_error_deg
                                <= opts.target_heading_error_deg
                                && n_poses >= opts.min_poses;
                            last_problem = format!(
                                "predicted heading error {:.2}° is above the target {:.2}°: keep turning the module to new orientations",
                                c.predicted_heading_error_deg, opts.target_heading_error_deg
                            );
                            best = Some(c);
                            if done {
                                break;
                            }
                        }
                        Err(e) => last_problem = e.to_string(),
                    }
                } else {
                    last_problem = format!(
                        "{} more poses needed; {}",
                        MIN_CALIBRATION_POSES - n_poses,
                        detector.missing_orientation().map_or(
                            "turn the module to a new orientation and hold it still",
                            |o| o.instruction()
                        )
                    );
                }
                let faces = detector.covered_orientations();
                let next = detector
                    .missing_orientation()
                    .map_or("a new orientation (any tilt, any heading)", |o| {
                        o.instruction()
                    });
                progress.show(
                    detector.poses().len(),
                    best.as_ref().map(|c| c.predicted_heading_error_deg),
                    opts.target_heading_error_deg,
                    faces,
                    next,
                );
            }
        }
        if streamed_s > opts.timeout_s {
            progress.done();
            let _ = link.stop_stream().await;
            let _ = recorder.flush();
            return Err(LiveError::Timeout {
                elapsed_s: streamed_s,
                poses: detector.poses().len(),
                missing: last_problem,
            });
        }
    }
    progress.done();
    let _ = link.stop_stream().await;
    recorder.flush().map_err(io_err(&raw_path))?;
    let calibration = match best {
        Some(c) => c,
        None => calibrate(detector.poses(), &refs.settings)?,
    };
    let file = CalibrationFile::stamped(&calibration, refs.conditions)
        .ok_or_else(|| LiveError::QualityGate("the calibration is singular".into()))?;
    let cal_path = opts.output_dir.join("calibration.toml");
    let text = file.to_toml().map_err(|e| LiveError::Serialize {
        what: "calibration file",
        source: Box::new(e),
    })?;
    write_atomic(&cal_path, text.as_bytes())?;
    let json = serde_json::to_string_pretty(&file).map_err(|e| LiveError::Serialize {
        what: "quality report",
        source: Box::new(e),
    })?;
    write_atomic(&opts.output_dir.join("quality.json"), json.as_bytes())?;

    let gate = quality_gate(&calibration, opts);
    let elapsed_s = f64::from(received) / f64::from(opts.rate_hz.max(1));
    if let Some(why) = gate {
        return Err(LiveError::QualityGate(why));
    }
    let image = if opts.dry_run {
        None
    } else {
        Some(file.device_image()?)
    };
    let mut outcome = LiveOutcome {
        file,
        calibration,
        write: None,
        elapsed_s,
        samples: u64::from(received),
        device,
    };
    if let Some(image) = image {
        match write_image(link, &image).await {
            Ok(w) => outcome.write = Some(w),
            Err(e) => {
                return Err(LiveError::Write(Box::new(WriteFailed {
                    error: e.on_port(&opts.source),
                    outcome,
                })))
            }
        }
    }
    Ok(outcome)
}

/// With no local field given, `Q₂` is estimated from the module's nominal magnetometer scale: the radius of
/// the readings' sphere fit over the nominal counts per µT. Heading does not depend on it; field magnitudes are
/// then as good as the nominal scale (typically ±5 %), and the file says so (`field_source = "nominal_scale"`).
fn estimate_field(
    refs: &mut References,
    poses: &[compassd_model::pose::Pose],
    device: &DeviceInfo,
) {
    let readings: Vec<nalgebra::Vector3<f64>> = poses.iter().map(|p| p.mag).collect();
    let nominal = f64::from(device.mag_counts_per_ut);
    let Ok(fit) = sphere(&readings, 1.0) else {
        return;
    };
    let radius_counts = 1.0 / fit.matrix[(0, 0)];
    let field_ut = radius_counts / nominal;
    if !(nominal > 0.0 && field_ut.is_finite() && (10.0..=200.0).contains(&field_ut)) {
        return;
    }
    tracing::warn!(
        field_ut,
        "no local field given (--field-ut or --lat/--lon): estimated from the module's nominal scale; field magnitudes are only as good as that scale"
    );
    refs.settings.field = FieldReference::Absolute { field_ut };
    refs.conditions.field_ut = Some(field_ut);
    refs.conditions.field_source = "nominal_scale".into();
}

/// `Some(reason)` when the calibration must not be written.
pub fn quality_gate(c: &Calibration, opts: &LiveOptions) -> Option<String> {
    let mut why = Vec::new();
    if c.predicted_heading_error_deg > opts.max_heading_error_deg {
        why.push(format!(
            "predicted heading error {:.2}° is above the limit {:.2}°",
            c.predicted_heading_error_deg, opts.max_heading_error_deg
        ));
    }
    for (name, t) in [("accelerometer", &c.accel), ("magnetometer", &c.mag)] {
        if t.quality.rms_residual_pct > opts.max_residual_pct {
            why.push(format!(
                "{name} residual {:.2} % of Q is above the limit {:.2} %",
                t.quality.rms_residual_pct, opts.max_residual_pct
            ));
        }
    }
    (!why.is_empty()).then(|| why.join("; "))
}
