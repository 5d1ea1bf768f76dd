//! The thin driver of one module link: it reads the link's events, gpsd's fixes and the reload's in-place
//! settings, feeds the session core ([`compassd_core::Session`]), and does what it commands (start or stop
//! the stream, a verified write recorded in the state directory) and says what it says (the outputs, the
//! status board). Every decision is the core's.

use std::time::SystemTime;

use compassd_config::Settings;
use compassd_core::calfile::CalibrationFile;
use compassd_core::session::{CalibrationChange, Command, Connected, Event, Reload, WriteResult};
use compassd_core::{HeadingOutput, Session};
use compassd_host::link::{DeviceEvent, DeviceLink, EventReceiver, LinkError};
use compassd_host::transport::TransportSpec;
use compassd_host::writeback::write_image_v2;
use tokio_util::sync::CancellationToken;

use super::{AntennaRx, FieldHereRx, OutputsRx, StateDir};
use crate::device_loop::{DeviceHandler, Flow};
use crate::gnss_velocity::VelocityFix;
use crate::status_board::{HeadingState, LinkState, StatusBoard};

/// How long the service waits for gpsd's first fix (`location.source = "gpsd"`, no position configured)
/// before it warns that no true heading is served: a receiver that already has a fix gives one in seconds; a
/// cold start takes up to about half a minute.
const GPSD_FIRST_FIX_WAIT: std::time::Duration = std::time::Duration::from_secs(30);

/// What every link of the device task shares.
pub(super) struct Context {
    pub(super) settings: Settings,
    /// The field at the position gpsd reports (`location.source = "gpsd"`).
    pub(super) here: Option<FieldHereRx>,
    /// gpsd's address and since when its first fix is awaited (`location.source = "gpsd"`).
    pub(super) gpsd_first_fix: Option<(std::net::SocketAddr, std::time::Instant)>,
    pub(super) state: StateDir,
    /// The outputs now (a reload changes them in place while the link stays).
    pub(super) outputs: OutputsRx,
    /// `installation.antenna_m` now (a reload changes it in place while the link stays).
    pub(super) antenna: AntennaRx,
    pub(super) shutdown: CancellationToken,
    pub(super) board: StatusBoard,
}

impl Context {
    /// The World Magnetic Model's declination where gpsd says the vehicle is.
    fn here_declination(&self) -> Option<f64> {
        self.here
            .as_ref()
            .and_then(|rx| rx.borrow().map(|h| h.declination_deg))
    }
}

/// One link: the module's checks, the session core told it answered, the stream started, then the device
/// loop until the link ends or shutdown (`Ok`).
pub(super) async fn serve_link(
    session: &mut Session,
    ctx: &Context,
    link: &mut DeviceLink,
    events: &mut EventReceiver,
) -> Result<(), LinkError> {
    let info = link.device_info_compatible().await?;
    // What `compassd status` reads too: the committed bank, all 39 slots of a schema-2 module.
    let committed = link.read_committed().await?;
    session.handle_position(ctx.here_declination());
    session.handle_reload(Reload {
        attitude_estimator: ctx.outputs.borrow().attitude_estimator(),
        antenna_m: *ctx.antenna.borrow(),
    });
    session.handle_connected(Connected {
        info,
        image: committed.image,
        image_v2: committed.v2,
        state_file: ctx.state.current(),
        now_utc: time::OffsetDateTime::now_utc(),
    });
    let mut driver = Driver {
        session,
        ctx,
        velocity: None,
    };
    driver.pump(link, Some(events)).await?;
    let velocity_stop = ctx.shutdown.child_token();
    let _velocity_guard = velocity_stop.clone().drop_guard();
    driver.velocity = ctx
        .settings
        .location
        .gpsd
        .filter(|_| driver.session.wants_velocity())
        .map(|gpsd| crate::gnss_velocity::follow_velocity(gpsd, velocity_stop));
    crate::device_loop::run(link, events, &ctx.shutdown, &mut driver).await
}

struct Driver<'a> {
    session: &'a mut Session,
    ctx: &'a Context,
    /// gpsd's velocity fixes, when the session wants them.
    velocity: Option<tokio::sync::watch::Receiver<Option<VelocityFix>>>,
}

