//! The service's session with one module, sans-IO (the shape of quinn-proto, as `compassd_protocol::Client`):
//! the decisions of `compassd run` from the module's frames to the heading served, with no link, socket,
//! task or clock of its own.
//!
//! The driver (the application's device loop) feeds it what happened through the `handle_*` methods — the
//! module answered ([`Session::handle_connected`]), a SAMPLE or HEADING frame, a GNSS velocity fix, the field
//! where the vehicle is, a write's result, a reload, an unplug, shutdown — each with the time it needs passed
//! in, and then takes what to do from [`Session::poll_command`] (start or stop the stream, write a
//! calibration with the verified procedure) and what to say from [`Session::poll_event`] (a heading to
//! publish, the status board's calibration and health). A command's result comes back through
//! [`Session::handle_write_result`] before the next frame.
//!
//! What it decides, per sample: the spike filter and the device clock ([`SampleInput`]), the correction at
//! the module's temperature, the attitude estimator (its quality held, [`quality_hold`]), the heading-offset
//! learner, calibration health and its plan (an automatic recalibration is a [`Command::Write`]), the widened
//! 1σ of an installation never swung, and which heading is served: the module's own HEADING or the host's.

use std::collections::VecDeque;
use std::time::{Instant, SystemTime};

use compassd_config::{HealthMode, Settings};
use compassd_model::attitude::{AttitudeEstimate, AttitudeQuality};
use compassd_protocol::{DeviceInfo, ParamImage, ParamImageV2, StreamSet};

use crate::calfile::CalibrationFile;
use crate::gpsd_json::VelocityFix;
use crate::heading_offset_learning::HeadingOffsetProposal;
use crate::health::Candidate;
use crate::output::{CalibrationHealth, HeadingOutput};
use crate::status::{CalibrationState, ModuleInfo};

mod connect;
pub mod course;
mod hull;
pub mod quality_hold;
mod sample;
#[cfg(test)]
mod tests;
mod writes;

use connect::Link;

/// Static poses whose median dip becomes health's reference when no position gives the dip.
pub const DIP_LEARNING_POSES: usize = 5;

/// The module answered: what the driver read from it and from the state directory, and the time now.
#[derive(Debug, Clone)]
pub struct Connected {
    /// DEVICE_INFO, already checked compatible.
    pub info: DeviceInfo,
    /// The committed image's 26 slots.
    pub image: ParamImage,
    /// A schema-2 module's whole committed image (its temperature slots).
    pub image_v2: Option<ParamImageV2>,
    /// The state directory's `calibration.toml`, if any.
    pub state_file: Option<CalibrationFile>,
    /// The wall-clock time now (an automatic write before a reconnection counts against
    /// `health.min_interval_s`).
    pub now_utc: time::OffsetDateTime,
}

/// What a write was for (it comes back with its result).
#[derive(Debug)]
pub enum WriteReason {
    /// An automatic recalibration health planned.
    Recalibration(Box<Candidate>),
    /// A heading offset A learnt from the GNSS course, at device time `t_s`.
    HeadingOffset {
        /// The learner's proposal.
        proposal: HeadingOffsetProposal,
        /// Device time of the fix that completed it, seconds.
        t_s: f64,
    },
}

/// What the driver is to do on the link.
#[derive(Debug)]
pub enum Command {
    /// Start streaming these frames at this rate (then discard what queued before).
    StartStream {
        /// The frames.
        streams: StreamSet,
        /// The rate, Hz.
        rate_hz: u16,
    },
    /// Stop the stream (shutdown).
    StopStream,
    /// Write `file` with the verified procedure of `--calibrate` and record it in the state directory; the
    /// result goes back through [`Session::handle_write_result`] before anything else is handled.
    Write {
        /// The calibration to put in force.
        file: Box<CalibrationFile>,
        /// Why.
        reason: WriteReason,
    },
}

