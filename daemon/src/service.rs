//! The vehicle service: [`serve_heading`]`(transport, config, config_path, shutdown)`.
//!
//! * Starts without the device and waits for it; reconnects with exponential backoff after an unplug or a
//!   read error, opening the configured path anew each time (so a stable udev symlink that now points at a
//!   new node is followed). It never exits because the device went away; only `shutdown` ends it.
//! * Serves heading from the module's own corrected output when the module holds a calibration; otherwise
//!   from compassd's own correction of the raw samples with the calibration in the state directory. A
//!   calibration with a temperature model that the module cannot apply (schema 1, or slots that do not read
//!   back as the file's) is applied by the host from SAMPLE frames at the module's temperature; the outputs
//!   say who computed the heading and whether the temperature is outside the calibrated range.
//! * Health is judged against the temperature-compensated expectation (the calibration's model, or the
//!   `[calibration]` prior about the first pose's temperature for a file without one).
//! * Watches calibration health on the static poses it sees (|field| against Q, dip against the calibration's
//!   dip, bridge-offset drift), reports it in every output, and per `health.mode` suggests or performs a
//!   recalibration (written back with the same verified procedure as `--calibrate`).
//! * systemd: READY once the outputs listen (with or without the module), WATCHDOG pings from a task of the
//!   service's own (not from the device loop), STATUS lines saying what it waits for or serves, STOPPING.

use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

use compassd_config::{Config, HealthMode, Settings, SettingsError, VehicleKind};
use compassd_core::heading_offset_learning::{
    HeadingOffsetLearner, HeadingOffsetLearning, HeadingOffsetProposal,
};
use compassd_model::attitude::{
    AttitudeEstimate, AttitudeEstimator, AttitudeQuality, AttitudeSample, AttitudeSettings,
};
use compassd_model::pipeline::PipelineSettings;
use compassd_protocol::{
    HeadingFlags, ParamId, ParamImageV2, StreamSet, PARAM_COUNT, PARAM_COUNT_V2,
};
use thiserror::Error;
use tokio_util::sync::CancellationToken;

use crate::notify;
use crate::repeat_log::{Occurrence, RateLimitedLog};
use crate::serve::{
    AttitudeInfo, CalibrationHealth, HeadingOutput, HeadingSource, Outputs, ServeError,
};
use crate::status_board::{CalibrationState, HeadingState, LinkState, ModuleInfo, StatusBoard};
use compassd_core::active::{corrector_from_image, in_force, ActiveCalibration};
use compassd_core::calfile::CalibrationFile;
use compassd_core::calsetup::{
    pipeline_settings, references, write_atomic, FieldSource, References, SetupError,
};
use compassd_core::health::{cannot_judge, Candidate, HealthMonitor, HealthSettings, Layer, Plan};
use compassd_core::stream::{detector_sample, DeviceClock, SampleInput};
use compassd_core::temperature_store::TemperatureStore;
use compassd_host::link::{DeviceEvent, DeviceLink, EventReceiver, LinkError};
use compassd_host::transport::{self, TransportSpec};
use compassd_host::writeback::write_image_v2;

