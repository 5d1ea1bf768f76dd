//! The whole calibration of a module from its static poses: scalar calibration of both triads (eq. 7),
//! rejection of disturbed poses, alignment of the magnetometer to the accelerometer, and the quality figures.
//!
//! Order of work:
//! 1. Refuse what cannot be observed: too few poses, non-finite data, gravity directions that never change
//!    (yaw only) or stay in one plane, field directions in one plane — each a typed error naming the motion to do.
//! 2. Fit the accelerometer (`Q₁` = gravity) and the magnetometer (`Q₂` = field, or 1 for a relative
//!    calibration), then the alignment and the dip.
//! 3. Reject poses whose `|u| − Q` (the paper's constraint against disturbance) or dip disagrees with the fit by
//!    more than [`CalibrationSettings::reject_sigma`] of the pose's own noise (studentized), starting from a
//!    least-median consensus whenever the plain fit shows an outlier ([`crate::robust`]); refuse when the poses
//!    left are not consistent with their noise (χ²). Every rejected pose is listed with its reason.
//! 4. Quality: residual RMS (units and % of Q), 1σ of every parameter, condition number, a held-out residual
//!    (every fifth pose left out of a second fit), and the heading error that the parameter covariance predicts
//!    at the local dip.

use nalgebra::{Matrix3, SMatrix, SymmetricEigen, Vector3};
use thiserror::Error;

use crate::align::{fit_dip_alignment, DipAlignment, DirectionPair};
use crate::frame::{body_from_ned, field_ned};
use crate::heading::{attitude, heading_difference_deg};
use crate::pose::{Orientation, Pose};
use crate::robust::{consensus_dip, consensus_scalar};
use crate::scalar::{
    ellipsoid_init, fit_scalar, sigma_of_magnitude, FitError, Observation, PoseResidual, ScalarFit,
    MIN_POSES,
};
use crate::triad::{ScalarParams, SCALAR_PARAM_COUNT};

// The corrector and the temperature model are leaf types of their own modules so that this module and
// `temperature` (which calibrates with this one) do not depend on each other.
pub use crate::corrector::Corrector;
use crate::temperature_model::TemperatureModel;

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
    /// A pose is rejected when its studentized residual on any criterion (gravity magnitude, field
    /// magnitude, dip) exceeds this, in units of the pose's own noise. 4.5 leaves a clean pose rejected with
    /// probability 7·10⁻⁶ per criterion, so fewer than 1 % of calibrations of up to 400 poses lose a clean pose.
    pub reject_sigma: f64,
    /// More rejected poses than this fraction means a disturbed place, not disturbed poses: refuse.
    pub max_rejected_fraction: f64,
    /// Every n-th pose is held out of a second fit to report a held-out residual.
    pub hold_out_every: usize,
    /// Confidence of the χ² gate: the clean poses' χ² per degree of freedom must stay below this quantile of
    /// its distribution under the poses' own noise.
    pub chi2_confidence: Chi2Confidence,
    /// Seed of the consensus subsets (the same data and seed give the same calibration).
    pub seed: u64,
}

/// The quantiles the χ² gate can use.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Chi2Confidence {
    /// 99.9 %: a clean calibration is refused once in a thousand.
    P999,
    /// 99.99 %.
    P9999,
}

impl Chi2Confidence {
    /// The confidence, %.
    pub fn percent(self) -> f64 {
        match self {
            Self::P999 => 99.9,
            Self::P9999 => 99.99,
        }
    }
}

impl CalibrationSettings {
    /// The standard-normal quantile of the χ² gate's confidence.
    pub fn chi2_z(&self) -> f64 {
        match self.chi2_confidence {
            Chi2Confidence::P999 => 3.090,
            Chi2Confidence::P9999 => 3.719,
        }
    }
}

