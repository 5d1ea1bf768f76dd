//! Re-estimation of the temperature coefficients from static poses seen later, at other temperatures, with the
//! rest of the calibration held (issue 14 §3: what the service learns over days).
//!
//! A calibration made in one session spans the temperatures of that session, so most of its coefficients are
//! held at the prior ([`crate::temperature`]). A vehicle's compass later sees static poses at many temperatures,
//! but often only at a few attitudes (a car stops level, at any heading): the 9 scalar parameters per triad of
//! eq. 7 are not determined by such poses, so they are held at the calibration in force (its corrector at
//! `T₀`), and only the 12 coefficients are estimated, each only where the poses determine it.
//!
//! **Model** (eq. 5 with drifting sensitivity and bias, as in [`crate::temperature`]): per triad, with
//! `ΔT = T − T₀`, `zⱼ = (yⱼ − k_b,ⱼ·ΔT)/(1 + k_s,ⱼ·ΔT)` and `u = C·(z − b)` (`C`, `b`: the calibration in
//! force, installation included for the magnetometer).
//!
//! **Residuals**, three per pose `i`, each over its 1σ (the pose's noise through `C`, with a floor for what the
//! calibration in force itself leaves):
//!
//! ```text
//! r_a = (|aᵢ| − g)/σ_a        (eq. 7 for the accelerometer)
//! r_m = (|mᵢ| − F)/σ_m        (eq. 7 for the magnetometer)
//! r_δ = (δᵢ − δ₀)/σ_δ,        sin δ = −(a·m)/(|a||m|)   (the dip is fixed by the place, eq. 9's constraint)
//! ```
//!
//! The dip residual is what makes the accelerometer's x/y bias drift visible on level poses: a bias drift tilts
//! the computed vertical, which changes the dip by `δθ·cos(ψ − ψ₀)` over the headings, whereas |a| changes only
//! at second order. Derivatives, by the chain rule through `z`:
//!
//! ```text
//! ∂zⱼ/∂k_s,ⱼ = −zⱼ·ΔT/(1 + k_s,ⱼΔT),   ∂zⱼ/∂k_b,ⱼ = −ΔT/(1 + k_s,ⱼΔT),   ∂u = C·eⱼ·∂zⱼ
//! ∂|u| = û·∂u,   ∂(sin δ)/∂a = −(m̂ − (â·m̂)â)/|a|,   ∂(sin δ)/∂m = −(â − (â·m̂)m̂)/|m|,   ∂δ = ∂(sin δ)/cos δ
//! ```
//!
//! **Which coefficients** — as in the calibration: a coefficient held at the prior is estimated when its
//! predicted 1σ from these poses is at most [`RefineSettings::determined_ratio`] × the prior's 1σ, one already
//! fitted when it is at most [`REFIT_RATIO`] × its fitted 1σ; the worst is held until every remaining one
//! passes, and again after the fit with the 1σ scaled by the scatter. On level
//! yaw-only poses that leaves the accelerometer's x/y bias drift, the magnetometer's x/y sensitivity and bias
//! drift and the magnetometer's z terms where the dip separates them; each z axis's scale and bias drift enter
//! only as one combination, so at most one of them is estimated (vehicle-notes: what yaw-only data can see).
//!
//! **The place** — `F` and `δ₀` are the calibration's, but a vehicle travels: two constant terms, the field's
//! relative offset `ε` (`F·(1 + ε)`) and the dip's offset `Δδ`, are fitted with the coefficients (no prior), so
//! that only what changes with temperature reaches the coefficients, not a constant difference times the mean
//! `ΔT` of the poses. The price: the coefficients come from the poses' spread of temperature, not from their
//! distance to `T₀`.
//!
//! **Outliers** — poses whose χ² (3 residuals) exceeds [`RefineSettings::reject_chi2`] times the robust scale
//! of all poses' χ² are left out and the fit repeated, at most [`MAX_REFINE_ROUNDS`] times; poses where the
//! model in force has no solution are left out too.

use levenberg_marquardt::{LeastSquaresProblem, LevenbergMarquardt};
use nalgebra::{DMatrix, DVector, Dyn, Vector3};
use thiserror::Error;

