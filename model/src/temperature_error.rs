//! The heading error that the temperature model's own uncertainty leaves at a temperature.
//!
//! [`crate::temperature`] corrects each triad at `T` with `u = C·D(ΔT)⁻¹·(y − D(ΔT)·b − k_b·ΔT)`,
//! `D(ΔT) = I + diag(k_s)·ΔT`, `ΔT = T − T₀` (eq. 5 with `S` and `b` drifting). Each of the twelve coefficients
//! `θ = (k_s,a, k_b,a, k_s,m, k_b,m)` is known to its 1σ `σₖ`: the fit's when fitted, the prior's when held. If
//! the module's true coefficients are `θ₀ + δ`, the heading computed with `θ₀` is off by, to first order,
//!
//! ```text
//! δψ(T, attitude) = Σₖ gₖ·δₖ,        gₖ = ∂ψ/∂θₖ  (readings held at those of the model θ₀ at T)
//! σ²ψ(T, attitude) = Σₖ gₖ²·σₖ²       (coefficients independent: the model records each one's 1σ only)
//! ```
//!
//! `ψ` is the tilt-compensated heading of [`crate::heading::attitude`] from the corrected pair. The readings at
//! an attitude `R` (body from NED) are the model's own at `T`: `y = D(ΔT)·(C⁻¹·u + b) + k_b·ΔT`, with
//! `u_a = R·(0, 0, −g)` and `u_m = R·(F cos I, 0, F sin I)` (`F` the field in the calibration's unit, `I` the
//! dip), so that the model at `θ₀` reads the heading exactly. `gₖ·σₖ` is taken by central differences of
//! `±10⁻³σₖ` (the heading is smooth there; the tests check it against closed forms and a Monte-Carlo draw of
//! the coefficients).
//!
//! The figure is the RMS of `σψ` over [`HEADINGS`] headings every [`HEADING_STEP_DEG`]° at level and at
//! ±[`TILT_DEG`]° of pitch and of roll (`5 × 24` attitudes), with the level-only RMS and the largest `σψ`
//! beside it. At `T₀` it is zero (`ΔT = 0`: no coefficient acts); it grows about linearly with `|ΔT|`. It is
//! the temperature model's share only: the calibration's own at `T₀` is
//! [`crate::calibrate::Calibration::predicted_heading_error_deg`].

use nalgebra::Vector3;
use thiserror::Error;

use crate::calibrate::{Calibration, Corrector};
use crate::frame::{body_from_ned, field_ned};
use crate::heading::heading_difference_deg;
use crate::temperature::{TemperatureModel, TriadTemperature, MIN_TEMPERATURE_DENOMINATOR};
use crate::temperature_model::corrector_at_temperature;

/// Headings of the attitude grid, one every [`HEADING_STEP_DEG`].
pub const HEADINGS: usize = 24;

/// Step of the attitude grid's headings, degrees.
pub const HEADING_STEP_DEG: f64 = 15.0;

/// Pitch and roll of the grid's tilted attitudes, degrees (each alone, either sign).
pub const TILT_DEG: f64 = 20.0;

/// The central differences' step, in units of each coefficient's 1σ.
const STEP_SIGMAS: f64 = 1e-3;

/// What the heading is computed against: local gravity, the field and its dip, in the calibration's units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeadingGeometry {
    /// `Q₁`, m/s².
    pub gravity_mps2: f64,
    /// `Q₂` in the magnetometer's corrected unit (µT, or 1 for a relative calibration).
    pub field: f64,
    /// Dip, degrees, positive down.
    pub dip_deg: f64,
}

impl HeadingGeometry {
    /// The calibration's own: its `Q` values and its estimated dip.
    pub fn of(cal: &Calibration) -> Self {
        Self {
            gravity_mps2: cal.settings.gravity_mps2,
            field: cal.mag.quality.reference,
            dip_deg: cal.alignment.dip_deg,
        }
    }
}

