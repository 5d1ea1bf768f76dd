//! The attitude estimator's settings from a calibration file: one place, so that `apply`, the service and the
//! live vehicle display run the same estimator with the same references.

use compassd_config::{InstallationPolicy, VehicleKind};
use compassd_model::attitude::{AttitudeSettings, VehicleModel};
use nalgebra::Vector3;

use crate::calfile::CalibrationFile;

/// The estimator's settings for a calibration: its gravity, its dip and field (the installation's reference
/// when the vehicle was swung, else the calibration's own), the declination given (or the calibration's), and the
/// calibration's predicted heading error as the heading's own 1σ; on a vehicle (an installation layer) that 1σ
/// also carries the heading offset A's: the GNSS course's 1σ where measured, else
/// [`crate::calfile::UNMEASURED_HEADING_OFFSET_SIGMA_DEG`] (A held at 0 is a constant error of every heading
/// that nothing in the drive shows). Without an installation the heading is the module's own x axis: no A.
pub fn attitude_settings(cal: &CalibrationFile, declination_deg: Option<f64>) -> AttitudeSettings {
    let mut s = attitude_settings_without_heading_offset(cal, declination_deg);
    if let Some(a) = cal
        .installation
        .as_ref()
        .map(|i| i.heading_offset_heading_sigma_deg())
        .filter(|a| a.is_finite() && *a > 0.0)
    {
        s.base_heading_sigma_deg = s.base_heading_sigma_deg.hypot(a);
    }
    s
}

/// [`attitude_settings`] with A's 1σ left out: for the headings that measure A from the course, where A is the
/// unknown (its error is common to every heading, not a weight between them).
pub(crate) fn attitude_settings_without_heading_offset(
    cal: &CalibrationFile,
    declination_deg: Option<f64>,
) -> AttitudeSettings {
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

    /// qa6: a module whose forward axis is 1° off the vehicle's, swung without GNSS (A unknown, held at 0), was
    /// served with the swing's 0.19° as its 1σ, every heading 1° off: 2.4 % within 2σ. A's 1σ is in every
    /// heading's: measured, the course's; unknown or by hand, the unmeasured lubber line's; none without an
    /// installation (a hand-held module's heading is its own x axis).
    #[test]
    fn the_heading_offsets_1_sigma_is_in_every_headings() {
        let bench = crate::offline::example_calibration();
        let predicted = bench.quality.predicted_heading_error_deg;
        assert_eq!(
            attitude_settings(&bench, None).base_heading_sigma_deg,
            predicted
        );
        let residual = 0.05;
        let of = |offset: Option<f64>, sigma: Option<f64>, source: Option<&str>| {
            let section = crate::calfile::InstallationSection {
                method: "swing".into(),
                soft_iron: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                hard_iron_ut: [6.0, -4.0, 3.0],
                held: Vec::new(),
                reference_field_ut: 50.0,
                reference_dip_deg: 60.0,
                poses: 20,
                max_tilt_deg: 2.0,
                field_rms_ut: None,
                chi2_reduced: None,
                deviation_before_deg: [0.0; 5],
                deviation_before_sigma_deg: [0.0; 5],
                residual_deviation_sigma_deg: residual,
                held_rotation_sigma_deg: None,
                mount: Some("Yaw90".into()),
                heading_offset_deg: offset,
                heading_offset_sigma_deg: sigma,
                heading_offset_source: source.map(str::to_owned),
            };
            let file = bench.clone().with_installation(section);
            let s = attitude_settings(&file, None).base_heading_sigma_deg;
            // The weights of A's own estimate leave it out.
            let without =
                attitude_settings_without_heading_offset(&file, None).base_heading_sigma_deg;
            assert!(
                (without - predicted.hypot(residual)).abs() < 1e-12,
                "{without}"
            );
            s
        };
        let with = |a: f64| predicted.hypot(residual).hypot(a);
        let unmeasured = crate::calfile::UNMEASURED_HEADING_OFFSET_SIGMA_DEG;
        assert!((of(None, None, None) - with(unmeasured)).abs() < 1e-12);
        assert!((of(None, None, Some("unknown")) - with(unmeasured)).abs() < 1e-12);
        assert!((of(Some(2.0), None, Some("by_hand")) - with(unmeasured)).abs() < 1e-12);
        let measured = of(Some(0.99), Some(0.05), Some("gnss_course"));
        assert!((measured - with(0.05)).abs() < 1e-12, "{measured}");
    }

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