impl Default for CalibrationSettings {
    fn default() -> Self {
        Self {
            gravity_mps2: crate::geo::STANDARD_GRAVITY_MPS2,
            field: FieldReference::Relative,
            reject_sigma: 4.5,
            max_rejected_fraction: 0.34,
            hold_out_every: 5,
            chi2_confidence: Chi2Confidence::P999,
            seed: 0x5eed_c0ba,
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
    /// The clean poses disagree with each other by more than their own noise (a χ² test).
    #[error(
        "the {poses} clean poses disagree with each other by more than their noise: χ²/dof of the {criterion} \
         is {chi2_reduced:.2}, above the limit {threshold:.2} (its {confidence_pct} % quantile); {cause}"
    )]
    Inconsistent {
        /// The criterion that failed (the worst, relative to its limit).
        criterion: Criterion,
        /// Its χ² per degree of freedom.
        chi2_reduced: f64,
        /// The limit.
        threshold: f64,
        /// Poses used.
        poses: usize,
        /// The confidence of the limit, %.
        confidence_pct: f64,
        /// What probably caused it.
        cause: LikelyCause,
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
        /// Whether the field is relative (no `Q₂` known: `residual` is a fraction of the field, not µT).
        relative: bool,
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
            Self::FieldMagnitude {
                residual,
                relative: false,
            } => {
                write!(
                    f,
                    "|field| off by {residual:+.3} µT (magnet or steel nearby?)"
                )
            }
            Self::FieldMagnitude {
                residual,
                relative: true,
            } => write!(
                f,
                "|field| off by {:+.1} % of the field (magnet or steel nearby?)",
                100.0 * residual
            ),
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
    /// The studentized residual that failed, in units of the pose's own noise.
    pub score_sigma: f64,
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
    /// External reliability: the largest heading error, degrees RMS over the same attitudes, that a disturbance
    /// at any one pose used could cause while the test misses it one time in five (Baarda's minimal detectable
    /// bias at 80 % power, [`RELIABILITY_POWER_SIGMA`]).
    pub undetected_heading_effect_deg: f64,
    /// Poses given.
    pub poses_total: usize,
    /// Poses used.
    pub poses_used: usize,
    /// Poses rejected, and why.
    pub rejected: Vec<Rejection>,
    /// χ² per degree of freedom of the dip residuals of the poses used, against their own noise.
    pub dip_chi2_reduced: f64,
    /// The smallest disturbance the rejection would have caught at any pose used.
    pub detectable: DetectableDisturbance,
    /// The χ² gate's limits per degree of freedom (gravity magnitude, field magnitude, dip).
    pub chi2_threshold: [f64; 3],
    /// Smallest redundancy `1 − hᵢ` of a pose used, per criterion (gravity magnitude, field magnitude, dip): the
    /// share of a disturbance at the least redundant pose that shows in its own residual.
    pub min_redundancy: [f64; 3],
    /// The settings used (`Q` values).
    pub settings: CalibrationSettings,
    /// The temperature model (the scalar parameters above hold at its reference temperature); `None` when the
    /// poses had no temperature or the model was off ([`crate::temperature::calibrate_with_temperature`]).
    pub temperature: Option<TemperatureModel>,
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

    /// The corrector at a temperature ([`crate::temperature_model::corrector_at_temperature`]): the
    /// temperature model applied when there is one and a temperature is given, else
    /// [`Calibration::corrector`]. The flag says whether the temperature is outside the calibrated range (an
    /// extrapolation of the model). `None` without a correction or where the model has no solution.
    pub fn corrector_at(&self, temperature_c: Option<f64>) -> Option<(Corrector, bool)> {
        let at = crate::temperature_model::corrector_at_temperature(
            &self.corrector()?,
            self.temperature.as_ref(),
            temperature_c,
        )?;
        Some((at.corrector, at.extrapolated.unwrap_or(false)))
    }

    /// Whether field magnitudes are relative (no `Q₂` was known).
    pub fn is_relative(&self) -> bool {
        matches!(self.settings.field, FieldReference::Relative)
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

/// The unit directions of every pose for the alignment fit, with the 1σ of `down·field`: the poses' own noise
/// and, when the triads' covariances are given, the uncertainty of the two scalar calibrations themselves
/// (which matters with few poses, where the nine parameters are known to about the poses' own noise).
fn direction_pairs(
    poses: &[&Pose],
    accel: &ScalarParams,
    mag: &ScalarParams,
    covariances: Option<(&SMatrix<f64, 9, 9>, &SMatrix<f64, 9, 9>)>,
) -> Option<Vec<DirectionPair>> {
    let ca = accel.correction()?;
    let cm = mag.correction()?;
    // `∂N/∂p` of each triad, once for all poses.
    let dn = match covariances {
        Some(_) => Some((
            crate::scalar::sensitivity_derivatives(accel)?,
            crate::scalar::sensitivity_derivatives(mag)?,
        )),
        None => None,
    };
    poses
        .iter()
        .map(|p| {
            let a = ca * (p.accel - accel.bias);
            let m = cm * (p.mag - mag.bias);
            // Angular noise of each direction: the per-axis noise through the correction, over the magnitude.
            let sa = (ca * p.accel_sigma).norm() / a.norm();
            let sm = (cm * p.mag_sigma).norm() / m.norm();
            let down = (-a).try_normalize(1e-300)?;
            let field = m.try_normalize(1e-300)?;
            let mut var = sa * sa + sm * sm;
            if let (Some((cov_a, cov_m)), Some((dn_a, dn_m))) = (covariances, dn.as_ref()) {
                // ∂(d·n)/∂p through each direction: nᵀ·∂d/∂p_a and dᵀ·∂n/∂p_m.
                let ga = direction_gradient(dn_a, &ca, &a, &(-field));
                let gm = direction_gradient(dn_m, &cm, &m, &down);
                var +=
                    (ga.transpose() * cov_a * ga)[(0, 0)] + (gm.transpose() * cov_m * gm)[(0, 0)];
            }
            Some(DirectionPair {
                down,
                field,
                sigma_rad: var.sqrt().max(1e-6),
            })
        })
        .collect()
}

/// `∂(wᵀû)/∂p` for `u = N⁻¹(y − b)` (`u` given) over the nine scalar parameters: `∂û = (I − ûûᵀ)/|u|·∂u` with
/// `∂u/∂p_L = −N⁻¹(∂N/∂p_L)u` and `∂u/∂b = −N⁻¹`.
fn direction_gradient(
    dn: &[Matrix3<f64>; 6],
    n_inv: &Matrix3<f64>,
    u: &Vector3<f64>,
    w: &Vector3<f64>,
) -> nalgebra::SVector<f64, 9> {
    let norm = u.norm();
    let uh = u / norm;
    // wᵀ(I − ûûᵀ)/|u|, then through ∂u/∂p.
    let wp = (w - uh * uh.dot(w)) / norm;
    let mut g = nalgebra::SVector::<f64, 9>::zeros();
    // wpᵀN⁻¹(∂N)u = (N⁻ᵀwp)ᵀ(∂N)u: one product with N⁻ᵀ for all six entries.
    let nw = n_inv.transpose() * wp;
    for (k, dnk) in dn.iter().enumerate() {
        g[k] = -nw.dot(&(dnk * u));
    }
    let db = -nw;
    for axis in 0..3 {
        g[6 + axis] = db[axis];
    }
    g
}

/// The three tests every pose must pass, in the order of [`Calibration::detectable`]'s fields.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Criterion {
    /// `|a| − g` (eq. 7 for the accelerometer).
    GravityMagnitude,
    /// `|m| − Q₂` (eq. 7 for the magnetometer).
    FieldMagnitude,
    /// The angle between gravity and the field (dip invariance).
    Dip,
}

impl std::fmt::Display for Criterion {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::GravityMagnitude => "gravity magnitude",
            Self::FieldMagnitude => "field magnitude",
            Self::Dip => "dip",
        })
    }
}

