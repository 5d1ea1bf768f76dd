//! `compassd --calibrate --vehicle`: the installation layer (the vehicle's own hard and soft iron) estimated live
//! while the vehicle drives and stops at many headings, on top of the module calibration given in a file. It
//! says which headings are still missing, stops when the predicted residual deviation reaches the target,
//! checks the gates, and writes the combined correction back with the verified procedure of
//! [`compassd_host::writeback`].

use std::io::IsTerminal;
use std::path::PathBuf;

use compassd_config::CalibrationPolicy;
use compassd_core::attitude_setup::attitude_settings;
use compassd_model::attitude::{AttitudeEstimator, AttitudeSample};
use compassd_model::install::{DeviationCard, Installation, LocalFieldRef};
use compassd_model::mount::Mount;
use compassd_model::pose::{DetectorSettings, PoseDetector, PoseEvent};
use compassd_protocol::{DeviceInfo, StreamSet};
use thiserror::Error;
use tokio_util::sync::CancellationToken;

use crate::device_loop::Flow;
use crate::live::{fit_to_terminal, terminal_columns};
use compassd_core::calfile::{CalibrationFile, ImageError};
use compassd_core::calsetup::{installation_settings, write_atomic, SetupError};
use compassd_core::stream::{detector_sample, RawRecorder, SampleInput};
use compassd_core::swing::DriveState;
use compassd_host::link::{DeviceEvent, DeviceLink, EventReceiver, LinkError};
use compassd_host::writeback::{write_image_v2, Verified, WriteError};
use compassd_model::install_pipeline::{InstallationGateFailure, MountMismatch};

/// Settings of a live vehicle calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct VehicleOptions {
    /// The module's own calibration (its installation layer, if any, is replaced).
    pub module: CalibrationFile,
    /// The local field and dip.
    pub reference: LocalFieldRef,
    /// Do everything but the write to the module.
    pub dry_run: bool,
    /// Where the calibration with both layers, the deviation card and the drive's recording go.
    pub output_dir: PathBuf,
    /// The stop rule and the gates (`[calibration]`): the target is the predicted residual deviation.
    pub calibration: CalibrationPolicy,
    /// Sample rate to ask for, Hz.
    pub rate_hz: u16,
    /// Name of the device, for messages.
    pub source: String,
    /// How the module sits in the vehicle (module axes → vehicle axes).
    pub mount: Mount,
    /// The GNSS that measures the heading offset A from the course; `None`: A is left unknown (0).
    pub gnss: Option<VehicleGnss>,
}

/// Where `--calibrate --vehicle` takes the GNSS course from (either or both).
#[derive(Debug, Clone, PartialEq)]
pub struct VehicleGnss {
    /// gpsd (`--gpsd`), read during the drive as `compassd run` reads it.
    pub gpsd: Option<std::net::SocketAddr>,
    /// A GNSS recording on the drive's clock (`--gnss`, the CSV `swing --gnss` reads).
    pub file: Option<PathBuf>,
    /// The declination at the drive, degrees east (course is true, the compass magnetic).
    pub declination_deg: f64,
}

