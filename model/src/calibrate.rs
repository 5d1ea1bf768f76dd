//! The whole calibration of a module from its static poses: scalar calibration of both triads (eq. 7),
//! rejection of disturbed poses, alignment of the magnetometer to the accelerometer, and the quality figures.
//!
//! Order of work:
//! 1. Refuse what cannot be observed: too few poses, non-finite data, gravity directions that never change
//!    (yaw only) or stay in one plane, field directions in one plane — each a typed error naming the motion to do.
//! 2. Fit the accelerometer (`Q₁` = gravity) and the magnetometer (`Q₂` = field, or 1 for a relative
//!    calibration), then the alignment and the dip.
//! 3. Reject poses whose `|u| − Q` (the paper's constraint against disturbance) or dip is an outlier, judged by
//!    a robust spread (MAD) that never falls below the poses' own noise and with an absolute floor; refit; repeat.
//!    Every rejected pose is listed with its reason.
//! 4. Quality: residual RMS (units and % of Q), 1σ of every parameter, condition number, a held-out residual
//!    (every fifth pose left out of a second fit), and the heading error that the parameter covariance predicts
//!    at the local dip.

use nalgebra::{Matrix3, SMatrix, SymmetricEigen, Vector3};
use thiserror::Error;

use crate::align::{fit_dip_alignment, DipAlignment, DirectionPair};
use crate::frame::{body_from_ned, field_ned};
use crate::heading::{attitude, heading_difference_deg, Attitude};
use crate::pose::{Orientation, Pose};
use crate::scalar::{ellipsoid_init, fit_scalar, FitError, Observation, ScalarFit, MIN_POSES};
use crate::triad::{ScalarParams, SCALAR_PARAM_COUNT};

/// Poses needed for a full calibration: the scalar fit's minimum plus room for a held-out check.
pub const MIN_CALIBRATION_POSES: usize = MIN_POSES + 2;

/// Distinct directions (10° apart) a triad needs: one per parameter.
pub const MIN_DISTINCT_DIRECTIONS: usize = SCALAR_PARAM_COUNT;

/// Largest acceptable condition number of the column-scaled Jacobian. Well-spread poses give 2-20; a value in the
/// thousands means some parameter combination is barely observed and its estimate is noise.
pub const MAX_CONDITION_NUMBER: f64 = 1000.0;

/// Number of directions at least `min_deg` apart (greedy clustering), for telling the user what is missing.
pub fn distinct_directions(dirs: &[Vector3<f64>], min_deg: f64) -> usize {
    let cos_min = min_deg.to_radians().cos();
    let mut reps: Vec<Vector3<f64>> = Vec::new();
    for d in dirs {
        if !reps.iter().any(|r| r.dot(d) > cos_min) {
            reps.push(*d);
        }
    }
    reps.len()
}

/// Which sensor triad.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Triad {
    /// The accelerometer.
    Accelerometer,
    /// The magnetometer.
    Magnetometer,
}

impl std::fmt::Display for Triad {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Accelerometer => "accelerometer",
            Self::Magnetometer => "magnetometer",
        })
    }
}

/// The reference field magnitude `Q₂`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FieldReference {
    /// Known local intensity, µT: an absolute calibration.
    Absolute {
        /// Intensity, µT.
        field_ut: f64,
    },
    /// Unknown: the field is calibrated to unit magnitude (heading is unaffected; field magnitudes are relative).
    Relative,
}

impl FieldReference {
    fn magnitude(self) -> f64 {
        match self {
            Self::Absolute { field_ut } => field_ut,
            Self::Relative => 1.0,
        }
    }
}

/// Tuning of the calibration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CalibrationSettings {
    /// `Q₁`, m/s².
    pub gravity_mps2: f64,
    /// `Q₂`.
    pub field: FieldReference,
    /// Outlier threshold in robust standard deviations.
    pub reject_sigma: f64,
    /// A magnitude outlier must also be at least this far from `Q`, % of `Q`.
    pub reject_floor_pct: f64,
    /// A dip outlier must also be at least this far from the dip, degrees.
    pub reject_floor_dip_deg: f64,
    /// More rejected poses than this fraction means a disturbed place, not disturbed poses: refuse.
    pub max_rejected_fraction: f64,
    /// Every n-th pose is held out of a second fit to report a held-out residual.
    pub hold_out_every: usize,
}