/// Why the clean poses still disagree with each other by more than their noise.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LikelyCause {
    /// The field differs from pose to pose: steel, a magnet or a field gradient around the calibration spot.
    FieldVaries,
    /// The module moved or vibrated during the poses (gravity itself is the same everywhere).
    ModuleMoved,
}

impl std::fmt::Display for LikelyCause {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::FieldVaries => {
                "the field differs from pose to pose (steel, a magnet or a field gradient nearby): move at least \
                 2 m away from vehicles, steel furniture, reinforced floors and electronics, and calibrate again"
            }
            Self::ModuleMoved => {
                "the module moved or vibrated during the poses: rest it on a steady support in each pose, away \
                 from running engines, and calibrate again"
            }
        })
    }
}

/// The smallest disturbance the rejection catches at every pose used, with the power
/// [`DETECTION_POWER_SIGMA`] gives (Baarda's minimal detectable bias: `(k + z_β)·σᵢ/√(1 − hᵢ)`, the largest over
/// the poses used, with `k` the rejection threshold, `σᵢ` the pose's own noise and `1 − hᵢ` its redundancy).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DetectableDisturbance {
    /// Change of `|a|`, m/s².
    pub gravity_mps2: f64,
    /// Change of `|m|`, in the field's unit (µT, or relative).
    pub field: f64,
    /// Change of the dip, degrees.
    pub dip_deg: f64,
}

/// `z_β` of the detectable-disturbance figure: a disturbance of that size is caught with probability
/// Φ(3.09) = 99.9 %.
pub const DETECTION_POWER_SIGMA: f64 = 3.09;

/// `z_β` of the external reliability ([`Calibration::undetected_heading_effect_deg`]): Baarda's conventional
/// power of 80 % (Φ(0.84)), so the figure is the heading effect of a disturbance the test misses one time in five.
pub const RELIABILITY_POWER_SIGMA: f64 = 0.84;

/// Upper `p` quantile of χ² with `dof` degrees of freedom (Wilson-Hilferty; within 1 % for `dof ≥ 3` at the
/// quantiles used here).
pub fn chi2_quantile(dof: f64, z_p: f64) -> f64 {
    let a = 2.0 / (9.0 * dof);
    dof * (1.0 - a + z_p * a.sqrt()).powi(3)
}

/// How one pose fares against the three fits.
#[derive(Debug, Clone, Copy)]
struct Verdict {
    /// Studentized residual per criterion.
    t: [f64; 3],
    /// The residual in its unit per criterion.
    residual: [f64; 3],
}

impl Verdict {
    fn worst(&self) -> (usize, f64) {
        (0..3)
            .map(|c| (c, self.t[c].abs()))
            .fold((0, -1.0), |a, b| if b.1 > a.1 { b } else { a })
    }
}

/// One triad's start for the joint iteration: the least-squares fit over every pose when it is consistent with
/// the poses' noise, otherwise the least-median consensus refitted on the poses it explains.
///
/// Returns the start and, when the plain fit was consistent, that fit (the first round over all poses reuses it).
fn robust_triad_start(
    triad: Triad,
    obs: &[Observation],
    q: f64,
    settings: &CalibrationSettings,
) -> Result<(ScalarParams, Option<ScalarFit>), CalibrationError> {
    // A fit over every pose can fail outright when a disturbance is as large as the field itself: then the
    // consensus decides, and the plain fit's error is reported only if the consensus finds nothing either.
    let ls = fit_triad(triad, obs, q, None);
    if let Ok(ls) = ls.as_ref() {
        let clean = ls.judge_all(obs).is_some_and(|r| {
            r.iter()
                .all(|r| r.studentized(true).abs() <= settings.reject_sigma)
        });
        if clean {
            return Ok((ls.params, Some(ls.clone())));
        }
    }
    // Poses that do not determine the parameters stay so whatever is left out: only a fit that failed to
    // converge, or an ellipsoid that no longer exists (condition ∞), can be a disturbance's doing.
    if let Err(CalibrationError::IllConditioned { condition, .. }) = &ls {
        if condition.is_finite() {
            return ls.map(|f| (f.params, None));
        }
    }
    let seed = settings.seed ^ (triad as u64 + 1);
    let Some(c) = consensus_scalar(obs, q, seed) else {
        return ls.map(|f| (f.params, None));
    };
    let used: Vec<Observation> = c.inliers.iter().map(|&i| obs[i]).collect();
    let refined = if used.len() < MIN_CALIBRATION_POSES {
        Err(CalibrationError::TooFewPoses {
            have: used.len(),
            need: MIN_CALIBRATION_POSES,
        })
    } else {
        fit_triad(triad, &used, q, Some(&c.estimate))
    };
    match (refined, ls) {
        (Ok(f), _) => Ok((f.params, None)),
        // The plain fit's refusal says more than the consensus's.
        (Err(_), Err(e)) => Err(e),
        (Err(_), Ok(_)) => Ok((c.estimate, None)),
    }
}

