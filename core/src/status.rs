//! What the running service is doing, as data: the link, the module, the calibration in force and its health,
//! the position, how the heading is made. The application's status board (`compassd::status_board`) holds one
//! [`ServiceStatus`]; systemd's STATUS line, the control socket (`compassd status`) and the MQTT telemetry
//! read it.
//!
//! Only what the service has seen is here: the module's identity as its DEVICE_INFO said, the calibration id
//! as read back from its committed image or from the state directory, and the health the monitor judged.

use serde::Serialize;

/// The link to the module.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum LinkState {
    /// The port could not be opened (unplugged, no permission) or was lost: retrying.
    Waiting,
    /// A compatible module answers and streams.
    Connected,
    /// Something answers at the port that is not a module this build can talk to.
    Incompatible,
}

/// The module, as its DEVICE_INFO answered.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ModuleInfo {
    /// Model name.
    pub model: String,
    /// Serial number.
    pub serial: String,
    /// Firmware version.
    pub firmware: String,
}

/// The calibration that serves heading.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CalibrationState {
    /// Its id (`calibration_id` in the outputs).
    pub id: Option<String>,
    /// `module` (the module applies it) or `host` (compassd applies the state directory's).
    pub applied_by: &'static str,
    /// Predicted heading error of the calibration, degrees (1σ), when known.
    pub predicted_heading_error_deg: Option<f64>,
    /// `unknown`, `ok`, `degraded` or `recalibration_suggested`, from the static poses seen since the module
    /// connected.
    pub health: &'static str,
    /// Why health is what it is, when it is not simply ok (why it cannot be judged, what is off).
    pub health_reason: Option<String>,
    /// Who applies the calibration's temperature model: `module` (a schema-2 module holds it) or `host`
    /// (a schema-1 module cannot: compassd computes heading from SAMPLE frames); `None` without a model.
    pub temperature_applied_by: Option<&'static str>,
    /// The module's latest temperature is outside the calibration's temperature range (the correction
    /// extrapolates); `None` until known.
    pub temperature_extrapolated: Option<bool>,
    /// The module's temperature that was judged against the range, °C, to the whole degree (the status
    /// changes when it moves to another degree, not at every sample); `None` until known or without a model.
    pub temperature_c: Option<f64>,
    /// What the temperature model knows ([`describe_temperature_model`]); `None` without a model.
    pub temperature_model: Option<String>,
    /// The latest judged static pose: |field| against the reference, %, to 0.01 (`None` until judged).
    pub field_residual_pct: Option<f64>,
    /// The latest judged static pose: dip against the reference, degrees, to 0.01.
    pub dip_deviation_deg: Option<f64>,
    /// How the module sits in the vehicle and its heading offset A with its source, from the calibration's
    /// file ([`installation_text`]); `None` without an installation layer or without the file.
    pub installation: Option<String>,
}

/// The installation's mount and heading offset A in words: "mount Yaw90; heading offset A +3.00° ± 0.14°
/// (GNSS course)".
pub fn installation_text(i: &crate::calfile::InstallationSection) -> String {
    format!(
        "mount {}; heading offset A {}",
        i.mount(),
        i.heading_offset_text()
    )
}

/// How the heading being served is made, from the latest heading published: one value that `compassd status`
/// (the control document's `heading`) and MQTT (`health`, and `status` as of its latest change) both read.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct HeadingState {
    /// `module` (the module's own tilt-compensated HEADING), `host` (compassd's correction of SAMPLE frames,
    /// each sample's own tilt compensation) or `estimator` (the attitude estimator's, while a vehicle moves).
    pub source: &'static str,
    /// The attitude estimator runs (a vehicle: a swung calibration or gpsd), whichever source is served.
    pub estimator: bool,
    /// The estimator's quality state (`initialising`, `still`, `gnss_aided`, `unaided`, `carried`); `None`
    /// without the estimator.
    pub attitude_quality: Option<&'static str>,
    /// GNSS velocity aids the estimator; `None` without it.
    pub gnss_aided: Option<bool>,
    /// The latest heading's 1σ, degrees, to 0.01: the estimator's, else the plain heading's (the calibration's
    /// predicted error, the sample's noise and an unseen acceleration's tilt, as `apply --attitude plain` and the
    /// JSON lines say it), else the calibration's predicted heading error; `None` when none is known.
    pub heading_sigma_deg: Option<f64>,
}

