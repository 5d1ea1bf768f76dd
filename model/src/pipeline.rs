//! The one calibration pipeline: samples → pose detector → robust calibration → stop rule → quality gates.
//!
//! Every path that calibrates drives this same sans-IO [`Calibrator`] — the offline `calibrate` on a recording,
//! the live `--calibrate` on a streaming module, and the service's automatic recalibration — so that the
//! references, the stop rule and the gates are the same everywhere, and a gate refuses the same calibration
//! everywhere. It reads no clock and does no I/O: samples go in, [`Progress`] comes out at every static
//! interval, and [`Calibrator::finish`] gives the [`Outcome`].
//!
//! **Stop rule** ([`StopRule`]): the live run stops at the first accepted pose after which
//! - at least [`crate::calibrate::MIN_CALIBRATION_POSES`] poses are used (nine parameters per triad, one
//!   degree of freedom to judge them, and one to hold out);
//! - the predicted 1σ heading error is at most the target;
//! - the outlier test has power: a disturbance at any single pose that the test would miss one time in five
//!   (Baarda's minimal detectable bias at 80 % power) could move the heading by at most
//!   [`StopRule::reliability_factor`] × the target ([`Calibration::undetected_heading_effect_deg`], Baarda's
//!   external reliability). With the default factor 3 such a disturbance stays within the 3σ bound of the
//!   stated accuracy. It is what ends a clean hand-held run at 12-15 poses: a fixed count is not.
//!
//! **Gates** ([`Gates`]), judged on the final calibration: the predicted heading error and each triad's RMS
//! residual under their limits, and the χ² test of the poses' consistency with their own noise
//! ([`crate::calibrate::CalibrationError::Inconsistent`]). A failed gate is listed in [`Outcome::failed_gates`];
//! what to do with it (refuse, or write with `--force` and record it) is the caller's decision, and every
//! caller sees the same list.

use crate::calibrate::{
    Calibration, CalibrationError, CalibrationSettings, FieldReference, Triad,
    MIN_CALIBRATION_POSES,
};
use crate::pose::{
    DetectorSettings, DetectorStats, Orientation, Pose, PoseDetector, PoseEvent, Sample,
};
use crate::scalar::baseline::sphere;
use crate::temperature::{calibrate_with_temperature, TemperatureSettings};

/// When a live run has enough data.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StopRule {
    /// Stop when the predicted 1σ heading error is at most this, degrees.
    pub target_heading_error_deg: f64,
    /// … and a disturbance the outlier test cannot see could move the heading by at most this many times the
    /// target.
    pub reliability_factor: f64,
    /// … and at least this many poses are used (never fewer than [`MIN_CALIBRATION_POSES`]).
    pub min_poses: usize,
}

impl Default for StopRule {
    fn default() -> Self {
        Self {
            target_heading_error_deg: 0.2,
            reliability_factor: 3.0,
            min_poses: MIN_CALIBRATION_POSES,
        }
    }
}

/// Limits a calibration must meet to be written.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gates {
    /// Largest predicted 1σ heading error, degrees.
    pub max_heading_error_deg: f64,
    /// Largest RMS residual of either triad, % of its `Q`.
    pub max_residual_pct: f64,
}

impl Default for Gates {
    fn default() -> Self {
        Self {
            max_heading_error_deg: 1.0,
            max_residual_pct: 2.0,
        }
    }
}

/// A gate the calibration failed.
#[derive(Debug, Clone, PartialEq)]
pub enum GateFailure {
    /// The predicted heading error is above its limit.
    HeadingError {
        /// Predicted 1σ, degrees.
        predicted_deg: f64,
        /// The limit, degrees.
        limit_deg: f64,
    },
    /// A triad's RMS residual is above its limit.
    Residual {
        /// The triad.
        triad: Triad,
        /// RMS residual, % of `Q`.
        rms_pct: f64,
        /// The limit, % of `Q`.
        limit_pct: f64,
    },
    /// The clean poses disagree with each other by more than their noise (a χ² test); holds
    /// [`CalibrationError::Inconsistent`].
    Inconsistent(CalibrationError),
}

impl GateFailure {
    /// A short stable name, for the calibration file and JSON.
    pub fn key(&self) -> &'static str {
        match self {
            Self::HeadingError { .. } => "predicted_heading_error",
            Self::Residual {
                triad: Triad::Accelerometer,
                ..
            } => "accelerometer_residual",
            Self::Residual {
                triad: Triad::Magnetometer,
                ..
            } => "magnetometer_residual",
            Self::Inconsistent(_) => "chi2_consistency",
        }
    }
}