use crate::calibrate::{Corrector, Triad};
use crate::pose::Pose;
use crate::scalar::{invert_information, FitError, SolverFailure};
use crate::temperature::{
    Coefficient, CoefficientSource, TemperatureModel, TriadTemperature,
    MIN_TEMPERATURE_DENOMINATOR, TEMPCO_COUNT, TEMPCO_NAMES,
};

/// Parameters of the re-estimation: the accelerometer's six coefficients, then the magnetometer's.
pub const REFINE_PARAM_COUNT: usize = 2 * TEMPCO_COUNT;

/// Fewest poses a re-estimation is tried with.
pub const MIN_REFINE_POSES: usize = 8;

/// A coefficient the calibration in force already fitted is re-estimated when the poses give it at most this
/// fraction of its 1σ in force (the poses kept include those it may have been fitted from, so the new estimate
/// replaces the old one rather than adding to it; a prior needs [`RefineSettings::determined_ratio`]).
pub const REFIT_RATIO: f64 = 0.8;

/// The place terms fitted with the coefficients: the field's relative offset `ε` and the dip's offset `Δδ`.
pub const NUISANCE_COUNT: usize = 2;

/// Rounds of "leave out the outliers, fit again" after the first fit.
pub const MAX_REFINE_ROUNDS: usize = 3;

/// The place the poses were taken at, in the units of the calibration in force.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlaceReference {
    /// `g`, m/s².
    pub gravity_mps2: f64,
    /// `F` in the magnetometer's corrected unit (µT for an absolute calibration).
    pub field: f64,
    /// `δ₀`, the calibration's dip, degrees.
    pub dip_deg: f64,
}

/// Tuning of the re-estimation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefineSettings {
    /// A coefficient is estimated when its predicted 1σ is at most this fraction of its 1σ in force.
    pub determined_ratio: f64,
    /// 1σ floor of `|a| − g`, m/s²: what the calibration in force leaves (0.2 mg).
    pub accel_floor_mps2: f64,
    /// 1σ floor of `|m| − F` as a fraction of `F` (0.1 %).
    pub field_floor_fraction: f64,
    /// 1σ floor of the dip, degrees.
    pub dip_floor_deg: f64,
    /// A pose is an outlier when its χ² over its 3 residuals exceeds this times the robust scale (χ²₃ at
    /// 99.9 % is 16.27).
    pub reject_chi2: f64,
}

impl Default for RefineSettings {
    fn default() -> Self {
        Self {
            determined_ratio: 0.5,
            accel_floor_mps2: 0.2e-3 * crate::geo::STANDARD_GRAVITY_MPS2,
            field_floor_fraction: 1e-3,
            dip_floor_deg: 0.02,
            reject_chi2: 16.27,
        }
    }
}

/// What the re-estimation found.
#[derive(Debug, Clone, PartialEq)]
pub struct Refinement {
    /// The model in force with the determined coefficients re-estimated (the others as they were); its range
    /// covers the calibration's and the poses used.
    pub model: TemperatureModel,
    /// Indices (into the poses given) of the poses left out as outliers.
    pub rejected: Vec<usize>,
    /// Indices of the poses left out because the model in force has no solution at their temperature.
    pub unsolvable: Vec<usize>,
    /// How far this place's field is from the calibration's, % of `F` (fitted, so that a constant difference,
    /// e.g. after the vehicle travelled, is not taken for a temperature effect).
    pub field_offset_pct: f64,
    /// Likewise for the dip, degrees.
    pub dip_offset_deg: f64,
    /// Poses used.
    pub poses_used: usize,
    /// χ²/dof of the final fit.
    pub chi2_reduced: f64,
    /// The coefficients re-estimated: triad and index into [`TEMPCO_NAMES`].
    pub estimated: Vec<(Triad, usize)>,
    /// The lowest and highest temperature of the poses used, °C.
    pub poses_range_c: (f64, f64),
}

impl Refinement {
    /// `"magnetometer scale_x"`-style names of the re-estimated coefficients.
    pub fn estimated_names(&self) -> Vec<String> {
        self.estimated
            .iter()
            .map(|(t, k)| format!("{t} {}", TEMPCO_NAMES[*k]))
            .collect()
    }
}

