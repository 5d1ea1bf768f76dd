//! One-shot live calibration: stream from the module through the one calibration pipeline
//! ([`compassd_model::pipeline::Calibrator`]), stop when its stop rule is met, check its gates, save
//! everything, and write the calibration back with the verified procedure of [`compassd_host::writeback`].

use std::io::IsTerminal;
use std::path::PathBuf;

use compassd_config::CalibrationPolicy;
use compassd_model::calibrate::{Calibration, CalibrationError};
use compassd_model::pipeline::{Calibrator, FieldPrior, GateFailure, Missing, Progress};
use compassd_model::pose::PoseEvent;
use compassd_protocol::{DeviceInfo, StreamSet};
use thiserror::Error;
use tokio::time::Instant;
use tokio_util::sync::CancellationToken;

use crate::device_loop::Flow;
use compassd_core::calfile::{CalibrationFile, FailedGate, ImageError};
use compassd_core::calsetup::{
    pipeline_settings, references, write_atomic, FieldSource, SetupError,
};
use compassd_core::stream::{detector_sample, RawRecorder, SampleInput};
use compassd_host::link::{DeviceEvent, DeviceLink, EventReceiver, LinkError};
use compassd_host::writeback::{write_image_v2, Verified, WriteError};
use compassd_model::calibrate::FieldReference;

/// Settings of a live calibration.
#[derive(Debug, Clone, PartialEq)]
pub struct LiveOptions {
    /// The local field.
    pub field: FieldSource,
    /// Do everything but the write to the module.
    pub dry_run: bool,
    /// Where the calibration file, the quality report and the raw recording go.
    pub output_dir: PathBuf,
    /// The stop rule and the gates (`[calibration]`): those of every calibration.
    pub calibration: CalibrationPolicy,
    /// Give up after this much device time, seconds.
    pub timeout_s: f64,
    /// Sample rate to ask for, Hz.
    pub rate_hz: u16,
    /// Name of the device for the file's conditions.
    pub source: String,
}

