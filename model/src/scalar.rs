//! Scalar calibration of one triad (paper §2.2, eqs. 7-8): the nine parameters `S`, `T`, `b` from static
//! poses, by requiring `|u| = Q` in every pose.
//!
//! The paper minimises `L(p) = Σᵢ (|uᵢ(p)|² − Q²)²` by Newton's method from `p₀ = [1 1 1 0 0 0 0 0 0]`. Here the
//! residual of pose `i` is that same quantity divided by `2Q·σᵢ`,
//!
//! ```text
//! rᵢ(p) = (|uᵢ(p)|² − Q²) / (2·Q·σᵢ),     uᵢ(p) = (S·T)⁻¹ (yᵢ − b)        (eqs. 5, 7)
//! ```
//!
//! so that `rᵢ ≈ (|uᵢ| − Q)/σᵢ` is in units of the pose's own noise `σᵢ` (propagated from the averaged reading
//! to `|u|`): the minimiser is the paper's (weighted) and `JᵀJ` is the Fisher information of the poses.
//! Levenberg-Marquardt (the `levenberg-marquardt` crate, MINPACK's algorithm) replaces the bare Newton step,
//! and the start point comes from the data — an algebraic ellipsoid fit and its Cholesky factor, which is
//! exactly `S·T` — so raw counts work without a nominal scale.

use levenberg_marquardt::{LeastSquaresProblem, LevenbergMarquardt, TerminationReason};
use nalgebra::{DMatrix, DVector, Dyn, Matrix3, OMatrix, OVector, SMatrix, SVector, Vector3, U9};
use thiserror::Error;

use crate::triad::{ScalarParams, SCALAR_PARAM_COUNT};

/// Minimum number of poses for a 9-parameter scalar fit with at least one degree of freedom left to check it.
pub const MIN_POSES: usize = SCALAR_PARAM_COUNT + 1;

/// One static pose of one triad: the averaged reading and its noise.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    /// Mean reading over the static interval, counts.
    pub reading: Vector3<f64>,
    /// 1σ of that mean per axis, counts.
    pub sigma: Vector3<f64>,
}

/// Why a fit could not be made.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum FitError {
    /// Fewer observations than the fit needs.
    #[error("{have} poses, at least {need} are needed")]
    TooFew {
        /// Poses given.
        have: usize,
        /// Poses needed.
        need: usize,
    },
    /// An input is NaN or infinite.
    #[error("pose {index} has a reading or noise that is not a finite number")]
    NotFinite {
        /// Index of the offending observation.
        index: usize,
    },
    /// The readings do not determine an ellipsoid (coplanar or collinear poses, or no ellipsoid fits).
    #[error("the readings do not determine an ellipsoid (poses coplanar or too similar)")]
    Degenerate,
    /// The solver ended without a usable result.
    #[error("the least-squares solver did not converge: {0} (check the poses: too few distinct orientations, or disturbed readings)")]
    NoConvergence(SolverFailure),
}

/// Why the least-squares solver gave no usable result ([`FitError::NoConvergence`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum SolverFailure {
    /// The solver stopped, for this reason, at an objective that is not a finite number.
    #[error("{0}")]
    Stopped(Termination),
    /// The estimate left the valid range of eq. 3.
    #[error("the estimate left the valid range of eq. 3")]
    OutOfRange,
    /// The residuals or the Jacobian cannot be computed at the estimate.
    #[error("singular estimate: no solution at the estimate")]
    Singular,
}