/// Why no re-estimation could be made.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum RefineError {
    /// Too few poses.
    #[error("{have} poses, at least {need} are needed")]
    TooFewPoses {
        /// Poses given (usable).
        have: usize,
        /// Poses needed.
        need: usize,
    },
    /// A pose has no temperature, or one that is not finite.
    #[error("pose {index} has no finite temperature")]
    NoTemperature {
        /// The pose.
        index: usize,
    },
    /// The poses determine no coefficient better than the calibration in force already knows it.
    #[error(
        "the poses (temperatures {lo_c:.1} to {hi_c:.1} °C) determine no temperature coefficient better than \
         the calibration in force knows it: poses over a wider span of temperature (and of attitude) are needed"
    )]
    NotDetermined {
        /// Lowest temperature of the poses, °C.
        lo_c: f64,
        /// Highest, °C.
        hi_c: f64,
    },
    /// The solver failed.
    #[error("the re-estimation of the temperature coefficients failed: {source}")]
    Fit {
        /// Why.
        #[source]
        source: FitError,
    },
}

/// One pose moved through the calibration in force at coefficients `c` (12, [`REFINE_PARAM_COUNT`]).
struct Corrected {
    a: Vector3<f64>,
    m: Vector3<f64>,
    za: Vector3<f64>,
    da: Vector3<f64>,
    zm: Vector3<f64>,
    dm: Vector3<f64>,
}

fn correct(
    base: &Corrector,
    c: &[f64; REFINE_PARAM_COUNT],
    pose: &Pose,
    dt: f64,
) -> Option<Corrected> {
    let triad = |y: &Vector3<f64>, off: usize| {
        let d = Vector3::from_fn(|j, _| 1.0 + c[off + j] * dt);
        if d.iter().any(|v| *v <= MIN_TEMPERATURE_DENOMINATOR) {
            return None;
        }
        let kb = Vector3::from_fn(|j, _| c[off + 3 + j]);
        Some(((y - kb * dt).component_div(&d), d))
    };
    let (za, da) = triad(&pose.accel, 0)?;
    let (zm, dm) = triad(&pose.mag, TEMPCO_COUNT)?;
    let a = base.accel_matrix * (za - base.accel_bias);
    let m = base.mag_matrix * (zm - base.mag_bias);
    (a.norm() > 0.0 && m.norm() > 0.0 && a.iter().chain(m.iter()).all(|v| v.is_finite())).then_some(
        Corrected {
            a,
            m,
            za,
            da,
            zm,
            dm,
        },
    )
}

/// `sin δ = −â·m̂` and its gradients with respect to `a` and `m`.
fn sin_dip(a: &Vector3<f64>, m: &Vector3<f64>) -> (f64, Vector3<f64>, Vector3<f64>) {
    let (na, nm) = (a.norm(), m.norm());
    let (ah, mh) = (a / na, m / nm);
    let c = ah.dot(&mh);
    (-c, -(mh - ah * c) / na, -(ah - mh * c) / nm)
}

/// The least-squares problem (module docs) over the free coefficients.
struct RefineProblem<'a> {
    base: Corrector,
    poses: Vec<&'a Pose>,
    dt: Vec<f64>,
    place: PlaceReference,
    /// 1/σ of the three residuals per pose, fixed at the start.
    weights: Vec<[f64; 3]>,
    coefficients: [f64; REFINE_PARAM_COUNT],
    free: Vec<usize>,
    x: DVector<f64>,
}