/// Why a live calibration ended without a calibration in the module.
#[derive(Debug, Error)]
pub enum LiveError {
    /// The link failed.
    #[error(transparent)]
    Link(#[from] LinkError),
    /// The link closed while the poses were collected (an unplug, a module that reset its USB): nothing was
    /// written to the module; the recording so far is kept. Its class is the link's (69).
    #[error(
        "the module went away after {poses} poses{}; nothing was written to it, the recording so far is in {}: \
         plug it back in and run `compassd --calibrate` again",
        .waited_s.map_or(String::new(), |w| format!(" and did not come back within {w:.0} s")),
        raw.display()
    )]
    LinkLost {
        /// Why the link closed.
        #[source]
        source: LinkError,
        /// Poses collected.
        poses: usize,
        /// The raw recording written so far.
        raw: PathBuf,
        /// How long the re-plug was waited for, s (`None`: it was not).
        waited_s: Option<f64>,
    },
    /// Another module came back on the port after an unplug: its poses are not this module's.
    #[error(
        "another module (serial {now}) came back on the port after the unplug, not the one being calibrated \
         (serial {was}); nothing was written to either, the recording so far is in {}: run `compassd --calibrate` \
         again with the module to calibrate",
        raw.display()
    )]
    OtherModule {
        /// The serial being calibrated.
        was: u32,
        /// The serial that came back.
        now: u32,
        /// The raw recording written so far.
        raw: PathBuf,
    },
    /// The module speaks another protocol or schema.
    #[error("the module is not compatible: {0}")]
    Incompatible(String),
    /// Not enough data before the timeout.
    #[error("no calibration after {elapsed_s:.0} s of data ({poses} poses): {missing}")]
    Timeout {
        /// Device time spent, seconds.
        elapsed_s: f64,
        /// Poses collected.
        poses: usize,
        /// What was still missing.
        missing: String,
    },
    /// The calibration was refused.
    #[error(transparent)]
    Calibration(#[from] CalibrationError),
    /// The calibration does not pass the quality gates; nothing was written.
    #[error(
        "the calibration does not pass the quality gates, nothing was written to the module: {}",
        .0.iter().map(ToString::to_string).collect::<Vec<_>>().join("; ")
    )]
    GatesFailed(Vec<GateFailure>),
    /// The calibration has no inverse (never for one the pipeline returns).
    #[error("the calibration is singular; nothing was written to the module")]
    Singular,
    /// The calibration cannot become a device image (relative field, out of the module's range).
    #[error(transparent)]
    Image(#[from] ImageError),
    /// The write to the module did not put the calibration in force; the error says what the module holds,
    /// and carries everything else the calibration produced (to print its quality report anyway).
    #[error(transparent)]
    Write(Box<WriteFailed>),
    /// The references could not be resolved (a location, a date or a field out of range).
    #[error(transparent)]
    Setup(#[from] SetupError),
    /// A file in the output directory could not be written.
    #[error("{}: cannot write", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// The results could not be serialized (a bug: the file's types always serialize).
    #[error("cannot serialize the {what}")]
    Serialize {
        /// The calibration file or the quality report.
        what: &'static str,
        /// Why.
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// Stopped by the user or a signal.
    #[error("calibration cancelled; nothing was written to the module")]
    Cancelled,
}

/// A calibration whose write-back failed: the verdict and the calibration (`outcome.write` is `None`).
// The verdict is the source, not repeated in the message: `{:#}` prints each cause once.
#[derive(Debug, Error)]
#[error("the calibration was computed and saved, but the module did not take it")]
pub struct WriteFailed {
    /// What the module holds.
    #[source]
    pub error: WriteError,
    /// The calibration, its file and the data behind it.
    pub outcome: LiveOutcome,
}

/// What a live calibration produced.
#[derive(Debug)]
pub struct LiveOutcome {
    /// The calibration file (also saved in the output directory).
    pub file: CalibrationFile,
    /// The calibration.
    pub calibration: Calibration,
    /// Whether the run stopped because the stop rule was met.
    pub stop_rule_met: bool,
    /// Static poses found and kept by the detector, and intervals skipped (repeats, motion).
    pub detector: compassd_model::pose::DetectorStats,
    /// The write, read back: the new calibration is in force (verified). `None` for a dry run; a write that
    /// failed is [`LiveError::Write`].
    pub write: Option<Verified>,
    /// Device time spent collecting, seconds.
    pub elapsed_s: f64,
    /// Samples received.
    pub samples: u64,
    /// Device info.
    pub device: DeviceInfo,
}

impl LiveOutcome {
    /// The final summary `--calibrate` prints: [`compassd_core::offline::summary`] of this calibration (the samples
    /// received as its rows), with the heading error the temperature model's uncertainty leaves at the ends of
    /// the calibrated range and of `operating_range_c` (°C).
    pub fn summary(&self, operating_range_c: [f64; 2]) -> String {
        let o = compassd_core::offline::CalibrateOutcome {
            file: self.file.clone(),
            calibration: self.calibration.clone(),
            failed_gates: Vec::new(),
            rows: self.samples,
            duration_s: self.elapsed_s,
            duplicates: self.detector.duplicates,
            moving: self.detector.moving,
        };
        compassd_core::offline::summary(&o, operating_range_c)
    }
}

struct ProgressLine {
    terminal: bool,
}

/// Columns of the terminal on standard error, when it is one.
pub(crate) fn terminal_columns() -> Option<usize> {
    let ws = rustix::termios::tcgetwinsize(std::io::stderr()).ok()?;
    (ws.ws_col > 0).then_some(usize::from(ws.ws_col))
}

/// `text` cut to `width` characters (not bytes), with an ellipsis when cut.
pub(crate) fn fit_to_terminal(text: &str, width: usize) -> String {
    if text.chars().count() <= width {
        return text.to_owned();
    }
    let mut s: String = text.chars().take(width.saturating_sub(1)).collect();
    s.push('…');
    s
}

impl ProgressLine {
    /// On a terminal, one line that fits its width, the instruction first; off a terminal, one log line per
    /// accepted pose.
    fn show(&self, p: &Progress, target_deg: f64) {
        let instruction = match &p.missing {
            None => "done: hold still".to_owned(),
            Some(Missing::Poses { next: Some(o), .. }) => o.instruction().to_owned(),
            Some(Missing::Poses { next: None, .. }) => {
                "a new orientation (any tilt, any heading)".to_owned()
            }
            Some(m) => m.to_string(),
        };
        let err = p
            .predicted_heading_error_deg
            .map_or("—".to_owned(), |e| format!("{e:.2}°"));
        let used = p.used.map_or(String::new(), |u| format!(" ({u} used)"));
        // The figures first: a narrow terminal cuts the instruction's end, not the numbers.
        let status = format!(
            "heading error {err} (target {target_deg:.2}°) | poses {}{used} | faces {}/6 | {instruction}",
            p.poses, p.faces
        );
        if self.terminal {
            let width = terminal_columns().unwrap_or(80);
            eprint!(
                "\r\x1b[K{}",
                fit_to_terminal(&status, width.saturating_sub(1))
            );
        } else if matches!(p.event, PoseEvent::Accepted(_)) {
            tracing::info!(
                poses = p.poses,
                used = p.used,
                predicted_heading_error = %err,
                target_deg,
                faces = p.faces,
                next = %instruction,
                "calibration progress"
            );
        }
    }

    /// A line of its own, the progress line (on a terminal) cleared first; the next update draws it again.
    fn note(&self, text: &str) {
        if self.terminal {
            eprint!("\r\x1b[K");
        }
        eprintln!("{text}");
    }

    fn done(&self) {
        if self.terminal {
            eprintln!();
        }
    }
}

fn io_err(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> LiveError + '_ {
    move |source| LiveError::Io {
        path: path.to_owned(),
        source,
    }
}

/// How a live calibration waits for a module that went away (an unplug, a USB reset): the port reopened
/// every [`REPLUG_POLL`] until `wait` has passed.
pub struct Replug<'a> {
    /// The longest wait, wall time.
    pub wait: std::time::Duration,
    /// Opens the port anew (the module's path may change: a simulator's pty does).
    pub reopen: &'a mut (dyn FnMut() -> anyhow::Result<(DeviceLink, EventReceiver)> + Send),
}

/// How often a port that went away is tried again.
pub const REPLUG_POLL: std::time::Duration = std::time::Duration::from_millis(250);

/// How long `compassd --calibrate` waits for a module that went away before it gives up.
pub const REPLUG_WAIT: std::time::Duration = std::time::Duration::from_secs(30);

/// Runs a live calibration on an open link; a module that goes away ends it ([`LiveError::LinkLost`]).
pub async fn calibrate_live(
    link: &mut DeviceLink,
    events: &mut EventReceiver,
    opts: &LiveOptions,
    shutdown: &CancellationToken,
) -> Result<LiveOutcome, LiveError> {
    calibrate_live_replug(link, events, opts, shutdown, None).await
}

/// [`calibrate_live`], waiting for a module that goes away to come back (`replug`): the poses so far are kept
/// and the stream resumes; only after `replug.wait` does it give up.
pub async fn calibrate_live_replug(
    link: &mut DeviceLink,
    events: &mut EventReceiver,
    opts: &LiveOptions,
    shutdown: &CancellationToken,
    mut replug: Option<Replug<'_>>,
) -> Result<LiveOutcome, LiveError> {
    let mut refs = references(&opts.field, &opts.source)?;
    let device = compatible_module(link).await?;
    tracing::info!(
        model = device.model_str().unwrap_or("?"),
        serial = device.serial,
        "module found"
    );
    std::fs::create_dir_all(&opts.output_dir).map_err(io_err(&opts.output_dir))?;
    let raw_path = opts.output_dir.join("raw.csv");
    let recorder = RawRecorder::create(&raw_path).map_err(io_err(&raw_path))?;
    link.start_stream(StreamSet::SAMPLE, opts.rate_hz).await?;

    let mut settings = pipeline_settings(&refs, &opts.calibration);
    if matches!(refs.settings.field, FieldReference::Relative) {
        settings.field = FieldPrior::NominalScale {
            counts_per_ut: f64::from(device.mag_counts_per_ut),
        };
    }
    let mut run = LiveRun {
        opts,
        target_deg: settings.stop.target_heading_error_deg,
        calibrator: Calibrator::new(settings),
        input: SampleInput::default(),
        progress: ProgressLine {
            terminal: std::io::stderr().is_terminal(),
        },
        recorder,
        raw_path,
        received: 0,
        restarts: RestartFollower::new(opts.rate_hz),
    };
    loop {
        match crate::device_loop::run(link, events, shutdown, &mut run).await {
            Ok(()) => break,
            Err(LiveError::LinkLost {
                source,
                poses,
                raw,
                waited_s: None,
            }) => {
                let Some(r) = replug.as_mut() else {
                    return Err(LiveError::LinkLost {
                        source,
                        poses,
                        raw,
                        waited_s: None,
                    });
                };
                link.close_in_place().await;
                let Some((l, e, back)) = wait_for_replug(r, shutdown, poses).await? else {
                    return Err(LiveError::LinkLost {
                        source,
                        poses,
                        raw,
                        waited_s: Some(r.wait.as_secs_f64()),
                    });
                };
                (*link, *events) = (l, e);
                if back.serial != device.serial {
                    return Err(LiveError::OtherModule {
                        was: device.serial,
                        now: back.serial,
                        raw,
                    });
                }
                link.start_stream(StreamSet::SAMPLE, opts.rate_hz).await?;
                // A module that rebooted starts its clock again: the recording's time goes on from its last row
                // (LiveRun::on_event).
                run.input = SampleInput::default();
                run.restarts.replugged();
                eprintln!("the module is back: resuming at {poses} poses");
            }
            Err(e) => return Err(e),
        }
    }
    run.progress.done();
    let _ = link.stop_stream().await;
    run.recorder.flush().map_err(io_err(&run.raw_path))?;
    let elapsed_s = run.streamed_s();
    let outcome = run.calibrator.finish()?;
    if let Some(field_ut) = outcome.field_estimated_ut {
        tracing::warn!(
            field_ut,
            "no local field given (--field-ut or --lat/--lon): estimated from the module's nominal scale; field magnitudes are only as good as that scale"
        );
        refs.conditions.field_ut = Some(field_ut);
        refs.conditions.field_source = "nominal_scale".into();
    }
    let calibration = outcome.calibration;
    let mut file =
        CalibrationFile::stamped(&calibration, refs.conditions).ok_or(LiveError::Singular)?;
    file.quality.failed_gates = outcome
        .failed_gates
        .iter()
        .map(FailedGate::from_gate)
        .collect();
    save_results(&file, opts)?;
    if !outcome.failed_gates.is_empty() {
        return Err(LiveError::GatesFailed(outcome.failed_gates));
    }
    let outcome = LiveOutcome {
        file,
        calibration,
        stop_rule_met: true,
        detector: outcome.detector,
        write: None,
        elapsed_s,
        samples: u64::from(run.received),
        device,
    };
    write_back(link, outcome, opts).await
}

/// Reopens the port every [`REPLUG_POLL`] until a compatible module answers on it (its DEVICE_INFO) or `r.wait`
/// has passed (`None`), saying so on standard error every 5 s; shutdown is [`LiveError::Cancelled`]. A port
/// that opens but does not answer yet (a device node back before the module) is tried again.
async fn wait_for_replug(
    r: &mut Replug<'_>,
    shutdown: &CancellationToken,
    poses: usize,
) -> Result<Option<(DeviceLink, EventReceiver, DeviceInfo)>, LiveError> {
    let start = std::time::Instant::now();
    eprintln!(
        "the module went away after {poses} poses: plug it back in; waiting up to {:.0} s for it (the poses \
         so far are kept)",
        r.wait.as_secs_f64()
    );
    let mut said_s = 0u64;
    loop {
        if let Ok((mut link, events)) = (r.reopen)() {
            match compatible_module(&mut link).await {
                Ok(info) => return Ok(Some((link, events, info))),
                // Not one this compassd can calibrate: the same refusal as at the start.
                Err(e @ LiveError::Incompatible(_)) => return Err(e),
                Err(_) => link.close().await,
            }
        }
        let waited = start.elapsed();
        if waited >= r.wait {
            return Ok(None);
        }
        if waited.as_secs() >= said_s + 5 {
            said_s = waited.as_secs();
            eprintln!(
                "still waiting for the module: {:.0} s of {:.0} s",
                waited.as_secs_f64(),
                r.wait.as_secs_f64()
            );
        }
        tokio::select! {
            () = shutdown.cancelled() => return Err(LiveError::Cancelled),
            () = tokio::time::sleep(REPLUG_POLL) => {}
        }
    }
}

/// The check every opener makes (docs/protocol.md 4.4), in the words of a calibration refused.
async fn compatible_module(link: &mut DeviceLink) -> Result<DeviceInfo, LiveError> {
    let upgrade = "upgrade compassd or the module's firmware";
    match link.device_info_compatible().await {
        Err(LinkError::ForeignVersion { version, .. }) => Err(LiveError::Incompatible(format!(
            "it answers in protocol {version}; this compassd speaks protocol {}.x: {upgrade}",
            compassd_protocol::Version::CURRENT.major()
        ))),
        Err(LinkError::Incompatible { info, why }) => Err(LiveError::Incompatible(format!(
            "{why} (it reports protocol {}, parameter schema {}, {} parameters): {upgrade}",
            info.protocol_version, info.param_schema_version, info.param_count
        ))),
        r => Ok(r?),
    }
}

/// `calibration.toml` and `quality.json` in the output directory: the file as JSON, with the heading error
/// the temperature model's uncertainty leaves over the operating range (information only).
fn save_results(file: &CalibrationFile, opts: &LiveOptions) -> Result<(), LiveError> {
    let cal_path = opts.output_dir.join("calibration.toml");
    let text = file.to_toml().map_err(|e| LiveError::Serialize {
        what: "calibration file",
        source: Box::new(e),
    })?;
    write_atomic(&cal_path, text.as_bytes())?;
    let json = compassd_core::offline::quality_json(file, opts.calibration.operating_range_c)
        .and_then(|v| serde_json::to_string_pretty(&v))
        .map_err(|e| LiveError::Serialize {
            what: "quality report",
            source: Box::new(e),
        })?;
    write_atomic(&opts.output_dir.join("quality.json"), json.as_bytes())?;
    Ok(())
}

/// The calibration written back (not on a dry run) with the verified procedure; a schema-2 module takes
/// the temperature coefficients too (docs/protocol.md 5.6).
async fn write_back(
    link: &mut DeviceLink,
    mut outcome: LiveOutcome,
    opts: &LiveOptions,
) -> Result<LiveOutcome, LiveError> {
    if opts.dry_run {
        return Ok(outcome);
    }
    let image = outcome.file.device_image_v2()?;
    match write_image_v2(link, &image).await {
        Ok(w) => outcome.write = Some(w),
        Err(e) => {
            return Err(LiveError::Write(Box::new(WriteFailed {
                error: e.on_port(&opts.source),
                outcome,
            })))
        }
    }
    Ok(outcome)
}

/// A live calibration's samples until the stop rule is met: recorded, fed to the calibrator, the progress
/// shown.
struct LiveRun<'a> {
    opts: &'a LiveOptions,
    target_deg: f64,
    calibrator: Calibrator,
    /// The service's input path: a spike (a corruption the CRC let through) dropped, then the device clock;
    /// each sample carries its arrival on the host.
    input: SampleInput<Instant>,
    progress: ProgressLine,
    recorder: RawRecorder,
    raw_path: PathBuf,
    received: u32,
    /// The recording's time through module restarts.
    restarts: RestartFollower,
}

