//! The calibration set-up shared by every command that calibrates (offline, live, the service) and by the
//! report: the reference field and gravity ([`references`] from a [`FieldSource`]), reading a calibration
//! file and writing files atomically.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

use compassd_model::calibrate::{CalibrationSettings, FieldReference};
use compassd_model::geo::{local_field, normal_gravity_mps2, STANDARD_GRAVITY_MPS2};
use thiserror::Error;

use crate::calfile::{CalFileError, CalibrationFile, Conditions};

/// The stop rule and the gates of the one calibration pipeline, from the `[calibration]` table: the same for
/// `calibrate`, `--calibrate` and the service.
pub fn pipeline_settings(
    refs: &References,
    cfg: &compassd_config::CalibrationPolicy,
) -> compassd_model::pipeline::PipelineSettings {
    compassd_model::pipeline::PipelineSettings {
        stop: stop_rule(cfg),
        gates: gates(cfg),
        temperature: temperature_settings(cfg),
        ..compassd_model::pipeline::PipelineSettings::new(refs.settings)
    }
}

/// The stop rule of the `[calibration]` table (both layers: the installation's target is the same figure).
fn stop_rule(cfg: &compassd_config::CalibrationPolicy) -> compassd_model::pipeline::StopRule {
    compassd_model::pipeline::StopRule {
        target_heading_error_deg: cfg.target_heading_error_deg,
        min_poses: cfg.min_poses,
        ..compassd_model::pipeline::StopRule::default()
    }
}

/// The gates of the `[calibration]` table (both layers).
fn gates(cfg: &compassd_config::CalibrationPolicy) -> compassd_model::pipeline::Gates {
    compassd_model::pipeline::Gates {
        max_heading_error_deg: cfg.max_heading_error_deg,
        max_residual_pct: cfg.max_residual_pct,
    }
}

/// The installation layer's stop rule and gates from the `[calibration]` table: those of `--calibrate`, the
/// target and the heading gate on the predicted residual deviation (`swing`, `--calibrate --vehicle`, health).
pub fn installation_settings(
    cfg: &compassd_config::CalibrationPolicy,
) -> compassd_model::install_pipeline::InstallationSettings {
    // What the service's health uses too: `InstallationSettings::from_pipeline` of `pipeline_settings`.
    compassd_model::install_pipeline::InstallationSettings {
        stop: stop_rule(cfg),
        gates: gates(cfg),
        calibration: compassd_model::calibrate::CalibrationSettings::default(),
        module_field_sigma_ut: 0.0,
    }
}

/// The module layer's field error under an installation, µT: its calibration's RMS field residual (% of its
/// Q) at the installation's field `field_ut` ([`InstallationSettings::with_module_field_sigma_ut`]).
///
/// [`InstallationSettings::with_module_field_sigma_ut`]:
///     compassd_model::install_pipeline::InstallationSettings::with_module_field_sigma_ut
pub fn module_field_sigma_ut(module: &CalibrationFile, field_ut: f64) -> f64 {
    module.quality.mag.rms_residual_pct / 100.0 * field_ut
}

/// The temperature model's prior from the `[calibration]` table (the model's defaults for what it does not
/// set: accelerometer sensitivity 0 ± 0.02 %/°C, magnetometer bias 0 ± 0.01 µT/°C beyond the sensitivity).
pub fn temperature_settings(
    cfg: &compassd_config::CalibrationPolicy,
) -> compassd_model::temperature::TemperatureSettings {
    use compassd_model::temperature::TemperatureSettings;
    let d = TemperatureSettings::default();
    let mg = 1e-3 * STANDARD_GRAVITY_MPS2;
    let mut t = TemperatureSettings {
        enabled: cfg.temperature_model,
        ..d
    };
    t.mag.scale_per_c = nalgebra::Vector3::repeat(cfg.prior_mag_scale_tempco_pct_per_c / 100.0);
    t.mag.scale_sigma_per_c = cfg.prior_mag_scale_tempco_sigma_pct_per_c / 100.0;
    t.accel.bias_per_c = nalgebra::Vector3::repeat(cfg.prior_accel_bias_tempco_mg_per_c * mg);
    t.accel.bias_sigma_per_c = cfg.prior_accel_bias_tempco_sigma_mg_per_c * mg;
    t
}

