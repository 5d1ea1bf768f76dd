//! The module answered: which calibration serves heading, how health judges it, the estimator and the
//! learner of this link.

use compassd_config::{HealthMode, Settings, VehicleKind};
use compassd_model::attitude::{AttitudeEstimate, AttitudeEstimator, AttitudeSettings};
use compassd_model::pipeline::PipelineSettings;
use compassd_protocol::{
    ParamId, ParamImage, ParamImageV2, StreamSet, PARAM_COUNT, PARAM_COUNT_V2,
};

use super::quality_hold::QualityHold;
use super::{Command, Connected, Event, Session, DIP_LEARNING_POSES};
use crate::active::{corrector_from_image, in_force, ActiveCalibration};
use crate::calfile::CalibrationFile;
use crate::calsetup::{pipeline_settings, references, FieldSource, References};
use crate::gpsd_json::ClockMap;
use crate::heading_offset_learning::{HeadingOffsetLearner, HeadingOffsetLearning};
use crate::health::{cannot_judge, HealthMonitor, HealthSettings};
use crate::output::{AttitudeInfo, CalibrationHealth};
use crate::status::{CalibrationState, ModuleInfo};
use crate::stream::{DeviceClock, SampleInput};
use crate::temperature_store::TemperatureStore;

/// One connection's state: what serves heading, health, the estimator, the learner.
#[derive(Debug)]
pub(super) struct Link {
    /// The module's parameter schema.
    pub(super) schema: u16,
    /// The calibration in force.
    pub(super) cal: Option<ActiveCalibration>,
    /// Its file (its module layer, for the installation; its installation).
    pub(super) file: Option<CalibrationFile>,
    pub(super) health: HealthMonitor,
    /// Health's settings (kept to start the monitor again once the dip is learnt).
    pub(super) health_settings: HealthSettings,
    /// The static poses' dips, while the dip is learnt (no position known).
    pub(super) learn_dip: Option<Vec<f64>>,
    /// `health.mode = "auto"`: the pipeline and references of a recalibration.
    pub(super) auto: Option<(PipelineSettings, References)>,
    pub(super) input: SampleInput<(std::time::Instant, std::time::SystemTime)>,
    /// The HEADING frames' device clock.
    pub(super) heading_clock: DeviceClock,
    /// The estimator may run (a vehicle of either kind).
    pub(super) estimator_vehicle: bool,
    pub(super) estimator_on: bool,
    pub(super) estimator: Option<AttitudeEstimator>,
    pub(super) learner: Option<HeadingOffsetLearner>,
    pub(super) clock_map: ClockMap,
    /// The estimator's latest state, for the module's HEADING frames served at rest.
    pub(super) last_estimate: Option<AttitudeEstimate>,
    /// What the outputs say of it: its quality held against flapping.
    pub(super) hold: QualityHold,
    pub(super) said: Option<AttitudeInfo>,
    /// The module's latest temperature (SAMPLE), for the range check of the module's own heading.
    pub(super) last_temperature_c: Option<f64>,
    /// A sample whose heading waits for the write it caused.
    pub(super) pending: Option<super::Pending>,
    /// Whether a write is out.
    pub(super) writing: bool,
    /// The plain heading's 1σ parts over the samples before it (`apply --attitude plain`'s, one code).
    pub(super) plain_sigma: compassd_model::plain_sigma::PlainSigma,
    /// The latest sample's plain-heading 1σ, degrees, for a heading the estimator did not make.
    pub(super) plain_sigma_deg: Option<f64>,
    /// The latest sample's device time, seconds: a step back is the module restarting.
    pub(super) last_sample_t_s: Option<f64>,
    /// The antenna estimate last said (not declared), for [`Link::antenna_news`].
    pub(super) antenna_said: Option<super::AntennaEstimate>,
    /// The GNSS course against the heading, as said.
    pub(super) course: super::course::CourseWatch,
    /// What to say of it after the latest sample.
    pub(super) course_news: Option<super::course::CourseMismatch>,
    /// Whether the outputs say a hull in a seaway, as logged.
    pub(super) hull: super::hull::HullWatch,
}