/// The calibration serving heading changed (a write): the status board's fields to replace.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationChange {
    /// The new id.
    pub id: Option<String>,
    /// `module` or `host`.
    pub applied_by: &'static str,
    /// Its predicted heading error, degrees (1σ).
    pub predicted_heading_error_deg: Option<f64>,
    /// Who applies its temperature model.
    pub temperature_applied_by: Option<&'static str>,
    /// What its temperature model knows.
    pub temperature_model: Option<String>,
    /// Its installation in words.
    pub installation: Option<String>,
}

/// What the driver is to say (outputs, the status board).
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// The module streams: who it is and the calibration serving heading (`None`: none can).
    Connected {
        /// The module.
        module: ModuleInfo,
        /// The calibration in force, as the status board shows it.
        calibration: Option<CalibrationState>,
    },
    /// A heading to publish, the declination where the vehicle is applied.
    Publish(Box<HeadingOutput>),
    /// The calibration's health changed (or was judged for the first time).
    Health {
        /// The state.
        state: CalibrationHealth,
        /// Why, when not simply ok.
        reason: Option<String>,
    },
    /// The latest judged static pose's residuals (rounded to 0.01).
    Residuals {
        /// |field| against the reference, %.
        field_pct: f64,
        /// Dip against the reference, degrees.
        dip_deviation_deg: f64,
    },
    /// A write put another calibration in force.
    CalibrationChanged(CalibrationChange),
    /// The estimator's GNSS antenna offset, not declared (`installation.antenna_m` zero, `antenna_at_module` not set): said when it moved
    /// ([`AntennaEstimate::moved_from`]), and the last one at shutdown or when the link ends; `None`: nothing
    /// is estimated any more (a reload declared it, or the estimator stopped).
    Antenna(Option<AntennaEstimate>),
    /// The GNSS course against the heading ([`course`]): said when it starts and when it clears.
    CourseMismatch(course::CourseMismatch),
}

/// The GNSS antenna's offset from the module the estimator holds when it is not declared (`apply` prints the
/// same at the end of a drive).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AntennaEstimate {
    /// Vehicle axes (forward, starboard, down), m.
    pub antenna_m: [f64; 3],
    /// 1σ per axis, m.
    pub sigma_m: [f64; 3],
    /// The last one of the link (shutdown, unplugged).
    pub last: bool,
    /// Device time of the latest sample when it was said, s.
    pub t_s: f64,
}

impl AntennaEstimate {
    /// Least move of a component said again, m.
    pub const MOVE_M: f64 = 0.1;
    /// Least relative change of a component's 1σ said again.
    pub const SIGMA_CHANGE: f64 = 0.2;
    /// Least device time between two said (the 1σ shrinks by a fifth every few fixes while turns teach it).
    pub const EVERY_S: f64 = 60.0;

    /// Worth saying against the one said before: [`Self::EVERY_S`] later, a component moved by
    /// [`Self::MOVE_M`] or its 1σ changed by [`Self::SIGMA_CHANGE`] of itself (the estimate converging), so
    /// the log does not repeat each fix's centimetre.
    pub fn moved_from(&self, said: &Self) -> bool {
        self.t_s - said.t_s >= Self::EVERY_S
            && (0..3).any(|i| {
                (self.antenna_m[i] - said.antenna_m[i]).abs() >= Self::MOVE_M
                    || (self.sigma_m[i] - said.sigma_m[i]).abs()
                        >= Self::SIGMA_CHANGE * said.sigma_m[i]
            })
    }
}

/// A write's outcome, as the driver saw it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WriteResult {
    /// Written and read back: in force (and saved in the state directory).
    Verified,
    /// Not put in force (the driver said why in the log).
    NotInForce,
}

/// A reload's settings that change in place, the module link kept.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reload {
    /// `output.attitude_estimator`.
    pub attitude_estimator: bool,
    /// `installation.antenna_m` (the estimator's lever arm to the GNSS antenna; the rest of `[installation]`
    /// restarts the link; with `antenna_at_module`, `Some([0, 0, 0])`; `None`: not declared, estimated).
    pub antenna_m: Option<[f64; 3]>,
}