impl Default for CalibrationSettings {
    fn default() -> Self {
        Self {
            gravity_mps2: crate::geo::STANDARD_GRAVITY_MPS2,
            field: FieldReference::Relative,
            reject_sigma: 5.0,
            reject_floor_pct: 0.1,
            reject_floor_dip_deg: 0.1,
            max_rejected_fraction: 0.34,
            hold_out_every: 5,
        }
    }
}

/// The motion a set of poses lacks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MissingMotion {
    /// The direction never changed: the module only turned about the vertical (a car on flat ground).
    YawOnly,
    /// The directions stay in one plane: the module turned about one axis only.
    SingleAxis {
        /// The placement that would add the missing direction.
        next: Orientation,
    },
}

impl std::fmt::Display for MissingMotion {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::YawOnly => f.write_str(
                "the module only turned about the vertical (yaw only, like a car turning on flat ground); \
                 tilt it too: point the nose up and down and roll it onto its left and right sides",
            ),
            Self::SingleAxis { next } => write!(
                f,
                "the module turned about one axis only, so the poses lie in one plane; {}",
                next.instruction()
            ),
        }
    }
}

/// Why a calibration was refused.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CalibrationError {
    /// Not enough static poses.
    #[error("only {have} distinct static poses, at least {need} are needed: hold the module still in more orientations")]
    TooFewPoses {
        /// Poses given.
        have: usize,
        /// Poses needed.
        need: usize,
    },
    /// A pose holds NaN or infinity.
    #[error("pose {index} holds a value that is not a finite number: the recording is corrupt")]
    NotFinite {
        /// Index of the pose.
        index: usize,
    },
    /// The poses do not span enough orientations for a full calibration.
    #[error("the {triad} cannot be calibrated from these poses: {missing}")]
    MissingMotion {
        /// The triad that lacks information.
        triad: Triad,
        /// What is missing.
        missing: MissingMotion,
    },
    /// The poses do not determine all nine parameters (too few distinct directions, or a special pattern).
    #[error(
        "the {triad} parameters are not determined by these poses (condition number {condition:.0}; \
         {distinct} distinct directions, at least {MIN_DISTINCT_DIRECTIONS} are needed): also hold the module at \
         intermediate tilts, roughly 45° of roll or pitch, and at several headings in each"
    )]
    IllConditioned {
        /// The triad.
        triad: Triad,
        /// Condition number of the column-scaled Jacobian.
        condition: f64,
        /// Directions at least 10° apart among the poses.
        distinct: usize,
    },
    /// A fit failed.
    #[error("the {triad} fit failed: {source}")]
    Fit {
        /// The triad.
        triad: Triad,
        /// Why.
        source: FitError,
    },
    /// The alignment fit failed.
    #[error("the magnetometer-to-accelerometer alignment failed: {0}")]
    Alignment(FitError),
    /// Too many poses disagree with the rest: the place is magnetically or mechanically disturbed.
    #[error(
        "{rejected} of {total} poses are disturbed (field or gravity magnitude, or dip, off): \
         move away from steel, magnets and running engines, hold the module still, and calibrate again"
    )]
    TooManyDisturbed {
        /// Poses rejected.
        rejected: usize,
        /// Poses in all.
        total: usize,
    },
}

/// Why a pose was left out of the calibration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RejectReason {
    /// `|a| − g` is an outlier (the module was moving, or knocked).
    GravityMagnitude {
        /// `|a| − g`, m/s².
        residual_mps2: f64,
    },
    /// `|m| − Q₂` is an outlier (a magnet or steel nearby).
    FieldMagnitude {
        /// `|m| − Q₂`, in the field's unit (µT, or relative).
        residual: f64,
    },
    /// The angle between gravity and the field differs from the dip (the field's direction was disturbed).
    Dip {
        /// Pose dip minus the local dip, degrees.
        residual_deg: f64,
    },
}