/// The time of a recording made from the module's stream, through restarts of the module: a module that
/// reboots (a brown-out, a bus-powered re-plug) starts its µs clock again near 0, and a recording's time must
/// increase (`calibrate --input` and `apply` refuse it otherwise), so after a restart it goes on from the last
/// row by the time the host saw pass between the two samples. A module that restarts may stream again at
/// power-up or not at all (`autostart` off): the follower says when the stream is to be started again.
/// `compassd --calibrate` and `compassd record` both keep their recording's time with it.
#[derive(Debug, Clone)]
pub(crate) struct RestartFollower {
    rate_hz: u16,
    /// Added to the device's time once its clock went back (a reboot, with or without an unplug), s.
    t_offset_s: f64,
    /// The last sample's recording time, s, and its arrival on the host.
    last: Option<(f64, Instant)>,
    /// The stream was started again after a re-plug (a reboot seen next needs no restart of it).
    replugged: bool,
    /// The module's uptime in its last STATUS, s.
    last_uptime_s: Option<u32>,
    /// When the first sample (since the start or a re-plug) arrived.
    stream_started: Option<Instant>,
    /// A STATUS showed a restart and the stream was started again (the samples' clock going back next needs
    /// no restart of it).
    restarted_by_status: bool,
}

/// One sample on the recording's clock ([`RestartFollower::sample`]).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Timed {
    /// The recording's time, s: the device's, plus what restarts took from it.
    pub t_s: f64,
    /// What to say when this sample showed the module restarted.
    pub note: Option<String>,
    /// Start the stream again (a restart that neither a re-plug nor a STATUS already started it after).
    pub restart_stream: bool,
}