impl<'a> RefineProblem<'a> {
    fn new(
        base: Corrector,
        poses: Vec<&'a Pose>,
        dt: Vec<f64>,
        place: PlaceReference,
        settings: &RefineSettings,
        coefficients: [f64; REFINE_PARAM_COUNT],
        free: &[usize],
    ) -> Option<Self> {
        let mut weights = Vec::with_capacity(poses.len());
        for (p, &t) in poses.iter().zip(&dt) {
            let k = correct(&base, &coefficients, p, t)?;
            let (ah, mh) = (k.a.normalize(), k.m.normalize());
            let (s, ga, gm) = sin_dip(&k.a, &k.m);
            let cos_dip = (1.0 - s * s).max(1e-12).sqrt();
            let (mut va, mut vm, mut vd) = (0.0, 0.0, 0.0);
            for j in 0..3 {
                let ca = base.accel_matrix.column(j) * (p.accel_sigma[j] / k.da[j]);
                let cm = base.mag_matrix.column(j) * (p.mag_sigma[j] / k.dm[j]);
                va += ah.dot(&ca).powi(2);
                vm += mh.dot(&cm).powi(2);
                vd += (ga.dot(&ca) / cos_dip).powi(2) + (gm.dot(&cm) / cos_dip).powi(2);
            }
            let w = |v: f64, floor: f64| 1.0 / (v + floor * floor).sqrt();
            weights.push([
                w(va, settings.accel_floor_mps2),
                w(vm, settings.field_floor_fraction * place.field),
                w(vd, settings.dip_floor_deg.to_radians()),
            ]);
        }
        // The free coefficients, then the two place terms (ε, Δδ), which start at 0.
        let x = DVector::from_iterator(
            free.len() + NUISANCE_COUNT,
            free.iter()
                .map(|&c| coefficients[c])
                .chain(std::iter::repeat_n(0.0, NUISANCE_COUNT)),
        );
        Some(Self {
            base,
            poses,
            dt,
            place,
            weights,
            coefficients,
            free: free.to_vec(),
            x,
        })
    }

    fn coefficients_now(&self) -> [f64; REFINE_PARAM_COUNT] {
        let mut c = self.coefficients;
        for (k, &i) in self.free.iter().enumerate() {
            c[i] = self.x[k];
        }
        c
    }

    /// `(ε, Δδ)`: the field's relative offset and the dip's offset (rad) of this place from the calibration's.
    fn nuisance(&self) -> (f64, f64) {
        let n = self.free.len();
        (self.x[n], self.x[n + 1])
    }

    /// The Jacobian's columns of `(ε, Δδ)`.
    fn nuisance_columns(&self) -> DMatrix<f64> {
        let mut j = DMatrix::zeros(3 * self.poses.len(), NUISANCE_COUNT);
        for (i, w) in self.weights.iter().enumerate() {
            j[(3 * i + 1, 0)] = -w[1] * self.place.field;
            j[(3 * i + 2, 1)] = -w[2];
        }
        j
    }

    fn rows(&self) -> Option<Vec<Corrected>> {
        let c = self.coefficients_now();
        self.poses
            .iter()
            .zip(&self.dt)
            .map(|(p, &t)| correct(&self.base, &c, p, t))
            .collect()
    }

    /// The Jacobian over the columns `cols` (indices into the 12).
    fn jacobian_of(&self, cols: &[usize]) -> Option<DMatrix<f64>> {
        let rows = self.rows()?;
        let mut j = DMatrix::zeros(3 * rows.len(), cols.len());
        for (i, k) in rows.iter().enumerate() {
            let (ah, mh) = (k.a.normalize(), k.m.normalize());
            let (s, ga, gm) = sin_dip(&k.a, &k.m);
            let cos_dip = (1.0 - s * s).max(1e-12).sqrt();
            let dt = self.dt[i];
            let w = self.weights[i];
            for (col, &c) in cols.iter().enumerate() {
                let mag = c >= TEMPCO_COUNT;
                let local = c % TEMPCO_COUNT;
                let axis = local % 3;
                let (z, d, matrix) = if mag {
                    (k.zm, k.dm, self.base.mag_matrix)
                } else {
                    (k.za, k.da, self.base.accel_matrix)
                };
                let dz = if local < 3 {
                    -z[axis] * dt / d[axis]
                } else {
                    -dt / d[axis]
                };
                let du: Vector3<f64> = matrix.column(axis) * dz;
                if mag {
                    j[(3 * i + 1, col)] = w[1] * mh.dot(&du);
                    j[(3 * i + 2, col)] = w[2] * gm.dot(&du) / cos_dip;
                } else {
                    j[(3 * i, col)] = w[0] * ah.dot(&du);
                    j[(3 * i + 2, col)] = w[2] * ga.dot(&du) / cos_dip;
                }
            }
        }
        Some(j)
    }