impl std::fmt::Display for RejectReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::GravityMagnitude { residual_mps2 } => {
                write!(f, "|gravity| off by {residual_mps2:+.4} m/s² (moving?)")
            }
            Self::FieldMagnitude { residual } => {
                write!(f, "|field| off by {residual:+.3} (magnet or steel nearby?)")
            }
            Self::Dip { residual_deg } => write!(
                f,
                "dip off by {residual_deg:+.2}° (field direction disturbed)"
            ),
        }
    }
}

/// A pose left out, and why.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rejection {
    /// Index into the poses given.
    pub pose_index: usize,
    /// Start of the pose, seconds.
    pub t_start_s: f64,
    /// Why.
    pub reason: RejectReason,
}

/// Quality of one triad's calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct TriadQuality {
    /// `Q` in the triad's unit.
    pub reference: f64,
    /// RMS of `|u| − Q` over the poses used.
    pub rms_residual: f64,
    /// The same, % of `Q`.
    pub rms_residual_pct: f64,
    /// Largest `||u| − Q|` over the poses used.
    pub max_residual: f64,
    /// RMS of `|u| − Q` over held-out poses (left out of a second fit), when there were enough poses.
    pub held_out_rms: Option<f64>,
    /// Poses held out for that figure.
    pub held_out_poses: usize,
    /// χ² per degree of freedom against the poses' own noise.
    pub chi2_reduced: f64,
    /// Condition number of the column-scaled Jacobian.
    pub condition_number: f64,
    /// 1σ of each parameter (order of [`ScalarParams::to_vector`]).
    pub sigma: [f64; SCALAR_PARAM_COUNT],
}

/// One triad's calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct TriadCalibration {
    /// The estimate.
    pub params: ScalarParams,
    /// Its covariance.
    pub covariance: SMatrix<f64, 9, 9>,
    /// Its quality.
    pub quality: TriadQuality,
}

/// A complete calibration of the module.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    /// Accelerometer, m/s².
    pub accel: TriadCalibration,
    /// Magnetometer, µT (or relative).
    pub mag: TriadCalibration,
    /// Magnetometer-to-accelerometer alignment and the dip.
    pub alignment: DipAlignment,
    /// RMS dip residual over the poses used, degrees.
    pub dip_rms_residual_deg: f64,
    /// Predicted 1σ heading error from the parameter covariance, RMS over 12 headings level and at ±30° of
    /// roll and pitch, at the estimated dip, degrees.
    pub predicted_heading_error_deg: f64,
    /// The same, level only.
    pub predicted_heading_error_level_deg: f64,
    /// Poses given.
    pub poses_total: usize,
    /// Poses used.
    pub poses_used: usize,
    /// Poses rejected, and why.
    pub rejected: Vec<Rejection>,
    /// The settings used (`Q` values).
    pub settings: CalibrationSettings,
}

impl Calibration {
    /// The linear correction a consumer can apply to either triad: `u = C·(y − b)`.
    pub fn corrector(&self) -> Option<Corrector> {
        Some(Corrector {
            accel_matrix: self.accel.params.correction()?,
            accel_bias: self.accel.params.bias,
            mag_matrix: self.alignment.mag_to_body() * self.mag.params.correction()?,
            mag_bias: self.mag.params.bias,
        })
    }

    /// Whether field magnitudes are relative (no `Q₂` was known).
    pub fn is_relative(&self) -> bool {
        matches!(self.settings.field, FieldReference::Relative)
    }
}

/// The matrix-and-bias form of a calibration: `a = C_a·(y_a − b_a)` in m/s², `m = C_m·(y_m − b_m)` in body axes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Corrector {
    /// `C_a`, m/s² per count.
    pub accel_matrix: Matrix3<f64>,
    /// `b_a`, counts.
    pub accel_bias: Vector3<f64>,
    /// `C_m` (alignment included), field unit per count.
    pub mag_matrix: Matrix3<f64>,
    /// `b_m`, counts.
    pub mag_bias: Vector3<f64>,
}

