//! The installation layer: the vehicle's own hard and soft iron, estimated from what a vehicle can do — stop
//! at many headings (or drive circles) on roughly level ground — with the field's intensity `F` and dip `I`
//! known from the location or given. Conventions are those of the project's vehicle notes:
//! `m_sensor = A·m_earth_body + h`, corrected as `m = A⁻¹·(m_sensor − h)`.
//!
//! ## What the data determine
//! Each static pose gives two scalar equations, both free of the unknown heading: the corrected field has the
//! intensity `F`, and its component along the down vector is `Z = F sin I`:
//!
//! ```text
//! r₁ = (|m| − F)/σ₁,        r₂ = (d·m − F sin I)/σ₂,        m = A⁻¹(m_sensor − h)
//! ```
//!
//! On level ground (`d = z` in every pose) `m_sensor = H cos ψ·a₁ − H sin ψ·a₂ + (Z·a₃ + h)`, so the data see
//! the first two columns of `A` up to a common rotation about the vertical (a constant heading offset: the
//! deviation coefficient A, needing a known heading) and only the sum `Z·a₃ + h`. Four of the twelve
//! parameters are not determined: the rotation, and `a₃` against `h`. They are **held**: the upper 2×2 block of
//! `A` is kept symmetric (no rotation about the vertical), and `a₃ = (0, 0, 1)` unless the tilts seen make it
//! observable. With road slopes of a few degrees, `a₃` enters through `d`'s horizontal part, weakly: it is
//! estimated when the Fisher information fixes each of its entries to better than [`A3_MAX_SIGMA`] (1σ), and
//! held otherwise; [`Installation::held`] says which.
//!
//! The block's rotation is two things the level data cannot tell apart: the module's yaw in the vehicle
//! (turning both triads, never seen by the field) and an unsymmetric soft iron's own A (turning the field
//! against the accelerometer). Tilted stops see the second through `d·m`: where `a₃` is estimated and the
//! Fisher information fixes it to better than [`ROTATION_MAX_SIGMA_RAD`] it is measured, and it is estimated, as [`ROTATION_NAME`],
//! only where that measurement is beyond [`ROTATION_SIGNIFICANCE`] of its own 1σ (its 1σ then enters the
//! card's A); otherwise it is held at 0 and `√(r² + σ²)` of what was measured is an error of every heading
//! ([`Installation::held_rotation_sigma_deg`]). The module's yaw stays held.
//!
//! Holding `a₃` at neutral is exact for level heading at every heading at this latitude: `h` then absorbs
//! `Z·(a₃ − e_z)`. Under tilt, and at another dip, the held part shows as heading error; the result says so.

use levenberg_marquardt::{LeastSquaresProblem, LevenbergMarquardt};
use nalgebra::{DMatrix, DVector, Dyn, Matrix3, OMatrix, OVector, Owned, Vector3};
use thiserror::Error;

use crate::heading::{attitude, heading_difference_deg, wrap_360};
use crate::scalar::{invert_information, FitError};

/// A static pose of the vehicle as the installation fit sees it: the module's corrected readings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehiclePose {
    /// Start of the pose, seconds.
    pub t_start_s: f64,
    /// Unit down vector, body axes (from the calibrated accelerometer).
    pub down: Vector3<f64>,
    /// Field from the module's calibration, µT, body axes: `m_sensor`.
    pub field_ut: Vector3<f64>,
    /// 1σ of each axis of `field_ut`, µT (the pose's averaged noise).
    pub field_sigma_ut: f64,
    /// 1σ of the down vector's direction, radians.
    pub down_sigma_rad: f64,
}

/// The local field the installation is judged against.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalFieldRef {
    /// Intensity `F`, µT.
    pub field_ut: f64,
    /// Dip `I`, degrees, positive down.
    pub dip_deg: f64,
}

/// Largest 1σ of an entry of `a₃` (soft iron of the vertical field) for it to be estimated rather than held.
pub const A3_MAX_SIGMA: f64 = 0.01;

/// Largest 1σ of the soft iron's rotation about the vertical, radians (0.5°), for the stops' slopes to be
/// said to measure it. Beyond it (nearly level stops) it is not the swing's to see, like the module's yaw: it
/// stays in the held heading offset, which needs a known heading.
pub const ROTATION_MAX_SIGMA_RAD: f64 = 0.5 * std::f64::consts::PI / 180.0;

/// The soft iron's rotation about the vertical is estimated only where the free fit puts it beyond this many
/// of its own 1σ from 0, else held at 0 (a significance test of one parameter). Why 3: a rotation estimated
/// from noise errs every level heading by about its whole 1σ, held it errs by the true rotation, so a
/// false detection must be rare; at 3σ it is 0.27 % of symmetric irons under the fit's own σ (over 200
/// simulated symmetric trucks and big iron the free estimate's |r/σ| had an RMS of 0.65 and never exceeded
/// 2), while the review truck's −0.36° ± 0.09° (4σ) is kept.
pub const ROTATION_SIGNIFICANCE: f64 = 3.0;

/// The name of the soft iron's rotation about the vertical among [`Installation::parameter_names`]:
/// `(A₂₁ − A₁₂)/2`, radians for a soft iron near the identity.
pub const ROTATION_NAME: &str = "rotation_rad";

/// Sectors of heading a swing must cover, each 360°/[`HEADING_SECTORS`] wide.
pub const HEADING_SECTORS: usize = 8;

/// A parameter group held at its neutral value, and why.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Held {
    /// Rotation about the vertical (a constant heading offset; deviation coefficient A): never seen by the
    /// field alone.
    HeadingOffset,
    /// The third column of A, soft iron of the vertical field (heeling error): not separable from hard iron
    /// without enough tilt.
    VerticalSoftIron,
}

impl std::fmt::Display for Held {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::HeadingOffset => {
                "rotation about the vertical (a constant heading offset, deviation coefficient A): held at 0°, \
                 it needs a known heading"
            }
            Self::VerticalSoftIron => {
                "soft iron of the vertical field (third column of A): held at (0, 0, 1), not separable from hard \
                 iron on level ground; exact for level heading at this dip, not under tilt or at another latitude"
            }
        })
    }
}

/// Why an installation could not be estimated.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum InstallError {
    /// The headings seen do not go round.
    #[error(
        "the drive covers too few headings: still missing {}; drive a full circle, or stop at headings \
         in those sectors{}",
        .missing.iter().map(|(a, b)| format!("{a:.0}°-{b:.0}°")).collect::<Vec<_>>().join(", "),
        if *.hard_iron_dominates {
            " (judged after the installation correction: the vehicle's hard iron exceeds the horizontal field, \
             so the uncorrected heading is meaningless until the swing is done)"
        } else {
            ""
        }
    )]
    TooFewHeadings {
        /// Heading sectors `[from, to)` with no pose, degrees, in the installation-corrected frame when a
        /// preliminary fit was possible (else as the module layer reads them).
        missing: Vec<(f64, f64)>,
        /// The (preliminary) hard iron's horizontal part exceeds the horizontal field: the uncorrected heading
        /// does not go round whatever the vehicle does.
        hard_iron_dominates: bool,
    },
    /// Too few poses for the parameters.
    #[error("only {have} static stops, at least {need} are needed: stop at more headings")]
    TooFewPoses {
        /// Poses given.
        have: usize,
        /// Needed.
        need: usize,
    },
    /// A pose holds NaN or infinity.
    #[error("stop {index} holds a value that is not a finite number: the recording is corrupt")]
    NotFinite {
        /// Index.
        index: usize,
    },
    /// The fit failed.
    #[error("the installation fit failed: {0}")]
    Fit(#[source] FitError),
}

/// The estimated installation.
#[derive(Debug, Clone, PartialEq)]
pub struct Installation {
    /// Soft iron `A`.
    pub soft_iron: Matrix3<f64>,
    /// Hard iron `h`, µT.
    pub hard_iron_ut: Vector3<f64>,
    /// Parameter groups held at neutral values.
    pub held: Vec<Held>,
    /// Covariance of the estimated parameters, in the order of [`Installation::parameter_names`].
    pub covariance: DMatrix<f64>,
    /// Names of the estimated parameters.
    pub parameter_names: Vec<&'static str>,
    /// RMS of `|m| − F` over the poses, µT.
    pub field_rms_ut: f64,
    /// RMS of `d·m − Z` over the poses, µT.
    pub vertical_rms_ut: f64,
    /// χ² per degree of freedom against the poses' own noise.
    pub chi2_reduced: f64,
    /// Largest tilt seen, degrees.
    pub max_tilt_deg: f64,
    /// Poses used.
    pub poses: usize,
    /// The local field used.
    pub reference: LocalFieldRef,
    /// The soft iron's rotation about the vertical `(A₂₁ − A₁₂)/2` as the free fit measured it, and its 1σ,
    /// radians, whether it was then estimated or held ([`ROTATION_SIGNIFICANCE`]); `None` where the stops'
    /// slopes do not fix it to [`ROTATION_MAX_SIGMA_RAD`] (level ground: it is part of the held heading offset).
    pub rotation_measured_rad: Option<(f64, f64)>,
}