    /// χ² of each pose (its three weighted residuals).
    fn pose_chi2(&self) -> Option<Vec<f64>> {
        let r = self.residuals()?;
        Some(
            (0..self.poses.len())
                .map(|i| (0..3).map(|k| r[3 * i + k].powi(2)).sum())
                .collect(),
        )
    }
}

impl LeastSquaresProblem<f64, Dyn, Dyn> for RefineProblem<'_> {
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
        let rows = self.rows()?;
        let (eps, d_dip) = self.nuisance();
        let dip0 = self.place.dip_deg.to_radians() + d_dip;
        let field = self.place.field * (1.0 + eps);
        let mut r = DVector::zeros(3 * rows.len());
        for (i, k) in rows.iter().enumerate() {
            let w = self.weights[i];
            let (s, _, _) = sin_dip(&k.a, &k.m);
            r[3 * i] = w[0] * (k.a.norm() - self.place.gravity_mps2);
            r[3 * i + 1] = w[1] * (k.m.norm() - field);
            r[3 * i + 2] = w[2] * (s.clamp(-1.0, 1.0).asin() - dip0);
        }
        Some(r)
    }

    fn jacobian(&self) -> Option<DMatrix<f64>> {
        let c = self.jacobian_of(&self.free)?;
        let n = self.nuisance_columns();
        let mut j = DMatrix::zeros(c.nrows(), c.ncols() + n.ncols());
        j.columns_mut(0, c.ncols()).copy_from(&c);
        j.columns_mut(c.ncols(), n.ncols()).copy_from(&n);
        Some(j)
    }
}

/// The 12 coefficients of a model, and their 1σ, in the order of [`REFINE_PARAM_COUNT`].
fn flatten(model: &TemperatureModel) -> [Coefficient; REFINE_PARAM_COUNT] {
    let (a, m) = (model.accel.coefficients(), model.mag.coefficients());
    std::array::from_fn(|i| {
        if i < TEMPCO_COUNT {
            a[i]
        } else {
            m[i - TEMPCO_COUNT]
        }
    })
}

/// The predicted 1σ of the coefficients `free` from the poses' Jacobian `j_all` (all 12 columns), with the
/// held coefficients' own uncertainty (their 1σ in force) taken into account rather than taken as exact: a
/// coefficient that the poses see only in combination with a held one (a z axis's scale and bias drift on
/// level stops) is then not determined by holding the other. `None` when singular.
fn predicted(
    j_all: &DMatrix<f64>,
    nuisance: &DMatrix<f64>,
    free: &[usize],
    in_force: &[Coefficient; REFINE_PARAM_COUNT],
) -> Option<Vec<f64>> {
    let held: Vec<usize> = (0..REFINE_PARAM_COUNT)
        .filter(|c| !free.contains(c) && in_force[*c].sigma.is_finite() && in_force[*c].sigma > 0.0)
        .collect();
    // Columns: the free coefficients, the place terms (no prior: the place may have changed), the held
    // coefficients; the prior on each held one as one more row of the Jacobian: (θ − θ₀)/σ₀.
    let n = j_all.nrows();
    let (nf, nn) = (free.len(), nuisance.ncols());
    let j = DMatrix::from_fn(n + held.len(), nf + nn + held.len(), |r, c| {
        if r < n {
            if c < nf {
                j_all[(r, free[c])]
            } else if c < nf + nn {
                nuisance[(r, c - nf)]
            } else {
                j_all[(r, held[c - nf - nn])]
            }
        } else if c == nf + nn + (r - n) {
            1.0 / in_force[held[r - n]].sigma
        } else {
            0.0
        }
    });
    let (inv, _) = invert_information(&j).ok()?;
    Some(
        (0..free.len())
            .map(|k| inv[(k, k)].max(0.0).sqrt())
            .collect(),
    )
}