/// The session (see the module's text). One value for the service's life: [`Session::handle_connected`]
/// starts a link, [`Session::handle_unplugged`] ends it.
#[derive(Debug)]
pub struct Session {
    settings: Settings,
    /// `location.declination_deg`, else the World Magnetic Model's at the configured position.
    configured_declination: Option<f64>,
    /// The World Magnetic Model's declination where gpsd says the vehicle is.
    here_declination: Option<f64>,
    /// The date, for the World Magnetic Model at the configured place.
    today: (i32, u8, u8),
    /// `output.attitude_estimator` now (a reload changes it in place).
    estimator_wanted: bool,
    link: Option<Link>,
    commands: VecDeque<Command>,
    events: VecDeque<Event>,
}

/// A sample whose heading is served once the write it caused has its result (the heading then comes from
/// the calibration in force after it, as when the write was awaited in line).
#[derive(Debug, Clone)]
struct Pending {
    t_s: f64,
    sample: compassd_model::pose::Sample,
    status: u16,
    arrived: Instant,
    now: SystemTime,
}

/// The estimator, not the module's plain tilt compensation, makes the heading: the vehicle moves or
/// accelerates.
pub fn estimator_serves(e: &AttitudeEstimate) -> bool {
    !matches!(
        e.quality,
        AttitudeQuality::Still | AttitudeQuality::Initialising
    ) || e.dynamic
}

impl Session {
    /// A session for `settings`, on `today` (UTC: the World Magnetic Model's date), with
    /// `output.attitude_estimator` as `settings` has it.
    pub fn new(settings: Settings, today: (i32, u8, u8)) -> Self {
        let configured_declination = crate::calsetup::location_field(&settings.location, today).0;
        let estimator_wanted = settings.output.attitude_estimator;
        Self {
            settings,
            configured_declination,
            here_declination: None,
            today,
            estimator_wanted,
            link: None,
            commands: VecDeque::new(),
            events: VecDeque::new(),
        }
    }

    /// The declination now: `location.declination_deg` when given, else the World Magnetic Model's where
    /// gpsd says the vehicle is, else at the configured position.
    pub fn declination_now(&self) -> Option<f64> {
        self.settings
            .location
            .declination_deg
            .or(self.here_declination)
            .or(self.configured_declination)
    }

    /// The field where the vehicle is (gpsd's position through the World Magnetic Model): its declination.
    pub fn handle_position(&mut self, declination_deg: Option<f64>) {
        self.here_declination = declination_deg;
    }

    /// A reload's in-place settings: the estimator follows `output.attitude_estimator` at once, the link
    /// kept.
    pub fn handle_reload(&mut self, reload: Reload) {
        if reload.antenna_m != self.settings.installation.antenna_m {
            self.settings.installation.antenna_m = reload.antenna_m;
            if let Some(link) = self.link.as_mut() {
                link.antenna_moved(reload.antenna_m);
                // Declared now: nothing estimated to show; not declared again: said afresh from the next fix.
                link.antenna_said = None;
                self.events.push_back(Event::Antenna(None));
            }
        }
        if reload.attitude_estimator == self.estimator_wanted {
            return;
        }
        self.estimator_wanted = reload.attitude_estimator;
        let on = self.estimator_wanted;
        let declination = self.declination_now();
        if let Some(link) = self.link.as_mut() {
            link.estimator_wanted(on, &self.settings, declination);
            self.events.push_back(Event::Antenna(None));
            if let Some(c) = link.course.stop() {
                self.events.push_back(Event::CourseMismatch(c));
            }
            tracing::info!(
                on,
                "output.attitude_estimator changed: the estimator follows, the module link kept"
            );
        }
    }

