//! A first-order temperature model of both triads, fitted when the static poses span enough temperature and
//! held at a prior otherwise.
//!
//! The paper's model (eq. 2) is made at one temperature. Set/reset removes the AMR bridge offset, but the AMR
//! sensitivity falls by about 0.3 %/°C and a MEMS accelerometer's bias drifts by up to about 1 mg/°C. Per
//! triad, with `ΔT = T − T₀` about a reference temperature `T₀` (the mean temperature of the poses),
//!
//! ```text
//! y = D(ΔT)·(N·u + b) + k_b·ΔT,      D(ΔT) = I + diag(k_s)·ΔT,   N = S·T·(M)     (eq. 2 with S and b drifting)
//! u = N⁻¹·( D(ΔT)⁻¹·(y − k_b·ΔT) − b )                                          (eq. 5 likewise)
//! ```
//!
//! - `k_s` (per axis, fraction per °C): the sensitivity tempco; it scales the whole reading of the axis,
//!   including the hard iron's share of the magnetometer bias (hard iron is a field, read through the
//!   sensitivity), so a prior of `k_b = 0` means "the bias follows the sensitivity".
//! - `k_b` (per axis, counts per °C): the bias drift that does not follow the sensitivity (the accelerometer's
//!   bias tempco; the magnetometer's electrical bias drift after set/reset).
//!
//! **Fit.** Eq. 7's residual with the compensated reading, per pose `i`,
//!
//! ```text
//! rᵢ = wᵢ·(|uᵢ|² − Q²)/(2Q),   uᵢ = N⁻¹( zᵢ − b ),   zᵢ,ⱼ = (yᵢ,ⱼ − k_b,ⱼ·ΔTᵢ)/(1 + k_s,ⱼ·ΔTᵢ)
//! ∂rᵢ/∂zᵢ = (wᵢ/Q)·N⁻ᵀuᵢ,  ∂zᵢ,ⱼ/∂k_s,ⱼ = −zᵢ,ⱼ·ΔTᵢ/(1 + k_s,ⱼΔTᵢ),  ∂zᵢ,ⱼ/∂k_b,ⱼ = −ΔTᵢ/(1 + k_s,ⱼΔTᵢ)
//! ```
//!
//! minimised over the nine scalar parameters of eq. 7 and the coefficients the data determine.
//!
//! **Which coefficients the data determine** — the threshold comes from the predicted uncertainty, not from a
//! fixed temperature span: from the Fisher information `JᵀJ` of the poses at the prior (all 9 + 6 parameters),
//! each coefficient's predicted 1σ is `√((JᵀJ)⁻¹)ₖₖ`. A coefficient is fitted when that is at most
//! [`TemperatureSettings::determined_ratio`] × its prior's 1σ (the data know it better than the datasheet);
//! otherwise the worst is held at its prior and the others' uncertainty is predicted again, until every
//! remaining one passes. The predicted 1σ falls as 1/(spread of the temperatures), so a held coefficient also
//! says roughly what span would determine it ([`Coefficient::span_needed_c`]).

use levenberg_marquardt::{LeastSquaresProblem, LevenbergMarquardt};
use nalgebra::{DMatrix, DVector, Dyn, Matrix3, Vector3};
use thiserror::Error;

use crate::calibrate::{
    calibrate_with_consistency, Calibration, CalibrationError, CalibrationSettings, Corrector,
    FieldReference, Triad,
};
use crate::geo::STANDARD_GRAVITY_MPS2;
use crate::pose::Pose;
use crate::scalar::baseline::{sphere, Affine};
use crate::scalar::{
    invert_information, jacobian_row, sensitivity_derivatives, sigma_of_magnitude, FitError,
    Observation, SolverFailure,
};
use crate::triad::{ScalarParams, SCALAR_PARAM_COUNT};

/// The field intensity used to express a magnetometer prior given in µT when the calibration is relative, µT.
pub const NOMINAL_FIELD_UT: f64 = 50.0;

use crate::temperature_model::corrector_at_temperature;
pub use crate::temperature_model::{
    Coefficient, CoefficientSource, TemperatureModel, TriadTemperature,
    MIN_TEMPERATURE_DENOMINATOR, TEMPCO_COUNT, TEMPCO_NAMES,
};

/// The prior of one triad's coefficients, in physical units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TriadPrior {
    /// `k_s` per axis, fraction per °C.
    pub scale_per_c: Vector3<f64>,
    /// Its 1σ, fraction per °C.
    pub scale_sigma_per_c: f64,
    /// `k_b` per axis in the triad's physical unit per °C (m/s² per °C, µT per °C).
    pub bias_per_c: Vector3<f64>,
    /// Its 1σ, same unit.
    pub bias_sigma_per_c: f64,
}

/// What the temperature model assumes and when it fits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TemperatureSettings {
    /// Model temperature at all (off: the calibration is the paper's, at one temperature).
    pub enabled: bool,
    /// Accelerometer prior: datasheet-like 0 ± 0.02 %/°C scale, 0 ± 0.5 mg/°C bias.
    pub accel: TriadPrior,
    /// Magnetometer prior: −0.30 ± 0.05 %/°C uniform sensitivity, 0 ± 0.01 µT/°C bias beyond it.
    pub mag: TriadPrior,
    /// A coefficient is fitted when its predicted 1σ from the poses is at most this fraction of its prior's.
    pub determined_ratio: f64,
}

impl Default for TemperatureSettings {
    fn default() -> Self {
        Self {
            enabled: true,
            accel: TriadPrior {
                scale_per_c: Vector3::zeros(),
                scale_sigma_per_c: 2e-4,
                bias_per_c: Vector3::zeros(),
                bias_sigma_per_c: 0.5e-3 * STANDARD_GRAVITY_MPS2,
            },
            mag: TriadPrior {
                scale_per_c: Vector3::repeat(-0.003),
                scale_sigma_per_c: 5e-4,
                bias_per_c: Vector3::zeros(),
                bias_sigma_per_c: 0.01,
            },
            determined_ratio: 0.5,
        }
    }
}

/// Why a temperature fit could not be made.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum TemperatureError {
    /// Observations and temperatures differ in number.
    #[error("{observations} poses but {temperatures} temperatures")]
    Mismatch {
        /// Observations given.
        observations: usize,
        /// Temperatures given.
        temperatures: usize,
    },
    /// A temperature is not a finite number.
    #[error("pose {index} has a temperature that is not a finite number")]
    NotFinite {
        /// The pose.
        index: usize,
    },
    /// The scalar part failed.
    #[error("the fit with temperature coefficients failed: {source}")]
    Fit {
        /// Why.
        #[source]
        source: FitError,
    },
}