impl Session {
    /// The module answered: decides the calibration in force, starts health, the estimator and the learner,
    /// and asks for the stream (SAMPLE and HEADING) and says who serves.
    pub fn handle_connected(&mut self, c: Connected) {
        let declination = self.declination_now();
        let mut cal = choose_calibration(
            &c.image,
            c.image_v2.as_ref(),
            c.info.param_schema_version,
            c.state_file.as_ref(),
            declination,
        );
        self.commands.push_back(Command::StartStream {
            streams: StreamSet::SAMPLE.union(StreamSet::HEADING),
            rate_hz: self.settings.device.sample_rate_hz,
        });
        let file = c.state_file.filter(|f| {
            cal.as_ref()
                .is_some_and(|c| c.id.as_deref() == Some(f.id.as_str()))
        });
        self.events.push_back(Event::Connected {
            module: module_info(&c.info),
            calibration: cal.as_ref().map(|c| board_state(c, file.as_ref())),
        });
        let (health, health_settings, learn_dip) =
            self.start_health(&mut cal, file.as_ref(), c.now_utc);
        let link = self.start_link(
            c.info.param_schema_version,
            cal,
            file,
            health,
            health_settings,
            learn_dip,
        );
        self.link = Some(link);
        self.health_event();
    }

    /// Health: judged when the calibration in force is known with its field and dip (without the
    /// calibration's own record here, the configured place gives the reference); otherwise said once, with
    /// what to do, and carried in every output and STATUS.
    fn start_health(
        &self,
        cal: &mut Option<ActiveCalibration>,
        file: Option<&CalibrationFile>,
        now_utc: time::OffsetDateTime,
    ) -> (HealthMonitor, HealthSettings, Option<Vec<f64>>) {
        let mode = self.settings.health.mode;
        let learn_dip = match cal.as_mut() {
            Some(c) if mode != HealthMode::Off => self.reference_from_place(c),
            _ => None,
        };
        let cannot = if learn_dip.is_some() {
            Some(format!(
                "judging: learning the dip from the first {DIP_LEARNING_POSES} static poses (no position known)"
            ))
        } else {
            cannot_judge(cal.as_ref(), &self.settings.service.state_dir)
        };
        if let (Some(why), false, None) = (&cannot, mode == HealthMode::Off, &learn_dip) {
            tracing::warn!("calibration health cannot be judged: {why}");
        }
        let settings = HealthSettings::new(&self.settings.health).with_prior(
            crate::calsetup::temperature_settings(&self.settings.calibration),
        );
        let mut health = HealthMonitor::new(settings, cannot);
        // Poses are kept for the temperature model only where they can be used: `auto`, and a calibration
        // with a temperature model.
        if let (HealthMode::Auto, Some(c)) = (mode, cal.as_ref()) {
            if let (Some(id), Some(_)) = (c.id.as_deref(), c.temperature.as_ref()) {
                health = health.with_temperature_store(TemperatureStore::load(
                    &self.settings.service.state_dir,
                    id,
                ));
            }
        }
        // An automatic write before a reconnection still counts against health.min_interval_s.
        if let Some(f) = file.filter(|f| {
            f.conditions.source == crate::health::AUTO_SOURCE
                || f.conditions.source == crate::health::AUTO_TEMPERATURE_SOURCE
        }) {
            let created = time::OffsetDateTime::parse(
                &f.created_utc,
                &time::format_description::well_known::Rfc3339,
            );
            if let Ok(created) = created {
                health.written_ago((now_utc - created).as_seconds_f64());
            }
        }
        // A module in a vehicle (the estimator's, a mount, an installation layer) is swung, never hand-held;
        // never swung, its field is watched while driving and its heading's σ covers the iron it may have.
        let mounted = compassd_model::mount::Mount::parse(&self.settings.installation.mount)
            .is_ok_and(|m| m != compassd_model::mount::Mount::NONE);
        let swung = file.is_some_and(|f| f.installation.is_some());
        let vehicle = self.is_vehicle(file);
        let settings = settings.in_vehicle(vehicle || mounted || swung, swung);
        health.set_settings(settings);
        (health, settings, learn_dip)
    }