/// The largest predicted 1σ, as a fraction of the 1σ in force, at which `c` is re-estimated.
fn ratio_for(c: &Coefficient, determined_ratio: f64) -> f64 {
    match c.source {
        CoefficientSource::Prior => determined_ratio,
        CoefficientSource::Fitted => REFIT_RATIO,
    }
}

/// Chooses the coefficients to estimate: all whose predicted 1σ is at most [`ratio_for`] × their 1σ in force,
/// holding the worst (or, when singular, the least informed) until the rest pass.
fn choose_free(
    j_all: &DMatrix<f64>,
    nuisance: &DMatrix<f64>,
    in_force: &[Coefficient; REFINE_PARAM_COUNT],
    ratio: f64,
) -> (Vec<usize>, [f64; REFINE_PARAM_COUNT]) {
    let mut sigma_pred = [f64::INFINITY; REFINE_PARAM_COUNT];
    let mut free: Vec<usize> = (0..REFINE_PARAM_COUNT)
        .filter(|&c| in_force[c].sigma > 0.0 && in_force[c].sigma.is_finite())
        .collect();
    while !free.is_empty() {
        let worst = match predicted(j_all, nuisance, &free, in_force) {
            Some(sig) => {
                for (k, &c) in free.iter().enumerate() {
                    sigma_pred[c] = sig[k];
                }
                let (k, r) = sig
                    .iter()
                    .enumerate()
                    .map(|(k, s)| {
                        let c = &in_force[free[k]];
                        (k, s / c.sigma / ratio_for(c, ratio))
                    })
                    .fold((0, f64::NEG_INFINITY), |a, b| if b.1 > a.1 { b } else { a });
                if r <= 1.0 {
                    break;
                }
                k
            }
            None => {
                (0..free.len())
                    .map(|k| {
                        let col = j_all.column(free[k]);
                        (k, col.norm_squared() * in_force[free[k]].sigma.powi(2))
                    })
                    .fold((0, f64::INFINITY), |a, b| if b.1 < a.1 { b } else { a })
                    .0
            }
        };
        free.remove(worst);
    }
    (free, sigma_pred)
}

/// Re-estimates the temperature coefficients of `model` (the calibration in force: corrector `base` at
/// `model.reference_c`) from `poses` at `place` (module docs). The scalar parameters, the alignment and the
/// installation stay as they are; coefficients the poses do not determine better than `model` already knows
/// them stay as they are too.
pub fn refine_temperature(
    base: &Corrector,
    model: &TemperatureModel,
    poses: &[Pose],
    place: PlaceReference,
    settings: &RefineSettings,
) -> Result<Refinement, RefineError> {
    if poses.len() < MIN_REFINE_POSES {
        return Err(RefineError::TooFewPoses {
            have: poses.len(),
            need: MIN_REFINE_POSES,
        });
    }
    let mut dt = Vec::with_capacity(poses.len());
    for (index, p) in poses.iter().enumerate() {
        match p.temperature_c {
            Some(t) if t.is_finite() => dt.push(t - model.reference_c),
            _ => return Err(RefineError::NoTemperature { index }),
        }
    }
    let in_force = flatten(model);
    let start: [f64; REFINE_PARAM_COUNT] = std::array::from_fn(|i| in_force[i].value);
    // A pose where the model in force has no solution (a denominator at or below 0.5) is left out.
    let unsolvable: Vec<usize> = (0..poses.len())
        .filter(|&i| correct(base, &start, &poses[i], dt[i]).is_none())
        .collect();
    let used: Vec<usize> = (0..poses.len())
        .filter(|i| !unsolvable.contains(i))
        .collect();
    if used.len() < MIN_REFINE_POSES {
        return Err(RefineError::TooFewPoses {
            have: used.len(),
            need: MIN_REFINE_POSES,
        });
    }
    let inputs = RefineInputs {
        base,
        poses,
        dt,
        place,
        settings,
        in_force,
        start,
    };
    let last = inputs.refine_rounds(model.reference_c, used)?;
    Ok(inputs.refinement_of(model, &unsolvable, last))
}