/// Why `levenberg-marquardt` stopped: its [`TerminationReason`], one variant for each, mirrored here because
/// that type is not `Clone` (0.15) and [`FitError`] is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
pub enum Termination {
    /// The residuals or the Jacobian could not be computed (the model returned `None`).
    #[error("the model could not be evaluated ({0})")]
    User(&'static str),
    /// A NaN or an infinity was met.
    #[error("a value became NaN or infinite ({0})")]
    Numerical(&'static str),
    /// The residuals are exactly zero.
    #[error("the residuals are zero")]
    ResidualsZero,
    /// The residuals are (almost) orthogonal to the Jacobian's columns (`gtol`).
    #[error("the residuals are orthogonal to the Jacobian (gtol)")]
    Orthogonal,
    /// The `ftol` or `xtol` criterion was met.
    #[error("converged (ftol {ftol}, xtol {xtol})")]
    Converged {
        /// `ftol` was met.
        ftol: bool,
        /// `xtol` was met.
        xtol: bool,
    },
    /// A tolerance is so small that machine precision passed it but the tolerance itself did not.
    #[error("no improvement possible ({0}): a tolerance is below machine precision")]
    NoImprovementPossible(&'static str),
    /// The evaluation limit was reached.
    #[error("the limit of function evaluations was reached")]
    LostPatience,
    /// There are no parameters.
    #[error("there are no parameters")]
    NoParameters,
    /// There are no residuals.
    #[error("there are no residuals")]
    NoResiduals,
    /// The residuals or the Jacobian have the wrong shape.
    #[error("the residuals or the Jacobian have the wrong shape ({0})")]
    WrongDimensions(&'static str),
}

impl From<&TerminationReason> for Termination {
    fn from(reason: &TerminationReason) -> Self {
        match *reason {
            TerminationReason::User(w) => Self::User(w),
            TerminationReason::Numerical(w) => Self::Numerical(w),
            TerminationReason::ResidualsZero => Self::ResidualsZero,
            TerminationReason::Orthogonal => Self::Orthogonal,
            TerminationReason::Converged { ftol, xtol } => Self::Converged { ftol, xtol },
            TerminationReason::NoImprovementPossible(w) => Self::NoImprovementPossible(w),
            TerminationReason::LostPatience => Self::LostPatience,
            TerminationReason::NoParameters => Self::NoParameters,
            TerminationReason::NoResiduals => Self::NoResiduals,
            TerminationReason::WrongDimensions(w) => Self::WrongDimensions(w),
        }
    }
}

impl FitError {
    /// The solver stopped, for `reason`, without a usable result.
    pub(crate) fn stopped(reason: &TerminationReason) -> Self {
        Self::NoConvergence(SolverFailure::Stopped(reason.into()))
    }
}

/// The result of a scalar fit.
#[derive(Debug, Clone, PartialEq)]
pub struct ScalarFit {
    /// Estimated parameters.
    pub params: ScalarParams,
    /// Covariance of `params.to_vector()`, scaled by `max(1, χ²/dof)` so it is never optimistic.
    pub covariance: SMatrix<f64, 9, 9>,
    /// `|uᵢ| − Q` per observation in the unit of `Q`.
    pub residuals: Vec<f64>,
    /// `(|uᵢ| − Q)/σᵢ` per observation.
    pub normalized_residuals: Vec<f64>,
    /// χ² per degree of freedom of the weighted residuals.
    pub chi2_reduced: f64,
    /// Condition number of the column-scaled Jacobian.
    pub condition_number: f64,
    /// Function evaluations the solver used.
    pub evaluations: usize,
    /// `(JᵀJ)⁻¹` of the weighted residuals, not scaled by χ²: for leverages of poses in and out of the fit.
    pub information_inv: SMatrix<f64, 9, 9>,
    /// `Q` of the fit.
    pub reference: f64,
}

impl ScalarFit {
    /// 1σ of each parameter, in the order of [`ScalarParams::to_vector`].
    pub fn sigma(&self) -> [f64; SCALAR_PARAM_COUNT] {
        std::array::from_fn(|i| self.covariance[(i, i)].max(0.0).sqrt())
    }

    /// Judges any pose, in the fit or not, against this fit; `None` when the estimate is singular.
    pub fn judge(&self, obs: &Observation) -> Option<PoseResidual> {
        Judge::new(&self.params, &self.information_inv, self.reference).map(|j| j.pose(obs))
    }

    /// The shift of the estimate (order of [`ScalarParams::to_vector`]) that a disturbance of one σ of its own
    /// noise at each pose causes: `(JᵀJ)⁻¹·jᵢ`, with `jᵢ` the pose's weighted Jacobian row (Baarda's external
    /// reliability, before scaling by the disturbance's size in σ).
    pub fn influence_all(&self, obs: &[Observation]) -> Option<Vec<Influence<9>>> {
        let j = Judge::new(&self.params, &self.information_inv, self.reference)?;
        Some(
            obs.iter()
                .map(|o| {
                    let u = j.n_inv * (o.reading - j.bias);
                    let sigma = sigma_of_magnitude(&j.n_inv, &u, &o.sigma, j.q);
                    let row = jacobian_row(&j.n_inv, &j.dn, &u, 1.0 / sigma, j.q);
                    // The residual is `r = w·(…)`; a disturbance that raises it by one lowers the fit's
                    // residual sum by moving the estimate against the row's gradient.
                    Influence((-(self.information_inv * row)).into())
                })
                .collect(),
        )
    }

    /// [`ScalarFit::judge`] for many poses at once.
    pub fn judge_all(&self, obs: &[Observation]) -> Option<Vec<PoseResidual>> {
        let j = Judge::new(&self.params, &self.information_inv, self.reference)?;
        Some(obs.iter().map(|o| j.pose(o)).collect())
    }
}

/// A parameter shift per unit disturbance of one pose (see [`ScalarFit::influence_all`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Influence<const P: usize>(pub [f64; P]);

/// What judging poses against one estimate needs, computed once.
struct Judge<'a> {
    n_inv: Matrix3<f64>,
    dn: [Matrix3<f64>; 6],
    bias: Vector3<f64>,
    information_inv: &'a SMatrix<f64, 9, 9>,
    q: f64,
}

impl<'a> Judge<'a> {
    fn new(params: &ScalarParams, information_inv: &'a SMatrix<f64, 9, 9>, q: f64) -> Option<Self> {
        Some(Self {
            n_inv: params.correction()?,
            dn: sensitivity_derivatives(params)?,
            bias: params.bias,
            information_inv,
            q,
        })
    }

    fn pose(&self, obs: &Observation) -> PoseResidual {
        let u = self.n_inv * (obs.reading - self.bias);
        let sigma = sigma_of_magnitude(&self.n_inv, &u, &obs.sigma, self.q);
        let row = jacobian_row(&self.n_inv, &self.dn, &u, 1.0 / sigma, self.q);
        let leverage = (row.transpose() * self.information_inv * row)[(0, 0)];
        PoseResidual {
            residual: u.norm() - self.q,
            sigma,
            leverage: leverage.max(0.0),
        }
    }
}

/// 1σ of `|u|` from the reading's per-axis noise through `N⁻¹` onto the direction of `u`, floored at `10⁻⁶·Q`
/// so that a quantisation-limited pose (zero spread) does not take infinite weight.
pub(crate) fn sigma_of_magnitude(
    n_inv: &Matrix3<f64>,
    u: &Vector3<f64>,
    sigma: &Vector3<f64>,
    q: f64,
) -> f64 {
    let dir = u.try_normalize(1e-300).unwrap_or_else(Vector3::x);
    let g = n_inv.transpose() * dir; // ∂|u|/∂y
    let var: f64 = (0..3).map(|j| (g[j] * sigma[j]).powi(2)).sum();
    var.sqrt().max(1e-6 * q)
}

fn check_finite(obs: &[Observation]) -> Result<(), FitError> {
    match obs.iter().position(|o| {
        !(o.reading
            .iter()
            .chain(o.sigma.iter())
            .all(|v| v.is_finite()))
    }) {
        Some(index) => Err(FitError::NotFinite { index }),
        None => Ok(()),
    }
}

/// An algebraic ellipsoid fit of the readings, returned as the scalar parameters that map it onto the sphere
/// of radius `q`: the start point of the LM refinement.
///
/// Solves `xᵀAx + 2gᵀx = 1` in the least-squares sense on centred, normalised readings; the centre is the bias
/// and the Cholesky factor of `(Q²·E)⁻¹` (E the normalised ellipsoid matrix) is `S·T` (eq. 3's triangular form).
pub fn ellipsoid_init(readings: &[Vector3<f64>], q: f64) -> Result<ScalarParams, FitError> {
    let (center, e) = fit_ellipsoid(readings)?;
    let p = (e * (q * q)).try_inverse().ok_or(FitError::Degenerate)?;
    let l = p.cholesky().ok_or(FitError::Degenerate)?.l();
    params_from_sensitivity(&l, center).ok_or(FitError::Degenerate)
}

/// Splits a lower-triangular sensitivity `N = S·T` into `S` and the cosines of eq. 3.
pub(crate) fn params_from_sensitivity(
    l: &Matrix3<f64>,
    bias: Vector3<f64>,
) -> Option<ScalarParams> {
    let scale = Vector3::new(l.row(0).norm(), l.row(1).norm(), l.row(2).norm());
    let params = ScalarParams {
        scale,
        nonorthogonality_cos: Vector3::new(
            l[(1, 0)] / scale.y,
            l[(2, 0)] / scale.z,
            l[(2, 1)] / scale.z,
        ),
        bias,
    };
    params.is_valid().then_some(params)
}

/// General ellipsoid `(y − c)ᵀ E (y − c) = 1` through the readings; `(c, E)` with `E` positive definite.
pub fn fit_ellipsoid(readings: &[Vector3<f64>]) -> Result<(Vector3<f64>, Matrix3<f64>), FitError> {
    if readings.len() < SCALAR_PARAM_COUNT {
        return Err(FitError::TooFew {
            have: readings.len(),
            need: SCALAR_PARAM_COUNT,
        });
    }
    let (mean, rho, x) = normalise(readings)?;
    let d = DMatrix::from_fn(x.len(), 9, |i, j| {
        let p = x[i];
        match j {
            0 => p.x * p.x,
            1 => p.y * p.y,
            2 => p.z * p.z,
            3 => 2.0 * p.x * p.y,
            4 => 2.0 * p.x * p.z,
            5 => 2.0 * p.y * p.z,
            6 => 2.0 * p.x,
            7 => 2.0 * p.y,
            _ => 2.0 * p.z,
        }
    });
    let v = solve_least_squares(d, DVector::repeat(x.len(), 1.0))?;
    let a = Matrix3::new(v[0], v[3], v[4], v[3], v[1], v[5], v[4], v[5], v[2]);
    let g = Vector3::new(v[6], v[7], v[8]);
    let c = -(a.try_inverse().ok_or(FitError::Degenerate)? * g);
    let k = 1.0 + c.dot(&(a * c));
    if !(k.is_finite() && k > 0.0) {
        return Err(FitError::Degenerate);
    }
    let e = a / k;
    let eig = e.symmetric_eigen();
    if eig.eigenvalues.iter().any(|&l| !(l.is_finite() && l > 0.0)) {
        return Err(FitError::Degenerate);
    }
    // Back to reading units: y = mean + rho·x.
    Ok((mean + c * rho, e / (rho * rho)))
}

/// Readings centred on their mean and scaled to unit RMS radius: `(mean, radius, points)`.
type Normalised = (Vector3<f64>, f64, Vec<Vector3<f64>>);

/// Centre on the mean and scale to unit RMS radius for numerical conditioning.
fn normalise(readings: &[Vector3<f64>]) -> Result<Normalised, FitError> {
    if let Some(index) = readings
        .iter()
        .position(|r| !r.iter().all(|v| v.is_finite()))
    {
        return Err(FitError::NotFinite { index });
    }
    let n = readings.len() as f64;
    let mean = readings.iter().sum::<Vector3<f64>>() / n;
    let rho = (readings
        .iter()
        .map(|r| (r - mean).norm_squared())
        .sum::<f64>()
        / n)
        .sqrt();
    if !(rho.is_finite() && rho > 0.0) {
        return Err(FitError::Degenerate);
    }
    Ok((
        mean,
        rho,
        readings.iter().map(|r| (r - mean) / rho).collect(),
    ))
}

/// Least squares by SVD, refusing rank-deficient systems (which is what coplanar poses give).
fn solve_least_squares(a: DMatrix<f64>, b: DVector<f64>) -> Result<DVector<f64>, FitError> {
    let svd = a.svd(true, true);
    let sv = &svd.singular_values;
    let max = sv.max();
    let min = sv.min();
    if !(min > max * 1e-9) {
        return Err(FitError::Degenerate);
    }
    svd.solve(&b, 0.0).map_err(|_| FitError::Degenerate)
}

/// The scalar-calibration least-squares problem of one triad (eq. 7 with weights), for the LM solver.
#[derive(Debug, Clone)]
pub struct ScalarProblem<'a> {
    readings: &'a [Vector3<f64>],
    weights: Vec<f64>,
    q: f64,
    p: SVector<f64, 9>,
}

impl<'a> ScalarProblem<'a> {
    /// The problem for observations with reference magnitude `q`, starting at `start`. The weights are the
    /// observations' noise propagated to `|u|` through `start` (fixed during the solve).
    pub fn new(
        obs: &'a [Observation],
        readings: &'a [Vector3<f64>],
        q: f64,
        start: &ScalarParams,
    ) -> Self {
        let weights = noise_weights(obs, start, q);
        Self {
            readings,
            weights,
            q,
            p: SVector::from(start.to_vector()),
        }
    }

    fn params(&self) -> ScalarParams {
        ScalarParams::from_vector(&self.p.into())
    }

    /// `uᵢ` for the current parameters, or `None` when `S·T` is not invertible.
    fn physical(&self) -> Option<(Matrix3<f64>, Vec<Vector3<f64>>)> {
        let params = self.params();
        let n_inv = params.correction()?;
        let u = self
            .readings
            .iter()
            .map(|y| n_inv * (y - params.bias))
            .collect();
        Some((n_inv, u))
    }
}

/// `1/σ(|u|)` per observation: the reading's per-axis noise through `(S·T)⁻¹` onto the direction of `u`.
fn noise_weights(obs: &[Observation], params: &ScalarParams, q: f64) -> Vec<f64> {
    let n_inv = params.correction().unwrap_or_else(Matrix3::identity);
    obs.iter()
        .map(|o| {
            let u = n_inv * (o.reading - params.bias);
            1.0 / sigma_of_magnitude(&n_inv, &u, &o.sigma, q)
        })
        .collect()
}

impl LeastSquaresProblem<f64, Dyn, U9> for ScalarProblem<'_> {
    type ResidualStorage = nalgebra::VecStorage<f64, Dyn, nalgebra::U1>;
    type JacobianStorage = nalgebra::VecStorage<f64, Dyn, U9>;
    type ParameterStorage = nalgebra::Owned<f64, U9>;

    fn set_params(&mut self, x: &SVector<f64, 9>) {
        self.p = *x;
    }

    fn params(&self) -> SVector<f64, 9> {
        self.p
    }

    fn residuals(&self) -> Option<OVector<f64, Dyn>> {
        let (_, u) = self.physical()?;
        let q = self.q;
        Some(DVector::from_iterator(
            u.len(),
            u.iter()
                .zip(&self.weights)
                .map(|(u, w)| w * (u.norm_squared() - q * q) / (2.0 * q)),
        ))
    }

    /// `∂rᵢ/∂p = wᵢ·uᵢᵀ·(∂uᵢ/∂p)/Q` with `∂u/∂p_L = −N⁻¹(∂N/∂p_L)u` for the entries of `N = S·T` and
    /// `∂u/∂b = −N⁻¹` (see [`jacobian_row`]).
    fn jacobian(&self) -> Option<OMatrix<f64, Dyn, U9>> {
        let (n_inv, u) = self.physical()?;
        let dn = sensitivity_derivatives(&self.params())?;
        let mut j = OMatrix::<f64, Dyn, U9>::zeros(u.len());
        for (i, (ui, w)) in u.iter().zip(&self.weights).enumerate() {
            let row = jacobian_row(&n_inv, &dn, ui, *w, self.q);
            for col in 0..SCALAR_PARAM_COUNT {
                j[(i, col)] = row[col];
            }
        }
        Some(j)
    }
}

/// `∂N/∂p` for the six entries of `N = S·T` that eq. 3 parametrises (scales, then cosines); `None` outside
/// eq. 3's valid range.
pub(crate) fn sensitivity_derivatives(p: &ScalarParams) -> Option<[Matrix3<f64>; 6]> {
    let (s, c) = (p.scale, p.nonorthogonality_cos);
    let t = p.t_matrix();
    let sin_a = t[(1, 1)];
    let t33 = t[(2, 2)];
    if !(sin_a > 0.0 && t33 > 0.0) {
        return None;
    }
    let row = |r: usize, v: [f64; 3]| {
        let mut m = Matrix3::zeros();
        m[(r, 0)] = v[0];
        m[(r, 1)] = v[1];
        m[(r, 2)] = v[2];
        m
    };
    Some([
        row(0, [1.0, 0.0, 0.0]),
        row(1, [c.x, sin_a, 0.0]),
        row(2, [c.y, c.z, t33]),
        row(1, [s.y, -s.y * c.x / sin_a, 0.0]),
        row(2, [s.z, 0.0, -s.z * c.y / t33]),
        row(2, [0.0, s.z, -s.z * c.z / t33]),
    ])
}

/// One row of the weighted Jacobian of eq. 7's residual `w·(|u|² − Q²)/(2Q)` at `u = N⁻¹(y − b)`.
pub(crate) fn jacobian_row(
    n_inv: &Matrix3<f64>,
    dn: &[Matrix3<f64>; 6],
    u: &Vector3<f64>,
    w: f64,
    q: f64,
) -> SVector<f64, 9> {
    let k = w / q;
    let mut row = SVector::<f64, 9>::zeros();
    // uᵀN⁻¹(∂N)u = (N⁻ᵀu)ᵀ(∂N)u: one product with N⁻ᵀ for all six entries.
    let nu = n_inv.transpose() * u;
    for (col, dnk) in dn.iter().enumerate() {
        row[col] = -k * nu.dot(&(dnk * u));
    }
    let db = -nu * k;
    for axis in 0..3 {
        row[6 + axis] = db[axis];
    }
    row
}

/// One pose judged against a fit: its residual, in the unit of `Q` and in its own noise, and its leverage.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseResidual {
    /// `|u| − Q`, unit of `Q`.
    pub residual: f64,
    /// 1σ of `|u|` from the pose's own noise, unit of `Q`.
    pub sigma: f64,
    /// Leverage `hᵢ = jᵢᵀ(JᵀJ)⁻¹jᵢ` of the pose in the fit (its redundancy is `1 − hᵢ`).
    pub leverage: f64,
}