impl DeviceHandler for Driver<'_> {
    type Done = ();
    type Error = LinkError;
    type Side = Result<Option<VelocityFix>, tokio::sync::watch::error::RecvError>;

    async fn side(&mut self) -> Self::Side {
        match self.velocity.as_mut() {
            Some(rx) => rx.changed().await.map(|()| *rx.borrow_and_update()),
            None => std::future::pending().await,
        }
    }

    async fn on_event(
        &mut self,
        link: &mut DeviceLink,
        event: DeviceEvent,
    ) -> Result<Flow<()>, LinkError> {
        self.session.handle_position(self.ctx.here_declination());
        match event {
            DeviceEvent::Sample(s, arrived) => {
                // `output.attitude_estimator` and `installation.antenna_m` change in place at a reload.
                self.session.handle_reload(Reload {
                    attitude_estimator: self.ctx.outputs.borrow().attitude_estimator(),
                    antenna_m: *self.ctx.antenna.borrow(),
                });
                self.session.handle_sample(
                    s,
                    arrived.into_std(),
                    super::arrival_wall_time(arrived),
                );
            }
            DeviceEvent::Heading(h, arrived) => {
                self.session
                    .handle_heading(&h, arrived.into_std(), SystemTime::now());
            }
            DeviceEvent::Status(s) => tracing::debug!(?s, "module status"),
            DeviceEvent::Closed(_) => {}
        }
        self.pump(link, None).await?;
        Ok(Flow::Go)
    }

    async fn on_side(
        &mut self,
        link: &mut DeviceLink,
        side: Self::Side,
    ) -> Result<Flow<()>, LinkError> {
        match side {
            Ok(Some(fix)) => {
                self.session.handle_position(self.ctx.here_declination());
                self.session.handle_fix(&fix);
                self.pump(link, None).await?;
            }
            Ok(None) => {}
            // gpsd's follower ended (the service stops): no more fixes.
            Err(_) => self.velocity = None,
        }
        Ok(Flow::Go)
    }

    async fn cancelled(&mut self, link: &mut DeviceLink) -> Result<(), LinkError> {
        self.session.handle_shutdown();
        self.pump(link, None).await
    }
}

impl Driver<'_> {
    /// Does what the session commands (a write's result goes back to it at once) and says what it says,
    /// until it has nothing more. `events`, when the stream starts: what queued before it is discarded.
    async fn pump(
        &mut self,
        link: &mut DeviceLink,
        mut events: Option<&mut EventReceiver>,
    ) -> Result<(), LinkError> {
        loop {
            if let Some(c) = self.session.poll_command() {
                match c {
                    Command::StartStream { streams, rate_hz } => {
                        link.start_stream(streams, rate_hz).await?;
                        if let Some(ev) = events.as_mut() {
                            discard_stale(ev);
                        }
                    }
                    Command::StopStream => {
                        let _ = link.stop_stream().await;
                    }
                    Command::Write { file, reason } => {
                        let result = self.write_verified(link, &file).await;
                        self.session.handle_write_result(&file, &reason, result);
                    }
                }
                continue;
            }
            match self.session.poll_event() {
                Some(e) => self.say(e),
                None => return Ok(()),
            }
        }
    }

    /// An automatic change (a recalibration, a learnt heading offset) written back with the verified
    /// procedure of `--calibrate` and recorded in the state directory.
    async fn write_verified(&self, link: &mut DeviceLink, file: &CalibrationFile) -> WriteResult {
        // A schema-2 module takes the temperature coefficients too (docs/protocol.md 5.6); a schema-1 module
        // the calibration at its reference temperature, and the host applies the model.
        let image = match file.device_image_v2() {
            Ok(i) => i,
            Err(e) => {
                tracing::warn!(error = %e, "automatic change cannot become a device image; nothing written");
                return WriteResult::NotInForce;
            }
        };
        match write_image_v2(link, &image).await {
            Ok(w) => {
                tracing::debug!(id = %file.id, stored_crc = w.stored_crc, "automatic change written and verified");
                if let Err(e) = self.ctx.state.save(file) {
                    tracing::warn!(error = %e, "could not save the calibration in the state directory");
                }
                WriteResult::Verified
            }
            Err(e) => {
                let module = TransportSpec::from(self.ctx.settings.device.transport.clone());
                tracing::error!(error = %e.on_module(&module), "automatic change write failed");
                WriteResult::NotInForce
            }
        }
    }

    /// What the session says, to the outputs and the status board.
    fn say(&self, e: Event) {
        let board = &self.ctx.board;
        match e {
            Event::Connected {
                module,
                calibration,
            } => {
                tracing::info!(model = %module.model, serial = %module.serial, firmware = %module.firmware, calibration = calibration.as_ref().and_then(|c| c.id.as_deref()).unwrap_or("none"), "streaming");
                board.update(|s| {
                    s.link = LinkState::Connected;
                    s.link_error = None;
                    s.module = Some(module);
                    s.calibration = calibration;
                });
            }
            Event::Publish(r) => self.publish(&r),
            Event::Health { state, reason } => {
                board.update(|s| {
                    if let Some(c) = s.calibration.as_mut() {
                        c.health = state.as_str();
                        c.health_reason = reason;
                    }
                });
            }
            Event::Residuals {
                field_pct,
                dip_deviation_deg,
            } => {
                board.update(|s| {
                    if let Some(b) = s.calibration.as_mut() {
                        b.field_residual_pct = Some(field_pct);
                        b.dip_deviation_deg = Some(dip_deviation_deg);
                    }
                });
            }
            Event::Antenna(a) => say_antenna(board, a),
            Event::CourseMismatch(c) => say_course_mismatch(board, c),
            Event::CalibrationChanged(change) => {
                board.update(|s| {
                    if let Some(b) = s.calibration.as_mut() {
                        let CalibrationChange {
                            id,
                            applied_by,
                            predicted_heading_error_deg,
                            temperature_applied_by,
                            temperature_model,
                            installation,
                        } = change;
                        b.id = id;
                        b.applied_by = applied_by;
                        b.predicted_heading_error_deg = predicted_heading_error_deg;
                        b.temperature_applied_by = temperature_applied_by;
                        b.temperature_model = temperature_model;
                        b.installation = installation;
                    }
                });
            }
        }
    }

    /// Publishes a heading (the session applied the declination); the board follows it: the heading, the
    /// temperature, whether a true heading can be served, a change of the calibration's health.
    fn publish(&self, r: &HeadingOutput) {
        let board = &self.ctx.board;
        self.ctx.outputs.borrow().publish(r);
        board.note_heading(HeadingState::of(r));
        board.note_temperature(r.temperature_extrapolated, r.temperature_c);
        if r.heading_deg.is_some() && r.true_heading_deg.is_none() {
            match self.ctx.gpsd_first_fix {
                // gpsd gives the position and has given no fix yet: wait for it (bounded) before warning.
                Some((gpsd, since))
                    if self
                        .ctx
                        .here
                        .as_ref()
                        .is_some_and(|rx| rx.borrow().is_none()) =>
                {
                    let waited = since.elapsed();
                    if waited >= GPSD_FIRST_FIX_WAIT {
                        board.note_true_heading(Some(
                            &crate::status_board::no_true_heading_from_gpsd(
                                &gpsd.to_string(),
                                waited.as_secs_f64(),
                            ),
                        ));
                    }
                }
                _ => board.note_true_heading(Some(crate::status_board::NO_TRUE_HEADING)),
            }
        } else {
            board.note_true_heading(None);
        }
        let health = r.health.as_str();
        if board.calibration_health().is_some_and(|h| h != health) {
            board.update(|s| {
                if let Some(c) = s.calibration.as_mut() {
                    c.health = health;
                }
            });
        }
    }
}

