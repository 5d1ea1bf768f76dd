//! The installation layer's one pipeline: the stop rule and the gates an installation estimate must meet,
//! the same for `compassd swing`, `--calibrate --vehicle` and the service's automatic re-estimation.
//!
//! It is [`crate::pipeline`]'s in the installation's terms:
//! - **stop rule**: the predicted heading error is the largest 1σ of the residual deviation over the
//!   headings ([`DeviationCard::after_sigma_deg`]), at most [`StopRule::target_heading_error_deg`];
//! - **gates**: that same figure at most [`Gates::max_heading_error_deg`], the RMS of `|m| − F` at most
//!   [`Gates::max_residual_pct`] of `F`, and the stops consistent with one installation: their χ² per degree
//!   of freedom (`2·stops − parameters`, [`Installation::chi2_reduced`]) below the
//!   [`CalibrationSettings::chi2_confidence`] quantile, the module pipeline's χ² test
//!   ([`chi2_quantile`]). Stops that fail it disagree with any one vehicle: the field changes from place to
//!   place (a disturbed place), not with the vehicle.

use nalgebra::{Matrix3, Rotation3, Vector3};
use thiserror::Error;

use crate::calibrate::{chi2_quantile, CalibrationSettings};
use crate::install::{
    deviation_card, fit_installation, DeviationCard, InstallError, Installation, LocalFieldRef,
    VehiclePose,
};
use crate::mount::{mount_from_down, standard_mounts, Mount, NAMED_MOUNTS};
use crate::pipeline::{Gates, PipelineSettings, StopRule};

/// The stop rule and the gates of the installation layer (taken from the module pipeline's settings).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InstallationSettings {
    /// Stop when the predicted residual deviation (1σ, the largest over the headings) is at most
    /// [`StopRule::target_heading_error_deg`].
    pub stop: StopRule,
    /// What an installation must meet to be written.
    pub gates: Gates,
    /// The χ² test's confidence ([`CalibrationSettings::chi2_z`]) and the rejection threshold.
    pub calibration: CalibrationSettings,
    /// The module layer's own field error, µT (its calibration's RMS field residual): added in quadrature to
    /// each stop's noise, so that neither the χ² test nor the card's 1σ takes the module layer for perfect.
    pub module_field_sigma_ut: f64,
}

impl InstallationSettings {
    /// The installation's stop rule and gates from those of `--calibrate`.
    pub fn from_pipeline(p: &PipelineSettings) -> Self {
        Self {
            stop: p.stop,
            gates: p.gates,
            calibration: p.calibration,
            module_field_sigma_ut: 0.0,
        }
    }

    /// With the module layer's field error, µT (0 or more; a non-finite value is taken as 0).
    pub fn with_module_field_sigma_ut(mut self, sigma_ut: f64) -> Self {
        self.module_field_sigma_ut = if sigma_ut.is_finite() {
            sigma_ut.max(0.0)
        } else {
            0.0
        };
        self
    }

    /// The upper limit of χ² per degree of freedom for `dof` degrees of freedom.
    pub fn chi2_limit_per_dof(&self, dof: usize) -> f64 {
        let k = dof.max(1) as f64;
        chi2_quantile(k, self.calibration.chi2_z()) / k
    }
}

/// A gate an installation estimate failed.
#[derive(Debug, Clone, Copy, PartialEq, Error)]
pub enum InstallationGateFailure {
    /// The stops disagree with any one installation (χ² above its quantile).
    #[error(
        "the {stops} stops disagree with any one installation (χ²/dof {chi2_reduced:.1}, limit {limit:.2}): \
         the field changes from place to place (a disturbed place), not with the vehicle"
    )]
    Inconsistent {
        /// Stops fitted.
        stops: usize,
        /// χ² per degree of freedom.
        chi2_reduced: f64,
        /// Its limit.
        limit: f64,
    },
    /// The predicted residual deviation is above the gate.
    #[error("the predicted residual deviation is {predicted_deg:.2}° (at most {limit_deg:.2}°): stop at more headings")]
    HeadingError {
        /// Largest 1σ over the headings, degrees.
        predicted_deg: f64,
        /// The gate, degrees.
        limit_deg: f64,
    },
    /// The field residual is above the gate.
    #[error(
        "the field residual is {residual_pct:.2} % RMS (at most {limit_pct:.2} %): a magnet or a disturbed \
         place during the drive?"
    )]
    Residual {
        /// RMS of `|m| − F`, % of `F`.
        residual_pct: f64,
        /// The gate, %.
        limit_pct: f64,
    },
}