impl PoseResidual {
    /// The residual in units of its own standard deviation: `(|u| − Q)/(σ·√(1 − h))` for a pose that took part
    /// in the fit (the fit absorbed part of it), `(|u| − Q)/(σ·√(1 + h))` for one that did not (the fit's own
    /// uncertainty adds to it). Under no disturbance it is standard normal either way.
    pub fn studentized(&self, in_fit: bool) -> f64 {
        let v = if in_fit {
            (1.0 - self.leverage).max(1e-3)
        } else {
            1.0 + self.leverage
        };
        self.residual / (self.sigma * v.sqrt())
    }

    /// Redundancy `1 − h` of a pose in the fit: the share of a disturbance at this pose that shows in its own
    /// residual.
    pub fn redundancy(&self) -> f64 {
        (1.0 - self.leverage).max(0.0)
    }
}

/// Scalar calibration of one triad: LM refinement of eq. 7 from `start` (usually [`ellipsoid_init`]).
pub fn fit_scalar(
    obs: &[Observation],
    q: f64,
    start: &ScalarParams,
) -> Result<ScalarFit, FitError> {
    if obs.len() < MIN_POSES {
        return Err(FitError::TooFew {
            have: obs.len(),
            need: MIN_POSES,
        });
    }
    check_finite(obs)?;
    if !(start.is_valid() && q.is_finite() && q > 0.0) {
        return Err(FitError::Degenerate);
    }
    let readings: Vec<Vector3<f64>> = obs.iter().map(|o| o.reading).collect();
    let problem = ScalarProblem::new(obs, &readings, q, start);
    let (problem, report) = LevenbergMarquardt::new()
        .with_patience(200)
        .minimize(problem);
    if !report.termination.was_successful() && report.objective_function.is_nan() {
        return Err(FitError::stopped(&report.termination));
    }
    let params = problem.params();
    if !params.is_valid() {
        return Err(FitError::NoConvergence(SolverFailure::OutOfRange));
    }
    let (r, j) = match (problem.residuals(), problem.jacobian()) {
        (Some(r), Some(j)) => (r, j),
        _ => return Err(FitError::NoConvergence(SolverFailure::Singular)),
    };
    let dof = (obs.len() - SCALAR_PARAM_COUNT) as f64;
    let chi2_reduced = r.norm_squared() / dof;
    let j = DMatrix::from_column_slice(j.nrows(), j.ncols(), j.as_slice());
    let (information_inv, condition_number) = invert_information(&j)?;
    let information_inv = SMatrix::<f64, 9, 9>::from_fn(|i, k| information_inv[(i, k)]);
    let covariance = information_inv * chi2_reduced.max(1.0);
    let (_, u) = problem.physical().ok_or(FitError::Degenerate)?;
    let residuals: Vec<f64> = u.iter().map(|u| u.norm() - q).collect();
    let normalized_residuals = residuals
        .iter()
        .zip(&problem.weights)
        .map(|(r, w)| r * w)
        .collect();
    Ok(ScalarFit {
        params,
        covariance,
        residuals,
        normalized_residuals,
        chi2_reduced,
        condition_number,
        evaluations: report.number_of_evaluations,
        information_inv,
        reference: q,
    })
}