/// Why a live vehicle calibration ended without a new installation layer in the module.
#[derive(Debug, Error)]
pub enum VehicleError {
    /// The link failed.
    #[error(transparent)]
    Link(#[from] LinkError),
    /// Not enough of a drive before the timeout.
    #[error("no installation layer after {elapsed_s:.0} s of driving ({stops} stops): {missing}")]
    Timeout {
        /// Device time spent, seconds.
        elapsed_s: f64,
        /// Stops found.
        stops: usize,
        /// What was still missing.
        missing: String,
    },
    /// The estimate failed its quality gates; nothing was written.
    #[error(
        "the installation layer does not pass the quality gates, nothing was written to the module: {}",
        .0.iter().map(ToString::to_string).collect::<Vec<_>>().join("; ")
    )]
    GatesFailed(Vec<InstallationGateFailure>),
    /// The combined calibration cannot become a device image.
    #[error(transparent)]
    Image(#[from] ImageError),
    /// The write did not put the calibration in force; the error says what the module holds.
    #[error(
        "the installation layer was computed and saved in {saved}, but the module did not take it"
    )]
    Write {
        /// Where the result was saved.
        saved: PathBuf,
        /// What the module holds.
        #[source]
        error: WriteError,
    },
    /// A file could not be written.
    #[error(transparent)]
    Setup(#[from] SetupError),
    /// The results could not be serialized (a bug).
    #[error("cannot serialize the {what}: {why}")]
    Serialize {
        /// What.
        what: &'static str,
        /// Why.
        why: String,
    },
    /// The stops do not fit the declared mount; nothing was written.
    #[error("{0}; nothing was written to the module")]
    Mount(#[source] MountMismatch),
    /// The drive's turns put the module turned about the vertical from the declared mount (which the stops'
    /// down cannot tell); nothing was written.
    #[error(
        "{source}; the drive is kept in {drive}: `compassd swing --input {drive} --calibration MODULE --mount \
         {fits}` swings it again without driving (with --force, as declared)",
        fits = .source.fits
    )]
    MountYaw {
        /// The drive's recording.
        drive: PathBuf,
        /// What the drive says of the mount.
        source: compassd_core::swing::mount_yaw::MountYawMismatch,
    },
    /// Stopped by the user or a signal.
    #[error("vehicle calibration cancelled; nothing was written to the module")]
    Cancelled,
    /// The GNSS course gave no heading offset; nothing was written.
    #[error(
        "nothing was written to the module; the drive is kept in {drive}: `compassd swing --input {drive} \
         --gnss FILE` measures A from a recording of it, or drop the GNSS to leave A unknown"
    )]
    Course {
        /// The drive's recording.
        drive: PathBuf,
        /// Why.
        #[source]
        source: compassd_core::swing::SwingError,
    },
}

/// What a live vehicle calibration produced.
#[derive(Debug)]
pub struct VehicleOutcome {
    /// Both layers (also saved in the output directory).
    pub file: CalibrationFile,
    /// The installation layer.
    pub installation: Installation,
    /// Its deviation card.
    pub card: DeviationCard,
    /// The write, read back; `None` for a dry run.
    pub write: Option<Verified>,
    /// Device time spent driving, seconds.
    pub elapsed_s: f64,
    /// The module.
    pub device: DeviceInfo,
    /// Notes for the user besides the card (a drive that cannot tell the mount's yaw).
    pub notes: Vec<String>,
}

