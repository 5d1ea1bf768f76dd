//! Alignment of the magnetometer triad to the accelerometer triad (the `M` of eq. 4 that scalar calibration
//! cannot see).
//!
//! * Without any external reference ([`fit_dip_alignment`], beyond the paper): in every undisturbed pose the
//!   angle between gravity and the field is the local dip δ. With `dᵢ` the unit down vector from the corrected
//!   accelerometer and `nᵢ` the unit field in the magnetometer's orthogonal frame, the misalignment `M`
//!   (body → magnetometer frame, eq. 4) and `sin δ` minimise `Σᵢ ((dᵢᵀ·Mᵀ·nᵢ − sin δ)/σᵢ)²`. Any rotation that
//!   is not about a fixed axis of every pose is observable, so poses spread over many attitudes fix all three
//!   angles; yaw-only motion leaves the rotation about the vertical unobservable.
//! * With poses of known orientation (eq. 9): `M = (NᵀN)⁻¹·Nᵀ·Z`, `Z = (y − b)·u⁻¹`, solved here over all poses
//!   in the least-squares sense and projected onto the nearest rotation ([`align_known_orientations`]).
//!
//! The accelerometer defines the body frame: its own misalignment to the package needs the external reference
//! of eq. 9.

use levenberg_marquardt::{LeastSquaresProblem, LevenbergMarquardt};
use nalgebra::{
    DMatrix, DVector, Dyn, Matrix3, Matrix4, OMatrix, OVector, Owned, Vector3, Vector4, U4,
};

use crate::scalar::{invert_information, FitError, Influence, PoseResidual};
use crate::triad::{
    misalignment_angles, misalignment_matrix, misalignment_matrix_derivatives, nearest_rotation,
    ScalarParams,
};

/// One pose for the alignment fit: unit vectors and the pose's angular noise.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DirectionPair {
    /// Unit down vector in body axes (from the corrected accelerometer).
    pub down: Vector3<f64>,
    /// Unit field in the magnetometer's orthogonal frame (from the corrected magnetometer).
    pub field: Vector3<f64>,
    /// 1σ of `down·field` from the pose's noise, radians.
    pub sigma_rad: f64,
}

/// The estimated alignment.
#[derive(Debug, Clone, PartialEq)]
pub struct DipAlignment {
    /// Euler angles (φ, θ, ψ) of eq. 4, radians: `M` takes body axes into the magnetometer's frame.
    pub angles_rad: Vector3<f64>,
    /// 1σ of the angles, radians.
    pub angles_sigma_rad: Vector3<f64>,
    /// The local dip δ, degrees.
    pub dip_deg: f64,
    /// 1σ of the dip, degrees.
    pub dip_sigma_deg: f64,
    /// Per pose: its dip minus δ, degrees.
    pub dip_residuals_deg: Vec<f64>,
    /// Per pose: the residual in units of its σ.
    pub normalized_residuals: Vec<f64>,
    /// Full 4×4 covariance of (φ, θ, ψ, sin δ).
    pub covariance: DMatrix<f64>,
    /// `(JᵀJ)⁻¹` of the weighted residuals, not scaled by χ²: for leverages of poses in and out of the fit.
    pub information_inv: Matrix4<f64>,
}

impl DipAlignment {
    /// `M` (body → magnetometer frame).
    pub fn m_matrix(&self) -> Matrix3<f64> {
        misalignment_matrix(&self.angles_rad)
    }

    /// `Mᵀ`: the rotation that takes the magnetometer's corrected vector into body axes.
    pub fn mag_to_body(&self) -> Matrix3<f64> {
        self.m_matrix().transpose()
    }

    /// Judges any pose, in the fit or not: its dip minus δ and the 1σ of that from its own noise, both in
    /// degrees, and its leverage in the alignment fit.
    pub fn judge(&self, pair: &DirectionPair) -> PoseResidual {
        self.judge_all(std::slice::from_ref(pair))[0]
    }