/// The declination and the field the `[location]` table implies: the explicit values where given, otherwise
/// the World Magnetic Model at the configured position on `date`. `(declination_deg, field_ut, dip_deg)`,
/// each `None` when neither is known.
pub fn location_field(
    loc: &compassd_config::LocationSettings,
    date: (i32, u8, u8),
) -> (Option<f64>, Option<f64>, Option<f64>) {
    let wmm = loc
        .position
        .and_then(|(lat, lon, alt)| local_field(lat, lon, alt, date).ok());
    (
        loc.declination_deg
            .or(wmm.as_ref().map(|w| w.declination_deg)),
        loc.field_ut.or(wmm.as_ref().map(|w| w.intensity_ut)),
        wmm.as_ref().map(|w| w.inclination_deg),
    )
}

/// Where `Q₂` (and the declination) come from.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FieldSource {
    /// Given intensity, µT.
    pub field_ut: Option<f64>,
    /// Location for WMM (and normal gravity): latitude, longitude (degrees), altitude (m).
    pub location: Option<(f64, f64, f64)>,
    /// WMM date `(year, month, day)`; today when `None`.
    pub date: Option<(i32, u8, u8)>,
    /// Given declination, degrees east (overrides WMM's).
    pub declination_deg: Option<f64>,
}

/// Why the set-up failed.
#[derive(Debug, Error)]
pub enum SetupError {
    /// A file could not be read or written.
    #[error("{path}: {action}")]
    File {
        /// The file.
        path: PathBuf,
        /// What was tried: "cannot read", "cannot write".
        action: &'static str,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// A bad calibration file.
    #[error("{path}")]
    CalFile {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        source: CalFileError,
    },
    /// Wrong arguments (a date, a location, a field out of range).
    #[error(transparent)]
    Usage(#[from] ArgumentError),
}

/// What is wrong with the arguments that give the references: which one, its value, what to give.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ArgumentError {
    /// `--dip-deg` outside ±90°.
    #[error("--dip-deg {dip_deg}: the dip must be between -90° and 90°")]
    Dip {
        /// The dip given, degrees.
        dip_deg: f64,
    },
    /// `--field-ut` outside 1-1000 µT.
    #[error("--field-ut {field_ut}: the local field must be between 1 and 1000 µT (Earth's is 25-65 µT)")]
    Field {
        /// The field given, µT.
        field_ut: f64,
    },
    /// `--lat`/`--lon` outside the globe.
    #[error(
        "--lat {latitude_deg} --lon {longitude_deg}: latitude must be within ±90° and longitude within ±180°"
    )]
    Position {
        /// The latitude given, degrees.
        latitude_deg: f64,
        /// The longitude given, degrees.
        longitude_deg: f64,
    },
    /// `--date` is not `YYYY-MM-DD`.
    #[error("--date {text}: expected a date as YYYY-MM-DD, e.g. 2026-06-01")]
    Date {
        /// What was given.
        text: String,
    },
    /// The World Magnetic Model cannot give the field for the date or place.
    #[error(transparent)]
    Wmm(#[from] compassd_model::geo::FieldError),
    /// The installation layer has neither a position nor an explicit field with a dip.
    #[error(
        "the installation layer needs the local field and dip: --lat/--lon (World Magnetic Model), or \
         --field-ut with --dip-deg"
    )]
    NoLocalField,
    /// `--gnss` without a declination.
    #[error(
        "--gnss compares the GNSS course (true) with the compass heading (magnetic): it needs the \
         declination, from --lat/--lon (World Magnetic Model) or --declination-deg"
    )]
    GnssWithoutDeclination,
    /// The installation layer without the module's calibration under it.
    #[error(
        "the installation layer goes on top of the module's calibration, and {} does not exist: \
         give --calibration FILE (from `compassd --calibrate` or `compassd calibrate` on the bench)",
        .path.display()
    )]
    NoModuleCalibration {
        /// Where it was looked for.
        path: PathBuf,
    },
}