/// Runs a live vehicle calibration on an open link.
pub async fn calibrate_vehicle_live(
    link: &mut DeviceLink,
    events: &mut EventReceiver,
    opts: &VehicleOptions,
    shutdown: &CancellationToken,
) -> Result<VehicleOutcome, VehicleError> {
    let device = link.device_info_compatible().await?;
    tracing::info!(
        model = device.model_str().unwrap_or("?"),
        serial = device.serial,
        module_calibration = %opts.module.id,
        "module found; drive and stop at many headings on level ground"
    );
    std::fs::create_dir_all(&opts.output_dir).map_err(io(&opts.output_dir))?;
    let raw_path = opts.output_dir.join("drive.csv");
    let recorder = RawRecorder::create(&raw_path).map_err(io(&raw_path))?;
    link.start_stream(StreamSet::SAMPLE, opts.rate_hz).await?;

    if opts.module.installation.is_some() {
        tracing::info!("the module file's installation layer is replaced by this drive's");
    }
    let gpsd_stop = shutdown.child_token();
    let _gpsd_guard = gpsd_stop.clone().drop_guard();
    let mut run = VehicleRun::new(opts, recorder, raw_path, gpsd_stop);
    let state = crate::device_loop::run(link, events, shutdown, &mut run).await?;
    run.finish_line();
    let _ = link.stop_stream().await;
    run.recorder.flush().map_err(io(&run.raw_path))?;
    let elapsed_s = run.streamed_s();
    // The loop ends only with an estimate that meets the target.
    let Some(judged) = state.estimate else {
        return Err(VehicleError::Timeout {
            elapsed_s,
            stops: state.stops,
            missing: state.instruction(),
        });
    };
    let (installation, card) = (judged.installation.clone(), judged.card.clone());
    // The check offline `swing` makes: the stops' down cannot tell a module turned about the vertical, the
    // drive's turns can (a drive of stops alone cannot: it says so).
    let mut notes = Vec::new();
    let section =
        compassd_core::calfile::InstallationSection::from_estimate(&installation, &card, "swing");
    match compassd_core::swing::check_drive_mount_yaw(
        &opts.module,
        &section,
        &run.drive,
        &opts.mount,
    ) {
        Ok(None) => {}
        Ok(Some(note)) => notes.push(note),
        Err(source) => {
            return Err(VehicleError::MountYaw {
                drive: run.raw_path.clone(),
                source,
            })
        }
    }
    let course = run.gnss.as_ref().map(|g| Course {
        drive: &run.drive,
        fixes: &g.live.fixes,
        raw_path: &run.raw_path,
    });
    let (file, out_path) = save_installation(opts, &installation, &card, course)?;
    if !judged.passes() {
        return Err(VehicleError::GatesFailed(judged.failed_gates));
    }
    let mut outcome = VehicleOutcome {
        file,
        installation,
        card,
        write: None,
        elapsed_s,
        device,
        notes,
    };
    if !opts.dry_run {
        // The module layer's temperature coefficients go with it to a schema-2 module (docs/protocol.md 5.6),
        // as `--calibrate` and the service write them: a v1 image would leave factory temperature slots.
        let image = outcome.file.device_image_v2()?;
        match write_image_v2(link, &image).await {
            Ok(w) => outcome.write = Some(w),
            Err(e) => {
                return Err(VehicleError::Write {
                    saved: out_path,
                    error: e.on_port(&opts.source),
                })
            }
        }
    }
    Ok(outcome)
}

/// A file that cannot be written, as the vehicle calibration says it.
fn io(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> VehicleError {
    let path = path.to_owned();
    move |source| {
        VehicleError::Setup(SetupError::File {
            path,
            action: "cannot write",
            source,
        })
    }
}

/// The drive with its GNSS, for the heading offset A from the course.
struct Course<'a> {
    drive: &'a [compassd_model::pose::Sample],
    /// gpsd's fixes on the drive's clock (none without `--gpsd`).
    fixes: &'a [compassd_model::gnss::GnssFix],
    raw_path: &'a std::path::Path,
}

/// Both layers in `installed.toml` and the deviation card in `deviation.json` (with GNSS, A measured from
/// the course as `swing --gnss` does); the file and its path.
// The command's own error (as `calibrate_vehicle_live` returns it), not boxed here alone.
#[allow(clippy::result_large_err)]
fn save_installation(
    opts: &VehicleOptions,
    installation: &Installation,
    card: &DeviationCard,
    course: Option<Course<'_>>,
) -> Result<(CalibrationFile, PathBuf), VehicleError> {
    let mut section =
        compassd_core::calfile::InstallationSection::from_estimate(installation, card, "swing");
    section.mount = Some(opts.mount.to_string());
    if let (Some(g), Some(c)) = (&opts.gnss, course) {
        let note = compassd_core::swing::course_offset_for_drive(
            &opts.module,
            &mut section,
            c.drive,
            c.fixes,
            g.file.as_deref(),
            g.declination_deg,
        )
        .map_err(|source| VehicleError::Course {
            drive: c.raw_path.to_owned(),
            source,
        })?;
        eprintln!("{note}");
    }
    let file = opts.module.clone().with_installation(section.clone());
    let section = file.installation.clone().unwrap_or(section);
    let out_path = opts.output_dir.join("installed.toml");
    let text = file.to_toml().map_err(|e| VehicleError::Serialize {
        what: "calibration file",
        why: e.to_string(),
    })?;
    write_atomic(&out_path, text.as_bytes())?;
    let json = section.card_json(&file.id, card);
    let json = serde_json::to_string_pretty(&json).map_err(|e| VehicleError::Serialize {
        what: "deviation card",
        why: e.to_string(),
    })?;
    write_atomic(&opts.output_dir.join("deviation.json"), json.as_bytes())?;
    Ok((file, out_path))
}

