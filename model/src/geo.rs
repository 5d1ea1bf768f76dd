//! The reference magnitudes `Q` of eq. 7: local gravity and the local geomagnetic field (and declination).

use thiserror::Error;
use world_magnetic_model::time::{Date, Month};
use world_magnetic_model::uom::si::angle::degree;
use world_magnetic_model::uom::si::f32::{Angle, Length};
use world_magnetic_model::uom::si::length::meter;
use world_magnetic_model::uom::si::magnetic_flux_density::microtesla;
use world_magnetic_model::GeomagneticField;

/// Standard gravity, m/s², the accelerometer's `Q₁` when no latitude is given.
pub const STANDARD_GRAVITY_MPS2: f64 = 9.80665;

/// Normal gravity of the WGS 84 ellipsoid at a geodetic latitude and height (Somigliana's formula with the
/// usual free-air height correction), m/s².
pub fn normal_gravity_mps2(latitude_deg: f64, altitude_m: f64) -> f64 {
    // WGS 84 constants.
    const GAMMA_E: f64 = 9.780_325_335_9;
    const K: f64 = 0.001_931_852_652_41;
    const E2: f64 = 0.006_694_379_990_14;
    let s2 = latitude_deg.to_radians().sin().powi(2);
    let gamma0 = GAMMA_E * (1.0 + K * s2) / (1.0 - E2 * s2).sqrt();
    gamma0
        * (1.0
            - 2.0 * altitude_m / 6_378_137.0
                * (1.0 + 0.003_352_810_664_7 + 0.003_449_786 - 0.006_705_621_3 * s2)
            + 3.0 * (altitude_m / 6_378_137.0).powi(2))
}

/// The local geomagnetic field from the World Magnetic Model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocalField {
    /// Total intensity, µT.
    pub intensity_ut: f64,
    /// Inclination (dip), degrees, positive when the field points down.
    pub inclination_deg: f64,
    /// Declination, degrees, positive east.
    pub declination_deg: f64,
    /// 1σ uncertainty of the declination from the WMM error model, degrees.
    pub declination_sigma_deg: f64,
}

/// Why the World Magnetic Model could not be evaluated.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum FieldError {
    /// The date is not a calendar date.
    #[error("{year:04}-{month:02}-{day:02} is not a valid date: give it as YYYY-MM-DD")]
    BadDate {
        /// The year given.
        year: i32,
        /// The month given, 1 ..= 12 if valid.
        month: u8,
        /// The day given.
        day: u8,
    },
    /// WMM refused the inputs (date outside the model epochs, latitude out of range, ...).
    #[error("the World Magnetic Model cannot be evaluated there (give --field-ut instead)")]
    Model(#[source] world_magnetic_model::Error),
}

/// Evaluates WMM at a location (degrees, metres above the WGS 84 ellipsoid) and date `(year, month, day)`.
pub fn local_field(
    latitude_deg: f64,
    longitude_deg: f64,
    altitude_m: f64,
    (year, month, day): (i32, u8, u8),
) -> Result<LocalField, FieldError> {
    let bad_date = || FieldError::BadDate { year, month, day };
    let month = Month::try_from(month).map_err(|_| bad_date())?;
    let date = Date::from_calendar_date(year, month, day).map_err(|_| bad_date())?;
    let f = GeomagneticField::new(
        Length::new::<meter>(altitude_m as f32),
        Angle::new::<degree>(latitude_deg as f32),
        Angle::new::<degree>(longitude_deg as f32),
        date,
    )
    .map_err(FieldError::Model)?;
    Ok(LocalField {
        intensity_ut: f64::from(f.f().get::<microtesla>()),
        inclination_deg: f64::from(f.inclination().get::<degree>()),
        declination_deg: f64::from(f.declination().get::<degree>()),
        declination_sigma_deg: f64::from(f.declination_uncertainty().get::<degree>()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normal_gravity_matches_known_values() {
        // WGS 84 normal gravity: 9.7803 m/s² at the equator, 9.8322 at the poles, 9.8062 at 45°.
        assert!((normal_gravity_mps2(0.0, 0.0) - 9.780_325).abs() < 1e-5);
        assert!((normal_gravity_mps2(90.0, 0.0) - 9.832_185).abs() < 1e-5);
        assert!((normal_gravity_mps2(45.0, 0.0) - 9.806_20).abs() < 1e-4);
        // About −3.086 µm/s² per metre of height.
        let dg = normal_gravity_mps2(45.0, 1000.0) - normal_gravity_mps2(45.0, 0.0);
        assert!((dg + 3.086e-3).abs() < 2e-5, "{dg}");
    }

    #[test]
    fn wmm_gives_a_plausible_field() {
        // Beijing, 2026: about 54 µT, dip about 59° down, declination about −7°.
        let f = local_field(39.9, 116.4, 50.0, (2026, 6, 1));
        assert!(
            f.as_ref()
                .is_ok_and(|f| (50.0..58.0).contains(&f.intensity_ut)
                    && (55.0..63.0).contains(&f.inclination_deg)
                    && (-10.0..-4.0).contains(&f.declination_deg)),
            "{f:?}"
        );
    }

    #[test]
    fn wmm_errors_are_typed() {
        assert!(matches!(
            local_field(0.0, 0.0, 0.0, (2026, 2, 30)),
            Err(FieldError::BadDate { .. })
        ));
        assert!(matches!(
            local_field(0.0, 0.0, 0.0, (1990, 1, 1)),
            Err(FieldError::Model(_))
        ));
        assert!(matches!(
            local_field(95.0, 0.0, 0.0, (2026, 1, 1)),
            Err(FieldError::Model(_))
        ));
    }
}
