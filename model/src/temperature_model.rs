//! The temperature model of a calibration (eq. 2 with temperature-dependent scale and bias): its
//! coefficients and how it turns the calibration's corrector at `T₀` into the corrector at a temperature. The
//! estimation is [`crate::temperature`]'s.

use nalgebra::{Matrix3, Vector3};

use crate::corrector::Corrector;
use crate::pose::Pose;

/// Temperature coefficients per triad: `k_s` x, y, z, then `k_b` x, y, z.
pub const TEMPCO_COUNT: usize = 6;

/// A denominator `1 + k_s·ΔT` at or below this on any axis of either triad means no solution at that
/// temperature: `docs/protocol.md` 5.6 (the protocol crate's `MIN_TEMPERATURE_DENOMINATOR`), for the module
/// and the host alike. Half the sensitivity is beyond any first-order model; near 0 the division explodes.
pub const MIN_TEMPERATURE_DENOMINATOR: f64 = 0.5;

/// Names of the six coefficients in the order of [`TriadTemperature::coefficients`].
pub const TEMPCO_NAMES: [&str; TEMPCO_COUNT] = [
    "scale_x", "scale_y", "scale_z", "bias_x", "bias_y", "bias_z",
];

/// Where a coefficient's value comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CoefficientSource {
    /// Estimated from the poses.
    Fitted,
    /// Held at the prior: the poses do not determine it.
    Prior,
}

impl CoefficientSource {
    /// `"fitted"` or `"prior"`, for files and JSON.
    pub fn key(self) -> &'static str {
        match self {
            Self::Fitted => "fitted",
            Self::Prior => "prior",
        }
    }
}

/// One temperature coefficient.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Coefficient {
    /// The value (`k_s`: fraction per °C; `k_b`: counts per °C).
    pub value: f64,
    /// Its 1σ: from the fit (scaled by `max(1, χ²/dof)`) when fitted, the prior's when held.
    pub sigma: f64,
    /// Fitted or held at the prior.
    pub source: CoefficientSource,
    /// The 1σ the poses alone would give it, predicted from their information (∞: none at all).
    pub predicted_sigma: f64,
    /// For a held coefficient, the temperature span that would roughly determine it, °C (∞ when the poses
    /// carry no information on it); `None` when fitted.
    pub span_needed_c: Option<f64>,
}

impl Coefficient {
    pub(crate) fn prior(value: f64, sigma: f64) -> Self {
        Self {
            value,
            sigma,
            source: CoefficientSource::Prior,
            predicted_sigma: f64::INFINITY,
            span_needed_c: Some(f64::INFINITY),
        }
    }
}

/// One triad's temperature coefficients (see the module docs for the model).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TriadTemperature {
    /// `k_s` per axis, fraction per °C.
    pub scale_per_c: [Coefficient; 3],
    /// `k_b` per axis, counts per °C.
    pub bias_counts_per_c: [Coefficient; 3],
}

impl TriadTemperature {
    /// `k_s`.
    pub fn ks(&self) -> Vector3<f64> {
        Vector3::from_fn(|i, _| self.scale_per_c[i].value)
    }

    /// `k_b`, counts per °C.
    pub fn kb(&self) -> Vector3<f64> {
        Vector3::from_fn(|i, _| self.bias_counts_per_c[i].value)
    }

    /// The six coefficients in the order of [`TEMPCO_NAMES`].
    pub fn coefficients(&self) -> [Coefficient; TEMPCO_COUNT] {
        std::array::from_fn(|i| {
            if i < 3 {
                self.scale_per_c[i]
            } else {
                self.bias_counts_per_c[i - 3]
            }
        })
    }

    pub(crate) fn from_coefficients(c: [Coefficient; TEMPCO_COUNT]) -> Self {
        Self {
            scale_per_c: [c[0], c[1], c[2]],
            bias_counts_per_c: [c[3], c[4], c[5]],
        }
    }

    /// `D(ΔT) = 1 + k_s·ΔT` per axis; `None` when an axis is at or below [`MIN_TEMPERATURE_DENOMINATOR`] (the
    /// module's rule, so that host and module agree on when there is no solution).
    fn d(&self, dt_c: f64) -> Option<Vector3<f64>> {
        let d = self.ks().map(|k| 1.0 + k * dt_c);
        d.iter()
            .all(|v| *v > MIN_TEMPERATURE_DENOMINATOR)
            .then_some(d)
    }