/// Errors that stop the service (only at start-up: bad outputs, unusable state directory).
#[derive(Debug, Error)]
pub enum ServiceError {
    /// The outputs could not be started (address in use, permission).
    #[error("cannot start the outputs")]
    Outputs(#[source] ServeError),
    /// The configuration does not become settings (a rate the protocol cannot carry, a broker URL).
    #[error(transparent)]
    Settings(#[from] SettingsError),
    /// The state directory is unusable.
    #[error("state directory {path} is unusable; create it or set service.state_dir")]
    StateDir {
        /// The directory.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
}

/// The estimator, not the module's plain tilt compensation, makes the heading: the vehicle moves or
/// accelerates.
fn estimator_serves(e: &AttitudeEstimate) -> bool {
    !matches!(
        e.quality,
        AttitudeQuality::Still | AttitudeQuality::Initialising
    ) || e.dynamic
}

/// The state directory: the current calibration and its history.
#[derive(Debug, Clone)]
pub struct StateDir {
    path: PathBuf,
}

impl StateDir {
    /// Opens (creating) the directory.
    pub fn open(path: &Path) -> Result<Self, ServiceError> {
        std::fs::create_dir_all(path.join("history")).map_err(|source| ServiceError::StateDir {
            path: path.to_owned(),
            source,
        })?;
        Ok(Self {
            path: path.to_owned(),
        })
    }

    /// The current calibration, if one was saved.
    pub fn current(&self) -> Option<CalibrationFile> {
        let text = std::fs::read_to_string(self.path.join("calibration.toml")).ok()?;
        match CalibrationFile::from_toml(&text) {
            Ok(f) => Some(f),
            Err(e) => {
                tracing::warn!(error = %e, "ignoring the state directory's calibration.toml");
                None
            }
        }
    }

    /// Saves a calibration as current and in the history (atomic writes).
    pub fn save(&self, file: &CalibrationFile) -> Result<(), SetupError> {
        let current = self.path.join("calibration.toml");
        let text = file.to_toml().map_err(|source| SetupError::CalFile {
            path: current.clone(),
            source,
        })?;
        let stamp: String = file
            .created_utc
            .chars()
            .filter(char::is_ascii_alphanumeric)
            .collect();
        write_atomic(
            &self
                .path
                .join("history")
                .join(format!("{stamp}-{}.toml", file.id)),
            text.as_bytes(),
        )?;
        write_atomic(&current, text.as_bytes())
    }
}

/// What the command line set (`compassd run --port … --lat …`), applied again over the file at every reload:
/// the command line keeps its precedence over the configuration file.
pub type Overrides = std::sync::Arc<dyn Fn(&mut Config) + Send + Sync>;

/// The outputs being served (one value for the service's life: a reload changes it in place).
type OutputsRx = tokio::sync::watch::Receiver<std::sync::Arc<Outputs>>;

/// Runs the service until `shutdown` is cancelled. `config_path` is re-read on SIGHUP.
pub async fn serve_heading(
    transport: TransportSpec,
    config: Config,
    config_path: Option<PathBuf>,
    shutdown: CancellationToken,
) -> Result<(), ServiceError> {
    serve_heading_with(transport, config, config_path, None, shutdown).await
}

/// A part of the service that runs until its own token is cancelled.
struct Part {
    token: CancellationToken,
    task: tokio::task::JoinHandle<()>,
}

impl Part {
    async fn stop(self) {
        self.token.cancel();
        let _ = self.task.await;
    }
}

/// [`serve_heading`], with `overrides` (the command line's options) applied over the file at every reload.
///
/// A reload (SIGHUP) keeps every part whose settings did not change: every output listener whose address
/// did not change, with its clients (gpsd does not reconnect to a TCP source by itself) — rates, sentence
/// set, talker, client limits and `output.attitude_estimator` change in place; the module link unless what
/// it uses changed (`[device]`, `[location]`, `[health]`, `[calibration]`, `[installation]`,
/// `service.state_dir`), the control socket unless
/// its path changed, telemetry unless `[telemetry]` changed; the log says which keys changed and what was
/// restarted. A reload that cannot be applied (invalid file, unusable state directory, an address in use)
/// keeps the old configuration whole.
pub async fn serve_heading_with(
    transport: TransportSpec,
    config: Config,
    config_path: Option<PathBuf>,
    overrides: Option<Overrides>,
    shutdown: CancellationToken,
) -> Result<(), ServiceError> {
    let mut config = config;
    // The configuration's second stage: typed, validated once (and again at each reload). Every part reads
    // `settings`; `config` stays only to name the keys a reload changes.
    let mut settings = Settings::new(&config)?;
    let mut transport = transport;
    let started = std::time::Instant::now();
    let board = StatusBoard::new(
        transport.to_string(),
        settings.service.state_dir.display().to_string(),
    );
    crate::repeat_log::set_interval(settings.service.log_repeat);
    // Telemetry lives across reloads; a reload that changes `[telemetry]` restarts it.
    let mut telemetry = start_telemetry(&settings, &board, &shutdown);
    #[cfg(unix)]
    let mut hup = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::hangup()).ok();
    let state = StateDir::open(&settings.service.state_dir)?;
    let outputs_token = shutdown.child_token();
    let outputs = Outputs::start(&settings.output, outputs_token.clone())
        .await
        .map_err(ServiceError::Outputs)?;
    let (outputs_tx, outputs_rx) = tokio::sync::watch::channel(std::sync::Arc::new(outputs));
    let mut control = start_control(&settings, &board, &outputs_rx, started, &shutdown);
    // The outputs listen: ready, whether or not the module is there (the service waits for it).
    let _ = notify::ready(&board.get().text());
    let mut device = start_device(
        transport.clone(),
        &settings,
        state,
        &outputs_rx,
        &board,
        &shutdown,
    );
    loop {
        // Wait for shutdown or a reload request.
        #[cfg(unix)]
        let hup_fut = async {
            match hup.as_mut() {
                Some(h) => {
                    h.recv().await;
                }
                None => std::future::pending::<()>().await,
            }
        };
        #[cfg(not(unix))]
        let hup_fut = std::future::pending::<()>();
        tokio::select! {
            () = shutdown.cancelled() => break,
            () = hup_fut => {}
        }
        let _ = notify::reloading();
        let new = match reload(config_path.as_deref(), overrides.as_ref()) {
            Ok(c) => c,
            Err(why) => {
                let why = chain_text(&why);
                tracing::error!("SIGHUP: {why}; keeping the running configuration");
                let _ = notify::ready(&board.get().text());
                continue;
            }
        };
        let changed = changed_keys(&config, &new);
        if changed.is_empty() {
            tracing::info!("SIGHUP: the configuration is unchanged; every output, client and the module link kept");
            let _ = notify::ready(&board.get().text());
            continue;
        }
        // Whatever the new configuration needs is checked before anything running is stopped.
        let checked = Settings::new(&new)
            .map_err(|e| chain_text(&e))
            .and_then(|s| {
                let st = StateDir::open(&s.service.state_dir).map_err(|e| chain_text(&e))?;
                Ok((s, st))
            });
        let (new_settings, new_state) = match checked {
            Ok(x) => x,
            Err(why) => {
                tracing::error!("SIGHUP: {why}; keeping the running configuration");
                let _ = notify::ready(&board.get().text());
                continue;
            }
        };
        let device_changed = new_settings.device != settings.device
            || new_settings.location != settings.location
            || new_settings.health != settings.health
            || new_settings.calibration != settings.calibration
            || new_settings.installation != settings.installation
            || new_settings.service.state_dir != settings.service.state_dir;
        let mut restarted = Vec::new();
        if new_settings.output != settings.output {
            // In place: a listener whose address did not change keeps its clients (gpsd does not reconnect
            // to a TCP source by itself); rates, sentences, talker and limits change at the next line.
            let outputs = std::sync::Arc::clone(&outputs_tx.borrow());
            match outputs.reconfigure(&new_settings.output).await {
                Ok(moved) => {
                    if moved.is_empty() {
                        restarted.push("nothing of the outputs (changed in place)".to_owned());
                    } else {
                        restarted.push(format!("outputs {}", moved.join(", ")));
                    }
                }
                Err(e) => {
                    tracing::error!(error = %chain_text(&e), "SIGHUP: the new outputs cannot start; keeping the running configuration, every output and client as it was");
                    let _ = notify::ready(&board.get().text());
                    continue;
                }
            }
        }
        if device_changed {
            device.stop().await;
            transport = TransportSpec::from(new_settings.device.transport.clone());
            device = start_device(
                transport.clone(),
                &new_settings,
                new_state,
                &outputs_rx,
                &board,
                &shutdown,
            );
            restarted.push("module link".to_owned());
        }
        if new_settings.service.control_socket != settings.service.control_socket {
            if let Some(c) = control.take() {
                c.stop().await;
            }
            control = start_control(&new_settings, &board, &outputs_rx, started, &shutdown);
            restarted.push("control socket".to_owned());
        }
        if new_settings.telemetry != settings.telemetry {
            if let Some((token, t)) = telemetry.take() {
                token.cancel();
                let _ = t.await;
            }
            telemetry = start_telemetry(&new_settings, &board, &shutdown);
            restarted.push("telemetry".to_owned());
        }
        crate::logging::set_format(new_settings.service.log_format);
        crate::repeat_log::set_interval(new_settings.service.log_repeat);
        tracing::info!(
            changed = %changed.join(", "),
            restarted = %if restarted.is_empty() { "nothing".to_owned() } else { restarted.join(", ") },
            "configuration reloaded; what did not change kept running, clients connected"
        );
        config = new;
        settings = new_settings;
        board.update(|s| {
            s.device = transport.to_string();
            s.state_dir = settings.service.state_dir.display().to_string();
        });
        let _ = notify::ready(&board.get().text());
    }
    let _ = notify::stopping();
    device.stop().await;
    if let Some(c) = control {
        c.stop().await;
    }
    outputs_token.cancel();
    log_output_stats(&outputs_tx.borrow());
    if let Some((_, t)) = telemetry {
        // It says "offline" before it goes (bounded: a second).
        let _ = t.await;
    }
    Ok(())
}

/// The configuration file again, with the command line's options over it, checked.
fn reload(
    path: Option<&Path>,
    overrides: Option<&Overrides>,
) -> Result<Config, compassd_config::ReloadError> {
    compassd_config::reload(path, overrides.map(|o| &**o as &dyn Fn(&mut Config)))
}

/// The keys whose values differ between `old` and `new`, dotted (`output.nmea_tcp`), in file order.
pub(crate) fn changed_keys(old: &Config, new: &Config) -> Vec<String> {
    fn walk(prefix: &str, a: &serde_json::Value, b: &serde_json::Value, out: &mut Vec<String>) {
        use serde_json::Value;
        match (a, b) {
            (Value::Object(x), Value::Object(y)) => {
                for (k, va) in x {
                    let key = if prefix.is_empty() {
                        k.clone()
                    } else {
                        format!("{prefix}.{k}")
                    };
                    walk(&key, va, y.get(k).unwrap_or(&Value::Null), out);
                }
                for (k, vb) in y.iter().filter(|(k, _)| !x.contains_key(*k)) {
                    let key = if prefix.is_empty() {
                        k.clone()
                    } else {
                        format!("{prefix}.{k}")
                    };
                    walk(&key, &Value::Null, vb, out);
                }
            }
            _ if a != b => out.push(prefix.to_owned()),
            _ => {}
        }
    }
    let (Ok(a), Ok(b)) = (serde_json::to_value(old), serde_json::to_value(new)) else {
        return if old == new {
            Vec::new()
        } else {
            vec!["(unknown)".into()]
        };
    };
    let mut out = Vec::new();
    walk("", &a, &b, &mut out);
    out
}

/// The control socket per `service.control_socket` (none when disabled, or said why when it cannot start).
fn start_control(
    settings: &Settings,
    board: &StatusBoard,
    outputs: &OutputsRx,
    started: std::time::Instant,
    shutdown: &CancellationToken,
) -> Option<Part> {
    let candidates = crate::serve::control::socket_candidates(
        settings.service.control_socket.as_deref(),
        &settings.service.state_dir,
    );
    let path = crate::serve::control::socket_to_bind(&candidates)
        .or_else(|| candidates.first().cloned())?;
    let token = shutdown.child_token();
    match crate::serve::control::start(
        &path,
        board.clone(),
        outputs.clone(),
        started,
        token.clone(),
    ) {
        Ok((p, task)) => {
            tracing::info!(path = %p.display(), "control socket listening (`compassd status` asks it)");
            Some(Part { token, task })
        }
        Err(e) => {
            tracing::warn!(error = %chain_text(&e), "no control socket: `compassd status` cannot ask this service; set service.control_socket to a writable path, or \"\" to disable it");
            None
        }
    }
}

/// The module link (and, with `location.source = "gpsd"`, the position from gpsd) until its token.
fn start_device(
    transport: TransportSpec,
    settings: &Settings,
    state: StateDir,
    outputs: &OutputsRx,
    board: &StatusBoard,
    shutdown: &CancellationToken,
) -> Part {
    let token = shutdown.child_token();
    let (c, g, b, o) = (
        settings.clone(),
        token.clone(),
        board.clone(),
        outputs.clone(),
    );
    // With location.source = "gpsd", the field at the vehicle's position follows gpsd's fixes.
    let here = c.location.gpsd.map(|gpsd| {
        let start = c.location.position.map(|(lat, lon, alt)| crate::gpsd::Fix {
            latitude_deg: lat,
            longitude_deg: lon,
            altitude_m: alt,
        });
        let rx = crate::gpsd::follow_position(gpsd, start, g.clone());
        tokio::spawn(show_position(rx.clone(), b.clone(), g.clone()));
        rx
    });
    let task = tokio::spawn(async move { serve_device(transport, c, state, o, here, b, g).await });
    Part { token, task }
}

/// What the outputs did, with the latency from a frame's arrival to its line on the socket.
fn log_output_stats(outputs: &Outputs) {
    let s = outputs.stats();
    tracing::info!(
        clients_accepted = s.accepted,
        slow_disconnects = s.slow_disconnects,
        lagged_messages = s.lagged_messages,
        latency_samples = s.latency_samples,
        latency_p50_us = s.latency_p50_us,
        latency_p99_us = s.latency_p99_us,
        latency_max_us = s.latency_max_us,
        "outputs stopped; latency is from a frame's arrival to its line written to the socket"
    );
}

/// Telemetry per `[telemetry]` (none when it is off or cannot start: the heading service goes on), with the
/// token that stops it.
fn start_telemetry(
    settings: &Settings,
    board: &StatusBoard,
    shutdown: &CancellationToken,
) -> Option<(CancellationToken, tokio::task::JoinHandle<()>)> {
    let token = shutdown.child_token();
    match crate::telemetry::start(settings.telemetry.as_ref(), board.clone(), token.clone()) {
        Ok(t) => t.map(|t| (token, t)),
        Err(e) => {
            tracing::error!(error = %chain_text(&e), "telemetry disabled; the heading service goes on without it");
            None
        }
    }
}

/// Keeps the status board's note on the position from gpsd current (no fix yet, or lost and the last one kept).
async fn show_position(mut rx: FieldHereRx, board: StatusBoard, shutdown: CancellationToken) {
    loop {
        let note = crate::gpsd::position_note(rx.borrow_and_update().as_ref());
        board.update(|s| s.position = note);
        tokio::select! {
            () = shutdown.cancelled() => return,
            r = rx.changed() => if r.is_err() { return },
        }
    }
}

/// Connect, serve, reconnect — until `shutdown`.
// The service's parts, each handed down from `serve_heading`; a struct would only rename them.
#[allow(clippy::too_many_arguments)]
async fn serve_device(
    transport: TransportSpec,
    settings: Settings,
    state: StateDir,
    outputs: OutputsRx,
    here: Option<FieldHereRx>,
    board: StatusBoard,
    shutdown: CancellationToken,
) {
    // The watchdog pings while this task lives: a panic or a wedged runtime stops them, and systemd restarts us.
    let _watchdog = notify::spawn_watchdog(shutdown.child_token());
    serve_until_shutdown(transport, settings, state, &outputs, here, &board, shutdown).await;
}

// The service's parts, each handed down from `serve_heading`; a struct would only rename them.
/// The board says the service waits for the module (and why); then the back-off, which only shutdown cuts
/// short, so that the delay is the one logged. `false` when shutdown came.
async fn wait_for_module(
    board: &StatusBoard,
    why: String,
    backoff: Duration,
    shutdown: &CancellationToken,
) -> bool {
    board.update(|s| {
        s.link = LinkState::Waiting;
        s.link_error = Some(why);
        s.module = None;
        s.calibration = None;
    });
    tokio::select! {
        () = shutdown.cancelled() => false,
        () = tokio::time::sleep(backoff) => true,
    }
}

#[allow(clippy::too_many_arguments)]
async fn serve_until_shutdown(
    transport: TransportSpec,
    settings: Settings,
    state: StateDir,
    outputs: &OutputsRx,
    here: Option<FieldHereRx>,
    board: &StatusBoard,
    shutdown: CancellationToken,
) {
    // The configured position's declination, computed once (explicit, else the World Magnetic Model's).
    let configured_declination = compassd_core::calsetup::location_field(
        &settings.location,
        compassd_core::calsetup::today(),
    )
    .0;
    let timing = settings.device.timing;
    let (initial, max) = (timing.reconnect_initial, timing.reconnect_max);
    // gpsd's first fix is awaited from the start of this link (a reload that changes [location] starts anew).
    let waiting_since = std::time::Instant::now();
    let mut backoff = initial;
    // The incompatibility being waited out: logged once when it starts, not at every poll.
    let mut incompatible: Option<String> = None;
    // A module that stays away: the first failure in full, then a summary per service.log_repeat_s.
    let mut absent = RateLimitedLog::new();
    loop {
        if shutdown.is_cancelled() {
            return;
        }
        match transport::open(&transport) {
            Err(e) => {
                let retry_in_ms = backoff.as_millis() as u64;
                match absent.hit(std::time::Instant::now()) {
                    Occurrence::First => {
                        tracing::warn!(device = %transport, error = %e, retry_in_ms, "device not available; retrying with back-off")
                    }
                    Occurrence::Summary { repeated } => {
                        tracing::warn!(device = %transport, error = %e, retry_in_ms, attempts = repeated, "device still not available")
                    }
                    Occurrence::Quiet => {
                        tracing::debug!(device = %transport, error = %e, retry_in_ms, "device not available")
                    }
                }
                if !wait_for_module(board, e.to_string(), backoff, &shutdown).await {
                    return;
                }
                backoff = (backoff * 2).min(max);
            }
            Ok(io) => {
                // Opened is not answered: "connected" is said once the module answers ("streaming").
                tracing::debug!(device = %transport, "port opened");
                let seen = std::sync::Arc::new(crate::port_watch::Seen::default());
                let io: compassd_host::link::BoxedTransport =
                    Box::new(crate::port_watch::Watched::new(io, seen.clone()));
                let (mut link, mut events) = DeviceLink::new(io, timing.request_timeout);
                let session = Session {
                    settings: &settings,
                    here: here.as_ref(),
                    gpsd_first_fix: settings.location.gpsd.map(|a| (a, waiting_since)),
                    configured_declination,
                    state: &state,
                    outputs,
                    shutdown: &shutdown,
                    board,
                };
                let result = session.stream(&mut link, &mut events).await;
                if events.dropped() > 0 {
                    // The link keeps the freshest events when the service falls behind; say how many went.
                    tracing::warn!(
                        dropped = events.dropped(),
                        "stream events dropped (oldest first) while the service lagged"
                    );
                }
                // Let the port go before it is opened again (it is opened exclusively).
                link.close().await;
                match result {
                    Ok(()) => return,
                    Err(
                        e @ (LinkError::Incompatible { .. }
                        | LinkError::ForeignVersion { .. }
                        | LinkError::RateNotSupported { .. }),
                    ) => {
                        // Nothing else is sent to it; poll DEVICE_INFO slowly until it changes.
                        let text = chain_text(&e);
                        if incompatible.as_deref() != Some(text.as_str()) {
                            tracing::error!(device = %transport, error = %text, retry_every_ms = max.as_millis() as u64, "incompatible module: waiting for another one");
                            board.update(|s| {
                                s.link = LinkState::Incompatible;
                                s.link_error = Some(text.clone());
                                s.module = None;
                                s.calibration = None;
                            });
                            incompatible = Some(text);
                        }
                        tokio::select! {
                            () = shutdown.cancelled() => return,
                            () = tokio::time::sleep(max) => {}
                        }
                    }
                    Err(e) => match seen.diagnosis(settings.device.baud) {
                        // Nothing at the port ever answered: not a lost module but a wrong port, baud rate or
                        // a silent one. Said from what the decoder saw, with the back-off and the summaries
                        // of a module that is away.
                        Some(why) => {
                            let retry_in_ms = backoff.as_millis() as u64;
                            match absent.hit(std::time::Instant::now()) {
                                Occurrence::First => {
                                    // The link's own error ("check the cable") is what the diagnosis refines.
                                    tracing::debug!(device = %transport, error = %e, "link error");
                                    tracing::warn!(device = %transport, retry_in_ms, "no module answers at the port: {why}")
                                }
                                Occurrence::Summary { repeated } => {
                                    tracing::warn!(device = %transport, retry_in_ms, attempts = repeated, "still no module answers at the port: {why}")
                                }
                                Occurrence::Quiet => {
                                    tracing::debug!(device = %transport, error = %e, retry_in_ms, "no module answers: {why}")
                                }
                            }
                            if !wait_for_module(board, why.clone(), backoff, &shutdown).await {
                                return;
                            }
                            backoff = (backoff * 2).min(max);
                        }
                        None => {
                            let failed = absent.reset();
                            if failed > 0 {
                                tracing::debug!(
                                    attempts = failed,
                                    "attempts not logged while the module was away"
                                );
                            }
                            incompatible = None;
                            tracing::warn!(device = %transport, error = %e, retry_in_ms = initial.as_millis() as u64, "lost the module; reconnecting");
                            board.update(|s| {
                                s.link = LinkState::Waiting;
                                s.link_error = Some(format!("lost: {e}"));
                                s.module = None;
                                s.calibration = None;
                            });
                            backoff = initial;
                            tokio::select! {
                                () = shutdown.cancelled() => return,
                                () = tokio::time::sleep(backoff) => {}
                            }
                        }
                    },
                }
            }
        }
    }
}

/// An error and its causes on one line (`a: b: c`), as an incompatibility is logged.
fn chain_text(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        text.push_str(": ");
        text.push_str(&s.to_string());
        source = s.source();
    }
    text
}

/// Static poses whose median dip becomes health's reference when no position gives the dip.
const DIP_LEARNING_POSES: usize = 5;

/// The World Magnetic Model's field at the vehicle's position from gpsd, as it moves.
type FieldHereRx = tokio::sync::watch::Receiver<Option<crate::gpsd::FieldHere>>;

/// How long the service waits for gpsd's first fix (`location.source = "gpsd"`, no position configured)
/// before it warns that no true heading is served: a receiver that already has a fix gives one in seconds; a
/// cold start takes up to about half a minute.
const GPSD_FIRST_FIX_WAIT: Duration = Duration::from_secs(30);

struct Session<'a> {
    settings: &'a Settings,
    /// The field at the position gpsd reports (`location.source = "gpsd"`).
    here: Option<&'a FieldHereRx>,
    /// gpsd's address and since when its first fix is awaited (`location.source = "gpsd"`).
    gpsd_first_fix: Option<(std::net::SocketAddr, std::time::Instant)>,
    /// `location.declination_deg`, else the World Magnetic Model's at the configured position.
    configured_declination: Option<f64>,
    state: &'a StateDir,
    /// The outputs now (a reload may replace them while the link stays).
    outputs: &'a OutputsRx,
    shutdown: &'a CancellationToken,
    board: &'a StatusBoard,
}