    /// The shift of the three angles that a disturbance of one σ of its own noise at each pose causes (see
    /// [`crate::scalar::ScalarFit::influence_all`]).
    pub fn influence_all(&self, pairs: &[DirectionPair]) -> Vec<Influence<3>> {
        let dm = misalignment_matrix_derivatives(&self.angles_rad);
        pairs
            .iter()
            .map(|pair| {
                let shift = -(self.information_inv * dip_jacobian_row(&dm, pair));
                Influence([shift[0], shift[1], shift[2]])
            })
            .collect()
    }

    /// [`DipAlignment::judge`] for many poses at once.
    pub fn judge_all(&self, pairs: &[DirectionPair]) -> Vec<PoseResidual> {
        let mt = self.mag_to_body();
        let dm = misalignment_matrix_derivatives(&self.angles_rad);
        let dip = self.dip_deg.to_radians();
        let cos_dip = dip.cos().max(1e-9);
        pairs
            .iter()
            .map(|pair| {
                let pose_sin = pair.down.dot(&(mt * pair.field)).clamp(-1.0, 1.0);
                let row = dip_jacobian_row(&dm, pair);
                let leverage = (row.transpose() * self.information_inv * row)[(0, 0)];
                PoseResidual {
                    residual: (pose_sin.asin() - dip).to_degrees(),
                    sigma: (pair.sigma_rad / cos_dip).to_degrees(),
                    leverage: leverage.max(0.0),
                }
            })
            .collect()
    }
}

/// One row of the alignment problem's Jacobian (see [`DipProblem`]'s `jacobian`), from `∂M/∂angles`.
fn dip_jacobian_row(dm: &[Matrix3<f64>; 3], p: &DirectionPair) -> Vector4<f64> {
    let mut row = Vector4::zeros();
    for (k, dmk) in dm.iter().enumerate() {
        row[k] = p.down.dot(&(dmk.transpose() * p.field)) / p.sigma_rad;
    }
    row[3] = -1.0 / p.sigma_rad;
    row
}

#[derive(Debug, Clone)]
struct DipProblem<'a> {
    pairs: &'a [DirectionPair],
    x: Vector4<f64>,
}

impl DipProblem<'_> {
    fn angles(&self) -> Vector3<f64> {
        Vector3::new(self.x[0], self.x[1], self.x[2])
    }
}

impl LeastSquaresProblem<f64, Dyn, U4> for DipProblem<'_> {
    type ResidualStorage = Owned<f64, Dyn>;
    type JacobianStorage = Owned<f64, Dyn, U4>;
    type ParameterStorage = Owned<f64, U4>;

    fn set_params(&mut self, x: &Vector4<f64>) {
        self.x = *x;
    }

    fn params(&self) -> Vector4<f64> {
        self.x
    }

    fn residuals(&self) -> Option<OVector<f64, Dyn>> {
        let mt = misalignment_matrix(&self.angles()).transpose();
        let s = self.x[3];
        Some(DVector::from_iterator(
            self.pairs.len(),
            self.pairs
                .iter()
                .map(|p| (p.down.dot(&(mt * p.field)) - s) / p.sigma_rad),
        ))
    }

    /// `∂rᵢ/∂angle_k = dᵢᵀ·(∂M/∂angle_k)ᵀ·nᵢ/σᵢ`, `∂rᵢ/∂ sin δ = −1/σᵢ`.
    fn jacobian(&self) -> Option<OMatrix<f64, Dyn, U4>> {
        let dm = misalignment_matrix_derivatives(&self.angles());
        let mut j = OMatrix::<f64, Dyn, U4>::zeros(self.pairs.len());
        for (i, p) in self.pairs.iter().enumerate() {
            let row = dip_jacobian_row(&dm, p);
            for k in 0..4 {
                j[(i, k)] = row[k];
            }
        }
        Some(j)
    }
}