/// A drive's samples until the stops give an installation that meets the target: recorded, the stops
/// found and fitted, the heading and the missing headings shown.
struct VehicleRun<'a> {
    opts: &'a VehicleOptions,
    corrector: compassd_model::corrector::Corrector,
    detector: PoseDetector,
    settings: compassd_model::install_pipeline::InstallationSettings,
    target_deg: f64,
    terminal: bool,
    /// The service's input path: a spike (a corruption the CRC let through) dropped, then the device clock;
    /// each sample keeps its wall-clock arrival (gpsd's fixes are put on the device clock with it).
    input: SampleInput<std::time::SystemTime>,
    received: u64,
    /// Every magnetometer reading, for the headings the stops miss.
    samples: Vec<(f64, nalgebra::Vector3<f64>)>,
    /// The live display's heading: the attitude estimator (unaided: no GNSS here), on the module layer and,
    /// once the stops allow one, the drive's installation estimate, the frame the missing headings are
    /// named in.
    estimator: Option<AttitudeEstimator>,
    layer: Option<Installation>,
    heading_text: String,
    last_line: Option<String>,
    shown_t: f64,
    recorder: RawRecorder,
    raw_path: PathBuf,
    /// With GNSS: gpsd's fixes on the drive's clock, for the course's headings.
    gnss: Option<DriveGnss>,
    /// The whole drive (module frame, device clock): the mount's yaw from its turns, the course's headings.
    drive: Vec<compassd_model::pose::Sample>,
    /// gpsd's velocity (`--gpsd`), until its follower ends.
    velocity: Option<tokio::sync::watch::Receiver<Option<compassd_core::gpsd_json::VelocityFix>>>,
}

/// The GNSS kept for the heading offset from the course.
#[derive(Default)]
struct DriveGnss {
    live: compassd_core::swing::LiveGnss,
}

impl<'a> VehicleRun<'a> {
    fn new(
        opts: &'a VehicleOptions,
        recorder: RawRecorder,
        raw_path: PathBuf,
        gpsd_stop: CancellationToken,
    ) -> Self {
        let settings = installation_settings(&opts.calibration).with_module_field_sigma_ut(
            compassd_core::calsetup::module_field_sigma_ut(&opts.module, opts.reference.field_ut),
        );
        Self {
            opts,
            corrector: opts.mount.mounted_corrector(&opts.module.bench_corrector()),
            // A stop repeats another only when its heading is within 2°: a vehicle gives few attitudes.
            detector: PoseDetector::new(DetectorSettings {
                min_separation_deg: 2.0,
                ..DetectorSettings::default()
            }),
            target_deg: settings.stop.target_heading_error_deg,
            settings,
            terminal: std::io::stderr().is_terminal(),
            input: SampleInput::default(),
            received: 0,
            samples: Vec::new(),
            estimator: AttitudeEstimator::new(attitude_settings(&opts.module, None)).ok(),
            layer: None,
            heading_text: String::new(),
            last_line: None,
            shown_t: f64::NEG_INFINITY,
            recorder,
            raw_path,
            gnss: opts.gnss.as_ref().map(|_| DriveGnss::default()),
            drive: Vec::new(),
            velocity: opts
                .gnss
                .as_ref()
                .and_then(|g| g.gpsd)
                .map(|addr| crate::gnss_velocity::follow_velocity(addr, gpsd_stop)),
        }
    }

    /// Counted in samples received, as in `--calibrate`: a buffered backlog must not use up the timeout.
    fn streamed_s(&self) -> f64 {
        self.received as f64 / f64::from(self.opts.rate_hz.max(1))
    }