impl RestartFollower {
    /// A follower for a stream of `rate_hz`.
    pub(crate) fn new(rate_hz: u16) -> Self {
        Self {
            rate_hz,
            t_offset_s: 0.0,
            last: None,
            replugged: false,
            last_uptime_s: None,
            stream_started: None,
            restarted_by_status: false,
        }
    }

    /// The module is back after a re-plug and its stream was started again.
    pub(crate) fn replugged(&mut self) {
        self.replugged = true;
        (self.last_uptime_s, self.stream_started) = (None, None);
        self.restarted_by_status = false;
    }

    /// A STATUS with the module's uptime: `true` when it shows the module restarted and the stream is to be
    /// started again. A module that restarted streams as it powers up, perhaps not at all (`autostart` off)
    /// and so with no sample to show the clock going back: its STATUS (sent at power-up and every 10 s) says
    /// so, by an uptime that went back or that is shorter than this stream has run.
    pub(crate) fn status(&mut self, uptime_s: u32) -> bool {
        let before = self.last_uptime_s.replace(uptime_s);
        let shorter_than_stream = self
            .stream_started
            .is_some_and(|t| f64::from(uptime_s) + 1.0 < t.elapsed().as_secs_f64());
        let restarted = match before {
            Some(b) => uptime_s < b,
            None => shorter_than_stream,
        };
        if restarted && !self.replugged {
            tracing::info!(
                uptime_s,
                "the module restarted (its STATUS uptime went back)"
            );
            self.restarted_by_status = true;
        }
        restarted && !self.replugged
    }