/// An installation estimate judged by the stop rule and the gates.
#[derive(Debug, Clone, PartialEq)]
pub struct InstallationOutcome {
    /// The estimate.
    pub installation: Installation,
    /// Its deviation card.
    pub card: DeviationCard,
    /// The predicted heading error: the largest 1σ of the residual deviation, degrees.
    pub predicted_deg: f64,
    /// RMS of `|m| − F`, % of `F`.
    pub residual_pct: f64,
    /// The stop rule: `None` when the predicted residual deviation meets the target, else (predicted, target),
    /// degrees.
    pub short_of_target: Option<(f64, f64)>,
    /// The gates it failed, the χ² test first (empty: it may be written).
    pub failed_gates: Vec<InstallationGateFailure>,
    /// Indices of the stops left out as disturbed ([`calibrate_installation`]), in the order they were.
    pub rejected: Vec<usize>,
}

impl InstallationOutcome {
    /// Whether every gate passed.
    pub fn passes(&self) -> bool {
        self.failed_gates.is_empty()
    }

    /// Whether the stops are consistent with one installation (the χ² gate passed).
    pub fn consistent(&self) -> bool {
        !self
            .failed_gates
            .iter()
            .any(|g| matches!(g, InstallationGateFailure::Inconsistent { .. }))
    }

    /// Whether the stop rule is met and every gate passed.
    pub fn ready(&self) -> bool {
        self.short_of_target.is_none() && self.passes()
    }
}

/// The installation layer (eqs. of [`crate::install`]) from `stops`, judged by the stop rule and the gates of
/// `settings`.
///
/// # Errors
/// What [`fit_installation`] cannot determine: too few stops, headings that do not go round, a corrupt stop.
///
/// A stop that one disturbance moved (a truck parked alongside, a magnet in the cab) fails the χ² test for all:
/// while the test fails, the stop with the largest residual, if it is beyond
/// [`CalibrationSettings::reject_sigma`] of its own noise, is left out and the rest refitted, up to
/// [`MAX_REJECTED_FRACTION`] of the stops ([`InstallationOutcome::rejected`]). More disturbed stops than that
/// are a disturbed place, and the χ² gate says so.
pub fn calibrate_installation(
    settings: &InstallationSettings,
    stops: &[VehiclePose],
    local: LocalFieldRef,
) -> Result<InstallationOutcome, InstallError> {
    let m = settings.module_field_sigma_ut;
    let widened: Vec<VehiclePose> = stops
        .iter()
        .map(|p| VehiclePose {
            field_sigma_ut: p.field_sigma_ut.hypot(m),
            ..*p
        })
        .collect();
    let stops = &widened[..];
    let mut kept: Vec<usize> = (0..stops.len()).collect();
    let mut rejected = Vec::new();
    let most = (MAX_REJECTED_FRACTION * stops.len() as f64).floor() as usize;
    loop {
        let poses: Vec<VehiclePose> = kept.iter().map(|&i| stops[i]).collect();
        let fitted = match fit_installation(&poses, local) {
            Ok(f) => f,
            // Leaving a stop out must not cost the fit (headings, count): keep the last good one.
            Err(e) if rejected.is_empty() => return Err(e),
            Err(_) => {
                if let Some(i) = rejected.pop() {
                    kept.push(i);
                    kept.sort_unstable();
                }
                let poses: Vec<VehiclePose> = kept.iter().map(|&i| stops[i]).collect();
                let mut o = judge_installation(settings, fit_installation(&poses, local)?);
                o.rejected = rejected;
                return Ok(o);
            }
        };
        let mut outcome = judge_installation(settings, fitted);
        if outcome.consistent() || rejected.len() >= most {
            outcome.rejected = rejected;
            return Ok(outcome);
        }
        let worst = kept
            .iter()
            .enumerate()
            .filter_map(|(k, &i)| Some((k, stop_residual_sigma(&outcome.installation, &stops[i])?)))
            .max_by(|a, b| a.1.total_cmp(&b.1));
        match worst {
            Some((k, r)) if r > settings.calibration.reject_sigma => rejected.push(kept.remove(k)),
            // No stop stands out: the whole drive disagrees (a disturbed place).
            _ => {
                outcome.rejected = rejected;
                return Ok(outcome);
            }
        }
    }
}