impl Corrector {
    /// Corrected specific force, m/s², body axes.
    pub fn accel(&self, y: &Vector3<f64>) -> Vector3<f64> {
        self.accel_matrix * (y - self.accel_bias)
    }

    /// Corrected field, body axes.
    pub fn mag(&self, y: &Vector3<f64>) -> Vector3<f64> {
        self.mag_matrix * (y - self.mag_bias)
    }

    /// Heading, roll, pitch, dip and field from raw readings.
    pub fn attitude(&self, accel: &Vector3<f64>, mag: &Vector3<f64>) -> Option<Attitude> {
        attitude(&self.accel(accel), &self.mag(mag))
    }
}

/// Spread of unit directions: eigen-decomposition of their covariance (or second moment).
fn direction_spread(dirs: &[Vector3<f64>], centred: bool) -> SymmetricEigen<f64, nalgebra::U3> {
    let n = dirs.len().max(1) as f64;
    let mean = if centred {
        dirs.iter().sum::<Vector3<f64>>() / n
    } else {
        Vector3::zeros()
    };
    let mut c = Matrix3::zeros();
    for d in dirs {
        let e = d - mean;
        c += e * e.transpose();
    }
    (c / n).symmetric_eigen()
}

/// Refuses poses whose directions cannot determine the triad; `dirs` are unit vectors in sensor axes.
fn check_coverage(
    triad: Triad,
    dirs: &[Vector3<f64>],
    mean_free: bool,
) -> Result<(), CalibrationError> {
    const FIXED: f64 = 3e-3; // ≈ 3° rms: the direction never changed
    const PLANAR: f64 = 1e-2; // ≈ 6° rms out of one plane
    let eig = direction_spread(dirs, true);
    let (imin, _) = eig.eigenvalues.argmin();
    let normal = eig.eigenvectors.column(imin).into_owned();
    if !mean_free && eig.eigenvalues.max() < FIXED {
        return Err(CalibrationError::MissingMotion {
            triad,
            missing: MissingMotion::YawOnly,
        });
    }
    if eig.eigenvalues.min() < PLANAR {
        // For gravity, the placement that adds the missing direction puts the plane's normal down (either
        // way); choose the sign that is furthest from the poses seen.
        let mean: Vector3<f64> = dirs.iter().sum::<Vector3<f64>>() / dirs.len().max(1) as f64;
        let n = if mean.dot(&normal) > 0.0 {
            -normal
        } else {
            normal
        };
        let next = if mean_free {
            Orientation::nearest(&Vector3::z())
        } else {
            Orientation::nearest(&n)
        };
        return Err(CalibrationError::MissingMotion {
            triad,
            missing: if mean_free || eig.eigenvalues.max() >= FIXED {
                MissingMotion::SingleAxis { next }
            } else {
                MissingMotion::YawOnly
            },
        });
    }
    Ok(())
}

/// Median and 1.4826·MAD.
fn robust_center_scale(v: &[f64]) -> (f64, f64) {
    if v.is_empty() {
        return (0.0, 0.0);
    }
    let mut s: Vec<f64> = v.to_vec();
    s.sort_by(f64::total_cmp);
    let med = s[s.len() / 2];
    let mut dev: Vec<f64> = s.iter().map(|x| (x - med).abs()).collect();
    dev.sort_by(f64::total_cmp);
    (med, 1.4826 * dev[dev.len() / 2])
}

struct Fits {
    accel: ScalarFit,
    mag: ScalarFit,
    alignment: DipAlignment,
}

fn observations(poses: &[&Pose], mag: bool) -> Vec<Observation> {
    poses
        .iter()
        .map(|p| {
            if mag {
                Observation {
                    reading: p.mag,
                    sigma: p.mag_sigma,
                }
            } else {
                Observation {
                    reading: p.accel,
                    sigma: p.accel_sigma,
                }
            }
        })
        .collect()
}

