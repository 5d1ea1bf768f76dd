//! What the running service is doing, in one place: the device loop writes it; systemd's STATUS line, the
//! control socket (`compassd status`) and the MQTT telemetry read it.
//!
//! Only what the service has seen is here: the module's identity as its DEVICE_INFO said, the calibration id
//! as read back from its committed image or from the state directory, and the health the monitor judged.

use serde::Serialize;
use tokio::sync::watch;

/// The link to the module.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub(crate) enum LinkState {
    /// The port could not be opened (unplugged, no permission) or was lost: retrying.
    Waiting,
    /// A compatible module answers and streams.
    Connected,
    /// Something answers at the port that is not a module this build can talk to.
    Incompatible,
}

/// The module, as its DEVICE_INFO answered.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub(crate) struct ModuleInfo {
    /// Model name.
    pub model: String,
    /// Serial number.
    pub serial: String,
    /// Firmware version.
    pub firmware: String,
}

/// The calibration that serves heading.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub(crate) struct CalibrationState {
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
}

/// How the heading being served is made, from the latest heading published: one value that `compassd status`
/// (the control document's `heading`) and MQTT (`health`, and `status` as of its latest change) both read.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub(crate) struct HeadingState {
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
    /// The latest heading's 1σ, degrees, to 0.01: the estimator's, else the calibration's predicted heading
    /// error (as `apply` says for a row solved on its own); `None` when neither is known.
    pub heading_sigma_deg: Option<f64>,
}

impl HeadingState {
    /// The state of one published heading.
    pub(crate) fn of(r: &compassd_core::output::HeadingOutput) -> Self {
        let a = r.attitude.as_ref();
        let source = match (r.source, a) {
            (compassd_core::output::HeadingSource::Module, _) => "module",
            (compassd_core::output::HeadingSource::Host, Some(_)) => "estimator",
            (compassd_core::output::HeadingSource::Host, None) => "host",
        };
        Self {
            source,
            estimator: a.is_some(),
            attitude_quality: a.map(|a| a.quality.as_str()),
            gnss_aided: a.map(|a| a.gnss_aided),
            heading_sigma_deg: a
                .map(|a| a.heading_sigma_deg)
                .or(r.predicted_heading_error_deg)
                .filter(|s| s.is_finite())
                .map(|s| (s * 100.0).round() / 100.0),
        }
    }

