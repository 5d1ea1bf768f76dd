//! The attitude estimator's settings from a calibration file: one place, so that `apply`, the service and the
//! live vehicle display run the same estimator with the same references.

use compassd_config::VehicleKind;
use compassd_model::attitude::{AttitudeSettings, VehicleModel};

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

/// The estimator's motion model for `installation.vehicle`: a boat forces the seaway model (the plain tilt
/// compensation with its 1σ, quality `seaway`, whatever the innovations say); a land vehicle keeps the
/// detection (`Auto`: the road model until a seaway is detected, with GNSS by the fixes' innovations, without
/// by the swing).
pub fn vehicle_model(kind: VehicleKind) -> VehicleModel {
    match kind {
        VehicleKind::Land => VehicleModel::Auto,
        VehicleKind::Boat => VehicleModel::Boat,
    }
}

/// [`attitude_settings`] for a vehicle of the given kind ([`vehicle_model`]).
pub fn attitude_settings_for(
    cal: &CalibrationFile,
    declination_deg: Option<f64>,
    kind: VehicleKind,
) -> AttitudeSettings {
    AttitudeSettings {
        vehicle: vehicle_model(kind),
        ..attitude_settings(cal, declination_deg)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_declared_boat_forces_the_seaway_model_and_land_keeps_the_detection() {
        assert_eq!(vehicle_model(VehicleKind::Boat), VehicleModel::Boat);
        assert_eq!(vehicle_model(VehicleKind::Land), VehicleModel::Auto);
        assert_eq!(vehicle_model(VehicleKind::default()), VehicleModel::Auto);
    }
}