fn fit_triad(
    triad: Triad,
    obs: &[Observation],
    q: f64,
    start: Option<&ScalarParams>,
) -> Result<ScalarFit, CalibrationError> {
    let readings: Vec<Vector3<f64>> = obs.iter().map(|o| o.reading).collect();
    let ill = |condition: f64| {
        let mean = readings.iter().sum::<Vector3<f64>>() / readings.len().max(1) as f64;
        let center = start.map_or(mean, |s| s.bias);
        let dirs: Vec<Vector3<f64>> = readings
            .iter()
            .filter_map(|r| (r - center).try_normalize(1e-300))
            .collect();
        CalibrationError::IllConditioned {
            triad,
            condition,
            distinct: distinct_directions(&dirs, 10.0),
        }
    };
    let init = match start {
        Some(s) => *s,
        None => match ellipsoid_init(&readings, q) {
            Ok(p) => p,
            Err(FitError::Degenerate) => return Err(ill(f64::INFINITY)),
            Err(source) => return Err(CalibrationError::Fit { triad, source }),
        },
    };
    match fit_scalar(obs, q, &init) {
        Ok(fit) if fit.condition_number > MAX_CONDITION_NUMBER => Err(ill(fit.condition_number)),
        Ok(fit) => Ok(fit),
        Err(FitError::Degenerate) => Err(ill(f64::INFINITY)),
        Err(source) => Err(CalibrationError::Fit { triad, source }),
    }
}

fn direction_pairs(
    poses: &[&Pose],
    accel: &ScalarParams,
    mag: &ScalarParams,
) -> Option<Vec<DirectionPair>> {
    let ca = accel.correction()?;
    let cm = mag.correction()?;
    poses
        .iter()
        .map(|p| {
            let a = ca * (p.accel - accel.bias);
            let m = cm * (p.mag - mag.bias);
            // Angular noise of each direction: the per-axis noise through the correction, over the magnitude.
            let sa = (ca * p.accel_sigma).norm() / a.norm();
            let sm = (cm * p.mag_sigma).norm() / m.norm();
            Some(DirectionPair {
                down: (-a).try_normalize(1e-300)?,
                field: m.try_normalize(1e-300)?,
                sigma_rad: (sa * sa + sm * sm).sqrt().max(1e-6),
            })
        })
        .collect()
}

fn fit_all(
    poses: &[&Pose],
    settings: &CalibrationSettings,
    start: Option<&Fits>,
) -> Result<Fits, CalibrationError> {
    let accel = fit_triad(
        Triad::Accelerometer,
        &observations(poses, false),
        settings.gravity_mps2,
        start.map(|f| &f.accel.params),
    )?;
    let mag = fit_triad(
        Triad::Magnetometer,
        &observations(poses, true),
        settings.field.magnitude(),
        start.map(|f| &f.mag.params),
    )?;
    let pairs = direction_pairs(poses, &accel.params, &mag.params)
        .ok_or(CalibrationError::Alignment(FitError::Degenerate))?;
    let alignment = fit_dip_alignment(&pairs).map_err(CalibrationError::Alignment)?;
    Ok(Fits {
        accel,
        mag,
        alignment,
    })
}