/// `(JᵀJ)⁻¹` and the condition number of the column-scaled `J`; refuses a (numerically) singular information.
pub(crate) fn invert_information(j: &DMatrix<f64>) -> Result<(DMatrix<f64>, f64), FitError> {
    let info = j.transpose() * j;
    let p = info.nrows();
    let d = DVector::from_fn(p, |i, _| info[(i, i)].sqrt());
    if d.iter().any(|&v| !(v.is_finite() && v > 0.0)) {
        return Err(FitError::Degenerate);
    }
    let scaled = DMatrix::from_fn(p, p, |i, k| info[(i, k)] / (d[i] * d[k]));
    let eig = scaled.clone().symmetric_eigen();
    let (max, min) = (eig.eigenvalues.max(), eig.eigenvalues.min());
    if !(min > max * 1e-14) {
        return Err(FitError::Degenerate);
    }
    let condition_number = (max / min).sqrt();
    let scaled_inv = scaled.try_inverse().ok_or(FitError::Degenerate)?;
    let inv = DMatrix::from_fn(p, p, |i, k| scaled_inv[(i, k)] / (d[i] * d[k]));
    Ok((inv, condition_number))
}

/// The baselines the accuracy program compares against; each maps a reading to a physical vector.
pub mod baseline {
    use super::*;