    /// The sample at device time `device_t_s`, arrived at `arrived`, on the recording's clock.
    pub(crate) fn sample(&mut self, device_t_s: f64, arrived: Instant) -> Timed {
        let replugged = std::mem::take(&mut self.replugged);
        let (mut note, mut restart_stream) = (None, false);
        if let Some((last_t_s, last_at)) = self.last {
            if device_t_s + self.t_offset_s <= last_t_s {
                // The device clock went back: the module restarted. The time goes on from the last row by the
                // time the host saw pass (at least one sample period).
                let period_s = 1.0 / f64::from(self.rate_hz.max(1));
                let gap_s = arrived
                    .saturating_duration_since(last_at)
                    .as_secs_f64()
                    .max(period_s);
                self.t_offset_s = last_t_s + gap_s - device_t_s;
                note = Some(format!(
                    "note: the module restarted (its clock went back to {device_t_s:.2} s); the recording's \
                     time goes on from {last_t_s:.2} s by the {gap_s:.2} s the host saw pass"
                ));
                restart_stream = !replugged && !std::mem::take(&mut self.restarted_by_status);
            }
        }
        let t_s = device_t_s + self.t_offset_s;
        self.last = Some((t_s, arrived));
        if self.stream_started.is_none() {
            self.stream_started = Some(arrived);
        }
        Timed {
            t_s,
            note,
            restart_stream,
        }
    }
}