/// Calibrates both triads from static poses.
pub fn calibrate(
    poses: &[Pose],
    settings: &CalibrationSettings,
) -> Result<Calibration, CalibrationError> {
    if let Some(index) = poses.iter().position(|p| {
        !p.accel
            .iter()
            .chain(p.mag.iter())
            .chain(p.accel_sigma.iter())
            .chain(p.mag_sigma.iter())
            .all(|v| v.is_finite())
    }) {
        return Err(CalibrationError::NotFinite { index });
    }
    // What motion is missing matters more to the user than how many poses: check it first.
    if poses.len() >= 3 {
        let accel_dirs: Vec<Vector3<f64>> = poses.iter().map(|p| p.accel.normalize()).collect();
        check_coverage(Triad::Accelerometer, &accel_dirs, false)?;
        let mag_mean = poses.iter().map(|p| p.mag).sum::<Vector3<f64>>() / poses.len() as f64;
        let mag_dirs: Vec<Vector3<f64>> = poses
            .iter()
            .map(|p| {
                (p.mag - mag_mean)
                    .try_normalize(1e-300)
                    .unwrap_or_else(Vector3::zeros)
            })
            .collect();
        check_coverage(Triad::Magnetometer, &mag_dirs, true)?;
    }
    if poses.len() < MIN_CALIBRATION_POSES {
        return Err(CalibrationError::TooFewPoses {
            have: poses.len(),
            need: MIN_CALIBRATION_POSES,
        });
    }
    let q_a = settings.gravity_mps2;
    let q_m = settings.field.magnitude();
    let mut active: Vec<usize> = (0..poses.len()).collect();
    let mut rejected: Vec<Rejection> = Vec::new();
    let mut fits: Option<Fits> = None;
    for _ in 0..64 {
        let used: Vec<&Pose> = active.iter().map(|&i| &poses[i]).collect();
        let f = fit_all(&used, settings, fits.as_ref())?;
        // Outlier scores of each criterion: distance from the median in robust σ (never below the noise σ),
        // and only where the absolute deviation also exceeds its floor.
        let criteria: [(&[f64], &[f64], f64); 3] = [
            (
                &f.accel.normalized_residuals,
                &f.accel.residuals,
                settings.reject_floor_pct / 100.0 * q_a,
            ),
            (
                &f.mag.normalized_residuals,
                &f.mag.residuals,
                settings.reject_floor_pct / 100.0 * q_m,
            ),
            (
                &f.alignment.normalized_residuals,
                &f.alignment.dip_residuals_deg,
                settings.reject_floor_dip_deg,
            ),
        ];
        let mut worst: Vec<(usize, usize, f64)> = Vec::new(); // (active slot, criterion, score)
        for (c, (z, abs, floor)) in criteria.iter().enumerate() {
            let (med, scale) = robust_center_scale(z);
            let scale = scale.max(1.0);
            for (slot, (&zi, &ai)) in z.iter().zip(abs.iter()).enumerate() {
                let score = (zi - med).abs() / (scale * settings.reject_sigma);
                if score > 1.0 && ai.abs() > *floor {
                    worst.push((slot, c, score));
                }
            }
        }
        if worst.is_empty() {
            fits = Some(f);
            break;
        }
        let max_score = worst.iter().map(|w| w.2).fold(0.0, f64::max);
        let mut drop: Vec<(usize, RejectReason)> = Vec::new();
        for &(slot, c, score) in &worst {
            if score < 0.5 * max_score || drop.iter().any(|d| d.0 == slot) {
                continue;
            }
            let reason = match c {
                0 => RejectReason::GravityMagnitude {
                    residual_mps2: f.accel.residuals[slot],
                },
                1 => RejectReason::FieldMagnitude {
                    residual: f.mag.residuals[slot],
                },
                _ => RejectReason::Dip {
                    residual_deg: f.alignment.dip_residuals_deg[slot],
                },
            };
            drop.push((slot, reason));
        }
        for (slot, reason) in &drop {
            let i = active[*slot];
            rejected.push(Rejection {
                pose_index: i,
                t_start_s: poses[i].t_start_s,
                reason: *reason,
            });
        }
        let dropped: Vec<usize> = drop.iter().map(|d| active[d.0]).collect();
        active.retain(|i| !dropped.contains(i));
        if rejected.len() as f64 > settings.max_rejected_fraction * poses.len() as f64
            || active.len() < MIN_CALIBRATION_POSES
        {
            return Err(CalibrationError::TooManyDisturbed {
                rejected: rejected.len(),
                total: poses.len(),
            });
        }
        fits = Some(f);
    }
    let used: Vec<&Pose> = active.iter().map(|&i| &poses[i]).collect();
    let f = match fits {
        Some(f) if f.accel.residuals.len() == used.len() => f,
        other => fit_all(&used, settings, other.as_ref())?,
    };
    rejected.sort_by_key(|r| r.pose_index);

    let (held_a, held_m, held_n) = held_out(&used, settings, &f);
    let quality = |fit: &ScalarFit, q: f64, held: Option<f64>| {
        let n = fit.residuals.len().max(1) as f64;
        let rms = (fit.residuals.iter().map(|r| r * r).sum::<f64>() / n).sqrt();
        TriadQuality {
            reference: q,
            rms_residual: rms,
            rms_residual_pct: 100.0 * rms / q,
            max_residual: fit.residuals.iter().fold(0.0, |m, r| m.max(r.abs())),
            held_out_rms: held,
            held_out_poses: if held.is_some() { held_n } else { 0 },
            chi2_reduced: fit.chi2_reduced,
            condition_number: fit.condition_number,
            sigma: fit.sigma(),
        }
    };
    let accel = TriadCalibration {
        params: f.accel.params,
        covariance: f.accel.covariance,
        quality: quality(&f.accel, q_a, held_a),
    };
    let mag = TriadCalibration {
        params: f.mag.params,
        covariance: f.mag.covariance,
        quality: quality(&f.mag, q_m, held_m),
    };
    let dip_n = f.alignment.dip_residuals_deg.len().max(1) as f64;
    let dip_rms_residual_deg = (f
        .alignment
        .dip_residuals_deg
        .iter()
        .map(|r| r * r)
        .sum::<f64>()
        / dip_n)
        .sqrt();
    let (all, level) = predicted_heading_error_deg(&accel, &mag, &f.alignment, q_a, q_m);
    Ok(Calibration {
        accel,
        mag,
        alignment: f.alignment,
        dip_rms_residual_deg,
        predicted_heading_error_deg: all,
        predicted_heading_error_level_deg: level,
        poses_total: poses.len(),
        poses_used: used.len(),
        rejected,
        settings: *settings,
    })
}