    /// A correction `u = W·(y − c)`.
    #[derive(Debug, Clone, Copy, PartialEq)]
    pub struct Affine {
        /// Matrix applied after removing the centre.
        pub matrix: Matrix3<f64>,
        /// Centre (bias), counts.
        pub center: Vector3<f64>,
    }

    impl Affine {
        /// Applies the correction.
        pub fn apply(&self, y: &Vector3<f64>) -> Vector3<f64> {
            self.matrix * (y - self.center)
        }
    }

    /// The traditional per-axis min/max method: offset = (max + min)/2, scale = (max − min)/2 per axis.
    pub fn min_max(readings: &[Vector3<f64>], q: f64) -> Result<Affine, FitError> {
        if readings.len() < 2 {
            return Err(FitError::TooFew {
                have: readings.len(),
                need: 2,
            });
        }
        let mut lo = Vector3::repeat(f64::INFINITY);
        let mut hi = Vector3::repeat(f64::NEG_INFINITY);
        for r in readings {
            lo = lo.inf(r);
            hi = hi.sup(r);
        }
        let half = (hi - lo) / 2.0;
        if half.iter().any(|&h| !(h > 0.0 && h.is_finite())) {
            return Err(FitError::Degenerate);
        }
        Ok(Affine {
            matrix: Matrix3::from_diagonal(&half.map(|h| q / h)),
            center: (hi + lo) / 2.0,
        })
    }