impl Session<'_> {
    /// The declination now: `location.declination_deg` when given, else the World Magnetic Model's at the
    /// position from gpsd (as the vehicle moves), else at the configured position.
    fn declination_now(&self) -> Option<f64> {
        self.settings.location.declination_deg.or_else(|| {
            self.here
                .and_then(|rx| rx.borrow().map(|h| h.declination_deg))
                .or(self.configured_declination)
        })
    }

    /// Publishes a heading, with the declination where the vehicle is now (true heading follows it); a change
    /// of the calibration's health goes to the status board.
    fn publish(&mut self, r: &HeadingOutput) {
        let mut r = r.clone();
        if let Some(d) = self.declination_now() {
            r.declination_deg = Some(d);
            r.true_heading_deg = r
                .heading_deg
                .map(|h| compassd_model::heading::wrap_360(h + d));
        }
        self.outputs.borrow().publish(&r);
        self.board.note_heading(HeadingState::of(&r));
        self.board
            .note_temperature(r.temperature_extrapolated, r.temperature_c);
        if r.heading_deg.is_some() && r.true_heading_deg.is_none() {
            match self.gpsd_first_fix {
                // gpsd gives the position and has given no fix yet: wait for it (bounded) before warning.
                Some((gpsd, since)) if self.here.is_some_and(|rx| rx.borrow().is_none()) => {
                    let waited = since.elapsed();
                    if waited >= GPSD_FIRST_FIX_WAIT {
                        self.board.note_true_heading(Some(
                            &crate::status_board::no_true_heading_from_gpsd(
                                &gpsd.to_string(),
                                waited.as_secs_f64(),
                            ),
                        ));
                    }
                }
                _ => self
                    .board
                    .note_true_heading(Some(crate::status_board::NO_TRUE_HEADING)),
            }
        } else {
            self.board.note_true_heading(None);
        }
        let health = r.health.as_str();
        if self.board.calibration_health().is_some_and(|h| h != health) {
            self.board.update(|s| {
                if let Some(c) = s.calibration.as_mut() {
                    c.health = health;
                }
            });
        }
    }

    /// The module answered and `cal` (if any) serves heading: the status board, systemd's STATUS and, when
    /// nothing can be served, the log say so.
    fn show_connected(
        &self,
        info: &compassd_protocol::DeviceInfo,
        cal: Option<&ActiveCalibration>,
    ) {
        let module = ModuleInfo {
            model: info.model_str().unwrap_or("?").to_owned(),
            serial: info.serial.to_string(),
            firmware: format!(
                "{}.{}.{}",
                info.firmware.major, info.firmware.minor, info.firmware.patch
            ),
        };
        tracing::info!(model = %module.model, serial = %module.serial, firmware = %module.firmware, calibration = cal.and_then(|c| c.id.as_deref()).unwrap_or("none"), "streaming");
        self.board.update(|s| {
            s.link = LinkState::Connected;
            s.link_error = None;
            s.module = Some(module);
            s.calibration = cal.map(|c| CalibrationState {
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
                    .map(crate::status_board::describe_temperature_model),
                field_residual_pct: None,
                dip_deviation_deg: None,
                // Only the file of the calibration in force says how it is installed.
                installation: self
                    .state
                    .current()
                    .filter(|f| c.id.as_deref() == Some(f.id.as_str()))
                    .and_then(|f| {
                        f.installation
                            .as_ref()
                            .map(compassd_core::status::installation_text)
                    }),
            });
        });
    }

    /// Reads the module's committed image and decides which calibration serves heading.
    /// A module of parameter schema `module_schema` that cannot apply the calibration's temperature model
    /// (schema 1) leaves heading to the host, which computes it from SAMPLE frames with the model.
    async fn active_calibration(
        &self,
        link: &mut DeviceLink,
        module_schema: u16,
    ) -> Result<Option<ActiveCalibration>, LinkError> {
        // What `compassd status` reads too: the committed bank, all 39 slots of a schema-2 module.
        let committed = link.read_committed().await?;
        let image = committed.image;
        let host = self.state.current();
        let in_module = image.calibration_id() != 0;
        if in_module {
            let id = format!("{:08x}", image.calibration_id());
            // The host's copy of the same calibration (by id) gives Q, dip and quality for health checks.
            let known = host.as_ref().filter(|f| f.id == id);
            // Where the vehicle is now beats where it was calibrated.
            let declination_deg = self
                .declination_now()
                .or(image.declination_deg().map(f64::from));
            return Ok(Some(match known {
                Some(f) => {
                    let mut c = in_force(f, module_schema, declination_deg);
                    // Only a temperature model read back from the module counts as applied by it.
                    if c.in_module && c.temperature.is_some() {
                        let held = holds_temperature_slots(committed.v2.as_ref(), f);
                        if !held {
                            tracing::info!(id = %id, "the module's temperature slots differ from the calibration file's: compassd applies the temperature model (heading from SAMPLE frames)");
                        }
                        c.in_module = held;
                    }
                    c
                }
                None => ActiveCalibration {
                    corrector: corrector_from_image(&image),
                    in_module: true,
                    declination_deg,
                    predicted_heading_error_deg: None,
                    field_ut: None,
                    dip_deg: None,
                    id: Some(id),
                    temperature: None,
                    scales: None,
                },
            }));
        }
        let here = self.declination_now();
        Ok(host.map(|f| ActiveCalibration::from_file(&f, here)))
    }

    async fn stream(
        mut self,
        link: &mut DeviceLink,
        events: &mut EventReceiver,
    ) -> Result<(), LinkError> {
        let info = link.device_info_compatible().await?;
        let mut cal = self
            .active_calibration(link, info.param_schema_version)
            .await?;
        let rate = self.settings.device.sample_rate_hz;
        link.start_stream(StreamSet::SAMPLE.union(StreamSet::HEADING), rate)
            .await?;
        // What queued up before the stream was (re)started — a backlog the port buffered while nobody read it,
        // headings that arrived while the committed image was being read — is stale: serve only fresh data.
        let mut stale = 0usize;
        while events.try_recv().is_some() {
            stale += 1;
        }
        tracing::debug!(stale, "discarded events queued before the stream start");
        self.show_connected(&info, cal.as_ref());
        // Health: judged when the calibration in force is known with its field and dip; otherwise said once,
        // with what to do, and carried in every output and STATUS.
        // Without the calibration's own record here, the configured place gives the reference.
        let mut learn_dip = match cal.as_mut() {
            Some(c) if self.settings.health.mode != HealthMode::Off => self.reference_from_place(c),
            _ => None,
        };
        let cannot = if learn_dip.is_some() {
            Some(format!(
                "judging: learning the dip from the first {DIP_LEARNING_POSES} static poses (no position known)"
            ))
        } else {
            cannot_judge(cal.as_ref(), &self.settings.service.state_dir)
        };
        if let (Some(why), false, None) = (
            &cannot,
            self.settings.health.mode == HealthMode::Off,
            &learn_dip,
        ) {
            tracing::warn!("calibration health cannot be judged: {why}");
        }
        let settings = HealthSettings::new(&self.settings.health).with_prior(
            compassd_core::calsetup::temperature_settings(&self.settings.calibration),
        );
        let mut health = HealthMonitor::new(settings, cannot);
        // Poses are kept for the temperature model only where they can be used: `auto`, and a calibration
        // with a temperature model.
        if let (HealthMode::Auto, Some(c)) = (self.settings.health.mode, cal.as_ref()) {
            if let (Some(id), Some(_)) = (c.id.as_deref(), c.temperature.as_ref()) {
                health = health.with_temperature_store(TemperatureStore::load(
                    &self.settings.service.state_dir,
                    id,
                ));
            }
        }
        self.health_status(cal.as_ref(), &health);
        let auto = self.auto_references();
        // The calibration file of the calibration in force (its module layer, for the installation).
        let mut file = self.state.current().filter(|f| {
            cal.as_ref()
                .is_some_and(|c| c.id.as_deref() == Some(f.id.as_str()))
        });
        // An automatic write before a reconnection still counts against health.min_interval_s.
        if let Some(f) = file.as_ref().filter(|f| {
            f.conditions.source == compassd_core::health::AUTO_SOURCE
                || f.conditions.source == compassd_core::health::AUTO_TEMPERATURE_SOURCE
        }) {
            let created = time::OffsetDateTime::parse(
                &f.created_utc,
                &time::format_description::well_known::Rfc3339,
            );
            if let Ok(created) = created {
                health.written_ago((time::OffsetDateTime::now_utc() - created).as_seconds_f64());
            }
        }
        let mut input = SampleInput::default();
        let mut heading_clock = DeviceClock::default();
        // The attitude estimator on a vehicle (a swung calibration, or GNSS from gpsd): while the vehicle
        // moves it makes the heading; at rest the module's own HEADING is served as before. Not on a module
        // turned by hand, where its road-vehicle model does not hold.
        let gpsd = self.settings.location.gpsd.is_some();
        let land = self.settings.installation.vehicle == VehicleKind::Land;
        // The road model does not hold in a seaway (README: worse than the plain tilt compensation there).
        // `output.attitude_estimator` is read at every sample: a reload turns the estimator on or off in place,
        // the module link kept.
        let vehicle = land && (gpsd || file.as_ref().is_some_and(|f| f.installation.is_some()));
        let wanted = |outputs: &OutputsRx| vehicle && outputs.borrow().attitude_estimator();
        let mut estimator_on = wanted(self.outputs);
        // A module in a vehicle (the estimator's, a mount, an installation layer) is swung, never hand-held;
        // never swung, its field is watched while driving and its heading's σ covers the iron it may have.
        let mounted = compassd_model::mount::Mount::parse(&self.settings.installation.mount)
            .is_ok_and(|m| m != compassd_model::mount::Mount::NONE);
        let swung = file.as_ref().is_some_and(|f| f.installation.is_some());
        let settings = settings.in_vehicle(vehicle || mounted || swung, swung);
        health.set_settings(settings);
        let mut estimator = cal
            .as_ref()
            .filter(|_| estimator_on)
            .and_then(|c| self.new_estimator(c));
        // On land, a swung calibration's heading offset A is learnt from gpsd's course while driving straight.
        let mut learner = file
            .as_ref()
            .filter(|_| gpsd && land)
            .and_then(|f| f.installation.as_ref())
            .map(|i| self.new_learner(i.heading_offset_deg.unwrap_or(0.0)));
        let velocity_stop = self.shutdown.child_token();
        let _velocity_guard = velocity_stop.clone().drop_guard();
        let mut velocity = self
            .settings
            .location
            .gpsd
            .filter(|_| vehicle || learner.is_some())
            .map(|gpsd| crate::gnss_velocity::follow_velocity(gpsd, velocity_stop));
        let mut clock_map = crate::gnss_velocity::ClockMap::default();
        // The estimator's latest state, for the module's HEADING frames served at rest.
        let mut last_estimate: Option<compassd_model::attitude::AttitudeEstimate> = None;
        // What the outputs say of it: its quality held against flapping (the estimate itself is per sample).
        let mut hold = crate::quality_hold::QualityHold::default();
        let mut said: Option<AttitudeInfo> = None;
        // The module's latest temperature (SAMPLE), for the range check of the module's own heading.
        let mut last_temperature_c: Option<f64> = None;
        loop {
            let event = tokio::select! {
                () = self.shutdown.cancelled() => {
                    let _ = link.stop_stream().await;
                    return Ok(());
                }
                e = events.recv() => e,
                changed = async {
                    match velocity.as_mut() {
                        Some(rx) => rx.changed().await.map(|()| *rx.borrow_and_update()),
                        None => std::future::pending().await,
                    }
                } => {
                    match changed {
                        Ok(Some(fix)) => {
                            let Some(f) = clock_map.to_device(&fix) else { continue };
                            if let Some(e) = estimator.as_mut() {
                                e.push_fix(f);
                            }
                            let proposal = match (learner.as_mut(), self.declination_now()) {
                                (Some(l), Some(d)) => l.plan(f.t_s, d),
                                _ => None,
                            };
                            if let (Some(p), Some(l), Some(old)) = (proposal, learner.as_mut(), file.as_ref()) {
                                if self.settings.health.mode != HealthMode::Auto {
                                    l.write_failed(f.t_s);
                                    tracing::warn!(
                                        heading_offset_deg = p.offset_deg, sigma_deg = p.sigma_deg,
                                        change_deg = p.change_deg, stretches = p.estimate.stretches,
                                        "the GNSS course shows the heading offset A changed; with health.mode = \"auto\" it \
                                         would be written (or: compassd swing --heading-offset-deg)"
                                    );
                                    continue;
                                }
                                let Some(new_file) = with_heading_offset(old, &p) else { continue };
                                match self.write_verified(link, &new_file, info.param_schema_version).await {
                                    Some(mut new) => {
                                        tracing::info!(
                                            id = %new_file.id, heading_offset_deg = p.offset_deg,
                                            sigma_deg = p.sigma_deg, change_deg = p.change_deg,
                                            straight_fixes = p.estimate.fixes, stretches = p.estimate.stretches,
                                            "heading offset A learnt from the GNSS course while driving straight, \
                                             written and verified"
                                        );
                                        if let Some(c) = cal.as_ref() {
                                            new.predicted_heading_error_deg = c.predicted_heading_error_deg;
                                            new.field_ut = c.field_ut;
                                            new.dip_deg = c.dip_deg;
                                        }
                                        l.written(f.t_s, p.offset_deg);
                                        self.board.update(|s| {
                                            if let Some(b) = s.calibration.as_mut() {
                                                b.id.clone_from(&new.id);
                                                b.installation = new_file
                                                    .installation
                                                    .as_ref()
                                                    .map(compassd_core::status::installation_text);
                                            }
                                        });
                                        if estimator.is_some() {
                                            estimator = self.new_estimator(&new);
                                        }
                                        health.written(f.t_s, Layer::Installation, &new_file.id);
                                        cal = Some(new);
                                        file = Some(new_file);
                                        self.health_status(cal.as_ref(), &health);
                                    }
                                    None => l.write_failed(f.t_s),
                                }
                            }
                        }
                        Ok(None) => {}
                        // gpsd's follower ended (the service stops): no more fixes.
                        Err(_) => velocity = None,
                    }
                    continue;
                }
            };
            match event {
                None => {
                    return Err(LinkError::Closed(
                        compassd_host::link::CloseCause::DriverStopped,
                    ))
                }
                Some(DeviceEvent::Closed(why)) => return Err(LinkError::Closed(why)),
                Some(DeviceEvent::Status(s)) => {
                    tracing::debug!(?s, "module status");
                }
                Some(DeviceEvent::Heading(h, arrived)) => {
                    let Some(c) = cal.as_ref().filter(|c| c.in_module) else {
                        continue;
                    };
                    if !h.flags.contains(HeadingFlags::HEADING_VALID) {
                        continue;
                    }
                    if last_estimate.is_some_and(|e| estimator_serves(&e)) {
                        continue;
                    }
                    let mut r = c.report(
                        heading_clock.seconds(h.timestamp_us),
                        HeadingSource::Module,
                        arrived.into_std(),
                        health.state,
                    );
                    r.health_reason = health.reason().map(str::to_owned);
                    r.heading_deg = Some(h.heading_deg());
                    r.roll_deg = Some(h.roll_deg());
                    r.pitch_deg = Some(h.pitch_deg());
                    r.field_ut = Some(h.field_ut());
                    r.dip_deg = Some(h.dip_deg());
                    r.true_heading_deg = h.true_heading_deg();
                    if let (Some(m), Some(t)) = (&c.temperature, last_temperature_c) {
                        r.temperature_c = Some(t);
                        r.temperature_extrapolated = Some(m.is_extrapolated(t));
                    }
                    r.device_flags = u32::from(h.flags.0);
                    r.device_status = if h.flags.contains(HeadingFlags::FIELD_ANOMALY) {
                        "field_anomaly".into()
                    } else {
                        "ok".into()
                    };
                    r.attitude = said;
                    widen_for_unswung(&mut r, &health);
                    self.publish(&r);
                }
                Some(DeviceEvent::Sample(s, arrived)) => {
                    // A single sample that jumps against both neighbours is a corruption the CRC let
                    // through: dropped (and counted), at the cost of one sample of delay.
                    let Some((t, s, arrived)) = input.push(s, arrived) else {
                        if input.dropped().is_power_of_two() {
                            tracing::warn!(
                                dropped = input.dropped(),
                                "SAMPLE frames dropped as single-sample jumps (corrupted on the link)"
                            );
                        }
                        continue;
                    };
                    let sample = detector_sample(&s, t);
                    last_temperature_c = sample.temperature_c;
                    if wanted(self.outputs) != estimator_on {
                        estimator_on = !estimator_on;
                        estimator = match cal.as_ref().filter(|_| estimator_on) {
                            Some(c) => self.new_estimator(c),
                            None => {
                                last_estimate = None;
                                said = None;
                                hold = crate::quality_hold::QualityHold::default();
                                None
                            }
                        };
                        tracing::info!(on = estimator_on, "output.attitude_estimator changed: the estimator follows, the module link kept");
                    }
                    if let (Some(e), Some(c)) = (estimator.as_mut(), cal.as_ref()) {
                        clock_map.sample(t, SystemTime::now());
                        // No solution at this temperature (docs/protocol.md 5.6): no estimate, no heading.
                        last_estimate = c
                            .corrected_at(&sample.accel, &sample.mag, sample.temperature_c)
                            .and_then(|(a, m)| {
                                e.push_sample(AttitudeSample {
                                    t_s: t,
                                    accel_mps2: a,
                                    field: m,
                                })
                                .ok()
                            });
                        said = last_estimate.as_ref().map(|e| {
                            let valid = e.heading_sigma_deg
                                <= compassd_core::output::nmea::THS_VALID_SIGMA_DEG;
                            AttitudeInfo {
                                quality: hold.push(e.t_s, e.quality, valid),
                                ..AttitudeInfo::of(e)
                            }
                        });
                    }
                    if let (Some(l), Some(c)) = (learner.as_mut(), cal.as_ref()) {
                        let served = last_estimate.map(|e| e.heading_deg).or_else(|| {
                            c.attitude_at(&sample.accel, &sample.mag, sample.temperature_c)
                                .map(|(at, _)| at.heading_deg)
                        });
                        if let Some(h) = served {
                            l.push_heading(t, h);
                        }
                    }
                    let was = health.state;
                    let pushed = health.push(sample, cal.as_ref());
                    // Judged on every sample too (an installation never swung, while driving).
                    if pushed.is_none() && health.state != was {
                        self.health_status(cal.as_ref(), &health);
                    }
                    if let (Some(pose), Some(dips), Some(c)) =
                        (pushed.as_ref(), learn_dip.as_mut(), cal.as_mut())
                    {
                        if let Some(at) = c.corrector.attitude(&pose.accel, &pose.mag) {
                            dips.push(at.dip_deg);
                        }
                        if dips.len() >= DIP_LEARNING_POSES {
                            dips.sort_by(f64::total_cmp);
                            let dip = dips[dips.len() / 2];
                            c.dip_deg = Some(dip);
                            tracing::info!(
                                dip_deg = dip,
                                poses = dips.len(),
                                "calibration health: the dip was learnt from the first static poses (the median); \
                                 health now judges changes since this start against it, not the calibration \
                                 itself (give a position, [location] latitude_deg/longitude_deg, for the World \
                                 Magnetic Model's dip)"
                            );
                            learn_dip = None;
                            health = HealthMonitor::new(settings, None);
                            self.health_status(cal.as_ref(), &health);
                        }
                    }
                    if pushed.is_some() {
                        // The latest judged pose's residuals, for telemetry and `compassd status`.
                        if let Some((field_pct, dip_dev)) = health.last {
                            let round = |v: f64| (v * 100.0).round() / 100.0;
                            self.board.update(|s| {
                                if let Some(b) = s.calibration.as_mut() {
                                    b.field_residual_pct = Some(round(field_pct));
                                    b.dip_deviation_deg = Some(round(dip_dev));
                                }
                            });
                        }
                        if health.state != was {
                            self.health_status(cal.as_ref(), &health);
                        }
                        let plan = match cal.as_ref() {
                            Some(c) => health.plan(t, auto.as_ref(), c, file.as_ref()),
                            None => Plan::Idle,
                        };
                        if let Plan::Write(candidate) = plan {
                            match self
                                .recalibrate(link, &candidate, info.param_schema_version)
                                .await
                            {
                                Some(new) => {
                                    // What serves heading now, as the board says it.
                                    self.board.update(|s| {
                                        if let Some(b) = s.calibration.as_mut() {
                                            b.id.clone_from(&new.id);
                                            b.applied_by =
                                                if new.in_module { "module" } else { "host" };
                                            b.predicted_heading_error_deg =
                                                new.predicted_heading_error_deg;
                                            b.temperature_applied_by = new.temperature_applied_by();
                                            b.temperature_model = new.temperature.as_ref().map(
                                                crate::status_board::describe_temperature_model,
                                            );
                                            b.installation = candidate
                                                .file
                                                .installation
                                                .as_ref()
                                                .map(compassd_core::status::installation_text);
                                        }
                                    });
                                    if estimator.is_some() {
                                        estimator = self.new_estimator(&new);
                                    }
                                    cal = Some(new);
                                    file = Some(candidate.file.clone());
                                    health.written(t, candidate.layer, &candidate.file.id);
                                    self.health_status(cal.as_ref(), &health);
                                }
                                None => health.write_failed(t),
                            }
                        }
                    }
                    // Host-side heading when the module has no calibration of its own, or cannot apply its
                    // temperature model (schema 1): at the module's temperature.
                    // So does the estimator's while the vehicle moves.
                    let serves = last_estimate.filter(estimator_serves);
                    if let Some(c) = cal.as_ref().filter(|c| !c.in_module || serves.is_some()) {
                        if let Some((at, extrapolated)) =
                            c.attitude_at(&sample.accel, &sample.mag, sample.temperature_c)
                        {
                            let mut r =
                                c.report(t, HeadingSource::Host, arrived.into_std(), health.state);
                            if extrapolated.is_some() {
                                r.temperature_c = sample.temperature_c;
                            }
                            r.temperature_extrapolated = extrapolated;
                            r.health_reason = health.reason().map(str::to_owned);
                            r.heading_deg = Some(at.heading_deg);
                            r.roll_deg = Some(at.roll_deg);
                            r.pitch_deg = Some(at.pitch_deg);
                            if let Some(e) = last_estimate.as_ref() {
                                r.heading_deg = Some(e.heading_deg);
                                r.roll_deg = Some(e.roll_deg);
                                r.pitch_deg = Some(e.pitch_deg);
                                r.attitude = said;
                            }
                            r.field_ut = c.field_ut.map(|_| at.field);
                            r.dip_deg = Some(at.dip_deg);
                            r.device_flags = u32::from(s.status.0);
                            widen_for_unswung(&mut r, &health);
                            self.publish(&r);
                        }
                    }
                }
            }
        }
    }

    /// An attitude estimator for the calibration in force: its dip, the declination where the vehicle is, the
    /// calibration's predicted heading error as the heading's own 1σ.
    fn new_estimator(&self, c: &ActiveCalibration) -> Option<AttitudeEstimator> {
        // With the calibration's file, `apply`'s settings (one estimator, one set of numbers): its gravity,
        // the installation's reference dip, its predicted heading error.
        let file = self
            .state
            .current()
            .filter(|f| c.id.as_deref() == Some(f.id.as_str()));
        let s = match file {
            Some(f) => compassd_core::attitude_setup::attitude_settings(&f, self.declination_now()),
            None => {
                // Without a position, normal gravity at 45° (at the configured altitude).
                let location = &self.settings.location;
                let lat = location.position.map_or(45.0, |(lat, _, _)| lat);
                let mut s = AttitudeSettings::road_vehicle(
                    compassd_model::geo::normal_gravity_mps2(lat, location.altitude_m),
                );
                s.dip_deg = c.dip_deg.filter(|d| d.is_finite());
                s.declination_deg = self.declination_now();
                if let Some(p) = c
                    .predicted_heading_error_deg
                    .filter(|p| p.is_finite() && *p >= 0.0)
                {
                    s.base_heading_sigma_deg = p;
                }
                s
            }
        };
        match AttitudeEstimator::new(s) {
            Ok(e) => Some(e),
            Err(e) => {
                tracing::warn!(error = %e, "no attitude estimator: the heading in motion is the plain tilt compensation");
                None
            }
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
        let (_, field_ut, dip_deg) = compassd_core::calsetup::location_field(
            &self.settings.location,
            compassd_core::calsetup::today(),
        );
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

    /// The calibration in force and its health (with why, when unknown or degraded) on the status board, which
    /// tells systemd's STATUS and the control socket.
    fn health_status(&self, cal: Option<&ActiveCalibration>, health: &HealthMonitor) {
        if cal.is_none() {
            return;
        }
        let state = health.state.as_str();
        let reason = health.reason().map(str::to_owned);
        self.board.update(|s| {
            if let Some(c) = s.calibration.as_mut() {
                c.health = state;
                c.health_reason = reason;
            }
        });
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
        match references(&source, compassd_core::health::AUTO_SOURCE) {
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

    /// Writes an automatic recalibration back with the verified procedure of `--calibrate`, and records it in
    /// the state directory. `None` when the write did not put it in force.
    async fn recalibrate(
        &self,
        link: &mut DeviceLink,
        candidate: &Candidate,
        module_schema: u16,
    ) -> Option<ActiveCalibration> {
        let file = &candidate.file;
        let mut c = self.write_verified(link, file, module_schema).await?;
        tracing::info!(
            id = %file.id,
            layer = candidate.layer.as_str(),
            poses = candidate.poses,
            first_pose_t_s = candidate.first_pose_t_s,
            last_pose_t_s = candidate.last_pose_t_s,
            predicted_heading_error_deg = candidate.predicted_heading_error_deg,
            held_out_field_rms_pct = candidate.after.field_rms_pct,
            held_out_dip_rms_deg = candidate.after.dip_rms_deg,
            previous_field_rms_pct = candidate.before.field_rms_pct,
            previous_dip_rms_deg = candidate.before.dip_rms_deg,
            "automatic recalibration written and verified, {}",
            if candidate.layer == Layer::Temperature {
                "from the poses kept over temperature"
            } else {
                "from the poses after the change only"
            }
        );
        c.predicted_heading_error_deg = Some(candidate.predicted_heading_error_deg);
        c.field_ut = Some(candidate.field_ut);
        c.dip_deg = Some(candidate.dip_deg);
        Some(c)
    }

    /// Writes an automatic change (a recalibration, a learnt heading offset) back with the verified procedure
    /// of `--calibrate` and records it in the state directory: the calibration in force after it, or `None`
    /// when the write did not put it in force (said in the log).
    async fn write_verified(
        &self,
        link: &mut DeviceLink,
        file: &CalibrationFile,
        module_schema: u16,
    ) -> Option<ActiveCalibration> {
        // A schema-2 module takes the temperature coefficients too (docs/protocol.md 5.6); a schema-1 module
        // the calibration at its reference temperature, and the host applies the model.
        let image = match file.device_image_v2() {
            Ok(i) => i,
            Err(e) => {
                tracing::warn!(error = %e, "automatic change cannot become a device image; nothing written");
                return None;
            }
        };
        match write_image_v2(link, &image).await {
            Ok(w) => {
                tracing::debug!(id = %file.id, stored_crc = w.stored_crc, "automatic change written and verified");
                if let Err(e) = self.state.save(file) {
                    tracing::warn!(error = %e, "could not save the calibration in the state directory");
                }
                Some(in_force(file, module_schema, self.declination_now()))
            }
            Err(e) => {
                let port = TransportSpec::from(self.settings.device.transport.clone()).to_string();
                tracing::error!(error = %e.on_port(&port), "automatic change write failed");
                None
            }
        }
    }

    /// The heading-offset learner for a calibration whose A is `offset_deg`, rate-limited as every automatic
    /// write is (`health.min_interval_s`).
    fn new_learner(&self, offset_deg: f64) -> HeadingOffsetLearner {
        HeadingOffsetLearner::new(
            HeadingOffsetLearning {
                min_interval_s: self.settings.health.min_interval.as_secs_f64(),
                ..HeadingOffsetLearning::default()
            },
            offset_deg,
        )
    }
}

/// `old` with the heading offset A of `p`, learnt from the GNSS course (its id follows).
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

/// `None` without an installation layer (the learner runs only on a swung calibration).
fn with_heading_offset(
    old: &CalibrationFile,
    p: &HeadingOffsetProposal,
) -> Option<CalibrationFile> {
    let mut section = old.installation.clone()?;
    section.heading_offset_deg = Some(p.offset_deg);
    section.heading_offset_sigma_deg = Some(p.sigma_deg);
    section.heading_offset_source = Some("gnss_course".into());
    Some(old.clone().with_installation(section))
}

/// A heading of an installation never swung is never confident: its σ and the predicted heading error widen by
/// the deviation the vehicle's iron can cause ([`HealthMonitor::unswung_sigma_deg`]).
fn widen_for_unswung(r: &mut HeadingOutput, health: &HealthMonitor) {
    if health.unswung_sigma_deg().is_none() {
        return;
    }
    if let Some(a) = r.attitude.as_mut() {
        a.heading_sigma_deg = health.widened_heading_sigma_deg(a.heading_sigma_deg);
    }
    r.predicted_heading_error_deg =
        Some(health.widened_heading_sigma_deg(r.predicted_heading_error_deg.unwrap_or(0.0)));
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn state_dir_keeps_the_current_calibration_and_its_history() {
        let dir = tempfile::tempdir().unwrap();
        let state = StateDir::open(dir.path()).unwrap();
        assert!(state.current().is_none());
        let file = compassd_core::offline::example_calibration();
        state.save(&file).unwrap();
        assert_eq!(state.current().map(|f| f.id), Some(file.id.clone()));
        let history: Vec<_> = std::fs::read_dir(dir.path().join("history"))
            .unwrap()
            .collect();
        assert_eq!(history.len(), 1);
    }
}