/// RMS of `|u| − Q` on every n-th pose, from fits that left those poses out.
fn held_out(
    used: &[&Pose],
    settings: &CalibrationSettings,
    f: &Fits,
) -> (Option<f64>, Option<f64>, usize) {
    let every = settings.hold_out_every.max(2);
    type Indexed<'a> = Vec<(usize, &'a Pose)>;
    let (train, test): (Indexed<'_>, Indexed<'_>) = used
        .iter()
        .copied()
        .enumerate()
        .partition(|(i, _)| i % every != every - 1);
    let train: Vec<&Pose> = train.into_iter().map(|(_, p)| p).collect();
    let test: Vec<&Pose> = test.into_iter().map(|(_, p)| p).collect();
    if train.len() < MIN_CALIBRATION_POSES || test.is_empty() {
        return (None, None, 0);
    }
    let rms_on = |mag: bool, q: f64, start: &ScalarParams| -> Option<f64> {
        let fit = fit_scalar(&observations(&train, mag), q, start).ok()?;
        let c = fit.params.correction()?;
        let sum: f64 = observations(&test, mag)
            .iter()
            .map(|o| ((c * (o.reading - fit.params.bias)).norm() - q).powi(2))
            .sum();
        Some((sum / test.len() as f64).sqrt())
    };
    (
        rms_on(false, settings.gravity_mps2, &f.accel.params),
        rms_on(true, settings.field.magnitude(), &f.mag.params),
        test.len(),
    )
}

