//! The attitude estimator's settings from a calibration file: one place, so that `apply`, the service and the
//! live vehicle display run the same estimator with the same references.

use compassd_config::{InstallationPolicy, VehicleKind};
use compassd_model::attitude::{AttitudeSettings, VehicleModel};
use nalgebra::Vector3;

use crate::calfile::CalibrationFile;

/// The estimator's settings for a calibration: its gravity, its dip and field (the installation's reference
/// when the vehicle was swung, else the calibration's own), the declination given (or the calibration's), and the
/// calibration's predicted heading error as the heading's own 1σ.
pub fn attitude_settings(cal: &CalibrationFile, declination_deg: Option<f64>) -> AttitudeSettings {
    let dip_deg = cal
        .installation
        .as_ref()
        .map(|i| i.reference_dip_deg)
        .unwrap_or(cal.alignment.dip_deg);
    // The field the corrected samples should read (their unit: 1 for a relative calibration), so that a
    // sample departing from it widens the heading's 1σ.
    let field_ut = match (&cal.installation, cal.relative_field) {
        (Some(i), _) => Some(i.reference_field_ut),
        (None, true) => Some(1.0),
        (None, false) => cal.conditions.field_ut,
    };
    let mut s = AttitudeSettings::road_vehicle(cal.conditions.gravity_mps2);
    s.dip_deg = dip_deg.is_finite().then_some(dip_deg);
    s.field_ut = field_ut.filter(|f| f.is_finite() && *f > 0.0);
    s.declination_deg = declination_deg.or(cal.conditions.declination_deg);
    let predicted = cal.quality.predicted_heading_error_deg;
    if predicted.is_finite() && predicted >= 0.0 {
        s.base_heading_sigma_deg = predicted;
    }
    // The installation's own residual deviation (its fit's covariance, the soft iron's rotation about the
    // vertical among it where the swing's slopes found it) is an error of every heading, at rest too; so is a
    // rotation the slopes measured but could not tell from 0, held at 0.
    if let Some(inst) = cal.installation.as_ref() {
        for r in [
            Some(inst.residual_deviation_sigma_deg),
            inst.held_rotation_sigma_deg,
        ]
        .into_iter()
        .flatten()
        .filter(|r| r.is_finite() && *r > 0.0)
        {
            s.base_heading_sigma_deg = s.base_heading_sigma_deg.hypot(r);
        }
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

/// The estimator's settings with what `[installation]` declares: the motion model of `vehicle`
/// ([`vehicle_model`]) and where the GNSS antenna is from the module (`antenna_m`, vehicle axes, m: each fix is
/// the antenna's velocity, the module's plus the lever arm's turn; absent, the estimator estimates it).
pub fn with_installation(
    s: AttitudeSettings,
    installation: &InstallationPolicy,
) -> AttitudeSettings {
    AttitudeSettings {
        vehicle: vehicle_model(installation.vehicle),
        antenna_m: installation.antenna_m.map(Vector3::from),
        ..s
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn a_declared_boat_forces_the_seaway_model_and_land_keeps_the_detection() {
        assert_eq!(vehicle_model(VehicleKind::Boat), VehicleModel::Boat);
        assert_eq!(vehicle_model(VehicleKind::Land), VehicleModel::Auto);
        assert_eq!(vehicle_model(VehicleKind::default()), VehicleModel::Auto);
    }

    #[test]
    fn the_installations_antenna_reaches_the_estimator() {
        let config = compassd_config::parse(
            "[installation]\nvehicle = \"boat\"\nantenna_m = [-1.2, 0.5, -1.0]\n",
        )
        .unwrap();
        let settings = compassd_config::Settings::new(&config).unwrap();
        let s = with_installation(AttitudeSettings::road_vehicle(9.81), &settings.installation);
        assert_eq!(s.antenna_m, Some(Vector3::new(-1.2, 0.5, -1.0)));
        assert_eq!(s.vehicle, VehicleModel::Boat);
        let none = with_installation(
            AttitudeSettings::road_vehicle(9.81),
            &compassd_config::Settings::default().installation,
        );
        assert_eq!(none.antenna_m, None);
        assert_eq!(none.vehicle, VehicleModel::Auto);
    }

    #[test]
    fn an_antenna_declared_at_the_module_reaches_the_estimator_as_declared() {
        // `antenna_at_module = true` is a declaration (the antenna at the module, not estimated); before there
        // was no way to say it. `antenna_m = [0, 0, 0]` (old configs) is still "not declared", estimated.
        let of = |text: &str| {
            let config = compassd_config::parse(text).unwrap();
            let settings = compassd_config::Settings::new(&config).unwrap();
            let s = with_installation(AttitudeSettings::road_vehicle(9.81), &settings.installation);
            (
                s.antenna_m,
                compassd_model::attitude::AttitudeEstimator::new(s).unwrap(),
            )
        };
        let (r, e) = of("[installation]\nantenna_m = [0, 0, 0]\nantenna_at_module = true\n");
        assert_eq!(r, Some(Vector3::zeros()));
        assert!(!e.antenna_estimated());
        assert_eq!(e.antenna_m(), (Vector3::zeros(), Vector3::zeros()));
        let (r, e) = of("[installation]\nantenna_m = [0, 0, 0]\n");
        assert_eq!(r, None);
        assert!(e.antenna_estimated());
        assert!(e.antenna_m().1.min() > 0.0);
    }
}