impl Installation {
    /// The neutral installation (`A = I`, `h = 0`).
    pub fn neutral(reference: LocalFieldRef) -> Self {
        Self {
            soft_iron: Matrix3::identity(),
            hard_iron_ut: Vector3::zeros(),
            held: vec![Held::HeadingOffset, Held::VerticalSoftIron],
            covariance: DMatrix::zeros(0, 0),
            parameter_names: Vec::new(),
            field_rms_ut: f64::NAN,
            vertical_rms_ut: f64::NAN,
            chi2_reduced: f64::NAN,
            max_tilt_deg: 0.0,
            poses: 0,
            reference,
            rotation_measured_rad: None,
        }
    }

    /// The soft iron's rotation about the vertical `(A₂₁ − A₁₂)/2` and its 1σ, degrees, where it was estimated
    /// (the slopes measured it beyond [`ROTATION_SIGNIFICANCE`] of its 1σ); `None` where it is held (symmetric):
    /// see [`Installation::rotation_measured_rad`] and [`Installation::held_rotation_sigma_deg`].
    pub fn soft_iron_rotation_deg(&self) -> Option<(f64, f64)> {
        let k = self
            .parameter_names
            .iter()
            .position(|n| *n == ROTATION_NAME)?;
        let var = self.covariance.get((k, k)).copied()?;
        let r = 0.5 * (self.soft_iron[(1, 0)] - self.soft_iron[(0, 1)]);
        Some((r.to_degrees(), var.max(0.0).sqrt().to_degrees()))
    }

    /// The 1σ a held soft iron's rotation about the vertical adds to every heading, degrees:
    /// `√(r² + σ²)` of what the slopes measured (the mean square error of holding it at 0), 0 where it was
    /// estimated (its σ is then in the covariance) or not measured.
    pub fn held_rotation_sigma_deg(&self) -> f64 {
        match self.rotation_measured_rad {
            Some((r, s)) if !self.parameter_names.contains(&ROTATION_NAME) => {
                r.hypot(s).to_degrees()
            }
            _ => 0.0,
        }
    }

    /// `m = A⁻¹(m_sensor − h)`; `None` when `A` is singular.
    pub fn correct(&self, m_sensor: &Vector3<f64>) -> Option<Vector3<f64>> {
        Some(self.soft_iron.try_inverse()? * (m_sensor - self.hard_iron_ut))
    }

    /// Whether the hard iron's horizontal part is larger than the horizontal field: then the heading without
    /// this layer does not go round at all (it only swings about the hard iron's direction) and is meaningless.
    pub fn hard_iron_dominates(&self) -> bool {
        let horizontal = self.reference.field_ut * self.reference.dip_deg.to_radians().cos();
        self.hard_iron_ut.xy().norm() > horizontal.abs()
    }
}

/// The twelve parameters `(A row-major, h)` as a linear image of the estimated ones: `full = N + B·x`.
#[derive(Debug, Clone)]
struct Parametrisation {
    basis: DMatrix<f64>,
    names: Vec<&'static str>,
}

impl Parametrisation {
    /// Symmetric upper 2×2 block (A₁₁, A₁₂ = A₂₁, A₂₂), the block's rotation `(A₂₁ − A₁₂)/2` if estimated,
    /// A₃₁, A₃₂, then `a₃` (A₁₃, A₂₃, A₃₃) if estimated, then h.
    fn new(estimate_a3: bool, estimate_rotation: bool) -> Self {
        let mut cols: Vec<(Vec<(usize, f64)>, &'static str)> = vec![
            (vec![(0, 1.0)], "A11"),
            (vec![(1, 1.0), (3, 1.0)], "A12=A21"),
            (vec![(4, 1.0)], "A22"),
        ];
        if estimate_rotation {
            cols.push((vec![(1, -1.0), (3, 1.0)], ROTATION_NAME));
        }
        cols.push((vec![(6, 1.0)], "A31"));
        cols.push((vec![(7, 1.0)], "A32"));
        if estimate_a3 {
            cols.push((vec![(2, 1.0)], "A13"));
            cols.push((vec![(5, 1.0)], "A23"));
            cols.push((vec![(8, 1.0)], "A33"));
        }
        cols.push((vec![(9, 1.0)], "hx_ut"));
        cols.push((vec![(10, 1.0)], "hy_ut"));
        cols.push((vec![(11, 1.0)], "hz_ut"));
        let mut basis = DMatrix::zeros(12, cols.len());
        for (j, (entries, _)) in cols.iter().enumerate() {
            for &(i, v) in entries {
                basis[(i, j)] = v;
            }
        }
        Self {
            names: cols.into_iter().map(|c| c.1).collect(),
            basis,
        }
    }

    fn full(&self, x: &DVector<f64>) -> (Matrix3<f64>, Vector3<f64>) {
        let f = &self.basis * x;
        let a = Matrix3::identity() + Matrix3::from_row_slice(&f.as_slice()[..9]);
        (a, Vector3::new(f[9], f[10], f[11]))
    }
}

/// The least-squares problem: two residuals per pose.
#[derive(Debug, Clone)]
struct InstallProblem<'a> {
    poses: &'a [VehiclePose],
    reference: LocalFieldRef,
    param: &'a Parametrisation,
    x: DVector<f64>,
}

impl InstallProblem<'_> {
    /// The whitening of a stop's pair `(|m| − F, d·m − Z)`: `(1/σ₁, k, 1/σ₂')` with `w₁ = r₁/σ₁`,
    /// `w₂ = (r₂ − k·r₁)/σ₂'` ([`stop_whitening`]).
    fn whitening(&self, p: &VehiclePose) -> (f64, f64, f64) {
        stop_whitening(self.reference, p)
    }
}

/// The two residuals of a stop share its field noise: the intensity's `|m| − F` sees it along `m̂`, the
/// vertical's `d·m − Z` along `d`, and at the reference `m̂·d = sin I` (0.87 at a dip of 60°). Weighting them
/// as independent counts the vertical noise twice and the horizontal information (which fixes the hard iron
/// across the vertical) at a fraction of its worth, and the covariance says so: at 60° of dip it gave the
/// horizontal hard iron 2.8× the σ repeated swings show. With `cov = [[σ₁², c], [c, σ₂²]]`, `c = σ_f² sin I`:
/// `w₁ = r₁/σ₁`, `w₂ = (r₂ − (c/σ₁²)·r₁)/√(σ₂² − c²/σ₁²)`, independent and of unit variance. Returns
/// `(1/σ₁, c/σ₁², 1/√(σ₂² − c²/σ₁²))`.
pub(crate) fn stop_whitening(reference: LocalFieldRef, p: &VehiclePose) -> (f64, f64, f64) {
    let (s1, s2) = stop_sigmas(reference, p);
    let c = p.field_sigma_ut.max(1e-6).powi(2) * reference.dip_deg.to_radians().sin();
    let k = c / (s1 * s1);
    // σ₂'² = σ₂² − c²/σ₁² ≥ σ_f² cos² I + (H σ_d)² > 0; floored for a dip of ±90°.
    let s2w = (s2 * s2 - c * k).max(1e-12 * s2 * s2).sqrt();
    (1.0 / s1, k, 1.0 / s2w)
}

/// The 1σ of a stop's two residuals, µT: the intensity's `|m| − F` and the vertical's `d·m − Z` (its field
/// noise, and for the vertical its down direction's noise across the horizontal field).
pub(crate) fn stop_sigmas(reference: LocalFieldRef, p: &VehiclePose) -> (f64, f64) {
    let h = reference.field_ut * reference.dip_deg.to_radians().cos();
    let s1 = p.field_sigma_ut.max(1e-6);
    let s2 = (p.field_sigma_ut.powi(2) + (h * p.down_sigma_rad).powi(2))
        .sqrt()
        .max(1e-6);
    (s1, s2)
}