/// Propagates the parameter covariances (accelerometer 9, magnetometer 9, alignment 3; treated as independent)
/// into heading: `σ²(ψ) = gᵀΣg` with `g = ∂ψ/∂p` by central differences, at 12 headings × {level, roll ±30°,
/// pitch ±30°}. Returns (RMS over all, RMS level only), degrees.
fn predicted_heading_error_deg(
    accel: &TriadCalibration,
    mag: &TriadCalibration,
    alignment: &DipAlignment,
    q_a: f64,
    q_m: f64,
) -> (f64, f64) {
    let pa0 = accel.params.to_vector();
    let pm0 = mag.params.to_vector();
    let ang0 = alignment.angles_rad;
    let m0 = alignment.m_matrix();
    let field = field_ned(q_m, alignment.dip_deg);
    let heading = |pa: &[f64; 9],
                   pm: &[f64; 9],
                   ang: &Vector3<f64>,
                   ya: &Vector3<f64>,
                   ym: &Vector3<f64>|
     -> Option<f64> {
        let a = ScalarParams::from_vector(pa);
        let m = ScalarParams::from_vector(pm);
        let au = a.correction()? * (ya - a.bias);
        let mu =
            crate::triad::misalignment_matrix(ang).transpose() * (m.correction()? * (ym - m.bias));
        attitude(&au, &mu).map(|at| at.heading_deg)
    };
    let mut sum_all = 0.0;
    let mut n_all = 0usize;
    let mut sum_level = 0.0;
    let mut n_level = 0usize;
    let tilts: [(f64, f64); 5] = [
        (0.0, 0.0),
        (0.0, 30.0),
        (0.0, -30.0),
        (30.0, 0.0),
        (-30.0, 0.0),
    ];
    for (ti, &(pitch, roll)) in tilts.iter().enumerate() {
        for k in 0..12 {
            let c = body_from_ned(f64::from(k) * 30.0, pitch, roll);
            let ya =
                accel.params.sensitivity() * (c * Vector3::new(0.0, 0.0, -q_a)) + accel.params.bias;
            let ym = mag.params.sensitivity() * (m0 * (c * field)) + mag.params.bias;
            let Some(h0) = heading(&pa0, &pm0, &ang0, &ya, &ym) else {
                continue;
            };
            let mut var = 0.0;
            // Accelerometer and magnetometer blocks.
            for (block, p0, cov) in [(0, &pa0, &accel.covariance), (1, &pm0, &mag.covariance)] {
                let mut g = [0.0; 9];
                for j in 0..9 {
                    let h = 1e-6 * (1.0 + p0[j].abs());
                    let (mut pp, mut pn) = (*p0, *p0);
                    pp[j] += h;
                    pn[j] -= h;
                    let (hp, hn) = if block == 0 {
                        (
                            heading(&pp, &pm0, &ang0, &ya, &ym),
                            heading(&pn, &pm0, &ang0, &ya, &ym),
                        )
                    } else {
                        (
                            heading(&pa0, &pp, &ang0, &ya, &ym),
                            heading(&pa0, &pn, &ang0, &ya, &ym),
                        )
                    };
                    if let (Some(hp), Some(hn)) = (hp, hn) {
                        g[j] = heading_difference_deg(hp, hn) / (2.0 * h);
                    }
                }
                for r in 0..9 {
                    for s in 0..9 {
                        var += g[r] * cov[(r, s)] * g[s];
                    }
                }
            }
            let mut g = [0.0; 3];
            for (j, gj) in g.iter_mut().enumerate() {
                let h = 1e-6;
                let (mut ap, mut an) = (ang0, ang0);
                ap[j] += h;
                an[j] -= h;
                if let (Some(hp), Some(hn)) = (
                    heading(&pa0, &pm0, &ap, &ya, &ym),
                    heading(&pa0, &pm0, &an, &ya, &ym),
                ) {
                    *gj = heading_difference_deg(hp, hn) / (2.0 * h);
                }
            }
            for r in 0..3 {
                for s in 0..3 {
                    var += g[r] * alignment.covariance[(r, s)] * g[s];
                }
            }
            let _ = h0;
            sum_all += var;
            n_all += 1;
            if ti == 0 {
                sum_level += var;
                n_level += 1;
            }
        }
    }
    let rms = |s: f64, n: usize| {
        if n == 0 {
            f64::NAN
        } else {
            (s / n as f64).sqrt()
        }
    };
    (rms(sum_all, n_all), rms(sum_level, n_level))
}