    fn finish_line(&self) {
        if self.terminal {
            eprintln!();
        }
    }

    fn state(&self) -> DriveState {
        DriveState::after_stop(
            &self.corrector,
            self.detector.poses(),
            &self.samples,
            self.opts.reference,
            &self.settings,
        )
    }

    /// The live heading, from the estimator on the module layer (and the drive's installation once known).
    fn show_heading(&mut self, t_s: f64, sample: &compassd_model::pose::Sample) {
        if let Some(e) = self.estimator.as_mut() {
            let field = self.corrector.mag(&sample.mag);
            let field = self
                .layer
                .as_ref()
                .and_then(|i| i.correct(&field))
                .unwrap_or(field);
            let input = AttitudeSample {
                t_s,
                accel_mps2: self.corrector.accel(&sample.accel),
                field,
            };
            if let Ok(est) = e.push_sample(input) {
                self.heading_text = format!(
                    " | heading {:.1}° ± {:.1}° ({})",
                    est.heading_deg,
                    est.heading_sigma_deg,
                    if self.layer.is_some() {
                        "with this drive's installation"
                    } else {
                        "module layer"
                    }
                );
            }
        }
        // While driving, the heading once a second after the last stop's line.
        if self.terminal && t_s - self.shown_t >= 1.0 {
            if let Some(l) = self.last_line.as_ref() {
                self.shown_t = t_s;
                let width = terminal_columns().unwrap_or(80);
                eprint!(
                    "\r\x1b[K{}",
                    fit_to_terminal(
                        &format!("{l}{}", self.heading_text),
                        width.saturating_sub(1)
                    )
                );
            }
        }
    }

    /// A stop was accepted at `t_s`: the mount checked, the installation fitted, the progress shown; the
    /// state when it meets the target.
    // The command's own error (as `calibrate_vehicle_live` returns it), not boxed here alone.
    #[allow(clippy::result_large_err)]
    fn after_stop(&mut self, t_s: f64) -> Result<Option<DriveState>, VehicleError> {
        // Three stops on roads are level on average: a down far from the vehicle's is a wrong mount.
        if self.detector.poses().len() >= 3 {
            let seen =
                compassd_model::install::vehicle_poses(&self.corrector, self.detector.poses());
            if let Err(e) = compassd_model::install_pipeline::check_down(&seen, &self.opts.mount) {
                return Err(VehicleError::Mount(e));
            }
        }
        let state = self.state();
        // A smaller tilt once the stops fit one installation (swing's order: coverage and χ² first).
        if let Some(o) = state.estimate.as_ref().filter(|o| o.consistent()) {
            let seen =
                compassd_model::install::vehicle_poses(&self.corrector, self.detector.poses());
            let kept: Vec<_> = seen
                .iter()
                .enumerate()
                .filter(|(i, _)| !o.rejected.contains(i))
                .map(|(_, p)| *p)
                .collect();
            if let Err(e) = compassd_model::install_pipeline::check_tilt(
                &kept,
                &o.installation,
                &self.opts.mount,
            ) {
                return Err(VehicleError::Mount(e));
            }
        }
        if let Some(o) = state.estimate.as_ref() {
            self.layer = Some(o.installation.clone());
        }
        let target_deg = self.target_deg;
        self.last_line = Some(state.line(target_deg));
        self.shown_t = t_s;
        let line = format!("{}{}", state.line(target_deg), self.heading_text);
        if self.terminal {
            let width = terminal_columns().unwrap_or(80);
            eprint!(
                "\r\x1b[K{}",
                fit_to_terminal(&line, width.saturating_sub(1))
            );
        } else {
            tracing::info!(
                stops = state.stops,
                driving_readings = state.driving,
                // Two decimals and a unit, as the terminal line and `--calibrate`'s progress show it (the raw
                // f64 printed 0.06112819557399266), "—" before the stops allow an estimate.
                predicted_residual_deviation = %state
                    .predicted_deg
                    .map_or("—".to_owned(), |d| format!("{d:.2}°")),
                target_deg,
                next = %state.instruction(),
                heading = %self.heading_text.trim_start_matches(" | heading "),
                "vehicle calibration progress"
            );
        }
        let done = state.missing.is_empty()
            && state
                .estimate
                .as_ref()
                .is_some_and(|o| o.short_of_target.is_none());
        Ok(done.then_some(state))
    }