/// The alignment fit on the poses of `set`: least squares, or — when a pose of the set fails the dip test —
/// least squares restarted from the least-median consensus on the poses it explains. Returns the fit and the
/// poses it was fitted on.
fn robust_alignment(
    pairs: &[DirectionPair],
    set: &[usize],
    settings: &CalibrationSettings,
) -> Result<(DipAlignment, Vec<usize>), CalibrationError> {
    let in_set: Vec<DirectionPair> = set.iter().map(|&i| pairs[i]).collect();
    let ls = fit_dip_alignment(&in_set).map_err(CalibrationError::Alignment)?;
    if ls
        .judge_all(&in_set)
        .iter()
        .all(|r| r.studentized(true).abs() <= settings.reject_sigma)
    {
        return Ok((ls, set.to_vec()));
    }
    let Some(c) = consensus_dip(&in_set, settings.seed ^ 7) else {
        return Ok((ls, set.to_vec()));
    };
    let sub: Vec<usize> = c.inliers.iter().map(|&k| set[k]).collect();
    let sub_pairs: Vec<DirectionPair> = sub.iter().map(|&i| pairs[i]).collect();
    match fit_dip_alignment(&sub_pairs) {
        Ok(a) => Ok((a, sub)),
        Err(_) => Ok((ls, set.to_vec())),
    }
}

/// Calibrates both triads from static poses.
///
/// Rejection has a breakdown point of 50 % in its consensus step (see [`crate::robust`]); a calibration with
/// more than [`CalibrationSettings::max_rejected_fraction`] of its poses rejected is refused as a disturbed
/// place. The steps:
/// 1. each triad's least-squares fit (eq. 7) over every pose; if any pose's studentized residual exceeds
///    [`CalibrationSettings::reject_sigma`], a least-median consensus over minimal subsets replaces it as the
///    start;
/// 2. from there, iterate: fit both triads and the alignment on the current clean set (the alignment itself
///    restarted from a consensus when a pose of the set fails the dip test), judge **every** pose on all three
///    criteria by its studentized residual against its own noise, and take the poses that pass as the next set,
///    until the set no longer changes (a pose wrongly left out comes back);
/// 3. refuse, with the likely cause, when the clean poses' χ² per degree of freedom exceeds its
///    [`CalibrationSettings::chi2_confidence`] quantile: they disagree with each other by more than their noise.
pub fn calibrate(
    poses: &[Pose],
    settings: &CalibrationSettings,
) -> Result<Calibration, CalibrationError> {
    match calibrate_with_consistency(poses, settings)? {
        (_, Some(inconsistent)) => Err(inconsistent),
        (c, None) => Ok(c),
    }
}

/// [`calibrate`], returning the calibration even when the χ² test fails, with that failure
/// ([`CalibrationError::Inconsistent`]) beside it: the pipeline treats it as a gate that `--force` can pass.
pub fn calibrate_with_consistency(
    poses: &[Pose],
    settings: &CalibrationSettings,
) -> Result<(Calibration, Option<CalibrationError>), CalibrationError> {
    check_poses(poses)?;
    let all: Vec<&Pose> = poses.iter().collect();
    let fitted = FittedPoses {
        obs_a: observations(&all, false),
        obs_m: observations(&all, true),
        all,
        q_a: settings.gravity_mps2,
        q_m: settings.field.magnitude(),
    };
    let n = poses.len();
    let round = settle_clean_set(&fitted, settings)?;
    if n - round.set.len() > (settings.max_rejected_fraction * n as f64).floor() as usize {
        return Err(CalibrationError::TooManyDisturbed {
            rejected: n - round.set.len(),
            total: n,
        });
    }
    let rejected = rejections(
        poses,
        &round,
        matches!(settings.field, FieldReference::Relative),
    );
    let consistency = Consistency::of(&round, settings);
    let inconsistent = consistency.failure(round.set.len(), settings);
    let calibration = calibration_of(poses, &fitted, round, rejected, &consistency, settings)?;
    Ok((calibration, inconsistent))
}

/// Refuses poses that cannot calibrate: a reading that is not finite, motion that is missing (checked before
/// the count: what motion is missing matters more to the user than how many poses), too few poses.
fn check_poses(poses: &[Pose]) -> Result<(), CalibrationError> {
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
    Ok(())
}

/// Every pose as the fits see it: each triad's observations and reference magnitude `Q`.
struct FittedPoses<'a> {
    all: Vec<&'a Pose>,
    obs_a: Vec<Observation>,
    obs_m: Vec<Observation>,
    q_a: f64,
    q_m: f64,
}