/// The local field and dip for the installation layer: the World Magnetic Model's at the location (the dip
/// overridable), or an explicit field with an explicit dip.
pub fn local_field_ref(
    source: &FieldSource,
    dip_deg: Option<f64>,
) -> Result<compassd_model::install::LocalFieldRef, SetupError> {
    use compassd_model::install::LocalFieldRef;
    if let Some(d) = dip_deg {
        if !(d.is_finite() && d.abs() < 90.0) {
            return Err(ArgumentError::Dip { dip_deg: d }.into());
        }
    }
    match (source.location, source.field_ut, dip_deg) {
        (Some((lat, lon, alt)), _, _) => {
            let date = source.date.unwrap_or_else(today);
            let wmm = compassd_model::geo::local_field(lat, lon, alt, date)
                .map_err(ArgumentError::Wmm)?;
            Ok(LocalFieldRef {
                field_ut: wmm.intensity_ut,
                dip_deg: dip_deg.unwrap_or(wmm.inclination_deg),
            })
        }
        (None, Some(field_ut), Some(dip_deg)) => {
            if !(field_ut.is_finite() && (1.0..=1000.0).contains(&field_ut)) {
                return Err(ArgumentError::Field { field_ut }.into());
            }
            Ok(LocalFieldRef { field_ut, dip_deg })
        }
        _ => Err(ArgumentError::NoLocalField.into()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The service's declination: the explicit one, else the World Magnetic Model's at the position.
    #[test]
    fn the_location_gives_declination_and_field() {
        let mut loc = compassd_config::LocationSettings {
            position: Some((52.37, 4.90, 0.0)),
            ..compassd_config::LocationSettings::default()
        };
        let date = (2026, 6, 1);
        let wmm = local_field(52.37, 4.90, 0.0, date).ok();
        let (d, f, i) = location_field(&loc, date);
        assert_eq!(d, wmm.as_ref().map(|w| w.declination_deg));
        assert_eq!(f, wmm.as_ref().map(|w| w.intensity_ut));
        assert_eq!(i, wmm.as_ref().map(|w| w.inclination_deg));
        assert!(d.is_some_and(|d| d > 0.0 && d < 5.0), "{d:?}");
        loc.declination_deg = Some(-1.5);
        assert_eq!(location_field(&loc, date).0, Some(-1.5));
        assert_eq!(
            location_field(&compassd_config::LocationSettings::default(), date),
            (None, None, None)
        );
    }
}

fn file_err<'a>(
    path: &'a Path,
    action: &'static str,
) -> impl FnOnce(std::io::Error) -> SetupError + 'a {
    move |source| SetupError::File {
        path: path.to_owned(),
        action,
        source,
    }
}

/// Resolved references: gravity, field and declination, and the conditions to record.
#[derive(Debug, Clone, PartialEq)]
pub struct References {
    /// The settings for the calibration.
    pub settings: CalibrationSettings,
    /// Conditions for the file.
    pub conditions: Conditions,
}

/// Today's date (UTC) from the system clock.
pub fn today() -> (i32, u8, u8) {
    let d = time::OffsetDateTime::now_utc().date();
    (d.year(), u8::from(d.month()), d.day())
}

/// Parses `YYYY-MM-DD`.
pub fn parse_date(text: &str) -> Result<(i32, u8, u8), SetupError> {
    let bad = || {
        SetupError::from(ArgumentError::Date {
            text: text.to_owned(),
        })
    };
    let mut it = text.split('-');
    let (Some(y), Some(m), Some(d), None) = (it.next(), it.next(), it.next(), it.next()) else {
        return Err(bad());
    };
    let y: i32 = y.parse().map_err(|_| bad())?;
    let m: u8 = m.parse().map_err(|_| bad())?;
    let d: u8 = d.parse().map_err(|_| bad())?;
    Ok((y, m, d))
}