/// At most this fraction of a drive's stops is left out as disturbed; more is a disturbed place.
pub const MAX_REJECTED_FRACTION: f64 = 0.1;

/// A stop's residual against an installation in units of its own noise: the larger of the intensity's
/// `(|m| − F)/σ₁` and the vertical's `(d·m − Z)/σ₂` (the fit's own residuals and weights).
fn stop_residual_sigma(inst: &Installation, p: &VehiclePose) -> Option<f64> {
    let m = inst.correct(&p.field_ut)?;
    let r = inst.reference;
    let z = r.field_ut * r.dip_deg.to_radians().sin();
    let (s1, s2) = crate::install::stop_sigmas(r, p);
    let v = ((m.norm() - r.field_ut) / s1)
        .abs()
        .max(((p.down.dot(&m) - z) / s2).abs());
    v.is_finite().then_some(v)
}

/// Judges an installation already estimated (by [`fit_installation`] or a known heading's hard-iron fit).
pub fn judge_installation(
    settings: &InstallationSettings,
    installation: Installation,
) -> InstallationOutcome {
    let card = deviation_card(&installation);
    let predicted_deg =
        card.after_sigma_deg.iter().fold(
            0.0,
            |m: f64, v| if v.is_nan() { f64::NAN } else { m.max(*v) },
        );
    let residual_pct = 100.0 * installation.field_rms_ut / installation.reference.field_ut;
    let dof = (2 * installation.poses)
        .saturating_sub(installation.parameter_names.len())
        .max(1);
    let limit = settings.chi2_limit_per_dof(dof);
    let mut failed = Vec::new();
    // NaN fails every test.
    if !(installation.chi2_reduced <= limit) {
        failed.push(InstallationGateFailure::Inconsistent {
            stops: installation.poses,
            chi2_reduced: installation.chi2_reduced,
            limit,
        });
    }
    if !(predicted_deg <= settings.gates.max_heading_error_deg) {
        failed.push(InstallationGateFailure::HeadingError {
            predicted_deg,
            limit_deg: settings.gates.max_heading_error_deg,
        });
    }
    if !(residual_pct <= settings.gates.max_residual_pct) {
        failed.push(InstallationGateFailure::Residual {
            residual_pct,
            limit_pct: settings.gates.max_residual_pct,
        });
    }
    let target = settings.stop.target_heading_error_deg;
    InstallationOutcome {
        short_of_target: (!(predicted_deg <= target)).then_some((predicted_deg, target)),
        installation,
        card,
        predicted_deg,
        residual_pct,
        failed_gates: failed,
        rejected: Vec::new(),
    }
}

/// The name of a rotation (module → vehicle): the ArduPilot name when it is one, else custom angles.
fn mount_of(r: &Matrix3<f64>) -> Mount {
    for &(name, ..) in &NAMED_MOUNTS {
        if let Ok(m) = Mount::parse(name) {
            if (m.vehicle_from_module() - r).norm() < 1e-6 {
                return m;
            }
        }
    }
    let (roll, pitch, yaw) = Rotation3::from_matrix(r).euler_angles();
    Mount::custom(roll.to_degrees(), pitch.to_degrees(), yaw.to_degrees()).unwrap_or_default()
}