/// A pose's verdict against one round's fits, with its residual per criterion (gravity, field, dip).
type Judged = (Verdict, [PoseResidual; 3]);

/// One round of the set iteration: the fits on `set` and every pose judged against them.
struct Round {
    accel: ScalarFit,
    mag: ScalarFit,
    alignment: DipAlignment,
    /// Every pose, not only those of `set`.
    verdicts: Vec<Judged>,
    /// The poses the fits were made on.
    set: Vec<usize>,
}

/// Step 2 of [`calibrate`]: from the robust starts, fit and judge until the set of poses that pass no longer
/// changes; the last round.
fn settle_clean_set(
    p: &FittedPoses<'_>,
    settings: &CalibrationSettings,
) -> Result<Round, CalibrationError> {
    let n = p.all.len();
    let k = settings.reject_sigma;
    let (mut pa, mut ls_a) = robust_triad_start(Triad::Accelerometer, &p.obs_a, p.q_a, settings)?;
    let (mut pm, mut ls_m) = robust_triad_start(Triad::Magnetometer, &p.obs_m, p.q_m, settings)?;
    // The first set: poses that both starts explain.
    let mut set: Vec<usize> = (0..n)
        .filter(|&i| {
            let ok = |params: &ScalarParams, o: &Observation, q: f64| {
                params.correction().is_some_and(|c| {
                    let u = c * (o.reading - params.bias);
                    ((u.norm() - q) / sigma_of_magnitude(&c, &u, &o.sigma, q)).abs() <= k
                })
            };
            ok(&pa, &p.obs_a[i], p.q_a) && ok(&pm, &p.obs_m[i], p.q_m)
        })
        .collect();
    let mut last = None;
    for _ in 0..MAX_REJECTION_ROUNDS {
        // The first sets can be smaller than the last (a pose wrongly left out comes back): only a set too
        // small to fit stops the iteration; the share rejected is judged on the final set.
        if set.len() < MIN_CALIBRATION_POSES {
            return Err(CalibrationError::TooManyDisturbed {
                rejected: n - set.len(),
                total: n,
            });
        }
        // Over every pose, a consistent plain fit is already this round's fit.
        let whole = set.len() == n;
        let round = fit_and_judge(
            p,
            &set,
            (&pa, ls_a.take().filter(|_| whole)),
            (&pm, ls_m.take().filter(|_| whole)),
            settings,
        )?;
        pa = round.accel.params;
        pm = round.mag.params;
        let next: Vec<usize> = (0..n)
            .filter(|&i| round.verdicts[i].0.worst().1 <= k)
            .collect();
        let done = next == set;
        last = Some(round);
        if done {
            break;
        }
        set = next;
    }
    last.ok_or(CalibrationError::TooManyDisturbed {
        rejected: n,
        total: n,
    })
}

/// One round: both triads (from `start`, or the plain fit given beside it) and the alignment fitted on `set`,
/// then **every** pose judged on all three criteria by its studentized residual against its own noise.
fn fit_and_judge(
    p: &FittedPoses<'_>,
    set: &[usize],
    accel_start: (&ScalarParams, Option<ScalarFit>),
    mag_start: (&ScalarParams, Option<ScalarFit>),
    settings: &CalibrationSettings,
) -> Result<Round, CalibrationError> {
    let n = p.all.len();
    let sub_a: Vec<Observation> = set.iter().map(|&i| p.obs_a[i]).collect();
    let sub_m: Vec<Observation> = set.iter().map(|&i| p.obs_m[i]).collect();
    let fa = match accel_start.1 {
        Some(f) => f,
        None => fit_triad(Triad::Accelerometer, &sub_a, p.q_a, Some(accel_start.0))?,
    };
    let fm = match mag_start.1 {
        Some(f) => f,
        None => fit_triad(Triad::Magnetometer, &sub_m, p.q_m, Some(mag_start.0))?,
    };
    let pairs = direction_pairs(
        &p.all,
        &fa.params,
        &fm.params,
        Some((&fa.covariance, &fm.covariance)),
    )
    .ok_or(CalibrationError::Alignment(FitError::Degenerate))?;
    let (alignment, align_set) = robust_alignment(&pairs, set, settings)?;
    let mut in_set = vec![false; n];
    let mut in_align = vec![false; n];
    set.iter().for_each(|&i| in_set[i] = true);
    align_set.iter().for_each(|&i| in_align[i] = true);
    let (Some(ja), Some(jm)) = (fa.judge_all(&p.obs_a), fm.judge_all(&p.obs_m)) else {
        return Err(CalibrationError::Alignment(FitError::Degenerate));
    };
    let jd = alignment.judge_all(&pairs);
    let verdicts: Vec<Judged> = (0..n)
        .map(|i| {
            let (ra, rm, rd) = (ja[i], jm[i], jd[i]);
            (
                Verdict {
                    t: [
                        ra.studentized(in_set[i]),
                        rm.studentized(in_set[i]),
                        rd.studentized(in_align[i]),
                    ],
                    residual: [ra.residual, rm.residual, rd.residual],
                },
                [ra, rm, rd],
            )
        })
        .collect();
    Ok(Round {
        accel: fa,
        mag: fm,
        alignment,
        verdicts,
        set: set.to_vec(),
    })
}