    /// The reading as it would be at the reference temperature: `D(ΔT)⁻¹·(y − k_b·ΔT)`.
    pub fn to_reference(&self, y: &Vector3<f64>, dt_c: f64) -> Option<Vector3<f64>> {
        let d = self.d(dt_c)?;
        Some((y - self.kb() * dt_c).component_div(&d))
    }

    /// Whether any coefficient was fitted.
    pub fn any_fitted(&self) -> bool {
        self.coefficients()
            .iter()
            .any(|c| c.source == CoefficientSource::Fitted)
    }
}

/// The temperature model of a calibration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TemperatureModel {
    /// `T₀`: the temperature the calibration's scalar parameters hold at, °C.
    pub reference_c: f64,
    /// The lowest and highest temperature of the poses used, °C: outside, results are extrapolated.
    pub range_c: (f64, f64),
    /// The accelerometer's coefficients.
    pub accel: TriadTemperature,
    /// The magnetometer's coefficients.
    pub mag: TriadTemperature,
}

impl TemperatureModel {
    /// The corrector at `temperature_c` from the calibration's corrector at `T₀`:
    /// `u = C·D⁻¹·(y − (D·b + k_b·ΔT))`. `None` when the sensitivity would vanish. Callers outside this
    /// crate go through [`corrector_at_temperature`].
    pub(crate) fn corrector_at(&self, base: &Corrector, temperature_c: f64) -> Option<Corrector> {
        let dt = temperature_c - self.reference_c;
        let (da, dm) = (self.accel.d(dt)?, self.mag.d(dt)?);
        Some(Corrector {
            accel_matrix: base.accel_matrix * Matrix3::from_diagonal(&da.map(|v| 1.0 / v)),
            accel_bias: base.accel_bias.component_mul(&da) + self.accel.kb() * dt,
            mag_matrix: base.mag_matrix * Matrix3::from_diagonal(&dm.map(|v| 1.0 / v)),
            mag_bias: base.mag_bias.component_mul(&dm) + self.mag.kb() * dt,
        })
    }

    /// Whether `temperature_c` is outside the calibrated range (the result is an extrapolation).
    pub fn is_extrapolated(&self, temperature_c: f64) -> bool {
        !(temperature_c >= self.range_c.0 && temperature_c <= self.range_c.1)
    }

    /// Whether any coefficient of either triad was fitted (otherwise the model is the prior only).
    pub fn any_fitted(&self) -> bool {
        self.accel.any_fitted() || self.mag.any_fitted()
    }

    /// A pose moved to the reference temperature (readings and noise); `None` without a temperature.
    pub fn compensate(&self, pose: &Pose) -> Option<Pose> {
        let dt = pose.temperature_c? - self.reference_c;
        let (da, dm) = (self.accel.d(dt)?, self.mag.d(dt)?);
        Some(Pose {
            accel: self.accel.to_reference(&pose.accel, dt)?,
            accel_sigma: pose.accel_sigma.component_div(&da),
            mag: self.mag.to_reference(&pose.mag, dt)?,
            mag_sigma: pose.mag_sigma.component_div(&dm),
            ..*pose
        })
    }
}

/// The correction in force at a temperature ([`corrector_at_temperature`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AtTemperature {
    /// The corrector at the temperature.
    pub corrector: Corrector,
    /// Whether the temperature is outside the calibrated range; `None` without a model or a temperature
    /// (then the corrector is the calibration's at its reference temperature).
    pub extrapolated: Option<bool>,
}

/// The one place a calibration is applied at a temperature: `base` (the calibration at `T₀`) with the
/// temperature `model` at `temperature_c` (eq. 2 with `D(ΔT)` and `k_b·ΔT`, docs/protocol.md 5.6). Without a
/// model or a temperature (TEMPERATURE_INVALID: `ΔT = 0`) it is `base`.
///
/// `None` when the model has no solution there: a denominator `1 + k_s·ΔT` at or below
/// [`MIN_TEMPERATURE_DENOMINATOR`] on any axis of either triad. That sample then has no corrected reading and
/// no heading (5.6: HEADING_VALID clear), for every caller alike: none falls back to `base`.
pub fn corrector_at_temperature(
    base: &Corrector,
    model: Option<&TemperatureModel>,
    temperature_c: Option<f64>,
) -> Option<AtTemperature> {
    match (model, temperature_c) {
        (Some(m), Some(t)) => Some(AtTemperature {
            corrector: m.corrector_at(base, t)?,
            extrapolated: Some(m.is_extrapolated(t)),
        }),
        _ => Some(AtTemperature {
            corrector: *base,
            extrapolated: None,
        }),
    }
}