    /// The timeout passed: what is still missing.
    fn timed_out(&self, elapsed_s: f64) -> VehicleError {
        let state = self.state();
        let target_deg = self.target_deg;
        let missing = if state.missing.is_empty() {
            format!(
                "every heading was covered, but the predicted residual deviation is {} (target {target_deg:.2}°): \
                 stop at more headings",
                state
                    .predicted_deg
                    .map_or("not known yet".to_owned(), |p| format!("{p:.2}°"))
            )
        } else {
            state.instruction()
        };
        VehicleError::Timeout {
            elapsed_s,
            stops: state.stops,
            missing,
        }
    }

    /// Ends the run with an error: the line finished, the stream stopped, the recording flushed.
    async fn abort(&mut self, link: &mut DeviceLink, e: VehicleError) -> VehicleError {
        self.finish_line();
        let _ = link.stop_stream().await;
        let _ = self.recorder.flush();
        e
    }
}

impl crate::device_loop::DeviceHandler for VehicleRun<'_> {
    type Done = DriveState;
    type Error = VehicleError;
    type Side =
        Result<Option<compassd_core::gpsd_json::VelocityFix>, tokio::sync::watch::error::RecvError>;

    async fn side(&mut self) -> Self::Side {
        match self.velocity.as_mut() {
            Some(rx) => rx.changed().await.map(|()| *rx.borrow_and_update()),
            None => std::future::pending().await,
        }
    }

    async fn on_side(
        &mut self,
        _link: &mut DeviceLink,
        side: Self::Side,
    ) -> Result<Flow<DriveState>, VehicleError> {
        match (side, self.gnss.as_mut()) {
            (Ok(Some(fix)), Some(g)) => g.live.fix(&fix),
            (Ok(_), _) => {}
            // gpsd's follower ended: no more fixes.
            (Err(_), _) => self.velocity = None,
        }
        Ok(Flow::Go)
    }

    async fn on_event(
        &mut self,
        link: &mut DeviceLink,
        event: DeviceEvent,
    ) -> Result<Flow<DriveState>, VehicleError> {
        let DeviceEvent::Sample(s, _) = event else {
            return Ok(Flow::Go);
        };
        let Some((t_s, sample, arrived)) = self.input.push(s, std::time::SystemTime::now()) else {
            return Ok(Flow::Go);
        };
        self.received += 1;
        let streamed_s = self.streamed_s();
        self.recorder
            .write(t_s, &sample)
            .map_err(io(&self.raw_path))?;
        let sample = detector_sample(&sample, t_s);
        self.samples.push((sample.t_s, sample.mag));
        if let Some(g) = self.gnss.as_mut() {
            g.live.sample(t_s, arrived);
        }
        self.drive.push(sample);
        self.show_heading(t_s, &sample);
        if let Some(PoseEvent::Accepted(_)) = self.detector.push(sample) {
            match self.after_stop(t_s) {
                Ok(Some(state)) => return Ok(Flow::Done(state)),
                Ok(None) => {}
                Err(e) => return Err(self.abort(link, e).await),
            }
        }
        if streamed_s > self.opts.calibration.timeout.as_secs_f64() {
            let e = self.timed_out(streamed_s);
            return Err(self.abort(link, e).await);
        }
        Ok(Flow::Go)
    }

    async fn cancelled(&mut self, link: &mut DeviceLink) -> Result<DriveState, VehicleError> {
        let _ = link.stop_stream().await;
        self.finish_line();
        Err(VehicleError::Cancelled)
    }

    fn closed(&mut self, why: compassd_host::link::CloseCause) -> VehicleError {
        self.finish_line();
        LinkError::Closed(why).into()
    }
}