impl LiveRun<'_> {
    /// A STATUS: the stream started again when it shows the module restarted.
    async fn on_status(&mut self, link: &mut DeviceLink, uptime_s: u32) {
        if self.restarts.status(uptime_s) {
            self.restart_stream(link).await;
        }
    }

    /// This calibration's stream again, after the module restarted.
    async fn restart_stream(&mut self, link: &mut DeviceLink) {
        restart_stream(link, self.opts.rate_hz).await;
    }

    /// Time spent is counted in samples received, not timestamps: a backlog the port buffered before we
    /// opened it, or a gap, must not use up the timeout.
    fn streamed_s(&self) -> f64 {
        f64::from(self.received) / f64::from(self.opts.rate_hz.max(1))
    }
}

/// The stream at `rate_hz` started again after the module restarted; a failure is logged (the samples, if
/// any, still come).
pub(crate) async fn restart_stream(link: &mut DeviceLink, rate_hz: u16) {
    if let Err(e) = link.start_stream(StreamSet::SAMPLE, rate_hz).await {
        tracing::warn!(error = %e, "the stream could not be started again after the module restarted");
    }
}

impl crate::device_loop::DeviceHandler for LiveRun<'_> {
    type Done = ();
    type Error = LiveError;
    type Side = ();

    async fn on_event(
        &mut self,
        link: &mut DeviceLink,
        event: DeviceEvent,
    ) -> Result<Flow<()>, LiveError> {
        let (s, arrived) = match event {
            DeviceEvent::Sample(s, arrived) => (s, arrived),
            DeviceEvent::Status(st) => {
                self.on_status(link, st.uptime_s).await;
                return Ok(Flow::Go);
            }
            _ => return Ok(Flow::Go),
        };
        let Some((device_t_s, sample, arrived)) = self.input.push(s, arrived) else {
            return Ok(Flow::Go);
        };
        let timed = self.restarts.sample(device_t_s, arrived);
        if let Some(note) = &timed.note {
            self.progress.note(note);
        }
        if timed.restart_stream {
            self.restart_stream(link).await;
        }
        let t_s = timed.t_s;
        self.received += 1;
        self.recorder
            .write(t_s, &sample)
            .map_err(io_err(&self.raw_path))?;
        if let Some(p) = self.calibrator.push(detector_sample(&sample, t_s)) {
            self.progress.show(&p, self.target_deg);
            if p.missing.is_none() {
                return Ok(Flow::Done(()));
            }
        }
        let streamed_s = self.streamed_s();
        if streamed_s <= self.opts.timeout_s {
            return Ok(Flow::Go);
        }
        self.progress.done();
        let _ = link.stop_stream().await;
        let _ = self.recorder.flush();
        Err(LiveError::Timeout {
            elapsed_s: streamed_s,
            poses: self.calibrator.poses().len(),
            missing: self.calibrator.missing().map_or_else(
                || "nothing: the stop rule was met".to_owned(),
                |m| m.to_string(),
            ),
        })
    }

    async fn cancelled(&mut self, link: &mut DeviceLink) -> Result<(), LiveError> {
        let _ = link.stop_stream().await;
        self.progress.done();
        Err(LiveError::Cancelled)
    }

    fn closed(&mut self, why: compassd_host::link::CloseCause) -> LiveError {
        self.progress.done();
        // What came before the unplug is kept whole for `compassd calibrate --input`.
        if let Err(e) = self.recorder.flush() {
            return io_err(&self.raw_path)(e);
        }
        LiveError::LinkLost {
            source: LinkError::Closed(why),
            poses: self.calibrator.poses().len(),
            raw: self.raw_path.clone(),
            waited_s: None,
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use compassd_protocol::{FirmwareVersion, Version};

    /// The live final summary of a calibration at one temperature (the shipped hand-held recording, 25 °C, so
    /// the temperature model is the prior only): the figure at −30 °C with its unit, far above the 0.00° at the
    /// reference, and the advice.
    #[test]
    fn the_final_summary_gives_the_temperature_models_heading_error_over_the_operating_range() {
        let input = std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../examples/handheld.csv"
        ));
        let source = FieldSource {
            field_ut: Some(50.0),
            ..Default::default()
        };
        let o = compassd_core::offline::calibrate_recording(input, &source).unwrap();
        let outcome = LiveOutcome {
            file: o.file,
            calibration: o.calibration,
            stop_rule_met: true,
            detector: compassd_model::pose::DetectorStats::default(),
            write: None,
            elapsed_s: o.duration_s,
            samples: o.rows,
            device: DeviceInfo {
                model: DeviceInfo::model_field("test"),
                serial: 1,
                firmware: FirmwareVersion {
                    major: 1,
                    minor: 0,
                    patch: 0,
                },
                protocol_version: Version::CURRENT,
                accel_counts_per_ms2: 1670.0,
                mag_counts_per_ut: 15.0,
                param_schema_version: 1,
                param_count: 0,
                supported_rates: None,
            },
        };
        let t = compassd_core::offline::TemperatureHeadingErrors::of(&outcome.file, [-30.0, 70.0])
            .unwrap();
        assert!(t.prior_only);
        let fig = |c: f64| {
            t.at.iter()
                .find(|(tc, _)| (tc - c).abs() < 0.05)
                .map(|(_, r)| r.clone().unwrap())
                .unwrap()
        };
        let (cold, reference) = (fig(-30.0), fig(25.0));
        assert!(
            cold.rms_deg > 0.5 && reference.rms_deg < 0.01,
            "{cold:?} {reference:?}"
        );
        assert!(cold.rms_deg > 100.0 * reference.rms_deg.max(1e-4));
        let text = outcome.summary([-30.0, 70.0]);
        for want in [
            "predicted heading error from the temperature model's uncertainty (1σ".to_owned(),
            format!("{:.2}° at -30.0 °C (extrapolated)", cold.rms_deg),
            format!("{:.2}° at 25.0 °C,", reference.rms_deg),
            format!("{:.2}° at 70.0 °C (extrapolated)", fig(70.0).rms_deg),
            "prior only: calibrate over a wider temperature span to reduce it".to_owned(),
        ] {
            assert!(text.contains(&want), "{want:?} not in\n{text}");
        }
        // The configured range, not a fixed one.
        assert!(outcome
            .summary([-10.0, 40.0])
            .contains("° at -10.0 °C (extrapolated)"));
    }
}