/// Why a drive does not fit the declared mount.
#[derive(Debug, Clone, Copy, PartialEq, Error)]
#[error(
    "the stops' down is {off_deg:.1}° ± {sigma_deg:.1}° (1σ, from {stops} stops) from the vehicle's down with the \
     mount {declared}, beyond the {limit_deg:.1}° that road slopes and the estimator's own allowance explain: the \
     module is not mounted as declared (a tilted module reads its tilt as the road's, and the heading while \
     driving suffers); give --mount {fits} (its heading about the vertical cannot be told from the stops: check \
     {arrow})",
    arrow = arrow_check(.fits)
)]
pub struct MountMismatch {
    /// The angle between the stops' mean down and the vehicle's, degrees.
    pub off_deg: f64,
    /// Its 1σ per axis: the stops' scatter, floored at the road slopes' ([`SLOPE_SIGMA_DEG`]), degrees.
    pub sigma_deg: f64,
    /// The stops it is the mean of.
    pub stops: usize,
    /// The most the stops' mean down may be off for this check, degrees.
    pub limit_deg: f64,
    /// The mount declared.
    pub declared: Mount,
    /// The mount that fits: a standard one when it levels the stops to within `limit_deg`, else custom angles.
    pub fits: Mount,
}

/// What to check of the advised mount `fits`, which the stops cannot see: where the module's x arrow points seen
/// from above (the declared heading, which the advice keeps; "forward" only when that is yaw 0). Where the x
/// arrow is within 60° of vertical (a `Pitch90` family mount) its azimuth says little: the y arrow's instead.
fn arrow_check(fits: &Mount) -> String {
    let r = fits.vehicle_from_module();
    let (x_rad, x_len) = azimuth_rad(&(r * Vector3::x()));
    let (name, az_rad) = if x_len >= 0.5 {
        ("x", x_rad)
    } else {
        ("y", azimuth_rad(&(r * Vector3::y())).0)
    };
    // Whole degrees clockwise from forward seen from above (z down), 0 to 359.
    let az_deg = (az_rad.to_degrees().round() + 360.0) % 360.0 + 0.0;
    let way = match az_deg as u32 {
        0 => "forward".to_string(),
        90 => "to the right".to_string(),
        180 => "aft".to_string(),
        270 => "to the left".to_string(),
        _ => format!("{az_deg:.0}° clockwise from forward, seen from above"),
    };
    format!("the module's {name} arrow points {way}")
}

/// The most a mount may be off before any fit ([`check_down`]), degrees: a wrong standard mount (90° and more)
/// or a bracket far from level, told before the stops are fitted through it.
pub const GROSS_DOWN_LIMIT_DEG: f64 = 20.0;

/// The most a standard mount may leave of the stops' tilt for it to be the advice, degrees (road slopes and
/// camber average to a few degrees over a swing's stops); beyond it, custom angles.
const MOUNT_FIT_LEFT_DEG: f64 = 5.0;

/// A module tilted this much in the vehicle needs no declared mount, degrees: the attitude estimator's `μ` (the
/// velocity's elevation out of the module's xy plane, the module's pitch in the vehicle, prior 1σ 2.9°) takes it,
/// and a roll does not move the velocity out of that plane. Measured on a road drive with GNSS 5 Hz (road91, the
/// module pitched by rotating its raw columns), moving RMS undeclared against declared: 3° 0.665° / 0.648°
/// (noise), 5° 0.744° / 0.617°, 8° 1.124° / 0.618°, 12° 1.114° / 0.648°.
pub const TILT_ABSORBED_DEG: f64 = 3.0;

/// 1σ of one stop's down about the vehicle's mean attitude, per axis, degrees: road slopes and camber. It floors
/// what the stops' own scatter says: stops at clustered headings (on one grade, or a wrong module's calibration
/// tilting them alike) scatter little about a mean that is still off by a slope.
pub const SLOPE_SIGMA_DEG: f64 = 3.0;