/// The predicted 1σ heading error from the temperature model's uncertainty at one temperature.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TemperatureHeadingError {
    /// The temperature, °C.
    pub temperature_c: f64,
    /// RMS of the 1σ over the whole grid (level and ±[`TILT_DEG`]° tilt), degrees.
    pub rms_deg: f64,
    /// RMS of the 1σ at level only, degrees.
    pub level_rms_deg: f64,
    /// The largest 1σ at one attitude of the grid, degrees.
    pub max_deg: f64,
    /// The temperature is outside the calibrated range (the model is extrapolated there).
    pub extrapolated: bool,
    /// No coefficient was fitted: the figure is the prior's uncertainty alone.
    pub prior_only: bool,
}

/// Why the heading error cannot be determined at a temperature.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum TemperatureHeadingErrorError {
    /// The calibration has no temperature model (its poses had no temperature, or the model was off).
    #[error(
        "the calibration has no temperature model: calibrate from a recording with a temperature_c column \
         and calibration.temperature_model = true"
    )]
    NoModel,
    /// The temperature is not a finite number.
    #[error("the temperature {temperature_c} °C is not a finite number")]
    NotFinite {
        /// What was given.
        temperature_c: f64,
    },
    /// The calibration's correction matrices have no inverse (never for one `calibrate` returns).
    #[error("the calibration's correction is singular: recalibrate")]
    Singular,
    /// Gravity, field or dip are not usable (zero, negative, not finite).
    #[error(
        "the {what} is not usable for a heading ({value}): check the calibration's references"
    )]
    BadGeometry {
        /// "gravity", "field" or "dip".
        what: &'static str,
        /// Its value.
        value: f64,
    },
    /// `1 + k_s·ΔT` is at or below [`MIN_TEMPERATURE_DENOMINATOR`] on an axis (or within 10⁻³σ of it): the model
    /// has no solution there, on the module as on the host.
    #[error(
        "the temperature model has no solution at {temperature_c} °C: 1 + k_s·ΔT = {denominator:.3} on the \
         {triad} {axis} axis (at most {MIN_TEMPERATURE_DENOMINATOR} is refused); stay nearer the reference \
         temperature"
    )]
    NoSolution {
        /// The temperature, °C.
        temperature_c: f64,
        /// "accelerometer" or "magnetometer".
        triad: &'static str,
        /// "x", "y" or "z".
        axis: &'static str,
        /// `1 + k_s·ΔT` there.
        denominator: f64,
    },
    /// A coefficient's 1σ is not a finite, non-negative number.
    #[error("the {triad} coefficient {index} has a 1σ of {sigma}: the calibration file is corrupt; recalibrate")]
    BadSigma {
        /// "accelerometer" or "magnetometer".
        triad: &'static str,
        /// Index in the order of [`crate::temperature::TEMPCO_NAMES`].
        index: usize,
        /// The value.
        sigma: f64,
    },
    /// The heading is undefined at every attitude (the field along gravity).
    #[error("the heading is undefined at a dip of {dip_deg}°")]
    NoHeading {
        /// The dip, degrees.
        dip_deg: f64,
    },
}

const AXES: [&str; 3] = ["x", "y", "z"];

/// The twelve coefficients as (triad, index into the six, value, 1σ).
fn coefficients(model: &TemperatureModel) -> Vec<(usize, usize, f64, f64)> {
    [&model.accel, &model.mag]
        .iter()
        .enumerate()
        .flat_map(|(t, tt)| {
            tt.coefficients()
                .into_iter()
                .enumerate()
                .map(move |(i, c)| (t, i, c.value, c.sigma))
        })
        .collect()
}

/// The model with one coefficient set to `value`.
fn with_coefficient(
    model: &TemperatureModel,
    triad: usize,
    index: usize,
    value: f64,
) -> TemperatureModel {
    let mut m = *model;
    let t: &mut TriadTemperature = if triad == 0 { &mut m.accel } else { &mut m.mag };
    if index < 3 {
        t.scale_per_c[index].value = value;
    } else {
        t.bias_counts_per_c[index - 3].value = value;
    }
    m
}

/// The grid's attitudes as (body from NED, level).
fn grid() -> Vec<(nalgebra::Matrix3<f64>, bool)> {
    let tilts: [(f64, f64); 5] = [
        (0.0, 0.0),
        (TILT_DEG, 0.0),
        (-TILT_DEG, 0.0),
        (0.0, TILT_DEG),
        (0.0, -TILT_DEG),
    ];
    tilts
        .iter()
        .enumerate()
        .flat_map(|(ti, &(pitch, roll))| {
            (0..HEADINGS).map(move |k| {
                (
                    body_from_ned(k as f64 * HEADING_STEP_DEG, pitch, roll),
                    ti == 0,
                )
            })
        })
        .collect()
}