impl LeastSquaresProblem<f64, Dyn, Dyn> for InstallProblem<'_> {
    type ResidualStorage = Owned<f64, Dyn>;
    type JacobianStorage = Owned<f64, Dyn, Dyn>;
    type ParameterStorage = Owned<f64, Dyn>;

    fn set_params(&mut self, x: &DVector<f64>) {
        self.x.copy_from(x);
    }

    fn params(&self) -> DVector<f64> {
        self.x.clone()
    }

    fn residuals(&self) -> Option<OVector<f64, Dyn>> {
        let (a, h) = self.param.full(&self.x);
        let w = a.try_inverse()?;
        let z = self.reference.field_ut * self.reference.dip_deg.to_radians().sin();
        let mut r = DVector::zeros(2 * self.poses.len());
        for (i, p) in self.poses.iter().enumerate() {
            let m = w * (p.field_ut - h);
            let (u1, k, u2) = self.whitening(p);
            let (r1, r2) = (m.norm() - self.reference.field_ut, p.down.dot(&m) - z);
            r[2 * i] = r1 * u1;
            r[2 * i + 1] = (r2 - k * r1) * u2;
        }
        Some(r)
    }

    /// With `W = A⁻¹` and `m = W(f − h)`: `∂m/∂A_jk = −W·e_j·m_k` and `∂m/∂h = −W`; then `∂r₁ = m̂ᵀ∂m` and
    /// `∂r₂ = dᵀ∂m`, whitened as the residuals (`∂w₁ = ∂r₁/σ₁`, `∂w₂ = (∂r₂ − k∂r₁)/σ₂'`), mapped through the
    /// parametrisation's basis.
    fn jacobian(&self) -> Option<OMatrix<f64, Dyn, Dyn>> {
        let (a, h) = self.param.full(&self.x);
        let w = a.try_inverse()?;
        let mut jf = DMatrix::zeros(2 * self.poses.len(), 12);
        for (i, p) in self.poses.iter().enumerate() {
            let m = w * (p.field_ut - h);
            let (u1, kw, u2) = self.whitening(p);
            let mh = m.try_normalize(1e-300)?;
            // vᵀ·∂m/∂A_jk = −(Wᵀv)_j·m_k, for v = m̂ (r₁) and v = d (r₂).
            let (w1, w2) = (w.transpose() * mh, w.transpose() * p.down);
            for j in 0..3 {
                for k in 0..3 {
                    let (d1, d2) = (-w1[j] * m[k], -w2[j] * m[k]);
                    jf[(2 * i, 3 * j + k)] = d1 * u1;
                    jf[(2 * i + 1, 3 * j + k)] = (d2 - kw * d1) * u2;
                }
            }
            for k in 0..3 {
                let (d1, d2) = (-w1[k], -w2[k]);
                jf[(2 * i, 9 + k)] = d1 * u1;
                jf[(2 * i + 1, 9 + k)] = (d2 - kw * d1) * u2;
            }
        }
        Some(jf * &self.param.basis)
    }
}

/// The installation fit's view of static poses through the module's calibration.
pub fn vehicle_poses(
    module: &crate::calibrate::Corrector,
    poses: &[crate::pose::Pose],
) -> Vec<VehiclePose> {
    poses
        .iter()
        .filter_map(|p| {
            let a = module.accel(&p.accel);
            let down = (-a).try_normalize(1e-300)?;
            let field_ut = module.mag(&p.mag);
            // Per-axis noise through the corrections: RMS of the three axes.
            let field_sigma_ut = (module.mag_matrix * p.mag_sigma).norm() / 3f64.sqrt();
            let down_sigma_rad = (module.accel_matrix * p.accel_sigma).norm() / a.norm();
            Some(VehiclePose {
                t_start_s: p.t_start_s,
                down,
                field_ut,
                field_sigma_ut,
                down_sigma_rad,
            })
        })
        .collect()
}

/// Readings taken while the vehicle drives (circles between stops), for the headings its stops do not cover.
///
/// While the vehicle moves the accelerometer also measures its acceleration (braking, cornering), so there is
/// no down vector; the magnetometer is unaffected. A driving reading therefore carries the intensity equation
/// `r₁ = (|m| − F)/σ₁` only: it gets the stops' mean down vector (for its compass heading) with a 1 rad σ, which
/// takes its `r₂` out of the fit. The vertical equations, which fix the split between the horizontal field and
/// `Z`, come from the stops alone: at least [`MIN_STOPS_WITH_DRIVING`] of them are needed.
///
/// `samples` are `(t_s, magnetometer reading)` in time order; those inside a stop are skipped. One reading is
/// kept per `step_deg` of compass heading (at most `per_step` per sector of that width over the drive), with the
/// per-sample noise of the stops (their mean's σ times √samples). Returns nothing without enough stops.
pub fn driving_readings(
    module: &crate::calibrate::Corrector,
    stops: &[crate::pose::Pose],
    samples: &[(f64, Vector3<f64>)],
    step_deg: f64,
    per_step: usize,
) -> Vec<VehiclePose> {
    driving_readings_in(module, stops, samples, step_deg, per_step, None)
}

/// [`driving_readings`] with the headings binned through `frame` (a preliminary installation) when given: with
/// a large hard iron the module layer's heading does not go round, the corrected one does.
pub fn driving_readings_in(
    module: &crate::calibrate::Corrector,
    stops: &[crate::pose::Pose],
    samples: &[(f64, Vector3<f64>)],
    step_deg: f64,
    per_step: usize,
    frame: Option<&Installation>,
) -> Vec<VehiclePose> {
    let seen = vehicle_poses(module, stops);
    if seen.len() < MIN_STOPS_WITH_DRIVING || !(step_deg > 0.0) {
        return Vec::new();
    }
    let Some(down) = seen
        .iter()
        .map(|p| p.down)
        .sum::<Vector3<f64>>()
        .try_normalize(1e-12)
    else {
        return Vec::new();
    };
    let mut sigmas: Vec<f64> = stops
        .iter()
        .map(|p| {
            (module.mag_matrix * p.mag_sigma).norm() / 3f64.sqrt()
                * (p.samples.max(1) as f64).sqrt()
        })
        .filter(|s| s.is_finite())
        .collect();
    sigmas.sort_by(f64::total_cmp);
    let Some(&sample_sigma_ut) = sigmas.get(sigmas.len() / 2) else {
        return Vec::new();
    };
    let bins = (360.0 / step_deg).ceil() as usize;
    let mut counts = vec![0usize; bins.max(1)];
    let mut last: Option<f64> = None;
    let mut out = Vec::new();
    for &(t_s, raw) in samples {
        if stops.iter().any(|p| t_s >= p.t_start_s && t_s <= p.t_end_s) {
            continue;
        }
        let field_ut = module.mag(&raw);
        if !field_ut.iter().all(|v| v.is_finite()) {
            continue;
        }
        let seen = match frame {
            Some(f) => f.correct(&field_ut),
            None => Some(field_ut),
        };
        let Some(heading) = seen
            .and_then(|m| attitude(&(-down), &m))
            .map(|a| a.heading_deg)
        else {
            continue;
        };
        if last.is_some_and(|l| heading_difference_deg(heading, l).abs() < step_deg) {
            continue;
        }
        let bin = ((heading / step_deg) as usize).min(counts.len() - 1);
        if counts[bin] >= per_step {
            continue;
        }
        counts[bin] += 1;
        last = Some(heading);
        out.push(VehiclePose {
            t_start_s: t_s,
            down,
            field_ut,
            field_sigma_ut: sample_sigma_ut,
            down_sigma_rad: 1.0,
        });
    }
    out
}

/// What the installation fit gets from a drive: the stops, and — only when the stops do not go round — the
/// readings taken while driving ([`driving_readings_in`], one per 5° of heading, at most two per 5° sector).
/// Whether they go round is judged in the installation-corrected frame (a preliminary fit of the stops, or,
/// with too few stops for one, the field centred on the drive's mean), so that a large hard iron does not hide
/// headings the vehicle did drive. Returns the poses and how many of them are driving readings.
pub fn drive_poses(
    module: &crate::calibrate::Corrector,
    stops: &[crate::pose::Pose],
    samples: &[(f64, Vector3<f64>)],
    reference: LocalFieldRef,
) -> (Vec<VehiclePose>, usize) {
    let mut poses = vehicle_poses(module, stops);
    let frame = preliminary_fit(&poses, reference).or_else(|| {
        let all: Vec<Vector3<f64>> = samples.iter().map(|(_, m)| module.mag(m)).collect();
        centred_frame(&poses, &all, reference)
    });
    if !poses.is_empty() && missing_heading_sectors_in(&poses, frame.as_ref()).is_empty() {
        return (poses, 0);
    }
    let driving = driving_readings_in(module, stops, samples, 5.0, 2, frame.as_ref());
    let n = driving.len();
    poses.extend(driving);
    (poses, n)
}

/// Fewest stops for [`driving_readings`]: the vertical equations come from the stops only.
pub const MIN_STOPS_WITH_DRIVING: usize = 3;

/// Headings of the poses, degrees: through `frame` (an installation) when given, else as the module layer
/// reads them.
fn compass_headings(poses: &[VehiclePose], frame: Option<&Installation>) -> Vec<f64> {
    poses
        .iter()
        .filter_map(|p| {
            let m = match frame {
                Some(f) => f.correct(&p.field_ut)?,
                None => p.field_ut,
            };
            attitude(&(-p.down), &m).map(|a| a.heading_deg)
        })
        .collect()
}

/// The heading sectors with no pose, `[from, to)` degrees, as the module layer reads the headings (before any
/// installation correction: see [`missing_heading_sectors_in`]).
pub fn missing_heading_sectors(poses: &[VehiclePose]) -> Vec<(f64, f64)> {
    missing_heading_sectors_in(poses, None)
}

/// The heading sectors with no pose, `[from, to)` degrees, with the headings seen through `frame` (an
/// installation estimate; `None`: the module layer alone).
pub fn missing_heading_sectors_in(
    poses: &[VehiclePose],
    frame: Option<&Installation>,
) -> Vec<(f64, f64)> {
    let width = 360.0 / HEADING_SECTORS as f64;
    let headings = compass_headings(poses, frame);
    (0..HEADING_SECTORS)
        .map(|k| (k as f64 * width, (k + 1) as f64 * width))
        .filter(|(a, b)| !headings.iter().any(|h| h >= a && h < b))
        .collect()
}