/// The stops' mean down (not normalised) and its 1σ per axis, degrees. A stop's slope is
/// `max(scatter, SLOPE_SIGMA_DEG)`, `scatter` the per-axis RMS angle of the stops' downs from their mean; it
/// averages over the `n` stops (to `/√n`) only when `round` (their headings go round: a slope at one heading
/// is the opposite at the reverse), else stays one stop's.
fn mean_down(stops: &[VehiclePose], round: bool) -> (Vector3<f64>, f64) {
    let sum = stops.iter().map(|p| p.down).sum::<Vector3<f64>>();
    let n = stops.len();
    let Some(mean) = sum.try_normalize(1e-12) else {
        return (sum, f64::NAN);
    };
    let scatter = if n >= 3 {
        let ms = stops
            .iter()
            .filter_map(|p| p.down.try_normalize(1e-12))
            .map(|d| d.dot(&mean).clamp(-1.0, 1.0).acos().to_degrees().powi(2))
            .sum::<f64>();
        // Two axes share the squared angle; one degree of freedom per axis went into the mean.
        (ms / (2.0 * (n as f64 - 1.0))).sqrt()
    } else {
        0.0
    };
    let one = scatter.max(SLOPE_SIGMA_DEG);
    let sigma = if round {
        one / (n.max(1) as f64).sqrt()
    } else {
        one
    };
    (sum, sigma)
}

/// The most the stops' mean down may be from the vehicle's once fitted ([`check_tilt`]), degrees: what the
/// estimator takes without a declared mount ([`TILT_ABSORBED_DEG`]), or 3σ of the mean where the stops' slopes
/// leave it less known.
pub fn tilt_limit_deg(sigma_deg: f64) -> f64 {
    if sigma_deg.is_finite() {
        TILT_ABSORBED_DEG.max(3.0 * sigma_deg)
    } else {
        TILT_ABSORBED_DEG
    }
}

/// The stops of a vehicle are level on average: their mean down in the mounted frame must be the vehicle's
/// `z`. Before any fit, only a gross mismatch ([`GROSS_DOWN_LIMIT_DEG`]: a wrong standard mount) is told, and
/// which mount fits; [`check_tilt`] tells a smaller tilt once the stops are fitted.
pub fn check_down(stops: &[VehiclePose], declared: &Mount) -> Result<(), MountMismatch> {
    let (mean, sigma_deg) = mean_down(stops, false);
    down_within(
        stops.len(),
        &mean,
        sigma_deg,
        GROSS_DOWN_LIMIT_DEG,
        declared,
    )
}

/// A module tilted in the vehicle beyond what road slopes explain ([`tilt_limit_deg`]), told only once the stops
/// fit one installation (the χ² gate passed) and their coverage is known: `stops` the static stops (no readings
/// taken while driving, whose down is the stops' mean), `installation` their fit, in whose frame the headings
/// are judged to go round. The advice: the custom mount that levels them (or a standard one that does).
pub fn check_tilt(
    stops: &[VehiclePose],
    installation: &Installation,
    declared: &Mount,
) -> Result<(), MountMismatch> {
    let round = !stops.is_empty()
        && crate::install::missing_heading_sectors_in(stops, Some(installation)).is_empty();
    let (mean, sigma_deg) = mean_down(stops, round);
    down_within(
        stops.len(),
        &mean,
        sigma_deg,
        tilt_limit_deg(sigma_deg),
        declared,
    )
}

/// The azimuth of `v`'s horizontal part in the vehicle (radians, from x towards y), and that part's length.
fn azimuth_rad(v: &Vector3<f64>) -> (f64, f64) {
    (v.y.atan2(v.x), v.x.hypot(v.y))
}