impl std::fmt::Display for GateFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::HeadingError {
                predicted_deg,
                limit_deg,
            } => write!(
                f,
                "predicted heading error {predicted_deg:.2}° is above the limit {limit_deg:.2}°: add poses at \
                 new orientations, or calibrate where the field is undisturbed"
            ),
            Self::Residual {
                triad,
                rms_pct,
                limit_pct,
            } => write!(
                f,
                "{triad} residual {rms_pct:.2} % of Q is above the limit {limit_pct:.2} %: check the local \
                 field given (--field-ut or the location) and keep away from steel"
            ),
            Self::Inconsistent(e) => e.fmt(f),
        }
    }
}

/// How `Q₂` is known.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FieldPrior {
    /// As in [`CalibrationSettings::field`] (given, from the World Magnetic Model, or relative).
    AsSet,
    /// Unknown: estimated from the readings' radius over the module's nominal scale (counts per µT). Heading
    /// does not depend on it; field magnitudes are as good as the datasheet scale.
    NominalScale {
        /// The module's nominal magnetometer scale, counts per µT.
        counts_per_ut: f64,
    },
}

/// Everything the pipeline needs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PipelineSettings {
    /// The pose detector.
    pub detector: DetectorSettings,
    /// References and rejection.
    pub calibration: CalibrationSettings,
    /// Where `Q₂` comes from when it is not set.
    pub field: FieldPrior,
    /// When a live run stops.
    pub stop: StopRule,
    /// What a calibration must meet to be written.
    pub gates: Gates,
    /// The temperature model: its prior, and when the poses determine its coefficients.
    pub temperature: TemperatureSettings,
}

impl PipelineSettings {
    /// Settings with the given references and every other value at its default.
    pub fn new(calibration: CalibrationSettings) -> Self {
        Self {
            detector: DetectorSettings::default(),
            calibration,
            field: FieldPrior::AsSet,
            stop: StopRule::default(),
            gates: Gates::default(),
            temperature: TemperatureSettings::default(),
        }
    }
}

/// What still keeps the run from stopping.
#[derive(Debug, Clone, PartialEq)]
pub enum Missing {
    /// Too few poses yet.
    Poses {
        /// Poses used so far.
        have: usize,
        /// Poses needed.
        need: usize,
        /// A placement not yet seen, if any.
        next: Option<Orientation>,
    },
    /// The poses so far cannot be calibrated (the motion that is missing, or too many disturbed).
    Refused(CalibrationError),
    /// The predicted heading error is above the target.
    Accuracy {
        /// Predicted 1σ, degrees.
        predicted_deg: f64,
        /// Target, degrees.
        target_deg: f64,
    },
    /// An undetectable disturbance at one pose could still move the heading too much: more poses give every
    /// pose company.
    Redundancy {
        /// The heading effect, degrees.
        effect_deg: f64,
        /// Its limit, degrees.
        limit_deg: f64,
    },
}

impl std::fmt::Display for Missing {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Poses { have, need, next } => write!(
                f,
                "{} more poses needed ({have} of {need}); {}",
                need.saturating_sub(*have),
                next.map_or("turn the module to a new orientation and hold it still", |o| {
                    o.instruction()
                })
            ),
            Self::Refused(e) => e.fmt(f),
            Self::Accuracy {
                predicted_deg,
                target_deg,
            } => write!(
                f,
                "predicted heading error {predicted_deg:.2}° is above the target {target_deg:.2}°: keep turning \
                 the module to new orientations"
            ),
            Self::Redundancy {
                effect_deg,
                limit_deg,
            } => write!(
                f,
                "an unseen disturbance at one pose could still move the heading by {effect_deg:.2}° (limit \
                 {limit_deg:.2}°): add poses near the ones already taken, at other headings"
            ),
        }
    }
}

/// The state after a static interval closed.
#[derive(Debug, Clone, PartialEq)]
pub struct Progress {
    /// What became of the interval.
    pub event: PoseEvent,
    /// Poses accepted by the detector.
    pub poses: usize,
    /// Poses the latest calibration used (the rest rejected), once there is one.
    pub used: Option<usize>,
    /// Its predicted 1σ heading error, degrees.
    pub predicted_heading_error_deg: Option<f64>,
    /// Faces of the module that have been down.
    pub faces: usize,
    /// The placement to do next: a face not yet down, if any.
    pub next: Option<Orientation>,
    /// `None` once the stop rule is met; otherwise what is missing.
    pub missing: Option<Missing>,
}