/// Refuses a temperature where `1 + k_s·ΔT` is at or below the guard on an axis of either triad.
fn check_denominators(
    model: &TemperatureModel,
    temperature_c: f64,
) -> Result<(), TemperatureHeadingErrorError> {
    let dt = temperature_c - model.reference_c;
    for (triad, t) in [
        ("accelerometer", &model.accel),
        ("magnetometer", &model.mag),
    ] {
        for (axis, k) in t.ks().iter().enumerate() {
            let denominator = 1.0 + k * dt;
            if !(denominator > MIN_TEMPERATURE_DENOMINATOR) {
                return Err(TemperatureHeadingErrorError::NoSolution {
                    temperature_c,
                    triad,
                    axis: AXES[axis],
                    denominator,
                });
            }
        }
    }
    Ok(())
}

/// The noise-free readings of the model `θ₀` at `temperature_c` for an attitude: `y = D·(C⁻¹·u + b) + k_b·ΔT`.
fn readings_at(
    model: &TemperatureModel,
    base: &Corrector,
    (accel_inv, mag_inv): (&nalgebra::Matrix3<f64>, &nalgebra::Matrix3<f64>),
    geometry: &HeadingGeometry,
    body_from_ned_m: &nalgebra::Matrix3<f64>,
    temperature_c: f64,
) -> (Vector3<f64>, Vector3<f64>) {
    let dt = temperature_c - model.reference_c;
    let ua = body_from_ned_m * Vector3::new(0.0, 0.0, -geometry.gravity_mps2);
    let um = body_from_ned_m * field_ned(geometry.field, geometry.dip_deg);
    let drift = |t: &TriadTemperature, y_ref: Vector3<f64>| {
        y_ref.component_mul(&t.ks().map(|k| 1.0 + k * dt)) + t.kb() * dt
    };
    (
        drift(&model.accel, accel_inv * ua + base.accel_bias),
        drift(&model.mag, mag_inv * um + base.mag_bias),
    )
}