    /// On land, a vehicle: GNSS from gpsd, or a swung calibration. Not a module turned by hand, where the
    /// road-vehicle model does not hold.
    fn is_land_vehicle(&self, file: Option<&CalibrationFile>) -> bool {
        let gpsd = self.settings.location.gpsd.is_some();
        self.settings.installation.vehicle == VehicleKind::Land
            && (gpsd || file.is_some_and(|f| f.installation.is_some()))
    }

    /// A vehicle: on land as above; a declared boat always (it never stops for a static pose, and its
    /// seaway model needs neither GNSS nor a swing).
    fn is_vehicle(&self, file: Option<&CalibrationFile>) -> bool {
        self.settings.installation.vehicle == VehicleKind::Boat || self.is_land_vehicle(file)
    }

    fn start_link(
        &self,
        schema: u16,
        cal: Option<ActiveCalibration>,
        file: Option<CalibrationFile>,
        health: HealthMonitor,
        health_settings: HealthSettings,
        learn_dip: Option<Vec<f64>>,
    ) -> Link {
        let gpsd = self.settings.location.gpsd.is_some();
        let land = self.settings.installation.vehicle == VehicleKind::Land;
        // A declared boat's estimator serves the plain tilt compensation with its own 1σ (its seaway model),
        // with or without GNSS, swung or not.
        let estimator_vehicle = self.is_vehicle(file.as_ref());
        let estimator_on = estimator_vehicle && self.estimator_wanted;
        let declination = self.declination_now();
        let plain_sigma = new_plain_sigma(&self.settings, file.as_ref());
        let estimator = cal
            .as_ref()
            .filter(|_| estimator_on)
            .and_then(|c| new_estimator(&self.settings, c, file.as_ref(), declination));
        // On land, a swung calibration's heading offset A is learnt from gpsd's course while driving straight.
        let learner = file
            .as_ref()
            .filter(|_| gpsd && land)
            .and_then(|f| f.installation.as_ref())
            .map(|i| new_learner(&self.settings, i.heading_offset_deg.unwrap_or(0.0)));
        Link {
            schema,
            auto: self.auto_references(),
            cal,
            file,
            health,
            health_settings,
            learn_dip,
            input: SampleInput::default(),
            heading_clock: DeviceClock::default(),
            estimator_vehicle,
            estimator_on,
            estimator,
            learner,
            clock_map: ClockMap::default(),
            last_estimate: None,
            hold: QualityHold::default(),
            said: None,
            last_temperature_c: None,
            pending: None,
            writing: false,
            plain_sigma,
            plain_sigma_deg: None,
            antenna_said: None,
            last_sample_t_s: None,
            course: super::course::CourseWatch::default(),
            course_news: None,
            hull: super::hull::HullWatch::default(),
        }
    }