impl HeadingState {
    /// The state of one published heading.
    pub fn of(r: &crate::output::HeadingOutput) -> Self {
        let a = r.attitude.as_ref();
        let source = match (r.source, a) {
            (crate::output::HeadingSource::Module, _) => "module",
            (crate::output::HeadingSource::Host, Some(_)) => "estimator",
            (crate::output::HeadingSource::Host, None) => "host",
        };
        Self {
            source,
            estimator: a.is_some(),
            attitude_quality: a.map(|a| a.quality.as_str()),
            gnss_aided: a.map(|a| a.gnss_aided),
            heading_sigma_deg: r
                .heading_sigma_deg()
                .filter(|s| s.is_finite())
                .or(r.predicted_heading_error_deg)
                .filter(|s| s.is_finite())
                .map(|s| (s * 100.0).round() / 100.0),
        }
    }

    /// A change worth publishing the status for: the source, the quality or the aiding; not the 1σ alone.
    pub fn differs_in_kind(&self, other: &Self) -> bool {
        (
            self.source,
            self.estimator,
            self.attitude_quality,
            self.gnss_aided,
        ) != (
            other.source,
            other.estimator,
            other.attitude_quality,
            other.gnss_aided,
        )
    }
}

/// What a temperature model knows, for STATUS and the status outputs: how many of its 12 coefficients were
/// fitted (the others are held at the datasheet prior) and the temperatures it was calibrated over.
pub fn describe_temperature_model(m: &compassd_model::temperature::TemperatureModel) -> String {
    use compassd_model::temperature::CoefficientSource;
    let all: Vec<_> = m
        .accel
        .coefficients()
        .into_iter()
        .chain(m.mag.coefficients())
        .collect();
    let fitted = all
        .iter()
        .filter(|c| c.source == CoefficientSource::Fitted)
        .count();
    if fitted == 0 {
        format!("prior only, at {:.1} °C", m.reference_c)
    } else {
        format!(
            "{fitted} of {} coefficients fitted, {:.1} to {:.1} °C",
            all.len(),
            m.range_c.0,
            m.range_c.1
        )
    }
}

/// A snapshot of the service.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ServiceStatus {
    /// The configured port or HID id.
    pub device: String,
    /// The state directory (where `calibration.toml` is looked for).
    pub state_dir: String,
    /// The link.
    pub link: LinkState,
    /// Why the link is not connected, when it is not.
    pub link_error: Option<String>,
    /// The module, once it answered.
    pub module: Option<ModuleInfo>,
    /// The calibration serving heading; `None` when there is none (nothing is served).
    pub calibration: Option<CalibrationState>,
    /// With `location.source = "gpsd"`: what is not current about the position (no fix yet, or lost and the
    /// last one kept); `None` while it is current or when the position is configured.
    pub position: Option<String>,
    /// Heading is served without true heading (no declination known): what is missing and how to fix it
    /// ([`NO_TRUE_HEADING`]); `None` while true heading is served or nothing is.
    pub true_heading_warning: Option<String>,
    /// How the latest heading served was made; `None` until one is.
    pub heading: Option<HeadingState>,
    /// The GNSS antenna's offset the estimator holds when `installation.antenna_m` is not declared; `None`
    /// when it is declared, or nothing is estimated (no estimator, no GNSS fix yet).
    pub antenna: Option<AntennaState>,
    /// Where the GNSS antenna is declared from the module, vehicle axes, m (`installation.antenna_m`, or
    /// `[0, 0, 0]` with `installation.antenna_at_module`); `None`: not declared, the estimator estimates it.
    pub antenna_declared_m: Option<[f64; 3]>,
    /// The GNSS course disagrees with the heading on the straights (quality `course_mismatch`), since when;
    /// `None` while it does not, or nothing is known (no estimator).
    pub course_mismatch: Option<CourseMismatchState>,
}

