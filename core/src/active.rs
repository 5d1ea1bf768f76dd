//! The calibration in force: what the host knows the module to hold (read back from its committed image), or
//! the host's own from the state directory, and how a sample is corrected with it at the module's temperature.

use std::time::{Instant, SystemTime};

use compassd_model::calibrate::Corrector;
use compassd_model::heading::Attitude;
use compassd_model::temperature::TemperatureModel;
use compassd_model::temperature_model::corrector_at_temperature;
use compassd_protocol::ParamImage;
use nalgebra::{Matrix3, Vector3};

use crate::calfile::CalibrationFile;
use crate::output::{CalibrationHealth, HeadingOutput, HeadingSource};

/// The calibration the host knows the module to hold (read from its committed image), or its own.
#[derive(Debug, Clone)]
pub struct ActiveCalibration {
    /// The correction of raw samples (both triads, the installation layer composed in).
    pub corrector: Corrector,
    /// From the module's committed image: it applies the calibration itself.
    pub in_module: bool,
    /// The calibration id (its file's), when known.
    pub id: Option<String>,
    /// Magnetic declination, degrees east, from the place or the file; `None`: true heading unknown.
    pub declination_deg: Option<f64>,
    /// The calibration's predicted 1σ heading error, degrees, when its file is known.
    pub predicted_heading_error_deg: Option<f64>,
    /// Q of the field, µT, and the dip at calibration, when known.
    pub field_ut: Option<f64>,
    /// The dip at calibration, degrees.
    pub dip_deg: Option<f64>,
    /// The calibration's temperature model (from its file), when it has one.
    pub temperature: Option<TemperatureModel>,
    /// The calibration's scales, counts per unit (accelerometer, magnetometer), when its file is known: the
    /// temperature prior of a calibration without a model is expressed in them.
    pub scales: Option<(Vector3<f64>, Vector3<f64>)>,
}

impl ActiveCalibration {
    /// What a calibration file gives besides the corrector: quality, field, dip, temperature model, scales.
    pub fn from_file(f: &CalibrationFile, declination_deg: Option<f64>) -> Self {
        Self {
            corrector: f.corrector(),
            in_module: false,
            declination_deg: declination_deg.or(f.conditions.declination_deg),
            predicted_heading_error_deg: Some(f.quality.predicted_heading_error_deg),
            field_ut: f.conditions.field_ut,
            dip_deg: Some(f.alignment.dip_deg),
            id: Some(f.id.clone()),
            temperature: f.temperature_model(),
            scales: Some((Vector3::from(f.accel.scale), Vector3::from(f.mag.scale))),
        }
    }

    /// Who applies the temperature model: the host when it serves heading, the module otherwise (only a
    /// schema-2 module is left serving a calibration that has one: see [`Session::stream`]).
    pub fn temperature_applied_by(&self) -> Option<&'static str> {
        self.temperature
            .as_ref()
            .map(|_| if self.in_module { "module" } else { "host" })
    }

    /// The host's solution for one sample (raw accelerometer counts, offset-free field reading) at the
    /// module's temperature, with the temperature model when there is one, and whether that temperature is
    /// outside the calibrated range (`None` without a model or a temperature). Pass the sample's
    /// [`compassd_protocol::Sample::valid_temperature_c`]: with TEMPERATURE_INVALID no temperature correction
    /// applies (`ΔT = 0`, docs/protocol.md 5.6). `None` when there is no solution: the attitude is undefined,
    /// or a denominator `1 + k_s·ΔT` is ≤ 0.5 (5.6: HEADING_VALID clear, so no heading is served).
    pub fn attitude_at(
        &self,
        accel: &Vector3<f64>,
        mag: &Vector3<f64>,
        temperature_c: Option<f64>,
    ) -> Option<(Attitude, Option<bool>)> {
        let at =
            corrector_at_temperature(&self.corrector, self.temperature.as_ref(), temperature_c)?;
        Some((at.corrector.attitude(accel, mag)?, at.extrapolated))
    }

    /// The corrected specific force (m/s²) and field of one sample at the module's temperature (the
    /// temperature model's correction when there is one). `None` where the model has no solution (5.6: the
    /// sample moves nothing downstream).
    pub fn corrected_at(
        &self,
        accel: &Vector3<f64>,
        mag: &Vector3<f64>,
        temperature_c: Option<f64>,
    ) -> Option<(Vector3<f64>, Vector3<f64>)> {
        let at =
            corrector_at_temperature(&self.corrector, self.temperature.as_ref(), temperature_c)?;
        Some((at.corrector.accel(accel), at.corrector.mag(mag)))
    }

    /// A report with what this calibration contributes to every heading: id, quality, declination, health;
    /// made at the wall-clock time `now`.
    pub fn report(
        &self,
        device_time_s: f64,
        now: SystemTime,
        source: HeadingSource,
        arrived: Instant,
        health: CalibrationHealth,
    ) -> HeadingOutput {
        let mut r = HeadingOutput::new(device_time_s, now, source);
        r.received = Some(arrived);
        r.declination_deg = self.declination_deg;
        r.calibration_id = self.id.clone();
        r.predicted_heading_error_deg = self.predicted_heading_error_deg;
        r.health = health;
        r
    }
}