/// The estimator's antenna offset (not declared) in the log and on the board (`compassd status`); `None`:
/// nothing estimated any more. The log says the last one of a link as such (shutdown, unplugged).
pub(super) fn say_antenna(board: &StatusBoard, a: Option<compassd_core::session::AntennaEstimate>) {
    let Some(a) = a else {
        board.update(|s| s.antenna = None);
        return;
    };
    let shown = compassd_core::status::AntennaState::of(&a);
    tracing::info!(
        antenna_m = ?shown.antenna_m,
        antenna_sigma_m = ?shown.antenna_sigma_m,
        "GNSS antenna from the module{} (estimated, not declared): {}; declare it as installation.antenna_m \
         when it is known",
        if a.last { " at the link's end" } else { "" },
        shown.text()
    );
    board.update(|s| s.antenna = Some(shown));
}

/// The GNSS course against the heading in the log (once when it starts, once when it clears: the session
/// says nothing per sample) and on the board (`compassd status`).
pub(super) fn say_course_mismatch(
    board: &StatusBoard,
    c: compassd_core::session::course::CourseMismatch,
) {
    use compassd_core::session::course::CourseMismatch as C;
    use compassd_core::status::{CourseMismatchState, COURSE_MISMATCH_ADVICE};
    match c {
        C::Started { since_s } => {
            tracing::warn!(
                device_time_s = since_s,
                "{COURSE_MISMATCH_ADVICE} (from device time {since_s:.1} s)"
            );
            board.update(|s| s.course_mismatch = Some(CourseMismatchState::since(since_s)));
        }
        C::Cleared { t_s, lasted_s } => {
            tracing::info!(
                device_time_s = t_s,
                lasted_s,
                "the GNSS course agrees with the heading again (course_mismatch cleared at device time {t_s:.1} s, \
                 after {lasted_s:.0} s)"
            );
            board.update(|s| s.course_mismatch = None);
        }
        C::Stopped => {
            board.update(|s| s.course_mismatch = None);
        }
    }
}

/// What queued up before the stream was (re)started — a backlog the port buffered while nobody read it,
/// headings that arrived while the committed image was being read — is stale: serve only fresh data.
fn discard_stale(events: &mut EventReceiver) {
    let mut stale = 0usize;
    while events.try_recv().is_some() {
        stale += 1;
    }
    tracing::debug!(stale, "discarded events queued before the stream start");
}