/// The predicted 1σ heading error from the temperature model's uncertainty at `temperature_c` (module docs):
/// `base` is the calibration's corrector at `T₀` (alignment included), `geometry` its gravity, field and dip.
pub fn heading_error_at(
    base: &Corrector,
    model: &TemperatureModel,
    geometry: &HeadingGeometry,
    temperature_c: f64,
) -> Result<TemperatureHeadingError, TemperatureHeadingErrorError> {
    type E = TemperatureHeadingErrorError;
    if !temperature_c.is_finite() {
        return Err(E::NotFinite { temperature_c });
    }
    for (what, value, ok) in [
        (
            "gravity",
            geometry.gravity_mps2,
            geometry.gravity_mps2 > 0.0 && geometry.gravity_mps2.is_finite(),
        ),
        (
            "field",
            geometry.field,
            geometry.field > 0.0 && geometry.field.is_finite(),
        ),
        ("dip", geometry.dip_deg, geometry.dip_deg.abs() <= 90.0),
    ] {
        if !ok {
            return Err(E::BadGeometry { what, value });
        }
    }
    check_denominators(model, temperature_c)?;
    let coefficients = coefficients(model);
    for &(t, index, _, sigma) in &coefficients {
        if !(sigma >= 0.0 && sigma.is_finite()) {
            return Err(E::BadSigma {
                triad: ["accelerometer", "magnetometer"][t],
                index,
                sigma,
            });
        }
    }
    let (Some(accel_inv), Some(mag_inv)) = (
        base.accel_matrix.try_inverse(),
        base.mag_matrix.try_inverse(),
    ) else {
        return Err(E::Singular);
    };
    let heading = |m: &TemperatureModel, ya: &Vector3<f64>, ym: &Vector3<f64>| {
        corrector_at_temperature(base, Some(m), Some(temperature_c))
            .and_then(|at| at.corrector.attitude(ya, ym))
            .map(|a| a.heading_deg)
    };
    let (mut sum_all, mut n_all, mut sum_level, mut n_level, mut max_deg) =
        (0.0, 0usize, 0.0, 0usize, 0.0f64);
    for (r, level) in grid() {
        let (ya, ym) = readings_at(
            model,
            base,
            (&accel_inv, &mag_inv),
            geometry,
            &r,
            temperature_c,
        );
        if heading(model, &ya, &ym).is_none() {
            continue;
        }
        let mut var = 0.0;
        for &(t, i, value, sigma) in &coefficients {
            if sigma == 0.0 {
                continue;
            }
            let h = STEP_SIGMAS * sigma;
            let plus = heading(&with_coefficient(model, t, i, value + h), &ya, &ym);
            let minus = heading(&with_coefficient(model, t, i, value - h), &ya, &ym);
            let (Some(plus), Some(minus)) = (plus, minus) else {
                // Only a step across the guard can lose the heading here.
                let dt = temperature_c - model.reference_c;
                return Err(E::NoSolution {
                    temperature_c,
                    triad: ["accelerometer", "magnetometer"][t],
                    axis: AXES[i % 3],
                    denominator: 1.0 + value * dt,
                });
            };
            // gₖ·σₖ, degrees.
            let g_sigma = heading_difference_deg(plus, minus) / (2.0 * STEP_SIGMAS);
            var += g_sigma * g_sigma;
        }
        sum_all += var;
        n_all += 1;
        if level {
            sum_level += var;
            n_level += 1;
        }
        max_deg = max_deg.max(var.sqrt());
    }
    if n_all == 0 {
        return Err(E::NoHeading {
            dip_deg: geometry.dip_deg,
        });
    }
    let rms = |s: f64, n: usize| {
        if n == 0 {
            f64::NAN
        } else {
            (s / n as f64).sqrt()
        }
    };
    Ok(TemperatureHeadingError {
        temperature_c,
        rms_deg: rms(sum_all, n_all),
        level_rms_deg: rms(sum_level, n_level),
        max_deg,
        extrapolated: model.is_extrapolated(temperature_c),
        prior_only: !model.any_fitted(),
    })
}

/// [`heading_error_at`] for a calibration, at its own corrector and [`HeadingGeometry::of`].
pub fn calibration_heading_error_at(
    cal: &Calibration,
    temperature_c: f64,
) -> Result<TemperatureHeadingError, TemperatureHeadingErrorError> {
    let model = cal
        .temperature
        .as_ref()
        .ok_or(TemperatureHeadingErrorError::NoModel)?;
    let base = cal
        .corrector()
        .ok_or(TemperatureHeadingErrorError::Singular)?;
    heading_error_at(&base, model, &HeadingGeometry::of(cal), temperature_c)
}