/// A rough frame with no fit: hard iron only, the mean of the readings less the vertical field along the
/// stops' mean down (exact for readings spread evenly round a level circle). `None` without stops or readings.
fn centred_frame(
    stops: &[VehiclePose],
    readings: &[Vector3<f64>],
    reference: LocalFieldRef,
) -> Option<Installation> {
    let down = stops
        .iter()
        .map(|p| p.down)
        .sum::<Vector3<f64>>()
        .try_normalize(1e-12)?;
    let n = readings.len() + stops.len();
    if n == 0 {
        return None;
    }
    let mean = (readings.iter().sum::<Vector3<f64>>()
        + stops.iter().map(|p| p.field_ut).sum::<Vector3<f64>>())
        / n as f64;
    let z = reference.field_ut * reference.dip_deg.to_radians().sin();
    let mut inst = Installation::neutral(reference);
    inst.hard_iron_ut = mean - z * down;
    Some(inst)
}

/// The installation fit without the coverage judgement, as a frame to judge coverage in: `None` when it is not
/// possible (too few poses, no convergence).
fn preliminary_fit(poses: &[VehiclePose], reference: LocalFieldRef) -> Option<Installation> {
    if poses.len() < MIN_POSES || !all_finite(poses) {
        return None;
    }
    fit_unchecked(poses, reference).ok()
}

/// Fewest poses for the fit: two equations per pose, eight parameters at least, and room to judge them.
const MIN_POSES: usize = 8;

fn all_finite(poses: &[VehiclePose]) -> bool {
    poses.iter().all(|p| {
        p.down
            .iter()
            .chain(p.field_ut.iter())
            .all(|v| v.is_finite())
            && p.field_sigma_ut.is_finite()
            && p.down_sigma_rad.is_finite()
    })
}

fn solve(
    poses: &[VehiclePose],
    reference: LocalFieldRef,
    param: &Parametrisation,
) -> Result<(DVector<f64>, DMatrix<f64>, f64), FitError> {
    // Start at the centred hard iron (the last three parameters are h): with a hard iron larger than the
    // horizontal field a start at zero can fall into the mirror solution.
    let mut x = DVector::zeros(param.names.len());
    if let Some(start) = centred_frame(poses, &[], reference) {
        let k = x.len();
        x.rows_mut(k - 3, 3).copy_from(&start.hard_iron_ut);
    }
    let problem = InstallProblem {
        poses,
        reference,
        param,
        x,
    };
    let (problem, report) = LevenbergMarquardt::new()
        .with_patience(200)
        .minimize(problem);
    if !report.objective_function.is_finite() {
        return Err(FitError::stopped(&report.termination));
    }
    let (Some(r), Some(j)) = (problem.residuals(), problem.jacobian()) else {
        return Err(FitError::Degenerate);
    };
    let dof = (r.len() as f64 - param.names.len() as f64).max(1.0);
    let chi2 = r.norm_squared() / dof;
    let (inv, _) = invert_information(&j)?;
    Ok((problem.x.clone(), inv * chi2.max(1.0), chi2))
}

/// Estimates the installation from static poses at many headings.
///
/// Whether the poses go round is judged in the frame of the fit itself (the headings corrected by the estimate),
/// not as the module layer reads them: where the vehicle's hard iron exceeds the horizontal field the
/// uncorrected heading never goes round, although the vehicle did.
pub fn fit_installation(
    poses: &[VehiclePose],
    reference: LocalFieldRef,
) -> Result<Installation, InstallError> {
    if let Some(index) = poses
        .iter()
        .position(|p| !all_finite(std::slice::from_ref(p)))
    {
        return Err(InstallError::NotFinite { index });
    }
    let apparent = missing_heading_sectors(poses);
    if poses.len() < MIN_POSES {
        if !apparent.is_empty() {
            return Err(InstallError::TooFewHeadings {
                missing: apparent,
                hard_iron_dominates: false,
            });
        }
        return Err(InstallError::TooFewPoses {
            have: poses.len(),
            need: MIN_POSES,
        });
    }
    let inst = match fit_unchecked(poses, reference) {
        Ok(inst) => inst,
        Err(_) if !apparent.is_empty() => {
            let dominates =
                centred_frame(poses, &[], reference).is_some_and(|c| c.hard_iron_dominates());
            return Err(InstallError::TooFewHeadings {
                missing: apparent,
                hard_iron_dominates: dominates,
            });
        }
        Err(e) => return Err(e),
    };
    let missing = missing_heading_sectors_in(poses, Some(&inst));
    if !missing.is_empty() {
        return Err(InstallError::TooFewHeadings {
            missing,
            hard_iron_dominates: inst.hard_iron_dominates(),
        });
    }
    Ok(inst)
}

/// The fit itself, whatever headings the poses cover.
fn fit_unchecked(
    poses: &[VehiclePose],
    reference: LocalFieldRef,
) -> Result<Installation, InstallError> {
    let max_tilt_deg = poses
        .iter()
        .map(|p| p.down.z.clamp(-1.0, 1.0).acos().to_degrees())
        .fold(0.0, f64::max);
    // Try a₃ free; keep it only where the information fixes it.
    let with_a3 = Parametrisation::new(true, false);
    let (param, (x, cov, chi2), held) = match solve(poses, reference, &with_a3) {
        Ok((x, cov, chi2)) if (5..8).all(|k| cov[(k, k)].sqrt() <= A3_MAX_SIGMA) => {
            (with_a3, (x, cov, chi2), vec![Held::HeadingOffset])
        }
        _ => {
            let p = Parametrisation::new(false, false);
            let s = solve(poses, reference, &p).map_err(InstallError::Fit)?;
            (p, s, vec![Held::HeadingOffset, Held::VerticalSoftIron])
        }
    };
    // The soft iron's rotation about the vertical turns the field against the accelerometer: level stops do not
    // see it (it is a heading offset), tilted ones do through `d·m`. Free it where the tilts fix it.
    let estimate_a3 = !held.contains(&Held::VerticalSoftIron);
    let with_rotation = Parametrisation::new(estimate_a3, true);
    // With a₃ held its horizontal entries' error enters `d·m` under tilt as the rotation does, and the rotation's
    // 1σ does not hold it (turned brackets: estimates skewed to −0.4° on held a₃): measured only with a₃ free.
    let rotated = if estimate_a3 {
        solve(poses, reference, &with_rotation)
    } else {
        Err(FitError::Degenerate)
    };
    // Measured (the slopes fix it to ROTATION_MAX_SIGMA_RAD), it is kept only where it stands out of its own
    // noise: a symmetric iron's estimate is that noise, and taking it as the rotation makes every level
    // heading err by it (held-out big iron, 1σ 0.10-0.21°). Held, what was measured joins every heading's 1σ.
    let (param, (x, cov, chi2), rotation_measured_rad) = match rotated {
        Ok((xr, cr, c2r)) if cr[(3, 3)].sqrt() <= ROTATION_MAX_SIGMA_RAD => {
            let measured = (xr[3], cr[(3, 3)].sqrt());
            if measured.0.abs() > ROTATION_SIGNIFICANCE * measured.1 {
                (with_rotation, (xr, cr, c2r), Some(measured))
            } else {
                (param, (x, cov, chi2), Some(measured))
            }
        }
        _ => (param, (x, cov, chi2), None),
    };
    let (a, h) = param.full(&x);
    let w = a
        .try_inverse()
        .ok_or(InstallError::Fit(FitError::Degenerate))?;
    let z = reference.field_ut * reference.dip_deg.to_radians().sin();
    let n = poses.len() as f64;
    let (mut s1, mut s2) = (0.0, 0.0);
    for p in poses {
        let m = w * (p.field_ut - h);
        s1 += (m.norm() - reference.field_ut).powi(2);
        s2 += (p.down.dot(&m) - z).powi(2);
    }
    Ok(Installation {
        soft_iron: a,
        hard_iron_ut: h,
        held,
        covariance: cov,
        parameter_names: param.names.clone(),
        field_rms_ut: (s1 / n).sqrt(),
        vertical_rms_ut: (s2 / n).sqrt(),
        chi2_reduced: chi2,
        max_tilt_deg,
        poses: poses.len(),
        reference,
        rotation_measured_rad,
    })
}

/// Hard iron only, from stops at a known magnetic heading (a surveyed line, a dual-antenna GNSS): the field the
/// module should see there, from the local field and each stop's tilt, is subtracted from what it sees. Soft
/// iron stays neutral; the result is marked as such by `held`.
pub fn hard_iron_from_known_heading(
    poses: &[VehiclePose],
    reference: LocalFieldRef,
    magnetic_heading_deg: f64,
) -> Result<Installation, InstallError> {
    if poses.is_empty() {
        return Err(InstallError::TooFewPoses { have: 0, need: 1 });
    }
    let mut sum = Vector3::zeros();
    for (index, p) in poses.iter().enumerate() {
        if !p
            .down
            .iter()
            .chain(p.field_ut.iter())
            .all(|v| v.is_finite())
        {
            return Err(InstallError::NotFinite { index });
        }
        sum += p.field_ut - expected_body_field(p.down, magnetic_heading_deg, reference);
    }
    let h = sum / poses.len() as f64;
    let mut inst = Installation::neutral(reference);
    inst.hard_iron_ut = h;
    inst.poses = poses.len();
    let sigma = poses.iter().map(|p| p.field_sigma_ut).sum::<f64>()
        / poses.len() as f64
        / (poses.len() as f64).sqrt();
    inst.covariance = DMatrix::from_diagonal(&DVector::repeat(3, sigma * sigma));
    inst.parameter_names = vec!["hx_ut", "hy_ut", "hz_ut"];
    Ok(inst)
}