/// The estimator's GNSS-course check said a disagreement ([`crate::session::course`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CourseMismatchState {
    /// The first `course_mismatch` sample's device time, s (to 0.1 s).
    pub since_device_s: f64,
}

/// What a `course_mismatch` means and what to do, as the log, `compassd status` and `apply` say it.
pub const COURSE_MISMATCH_ADVICE: &str = "the GNSS course disagrees with the heading by more than 30° on the \
    straights (quality course_mismatch): a module turned about the vertical in its mount that the swing was not \
    told, or a field the calibration does not describe; the headings are not corrected and their 1σ includes the \
    disagreement: check the module's x arrow and swing again with the right mount (`compassd swing --mount \
    NAME`)";

impl CourseMismatchState {
    /// Said started at device time `since_s`.
    pub fn since(since_s: f64) -> Self {
        Self {
            since_device_s: (since_s * 10.0).round() / 10.0,
        }
    }

    /// In words, for `compassd status`.
    pub fn text(&self) -> String {
        format!(
            "since device time {:.1} s, {COURSE_MISMATCH_ADVICE}",
            self.since_device_s
        )
    }
}

/// How the GNSS antenna is declared (`installation.antenna_m`, `installation.antenna_at_module`; `declared_m`
/// as [`crate::attitude_setup::with_installation`] takes it), as `compassd config check` and `compassd status`
/// say it.
pub fn antenna_declaration_text(declared_m: Option<[f64; 3]>) -> String {
    match declared_m {
        Some(r) if r == [0.0; 3] => "declared at the module".to_owned(),
        Some([x, y, z]) => format!("declared {x}, {y}, {z} m (forward, starboard, down)"),
        None => "estimated (not declared)".to_owned(),
    }
}

/// The estimated GNSS antenna offset as the status shows it: vehicle axes (forward, starboard, down), m, to
/// 0.01 m, and the 1σ per axis.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AntennaState {
    /// Forward, starboard, down from the module, m.
    pub antenna_m: [f64; 3],
    /// 1σ per axis, m.
    pub antenna_sigma_m: [f64; 3],
}

impl AntennaState {
    /// The session's estimate, rounded to 0.01 m.
    pub fn of(a: &crate::session::AntennaEstimate) -> Self {
        let cm = |v: [f64; 3]| v.map(|x| (x * 100.0).round() / 100.0 + 0.0);
        Self {
            antenna_m: cm(a.antenna_m),
            antenna_sigma_m: cm(a.sigma_m),
        }
    }

    /// In words, as `apply` prints it: `+0.95, -0.02, -1.10 m (forward, starboard, down) ± 0.20, 0.30, 1.50 m
    /// (1σ)`.
    pub fn text(&self) -> String {
        let [x, y, z] = self.antenna_m;
        let [sx, sy, sz] = self.antenna_sigma_m;
        format!(
            "{x:+.2}, {y:+.2}, {z:+.2} m (forward, starboard, down) ± {sx:.2}, {sy:.2}, {sz:.2} m (1σ)"
        )
    }
}

/// Why no true heading is served, and the fix: gpsd ignores HDG, so without it gpsd has no heading at all.
pub const NO_TRUE_HEADING: &str = "no true heading: no declination is known, so only magnetic heading \
    (HDG) is served and gpsd and Signal K get no true heading; give the position (`compassd run --lat/--lon`, or \
    `[location] latitude_deg/longitude_deg`) or the declination (`--declination-deg`, `location.declination_deg`)";

/// [`NO_TRUE_HEADING`] when the position comes from gpsd at `gpsd` (`location.source = "gpsd"`), which has
/// given no fix within the wait: what to check there, and the same fixes that need no gpsd.
pub fn no_true_heading_from_gpsd(gpsd: &str, waited_s: f64) -> String {
    format!(
        "no true heading: gpsd at {gpsd} (location.source = \"gpsd\") has given no fix in {waited_s:.0} s, so no \
         declination is known and only magnetic heading (HDG) is served (gpsd and Signal K get no true heading); \
         check that gpsd reads the GNSS receiver and has a fix (`gpspipe -w` shows TPV with mode 2 or 3), or give \
         a position until it has one (`[location] latitude_deg/longitude_deg`) or the declination \
         (`location.declination_deg`)"
    )
}