/// Estimates the magnetometer-to-accelerometer rotation and the dip from dip invariance over the poses.
pub fn fit_dip_alignment(pairs: &[DirectionPair]) -> Result<DipAlignment, FitError> {
    const NEED: usize = 6;
    if pairs.len() < NEED {
        return Err(FitError::TooFew {
            have: pairs.len(),
            need: NEED,
        });
    }
    if let Some(index) = pairs.iter().position(|p| {
        !(p.down.iter().chain(p.field.iter()).all(|v| v.is_finite())
            && p.sigma_rad.is_finite()
            && p.sigma_rad > 0.0)
    }) {
        return Err(FitError::NotFinite { index });
    }
    let s0 = pairs.iter().map(|p| p.down.dot(&p.field)).sum::<f64>() / pairs.len() as f64;
    let problem = DipProblem {
        pairs,
        x: Vector4::new(0.0, 0.0, 0.0, s0),
    };
    let (problem, report) = LevenbergMarquardt::new()
        .with_patience(200)
        .minimize(problem);
    if !report.objective_function.is_finite() {
        return Err(FitError::stopped(&report.termination));
    }
    let (r, j) = match (problem.residuals(), problem.jacobian()) {
        (Some(r), Some(j)) => (r, j),
        _ => return Err(FitError::Degenerate),
    };
    let jd = DMatrix::from_column_slice(j.nrows(), 4, j.as_slice());
    let (inv, _) = invert_information(&jd)?;
    let chi2 = r.norm_squared() / (pairs.len() - 4) as f64;
    let covariance = &inv * chi2.max(1.0);
    // Wrap the angles back to the principal range (LM may wander by 2π).
    let angles = misalignment_angles(&misalignment_matrix(&problem.angles()));
    let s = problem.x[3].clamp(-1.0, 1.0);
    let dip = s.asin();
    let mt = misalignment_matrix(&angles).transpose();
    let dip_residuals_deg = pairs
        .iter()
        .map(|p| (p.down.dot(&(mt * p.field)).clamp(-1.0, 1.0).asin() - dip).to_degrees())
        .collect();
    let cos_dip = dip.cos().max(1e-9);
    Ok(DipAlignment {
        angles_rad: angles,
        angles_sigma_rad: Vector3::from_fn(|i, _| covariance[(i, i)].max(0.0).sqrt()),
        dip_deg: dip.to_degrees(),
        dip_sigma_deg: (covariance[(3, 3)].max(0.0).sqrt() / cos_dip).to_degrees(),
        dip_residuals_deg,
        normalized_residuals: r.iter().copied().collect(),
        information_inv: Matrix4::from_fn(|i, k| inv[(i, k)]),
        covariance,
    })
}