    /// Sphere fit: centre and one radius (hard iron only).
    pub fn sphere(readings: &[Vector3<f64>], q: f64) -> Result<Affine, FitError> {
        if readings.len() < 4 {
            return Err(FitError::TooFew {
                have: readings.len(),
                need: 4,
            });
        }
        let (mean, rho, x) = normalise(readings)?;
        // |x|² = 2cᵀx + k, linear in (c, k).
        let a = DMatrix::from_fn(x.len(), 4, |i, j| if j < 3 { 2.0 * x[i][j] } else { 1.0 });
        let b = DVector::from_iterator(x.len(), x.iter().map(|p| p.norm_squared()));
        let v = solve_least_squares(a, b)?;
        let c = Vector3::new(v[0], v[1], v[2]);
        let r2 = v[3] + c.norm_squared();
        if !(r2 > 0.0) {
            return Err(FitError::Degenerate);
        }
        let radius = r2.sqrt() * rho;
        Ok(Affine {
            matrix: Matrix3::identity() * (q / radius),
            center: mean + c * rho,
        })
    }

    /// Symmetric ellipsoid fit: `W = Q·E^{1/2}`, the usual "soft-iron matrix" (no preferred axes kept).
    pub fn symmetric_ellipsoid(readings: &[Vector3<f64>], q: f64) -> Result<Affine, FitError> {
        let (center, e) = fit_ellipsoid(readings)?;
        let eig = e.symmetric_eigen();
        let sqrt = eig.eigenvectors
            * Matrix3::from_diagonal(&eig.eigenvalues.map(|l| l.sqrt()))
            * eig.eigenvectors.transpose();
        Ok(Affine {
            matrix: sqrt * q,
            center,
        })
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    /// The solver's reason is kept typed, and still said.
    #[test]
    fn a_stopped_solver_keeps_its_reason() {
        let e = FitError::stopped(&TerminationReason::Numerical("residuals"));
        assert_eq!(
            e,
            FitError::NoConvergence(SolverFailure::Stopped(Termination::Numerical("residuals")))
        );
        let text = e.to_string();
        assert!(
            text.contains("did not converge") && text.contains("NaN"),
            "{text}"
        );
    }

    fn truth() -> ScalarParams {
        ScalarParams {
            scale: Vector3::new(15.3, 14.2, 16.1),
            nonorthogonality_cos: Vector3::new(0.012, -0.017, 0.008),
            bias: Vector3::new(420.0, -233.0, 97.0),
        }
    }

    fn poses(n: usize, sigma: f64, seed: u64) -> Vec<Observation> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let noise = Normal::new(0.0, sigma).unwrap();
        let p = truth();
        (0..n)
            .map(|_| {
                let d = crate::truth::random_rotation(&mut rng) * Vector3::x();
                let y = p.sensitivity() * (d * 50.0) + p.bias;
                Observation {
                    reading: y.map(|v| v + noise.sample(&mut rng)),
                    sigma: Vector3::repeat(sigma),
                }
            })
            .collect()
    }