/// The poses the last round left out, each with the criterion it failed worst, in pose order.
fn rejections(poses: &[Pose], round: &Round, relative: bool) -> Vec<Rejection> {
    let n = poses.len();
    let mut used_mask = vec![false; n];
    round.set.iter().for_each(|&i| used_mask[i] = true);
    let mut rejected: Vec<Rejection> = (0..n)
        .filter(|&i| !used_mask[i])
        .map(|i| {
            let (c, score) = round.verdicts[i].0.worst();
            let r = round.verdicts[i].0.residual[c];
            Rejection {
                pose_index: i,
                t_start_s: poses[i].t_start_s,
                reason: match c {
                    0 => RejectReason::GravityMagnitude { residual_mps2: r },
                    1 => RejectReason::FieldMagnitude {
                        residual: r,
                        relative,
                    },
                    _ => RejectReason::Dip { residual_deg: r },
                },
                score_sigma: score,
            }
        })
        .collect();
    rejected.sort_by_key(|r| r.pose_index);
    rejected
}

/// Step 3 of [`calibrate`]: the clean poses' χ² against their own noise per criterion (gravity, field, dip),
/// its gate, and the smallest disturbance per criterion the rejection test detects.
struct Consistency {
    chi2_reduced: [f64; 3],
    thresholds: [f64; 3],
    detectable: [f64; 3],
    min_redundancy: [f64; 3],
}

impl Consistency {
    fn of(round: &Round, settings: &CalibrationSettings) -> Self {
        let k = settings.reject_sigma;
        let z_gate = settings.chi2_z();
        let mut detectable = [0.0f64; 3];
        let mut chi2 = [0.0f64; 3];
        let mut min_redundancy = [1.0f64; 3];
        for &i in &round.set {
            for c in 0..3 {
                let r = &round.verdicts[i].1[c];
                min_redundancy[c] = min_redundancy[c].min(r.redundancy());
                chi2[c] += (r.residual / r.sigma).powi(2);
                let mdb = (k + DETECTION_POWER_SIGMA) * r.sigma / r.redundancy().max(1e-3).sqrt();
                detectable[c] = detectable[c].max(mdb);
            }
        }
        let dofs = [
            (round.set.len() - SCALAR_PARAM_COUNT) as f64,
            (round.set.len() - SCALAR_PARAM_COUNT) as f64,
            round
                .alignment
                .dip_residuals_deg
                .len()
                .saturating_sub(4)
                .max(1) as f64,
        ];
        Consistency {
            chi2_reduced: std::array::from_fn(|c| chi2[c] / dofs[c]),
            thresholds: std::array::from_fn(|c| chi2_quantile(dofs[c], z_gate) / dofs[c]),
            detectable,
            min_redundancy,
        }
    }

    /// The gate's refusal when the clean poses (`poses` of them) disagree with each other by more than their
    /// noise: the criterion furthest over its threshold, with the likely cause.
    fn failure(&self, poses: usize, settings: &CalibrationSettings) -> Option<CalibrationError> {
        let (chi2_reduced, thresholds) = (&self.chi2_reduced, &self.thresholds);
        let criteria = [
            Criterion::GravityMagnitude,
            Criterion::FieldMagnitude,
            Criterion::Dip,
        ];
        (0..3)
            .filter(|&c| !(chi2_reduced[c] <= thresholds[c]))
            .max_by(|&a, &b| {
                (chi2_reduced[a] / thresholds[a]).total_cmp(&(chi2_reduced[b] / thresholds[b]))
            })
            .map(|c| CalibrationError::Inconsistent {
                criterion: criteria[c],
                chi2_reduced: chi2_reduced[c],
                threshold: thresholds[c],
                poses,
                confidence_pct: settings.chi2_confidence.percent(),
                // Gravity is the same at every pose: when it disagrees, the module moved.
                cause: if chi2_reduced[0] > thresholds[0] {
                    LikelyCause::ModuleMoved
                } else {
                    LikelyCause::FieldVaries
                },
            })
    }
}