/// A triad's prior in counts: values and 1σ of the six coefficients.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PriorCounts {
    /// Values in the order of [`TEMPCO_NAMES`].
    pub value: [f64; TEMPCO_COUNT],
    /// 1σ.
    pub sigma: [f64; TEMPCO_COUNT],
}

impl PriorCounts {
    /// The prior in counts through the triad's scale (counts per unit of `unit_per_physical`·physical unit).
    pub fn new(prior: &TriadPrior, scale: &Vector3<f64>, unit_per_physical: f64) -> Self {
        Self {
            value: std::array::from_fn(|i| {
                if i < 3 {
                    prior.scale_per_c[i]
                } else {
                    prior.bias_per_c[i - 3] * unit_per_physical * scale[i - 3]
                }
            }),
            sigma: std::array::from_fn(|i| {
                if i < 3 {
                    prior.scale_sigma_per_c
                } else {
                    prior.bias_sigma_per_c * unit_per_physical * scale[i - 3]
                }
            }),
        }
    }

    fn model(&self) -> TriadTemperature {
        TriadTemperature::from_coefficients(std::array::from_fn(|i| {
            Coefficient::prior(self.value[i], self.sigma[i])
        }))
    }
}

/// The least-squares problem of eq. 7 with temperature coefficients, for the LM solver: parameters are the nine
/// scalar ones followed by the free coefficients.
#[derive(Debug, Clone)]
pub struct TemperatureProblem<'a> {
    readings: &'a [Vector3<f64>],
    dt: Vec<f64>,
    weights: Vec<f64>,
    q: f64,
    /// Every coefficient's current value.
    coefficients: [f64; TEMPCO_COUNT],
    free: Vec<usize>,
    x: DVector<f64>,
}

impl<'a> TemperatureProblem<'a> {
    /// The problem at `start` and coefficient values `coefficients`, with the coefficients `free` estimated.
    /// The weights are the poses' noise propagated to `|u|` at the start (fixed during the solve).
    pub fn new(
        obs: &[Observation],
        readings: &'a [Vector3<f64>],
        dt_c: &[f64],
        q: f64,
        start: &ScalarParams,
        coefficients: [f64; TEMPCO_COUNT],
        free: &[usize],
    ) -> Self {
        let n_inv = start.correction().unwrap_or_else(Matrix3::identity);
        let weights = obs
            .iter()
            .map(|o| {
                let u = n_inv * (o.reading - start.bias);
                1.0 / sigma_of_magnitude(&n_inv, &u, &o.sigma, q)
            })
            .collect();
        let mut x = DVector::zeros(SCALAR_PARAM_COUNT + free.len());
        for (i, v) in start.to_vector().iter().enumerate() {
            x[i] = *v;
        }
        for (k, &c) in free.iter().enumerate() {
            x[SCALAR_PARAM_COUNT + k] = coefficients[c];
        }
        Self {
            readings,
            dt: dt_c.to_vec(),
            weights,
            q,
            coefficients,
            free: free.to_vec(),
            x,
        }
    }

    fn scalar(&self) -> ScalarParams {
        ScalarParams::from_vector(&std::array::from_fn(|i| self.x[i]))
    }

    fn coefficients_now(&self) -> [f64; TEMPCO_COUNT] {
        let mut c = self.coefficients;
        for (k, &i) in self.free.iter().enumerate() {
            c[i] = self.x[SCALAR_PARAM_COUNT + k];
        }
        c
    }

    /// Per pose: the compensated reading `z`, `1 + k_s·ΔT`, and `u`.
    #[allow(clippy::type_complexity)]
    fn state(
        &self,
    ) -> Option<(
        Matrix3<f64>,
        Vec<(Vector3<f64>, Vector3<f64>, Vector3<f64>)>,
    )> {
        let p = self.scalar();
        let n_inv = p.correction()?;
        let c = self.coefficients_now();
        let ks = Vector3::new(c[0], c[1], c[2]);
        let kb = Vector3::new(c[3], c[4], c[5]);
        let rows = self
            .readings
            .iter()
            .zip(&self.dt)
            .map(|(y, &dt)| {
                let d = ks.map(|k| 1.0 + k * dt);
                let z = (y - kb * dt).component_div(&d);
                let u = n_inv * (z - p.bias);
                (z, d, u)
            })
            .collect();
        Some((n_inv, rows))
    }
}

impl LeastSquaresProblem<f64, Dyn, Dyn> for TemperatureProblem<'_> {
    type ResidualStorage = nalgebra::VecStorage<f64, Dyn, nalgebra::U1>;
    type JacobianStorage = nalgebra::VecStorage<f64, Dyn, Dyn>;
    type ParameterStorage = nalgebra::VecStorage<f64, Dyn, nalgebra::U1>;

    fn set_params(&mut self, x: &DVector<f64>) {
        self.x.copy_from(x);
    }

    fn params(&self) -> DVector<f64> {
        self.x.clone()
    }

    fn residuals(&self) -> Option<DVector<f64>> {
        let (_, rows) = self.state()?;
        let q = self.q;
        Some(DVector::from_iterator(
            rows.len(),
            rows.iter()
                .zip(&self.weights)
                .map(|((_, _, u), w)| w * (u.norm_squared() - q * q) / (2.0 * q)),
        ))
    }

    /// The scalar columns as in eq. 7 ([`crate::scalar`]); the coefficient columns by the chain rule through
    /// `z` (module docs).
    fn jacobian(&self) -> Option<DMatrix<f64>> {
        let (n_inv, rows) = self.state()?;
        let dn = sensitivity_derivatives(&self.scalar())?;
        let mut j = DMatrix::zeros(rows.len(), self.x.len());
        for (i, ((z, d, u), w)) in rows.iter().zip(&self.weights).enumerate() {
            let row = jacobian_row(&n_inv, &dn, u, *w, self.q);
            for col in 0..SCALAR_PARAM_COUNT {
                j[(i, col)] = row[col];
            }
            let dz = n_inv.transpose() * u * (w / self.q);
            let dt = self.dt[i];
            for (k, &c) in self.free.iter().enumerate() {
                let axis = c % 3;
                let dzdc = if c < 3 {
                    -z[axis] * dt / d[axis]
                } else {
                    -dt / d[axis]
                };
                j[(i, SCALAR_PARAM_COUNT + k)] = dz[axis] * dzdc;
            }
        }
        Some(j)
    }
}

