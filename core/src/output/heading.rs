//! [`HeadingOutput`]: one heading sample as the outputs publish it.

use std::time::SystemTime;

use serde::Serialize;

/// Who computed the heading in a [`HeadingOutput`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum HeadingSource {
    /// The module's own corrected output (its stored calibration applied on the device).
    Module,
    /// compassd's own correction of the module's raw field samples.
    Host,
}

impl HeadingSource {
    /// `"module"` or `"host"`, as written in JSON lines.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Module => "module",
            Self::Host => "host",
        }
    }
}

/// What is known of the vehicle's own iron under the heading (the installation layer, `compassd swing`), for a
/// module in a vehicle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum InstallationState {
    /// The calibration in force has an installation layer (the vehicle was swung).
    Swung,
    /// No installation layer, and the field has not (yet) shown iron beyond the warning limits: the heading's
    /// 1σ still covers the largest iron those limits would not show.
    Unswung,
    /// No installation layer, and the field at rest or driving disagrees with the calibration beyond its
    /// limits: the vehicle's iron is uncorrected (its 1σ covers what the field shows). Swing the vehicle.
    NotCalibrated,
}

impl InstallationState {
    /// `"swung"`, `"unswung"` or `"not_calibrated"`, as written in JSON lines.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Swung => "swung",
            Self::Unswung => "unswung",
            Self::NotCalibrated => "not_calibrated",
        }
    }
}

/// Calibration health as judged by the health monitor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum CalibrationHealth {
    /// Field intensity and dip agree with the calibration.
    Ok,
    /// The calibration no longer fits the measured field.
    Degraded,
    /// Degraded, with `health.mode = "suggest"`: a recalibration is suggested.
    #[serde(rename = "recalibration_suggested")]
    RecalibrationSuggested,
    /// Not enough information yet (no calibration, no reference field, warming up).
    #[default]
    Unknown,
}

impl CalibrationHealth {
    /// `"ok"`, `"degraded"`, `"recalibration_suggested"` or `"unknown"`, as written in JSON lines.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Ok => "ok",
            Self::Degraded => "degraded",
            Self::RecalibrationSuggested => "recalibration_suggested",
            Self::Unknown => "unknown",
        }
    }
}

/// One heading sample, the input of every output (NMEA 0183, JSON lines).
///
/// Angles are degrees, field intensity microtesla. `None` means unknown and is written as an
/// empty NMEA field or a JSON `null`; a non-finite value (NaN, ±inf) is treated as unknown too.
#[derive(Debug, Clone, PartialEq)]
pub struct HeadingOutput {
    /// Device timestamp of the sample, seconds (the module's clock).
    pub device_time_s: f64,
    /// Host wall-clock time when the sample was received.
    pub host_time: SystemTime,
    /// When the frame this report comes from arrived from the device (for the latency figures).
    pub received: Option<std::time::Instant>,
    /// Magnetic heading (tilt-compensated, deviation corrected), degrees clockwise from magnetic north.
    pub heading_deg: Option<f64>,
    /// True heading; only meaningful when `declination_deg` is known (see [`Self::true_heading`]).
    pub true_heading_deg: Option<f64>,
    /// Magnetic declination (variation), degrees, east positive.
    pub declination_deg: Option<f64>,
    /// Roll, degrees.
    pub roll_deg: Option<f64>,
    /// Pitch, degrees.
    pub pitch_deg: Option<f64>,
    /// Measured total field intensity, µT.
    pub field_ut: Option<f64>,
    /// Measured dip (inclination), degrees.
    pub dip_deg: Option<f64>,
    /// Identifier of the calibration in use.
    pub calibration_id: Option<String>,
    /// Calibration quality: predicted heading error (1 σ), degrees.
    pub predicted_heading_error_deg: Option<f64>,
    /// Who computed the heading.
    pub source: HeadingSource,
    /// Device status as text (e.g. `"ok"`, `"saturated"`).
    pub device_status: String,
    /// Raw device status flags.
    pub device_flags: u32,
    /// Calibration health.
    pub health: CalibrationHealth,
    /// Why the health is what it is: what keeps it unknown (and what to do), or what was measured.
    pub health_reason: Option<String>,
    /// The module's temperature the heading was computed at, °C (host-side heading only).
    pub temperature_c: Option<f64>,
    /// The temperature is outside the calibration's temperature range (the correction extrapolates); `None`
    /// when no temperature model applies.
    pub temperature_extrapolated: Option<bool>,
    /// How the attitude estimator made the heading (its 1σ and state); `None` when it did not run.
    pub attitude: Option<AttitudeInfo>,
    /// The installation layer's state for a module in a vehicle; `None` when not in a vehicle.
    pub installation: Option<InstallationState>,
    /// 1σ of a heading the estimator did not make (the plain tilt compensation), degrees: the calibration's
    /// predicted error, the sample's noise and the tilt an unseen acceleration can cause
    /// (`compassd_model::plain_sigma`); `None` when `attitude` gives it or it is not known.
    pub plain_heading_sigma_deg: Option<f64>,
}