    /// Health's reference for a calibration whose own record (its file in the state directory, with the field
    /// and dip it was made at) is not here: the configured place's field (`location.field_ut`, or the World
    /// Magnetic Model's at the position) and dip (the model's). Without a position the dip is learnt from the
    /// first static poses: returns the list to learn it in. Said in the log either way.
    fn reference_from_place(&self, c: &mut ActiveCalibration) -> Option<Vec<f64>> {
        if c.field_ut.is_some() && c.dip_deg.is_some() {
            return None;
        }
        let (_, field_ut, dip_deg) =
            crate::calsetup::location_field(&self.settings.location, self.today);
        let id = c.id.clone().unwrap_or_else(|| "without id".into());
        match (c.field_ut.or(field_ut), c.dip_deg.or(dip_deg)) {
            (Some(q), Some(dip)) => {
                tracing::info!(
                    calibration = %id,
                    field_ut = q,
                    dip_deg = dip,
                    "calibration health judged against the configured place ([location], the World Magnetic \
                     Model): the calibration's own record is not in the state directory"
                );
                c.field_ut = Some(q);
                c.dip_deg = Some(dip);
                None
            }
            (Some(q), None) => {
                tracing::info!(
                    calibration = %id,
                    field_ut = q,
                    "calibration health judged against location.field_ut; no position is known, so the dip is \
                     learnt from the first {DIP_LEARNING_POSES} static poses"
                );
                c.field_ut = Some(q);
                Some(Vec::new())
            }
            _ => None,
        }
    }

    /// With `health.mode = "auto"`: the references and pipeline settings of an automatic recalibration (the
    /// same stop rule and gates as `--calibrate`); `None`, said once, when the local field is not known.
    fn auto_references(&self) -> Option<(PipelineSettings, References)> {
        if self.settings.health.mode != HealthMode::Auto {
            return None;
        }
        let loc = &self.settings.location;
        let source = FieldSource {
            field_ut: loc.field_ut,
            location: loc.position,
            date: None,
            declination_deg: loc.declination_deg,
        };
        match references(&source, crate::health::AUTO_SOURCE) {
            Ok(r) if r.conditions.field_ut.is_some() => {
                Some((pipeline_settings(&r, &self.settings.calibration), r))
            }
            Ok(_) => {
                tracing::warn!("health.mode = \"auto\" cannot recalibrate: the local field is not known; set location.field_ut or latitude_deg/longitude_deg");
                None
            }
            Err(e) => {
                tracing::warn!(error = %e, "health.mode = \"auto\" cannot recalibrate: the local field is not known");
                None
            }
        }
    }
}

impl Link {
    /// `installation.antenna_m` changed by a reload: the running estimator takes the new lever arm, its state
    /// and the module link kept. The log says what the estimator holds (read back).
    pub(super) fn antenna_moved(&mut self, antenna_m: Option<[f64; 3]>) {
        let Some(e) = self.estimator.as_mut() else {
            return;
        };
        match e.set_antenna_m(antenna_m.map(nalgebra::Vector3::from)) {
            Ok(()) => {
                let (held, sigma) = e.antenna_m();
                tracing::info!(
                    antenna_m = ?[held.x, held.y, held.z],
                    antenna_sigma_m = ?[sigma.x, sigma.y, sigma.z],
                    "installation.antenna_m or antenna_at_module changed: the estimator's lever arm follows, the module link kept"
                );
            }
            Err(why) => tracing::error!(
                error = %why,
                "installation.antenna_m or antenna_at_module changed but the estimator refuses it; it keeps the antenna it had"
            ),
        }
    }

    /// The estimator's antenna offset when it is not declared and worth saying: the first after a fix, then
    /// when it moved ([`super::AntennaEstimate::moved_from`]); with `last` (shutdown, the link ending) the
    /// latest, if any was said before. `None` when declared, without the estimator or GNSS, or not new.
    pub(super) fn antenna_news(&mut self, last: bool) -> Option<super::AntennaEstimate> {
        let e = self.estimator.as_ref()?;
        // Declared, or a declared boat's (which does not estimate it): nothing measured to say.
        if !e.antenna_estimated() {
            return None;
        }
        // Said on the device clock: not before the first sample.
        let t_s = self.last_sample_t_s?;
        let (r, sigma) = e.antenna_m();
        if !(r.iter().chain(sigma.iter()).all(|v| v.is_finite())) {
            return None;
        }
        let now = super::AntennaEstimate {
            antenna_m: r.into(),
            sigma_m: sigma.into(),
            last,
            t_s,
        };
        let news = match &self.antenna_said {
            None => !last,
            Some(said) => last || now.moved_from(said),
        };
        if !news {
            return None;
        }
        // The last one is said once (shutdown, then the link's end, say nothing twice).
        self.antenna_said = (!last).then_some(now);
        Some(now)
    }