    /// The link ended (unplugged, a read error): what was learnt of this connection goes (the temperature
    /// store saves on the way); the next module starts afresh at [`Session::handle_connected`].
    pub fn handle_unplugged(&mut self) {
        self.say_last_antenna();
        if let Some(c) = self.link.as_mut().and_then(|l| l.course.stop()) {
            self.events.push_back(Event::CourseMismatch(c));
        }
        self.link = None;
        self.commands.clear();
    }

    /// The link's last antenna estimate, when one was said (the estimate goes with the link).
    fn say_last_antenna(&mut self) {
        if let Some(a) = self.link.as_mut().and_then(|l| l.antenna_news(true)) {
            self.events.push_back(Event::Antenna(Some(a)));
        }
    }

    /// Shutdown: stop the stream (and say the antenna estimate the drive ends with).
    pub fn handle_shutdown(&mut self) {
        self.say_last_antenna();
        if self.link.is_some() {
            self.commands.push_back(Command::StopStream);
        }
    }

    /// Whether gpsd's velocity is wanted on this link (the estimator on a vehicle, or the heading-offset
    /// learner, or a declared boat's estimator), with `location.source = "gpsd"`.
    pub fn wants_velocity(&self) -> bool {
        self.settings.location.gpsd.is_some()
            && self
                .link
                .as_ref()
                .is_some_and(|l| l.estimator_vehicle || l.learner.is_some())
    }

    /// The module's HEADING frame, arrived at `arrived`, `now` the wall-clock time.
    pub fn handle_heading(
        &mut self,
        h: &compassd_protocol::Heading,
        arrived: Instant,
        now: SystemTime,
    ) {
        let Some(link) = self.link.as_mut() else {
            return;
        };
        if let Some(r) = link.module_heading(h, arrived, now) {
            self.publish(r);
        }
    }

    /// A GNSS velocity fix from gpsd (host time).
    pub fn handle_fix(&mut self, fix: &VelocityFix) {
        let declination = self.declination_now();
        let auto = self.settings.health.mode == HealthMode::Auto;
        let Some(link) = self.link.as_mut() else {
            return;
        };
        if let Some(c) = link.push_fix(fix, declination, auto) {
            self.commands.push_back(c);
        }
        if let Some(a) = link.antenna_news(false) {
            self.events.push_back(Event::Antenna(Some(a)));
        }
    }

    /// The next thing to do on the link.
    pub fn poll_command(&mut self) -> Option<Command> {
        self.commands.pop_front()
    }

    /// The next thing to say.
    pub fn poll_event(&mut self) -> Option<Event> {
        self.events.pop_front()
    }

    /// Queues a heading with the declination where the vehicle is now (true heading follows it).
    fn publish(&mut self, mut r: HeadingOutput) {
        if let Some(d) = self.declination_now() {
            r.declination_deg = Some(d);
            r.true_heading_deg = r
                .heading_deg
                .map(|h| compassd_model::heading::wrap_360(h + d));
        }
        self.events.push_back(Event::Publish(Box::new(r)));
    }

    /// Queues the calibration's health for the status board (when a calibration is in force).
    fn health_event(&mut self) {
        if let Some(link) = self.link.as_ref().filter(|l| l.cal.is_some()) {
            self.events.push_back(Event::Health {
                state: link.health.state,
                reason: link.health.reason().map(str::to_owned),
            });
        }
    }
}

/// `old` with the heading offset A of `p`, learnt from the GNSS course (its id follows). `None` without an
/// installation layer (the learner runs only on a swung calibration).
pub fn with_heading_offset(
    old: &CalibrationFile,
    p: &HeadingOffsetProposal,
) -> Option<CalibrationFile> {
    let mut section = old.installation.clone()?;
    section.heading_offset_deg = Some(p.offset_deg);
    section.heading_offset_sigma_deg = Some(p.sigma_deg);
    section.heading_offset_source = Some("gnss_course".into());
    Some(old.clone().with_installation(section))
}