/// Resolves `Q₁`, `Q₂` and the declination.
pub fn references(source: &FieldSource, input_name: &str) -> Result<References, SetupError> {
    let mut conditions = Conditions {
        gravity_mps2: STANDARD_GRAVITY_MPS2,
        source: input_name.to_owned(),
        declination_deg: source.declination_deg,
        ..Conditions::default()
    };
    let mut field = FieldReference::Relative;
    conditions.field_source = "unknown".into();
    if let Some((lat, lon, alt)) = source.location {
        if !(-90.0..=90.0).contains(&lat) || !(-180.0..=180.0).contains(&lon) {
            return Err(ArgumentError::Position {
                latitude_deg: lat,
                longitude_deg: lon,
            }
            .into());
        }
        let date = source.date.unwrap_or_else(today);
        let wmm = local_field(lat, lon, alt, date).map_err(ArgumentError::Wmm)?;
        conditions.gravity_mps2 = normal_gravity_mps2(lat, alt);
        conditions.latitude_deg = Some(lat);
        conditions.longitude_deg = Some(lon);
        conditions.altitude_m = Some(alt);
        conditions.date = Some(format!("{:04}-{:02}-{:02}", date.0, date.1, date.2));
        conditions.wmm_dip_deg = Some(wmm.inclination_deg);
        conditions.declination_deg = source.declination_deg.or(Some(wmm.declination_deg));
        field = FieldReference::Absolute {
            field_ut: wmm.intensity_ut,
        };
        conditions.field_source = "wmm".into();
    }
    if let Some(f) = source.field_ut {
        if !(f.is_finite() && (1.0..=1000.0).contains(&f)) {
            return Err(ArgumentError::Field { field_ut: f }.into());
        }
        field = FieldReference::Absolute { field_ut: f };
        conditions.field_source = "given".into();
    }
    if let FieldReference::Absolute { field_ut } = field {
        conditions.field_ut = Some(field_ut);
    }
    Ok(References {
        settings: CalibrationSettings {
            gravity_mps2: conditions.gravity_mps2,
            field,
            ..CalibrationSettings::default()
        },
        conditions,
    })
}

/// Writes a file atomically: write to a temporary sibling, fsync, rename.
pub fn write_atomic(path: &Path, contents: &[u8]) -> Result<(), SetupError> {
    let tmp = path.with_extension(format!(
        "{}.tmp",
        path.extension().and_then(|e| e.to_str()).unwrap_or("")
    ));
    let write = || -> std::io::Result<()> {
        let mut f = File::create(&tmp)?;
        f.write_all(contents)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    };
    write().map_err(file_err(path, "cannot write"))
}

/// Reads a calibration file.
pub fn load_calibration(path: &Path) -> Result<CalibrationFile, SetupError> {
    let text = std::fs::read_to_string(path).map_err(file_err(path, "cannot read"))?;
    CalibrationFile::from_toml(&text).map_err(|source| SetupError::CalFile {
        path: path.to_owned(),
        source,
    })
}

#[cfg(test)]
mod temperature_tests {
    use super::*;

    /// The `[calibration]` defaults are the model's own prior; a table can change it or turn the model off.
    #[test]
    fn the_configured_prior_reaches_the_pipeline() {
        use compassd_model::temperature::TemperatureSettings;
        let d = TemperatureSettings::default();
        let t = temperature_settings(&compassd_config::CalibrationPolicy::default());
        assert!(t.enabled);
        assert!((t.mag.scale_per_c - d.mag.scale_per_c).norm() < 1e-15);
        assert!((t.mag.scale_sigma_per_c - d.mag.scale_sigma_per_c).abs() < 1e-15);
        assert!((t.accel.bias_sigma_per_c - d.accel.bias_sigma_per_c).abs() < 1e-15);
        assert_eq!(t.accel.bias_per_c, d.accel.bias_per_c);
        let cfg = compassd_config::CalibrationPolicy {
            temperature_model: false,
            prior_mag_scale_tempco_pct_per_c: -0.25,
            ..compassd_config::CalibrationPolicy::default()
        };
        let t = temperature_settings(&cfg);
        assert!(!t.enabled);
        assert!((t.mag.scale_per_c.x + 0.0025).abs() < 1e-15);
    }
}