    /// `output.attitude_estimator` turned `on` or off by a reload.
    pub(super) fn estimator_wanted(
        &mut self,
        on: bool,
        settings: &Settings,
        declination: Option<f64>,
    ) {
        let on = on && self.estimator_vehicle;
        if on == self.estimator_on {
            return;
        }
        self.estimator_on = on;
        // A new estimator (or none) starts its antenna from the prior: said afresh.
        self.antenna_said = None;
        self.estimator = match self.cal.as_ref().filter(|_| on) {
            Some(c) => new_estimator(settings, c, self.file.as_ref(), declination),
            None => {
                self.last_estimate = None;
                self.said = None;
                self.hold = QualityHold::default();
                None
            }
        };
    }
}

/// Which calibration serves heading, from the module's committed image (`image`, a schema-2 module's
/// `image_v2`) and the state directory's file. A module of parameter schema `schema` that cannot apply the
/// calibration's temperature model (schema 1) leaves heading to the host, which computes it from SAMPLE
/// frames with the model.
pub(super) fn choose_calibration(
    image: &ParamImage,
    image_v2: Option<&ParamImageV2>,
    schema: u16,
    host: Option<&CalibrationFile>,
    declination_now: Option<f64>,
) -> Option<ActiveCalibration> {
    if image.calibration_id() == 0 {
        return host.map(|f| ActiveCalibration::from_file(f, declination_now));
    }
    let id = format!("{:08x}", image.calibration_id());
    // Where the vehicle is now beats where it was calibrated.
    let declination_deg = declination_now.or(image.declination_deg().map(f64::from));
    // The host's copy of the same calibration (by id) gives Q, dip and quality for health checks.
    Some(match host.filter(|f| f.id == id) {
        Some(f) => {
            let mut c = in_force(f, schema, declination_deg);
            // Only a temperature model read back from the module counts as applied by it.
            if c.in_module && c.temperature.is_some() {
                let held = holds_temperature_slots(image_v2, f);
                if !held {
                    tracing::info!(id = %id, "the module's temperature slots differ from the calibration file's: compassd applies the temperature model (heading from SAMPLE frames)");
                }
                c.in_module = held;
            }
            c
        }
        None => ActiveCalibration {
            corrector: corrector_from_image(image),
            in_module: true,
            declination_deg,
            predicted_heading_error_deg: None,
            field_ut: None,
            dip_deg: None,
            id: Some(id),
            temperature: None,
            scales: None,
        },
    })
}

/// Whether a schema-2 module's committed temperature slots (docs/protocol.md 5.6) are those of `f`; `false`
/// for a schema-1 module (no slots) or a file that cannot become an image.
fn holds_temperature_slots(committed: Option<&ParamImageV2>, f: &CalibrationFile) -> bool {
    let (Some(held), Ok(want)) = (committed, f.device_image_v2()) else {
        return false;
    };
    (PARAM_COUNT as u16..PARAM_COUNT_V2 as u16)
        .map(ParamId)
        .all(|id| want.get_bits(id).is_some() && want.get_bits(id) == held.get_bits(id))
}

/// The module as its DEVICE_INFO answered.
fn module_info(info: &compassd_protocol::DeviceInfo) -> ModuleInfo {
    ModuleInfo {
        model: info.model_str().unwrap_or("?").to_owned(),
        serial: info.serial.to_string(),
        firmware: format!(
            "{}.{}.{}",
            info.firmware.major, info.firmware.minor, info.firmware.patch
        ),
    }
}