/// The result of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    /// The calibration.
    pub calibration: Calibration,
    /// The gates it failed (empty: it may be written).
    pub failed_gates: Vec<GateFailure>,
    /// Whether the stop rule was met.
    pub stop_rule_met: bool,
    /// What kept the run from meeting the stop rule ([`Calibrator::missing`] at the end), or `None`.
    pub missing: Option<Missing>,
    /// `Q₂` estimated from the nominal scale, µT, when [`FieldPrior::NominalScale`] was used.
    pub field_estimated_ut: Option<f64>,
    /// What the detector saw.
    pub detector: DetectorStats,
}

impl Outcome {
    /// Whether every gate passed.
    pub fn passes(&self) -> bool {
        self.failed_gates.is_empty()
    }
}

/// The sans-IO calibrator: push samples, read progress, finish.
#[derive(Debug)]
pub struct Calibrator {
    settings: PipelineSettings,
    detector: PoseDetector,
    latest: Option<Result<Evaluation, CalibrationError>>,
    /// Poses accepted when `latest` was computed.
    latest_at: usize,
}

#[derive(Debug, Clone)]
struct Evaluation {
    calibration: Calibration,
    inconsistent: Option<CalibrationError>,
    field_estimated_ut: Option<f64>,
}

impl Calibrator {
    /// A calibrator with no data yet.
    pub fn new(settings: PipelineSettings) -> Self {
        Self {
            detector: PoseDetector::new(settings.detector),
            settings,
            latest: None,
            latest_at: 0,
        }
    }

    /// The settings.
    pub fn settings(&self) -> &PipelineSettings {
        &self.settings
    }

    /// The poses accepted so far.
    pub fn poses(&self) -> &[Pose] {
        self.detector.poses()
    }

    /// Feeds one sample; `Some` when a static interval closed (a pose accepted, or not).
    pub fn push(&mut self, sample: Sample) -> Option<Progress> {
        let event = self.detector.push(sample)?;
        Some(self.after(event))
    }

    /// Feeds a pose found elsewhere (the service's own detector), as if its interval had just closed.
    pub fn push_pose(&mut self, pose: Pose) -> Progress {
        let event = self.detector.accept(pose);
        self.after(event)
    }

    fn after(&mut self, event: PoseEvent) -> Progress {
        if matches!(event, PoseEvent::Accepted(_)) && self.poses().len() >= MIN_CALIBRATION_POSES {
            self.evaluate();
        }
        self.progress(event)
    }

    /// Whether the stop rule is met by the poses so far.
    pub fn is_ready(&self) -> bool {
        self.missing().is_none()
    }

    /// What keeps the run from stopping, or `None`.
    pub fn missing(&self) -> Option<Missing> {
        let need = self.settings.stop.min_poses.max(MIN_CALIBRATION_POSES);
        let have = self.poses().len();
        if have < MIN_CALIBRATION_POSES {
            return Some(Missing::Poses {
                have,
                need,
                next: self.detector.missing_orientation(),
            });
        }
        match &self.latest {
            None => Some(Missing::Poses {
                have,
                need,
                next: self.detector.missing_orientation(),
            }),
            Some(Err(e)) => Some(Missing::Refused(e.clone())),
            Some(Ok(ev)) => {
                let c = &ev.calibration;
                let stop = &self.settings.stop;
                if c.poses_used < need {
                    Some(Missing::Poses {
                        have: c.poses_used,
                        need,
                        next: self.detector.missing_orientation(),
                    })
                } else if !(c.predicted_heading_error_deg <= stop.target_heading_error_deg) {
                    Some(Missing::Accuracy {
                        predicted_deg: c.predicted_heading_error_deg,
                        target_deg: stop.target_heading_error_deg,
                    })
                } else if !(c.undetected_heading_effect_deg
                    <= stop.reliability_factor * stop.target_heading_error_deg)
                {
                    Some(Missing::Redundancy {
                        effect_deg: c.undetected_heading_effect_deg,
                        limit_deg: stop.reliability_factor * stop.target_heading_error_deg,
                    })
                } else {
                    None
                }
            }
        }
    }