/// The temperatures to report a calibration's figure at: the calibrated range's ends and the operating range's
/// ends, ascending, those within 0.05 °C of another left out.
pub fn report_temperatures_c(model: &TemperatureModel, operating_range_c: (f64, f64)) -> Vec<f64> {
    let mut t: Vec<f64> = [
        model.range_c.0,
        model.range_c.1,
        operating_range_c.0,
        operating_range_c.1,
    ]
    .into_iter()
    .filter(|t| t.is_finite())
    .collect();
    t.sort_by(f64::total_cmp);
    t.dedup_by(|a, b| (*a - *b).abs() < 0.05);
    t
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use crate::calibrate::{CalibrationSettings, FieldReference};
    use crate::temperature::{
        calibrate_with_temperature, Coefficient, CoefficientSource, TemperatureSettings,
    };
    use crate::truth::{
        MotionScript, MotionSettings, SampleStream, TemperatureScript, TruthModule,
    };
    use nalgebra::Matrix3;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, StandardNormal};

    fn coefficient(value: f64, sigma: f64) -> Coefficient {
        Coefficient {
            value,
            sigma,
            source: CoefficientSource::Prior,
            predicted_sigma: f64::INFINITY,
            span_needed_c: Some(f64::INFINITY),
        }
    }

    fn triad(ks: [f64; 3], ks_sigma: [f64; 3], kb_sigma: [f64; 3]) -> TriadTemperature {
        TriadTemperature {
            scale_per_c: std::array::from_fn(|i| coefficient(ks[i], ks_sigma[i])),
            bias_counts_per_c: std::array::from_fn(|i| coefficient(0.0, kb_sigma[i])),
        }
    }

    /// 1000 counts per m/s², 10 counts per µT, no bias: the closed forms' corrector.
    fn plain_corrector() -> Corrector {
        Corrector {
            accel_matrix: Matrix3::identity() / 1000.0,
            accel_bias: Vector3::zeros(),
            mag_matrix: Matrix3::identity() / 10.0,
            mag_bias: Vector3::zeros(),
        }
    }

    const GEOMETRY: HeadingGeometry = HeadingGeometry {
        gravity_mps2: 9.80665,
        field: 50.0,
        dip_deg: 60.0,
    };

    /// Level, a magnetometer scale error `ε` on x and y turns the heading by `½·sin 2ψ·(ε_y − ε_x)`, and a
    /// bias error `δ` (field units) by `(δ_y cos ψ + δ_x sin ψ)/H`. With `ε = −δk_s·ΔT/D` and
    /// `δ = −C·δk_b·ΔT/D`, over headings every 15° the level RMS is
    /// `|ΔT|/D·√((σ²_s,x + σ²_s,y)/8 + c²(σ²_b,x + σ²_b,y)/(2H²))` radians (`c` = 0.1 µT per count).
    #[test]
    fn level_figure_matches_the_closed_form_for_the_magnetometer() {
        let (sx, sy, sz) = (5e-4, 3e-4, 7e-4);
        let (bx, by) = (0.2, 0.1);
        let ks = -0.003;
        let model = TemperatureModel {
            reference_c: 25.0,
            range_c: (25.0, 25.0),
            accel: triad([0.0; 3], [0.0; 3], [0.0; 3]),
            mag: triad([ks; 3], [sx, sy, sz], [bx, by, 0.0]),
        };
        for t in [-30.0, 70.0] {
            let e = heading_error_at(&plain_corrector(), &model, &GEOMETRY, t).unwrap();
            let dt = t - 25.0_f64;
            let d = 1.0 + ks * dt;
            let h = GEOMETRY.field * GEOMETRY.dip_deg.to_radians().cos();
            let want = (dt.abs() / d
                * ((sx * sx + sy * sy) / 8.0 + 0.01 * (bx * bx + by * by) / (2.0 * h * h)).sqrt())
            .to_degrees();
            assert!(
                (e.level_rms_deg - want).abs() < 1e-3 * want,
                "{t} °C: {} vs {want}",
                e.level_rms_deg
            );
            assert!(e.extrapolated && e.prior_only);
            assert!(e.max_deg >= e.rms_deg && e.rms_deg > 0.0);
        }
        // At the reference no coefficient acts.
        let e = heading_error_at(&plain_corrector(), &model, &GEOMETRY, 25.0).unwrap();
        assert_eq!((e.rms_deg, e.level_rms_deg, e.max_deg), (0.0, 0.0, 0.0));
        assert!(!e.extrapolated);
    }

    /// Independent of the differences: draw the module's true coefficients from `N(θ₀, σ²)`, make its readings
    /// with them and correct them with `θ₀`; the RMS heading error over draws and the grid is the figure.
    #[test]
    fn figure_matches_a_monte_carlo_draw_of_the_coefficients() {
        let module = TruthModule::random(7);
        let base = crate::evaluate::oracle_corrector(&module).unwrap();
        let geometry = HeadingGeometry {
            gravity_mps2: module.environment.gravity_mps2,
            field: module.environment.field_ut,
            dip_deg: module.environment.dip_deg,
        };
        let model = TemperatureModel::from_prior(
            25.0,
            &TemperatureSettings::default(),
            &module.accel.scalar.scale,
            &module.mag.scalar.scale,
            1.0,
        );
        let t = -30.0;
        let predicted = heading_error_at(&base, &model, &geometry, t).unwrap();
        let (ai, mi) = (
            base.accel_matrix.try_inverse().unwrap(),
            base.mag_matrix.try_inverse().unwrap(),
        );
        let corrector = model.corrector_at(&base, t).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let coefficients = coefficients(&model);
        let (mut sum, mut n) = (0.0, 0usize);
        for _ in 0..1500 {
            let mut truth = model;
            for &(tr, i, value, sigma) in &coefficients {
                let z: f64 = StandardNormal.sample(&mut rng);
                truth = with_coefficient(&truth, tr, i, value + sigma * z);
            }
            for (r, _) in grid() {
                let (ya, ym) = readings_at(&truth, &base, (&ai, &mi), &geometry, &r, t);
                let want = crate::frame::euler_deg(&r).0;
                let got = corrector.attitude(&ya, &ym).unwrap().heading_deg;
                sum += heading_difference_deg(got, want).powi(2);
                n += 1;
            }
        }
        let mc = (sum / n as f64).sqrt();
        assert!(
            (mc / predicted.rms_deg - 1.0).abs() < 0.05,
            "Monte-Carlo {mc}° vs linear {}°",
            predicted.rms_deg
        );
        assert!(predicted.rms_deg > 0.5, "{predicted:?}");
    }

    fn hand_held(
        module: &TruthModule,
        settings: MotionSettings,
        seed: u64,
    ) -> Vec<crate::pose::Pose> {
        let mut det = crate::pose::PoseDetector::new(crate::pose::DetectorSettings::default());
        for s in SampleStream::new(
            module.clone(),
            &MotionScript::HandHeld { poses: 60 },
            settings,
            seed,
        ) {
            det.push(crate::evaluate::to_sample(&s));
        }
        det.finish();
        det.poses().to_vec()
    }

    fn settings_for(module: &TruthModule) -> CalibrationSettings {
        CalibrationSettings {
            gravity_mps2: module.environment.gravity_mps2,
            field: FieldReference::Absolute {
                field_ut: module.environment.field_ut,
            },
            ..CalibrationSettings::default()
        }
    }

    /// The true RMS heading error over the grid of a calibration applied to the truth module at `t`.
    fn actual_error_deg(module: &TruthModule, cal: &Calibration, t: f64) -> f64 {
        let env = module.environment;
        let at = module.at_temperature(t);
        let (c, _) = cal.corrector_at(Some(t)).unwrap();
        let grid = grid();
        let sum: f64 = grid
            .iter()
            .map(|(r, _)| {
                let ya = at
                    .accel
                    .reading(&(r * Vector3::new(0.0, 0.0, -env.gravity_mps2)));
                let ym = at.mag_reading(
                    &(r * field_ned(env.field_ut, env.dip_deg)),
                    &Vector3::zeros(),
                );
                let got = c.attitude(&ya, &ym).unwrap().heading_deg;
                heading_difference_deg(got, crate::frame::euler_deg(r).0).powi(2)
            })
            .sum();
        (sum / grid.len() as f64).sqrt()
    }

    /// Seeded synthetic modules: a calibration at 25 °C (prior only) is told nothing at 25 °C and degrees at
    /// −30 °C, in line with what the module really shows there; one over 0-40 °C (fitted) much less.
    #[test]
    fn prior_only_at_one_temperature_against_a_fitted_span() {
        let module = TruthModule::random(3);
        let one = hand_held(&module, MotionSettings::default(), 1);
        let (cal, _) = calibrate_with_temperature(
            &one,
            &settings_for(&module),
            &TemperatureSettings::default(),
        )
        .unwrap();
        let model = cal.temperature.unwrap();
        assert!(!model.any_fitted());
        let mut without = cal.clone();
        without.temperature = None;
        assert_eq!(
            calibration_heading_error_at(&without, 0.0),
            Err(TemperatureHeadingErrorError::NoModel)
        );
        let at_ref = calibration_heading_error_at(&cal, model.reference_c).unwrap();
        let cold = calibration_heading_error_at(&cal, -30.0).unwrap();
        assert!(at_ref.rms_deg < 1e-9, "{at_ref:?}");
        assert!(cold.prior_only && cold.extrapolated);
        assert!(cold.rms_deg > 1.0 && cold.rms_deg < 10.0, "{cold:?}");
        // The module's true error there is of that size (one module: within 3σ, and not ≪ 1σ).
        let actual = actual_error_deg(&module, &cal, -30.0);
        assert!(
            actual < 3.0 * cold.rms_deg && actual > 0.1 * cold.rms_deg,
            "actual {actual}° vs predicted {}°",
            cold.rms_deg
        );

        let heated = MotionSettings {
            temperature_script: Some(TemperatureScript::Heater {
                start_c: 0.0,
                end_c: 40.0,
                rate_c_per_s: 0.15,
            }),
            rate_hz: 50.0,
            ..MotionSettings::default()
        };
        let span = hand_held(&module, heated, 8);
        let (wide, _) = calibrate_with_temperature(
            &span,
            &settings_for(&module),
            &TemperatureSettings::default(),
        )
        .unwrap();
        assert!(wide.temperature.unwrap().any_fitted());
        let wide_cold = calibration_heading_error_at(&wide, -30.0).unwrap();
        assert!(!wide_cold.prior_only && wide_cold.extrapolated);
        assert!(
            wide_cold.rms_deg < 0.1 * cold.rms_deg,
            "{} vs {}",
            wide_cold.rms_deg,
            cold.rms_deg
        );
        let actual = actual_error_deg(&module, &wide, -30.0);
        assert!(
            actual < 3.0 * wide_cold.rms_deg + 3.0 * wide.predicted_heading_error_deg,
            "actual {actual}° vs predicted {}°",
            wide_cold.rms_deg
        );
    }

    #[test]
    fn typed_errors() {
        let model = TemperatureModel {
            reference_c: 25.0,
            range_c: (20.0, 30.0),
            accel: triad([0.0; 3], [1e-4; 3], [0.1; 3]),
            mag: triad([0.0, 0.0, -0.02], [1e-4; 3], [0.1; 3]),
        };
        let c = plain_corrector();
        // k_s = −0.02 /°C: 1 + k_s·ΔT = 0.5 at 50 °C.
        assert!(heading_error_at(&c, &model, &GEOMETRY, 49.9).is_ok());
        assert!(matches!(
            heading_error_at(&c, &model, &GEOMETRY, 50.0),
            Err(TemperatureHeadingErrorError::NoSolution {
                triad: "magnetometer",
                axis: "z",
                ..
            })
        ));
        assert!(matches!(
            heading_error_at(&c, &model, &GEOMETRY, f64::NAN),
            Err(TemperatureHeadingErrorError::NotFinite { .. })
        ));
        let polar = HeadingGeometry {
            dip_deg: 90.0,
            ..GEOMETRY
        };
        assert_eq!(
            heading_error_at(&c, &model, &polar, 0.0),
            Err(TemperatureHeadingErrorError::NoHeading { dip_deg: 90.0 })
        );
        let no_field = HeadingGeometry {
            field: 0.0,
            ..GEOMETRY
        };
        assert!(matches!(
            heading_error_at(&c, &model, &no_field, 0.0),
            Err(TemperatureHeadingErrorError::BadGeometry { what: "field", .. })
        ));
        let singular = Corrector {
            mag_matrix: Matrix3::zeros(),
            ..c
        };
        assert_eq!(
            heading_error_at(&singular, &model, &GEOMETRY, 0.0),
            Err(TemperatureHeadingErrorError::Singular)
        );
        let mut bad = model;
        bad.accel.bias_counts_per_c[1].sigma = f64::INFINITY;
        assert!(matches!(
            heading_error_at(&c, &bad, &GEOMETRY, 0.0),
            Err(TemperatureHeadingErrorError::BadSigma {
                triad: "accelerometer",
                index: 4,
                ..
            })
        ));
    }

    #[test]
    fn report_temperatures_are_the_ends_of_both_ranges() {
        let model = TemperatureModel {
            reference_c: 25.0,
            range_c: (25.0, 25.02),
            accel: triad([0.0; 3], [0.0; 3], [0.0; 3]),
            mag: triad([0.0; 3], [0.0; 3], [0.0; 3]),
        };
        assert_eq!(
            report_temperatures_c(&model, (70.0, -30.0)),
            [-30.0, 25.0, 70.0]
        );
        let model = TemperatureModel {
            range_c: (0.0, 40.0),
            ..model
        };
        assert_eq!(
            report_temperatures_c(&model, (-30.0, 70.0)),
            [-30.0, 0.0, 40.0, 70.0]
        );
    }
}