    /// A change worth publishing the status for: the source, the quality or the aiding; not the 1σ alone.
    fn differs_in_kind(&self, other: &Self) -> bool {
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
pub(crate) fn describe_temperature_model(
    m: &compassd_model::temperature::TemperatureModel,
) -> String {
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
pub(crate) struct ServiceStatus {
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
}

/// Why no true heading is served, and the fix: gpsd ignores HDG, so without it gpsd has no heading at all.
pub(crate) const NO_TRUE_HEADING: &str = "no true heading: no declination is known, so only magnetic heading \
    (HDG) is served and gpsd and Signal K get no true heading; give the position (`compassd run --lat/--lon`, or \
    `[location] latitude_deg/longitude_deg`) or the declination (`--declination-deg`, `location.declination_deg`)";

impl ServiceStatus {
    /// Whether heading is being served.
    pub(crate) fn serving(&self) -> bool {
        self.link == LinkState::Connected && self.calibration.is_some()
    }

    /// Why nothing is served, when that is so and the module is connected.
    pub(crate) fn idle_reason(&self) -> Option<String> {
        (self.link == LinkState::Connected && self.calibration.is_none()).then(|| {
            format!(
                "module connected but uncalibrated: run compassd --calibrate (the module holds no calibration \
                 and there is none in {}/calibration.toml)",
                self.state_dir
            )
        })
    }

    /// The one-line text for systemd's STATUS.
    pub(crate) fn text(&self) -> String {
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
        text + &position + &warning
    }
}

/// The shared status; cheap to clone (a watch channel).
#[derive(Debug, Clone)]
pub(crate) struct StatusBoard {
    tx: watch::Sender<ServiceStatus>,
    /// The last reason for serving nothing that was logged: a module replugged in the same state is not
    /// explained again.
    explained: std::sync::Arc<std::sync::Mutex<Option<String>>>,
}

impl StatusBoard {
    /// A board for the service of `device` with state directory `state_dir`, waiting for the module.
    pub(crate) fn new(device: String, state_dir: String) -> Self {
        let (tx, _) = watch::channel(ServiceStatus {
            device,
            state_dir,
            link: LinkState::Waiting,
            link_error: None,
            module: None,
            calibration: None,
            position: None,
            true_heading_warning: None,
            heading: None,
        });
        Self {
            tx,
            explained: std::sync::Arc::default(),
        }
    }

    /// The current status.
    pub(crate) fn get(&self) -> ServiceStatus {
        self.tx.borrow().clone()
    }

    /// The serving calibration's health, without copying the status (read at every heading).
    pub(crate) fn calibration_health(&self) -> Option<&'static str> {
        self.tx.borrow().calibration.as_ref().map(|c| c.health)
    }

    /// The calibration in force was judged at the module's temperature `temperature_c` (°C) to extrapolate
    /// or not: the board changes when the judgement does or the temperature reaches another whole degree, so
    /// the status is not published again at every heading. Nothing without a judgement.
    pub(crate) fn note_temperature(&self, extrapolated: Option<bool>, temperature_c: Option<f64>) {
        if extrapolated.is_none() {
            return;
        }
        let degree = temperature_c.map(f64::round);
        let news = self.tx.borrow().calibration.as_ref().is_some_and(|c| {
            (c.temperature_extrapolated, c.temperature_c) != (extrapolated, degree)
        });
        if news {
            self.update(|s| {
                if let Some(c) = s.calibration.as_mut() {
                    c.temperature_extrapolated = extrapolated;
                    c.temperature_c = degree;
                }
            });
        }
    }

    /// A heading was served with (`missing` false) or without (`missing` true) true heading: the board, and
    /// the log once per change, say so.
    pub(crate) fn note_true_heading(&self, missing: bool) {
        if self.tx.borrow().true_heading_warning.is_some() == missing {
            return;
        }
        if missing {
            tracing::warn!("{NO_TRUE_HEADING}");
        } else {
            tracing::info!("true heading served (the declination is known)");
        }
        self.update(|s| s.true_heading_warning = missing.then(|| NO_TRUE_HEADING.to_owned()));
    }

    /// A heading was published, made as `h` says: on the board at every heading. Subscribers (the MQTT status)
    /// are told only when the source, the quality or the aiding changed, not at every new 1σ; readers of the
    /// board (`compassd status`, MQTT health) see the latest 1σ.
    pub(crate) fn note_heading(&self, h: HeadingState) {
        self.tx.send_if_modified(|s| {
            let news = s.heading.is_none_or(|old| old.differs_in_kind(&h));
            s.heading = Some(h);
            news
        });
    }

    /// A receiver that sees every change.
    pub(crate) fn subscribe(&self) -> watch::Receiver<ServiceStatus> {
        self.tx.subscribe()
    }

    /// Changes the status; when its STATUS text changed, tells systemd, and when it now serves nothing
    /// although connected, says why in the log. Returns whether anything changed.
    pub(crate) fn update(&self, f: impl FnOnce(&mut ServiceStatus)) -> bool {
        let before = self.get();
        let mut changed = false;
        self.tx.send_if_modified(|s| {
            f(s);
            // Nothing served: no heading is being made.
            if !s.serving() {
                s.heading = None;
            }
            changed = *s != before;
            changed
        });
        if changed {
            let now = self.get();
            if now.text() != before.text() {
                let _ = super::serve::notify::status(&now.text());
            }
            if let Some(why) = now.idle_reason() {
                let mut last = self
                    .explained
                    .lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner);
                if last.as_deref() != Some(why.as_str()) {
                    tracing::warn!("serving no heading: {why}");
                    *last = Some(why);
                }
            } else if now.serving() {
                // Serving again: a later idle spell is news.
                *self
                    .explained
                    .lock()
                    .unwrap_or_else(std::sync::PoisonError::into_inner) = None;
            }
        }
        changed
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn status_text_says_what_the_service_waits_for_or_serves() {
        let board = StatusBoard::new("/dev/compass0".into(), "/var/lib/compassd".into());
        assert_eq!(
            board.get().text(),
            "waiting for the module at /dev/compass0"
        );
        board.update(|s| s.link_error = Some("No such file or directory".into()));
        assert_eq!(
            board.get().text(),
            "waiting for the module at /dev/compass0: No such file or directory"
        );
        board.update(|s| {
            s.link = LinkState::Connected;
            s.link_error = None;
        });
        let idle = board.get().text();
        assert!(
            idle.starts_with("module connected but uncalibrated: run compassd --calibrate"),
            "{idle}"
        );
        assert!(
            idle.contains("/var/lib/compassd/calibration.toml"),
            "{idle}"
        );
        board.update(|s| {
            s.calibration = Some(CalibrationState {
                id: Some("1a2b3c4d".into()),
                applied_by: "module",
                predicted_heading_error_deg: None,
                health: "unknown",
                health_reason: None,
                temperature_applied_by: None,
                temperature_extrapolated: None,
                temperature_c: None,
                temperature_model: None,
                field_residual_pct: None,
                dip_deviation_deg: None,
            })
        });
        assert_eq!(
            board.get().text(),
            "serving heading (calibration 1a2b3c4d, applied by the module, health unknown)"
        );
        assert!(!board.update(|_| {}), "no change, no update");
        // Why health is unknown, and a position gpsd no longer gives, are said too.
        board.update(|s| {
            if let Some(c) = s.calibration.as_mut() {
                c.health_reason = Some("calibration 1a2b3c4d is not recorded".into());
            }
            s.position = Some("no current fix from gpsd".into());
        });
        assert_eq!(
            board.get().text(),
            "serving heading (calibration 1a2b3c4d, applied by the module, health unknown: calibration \
             1a2b3c4d is not recorded); no current fix from gpsd"
        );
        // A schema-1 module whose calibration has a temperature model: the host applies it, and says when it
        // extrapolates.
        board.update(|s| {
            if let Some(c) = s.calibration.as_mut() {
                c.applied_by = "host";
                c.temperature_applied_by = Some("host");
                c.temperature_extrapolated = Some(true);
                c.temperature_model = Some("8 of 12 coefficients fitted, -10.0 to 50.0 °C".into());
                c.health_reason = None;
            }
            s.position = None;
        });
        assert_eq!(
            board.get().text(),
            "serving heading (calibration 1a2b3c4d, applied by the host, temperature model (8 of 12 coefficients \
             fitted, -10.0 to 50.0 °C) applied by the host, outside its temperature range (extrapolated), health \
             unknown)"
        );

        // How the heading is made: on the board at every heading, the subscribers told only of a change of
        // source, quality or aiding.
        use compassd_core::output::{AttitudeInfo, HeadingOutput, HeadingSource};
        use compassd_model::attitude::AttitudeQuality;
        assert_eq!(board.get().heading, None);
        let mut changes = board.subscribe();
        let mut r = HeadingOutput::new(1.0, std::time::SystemTime::now(), HeadingSource::Host);
        r.predicted_heading_error_deg = Some(0.3);
        board.note_heading(HeadingState::of(&r));
        assert!(changes.has_changed().unwrap_or(false));
        let h = changes.borrow_and_update().heading;
        assert_eq!(
            h,
            Some(HeadingState {
                source: "host",
                estimator: false,
                attitude_quality: None,
                gnss_aided: None,
                heading_sigma_deg: Some(0.3),
            }),
            "the plain correction: the calibration's predicted error as its 1σ"
        );
        let mut info = AttitudeInfo {
            heading_sigma_deg: 1.234,
            pitch_sigma_deg: 0.5,
            roll_sigma_deg: 0.5,
            quality: AttitudeQuality::GnssAided,
            dynamic: true,
            gnss_aided: true,
        };
        r.attitude = Some(info);
        board.note_heading(HeadingState::of(&r));
        assert!(
            changes.has_changed().unwrap_or(false),
            "the estimator took over"
        );
        let h = changes.borrow_and_update().heading.unwrap();
        assert_eq!(
            (
                h.source,
                h.attitude_quality,
                h.gnss_aided,
                h.heading_sigma_deg
            ),
            ("estimator", Some("gnss_aided"), Some(true), Some(1.23))
        );
        info.heading_sigma_deg = 0.9;
        r.attitude = Some(info);
        board.note_heading(HeadingState::of(&r));
        assert!(
            !changes.has_changed().unwrap_or(true),
            "only the 1σ: not published"
        );
        assert_eq!(
            board.get().heading.unwrap().heading_sigma_deg,
            Some(0.9),
            "but read"
        );
        // At rest the module's own HEADING, with the estimator's state beside it.
        info.quality = AttitudeQuality::Still;
        info.gnss_aided = false;
        let mut m = HeadingOutput::new(2.0, std::time::SystemTime::now(), HeadingSource::Module);
        m.attitude = Some(info);
        board.note_heading(HeadingState::of(&m));
        let h = changes.borrow_and_update().heading.unwrap();
        assert_eq!(
            (h.source, h.estimator, h.attitude_quality, h.gnss_aided),
            ("module", true, Some("still"), Some(false))
        );
        // The module gone: no heading is being made.
        board.update(|s| s.link = LinkState::Waiting);
        assert_eq!(board.get().heading, None);
    }

    /// The temperature judgement reaches the board when it changes or the temperature moves to another whole
    /// degree; a heading without one (no model) leaves it as it was.
    #[test]
    fn the_temperature_is_noted_to_the_whole_degree() {
        let board = StatusBoard::new("/dev/compass0".into(), "/var/lib/compassd".into());
        board.note_temperature(Some(true), Some(60.2));
        assert_eq!(
            board.get().calibration,
            None,
            "no calibration, nothing noted"
        );
        board.update(|s| {
            s.link = LinkState::Connected;
            s.calibration = Some(CalibrationState {
                id: Some("1a2b3c4d".into()),
                applied_by: "host",
                predicted_heading_error_deg: None,
                health: "unknown",
                health_reason: None,
                temperature_applied_by: Some("host"),
                temperature_extrapolated: None,
                temperature_c: None,
                temperature_model: None,
                field_residual_pct: None,
                dip_deviation_deg: None,
            })
        });
        let mut changes = board.subscribe();
        let noted = |changes: &mut watch::Receiver<ServiceStatus>| {
            let c = changes.borrow_and_update().calibration.clone();
            c.map(|c| (c.temperature_extrapolated, c.temperature_c))
        };
        board.note_temperature(Some(true), Some(60.2));
        assert!(changes.has_changed().unwrap_or(false));
        assert_eq!(noted(&mut changes), Some((Some(true), Some(60.0))));
        board.note_temperature(Some(true), Some(60.4));
        board.note_temperature(None, None);
        assert!(!changes.has_changed().unwrap_or(true), "the same degree");
        board.note_temperature(Some(true), Some(60.6));
        assert_eq!(noted(&mut changes), Some((Some(true), Some(61.0))));
        board.note_temperature(Some(false), Some(39.6));
        assert_eq!(noted(&mut changes), Some((Some(false), Some(40.0))));
    }

    /// What the temperature model knows, in STATUS words: prior only, or how many coefficients were fitted over
    /// which temperatures.
    #[test]
    fn the_temperature_model_is_described_by_what_it_knows() {
        use compassd_model::temperature::{
            CoefficientSource, TemperatureModel, TemperatureSettings,
        };
        let mut m = TemperatureModel::from_prior(
            25.0,
            &TemperatureSettings::default(),
            &nalgebra::Vector3::repeat(1000.0),
            &nalgebra::Vector3::repeat(15.0),
            1.0,
        );
        assert_eq!(describe_temperature_model(&m), "prior only, at 25.0 °C");
        m.mag.scale_per_c[0].source = CoefficientSource::Fitted;
        m.accel.bias_counts_per_c[2].source = CoefficientSource::Fitted;
        m.range_c = (-10.0, 50.0);
        assert_eq!(
            describe_temperature_model(&m),
            "2 of 12 coefficients fitted, -10.0 to 50.0 °C"
        );
    }
}