/// The calibration from the last round's fits: quality figures (held-out residuals too), the predicted heading
/// error and what an undetected disturbance could do to it.
fn calibration_of(
    poses: &[Pose],
    fitted: &FittedPoses<'_>,
    round: Round,
    rejected: Vec<Rejection>,
    consistency: &Consistency,
    settings: &CalibrationSettings,
) -> Result<Calibration, CalibrationError> {
    let (q_a, q_m) = (fitted.q_a, fitted.q_m);
    let Round {
        accel: fa,
        mag: fm,
        alignment,
        verdicts,
        set,
    } = round;
    let chi2_reduced = consistency.chi2_reduced;
    let used: Vec<&Pose> = set.iter().map(|&i| &poses[i]).collect();
    let f = Fits {
        accel: fa,
        mag: fm,
        alignment,
    };
    let (held_a, held_m, held_n) = held_out(&used, settings, &f);
    let accel = TriadCalibration {
        params: f.accel.params,
        covariance: f.accel.covariance,
        quality: triad_quality(&f.accel, q_a, held_a, held_n, chi2_reduced[0]),
    };
    let mag = TriadCalibration {
        params: f.mag.params,
        covariance: f.mag.covariance,
        quality: triad_quality(&f.mag, q_m, held_m, held_n, chi2_reduced[1]),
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
    let gradients = HeadingGradients::new(&accel.params, &mag.params, &f.alignment, q_a, q_m);
    let (all_err, level) =
        gradients.predicted_error_deg(&accel.covariance, &mag.covariance, &f.alignment.covariance);
    let undetected =
        undetected_heading_effect_deg(&used, &set, &verdicts, &f, &gradients, settings)?;
    Ok(Calibration {
        accel,
        mag,
        alignment: f.alignment,
        dip_rms_residual_deg,
        dip_chi2_reduced: chi2_reduced[2],
        predicted_heading_error_deg: all_err,
        predicted_heading_error_level_deg: level,
        undetected_heading_effect_deg: undetected,
        poses_total: poses.len(),
        poses_used: used.len(),
        rejected,
        detectable: DetectableDisturbance {
            gravity_mps2: consistency.detectable[0],
            field: consistency.detectable[1],
            dip_deg: consistency.detectable[2],
        },
        chi2_threshold: consistency.thresholds,
        min_redundancy: consistency.min_redundancy,
        settings: *settings,
        temperature: None,
    })
}

/// One triad's quality figures from its fit on the clean poses.
fn triad_quality(
    fit: &ScalarFit,
    q: f64,
    held: Option<f64>,
    held_n: usize,
    chi2_reduced: f64,
) -> TriadQuality {
    let n = fit.residuals.len().max(1) as f64;
    let rms = (fit.residuals.iter().map(|r| r * r).sum::<f64>() / n).sqrt();
    TriadQuality {
        reference: q,
        rms_residual: rms,
        rms_residual_pct: 100.0 * rms / q,
        max_residual: fit.residuals.iter().fold(0.0, |m, r| m.max(r.abs())),
        held_out_rms: held,
        held_out_poses: if held.is_some() { held_n } else { 0 },
        chi2_reduced,
        condition_number: fit.condition_number,
        sigma: fit.sigma(),
    }
}

/// External reliability: the largest heading change a disturbance the test misses one time in five could
/// cause at one pose of `set` (poses `used`) through each fit (its shift of the estimate,
/// `(JᵀJ)⁻¹·jᵢ·(k + z_β)/√(1 − hᵢ)`).
fn undetected_heading_effect_deg(
    used: &[&Pose],
    set: &[usize],
    verdicts: &[Judged],
    f: &Fits,
    gradients: &HeadingGradients,
    settings: &CalibrationSettings,
) -> Result<f64, CalibrationError> {
    let delta0 = settings.reject_sigma + RELIABILITY_POWER_SIGMA;
    let (Some(inf_a), Some(inf_m)) = (
        f.accel.influence_all(&observations(used, false)),
        f.mag.influence_all(&observations(used, true)),
    ) else {
        return Err(CalibrationError::Alignment(FitError::Degenerate));
    };
    let used_pairs = direction_pairs(
        used,
        &f.accel.params,
        &f.mag.params,
        Some((&f.accel.covariance, &f.mag.covariance)),
    )
    .ok_or(CalibrationError::Alignment(FitError::Degenerate))?;
    let inf_d = f.alignment.influence_all(&used_pairs);
    let mut undetected = 0.0f64;
    for (slot, &i) in set.iter().enumerate() {
        let scale = |c: usize| delta0 / verdicts[i].1[c].redundancy().max(1e-3).sqrt();
        let da: [f64; 9] = std::array::from_fn(|j| inf_a[slot].0[j] * scale(0));
        let dm: [f64; 9] = std::array::from_fn(|j| inf_m[slot].0[j] * scale(1));
        let dal: [f64; 3] = std::array::from_fn(|j| inf_d[slot].0[j] * scale(2));
        undetected = undetected
            .max(gradients.shift_effect_deg(Some(&da), None, None))
            .max(gradients.shift_effect_deg(None, Some(&dm), None))
            .max(gradients.shift_effect_deg(None, None, Some(&dal)));
    }
    Ok(undetected)
}

/// Rounds of the set iteration before the last set is taken as it is (it settles in two or three).
const MAX_REJECTION_ROUNDS: usize = 12;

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

/// `∂ψ/∂p` of the heading at each attitude of the prediction grid — 12 headings × {level, roll ±30°, pitch
/// ±30°} at the estimated dip — for the accelerometer's nine parameters, the magnetometer's nine and the three
/// alignment angles, by central differences.
struct HeadingGradients {
    accel: Vec<[f64; 9]>,
    mag: Vec<[f64; 9]>,
    align: Vec<[f64; 3]>,
    level: Vec<bool>,
}

impl HeadingGradients {
    fn new(
        accel: &ScalarParams,
        mag: &ScalarParams,
        alignment: &DipAlignment,
        q_a: f64,
        q_m: f64,
    ) -> Self {
        let pa0 = accel.to_vector();
        let pm0 = mag.to_vector();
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
            let mu = crate::triad::misalignment_matrix(ang).transpose()
                * (m.correction()? * (ym - m.bias));
            attitude(&au, &mu).map(|at| at.heading_deg)
        };
        let mut out = Self {
            accel: Vec::new(),
            mag: Vec::new(),
            align: Vec::new(),
            level: Vec::new(),
        };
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
                let ya = accel.sensitivity() * (c * Vector3::new(0.0, 0.0, -q_a)) + accel.bias;
                let ym = mag.sensitivity() * (m0 * (c * field)) + mag.bias;
                if heading(&pa0, &pm0, &ang0, &ya, &ym).is_none() {
                    continue;
                }
                let mut ga = [0.0; 9];
                let mut gm = [0.0; 9];
                for j in 0..9 {
                    for (g, p0, is_accel) in [(&mut ga, &pa0, true), (&mut gm, &pm0, false)] {
                        let h = 1e-6 * (1.0 + p0[j].abs());
                        let (mut pp, mut pn) = (*p0, *p0);
                        pp[j] += h;
                        pn[j] -= h;
                        let (hp, hn) = if is_accel {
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
                }
                let mut gal = [0.0; 3];
                for (j, gj) in gal.iter_mut().enumerate() {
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
                out.accel.push(ga);
                out.mag.push(gm);
                out.align.push(gal);
                out.level.push(ti == 0);
            }
        }
        out
    }

    /// Propagates the parameter covariances (accelerometer 9, magnetometer 9, alignment 3; treated as
    /// independent) into heading, `σ²(ψ) = gᵀΣg`. Returns (RMS over all attitudes, RMS level only), degrees.
    fn predicted_error_deg(
        &self,
        accel: &SMatrix<f64, 9, 9>,
        mag: &SMatrix<f64, 9, 9>,
        alignment: &nalgebra::DMatrix<f64>,
    ) -> (f64, f64) {
        let quad9 = |g: &[f64; 9], c: &SMatrix<f64, 9, 9>| {
            let v = nalgebra::SVector::<f64, 9>::from(*g);
            (v.transpose() * c * v)[(0, 0)]
        };
        let (mut sum_all, mut sum_level, mut n_level) = (0.0, 0.0, 0usize);
        for k in 0..self.level.len() {
            let g = &self.align[k];
            let mut var = quad9(&self.accel[k], accel) + quad9(&self.mag[k], mag);
            for r in 0..3 {
                for s in 0..3 {
                    var += g[r] * alignment[(r, s)] * g[s];
                }
            }
            sum_all += var;
            if self.level[k] {
                sum_level += var;
                n_level += 1;
            }
        }
        let rms = |s: f64, n: usize| {
            if n == 0 {
                f64::NAN
            } else {
                (s / n as f64).sqrt()
            }
        };
        (rms(sum_all, self.level.len()), rms(sum_level, n_level))
    }

    /// RMS over the attitudes of the heading change that parameter shifts `d` cause, degrees.
    fn shift_effect_deg(
        &self,
        da: Option<&[f64; 9]>,
        dm: Option<&[f64; 9]>,
        dal: Option<&[f64; 3]>,
    ) -> f64 {
        let dot = |g: &[f64], d: Option<&[f64]>| {
            d.map_or(0.0, |d| g.iter().zip(d).map(|(a, b)| a * b).sum())
        };
        let n = self.level.len().max(1) as f64;
        let sum: f64 = (0..self.level.len())
            .map(|k| {
                (dot(&self.accel[k], da.map(|d| &d[..]))
                    + dot(&self.mag[k], dm.map(|d| &d[..]))
                    + dot(&self.align[k], dal.map(|d| &d[..])))
                .powi(2)
            })
            .sum();
        (sum / n).sqrt()
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    /// The analytic `∂(wᵀû)/∂p` of [`direction_gradient`] against central differences.
    #[test]
    fn direction_gradient_matches_central_differences() {
        let p = ScalarParams {
            scale: Vector3::new(1010.0, 990.0, 1003.0),
            nonorthogonality_cos: Vector3::new(0.012, -0.009, 0.015),
            bias: Vector3::new(30.0, -20.0, 12.0),
        };
        let y = Vector3::new(4000.0, -7000.0, 5200.0);
        let w = Vector3::new(0.3, -0.5, 0.8).normalize();
        let value = |q: &ScalarParams| {
            let u = q.correction().unwrap() * (y - q.bias);
            w.dot(&u.normalize())
        };
        let n_inv = p.correction().unwrap();
        let dn = crate::scalar::sensitivity_derivatives(&p).unwrap();
        let g = direction_gradient(&dn, &n_inv, &(n_inv * (y - p.bias)), &w);
        let x0 = p.to_vector();
        for k in 0..9 {
            let h = 1e-6 * (1.0 + x0[k].abs());
            let (mut xp, mut xm) = (x0, x0);
            xp[k] += h;
            xm[k] -= h;
            let numeric = (value(&ScalarParams::from_vector(&xp))
                - value(&ScalarParams::from_vector(&xm)))
                / (2.0 * h);
            assert!(
                (numeric - g[k]).abs() <= 1e-6 * (1.0 + numeric.abs()),
                "parameter {k}: {numeric} vs {}",
                g[k]
            );
        }
    }

    #[test]
    fn chi2_quantiles_match_tables() {
        // χ²₀.₉₉₉: 27.88 (9 dof), 59.70 (30), 149.45 (100).
        for (dof, want) in [(9.0, 27.88), (30.0, 59.70), (100.0, 149.45)] {
            let got = chi2_quantile(dof, 3.090);
            assert!((got / want - 1.0).abs() < 0.01, "{dof}: {got} vs {want}");
        }
    }
}