/// The Earth's field in body axes for a down vector and a magnetic heading: the body is turned to `heading`
/// about the vertical, then tilted so that its down axis is `down`.
pub fn expected_body_field(down: Vector3<f64>, heading_deg: f64, r: LocalFieldRef) -> Vector3<f64> {
    let (si, ci) = r.dip_deg.to_radians().sin_cos();
    let f_ned = Vector3::new(r.field_ut * ci, 0.0, r.field_ut * si);
    // Level frame of the body: x forward horizontal at `heading`, z down.
    let (sp, cp) = heading_deg.to_radians().sin_cos();
    let level = Vector3::new(cp * f_ned.x, -sp * f_ned.x, f_ned.z);
    // Tilt from level to `down`: the rotation that takes z onto `down` (smallest angle).
    let z = Vector3::z();
    let axis = z.cross(&down);
    let angle = z.dot(&down).clamp(-1.0, 1.0).acos();
    match nalgebra::Unit::try_new(axis, 1e-12) {
        Some(axis) => nalgebra::Rotation3::from_axis_angle(&axis, angle) * level,
        None => level,
    }
}

/// The classic deviation card of a compass installation: `δ = magnetic − compass heading` every 15° of compass
/// heading, before (module layer alone) and after (with the installation layer), and the coefficients of
/// `δ(ψ) = A + B sin ψ + C cos ψ + D sin 2ψ + E cos 2ψ`, degrees, with 1σ.
#[derive(Debug, Clone, PartialEq)]
pub struct DeviationCard {
    /// Compass headings, degrees (0, 15, …, 345).
    pub compass_heading_deg: Vec<f64>,
    /// Deviation before, degrees; NaN where the compass does not read that heading exactly once (a hard iron
    /// beyond the horizontal field: it never goes round).
    pub before_deg: Vec<f64>,
    /// Residual deviation after, degrees: 0 by construction for the estimate; see `after_sigma_deg`.
    pub after_deg: Vec<f64>,
    /// 1σ of the residual deviation after, from the installation's covariance, degrees.
    pub after_sigma_deg: Vec<f64>,
    /// A, B, C, D, E before, degrees; NaN when any of `before_deg` is.
    pub coefficients_before: [f64; 5],
    /// Their 1σ, degrees (from the installation's covariance).
    pub coefficients_before_sigma: [f64; 5],
    /// A, B, C, D, E after, degrees.
    pub coefficients_after: [f64; 5],
    /// Their 1σ, degrees.
    pub coefficients_after_sigma: [f64; 5],
    /// Whether A is known (a known heading took part); otherwise it is held at 0 and unknown.
    pub a_observed: bool,
}

/// The deviation card of an installation, level, at its reference field.
///
/// `before` is the exact deviation of the module layer alone: for each compass heading the magnetic heading
/// it is read at is found by bracketing on a 0.5° grid and bisection (no small-deviation fixed point, which
/// diverges at 30-60° of deviation); where the vehicle's hard iron exceeds the horizontal field the compass
/// reads some headings twice and others never, and those entries (and then the coefficients) are NaN.
///
/// The 1σ (`after_sigma_deg`, `coefficients_*_sigma`) propagate the fit's covariance through the exact
/// functions, not their linearisation: the parameters are moved ±1σ along each principal axis of the
/// covariance and the functions evaluated there, `σ² = Σⱼ ((f(x + sⱼ) − f(x))² + (f(x − sⱼ) − f(x))²)/2`
/// (exactly `gᵀPg` for a linear `f`). The residual deviation after, at magnetic heading ψ, is the heading the
/// moved installation reads from the field the estimate itself predicts there, less ψ.
pub fn deviation_card(inst: &Installation) -> DeviationCard {
    let psi: Vec<f64> = (0..24).map(|k| f64::from(k) * 15.0).collect();
    let before = deviation_before(inst, &psi);
    let moved = principal_moves(inst);
    let zero_at = vec![0.0; psi.len()];
    let after_sigma = spread(&moved, &zero_at, |m| residual_after(inst, m, &psi));
    let design = DMatrix::from_fn(psi.len(), 5, |i, j| {
        let p = psi[i].to_radians();
        match j {
            0 => 1.0,
            1 => p.sin(),
            2 => p.cos(),
            3 => (2.0 * p).sin(),
            _ => (2.0 * p).cos(),
        }
    });
    let pinv = (design.transpose() * &design)
        .try_inverse()
        .map(|i| i * design.transpose());
    let coefs = |curve: &[f64]| -> Vec<f64> {
        match &pinv {
            Some(p) if curve.iter().all(|v| v.is_finite()) => {
                (p * DVector::from_column_slice(curve))
                    .iter()
                    .copied()
                    .collect()
            }
            _ => vec![f64::NAN; 5],
        }
    };
    let before_coef = coefs(&before);
    let before_sigma = spread(&moved, &before_coef, |m| coefs(&deviation_before(m, &psi)));
    // After: the card's coefficients of the residual (0 for the estimate), with the residual's own spread.
    let after_sigma_coef = spread(&moved, &[0.0; 5], |m| coefs(&residual_after(inst, m, &psi)));
    let arr =
        |v: &[f64]| -> [f64; 5] { std::array::from_fn(|j| v.get(j).copied().unwrap_or(f64::NAN)) };
    DeviationCard {
        before_deg: before,
        after_deg: vec![0.0; psi.len()],
        after_sigma_deg: after_sigma,
        coefficients_before: arr(&before_coef),
        coefficients_before_sigma: arr(&before_sigma),
        coefficients_after: [0.0; 5],
        coefficients_after_sigma: arr(&after_sigma_coef),
        a_observed: !inst.held.contains(&Held::HeadingOffset),
        compass_heading_deg: psi,
    }
}

/// The compass heading the module layer reads, level, at magnetic heading `magnetic_deg`, with `inst` the
/// vehicle's iron; `None` where the sensed field is vertical.
fn compass_reading_deg(inst: &Installation, magnetic_deg: f64) -> Option<f64> {
    let sensed = inst.soft_iron * expected_body_field(Vector3::z(), magnetic_deg, inst.reference)
        + inst.hard_iron_ut;
    attitude(&Vector3::new(0.0, 0.0, -1.0), &sensed).map(|a| a.heading_deg)
}

/// `δ = magnetic − compass` at each compass heading in `compass_deg`: the magnetic heading where the compass
/// reads it, bracketed on a 0.5° grid and bisected; NaN where it is not unique (or never read).
fn deviation_before(inst: &Installation, compass_deg: &[f64]) -> Vec<f64> {
    const STEPS: usize = 720;
    let step = 360.0 / STEPS as f64;
    let grid: Vec<Option<f64>> = (0..=STEPS)
        .map(|k| compass_reading_deg(inst, k as f64 * step))
        .collect();
    compass_deg
        .iter()
        .map(|&c| {
            let g = |r: Option<f64>| r.map(|r| heading_difference_deg(r, c));
            let mut root = None;
            for k in 0..STEPS {
                let (Some(g0), Some(g1)) = (g(grid[k]), g(grid[k + 1])) else {
                    return f64::NAN;
                };
                // A sign change across 0, not the wrap at ±180°.
                let crosses = (g0 <= 0.0 && g1 > 0.0) || (g0 >= 0.0 && g1 < 0.0);
                if !crosses || (g1 - g0).abs() > 180.0 {
                    continue;
                }
                if root.is_some() {
                    return f64::NAN;
                }
                let (mut lo, mut hi, mut glo) = (k as f64 * step, (k + 1) as f64 * step, g0);
                for _ in 0..60 {
                    let mid = 0.5 * (lo + hi);
                    let Some(gm) = g(compass_reading_deg(inst, mid)) else {
                        return f64::NAN;
                    };
                    if (gm <= 0.0) == (glo <= 0.0) {
                        (lo, glo) = (mid, gm);
                    } else {
                        hi = mid;
                    }
                }
                root = Some(0.5 * (lo + hi));
            }
            root.map_or(f64::NAN, |m| heading_difference_deg(wrap_360(m), c))
        })
        .collect()
}