/// The mount (module → vehicle) that takes the stops' mean down `mean_mounted` (seen through `declared_r`) to
/// the vehicle's down and keeps the declared heading: the module's x axis points, seen from above, where the
/// declared mount has it (in the convention `Rz(yaw)·Ry(pitch)·Rx(roll)`, pitch within ±90°: the declared
/// yaw). The smallest rotation does not: once roll and pitch are both large (25°, 10°) its yaw is 2.3°, which
/// the user would follow into every heading. Where the x axis is within 60° of vertical (a `Pitch90` family
/// mount, or a module standing on end), its azimuth says little and the y axis's is kept instead. `None` when
/// the mean down is zero.
fn level_keeping_heading(
    mean_mounted: &Vector3<f64>,
    declared_r: &Matrix3<f64>,
) -> Option<Matrix3<f64>> {
    // The stops' down in the module's own axes; roll and pitch that level it, as an accelerometer's tilt.
    let d = (declared_r.transpose() * mean_mounted).try_normalize(1e-12)?;
    let roll_rad = d.y.atan2(d.z);
    let pitch_rad = (-d.x).atan2(d.y.hypot(d.z));
    let level = *Rotation3::from_euler_angles(roll_rad, pitch_rad, 0.0).matrix();
    // Which module axis carries the heading: x, unless it is near vertical declared or levelled.
    let horizontal = |axis: &Vector3<f64>| {
        let (_, a) = azimuth_rad(&(declared_r * axis));
        let (_, b) = azimuth_rad(&(level * axis));
        a.min(b)
    };
    let (x, y) = (Vector3::x(), Vector3::y());
    let axis = if horizontal(&x) >= 0.5 || horizontal(&x) >= horizontal(&y) {
        x
    } else {
        y
    };
    let (want_rad, want_len) = azimuth_rad(&(declared_r * axis));
    let (have_rad, have_len) = azimuth_rad(&(level * axis));
    let yaw_rad = if want_len > 1e-9 && have_len > 1e-9 {
        want_rad - have_rad
    } else {
        0.0
    };
    Some(*Rotation3::from_axis_angle(&Vector3::z_axis(), yaw_rad).matrix() * level)
}

/// The standard mount that levels the stops as `fit` does and keeps the declared heading, composed with the
/// declared mount (`declared_r`): the stops see only which module axis is down, so `fit` and its turns about
/// the vehicle's vertical level them alike, and `fit` itself (the least yaw) turned an upside-down module
/// declared `Yaw90` to `Roll180Yaw270`, its x arrow at 270°. Of those, the one nearest `keeping` (the custom
/// mount that levels them keeping the heading, [`level_keeping_heading`]); `fit` when that is `None`.
fn standard_keeping_heading(
    fit: &Mount,
    declared_r: &Matrix3<f64>,
    keeping: Option<&Matrix3<f64>>,
) -> Matrix3<f64> {
    let fit_r = fit.vehicle_from_module();
    let Some(keeping) = keeping else {
        return fit_r * declared_r;
    };
    // The same module axis taken to the vehicle's down: the same bottom row (whole quarter turns, exact).
    standard_mounts()
        .into_iter()
        .map(|m| m.vehicle_from_module())
        .filter(|r| (r.row(2) - fit_r.row(2)).norm() < 1e-6)
        .map(|r| r * declared_r)
        .min_by(|a, b| (a - keeping).norm().total_cmp(&(b - keeping).norm()))
        .unwrap_or(fit_r * declared_r)
}

/// The mismatch when the mean down `mean` of `stops` stops is more than `limit_deg` from the vehicle's.
fn down_within(
    stops: usize,
    mean: &Vector3<f64>,
    sigma_deg: f64,
    limit_deg: f64,
    declared: &Mount,
) -> Result<(), MountMismatch> {
    let Some((fit, left_deg)) = mount_from_down(mean, limit_deg) else {
        return Ok(());
    };
    let off_deg = mean
        .try_normalize(1e-12)
        .map_or(f64::NAN, |d| d.z.clamp(-1.0, 1.0).acos().to_degrees());
    let declared_r = declared.vehicle_from_module();
    // No standard mount levels the stops (a module bolted at 12° of pitch): custom angles that level them and
    // keep the declared heading (the stops cannot tell one, so the advice must not invent one).
    let keeping = level_keeping_heading(mean, &declared_r);
    let composed = if left_deg > limit_deg.min(MOUNT_FIT_LEFT_DEG) {
        keeping.unwrap_or(fit.vehicle_from_module() * declared_r)
    } else {
        standard_keeping_heading(&fit, &declared_r, keeping.as_ref())
    };
    let mut fits = mount_of(&composed);
    if fits.name.is_none() {
        // Advice a user types: tenths of a degree.
        let tenth = |v: f64| (v * 10.0).round() / 10.0 + 0.0;
        fits = Mount::custom(
            tenth(fits.roll_deg),
            tenth(fits.pitch_deg),
            tenth(fits.yaw_deg),
        )
        .unwrap_or(fits);
    }
    Err(MountMismatch {
        off_deg,
        sigma_deg,
        stops,
        limit_deg,
        declared: *declared,
        fits,
    })
}

#[cfg(test)]
mod tests;