/// The predicted 1σ of each coefficient in `free` (indices into the six) from the information `info` of all
/// 9 + 6 parameters; `None` when the information on the scalar part and `free` is singular.
fn predicted_sigmas(info: &DMatrix<f64>, free: &[usize]) -> Option<Vec<f64>> {
    let idx: Vec<usize> = (0..SCALAR_PARAM_COUNT)
        .chain(free.iter().map(|&c| SCALAR_PARAM_COUNT + c))
        .collect();
    let p = idx.len();
    let sub = DMatrix::from_fn(p, p, |a, b| info[(idx[a], idx[b])]);
    let d = DVector::from_fn(p, |i, _| sub[(i, i)].sqrt());
    if d.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
        return None;
    }
    let scaled = DMatrix::from_fn(p, p, |a, b| sub[(a, b)] / (d[a] * d[b]));
    let eig = scaled.clone().symmetric_eigen();
    if !(eig.eigenvalues.min() > eig.eigenvalues.max() * 1e-14) {
        return None;
    }
    let inv = scaled.try_inverse()?;
    Some(
        (0..free.len())
            .map(|k| {
                let a = SCALAR_PARAM_COUNT + k;
                (inv[(a, a)].max(0.0)).sqrt() / d[a]
            })
            .collect(),
    )
}

/// One triad's temperature coefficients from static poses at known temperatures: which ones the poses
/// determine (module docs), and the fit of those with the scalar parameters.
///
/// `start` is the scalar estimate at `T₀` (from poses compensated with the prior); `dt_c` the poses'
/// `T − T₀`. Returns the coefficients and the refined scalar parameters.
pub fn fit_triad_temperature(
    obs: &[Observation],
    dt_c: &[f64],
    q: f64,
    start: &ScalarParams,
    prior: &PriorCounts,
    determined_ratio: f64,
) -> Result<(TriadTemperature, ScalarParams), TemperatureError> {
    if obs.len() != dt_c.len() {
        return Err(TemperatureError::Mismatch {
            observations: obs.len(),
            temperatures: dt_c.len(),
        });
    }
    if let Some(index) = dt_c.iter().position(|t| !t.is_finite()) {
        return Err(TemperatureError::NotFinite { index });
    }
    let readings: Vec<Vector3<f64>> = obs.iter().map(|o| o.reading).collect();
    let all: Vec<usize> = (0..TEMPCO_COUNT).collect();
    let probe = TemperatureProblem::new(obs, &readings, dt_c, q, start, prior.value, &all);
    let j = probe.jacobian().ok_or(TemperatureError::Fit {
        source: FitError::Degenerate,
    })?;
    let info = j.transpose() * &j;
    let spread_c = {
        let n = dt_c.len().max(1) as f64;
        let mean = dt_c.iter().sum::<f64>() / n;
        (dt_c.iter().map(|t| (t - mean).powi(2)).sum::<f64>() / n).sqrt()
    };
    let mut coefficients: [Coefficient; TEMPCO_COUNT] =
        std::array::from_fn(|i| Coefficient::prior(prior.value[i], prior.sigma[i]));
    let mut free = all.clone();
    // Hold the worst-determined coefficient at its prior until every remaining one is determined.
    while !free.is_empty() {
        let (worst, worst_sigma) = match predicted_sigmas(&info, &free) {
            Some(sig) => {
                let (k, ratio) = sig
                    .iter()
                    .enumerate()
                    .map(|(k, s)| (k, s / prior.sigma[free[k]]))
                    .fold((0, f64::NEG_INFINITY), |a, b| if b.1 > a.1 { b } else { a });
                for (k, &c) in free.iter().enumerate() {
                    coefficients[c].predicted_sigma = sig[k];
                }
                if ratio <= determined_ratio {
                    break;
                }
                (k, sig[k])
            }
            // Singular: the least informed coefficient (relative to its prior) has no information at all.
            None => {
                let k = (0..free.len())
                    .map(|k| {
                        let a = SCALAR_PARAM_COUNT + free[k];
                        (k, info[(a, a)] * prior.sigma[free[k]].powi(2))
                    })
                    .fold((0, f64::INFINITY), |a, b| if b.1 < a.1 { b } else { a })
                    .0;
                (k, f64::INFINITY)
            }
        };
        let c = free.remove(worst);
        coefficients[c].predicted_sigma = worst_sigma;
        // σ ∝ 1/spread: the spread that would bring the predicted σ to the threshold.
        coefficients[c].span_needed_c = Some(if worst_sigma.is_finite() && spread_c > 0.0 {
            // A uniform spread over a span L has σ_T = L/√12.
            12f64.sqrt() * spread_c * worst_sigma / (determined_ratio * prior.sigma[c])
        } else {
            f64::INFINITY
        });
    }
    if free.is_empty() {
        return Ok((TriadTemperature::from_coefficients(coefficients), *start));
    }
    let problem = TemperatureProblem::new(obs, &readings, dt_c, q, start, prior.value, &free);
    let (problem, report) = LevenbergMarquardt::new()
        .with_patience(200)
        .minimize(problem);
    let fit_error = |why: SolverFailure| TemperatureError::Fit {
        source: FitError::NoConvergence(why),
    };
    if !report.objective_function.is_finite() {
        return Err(TemperatureError::Fit {
            source: FitError::stopped(&report.termination),
        });
    }
    let scalar = problem.scalar();
    if !scalar.is_valid() {
        return Err(fit_error(SolverFailure::OutOfRange));
    }
    let (r, j) = match (problem.residuals(), problem.jacobian()) {
        (Some(r), Some(j)) => (r, j),
        _ => return Err(fit_error(SolverFailure::Singular)),
    };
    let dof = obs.len().saturating_sub(j.ncols()).max(1) as f64;
    let chi2_reduced = r.norm_squared() / dof;
    let (inv, _) = invert_information(&j).map_err(|source| TemperatureError::Fit { source })?;
    let values = problem.coefficients_now();
    for (k, &c) in free.iter().enumerate() {
        let a = SCALAR_PARAM_COUNT + k;
        coefficients[c] = Coefficient {
            value: values[c],
            sigma: (inv[(a, a)].max(0.0) * chi2_reduced.max(1.0)).sqrt(),
            source: CoefficientSource::Fitted,
            predicted_sigma: coefficients[c].predicted_sigma,
            span_needed_c: None,
        };
    }
    Ok((TriadTemperature::from_coefficients(coefficients), scalar))
}