/// The attitude estimator's account of a heading (`compassd_model::attitude`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeInfo {
    /// 1σ of the heading, degrees.
    pub heading_sigma_deg: f64,
    /// 1σ of the pitch, degrees.
    pub pitch_sigma_deg: f64,
    /// 1σ of the roll, degrees.
    pub roll_sigma_deg: f64,
    /// How it was made.
    pub quality: compassd_model::attitude::AttitudeQuality,
    /// The vehicle accelerates or turns.
    pub dynamic: bool,
    /// GNSS velocity aided it.
    pub gnss_aided: bool,
}

impl AttitudeInfo {
    /// The account of one estimate.
    pub fn of(e: &compassd_model::attitude::AttitudeEstimate) -> Self {
        Self {
            heading_sigma_deg: e.heading_sigma_deg,
            pitch_sigma_deg: e.pitch_sigma_deg,
            roll_sigma_deg: e.roll_sigma_deg,
            quality: e.quality,
            dynamic: e.dynamic,
            gnss_aided: e.gnss_aided,
        }
    }
}

impl HeadingOutput {
    /// A report with every measured value unknown, status `"ok"`, flags 0 and health unknown.
    pub fn new(device_time_s: f64, host_time: SystemTime, source: HeadingSource) -> Self {
        Self {
            device_time_s,
            host_time,
            received: None,
            heading_deg: None,
            true_heading_deg: None,
            declination_deg: None,
            roll_deg: None,
            pitch_deg: None,
            field_ut: None,
            dip_deg: None,
            calibration_id: None,
            predicted_heading_error_deg: None,
            source,
            device_status: "ok".to_owned(),
            device_flags: 0,
            health: CalibrationHealth::Unknown,
            health_reason: None,
            temperature_c: None,
            temperature_extrapolated: None,
            attitude: None,
            installation: None,
            plain_heading_sigma_deg: None,
        }
    }

    /// The heading's 1σ, degrees: the estimator's when it made the heading, else the plain heading's
    /// ([`Self::plain_heading_sigma_deg`]); `None` when neither is known. Not finite stays as it is (not valid).
    pub fn heading_sigma_deg(&self) -> Option<f64> {
        self.attitude
            .map(|a| a.heading_sigma_deg)
            .or(self.plain_heading_sigma_deg)
    }

    /// The magnetic heading normalised to `[0, 360)`, if known and finite.
    pub fn magnetic_heading(&self) -> Option<f64> {
        finite(self.heading_deg).map(normalize_deg)
    }

    /// The declination, if known and finite.
    pub fn declination(&self) -> Option<f64> {
        finite(self.declination_deg)
    }

    /// The true heading normalised to `[0, 360)`: known only when the declination is known.
    ///
    /// `true_heading_deg` if set, otherwise magnetic heading + declination.
    pub fn true_heading(&self) -> Option<f64> {
        let declination = self.declination()?;
        match finite(self.true_heading_deg) {
            Some(t) => Some(normalize_deg(t)),
            None => self
                .magnetic_heading()
                .map(|m| normalize_deg(m + declination)),
        }
    }
}

/// `Some(v)` only for a finite `v`.
pub(super) fn finite(v: Option<f64>) -> Option<f64> {
    v.filter(|x| x.is_finite())
}

/// Wrap an angle into `[0, 360)`.
pub(super) fn normalize_deg(deg: f64) -> f64 {
    let r = deg.rem_euclid(360.0);
    // rem_euclid can return exactly 360.0 for tiny negative inputs.
    if r >= 360.0 {
        0.0
    } else {
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn true_heading_needs_declination() {
        let mut r = HeadingOutput::new(1.0, SystemTime::UNIX_EPOCH, HeadingSource::Host);
        r.heading_deg = Some(350.0);
        assert_eq!(r.true_heading(), None);
        r.true_heading_deg = Some(5.0);
        assert_eq!(r.true_heading(), None, "no declination, no true heading");
        r.true_heading_deg = None;
        r.declination_deg = Some(12.5);
        assert_eq!(r.true_heading(), Some(2.5));
        r.true_heading_deg = Some(2.4);
        assert_eq!(r.true_heading(), Some(2.4));
        r.heading_deg = Some(f64::NAN);
        assert_eq!(r.magnetic_heading(), None);
        assert_eq!(normalize_deg(-1e-18), 0.0);
        assert_eq!(normalize_deg(-90.0), 270.0);
    }
}
