//! The per-triad error model of the paper, eqs. 2-5.
//!
//! For one sensor triad (accelerometer or magnetometer) with `u` the physical vector in package axes and
//! `y` the reading in counts:
//!
//! ```text
//! y = S·T·M·u + b + v            (eq. 2 / fig. 2)
//! u = M⁻¹·T⁻¹·S⁻¹·(y − b − v)    (eq. 5)
//! ```
//!
//! * `S = diag(sx, sy, sz)`: scale, counts per unit of `u`;
//! * `T` (eq. 3, the exact form): rows are the sensing axes' unit vectors in the orthogonal sensor frame built
//!   by Gram-Schmidt from the x axis and the xy plane (eq. 2);
//! * `M` (eq. 4): rotation of the package frame into the orthogonal sensor frame by three small Euler angles;
//! * `b`: bias in counts.
//!
//! `S·T` is lower triangular with a positive diagonal: it is the unique Cholesky-like factor of the ellipsoid the
//! readings lie on, which is why scalar calibration (eq. 7) recovers exactly `S`, `T` and `b` and nothing of `M`.

use nalgebra::{Matrix3, Rotation3, Vector3};
use serde::{Deserialize, Serialize};

/// The module's nominal accelerometer scale (its datasheet's, and the simulated module's): 16384 counts per g.
pub const NOMINAL_ACCEL_COUNTS_PER_MPS2: f64 = 16384.0 / crate::geo::STANDARD_GRAVITY_MPS2;
/// The module's nominal magnetometer scale, counts per µT.
pub const NOMINAL_MAG_COUNTS_PER_UT: f64 = 15.0;

/// Number of parameters estimated by scalar calibration per triad: `S` (3), `T` (3), `b` (3).
pub const SCALAR_PARAM_COUNT: usize = 9;

/// Names of the nine scalar parameters in the order of [`ScalarParams::to_vector`].
pub const SCALAR_PARAM_NAMES: [&str; SCALAR_PARAM_COUNT] = [
    "scale_x",
    "scale_y",
    "scale_z",
    "cos_alpha",
    "cos_beta",
    "cos_gamma",
    "bias_x",
    "bias_y",
    "bias_z",
];

/// The nine "electrical" parameters of one triad that scalar calibration estimates: `S`, `T` and `b`.
///
/// `T` is held as the cosines of the angles between the sensing axes (eq. 3): `cos α = cos∠(x, y)`,
/// `cos β = cos∠(x, z)`, `cos γ = cos∠(y, z)`; all are 0 for an orthogonal triad, which is the paper's
/// starting point `p₀ = [1 1 1 0 0 0 0 0 0]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ScalarParams {
    /// Scale factors `S` in counts per unit of the physical quantity.
    pub scale: Vector3<f64>,
    /// `(cos α, cos β, cos γ)` of eq. 3.
    pub nonorthogonality_cos: Vector3<f64>,
    /// Bias `b` in counts.
    pub bias: Vector3<f64>,
}

impl ScalarParams {
    /// An ideal triad with the given isotropic scale (counts per unit) and no bias.
    pub fn ideal(scale: f64) -> Self {
        Self {
            scale: Vector3::repeat(scale),
            nonorthogonality_cos: Vector3::zeros(),
            bias: Vector3::zeros(),
        }
    }

    /// `p = [sx, sy, sz, cos α, cos β, cos γ, bx, by, bz]`.
    pub fn to_vector(&self) -> [f64; SCALAR_PARAM_COUNT] {
        let (s, c, b) = (self.scale, self.nonorthogonality_cos, self.bias);
        [s.x, s.y, s.z, c.x, c.y, c.z, b.x, b.y, b.z]
    }

    /// Inverse of [`ScalarParams::to_vector`].
    pub fn from_vector(p: &[f64; SCALAR_PARAM_COUNT]) -> Self {
        Self {
            scale: Vector3::new(p[0], p[1], p[2]),
            nonorthogonality_cos: Vector3::new(p[3], p[4], p[5]),
            bias: Vector3::new(p[6], p[7], p[8]),
        }
    }

    /// Whether `T` of eq. 3 exists: the square roots on its diagonal are real and the scales positive.
    pub fn is_valid(&self) -> bool {
        let c = self.nonorthogonality_cos;
        self.to_vector().iter().all(|v| v.is_finite())
            && self.scale.iter().all(|&s| s > 0.0)
            && c.x.abs() < 1.0
            && c.y * c.y + c.z * c.z < 1.0
    }