fn observations(poses: &[&Pose], mag: bool) -> Vec<Observation> {
    poses
        .iter()
        .map(|p| Observation {
            reading: if mag { p.mag } else { p.accel },
            sigma: if mag { p.mag_sigma } else { p.accel_sigma },
        })
        .collect()
}

/// The whole calibration with the temperature model (see the module docs): when every pose has a temperature,
/// 1. the poses are moved to `T₀` (their mean temperature) with the prior and calibrated as usual (rejection,
///    alignment, gates);
/// 2. on the poses that calibration used, each triad's coefficients are fitted where the poses determine them
///    ([`fit_triad_temperature`]) and held at the prior otherwise;
/// 3. every pose is moved to `T₀` with that model and calibrated again; when that calibration uses other
///    poses than the fit did (a disturbance the first pass's wider noise let through), steps 2 and 3 repeat on
///    its poses until they no longer change (at most [`MAX_TEMPERATURE_ROUNDS`] more rounds). The result has
///    [`Calibration::temperature`] set and the range of the poses used.
///
/// Without temperatures (or with the model off) it is [`calibrate_with_consistency`], and
/// [`Calibration::temperature`] is `None`.
pub fn calibrate_with_temperature(
    poses: &[Pose],
    settings: &CalibrationSettings,
    temperature: &TemperatureSettings,
) -> Result<(Calibration, Option<CalibrationError>), CalibrationError> {
    let temps: Option<Vec<f64>> = poses
        .iter()
        .map(|p| p.temperature_c.filter(|t| t.is_finite()))
        .collect();
    let temps = match temps {
        Some(t) if temperature.enabled && !t.is_empty() => t,
        _ => return calibrate_with_consistency(poses, settings),
    };
    let reference_c = temps.iter().sum::<f64>() / temps.len() as f64;
    // 1. The prior's sensitivity part needs no scale; its bias part is expressed in counts once the scales
    // are known, so the first pass uses the sensitivity prior alone. What the prior leaves uncertain is added
    // to each pose's noise there, so that the rejection does not take the temperature effect itself for a
    // disturbance.
    let sensitivity_only = |p: &TriadPrior| PriorCounts::new(p, &Vector3::zeros(), 0.0).model();
    let first = TemperatureModel {
        reference_c,
        range_c: range_of(&temps, 0..poses.len()),
        accel: sensitivity_only(&temperature.accel),
        mag: sensitivity_only(&temperature.mag),
    };
    let mut first_poses = moved_to_reference(poses, &first)?;
    let widened = widen_by_prior(
        &mut first_poses,
        poses,
        &temps,
        reference_c,
        settings,
        temperature,
    );
    let (cal1, inconsistent1) = calibrate_with_consistency(&first_poses, settings)?;
    // 2. The coefficients, on the poses the previous pass used; 3. calibrate again with them. A disturbance
    // the first pass's wider noise let through is caught by the next pass: then the coefficients are fitted
    // again without it, until the poses used no longer change (a clean pose wrongly left out comes back).
    let mag_unit_per_ut = match settings.field {
        FieldReference::Absolute { .. } => 1.0,
        FieldReference::Relative => 1.0 / NOMINAL_FIELD_UT,
    };
    let coefficients = CoefficientFit {
        poses,
        temps: &temps,
        first: &first,
        prior_a: PriorCounts::new(&temperature.accel, &cal1.accel.params.scale, 1.0),
        prior_m: PriorCounts::new(&temperature.mag, &cal1.mag.params.scale, mag_unit_per_ut),
        settings,
        determined_ratio: temperature.determined_ratio,
    };
    let mut mask = used_mask(poses.len(), &cal1);
    let mut model = coefficients.fit_on(&mask, &cal1)?;
    // Unless the first pass was already exactly this (same coefficients, noise not widened: every pose at the
    // reference temperature).
    let same = model.accel.ks() == first.accel.ks()
        && model.accel.kb() == first.accel.kb()
        && model.mag.ks() == first.mag.ks()
        && model.mag.kb() == first.mag.kb();
    let (mut cal, mut inconsistent) = if same && !widened {
        (cal1, inconsistent1)
    } else {
        calibrate_with_consistency(&moved_to_reference(poses, &model)?, settings)?
    };
    for _ in 0..MAX_TEMPERATURE_ROUNDS {
        let next = used_mask(poses.len(), &cal);
        if next == mask {
            break;
        }
        mask = next;
        model = coefficients.fit_on(&mask, &cal)?;
        (cal, inconsistent) =
            calibrate_with_consistency(&moved_to_reference(poses, &model)?, settings)?;
    }
    let used = used_mask(poses.len(), &cal);
    model.range_c = range_of(&temps, (0..poses.len()).filter(|&i| used[i]));
    cal.temperature = Some(model);
    Ok((cal, inconsistent))
}

/// The lowest and highest of the temperatures `temps` at the indices `idx`, °C.
fn range_of(temps: &[f64], idx: impl Iterator<Item = usize>) -> (f64, f64) {
    idx.map(|i| temps[i])
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), t| {
            (lo.min(t), hi.max(t))
        })
}

/// Every pose moved to the reference temperature with `model`.
fn moved_to_reference(
    poses: &[Pose],
    model: &TemperatureModel,
) -> Result<Vec<Pose>, CalibrationError> {
    poses
        .iter()
        .enumerate()
        .map(|(index, p)| {
            model
                .compensate(p)
                .ok_or(CalibrationError::NotFinite { index })
        })
        .collect()
}

/// Which poses `cal` used.
fn used_mask(n: usize, cal: &Calibration) -> Vec<bool> {
    let mut mask = vec![true; n];
    cal.rejected.iter().for_each(|r| mask[r.pose_index] = false);
    mask
}