/// The calibration in force as the status board shows it when the module connects (health not judged yet).
fn board_state(c: &ActiveCalibration, file: Option<&CalibrationFile>) -> CalibrationState {
    CalibrationState {
        id: c.id.clone(),
        applied_by: if c.in_module { "module" } else { "host" },
        predicted_heading_error_deg: c.predicted_heading_error_deg,
        health: CalibrationHealth::Unknown.as_str(),
        health_reason: None,
        temperature_applied_by: c.temperature_applied_by(),
        temperature_extrapolated: None,
        temperature_c: None,
        temperature_model: c
            .temperature
            .as_ref()
            .map(crate::status::describe_temperature_model),
        field_residual_pct: None,
        dip_deviation_deg: None,
        // Only the file of the calibration in force says how it is installed.
        installation: file
            .and_then(|f| f.installation.as_ref())
            .map(crate::status::installation_text),
    }
}

/// An attitude estimator for the calibration in force: its dip, the declination where the vehicle is, the
/// calibration's predicted heading error as the heading's own 1σ, the motion model `installation.vehicle`
/// names and the GNSS antenna's offset `installation.antenna_m` ([`crate::attitude_setup::with_installation`]).
pub(super) fn new_estimator(
    settings: &Settings,
    c: &ActiveCalibration,
    file: Option<&CalibrationFile>,
    declination: Option<f64>,
) -> Option<AttitudeEstimator> {
    // With the calibration's file, `apply`'s settings (one estimator, one set of numbers): its gravity,
    // the installation's reference dip, its predicted heading error.
    let file = file.filter(|f| c.id.as_deref() == Some(f.id.as_str()));
    let s = match file {
        Some(f) => crate::attitude_setup::attitude_settings(f, declination),
        None => {
            // Without a position, normal gravity at 45° (at the configured altitude).
            let location = &settings.location;
            let lat = location.position.map_or(45.0, |(lat, _, _)| lat);
            let mut s = AttitudeSettings::road_vehicle(compassd_model::geo::normal_gravity_mps2(
                lat,
                location.altitude_m,
            ));
            s.dip_deg = c.dip_deg.filter(|d| d.is_finite());
            s.declination_deg = declination;
            if let Some(p) = c
                .predicted_heading_error_deg
                .filter(|p| p.is_finite() && *p >= 0.0)
            {
                s.base_heading_sigma_deg = p;
            }
            s
        }
    };
    let s = crate::attitude_setup::with_installation(s, &settings.installation);
    match AttitudeEstimator::new(s) {
        Ok(e) => Some(e),
        Err(e) => {
            tracing::warn!(error = %e, "no attitude estimator: the heading in motion is the plain tilt compensation");
            None
        }
    }
}

/// A plain heading's 1σ as `apply --attitude plain` gives it: the spread over half a second before the
/// sample, the acceleration's RMS over a second, against the calibration's gravity (its file's accelerometer
/// reference; without the file, normal gravity at the configured place, as the estimator's).
pub(super) fn new_plain_sigma(
    settings: &Settings,
    file: Option<&CalibrationFile>,
) -> compassd_model::plain_sigma::PlainSigma {
    let gravity = file.map_or_else(
        || {
            let location = &settings.location;
            let lat = location.position.map_or(45.0, |(lat, _, _)| lat);
            compassd_model::geo::normal_gravity_mps2(lat, location.altitude_m)
        },
        |f| f.quality.accel.reference,
    );
    compassd_model::plain_sigma::PlainSigma::new(0.5, 1.0, gravity)
}

/// The heading-offset learner for a calibration whose A is `offset_deg`, rate-limited as every automatic
/// write is (`health.min_interval_s`).
pub(super) fn new_learner(settings: &Settings, offset_deg: f64) -> HeadingOffsetLearner {
    HeadingOffsetLearner::new(
        HeadingOffsetLearning {
            min_interval_s: settings.health.min_interval.as_secs_f64(),
            ..HeadingOffsetLearning::default()
        },
        offset_deg,
    )
}