    /// `T` of eq. 3 (exact form). Meaningful only when [`ScalarParams::is_valid`].
    pub fn t_matrix(&self) -> Matrix3<f64> {
        let c = self.nonorthogonality_cos;
        let sin_alpha = (1.0 - c.x * c.x).max(0.0).sqrt();
        let t33 = (1.0 - c.y * c.y - c.z * c.z).max(0.0).sqrt();
        Matrix3::new(1.0, 0.0, 0.0, c.x, sin_alpha, 0.0, c.y, c.z, t33)
    }

    /// The lower-triangular sensitivity `N = S·T` (the `N_k` of eq. 9).
    pub fn sensitivity(&self) -> Matrix3<f64> {
        Matrix3::from_diagonal(&self.scale) * self.t_matrix()
    }

    /// `(S·T)⁻¹`, the matrix that takes a de-biased reading to the physical vector in the orthogonal sensor
    /// frame. `None` when `S·T` is singular.
    pub fn correction(&self) -> Option<Matrix3<f64>> {
        if !self.is_valid() {
            return None;
        }
        self.sensitivity().try_inverse()
    }

    /// The angles α, β, γ of eq. 3 in degrees (all 90° for an orthogonal triad).
    pub fn nonorthogonality_deg(&self) -> Vector3<f64> {
        self.nonorthogonality_cos
            .map(|c| c.clamp(-1.0, 1.0).acos().to_degrees())
    }
}

/// All twelve parameters of one triad: the scalar part and the misalignment `M` of eq. 4.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TriadParams {
    /// `S`, `T`, `b`.
    pub scalar: ScalarParams,
    /// Misalignment Euler angles `(φ, θ, ψ)` of eq. 4 in radians.
    pub misalignment_rad: Vector3<f64>,
}

impl TriadParams {
    /// An ideal, aligned triad.
    pub fn ideal(scale: f64) -> Self {
        Self {
            scalar: ScalarParams::ideal(scale),
            misalignment_rad: Vector3::zeros(),
        }
    }

    /// `M` of eq. 4.
    pub fn m_matrix(&self) -> Matrix3<f64> {
        misalignment_matrix(&self.misalignment_rad)
    }

    /// Forward model, eq. 2 without noise: the reading in counts for the physical vector `u`.
    pub fn reading(&self, u: &Vector3<f64>) -> Vector3<f64> {
        self.scalar.sensitivity() * self.m_matrix() * u + self.scalar.bias
    }

    /// Inverse model, eq. 5: the physical vector for a reading. `None` when the parameters are singular.
    pub fn physical(&self, y: &Vector3<f64>) -> Option<Vector3<f64>> {
        let n_inv = self.scalar.correction()?;
        Some(self.m_matrix().transpose() * (n_inv * (y - self.scalar.bias)))
    }
}

/// `M(φ, θ, ψ) = Rx(φ)·Ry(θ)·Rz(ψ)` written as frame rotations, eq. 4.
pub fn misalignment_matrix(angles_rad: &Vector3<f64>) -> Matrix3<f64> {
    let [rx, ry, rz] = elementary_rotations(angles_rad);
    rx * ry * rz
}

/// The three frame rotations of eq. 4: `Rx(φ)`, `Ry(θ)`, `Rz(ψ)`.
fn elementary_rotations(angles_rad: &Vector3<f64>) -> [Matrix3<f64>; 3] {
    let (sp, cp) = angles_rad.x.sin_cos();
    let (st, ct) = angles_rad.y.sin_cos();
    let (ss, cs) = angles_rad.z.sin_cos();
    [
        Matrix3::new(1.0, 0.0, 0.0, 0.0, cp, sp, 0.0, -sp, cp),
        Matrix3::new(ct, 0.0, -st, 0.0, 1.0, 0.0, st, 0.0, ct),
        Matrix3::new(cs, ss, 0.0, -ss, cs, 0.0, 0.0, 0.0, 1.0),
    ]
}

/// Derivatives of [`misalignment_matrix`] with respect to φ, θ and ψ.
pub(crate) fn misalignment_matrix_derivatives(angles_rad: &Vector3<f64>) -> [Matrix3<f64>; 3] {
    let (sp, cp) = angles_rad.x.sin_cos();
    let (st, ct) = angles_rad.y.sin_cos();
    let (ss, cs) = angles_rad.z.sin_cos();
    let [rx, ry, rz] = elementary_rotations(angles_rad);
    let drx = Matrix3::new(0.0, 0.0, 0.0, 0.0, -sp, cp, 0.0, -cp, -sp);
    let dry = Matrix3::new(-st, 0.0, -ct, 0.0, 0.0, 0.0, ct, 0.0, -st);
    let drz = Matrix3::new(-ss, cs, 0.0, -cs, -ss, 0.0, 0.0, 0.0, 0.0);
    [drx * ry * rz, rx * dry * rz, rx * ry * drz]
}