/// The residual deviation at magnetic headings `psi_deg` when `moved` corrects the field the estimate `inst`
/// predicts: the heading `moved` reads, less ψ, degrees.
fn residual_after(inst: &Installation, moved: &Installation, psi_deg: &[f64]) -> Vec<f64> {
    psi_deg
        .iter()
        .map(|&psi| {
            let sensed = inst.soft_iron * expected_body_field(Vector3::z(), psi, inst.reference)
                + inst.hard_iron_ut;
            moved
                .correct(&sensed)
                .and_then(|m| attitude(&Vector3::new(0.0, 0.0, -1.0), &m))
                .map_or(f64::NAN, |a| heading_difference_deg(a.heading_deg, psi))
        })
        .collect()
}

/// The installation moved by ±1σ along each principal axis of its covariance, in pairs; empty without a
/// covariance that matches its parameters.
fn principal_moves(inst: &Installation) -> Vec<(Installation, Installation)> {
    let k = inst.covariance.nrows();
    if k == 0 || inst.covariance.ncols() != k || !inst.covariance.iter().all(|v| v.is_finite()) {
        return Vec::new();
    }
    // The parameters as a linear image of the estimated ones (`full = N + B·x`), and x itself.
    let basis = if k == 3 && inst.parameter_names.first() == Some(&"hx_ut") {
        // Hard iron only (a known heading's fit): the basis is h itself.
        let mut b = DMatrix::zeros(12, 3);
        for j in 0..3 {
            b[(9 + j, j)] = 1.0;
        }
        b
    } else {
        let param = Parametrisation::new(
            !inst.held.contains(&Held::VerticalSoftIron),
            inst.parameter_names.contains(&ROTATION_NAME),
        );
        if param.names.len() != k {
            return Vec::new();
        }
        param.basis
    };
    let sym = (&inst.covariance + inst.covariance.transpose()) * 0.5;
    let eig = sym.symmetric_eigen();
    let mut out = Vec::with_capacity(k);
    for j in 0..k {
        let lambda = eig.eigenvalues[j];
        if !(lambda > 0.0) {
            continue;
        }
        let dx = eig.eigenvectors.column(j) * lambda.sqrt();
        let df = &basis * dx;
        let moved = |sign: f64| {
            let mut m = inst.clone();
            for i in 0..9 {
                m.soft_iron[(i / 3, i % 3)] += sign * df[i];
            }
            for i in 0..3 {
                m.hard_iron_ut[i] += sign * df[9 + i];
            }
            m
        };
        out.push((moved(1.0), moved(-1.0)));
    }
    out
}

