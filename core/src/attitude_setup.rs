//! The attitude estimator's settings from a calibration file: one place, so that `apply`, the service and the
//! live vehicle display run the same estimator with the same references.

use compassd_model::attitude::AttitudeSettings;

use crate::calfile::CalibrationFile;

/// The estimator's settings for a calibration: its gravity, its dip (the installation's reference when the
/// vehicle was swung, else the calibration's own), the declination given (or the calibration's), and the
/// calibration's predicted heading error as the heading's own 1σ.
pub fn attitude_settings(cal: &CalibrationFile, declination_deg: Option<f64>) -> AttitudeSettings {
    let dip_deg = cal
        .installation
        .as_ref()
        .map(|i| i.reference_dip_deg)
        .unwrap_or(cal.alignment.dip_deg);
    let mut s = AttitudeSettings::road_vehicle(cal.conditions.gravity_mps2);
    s.dip_deg = dip_deg.is_finite().then_some(dip_deg);
    s.declination_deg = declination_deg.or(cal.conditions.declination_deg);
    let predicted = cal.quality.predicted_heading_error_deg;
    if predicted.is_finite() && predicted >= 0.0 {
        s.base_heading_sigma_deg = predicted;
    }
    s
}