/// Euler angles `(φ, θ, ψ)` of eq. 4 for a rotation matrix `M = Rx(φ)·Ry(θ)·Rz(ψ)`.
pub fn misalignment_angles(m: &Matrix3<f64>) -> Vector3<f64> {
    // M[0][2] = -sin θ, M[1][2] = sin φ cos θ, M[2][2] = cos φ cos θ, M[0][1] = cos θ sin ψ, M[0][0] = cos θ cos ψ.
    let theta = (-m[(0, 2)]).clamp(-1.0, 1.0).asin();
    let phi = m[(1, 2)].atan2(m[(2, 2)]);
    let psi = m[(0, 1)].atan2(m[(0, 0)]);
    Vector3::new(phi, theta, psi)
}

/// The rotation nearest to `m` in the Frobenius norm (polar decomposition by SVD), with det = +1.
pub fn nearest_rotation(m: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    let svd = m.svd(true, true);
    let u = svd.u?;
    let v_t = svd.v_t?;
    let mut d = Matrix3::identity();
    if (u * v_t).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = u * d * v_t;
    r.iter().all(|x| x.is_finite()).then_some(r)
}

/// Angle of a rotation matrix in degrees.
pub fn rotation_angle_deg(m: &Matrix3<f64>) -> f64 {
    Rotation3::from_matrix_unchecked(*m).angle().to_degrees()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_params() -> TriadParams {
        TriadParams {
            scalar: ScalarParams {
                scale: Vector3::new(101.0, 97.5, 103.2),
                nonorthogonality_cos: Vector3::new(0.01, -0.02, 0.015),
                bias: Vector3::new(12.0, -30.0, 7.5),
            },
            misalignment_rad: Vector3::new(0.01, -0.02, 0.03),
        }
    }

    #[test]
    fn forward_and_inverse_are_inverse() {
        let p = sample_params();
        let u = Vector3::new(0.3, -9.1, 2.2);
        let y = p.reading(&u);
        let back = p.physical(&y);
        assert!(back.is_some_and(|b| (b - u).norm() < 1e-12));
    }

    #[test]
    fn t_rows_are_unit_vectors_with_the_stated_angles() {
        let s = sample_params().scalar;
        let t = s.t_matrix();
        for i in 0..3 {
            assert!((t.row(i).norm() - 1.0).abs() < 1e-12);
        }
        // cos∠(x, y) and cos∠(x, z) are exact in eq. 3.
        assert!((t.row(0).dot(&t.row(1)) - s.nonorthogonality_cos.x).abs() < 1e-12);
        assert!((t.row(0).dot(&t.row(2)) - s.nonorthogonality_cos.y).abs() < 1e-12);
    }

    #[test]
    fn misalignment_is_a_rotation_and_angles_round_trip() {
        let a = Vector3::new(0.1, -0.2, 0.3);
        let m = misalignment_matrix(&a);
        assert!((m * m.transpose() - Matrix3::identity()).norm() < 1e-12);
        assert!((m.determinant() - 1.0).abs() < 1e-12);
        assert!((misalignment_angles(&m) - a).norm() < 1e-12);
    }

    #[test]
    fn misalignment_derivatives_match_finite_differences() {
        let a = Vector3::new(0.1, -0.2, 0.3);
        let d = misalignment_matrix_derivatives(&a);
        let h = 1e-6;
        for (k, dk) in d.iter().enumerate() {
            let mut ap = a;
            let mut am = a;
            ap[k] += h;
            am[k] -= h;
            let fd = (misalignment_matrix(&ap) - misalignment_matrix(&am)) / (2.0 * h);
            assert!((fd - dk).norm() < 1e-8, "angle {k}");
        }
    }

    #[test]
    fn invalid_nonorthogonality_has_no_correction() {
        let mut s = ScalarParams::ideal(1.0);
        s.nonorthogonality_cos = Vector3::new(0.0, 0.8, 0.8);
        assert!(!s.is_valid());
        assert!(s.correction().is_none());
        s.nonorthogonality_cos = Vector3::new(f64::NAN, 0.0, 0.0);
        assert!(s.correction().is_none());
    }

    #[test]
    fn nearest_rotation_of_a_rotation_is_itself() {
        let m = misalignment_matrix(&Vector3::new(0.05, 0.1, -0.2));
        let r = nearest_rotation(&(m * 1.3));
        assert!(r.is_some_and(|r| (r - m).norm() < 1e-10));
    }
}