impl ServiceStatus {
    /// Whether heading is being served.
    pub fn serving(&self) -> bool {
        self.link == LinkState::Connected && self.calibration.is_some()
    }

    /// Why nothing is served, when that is so and the module is connected.
    pub fn idle_reason(&self) -> Option<String> {
        (self.link == LinkState::Connected && self.calibration.is_none()).then(|| {
            format!(
                "module connected but uncalibrated: run compassd --calibrate (the module holds no calibration \
                 and there is none in {}/calibration.toml)",
                self.state_dir
            )
        })
    }

    /// The one-line text for systemd's STATUS.
    pub fn text(&self) -> String {
        let err = self
            .link_error
            .as_deref()
            .map(|e| format!(": {e}"))
            .unwrap_or_default();
        let position = self
            .position
            .as_deref()
            .map(|p| format!("; {p}"))
            .unwrap_or_default();
        let text = match self.link {
            LinkState::Waiting => format!("waiting for the module at {}{err}", self.device),
            LinkState::Incompatible => format!("incompatible module at {}{err}", self.device),
            LinkState::Connected => match (&self.calibration, self.idle_reason()) {
                (Some(c), _) => format!(
                    "serving heading (calibration {}, applied by the {}{}{}, health {}{})",
                    c.id.as_deref().unwrap_or("without id"),
                    c.applied_by,
                    c.temperature_applied_by
                        .map(|by| match &c.temperature_model {
                            Some(m) => format!(", temperature model ({m}) applied by the {by}"),
                            None => format!(", temperature model applied by the {by}"),
                        })
                        .unwrap_or_default(),
                    if c.temperature_extrapolated == Some(true) {
                        ", outside its temperature range (extrapolated)"
                    } else {
                        ""
                    },
                    c.health,
                    c.health_reason
                        .as_deref()
                        .map(|r| format!(": {r}"))
                        .unwrap_or_default()
                ),
                (None, Some(why)) => why,
                (None, None) => "connected".to_owned(),
            },
        };
        let warning = self
            .true_heading_warning
            .as_deref()
            .filter(|_| self.serving())
            .map(|w| format!("; {w}"))
            .unwrap_or_default();
        let course = if self.course_mismatch.is_some() && self.serving() {
            "; the GNSS course disagrees with the heading (course_mismatch): check installation.mount"
        } else {
            ""
        };
        text + &position + &warning + course
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::output::{AttitudeInfo, HeadingOutput, HeadingSource};

    /// The status's 1σ of a plain heading is the plain heading's own (what the JSON lines and THS say), not
    /// the calibration's predicted error alone; the predicted error only when it is not known, the
    /// estimator's when it made the heading.
    #[test]
    fn the_status_sigma_of_a_plain_heading_is_its_own() {
        let mut r = HeadingOutput::new(1.0, std::time::SystemTime::UNIX_EPOCH, HeadingSource::Host);
        r.predicted_heading_error_deg = Some(0.3);
        assert_eq!(HeadingState::of(&r).heading_sigma_deg, Some(0.3));
        r.plain_heading_sigma_deg = Some(7.456);
        assert_eq!(HeadingState::of(&r).heading_sigma_deg, Some(7.46));
        r.plain_heading_sigma_deg = Some(f64::NAN);
        assert_eq!(HeadingState::of(&r).heading_sigma_deg, Some(0.3));
        r.attitude = Some(AttitudeInfo {
            heading_sigma_deg: 1.234,
            pitch_sigma_deg: 0.5,
            roll_sigma_deg: 0.5,
            quality: compassd_model::attitude::AttitudeQuality::GnssAided,
            dynamic: true,
            gnss_aided: true,
        });
        assert_eq!(HeadingState::of(&r).heading_sigma_deg, Some(1.23));
    }
}