/// Adds to the noise of each of `moved` (the poses `raw` moved to the reference) what the prior leaves
/// uncertain at its temperature (`ΔT` times each coefficient's prior 1σ, through a sphere fit's scale and
/// centre), for the first pass. Returns whether any noise was widened: poses at the reference temperature
/// itself carry no temperature uncertainty to add.
fn widen_by_prior(
    moved: &mut [Pose],
    raw: &[Pose],
    temps: &[f64],
    reference_c: f64,
    settings: &CalibrationSettings,
    temperature: &TemperatureSettings,
) -> bool {
    let spheres = (|| {
        let ra: Vec<Vector3<f64>> = raw.iter().map(|p| p.accel).collect();
        let rm: Vec<Vector3<f64>> = raw.iter().map(|p| p.mag).collect();
        Some((sphere(&ra, 1.0).ok()?, sphere(&rm, 1.0).ok()?))
    })();
    let widened = spheres.is_some() && temps.iter().any(|t| *t != reference_c);
    let (Some((sa, sm)), true) = (spheres, widened) else {
        return widened;
    };
    let field_ut = match settings.field {
        FieldReference::Absolute { field_ut } => field_ut,
        FieldReference::Relative => NOMINAL_FIELD_UT,
    };
    // `q_physical`: Q in the prior's unit (m/s², µT); the sphere's radius over it is counts per unit.
    let widen = |sigma: &Vector3<f64>,
                 y: &Vector3<f64>,
                 s: &Affine,
                 p: &TriadPrior,
                 q_physical: f64,
                 dt: f64| {
        let counts_per_unit = 1.0 / s.matrix[(0, 0)] / q_physical;
        Vector3::from_fn(|i, _| {
            let scale = dt * p.scale_sigma_per_c * (y[i] - s.center[i]);
            let bias = dt * p.bias_sigma_per_c * counts_per_unit;
            (sigma[i].powi(2) + scale.powi(2) + bias.powi(2)).sqrt()
        })
    };
    for (p, t) in moved.iter_mut().zip(temps) {
        let dt = t - reference_c;
        p.accel_sigma = widen(
            &p.accel_sigma,
            &p.accel,
            &sa,
            &temperature.accel,
            settings.gravity_mps2,
            dt,
        );
        p.mag_sigma = widen(&p.mag_sigma, &p.mag, &sm, &temperature.mag, field_ut, dt);
    }
    widened
}

/// Step 2 of [`calibrate_with_temperature`]: both triads' coefficients fitted on the poses of a mask.
struct CoefficientFit<'a> {
    poses: &'a [Pose],
    temps: &'a [f64],
    /// The first pass's model: its reference and range.
    first: &'a TemperatureModel,
    prior_a: PriorCounts,
    prior_m: PriorCounts,
    settings: &'a CalibrationSettings,
    determined_ratio: f64,
}

impl CoefficientFit<'_> {
    /// The model fitted on the poses `mask` marks, from the scalar parameters of `start`.
    fn fit_on(
        &self,
        mask: &[bool],
        start: &Calibration,
    ) -> Result<TemperatureModel, CalibrationError> {
        let reference_c = self.first.reference_c;
        let used: Vec<&Pose> = self
            .poses
            .iter()
            .zip(mask)
            .filter_map(|(p, u)| u.then_some(p))
            .collect();
        let dt: Vec<f64> = (0..self.poses.len())
            .filter(|&i| mask[i])
            .map(|i| self.temps[i] - reference_c)
            .collect();
        let fit = |triad: Triad, mag: bool, q: f64, start: &ScalarParams, prior: &PriorCounts| {
            fit_triad_temperature(
                &observations(&used, mag),
                &dt,
                q,
                start,
                prior,
                self.determined_ratio,
            )
            .map(|(t, _)| t)
            .map_err(|e| CalibrationError::Fit {
                triad,
                source: match e {
                    TemperatureError::Fit { source } => source,
                    // Neither can happen here: `dt` is built from the same mask as the poses, of temperatures
                    // already checked finite.
                    TemperatureError::NotFinite { index } => FitError::NotFinite { index },
                    TemperatureError::Mismatch { .. } => FitError::Degenerate,
                },
            })
        };
        Ok(TemperatureModel {
            reference_c,
            range_c: self.first.range_c,
            accel: fit(
                Triad::Accelerometer,
                false,
                self.settings.gravity_mps2,
                &start.accel.params,
                &self.prior_a,
            )?,
            mag: fit(
                Triad::Magnetometer,
                true,
                start.mag.quality.reference,
                &start.mag.params,
                &self.prior_m,
            )?,
        })
    }
}

/// Rounds of "fit the coefficients on the poses used, calibrate again" after the first.
pub const MAX_TEMPERATURE_ROUNDS: usize = 3;

/// What the health check of a pose sees once the temperature is accounted for (see [`health_at`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HealthExpectation {
    /// `(|m| − Q)/Q` of the temperature-compensated field, %.
    pub field_residual_pct: f64,
    /// Dip of the compensated pose minus the calibration's dip, degrees.
    pub dip_deviation_deg: f64,
    /// The |field| a healthy module shows at this temperature through the uncompensated corrector (what the
    /// service compared with `Q` before): `Q·|m₀|/|m_T|`, in the unit of `Q`.
    pub expected_uncompensated_field: f64,
    /// Likewise the dip a healthy module shows through the uncompensated corrector, degrees.
    pub expected_uncompensated_dip_deg: f64,
    /// What the model's own uncertainty allows on top of the warning limit, % of `Q`: `|ΔT|` times the RMS of
    /// the sensitivity coefficients' 1σ over the axes (a prior's 0.05 %/°C gives 1.5 % at 30 °C from `T₀`).
    pub field_tolerance_pct: f64,
    /// The pose's temperature is outside the calibrated range.
    pub extrapolated: bool,
}

/// Judges one static pose against the calibration with the temperature taken into account: the residuals of
/// the field magnitude and the dip after the temperature model's correction at the pose's temperature
/// (`u = C·D⁻¹·(y − D·b − k_b·ΔT)`), so that a healthy module reads `Q` and its dip at every temperature.
///
/// `base` is the calibration's corrector at `T₀`, `q` its field reference, `dip_deg` its dip. Without a
/// model or a temperature the pose is judged uncompensated (`field_tolerance_pct` 0, not extrapolated). `None`
/// when the attitude is undefined or the model has no solution at the pose's temperature.
pub fn health_at(
    base: &Corrector,
    model: Option<&TemperatureModel>,
    pose: &Pose,
    q: f64,
    dip_deg: f64,
) -> Option<HealthExpectation> {
    let plain = base.attitude(&pose.accel, &pose.mag)?;
    // No solution at this temperature (docs/protocol.md 5.6): nothing to judge.
    let at = corrector_at_temperature(base, model, pose.temperature_c)?;
    let compensated = at.corrector.attitude(&pose.accel, &pose.mag)?;
    let tolerance = match (model, pose.temperature_c) {
        (Some(m), Some(t)) => {
            let ms = m.mag.scale_per_c.map(|c| c.sigma);
            let rms_sigma = (ms.iter().map(|s| s * s).sum::<f64>() / 3.0).sqrt();
            100.0 * (t - m.reference_c).abs() * rms_sigma
        }
        _ => 0.0,
    };
    let extrapolated = at.extrapolated.unwrap_or(false);
    Some(HealthExpectation {
        field_residual_pct: 100.0 * (compensated.field - q) / q,
        dip_deviation_deg: compensated.dip_deg - dip_deg,
        expected_uncompensated_field: q * plain.field / compensated.field,
        expected_uncompensated_dip_deg: dip_deg + (plain.dip_deg - compensated.dip_deg),
        field_tolerance_pct: tolerance,
        extrapolated,
    })
}

