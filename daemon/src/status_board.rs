//! What the running service is doing, in one place: the device loop writes it; systemd's STATUS line, the
//! control socket (`compassd status`) and the MQTT telemetry read it.
//!
//! Only what the service has seen is here: the module's identity as its DEVICE_INFO said, the calibration id
//! as read back from its committed image or from the state directory, and the health the monitor judged.

use tokio::sync::watch;

#[cfg(test)]
pub(crate) use compassd_core::status::{describe_temperature_model, CalibrationState};
pub(crate) use compassd_core::status::{
    no_true_heading_from_gpsd, HeadingState, LinkState, ServiceStatus, NO_TRUE_HEADING,
};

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
            antenna: None,
            antenna_declared_m: None,
            course_mismatch: None,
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

    /// A heading was served with true heading (`missing` `None`) or without it, `missing` saying why and what
    /// to do ([`NO_TRUE_HEADING`] or [`no_true_heading_from_gpsd`]): the board, and the log once per change,
    /// say so.
    pub(crate) fn note_true_heading(&self, missing: Option<&str>) {
        if self.tx.borrow().true_heading_warning.as_deref() == missing {
            return;
        }
        match missing {
            Some(why) => tracing::warn!("{why}"),
            None => tracing::info!("true heading served (the declination is known)"),
        }
        self.update(|s| s.true_heading_warning = missing.map(str::to_owned));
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
            // Nothing served: no heading is being made, nor an antenna estimated.
            if !s.serving() {
                s.heading = None;
                s.antenna = None;
                s.course_mismatch = None;
            }
            changed = *s != before;
            changed
        });
        if changed {
            let now = self.get();
            if now.text() != before.text() {
                let _ = crate::notify::status(&now.text());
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
                installation: None,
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
                installation: None,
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