/// What every round of [`refine_temperature`] fits against: the poses, their `ΔT`, the model in force.
struct RefineInputs<'a> {
    base: &'a Corrector,
    poses: &'a [Pose],
    dt: Vec<f64>,
    place: PlaceReference,
    settings: &'a RefineSettings,
    in_force: [Coefficient; REFINE_PARAM_COUNT],
    start: [f64; REFINE_PARAM_COUNT],
}

/// The fit of the last round of [`RefineInputs::refine_rounds`].
struct RefineRound {
    values: [f64; REFINE_PARAM_COUNT],
    free: Vec<usize>,
    /// 1σ of each free coefficient after the fit, scaled by the scatter.
    sigma: Vec<f64>,
    chi2_reduced: f64,
    /// 1σ of every coefficient predicted before the fit (∞ where not predicted).
    sigma_pred: [f64; REFINE_PARAM_COUNT],
    used: Vec<usize>,
    /// The place terms (ε, Δδ).
    nuisance: (f64, f64),
}

fn degenerate() -> RefineError {
    RefineError::Fit {
        source: FitError::Degenerate,
    }
}

impl<'a> RefineInputs<'a> {
    /// The problem over the poses `used` with the coefficients `free` free, from the model in force.
    fn problem(&self, used: &[usize], free: &[usize]) -> Result<RefineProblem<'a>, RefineError> {
        RefineProblem::new(
            *self.base,
            used.iter().map(|&i| &self.poses[i]).collect(),
            used.iter().map(|&i| self.dt[i]).collect(),
            self.place,
            self.settings,
            self.start,
            free,
        )
        .ok_or_else(degenerate)
    }

    /// Rounds of: choose the determined coefficients, fit them, leave out the poses beyond the χ² gate; until
    /// none is left out (at most [`MAX_REFINE_ROUNDS`] rounds after the first).
    fn refine_rounds(
        &self,
        reference_c: f64,
        mut used: Vec<usize>,
    ) -> Result<RefineRound, RefineError> {
        let all: Vec<usize> = (0..REFINE_PARAM_COUNT).collect();
        let mut last = None;
        for _ in 0..=MAX_REFINE_ROUNDS {
            let probe = self.problem(&used, &all)?;
            let j_all = probe.jacobian_of(&all).ok_or_else(degenerate)?;
            let (free, sigma_pred) = choose_free(
                &j_all,
                &probe.nuisance_columns(),
                &self.in_force,
                self.settings.determined_ratio,
            );
            let Some((solved, sigma, chi2_reduced)) = self.fit_holding(&used, free)? else {
                if last.is_some() {
                    // Without this round's outliers nothing is determined any more: the previous round stands.
                    break;
                }
                let (lo_c, hi_c) = range_of(used.iter().map(|&i| self.dt[i] + reference_c));
                return Err(RefineError::NotDetermined { lo_c, hi_c });
            };
            let chi2 = solved.pose_chi2().ok_or_else(degenerate)?;
            let keep = within_gate(&used, &chi2, self.settings.reject_chi2);
            last = Some(RefineRound {
                values: solved.coefficients_now(),
                free: solved.free.clone(),
                sigma,
                chi2_reduced,
                sigma_pred,
                used: used.clone(),
                nuisance: solved.nuisance(),
            });
            if keep.len() == used.len() || keep.len() < MIN_REFINE_POSES {
                break;
            }
            used = keep;
        }
        last.ok_or_else(degenerate)
    }

    /// Fits the coefficients `free` on the poses `used`; a coefficient whose σ after the fit (scaled by the
    /// scatter) no longer passes is held and the fit repeated. The solved problem, the free coefficients' σ and
    /// χ²/dof; `None` when every coefficient ends up held.
    fn fit_holding(
        &self,
        used: &[usize],
        mut free: Vec<usize>,
    ) -> Result<Option<(RefineProblem<'a>, Vec<f64>, f64)>, RefineError> {
        let all: Vec<usize> = (0..REFINE_PARAM_COUNT).collect();
        loop {
            if free.is_empty() {
                return Ok(None);
            }
            let (solved, report) = LevenbergMarquardt::new()
                .with_patience(200)
                .minimize(self.problem(used, &free)?);
            if !report.objective_function.is_finite() {
                return Err(RefineError::Fit {
                    source: FitError::stopped(&report.termination),
                });
            }
            let r = solved.residuals().ok_or(RefineError::Fit {
                source: FitError::NoConvergence(SolverFailure::Singular),
            })?;
            let dof = r.len().saturating_sub(free.len() + NUISANCE_COUNT).max(1) as f64;
            let chi2_reduced = r.norm_squared() / dof;
            let j_all = solved.jacobian_of(&all).ok_or_else(degenerate)?;
            let sigma: Vec<f64> =
                predicted(&j_all, &solved.nuisance_columns(), &free, &self.in_force)
                    .ok_or_else(degenerate)?
                    .iter()
                    .map(|s| s * chi2_reduced.max(1.0).sqrt())
                    .collect();
            let worst = (0..free.len())
                .map(|k| {
                    let c = &self.in_force[free[k]];
                    (
                        k,
                        sigma[k] / c.sigma / ratio_for(c, self.settings.determined_ratio),
                    )
                })
                .fold((0, f64::NEG_INFINITY), |a, b| if b.1 > a.1 { b } else { a });
            if worst.1 > 1.0 {
                free.remove(worst.0);
                continue;
            }
            return Ok(Some((solved, sigma, chi2_reduced)));
        }
    }

    /// The model in force with the last round's coefficients in place, and what the round used and left out.
    fn refinement_of(
        &self,
        model: &TemperatureModel,
        unsolvable: &[usize],
        last: RefineRound,
    ) -> Refinement {
        let RefineRound {
            values,
            free,
            sigma,
            chi2_reduced,
            sigma_pred,
            used,
            nuisance: (eps, d_dip),
        } = last;
        let mut out = self.in_force;
        for (k, &c) in free.iter().enumerate() {
            out[c] = Coefficient {
                value: values[c],
                sigma: sigma[k],
                source: CoefficientSource::Fitted,
                predicted_sigma: sigma_pred[c],
                span_needed_c: None,
            };
        }
        let poses_range_c = range_of(used.iter().map(|&i| self.dt[i] + model.reference_c));
        let triad = |o: usize| TriadTemperature {
            scale_per_c: [out[o], out[o + 1], out[o + 2]],
            bias_counts_per_c: [out[o + 3], out[o + 4], out[o + 5]],
        };
        let rejected = (0..self.poses.len())
            .filter(|i| !used.contains(i) && !unsolvable.contains(i))
            .collect();
        Refinement {
            model: TemperatureModel {
                reference_c: model.reference_c,
                range_c: (
                    model.range_c.0.min(poses_range_c.0),
                    model.range_c.1.max(poses_range_c.1),
                ),
                accel: triad(0),
                mag: triad(TEMPCO_COUNT),
            },
            rejected,
            unsolvable: unsolvable.to_vec(),
            field_offset_pct: 100.0 * eps,
            dip_offset_deg: d_dip.to_degrees(),
            poses_used: used.len(),
            chi2_reduced,
            estimated: free
                .iter()
                .map(|&c| {
                    let t = if c < TEMPCO_COUNT {
                        Triad::Accelerometer
                    } else {
                        Triad::Magnetometer
                    };
                    (t, c % TEMPCO_COUNT)
                })
                .collect(),
            poses_range_c,
        }
    }
}

/// The poses of `used` whose χ² (`chi2`, one per pose of `used`) is within `reject_chi2` times the scatter's
/// scale.
fn within_gate(used: &[usize], chi2: &[f64], reject_chi2: f64) -> Vec<usize> {
    let mut sorted = chi2.to_vec();
    sorted.sort_by(f64::total_cmp);
    // The median of χ²₃ is 2.366: the scatter's scale, robust to the outliers themselves.
    let scale = (sorted[sorted.len() / 2] / 2.366).max(1.0);
    used.iter()
        .zip(chi2)
        .filter(|(_, c)| **c <= reject_chi2 * scale)
        .map(|(i, _)| *i)
        .collect()
}

fn range_of(t: impl Iterator<Item = f64>) -> (f64, f64) {
    t.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), t| {
        (lo.min(t), hi.max(t))
    })
}

#[cfg(test)]
mod tests;