impl TemperatureModel {
    /// The prior alone about `reference_c` (for a calibration made without temperatures, e.g. an older file,
    /// when the temperature it was made at is known or assumed), with the calibration's scales (counts per unit)
    /// and `mag_unit_per_ut` (1 for µT, `1/Q` for a relative calibration). Its range is the reference alone.
    pub fn from_prior(
        reference_c: f64,
        settings: &TemperatureSettings,
        accel_scale: &Vector3<f64>,
        mag_scale: &Vector3<f64>,
        mag_unit_per_ut: f64,
    ) -> Self {
        Self {
            reference_c,
            range_c: (reference_c, reference_c),
            accel: PriorCounts::new(&settings.accel, accel_scale, 1.0).model(),
            mag: PriorCounts::new(&settings.mag, mag_scale, mag_unit_per_ut).model(),
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use crate::temperature_model::AtTemperature;
    use crate::truth::{
        random_rotation, MotionScript, MotionSettings, SampleStream, TemperatureScript, TruthModule,
    };
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    fn truth() -> ScalarParams {
        ScalarParams {
            scale: Vector3::new(15.3, 14.2, 16.1),
            nonorthogonality_cos: Vector3::new(0.012, -0.017, 0.008),
            bias: Vector3::new(420.0, -233.0, 97.0),
        }
    }

    const KS: [f64; 3] = [-0.0031, -0.0028, -0.0030];
    const KB: [f64; 3] = [0.4, -0.3, 0.2];

    /// Poses of the model `y = D(ΔT)(N·u + b) + k_b·ΔT` at temperatures `dt` about `T₀`.
    fn poses(dt: &[f64], sigma: f64, seed: u64) -> Vec<Observation> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let noise = Normal::new(0.0, sigma).unwrap();
        let p = truth();
        dt.iter()
            .map(|&t| {
                let d = random_rotation(&mut rng) * Vector3::x();
                let y0 = p.sensitivity() * (d * 50.0) + p.bias;
                let y = Vector3::from_fn(|i, _| y0[i] * (1.0 + KS[i] * t) + KB[i] * t);
                Observation {
                    reading: y.map(|v| v + noise.sample(&mut rng)),
                    sigma: Vector3::repeat(sigma),
                }
            })
            .collect()
    }

    fn prior() -> PriorCounts {
        PriorCounts::new(&TemperatureSettings::default().mag, &truth().scale, 1.0)
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let dt: Vec<f64> = (0..30).map(|i| f64::from(i) * 1.5 - 20.0).collect();
        let obs = poses(&dt, 0.3, 2);
        let r: Vec<_> = obs.iter().map(|o| o.reading).collect();
        let mut start = truth();
        start.scale *= 1.02;
        start.bias += Vector3::new(5.0, -3.0, 2.0);
        let coefficients = [-0.002, -0.0035, -0.001, 0.5, 0.1, -0.4];
        let mut problem = TemperatureProblem::new(
            &obs,
            &r,
            &dt,
            50.0,
            &start,
            coefficients,
            &[0, 1, 2, 3, 4, 5],
        );
        let analytic = problem.jacobian().unwrap();
        let numeric = crate::testing::central_difference_jacobian(&mut problem, 1e-6);
        let err = (&numeric - &analytic).norm() / analytic.norm();
        assert!(err < 1e-6, "relative Jacobian error {err}");
    }

    #[test]
    fn known_answer_over_a_wide_span_within_three_sigma() {
        let dt: Vec<f64> = (0..200).map(|i| f64::from(i % 41) - 20.0).collect();
        let obs = poses(&dt, 0.3, 3);
        let (t, scalar) = fit_triad_temperature(&obs, &dt, 50.0, &truth(), &prior(), 0.5).unwrap();
        let want = [KS[0], KS[1], KS[2], KB[0], KB[1], KB[2]];
        for (i, c) in t.coefficients().iter().enumerate() {
            assert_eq!(c.source, CoefficientSource::Fitted, "{}", TEMPCO_NAMES[i]);
            assert!(
                (c.value - want[i]).abs() < 3.0 * c.sigma,
                "{}: {} vs {} (σ {})",
                TEMPCO_NAMES[i],
                c.value,
                want[i],
                c.sigma
            );
        }
        let (a, b) = (scalar.to_vector(), truth().to_vector());
        for i in 0..9 {
            assert!((a[i] - b[i]).abs() < 1e-2 * (1.0 + b[i].abs()), "param {i}");
        }
    }

    #[test]
    fn one_temperature_holds_every_coefficient_at_the_prior() {
        let dt = vec![0.0; 40];
        let obs = poses(&dt, 0.3, 4);
        let (t, scalar) = fit_triad_temperature(&obs, &dt, 50.0, &truth(), &prior(), 0.5).unwrap();
        for c in t.coefficients() {
            assert_eq!(c.source, CoefficientSource::Prior);
            assert_eq!(c.span_needed_c, Some(f64::INFINITY));
        }
        assert_eq!(t.ks(), Vector3::repeat(-0.003));
        assert_eq!(scalar, truth());
    }

    #[test]
    fn a_narrow_span_fits_what_it_can_and_says_what_span_the_rest_needs() {
        // 1 °C of spread, noisy poses: the uniform sensitivity change is seen, the bias drift is not.
        let dt: Vec<f64> = (0..40).map(|i| f64::from(i % 3) * 0.5 - 0.5).collect();
        let obs = poses(&dt, 3.0, 5);
        let (t, _) = fit_triad_temperature(&obs, &dt, 50.0, &truth(), &prior(), 0.5).unwrap();
        let held: Vec<_> = t
            .coefficients()
            .into_iter()
            .filter(|c| c.source == CoefficientSource::Prior)
            .collect();
        assert!(!held.is_empty());
        for c in held {
            let span = c.span_needed_c.unwrap();
            assert!(span.is_finite() && span > 1.0, "span needed {span}");
            assert!(c.predicted_sigma > 0.5 * c.sigma);
        }
    }

    #[test]
    fn typed_errors() {
        let obs = poses(&[0.0; 12], 0.3, 6);
        assert_eq!(
            fit_triad_temperature(&obs, &[0.0; 11], 50.0, &truth(), &prior(), 0.5),
            Err(TemperatureError::Mismatch {
                observations: 12,
                temperatures: 11
            })
        );
        let mut dt = [0.0; 12];
        dt[3] = f64::NAN;
        assert_eq!(
            fit_triad_temperature(&obs, &dt, 50.0, &truth(), &prior(), 0.5),
            Err(TemperatureError::NotFinite { index: 3 })
        );
    }

    #[test]
    fn the_corrector_at_a_temperature_inverts_the_model() {
        let model = TemperatureModel {
            reference_c: 20.0,
            range_c: (0.0, 40.0),
            accel: PriorCounts {
                value: [1e-4, -2e-4, 0.0, 3.0, -2.0, 1.0],
                sigma: [1.0; 6],
            }
            .model(),
            mag: PriorCounts {
                value: [KS[0], KS[1], KS[2], KB[0], KB[1], KB[2]],
                sigma: [1.0; 6],
            }
            .model(),
        };
        let p = truth();
        let base = Corrector {
            accel_matrix: p.correction().unwrap(),
            accel_bias: p.bias,
            mag_matrix: p.correction().unwrap(),
            mag_bias: p.bias,
        };
        let u = Vector3::new(20.0, -30.0, 33.0);
        let y0 = p.sensitivity() * u + p.bias;
        let dt = 35.0;
        let y = Vector3::from_fn(|i, _| y0[i] * (1.0 + KS[i] * dt) + KB[i] * dt);
        let c = model.corrector_at(&base, 20.0 + dt).unwrap();
        assert!((c.mag(&y) - u).norm() < 1e-9);
        assert!(model.is_extrapolated(55.0) && !model.is_extrapolated(40.0));
    }

    /// docs/protocol.md 5.6: no solution once `1 + k_s·ΔT` ≤ 0.5 on an axis of either triad, as on the module.
    #[test]
    fn no_corrector_once_a_denominator_reaches_one_half() {
        let triad = |ks_z: f64| {
            PriorCounts {
                value: [0.0, 0.0, ks_z, 0.0, 0.0, 0.0],
                sigma: [1.0; 6],
            }
            .model()
        };
        let model = |accel_ks_z: f64, mag_ks_z: f64| TemperatureModel {
            reference_c: 25.0,
            range_c: (0.0, 50.0),
            accel: triad(accel_ks_z),
            mag: triad(mag_ks_z),
        };
        let base = Corrector {
            accel_matrix: Matrix3::identity(),
            accel_bias: Vector3::zeros(),
            mag_matrix: Matrix3::identity(),
            mag_bias: Vector3::zeros(),
        };
        // k_s = −0.02 /°C: d = 0.5 at 50 °C.
        assert!(model(0.0, -0.02).corrector_at(&base, 49.99).is_some());
        assert!(model(0.0, -0.02).corrector_at(&base, 50.01).is_none());
        assert!(model(-0.02, 0.0).corrector_at(&base, 50.01).is_none());
        // d = 0.3 (once accepted by a looser guard) and d < 0 are refused too.
        assert!(model(0.0, -0.02).corrector_at(&base, 60.0).is_none());
        assert!(model(0.0, -0.02).corrector_at(&base, 100.0).is_none());
        assert!(model(0.0, -0.02)
            .compensate(&Pose {
                t_start_s: 0.0,
                t_end_s: 1.0,
                samples: 10,
                accel: Vector3::new(0.0, 0.0, -9.8),
                accel_sigma: Vector3::repeat(0.01),
                mag: Vector3::new(20.0, 0.0, 40.0),
                mag_sigma: Vector3::repeat(0.1),
                bridge_offset: None,
                temperature_c: Some(60.0),
            })
            .is_none());
        // The one correction at a temperature says the same, and so does the health check built on it: no
        // fallback to the calibration at its reference temperature.
        let m = model(0.0, -0.02);
        assert_eq!(corrector_at_temperature(&base, Some(&m), Some(50.01)), None);
        let inside = corrector_at_temperature(&base, Some(&m), Some(49.0));
        assert_eq!(inside.map(|at| at.extrapolated), Some(Some(false)));
        // Without a temperature (TEMPERATURE_INVALID: ΔT = 0) or a model: the calibration as it is.
        for at in [
            corrector_at_temperature(&base, Some(&m), None),
            corrector_at_temperature(&base, None, Some(60.0)),
        ] {
            assert_eq!(
                at,
                Some(AtTemperature {
                    corrector: base,
                    extrapolated: None
                })
            );
        }
        let pose = |temperature_c| Pose {
            t_start_s: 0.0,
            t_end_s: 1.0,
            samples: 10,
            accel: Vector3::new(0.0, 0.0, -9.8),
            accel_sigma: Vector3::repeat(0.01),
            mag: Vector3::new(20.0, 0.0, 40.0),
            mag_sigma: Vector3::repeat(0.1),
            bridge_offset: None,
            temperature_c: Some(temperature_c),
        };
        let q = 20f64.hypot(40.0);
        assert!(health_at(&base, Some(&m), &pose(49.0), q, 63.4).is_some());
        assert_eq!(health_at(&base, Some(&m), &pose(60.0), q, 63.4), None);
    }

    fn hand_held(
        module: &TruthModule,
        settings: MotionSettings,
        poses: usize,
        seed: u64,
    ) -> Vec<Pose> {
        let mut det = crate::pose::PoseDetector::new(crate::pose::DetectorSettings::default());
        for s in SampleStream::new(
            module.clone(),
            &MotionScript::HandHeld { poses },
            settings,
            seed,
        ) {
            det.push(crate::evaluate::to_sample(&s));
        }
        det.finish();
        det.poses().to_vec()
    }

    /// A healthy module calibrated at 25 °C (prior only) and then swung from −5 °C to 55 °C: judged without the
    /// temperature its |field| leaves the service's 3 % limit; judged by [`health_at`] it stays within it, and
    /// its dip within the 2° limit.
    #[test]
    fn no_false_alarm_across_a_60_degree_swing() {
        let module = TruthModule::random(3);
        let env = module.environment;
        let settings = CalibrationSettings {
            gravity_mps2: env.gravity_mps2,
            field: FieldReference::Absolute {
                field_ut: env.field_ut,
            },
            ..CalibrationSettings::default()
        };
        let poses = hand_held(&module, MotionSettings::default(), 40, 1);
        let (cal, _) =
            calibrate_with_temperature(&poses, &settings, &TemperatureSettings::default()).unwrap();
        let model = cal.temperature.unwrap();
        assert!(!model.any_fitted());
        let base = cal.corrector().unwrap();
        let swing = MotionSettings {
            temperature_script: Some(TemperatureScript::Heater {
                start_c: -5.0,
                end_c: 55.0,
                rate_c_per_s: 0.5,
            }),
            ..MotionSettings::default()
        };
        let (mut worst_plain, mut worst_field, mut worst_dip) = (0.0f64, 0.0f64, 0.0f64);
        let judged = hand_held(&module, swing, 40, 2);
        assert!(judged.iter().any(|p| p.temperature_c.unwrap() < 0.0));
        assert!(judged.iter().any(|p| p.temperature_c.unwrap() > 50.0));
        for p in &judged {
            let h = health_at(&base, Some(&model), p, env.field_ut, cal.alignment.dip_deg).unwrap();
            let plain = health_at(&base, None, p, env.field_ut, cal.alignment.dip_deg).unwrap();
            worst_plain = worst_plain.max(plain.field_residual_pct.abs());
            worst_field = worst_field.max(h.field_residual_pct.abs() - h.field_tolerance_pct);
            worst_dip = worst_dip.max(h.dip_deviation_deg.abs());
            // The expectation explains the uncompensated reading.
            assert!(
                (plain.field_residual_pct
                    - 100.0 * (h.expected_uncompensated_field - env.field_ut) / env.field_ut)
                    .abs()
                    < 1.0 + h.field_residual_pct.abs()
            );
        }
        assert!(worst_plain > 3.0, "uncompensated worst {worst_plain} %");
        assert!(worst_field < 3.0, "compensated worst {worst_field} %");
        assert!(worst_dip < 2.0, "dip worst {worst_dip}°");
    }

    /// Disturbed poses in a warming recording are still rejected (the first pass widens the noise by the prior's
    /// uncertainty only), and the coefficients are still fitted from the clean ones.
    #[test]
    fn magnets_near_warming_poses_are_rejected() {
        let module = TruthModule::random(22);
        let env = module.environment;
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut stations = MotionScript::HandHeld { poses: 60 }.stations(&mut rng);
        for i in [5, 23, 41] {
            stations[i].disturbance_ut = [6.0, -4.0, 3.0];
        }
        let settings = MotionSettings {
            temperature_script: Some(TemperatureScript::Heater {
                start_c: 0.0,
                end_c: 40.0,
                rate_c_per_s: 0.15,
            }),
            rate_hz: 50.0,
            ..MotionSettings::default()
        };
        let mut det = crate::pose::PoseDetector::new(crate::pose::DetectorSettings::default());
        for s in SampleStream::from_stations_seeded(module.clone(), stations, settings, 6) {
            det.push(crate::evaluate::to_sample(&s));
        }
        det.finish();
        let poses = det.poses().to_vec();
        assert_eq!(poses.len(), 60);
        let cal_settings = CalibrationSettings {
            gravity_mps2: env.gravity_mps2,
            field: FieldReference::Absolute {
                field_ut: env.field_ut,
            },
            ..CalibrationSettings::default()
        };
        let (cal, inconsistent) =
            calibrate_with_temperature(&poses, &cal_settings, &TemperatureSettings::default())
                .unwrap();
        let rejected: Vec<usize> = cal.rejected.iter().map(|r| r.pose_index).collect();
        assert_eq!(rejected, [5, 23, 41]);
        assert!(inconsistent.is_none(), "{inconsistent:?}");
        let t = cal.temperature.unwrap();
        assert!(t
            .mag
            .scale_per_c
            .iter()
            .all(|c| c.source == CoefficientSource::Fitted));
    }

    /// The whole calibration: a module with temperature coefficients, hand-held over a heater's 0-40 °C.
    #[test]
    fn calibrate_with_temperature_recovers_the_truth_models_coefficients() {
        let module = TruthModule::random(21);
        let settings = MotionSettings {
            temperature_script: Some(TemperatureScript::Heater {
                start_c: 0.0,
                end_c: 40.0,
                rate_c_per_s: 0.15,
            }),
            rate_hz: 50.0,
            ..MotionSettings::default()
        };
        let mut det = crate::pose::PoseDetector::new(crate::pose::DetectorSettings::default());
        for s in SampleStream::new(
            module.clone(),
            &MotionScript::HandHeld { poses: 60 },
            settings,
            8,
        ) {
            det.push(crate::evaluate::to_sample(&s));
        }
        det.finish();
        let poses = det.poses().to_vec();
        let cal_settings = CalibrationSettings {
            gravity_mps2: module.environment.gravity_mps2,
            field: FieldReference::Absolute {
                field_ut: module.environment.field_ut,
            },
            ..CalibrationSettings::default()
        };
        let (cal, _) =
            calibrate_with_temperature(&poses, &cal_settings, &TemperatureSettings::default())
                .unwrap();
        let t = cal.temperature.unwrap();
        assert!(t.range_c.1 - t.range_c.0 > 30.0, "{:?}", t.range_c);
        // The truth model's coefficients are about 25 °C and its sensitivity drift leaves the bias alone; the
        // calibration's are about T₀ with the bias following the sensitivity: the same model, re-expressed.
        let shift = t.reference_c - crate::truth::TRUTH_REFERENCE_TEMPERATURE_C;
        for i in 0..3 {
            let c = t.mag.scale_per_c[i];
            assert_eq!(c.source, CoefficientSource::Fitted);
            let k = module.mag_tempco.scale_per_c[i];
            let want = k / (1.0 + k * shift);
            assert!(
                (c.value - want).abs() < 4.0 * c.sigma + 2e-5,
                "mag k_s {i}: {} vs {want} (σ {})",
                c.value,
                c.sigma
            );
            let c = t.accel.bias_counts_per_c[i];
            assert_eq!(c.source, CoefficientSource::Fitted);
            let (k, kb) = (
                module.accel_tempco.scale_per_c[i],
                module.accel_tempco.bias_counts_per_c[i],
            );
            let bias_at_reference = module.accel.scalar.bias[i] + kb * shift;
            let want = kb - k / (1.0 + k * shift) * bias_at_reference;
            assert!(
                (c.value - want).abs() < 4.0 * c.sigma + 0.05,
                "accel k_b {i}: {} vs {want} (σ {})",
                c.value,
                c.sigma
            );
        }
    }
}