    #[test]
    fn ellipsoid_init_recovers_noise_free_parameters() {
        let obs = poses(30, 0.0, 1);
        let r: Vec<_> = obs.iter().map(|o| o.reading).collect();
        let p = ellipsoid_init(&r, 50.0).unwrap();
        let (a, b) = (p.to_vector(), truth().to_vector());
        for i in 0..9 {
            assert!(
                (a[i] - b[i]).abs() < 1e-6 * (1.0 + b[i].abs()),
                "param {i}: {} vs {}",
                a[i],
                b[i]
            );
        }
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let obs = poses(20, 0.3, 2);
        let r: Vec<_> = obs.iter().map(|o| o.reading).collect();
        let mut start = truth();
        start.scale *= 1.02;
        start.nonorthogonality_cos += Vector3::new(0.01, 0.02, -0.01);
        start.bias += Vector3::new(5.0, -3.0, 2.0);
        let mut problem = ScalarProblem::new(&obs, &r, 50.0, &start);
        let analytic = problem.jacobian().unwrap();
        let numeric = crate::testing::central_difference_jacobian(&mut problem, 1e-6);
        let err = (&numeric - &analytic).norm() / analytic.norm();
        assert!(err < 1e-6, "relative Jacobian error {err}");
    }

    #[test]
    fn known_answer_within_three_sigma() {
        let obs = poses(200, 0.3, 3);
        let r: Vec<_> = obs.iter().map(|o| o.reading).collect();
        let fit = fit_scalar(&obs, 50.0, &ellipsoid_init(&r, 50.0).unwrap()).unwrap();
        let (a, b, s) = (fit.params.to_vector(), truth().to_vector(), fit.sigma());
        for i in 0..9 {
            assert!(
                (a[i] - b[i]).abs() < 3.0 * s[i],
                "param {i}: {} vs {} (σ {})",
                a[i],
                b[i],
                s[i]
            );
        }
        assert!(
            (0.7..1.4).contains(&fit.chi2_reduced),
            "χ²/dof {}",
            fit.chi2_reduced
        );
    }