/// The calibration `f` in force in a module of parameter schema `module_schema` that holds it: the module
/// applies it, unless `f` has a temperature model the module cannot apply (schema 1); then the host computes
/// heading from SAMPLE frames with it.
pub fn in_force(
    f: &CalibrationFile,
    module_schema: u16,
    declination_deg: Option<f64>,
) -> ActiveCalibration {
    let mut c = ActiveCalibration::from_file(f, declination_deg);
    c.in_module = !f.host_must_compensate(module_schema);
    c
}

/// The corrector a committed parameter image holds.
pub fn corrector_from_image(image: &ParamImage) -> Corrector {
    let m3 = |m: [[f32; 3]; 3]| Matrix3::from_fn(|i, j| f64::from(m[i][j]));
    let v3 = |v: [f32; 3]| Vector3::from(v.map(f64::from));
    Corrector {
        accel_matrix: m3(image.accel_matrix()),
        accel_bias: v3(image.accel_bias()),
        mag_matrix: m3(image.mag_matrix()),
        mag_bias: v3(image.mag_bias()),
    }
}

#[cfg(test)]
mod tests {
    use compassd_model::temperature::{
        Coefficient, CoefficientSource, TemperatureModel, TriadTemperature,
    };

    use super::*;

    /// A host-served calibration (a schema-1 module) whose magnetometer loses half its sensitivity 40 °C
    /// above the reference: `1 + k_s·ΔT` = 0.5 at 60 °C.
    fn host_served() -> ActiveCalibration {
        let c = |value| Coefficient {
            value,
            sigma: 0.0,
            source: CoefficientSource::Fitted,
            predicted_sigma: 0.0,
            span_needed_c: None,
        };
        let triad = |ks| TriadTemperature {
            scale_per_c: [c(ks); 3],
            bias_counts_per_c: [c(0.0); 3],
        };
        ActiveCalibration {
            corrector: Corrector {
                accel_matrix: Matrix3::identity() * 0.01,
                accel_bias: Vector3::zeros(),
                mag_matrix: Matrix3::identity() * 0.1,
                mag_bias: Vector3::zeros(),
            },
            in_module: false,
            id: Some("0badcafe".into()),
            declination_deg: None,
            predicted_heading_error_deg: Some(0.5),
            field_ut: Some(50.0),
            dip_deg: Some(60.0),
            temperature: Some(TemperatureModel {
                reference_c: 20.0,
                range_c: (0.0, 40.0),
                accel: triad(0.0),
                mag: triad(-0.0125),
            }),
            scales: None,
        }
    }

    /// docs/protocol.md 5.6: where the temperature model has no solution the service's host-side path gives no
    /// heading and no corrected reading (HEADING_VALID clear), rather than the calibration at its reference
    /// temperature; a temperature it can solve, or none (TEMPERATURE_INVALID: `ΔT = 0`), gives one.
    #[test]
    fn no_heading_where_the_temperature_model_has_no_solution() {
        let cal = host_served();
        let (accel, mag) = (
            Vector3::new(0.0, 0.0, -981.0),
            Vector3::new(250.0, 0.0, 433.0),
        );
        let (at_59, extrapolated) = cal
            .attitude_at(&accel, &mag, Some(59.0))
            .unwrap_or_else(|| panic!("a solution at 59 °C"));
        assert_eq!(extrapolated, Some(true));
        assert!(at_59.heading_deg.is_finite());
        assert!(cal.corrected_at(&accel, &mag, Some(59.0)).is_some());
        for t in [60.5, 100.0, 400.0] {
            assert!(cal.attitude_at(&accel, &mag, Some(t)).is_none(), "{t} °C");
            assert!(cal.corrected_at(&accel, &mag, Some(t)).is_none(), "{t} °C");
        }
        let (at_reference, extrapolated) = cal
            .attitude_at(&accel, &mag, None)
            .unwrap_or_else(|| panic!("a solution without a temperature"));
        assert_eq!(extrapolated, None);
        let base = cal
            .corrector
            .attitude(&accel, &mag)
            .unwrap_or_else(|| panic!("a solution"));
        assert_eq!(at_reference.heading_deg, base.heading_deg);
    }
}