/// The 1σ of each output of `f` about `at` (its value at the estimate) from the ±1σ moves: NaN where any move
/// gives NaN; 0 with no moves (no covariance).
fn spread(
    moves: &[(Installation, Installation)],
    at: &[f64],
    f: impl Fn(&Installation) -> Vec<f64>,
) -> Vec<f64> {
    let mut var = vec![0.0; at.len()];
    for (plus, minus) in moves {
        for v in [f(plus), f(minus)] {
            for (i, s) in var.iter_mut().enumerate() {
                let d = v.get(i).copied().unwrap_or(f64::NAN) - at[i];
                // Headings: the smallest difference.
                let d = if d.is_finite() {
                    heading_difference_deg(d, 0.0)
                } else {
                    f64::NAN
                };
                *s += 0.5 * d * d;
            }
        }
    }
    var.into_iter().map(f64::sqrt).collect()
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn reference() -> LocalFieldRef {
        LocalFieldRef {
            field_ut: 50.0,
            dip_deg: 60.0,
        }
    }

    fn poses(a: &Matrix3<f64>, h: &Vector3<f64>, tilt_deg: f64, n: usize) -> Vec<VehiclePose> {
        (0..n)
            .map(|k| {
                let heading = k as f64 * 360.0 / n as f64 + 3.0;
                let pitch = tilt_deg * (k as f64 * 1.7).sin();
                let roll = tilt_deg * (k as f64 * 2.3).cos();
                let c = crate::frame::body_from_ned(heading, pitch, roll);
                let down = c * Vector3::z();
                let r = reference();
                let f = c * crate::frame::field_ned(r.field_ut, r.dip_deg);
                VehiclePose {
                    t_start_s: k as f64,
                    down,
                    field_ut: a * f + h,
                    field_sigma_ut: 0.02,
                    down_sigma_rad: 1e-4,
                }
            })
            .collect()
    }

    fn sample_installation() -> (Matrix3<f64>, Vector3<f64>) {
        (
            Matrix3::new(1.03, 0.01, 0.02, 0.01, 0.98, -0.015, 0.012, -0.008, 1.01),
            Vector3::new(8.0, -5.0, 12.0),
        )
    }

    #[test]
    fn level_data_fix_the_horizontal_columns_and_hold_the_rest() {
        let (a, h) = sample_installation();
        let inst = fit_installation(&poses(&a, &h, 0.0, 36), reference()).unwrap();
        assert_eq!(inst.held, vec![Held::HeadingOffset, Held::VerticalSoftIron]);
        // Level heading is exact at every heading: the corrected field's horizontal part points where the
        // true one does, up to the held constant offset (here the true A's xy block is symmetric: zero).
        for p in poses(&a, &h, 0.0, 24) {
            let m = inst.correct(&p.field_ut).unwrap();
            let truth = a.try_inverse().unwrap() * (p.field_ut - h);
            let ht = attitude(&(-p.down), &truth).unwrap().heading_deg;
            let hm = attitude(&(-p.down), &m).unwrap().heading_deg;
            assert!(heading_difference_deg(ht, hm).abs() < 1e-6, "{ht} vs {hm}");
        }
        // The observable columns are the true ones.
        for (i, j) in [(0, 0), (0, 1), (1, 1), (2, 0), (2, 1)] {
            assert!((inst.soft_iron[(i, j)] - a[(i, j)]).abs() < 1e-6, "A{i}{j}");
        }
    }

    /// The truck of the review (seed 81 with the iron of `mkmod.py`): the bench-corrected installation is the
    /// module's soft iron around the truck's and the vehicle's, `S⁻¹·T·S·V`, whose horizontal block is turned
    /// by −0.32° about the vertical. Held symmetric, every level heading read 0.32° off; the swing's slopes fix
    /// it, and the card's A carries its 1σ.
    #[test]
    fn a_trucks_unsymmetric_soft_iron_is_seen_by_the_slopes() {
        let a = Matrix3::new(
            1.0759, 0.0822, -0.0694, 0.0712, 0.9182, 0.0587, -0.0697, 0.0689, 1.0255,
        );
        let h = Vector3::new(39.9, -44.1, 22.7);
        let inst = fit_installation(&poses(&a, &h, 5.0, 40), reference()).unwrap();
        assert!(inst.parameter_names.contains(&ROTATION_NAME));
        assert!(inst.held.contains(&Held::HeadingOffset));
        let w = a.try_inverse().unwrap();
        for p in poses(&a, &h, 0.0, 24) {
            let truth = attitude(&(-p.down), &(w * (p.field_ut - h)))
                .unwrap()
                .heading_deg;
            let m = inst.correct(&p.field_ut).unwrap();
            let hm = attitude(&(-p.down), &m).unwrap().heading_deg;
            assert!(
                heading_difference_deg(truth, hm).abs() < 0.03,
                "{truth} vs {hm}"
            );
        }
        let card = deviation_card(&inst);
        let a_sigma = card.coefficients_after_sigma[0];
        assert!(a_sigma > 0.005 && a_sigma < 0.2, "A ± {a_sigma}°");
        // Level stops cannot see it: held, and the level heading is off by the rotation.
        let level = fit_installation(&poses(&a, &h, 0.0, 40), reference()).unwrap();
        assert!(!level.parameter_names.contains(&ROTATION_NAME));
    }

    /// Stops of `(a, h)` on slopes up to `tilt_deg` with white noise of `sigma_ut` per axis on the field.
    fn noisy_poses(
        a: &Matrix3<f64>,
        h: &Vector3<f64>,
        tilt_deg: f64,
        n: usize,
        sigma_ut: f64,
        rng: &mut rand_chacha::ChaCha8Rng,
    ) -> Vec<VehiclePose> {
        use rand_distr::{Distribution, Normal};
        let noise = Normal::new(0.0, sigma_ut).unwrap();
        poses(a, h, tilt_deg, n)
            .into_iter()
            .map(|mut p| {
                p.field_ut += Vector3::from_fn(|_, _| noise.sample(rng));
                p.field_sigma_ut = sigma_ut;
                p
            })
            .collect()
    }

    /// A symmetric iron, 40 stops on slopes up to 4° with noise: the free fit's rotation is its noise, so it is held at 0 (no
    /// level heading off by it) but for about 0.27 % of swings, and what it measured is in every heading's 1σ.
    /// The same iron turned by 0.4° about the vertical is found and
    /// corrected. (Fitting the rotation wherever its 1σ was ≤ 0.2° took the noise for a rotation in every
    /// one of these swings.)
    #[test]
    fn the_soft_irons_rotation_is_estimated_only_where_it_stands_out_of_its_noise() {
        use rand::SeedableRng;
        let a = Matrix3::new(1.06, 0.04, -0.03, 0.04, 0.95, 0.05, -0.03, 0.05, 1.02);
        let h = Vector3::new(30.0, -20.0, 15.0);
        let turn = 0.4_f64.to_radians();
        let mut rotated = a;
        rotated[(1, 0)] += turn;
        rotated[(0, 1)] -= turn;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(81);
        let reps: u32 = 100;
        let (mut estimated, mut found) = (0u32, 0u32);
        let mut z2 = 0.0;
        for _ in 0..reps {
            let inst = fit_installation(&noisy_poses(&a, &h, 4.0, 40, 0.02, &mut rng), reference())
                .unwrap();
            let (r, sd) = inst.rotation_measured_rad.unwrap();
            assert!(sd.to_degrees() < 0.12, "1σ {}°", sd.to_degrees());
            z2 += (r / sd).powi(2);
            if inst.soft_iron_rotation_deg().is_some() {
                estimated += 1;
                continue;
            }
            let held = 0.5 * (inst.soft_iron[(1, 0)] - inst.soft_iron[(0, 1)]);
            assert!(held.abs() < 1e-12);
            // Held, what was measured is added to every heading's 1σ.
            assert!(inst.held_rotation_sigma_deg() >= sd.to_degrees());
            let with = fit_installation(
                &noisy_poses(&rotated, &h, 4.0, 40, 0.02, &mut rng),
                reference(),
            )
            .unwrap();
            if let Some((r, sd)) = with.soft_iron_rotation_deg() {
                found += 1;
                assert!((r - 0.4).abs() < 4.0 * sd, "{r}° ± {sd}°");
                assert_eq!(with.held_rotation_sigma_deg(), 0.0);
            }
        }
        // The fit's own σ is the estimate's spread (χ² of r/σ per swing near 1).
        let z_rms = (z2 / f64::from(reps)).sqrt();
        assert!(z_rms > 0.6 && z_rms < 1.4, "RMS of r/σ {z_rms}");
        assert!(
            estimated <= 3,
            "{estimated} of {reps} symmetric irons given a rotation"
        );
        assert!(
            found >= (reps - estimated) * 9 / 10,
            "0.4° found in {found} of {}",
            reps - estimated
        );
    }

    #[test]
    fn slopes_make_the_vertical_column_observable() {
        let (a, h) = sample_installation();
        let level = fit_installation(&poses(&a, &h, 0.0, 72), reference()).unwrap();
        let sloped = fit_installation(&poses(&a, &h, 5.0, 72), reference()).unwrap();
        assert!(level.held.contains(&Held::VerticalSoftIron));
        assert_eq!(sloped.held, vec![Held::HeadingOffset]);
        assert!((sloped.soft_iron - a).norm() < 1e-4, "{}", sloped.soft_iron);
        assert!(
            (sloped.hard_iron_ut - h).norm() < 1e-3,
            "{}",
            sloped.hard_iron_ut
        );
    }

    /// `--known-heading`: stopped at 123° (small tilts), hard iron only, soft iron neutral and marked so.
    #[test]
    fn hard_iron_from_a_known_heading() {
        let h = Vector3::new(8.0, -5.0, 12.0);
        let r = reference();
        let stops: Vec<VehiclePose> = (0..5)
            .map(|k| {
                let c = crate::frame::body_from_ned(123.0, 0.5 * k as f64, -0.3 * k as f64);
                VehiclePose {
                    t_start_s: k as f64,
                    down: c * Vector3::z(),
                    field_ut: c * crate::frame::field_ned(r.field_ut, r.dip_deg) + h,
                    field_sigma_ut: 0.02,
                    down_sigma_rad: 1e-4,
                }
            })
            .collect();
        let inst = hard_iron_from_known_heading(&stops, r, 123.0).unwrap();
        // The small-angle tilt frame of `expected_body_field` differs from ZYX Euler by ~pitch·roll/2.
        assert!(
            (inst.hard_iron_ut - h).norm() < 0.05,
            "{}",
            inst.hard_iron_ut
        );
        assert_eq!(inst.soft_iron, Matrix3::identity());
        assert_eq!(inst.held, vec![Held::HeadingOffset, Held::VerticalSoftIron]);
        assert_eq!(inst.parameter_names, ["hx_ut", "hy_ut", "hz_ut"]);
    }

    #[test]
    fn a_half_circle_is_refused_naming_the_headings() {
        let (a, h) = sample_installation();
        let half: Vec<VehiclePose> = poses(&a, &h, 0.0, 36).into_iter().take(18).collect();
        let err = fit_installation(&half, reference()).unwrap_err();
        assert!(matches!(err, InstallError::TooFewHeadings { .. }), "{err}");
        assert!(err.to_string().contains("°-"), "{err}");
    }

    #[test]
    fn the_jacobian_matches_central_differences() {
        let (a, h) = sample_installation();
        let p = poses(&a, &h, 4.0, 20);
        let param = Parametrisation::new(true, true);
        let mut problem = InstallProblem {
            poses: &p,
            reference: reference(),
            param: &param,
            x: DVector::from_fn(param.names.len(), |i, _| 0.01 * (i as f64 + 1.0)),
        };
        let j = problem.jacobian().unwrap();
        let x0 = problem.x.clone();
        for k in 0..x0.len() {
            let step = 1e-6;
            let mut xp = x0.clone();
            xp[k] += step;
            problem.set_params(&xp);
            let rp = problem.residuals().unwrap();
            let mut xm = x0.clone();
            xm[k] -= step;
            problem.set_params(&xm);
            let rm = problem.residuals().unwrap();
            problem.set_params(&x0);
            for i in 0..rp.len() {
                let numeric = (rp[i] - rm[i]) / (2.0 * step);
                assert!(
                    (numeric - j[(i, k)]).abs() <= 1e-4 * (1.0 + numeric.abs()),
                    "row {i} column {k}: {numeric} vs {}",
                    j[(i, k)]
                );
            }
        }
    }

    /// Level stops of a vehicle (iron `a`, `h` in its axes) as a module mounted with `mount`
    /// reads them (identity bench calibration: readings in m/s² and µT).
    fn mounted_stops(
        mount: &crate::mount::Mount,
        a: &Matrix3<f64>,
        h: &Vector3<f64>,
        n: usize,
    ) -> Vec<crate::pose::Pose> {
        let rt = mount.vehicle_from_module().transpose();
        poses(a, h, 0.0, n)
            .into_iter()
            .map(|p| crate::pose::Pose {
                t_start_s: p.t_start_s,
                t_end_s: p.t_start_s + 0.5,
                samples: 100,
                accel: rt * (-9.80665 * p.down),
                accel_sigma: Vector3::repeat(1e-4),
                mag: rt * p.field_ut,
                mag_sigma: Vector3::repeat(0.02),
                bridge_offset: None,
                temperature_c: None,
            })
            .collect()
    }

    /// A swing on each of the 24 standard mounts: declared, the module's readings are turned into the
    /// vehicle's axes and the level heading is exact; undeclared, the stops' down names a mount with the same
    /// down axis (or agrees, for the four yaws).
    #[test]
    fn a_swing_on_every_standard_mount() {
        use crate::calibrate::Corrector;
        use crate::mount::{mount_from_down, standard_mounts};
        let (a, h) = sample_installation();
        let identity = Corrector {
            accel_matrix: Matrix3::identity(),
            accel_bias: Vector3::zeros(),
            mag_matrix: Matrix3::identity(),
            mag_bias: Vector3::zeros(),
        };
        let mounts = standard_mounts();
        assert_eq!(mounts.len(), 24);
        for m in mounts {
            let stops = mounted_stops(&m, &a, &h, 36);
            let seen = vehicle_poses(&m.mounted_corrector(&identity), &stops);
            let inst = fit_installation(&seen, reference()).unwrap();
            for p in poses(&a, &h, 0.0, 24) {
                let truth = a.try_inverse().unwrap() * (p.field_ut - h);
                let ht = attitude(&(-p.down), &truth).unwrap().heading_deg;
                let hm = attitude(&(-p.down), &inst.correct(&p.field_ut).unwrap())
                    .unwrap()
                    .heading_deg;
                assert!(
                    heading_difference_deg(ht, hm).abs() < 1e-6,
                    "{m}: {ht} vs {hm}"
                );
            }
            // Undeclared: the mean down of the stops in the module's axes.
            let undeclared = vehicle_poses(&identity, &stops);
            let mean: Vector3<f64> = undeclared.iter().map(|p| p.down).sum();
            match mount_from_down(&mean, 20.0) {
                None => assert!(m.vehicle_from_module()[(2, 2)] > 0.99, "{m}"),
                Some((fit, _)) => {
                    let d = fit.vehicle_from_module()
                        * (m.vehicle_from_module().transpose() * Vector3::z());
                    assert!((d - Vector3::z()).norm() < 1e-9, "{m}: {fit}");
                }
            }
        }
    }

    /// A vehicle whose hard iron (40 µT horizontally) exceeds the horizontal field (25 µT): the module layer's
    /// heading never goes round, the corrected one does; the drive is accepted and the note is given.
    #[test]
    fn a_hard_iron_larger_than_the_horizontal_field_is_swung() {
        let a = Matrix3::new(1.06, 0.03, 0.0, 0.03, 0.93, 0.0, 0.02, -0.01, 1.0);
        let h = Vector3::new(36.0, -18.0, 20.0);
        let p = poses(&a, &h, 2.0, 20);
        assert!(
            !missing_heading_sectors(&p).is_empty(),
            "the apparent heading goes round"
        );
        let inst = fit_installation(&p, reference()).unwrap();
        assert!(inst.hard_iron_dominates());
        assert!(
            (inst.hard_iron_ut - h).xy().norm() < 0.01,
            "{}",
            inst.hard_iron_ut
        );
        assert!(missing_heading_sectors_in(&p, Some(&inst)).is_empty());
        // A half circle is still refused, with the note.
        let half: Vec<VehiclePose> = poses(&a, &h, 2.0, 40).into_iter().take(20).collect();
        let err = fit_installation(&half, reference()).unwrap_err();
        assert!(
            matches!(
                err,
                InstallError::TooFewHeadings {
                    hard_iron_dominates: true,
                    ..
                }
            ),
            "{err}"
        );
        assert!(err.to_string().contains("meaningless"), "{err}");
    }

    /// Level stops of an installation `(a, h)` at `n` headings with white noise of `sigma_ut` per axis on the
    /// field (the stops' averaged noise, as declared to the fit).
    fn noisy_level_poses(
        a: &Matrix3<f64>,
        h: &Vector3<f64>,
        n: usize,
        sigma_ut: f64,
        rng: &mut rand_chacha::ChaCha8Rng,
    ) -> Vec<VehiclePose> {
        use rand_distr::{Distribution, Normal};
        let noise = Normal::new(0.0, sigma_ut).unwrap();
        poses(a, h, 0.0, n)
            .into_iter()
            .map(|mut p| {
                p.field_ut += Vector3::from_fn(|_, _| noise.sample(rng));
                p.field_sigma_ut = sigma_ut;
                p
            })
            .collect()
    }

    /// The card's 1σ of the residual deviation against the error itself over many noisy repetitions of the
    /// same swing (20 level stops): within 2× either way at every heading, for a car's small iron and for
    /// trucks' (hard iron 20-40 µT, beyond the horizontal field of 25 µT in two of them, soft iron ±8 %), where
    /// deviation reaches 30-60° and more. Before the σ went through the exact deviation function the trucks'
    /// was thousands of degrees.
    #[test]
    fn the_residual_deviation_sigma_is_the_error_of_repeated_swings() {
        use rand::SeedableRng;
        let cases = [
            ("car", sample_installation().0, sample_installation().1),
            (
                "truck, h beyond H",
                Matrix3::new(1.07, -0.05, 0.03, -0.05, 0.93, 0.06, 0.03, 0.06, 1.04),
                Vector3::new(28.0, -17.0, 22.0),
            ),
            (
                "truck, h below H",
                Matrix3::new(0.92, 0.06, -0.04, 0.06, 1.08, 0.02, -0.04, 0.02, 0.95),
                Vector3::new(-12.0, 15.0, -30.0),
            ),
            (
                "truck, h 40 µT",
                Matrix3::new(1.08, 0.02, 0.0, 0.02, 1.05, -0.07, 0.0, -0.07, 0.96),
                Vector3::new(-20.0, -30.0, 17.0),
            ),
        ];
        let reps = 150;
        for (name, a, h) in cases {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(29);
            let r = reference();
            let horizontal = r.field_ut * r.dip_deg.to_radians().cos();
            let psi: Vec<f64> = (0..24).map(|k| f64::from(k) * 15.0).collect();
            let truth = Installation {
                soft_iron: a,
                hard_iron_ut: h,
                ..Installation::neutral(r)
            };
            let mut sq = vec![0.0; psi.len()];
            let mut predicted = vec![0.0; psi.len()];
            let mut judged = 0;
            let mut largest_deviation: f64 = 0.0;
            for rep in 0..reps {
                let inst =
                    fit_installation(&noisy_level_poses(&a, &h, 20, 0.05, &mut rng), r).unwrap();
                // The error of the fitted installation on the true (noise-free, level) field.
                for (i, e) in residual_after(&truth, &inst, &psi).iter().enumerate() {
                    sq[i] += e * e;
                }
                if rep % 15 == 0 {
                    let card = deviation_card(&inst);
                    for (p, s) in predicted.iter_mut().zip(&card.after_sigma_deg) {
                        *p += s;
                    }
                    judged += 1;
                    largest_deviation = card
                        .before_deg
                        .iter()
                        .filter(|v| v.is_finite())
                        .fold(largest_deviation, |m, v| m.max(v.abs()));
                }
            }
            let dominates = h.xy().norm() > horizontal;
            // The trucks' iron deviates the compass by 30° and more (or takes it round no more).
            assert!(
                name == "car" || dominates || largest_deviation > 30.0,
                "{name}: {largest_deviation}°"
            );
            let ratios: Vec<f64> = (0..psi.len())
                .map(|i| predicted[i] / f64::from(judged) / (sq[i] / f64::from(reps)).sqrt())
                .collect();
            eprintln!(
                "{name}: predicted / actual residual deviation over {reps} swings, every 15°: {:.2} to {:.2}; \
                 largest predicted {:.4}°, largest deviation {largest_deviation:.1}°",
                ratios.iter().copied().fold(f64::INFINITY, f64::min),
                ratios.iter().copied().fold(0.0, f64::max),
                predicted.iter().copied().fold(0.0, f64::max) / f64::from(judged)
            );
            for i in 0..psi.len() {
                let actual = (sq[i] / f64::from(reps)).sqrt();
                let pred = predicted[i] / f64::from(judged);
                assert!(
                    pred <= 2.0 * actual && actual <= 2.0 * pred,
                    "{name} at {}°: predicted {pred:.4}° vs {actual:.4}° RMS over {reps} swings",
                    psi[i]
                );
            }
        }
    }

    /// The card's exact deviation: a pure fore-aft hard iron of 20 µT against a horizontal field of 25 µT
    /// deflects the compass by `asin(h/H·sin ψ)`-like amounts up to 53°; the card's δ at each compass heading
    /// is the one that, added to it, gives the magnetic heading that reads there.
    #[test]
    fn the_card_is_exact_at_large_deviation() {
        let r = reference();
        let mut inst = Installation::neutral(r);
        inst.hard_iron_ut = Vector3::new(20.0, 0.0, 0.0);
        let card = deviation_card(&inst);
        let mut largest: f64 = 0.0;
        for (c, d) in card.compass_heading_deg.iter().zip(&card.before_deg) {
            assert!(d.is_finite(), "{c}°: {d}");
            let read = compass_reading_deg(&inst, wrap_360(c + d)).unwrap();
            assert!(
                heading_difference_deg(read, *c).abs() < 1e-9,
                "{c}°: reads {read}"
            );
            largest = largest.max(d.abs());
        }
        // asin(20/25) = 53.1°: the largest deviation of a circle offset by 0.8 of its radius (the card samples
        // it every 15° of compass heading).
        assert!(largest > 45.0 && largest <= 53.14, "{largest}");
        // A hard iron beyond the horizontal field: the compass never reads some headings, the card says so.
        inst.hard_iron_ut = Vector3::new(30.0, 0.0, 0.0);
        let card = deviation_card(&inst);
        assert!(card.before_deg.iter().any(|d| d.is_nan()));
        assert!(card.coefficients_before.iter().all(|v| v.is_nan()));
    }

    #[test]
    fn the_deviation_card_of_hard_iron_is_b_and_c() {
        // A fore-aft hard iron hx deflects north-pointing by atan(hx/H) at ψ = 90°: mostly B.
        let r = reference();
        let mut inst = Installation::neutral(r);
        inst.hard_iron_ut = Vector3::new(2.0, 0.0, 0.0);
        let card = deviation_card(&inst);
        let [a, b, c, d, e] = card.coefficients_before;
        let horizontal = r.field_ut * r.dip_deg.to_radians().cos();
        let expected_b = (2.0 / horizontal).asin().to_degrees();
        assert!((b.abs() - expected_b).abs() < 0.1, "B {b} vs {expected_b}");
        assert!(
            a.abs() < 0.05 && c.abs() < 0.05 && d.abs() < 0.1 && e.abs() < 0.1,
            "{a} {c} {d} {e}"
        );
    }

    #[test]
    fn the_expected_body_field_is_the_truth_models() {
        let r = reference();
        for (yaw, pitch, roll) in [(0.0, 0.0, 0.0), (123.0, 4.0, -3.0), (250.0, -5.0, 2.0)] {
            let c = crate::frame::body_from_ned(yaw, pitch, roll);
            let want = c * crate::frame::field_ned(r.field_ut, r.dip_deg);
            // The heading the level frame uses is the body's heading after tilt: only equal when small tilts
            // keep the yaw; compare the vertical component and magnitude, which do not depend on it.
            let got = expected_body_field(c * Vector3::z(), yaw, r);
            assert!((got.norm() - want.norm()).abs() < 1e-9);
            assert!(((c * Vector3::z()).dot(&got) - (c * Vector3::z()).dot(&want)).abs() < 1e-9);
        }
    }
}