    #[test]
    fn starts_from_the_papers_p0_on_normalised_data() {
        // The paper's start p₀ = [1 1 1 0 0 0 0 0 0] converges when the readings are in units of Q.
        let obs: Vec<_> = poses(50, 0.0, 4)
            .into_iter()
            .map(|o| Observation {
                reading: (o.reading - truth().bias) / 15.0 / 50.0,
                sigma: Vector3::repeat(1e-4),
            })
            .collect();
        let fit = fit_scalar(&obs, 1.0, &ScalarParams::ideal(1.0)).unwrap();
        assert!(fit.residuals.iter().all(|r| r.abs() < 1e-9));
    }

    #[test]
    fn too_few_coplanar_and_nan_are_typed_errors() {
        let obs = poses(9, 0.3, 5);
        assert_eq!(
            fit_scalar(&obs, 50.0, &truth()),
            Err(FitError::TooFew {
                have: 9,
                need: MIN_POSES
            })
        );
        // All poses on one circle (rotation about a single axis).
        let p = truth();
        let circle: Vec<_> = (0..40)
            .map(|i| {
                let a = f64::from(i) * 0.3;
                p.sensitivity() * Vector3::new(25.0 * a.cos(), 25.0 * a.sin(), 43.3) + p.bias
            })
            .collect();
        assert_eq!(ellipsoid_init(&circle, 50.0), Err(FitError::Degenerate));
        let mut bad = poses(20, 0.3, 6);
        bad[7].reading.y = f64::NAN;
        assert_eq!(
            fit_scalar(&bad, 50.0, &truth()),
            Err(FitError::NotFinite { index: 7 })
        );
        let r: Vec<_> = bad.iter().map(|o| o.reading).collect();
        assert_eq!(
            ellipsoid_init(&r, 50.0),
            Err(FitError::NotFinite { index: 7 })
        );
    }

    #[test]
    fn baselines_are_exact_on_their_own_models() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let c = Vector3::new(10.0, -20.0, 30.0);
        let pts: Vec<_> = (0..50)
            .map(|_| {
                c + (crate::truth::random_rotation(&mut rng) * Vector3::x())
                    * rng.random_range(7.0..7.0001)
            })
            .collect();
        let s = baseline::sphere(&pts, 1.0).unwrap();
        assert!((s.center - c).norm() < 1e-2);
        let e = baseline::symmetric_ellipsoid(&pts, 1.0).unwrap();
        assert!(pts.iter().all(|p| (e.apply(p).norm() - 1.0).abs() < 1e-3));
        let m = baseline::min_max(&pts, 1.0).unwrap();
        assert!((m.center - c).norm() < 1.0);
    }
}