/// Eq. 9: the misalignment `M` of a triad from poses of known orientation.
///
/// `readings` are the triad's readings (counts) and `physical` the known physical vectors in package axes in the
/// same poses (e.g. gravity or the field from a cube or turntable with a north reference). With `N = S·T`,
/// `Z = N⁻¹·(y − b)` satisfies `Z = M·u`; the unconstrained least-squares `M` over all poses is projected onto the
/// nearest rotation. Three non-coplanar poses suffice; the paper uses six.
pub fn align_known_orientations(
    params: &ScalarParams,
    readings: &[Vector3<f64>],
    physical: &[Vector3<f64>],
) -> Result<Matrix3<f64>, FitError> {
    if readings.len() != physical.len() || readings.len() < 3 {
        return Err(FitError::TooFew {
            have: readings.len().min(physical.len()),
            need: 3,
        });
    }
    if let Some(index) = readings
        .iter()
        .zip(physical)
        .position(|(y, u)| !y.iter().chain(u.iter()).all(|v| v.is_finite()))
    {
        return Err(FitError::NotFinite { index });
    }
    let n_inv = params.correction().ok_or(FitError::Degenerate)?;
    // Normal equations of min Σ|M·uᵢ − zᵢ|²: M·(Σ uᵢuᵢᵀ) = Σ zᵢuᵢᵀ.
    let mut uu = Matrix3::zeros();
    let mut zu = Matrix3::zeros();
    for (y, u) in readings.iter().zip(physical) {
        let z = n_inv * (y - params.bias);
        uu += u * u.transpose();
        zu += z * u.transpose();
    }
    let eig = uu.symmetric_eigen();
    if eig.eigenvalues.min() <= 1e-9 * eig.eigenvalues.max() {
        return Err(FitError::Degenerate);
    }
    let uu_inv = uu.try_inverse().ok_or(FitError::Degenerate)?;
    nearest_rotation(&(zu * uu_inv)).ok_or(FitError::Degenerate)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use crate::truth::{field_ned, random_rotation};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    fn pairs(truth: &Vector3<f64>, n: usize, noise_rad: f64, seed: u64) -> Vec<DirectionPair> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let noise = Normal::new(0.0, noise_rad).unwrap();
        let m = misalignment_matrix(truth);
        let f = field_ned(1.0, 62.0);
        (0..n)
            .map(|_| {
                let c = random_rotation(&mut rng)
                    .to_rotation_matrix()
                    .matrix()
                    .transpose();
                let down = c * Vector3::z();
                let mut field = m * (c * f);
                field += Vector3::from_fn(|_, _| noise.sample(&mut rng));
                DirectionPair {
                    down,
                    field: field.normalize(),
                    sigma_rad: noise_rad,
                }
            })
            .collect()
    }

    #[test]
    fn recovers_misalignment_and_dip_within_three_sigma() {
        let truth = Vector3::new(0.01, -0.02, 0.015);
        let fit = fit_dip_alignment(&pairs(&truth, 100, 1e-3, 1)).unwrap();
        for k in 0..3 {
            let e = (fit.angles_rad[k] - truth[k]).abs();
            assert!(
                e < 3.0 * fit.angles_sigma_rad[k],
                "angle {k}: err {e} σ {}",
                fit.angles_sigma_rad[k]
            );
        }
        assert!((fit.dip_deg - 62.0).abs() < 3.0 * fit.dip_sigma_deg);
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let p = pairs(&Vector3::new(0.02, 0.01, -0.03), 20, 1e-3, 2);
        let mut problem = DipProblem {
            pairs: &p,
            x: Vector4::new(0.01, -0.02, 0.03, 0.8),
        };
        let analytic = problem.jacobian().unwrap();
        let numeric = crate::testing::central_difference_jacobian(&mut problem, 1e-7);
        let err = (&numeric - &analytic).norm() / analytic.norm();
        assert!(err < 1e-6, "{err}");
    }

    #[test]
    fn eq9_recovers_a_known_rotation() {
        let params = ScalarParams {
            scale: Vector3::new(15.0, 14.0, 16.0),
            nonorthogonality_cos: Vector3::new(0.01, 0.0, -0.01),
            bias: Vector3::new(100.0, -50.0, 20.0),
        };
        let m = misalignment_matrix(&Vector3::new(0.02, -0.01, 0.03));
        // Six faces of a cube, gravity known in package axes.
        let us: Vec<Vector3<f64>> = [
            Vector3::x(),
            -Vector3::x(),
            Vector3::y(),
            -Vector3::y(),
            Vector3::z(),
            -Vector3::z(),
        ]
        .iter()
        .map(|v| v * 9.8)
        .collect();
        let ys: Vec<_> = us
            .iter()
            .map(|u| params.sensitivity() * (m * u) + params.bias)
            .collect();
        let est = align_known_orientations(&params, &ys, &us).unwrap();
        assert!((est - m).norm() < 1e-10);
        assert_eq!(
            align_known_orientations(&params, &ys[..2], &us[..2]),
            Err(FitError::TooFew { have: 2, need: 3 })
        );
        let coplanar = [Vector3::x(), Vector3::y(), -Vector3::x(), -Vector3::y()];
        let yc: Vec<_> = coplanar
            .iter()
            .map(|u| params.sensitivity() * u + params.bias)
            .collect();
        assert_eq!(
            align_known_orientations(&params, &yc, &coplanar),
            Err(FitError::Degenerate)
        );
    }

    #[test]
    fn too_few_and_nan_are_typed() {
        let mut p = pairs(&Vector3::zeros(), 10, 1e-3, 3);
        assert_eq!(
            fit_dip_alignment(&p[..5]),
            Err(FitError::TooFew { have: 5, need: 6 })
        );
        p[4].field.x = f64::NAN;
        assert_eq!(fit_dip_alignment(&p), Err(FitError::NotFinite { index: 4 }));
    }
}