    fn progress(&self, event: PoseEvent) -> Progress {
        let latest = match &self.latest {
            Some(Ok(ev)) => Some(&ev.calibration),
            _ => None,
        };
        Progress {
            event,
            poses: self.poses().len(),
            used: latest.map(|c| c.poses_used),
            predicted_heading_error_deg: latest.map(|c| c.predicted_heading_error_deg),
            faces: self.detector.covered_orientations(),
            next: self.detector.missing_orientation(),
            missing: self.missing(),
        }
    }

    fn evaluate(&mut self) {
        let result = evaluate(&self.settings, self.detector.poses());
        if let Ok(ev) = &result {
            // Duplicates are judged around the calibrated centres from now on.
            self.detector.set_centers(
                ev.calibration.accel.params.bias,
                ev.calibration.mag.params.bias,
            );
        }
        self.latest = Some(result);
        self.latest_at = self.poses().len();
    }

    /// Ends the run: closes the last interval, calibrates on every pose (unless the latest evaluation already
    /// did), and judges the gates.
    pub fn finish(mut self) -> Result<Outcome, CalibrationError> {
        if let Some(event) = self.detector.finish() {
            if matches!(event, PoseEvent::Accepted(_)) {
                self.latest = None;
            }
        }
        if self.latest.is_none() || self.latest_at != self.poses().len() {
            self.evaluate();
        }
        let missing = self.missing();
        let detector = self.detector.stats();
        let ev = match self.latest {
            Some(r) => r?,
            None => evaluate(&self.settings, self.detector.poses())?,
        };
        Ok(outcome(&self.settings, ev, missing, detector))
    }
}

/// Calibrates a set of poses found elsewhere through the same references, stop rule and gates.
pub fn calibrate_poses(
    settings: &PipelineSettings,
    poses: &[Pose],
) -> Result<Outcome, CalibrationError> {
    let mut c = Calibrator::new(*settings);
    for p in poses {
        c.detector.accept(*p);
    }
    c.finish()
}

fn outcome(
    settings: &PipelineSettings,
    ev: Evaluation,
    missing: Option<Missing>,
    detector: DetectorStats,
) -> Outcome {
    let c = &ev.calibration;
    let g = &settings.gates;
    let mut failed = Vec::new();
    if let Some(e) = ev.inconsistent.clone() {
        failed.push(GateFailure::Inconsistent(e));
    }
    if !(c.predicted_heading_error_deg <= g.max_heading_error_deg) {
        failed.push(GateFailure::HeadingError {
            predicted_deg: c.predicted_heading_error_deg,
            limit_deg: g.max_heading_error_deg,
        });
    }
    for (triad, t) in [
        (Triad::Accelerometer, &c.accel),
        (Triad::Magnetometer, &c.mag),
    ] {
        if !(t.quality.rms_residual_pct <= g.max_residual_pct) {
            failed.push(GateFailure::Residual {
                triad,
                rms_pct: t.quality.rms_residual_pct,
                limit_pct: g.max_residual_pct,
            });
        }
    }
    Outcome {
        calibration: ev.calibration,
        failed_gates: failed,
        stop_rule_met: missing.is_none(),
        missing,
        field_estimated_ut: ev.field_estimated_ut,
        detector,
    }
}

/// `Q₂` from the readings' sphere radius over the nominal scale, µT; `None` when implausible (outside 10-200 µT).
fn nominal_field_ut(poses: &[Pose], counts_per_ut: f64) -> Option<f64> {
    let readings: Vec<nalgebra::Vector3<f64>> = poses.iter().map(|p| p.mag).collect();
    let fit = sphere(&readings, 1.0).ok()?;
    let field_ut = 1.0 / fit.matrix[(0, 0)] / counts_per_ut;
    (counts_per_ut > 0.0 && field_ut.is_finite() && (10.0..=200.0).contains(&field_ut))
        .then_some(field_ut)
}

fn evaluate(settings: &PipelineSettings, poses: &[Pose]) -> Result<Evaluation, CalibrationError> {
    let mut cal = settings.calibration;
    let mut field_estimated_ut = None;
    if let (FieldPrior::NominalScale { counts_per_ut }, FieldReference::Relative) =
        (settings.field, cal.field)
    {
        if let Some(field_ut) = nominal_field_ut(poses, counts_per_ut) {
            cal.field = FieldReference::Absolute { field_ut };
            field_estimated_ut = Some(field_ut);
        }
    }
    let (calibration, inconsistent) =
        calibrate_with_temperature(poses, &cal, &settings.temperature)?;
    Ok(Evaluation {
        calibration,
        inconsistent,
        field_estimated_ut,
    })
}
