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

use compassd_config::{Config, Settings, SettingsError};
use thiserror::Error;
use tokio_util::sync::CancellationToken;

use crate::notify;
use crate::serve::{Outputs, ServeError};
use crate::status_board::StatusBoard;
use compassd_core::calfile::CalibrationFile;
use compassd_core::calsetup::{write_atomic, SetupError};
use compassd_host::transport::TransportSpec;

mod driver;
mod reconnect;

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
/// `installation.antenna_m` as the last reload left it (the estimator's lever arm changes in place).
type AntennaRx = tokio::sync::watch::Receiver<Option<[f64; 3]>>;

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
    // The configuration's second stage: typed, validated once (and again at each reload). Every part reads
    // `settings`; `config` stays only to name the keys a reload changes.
    let settings = Settings::new(&config)?;
    let started = std::time::Instant::now();
    let board = StatusBoard::new(
        transport.to_string(),
        settings.service.state_dir.display().to_string(),
    );
    board.update(|s| s.antenna_declared_m = settings.installation.antenna_m);
    crate::repeat_log::set_interval(settings.service.log_repeat);
    // Telemetry lives across reloads; a reload that changes `[telemetry]` restarts it.
    let telemetry = start_telemetry(&settings, &board, &shutdown);
    #[cfg(unix)]
    let mut hup = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::hangup()).ok();
    let state = StateDir::open(&settings.service.state_dir)?;
    let outputs_token = shutdown.child_token();
    let outputs = Outputs::start(&settings.output, outputs_token.clone())
        .await
        .map_err(ServiceError::Outputs)?;
    let (outputs_tx, outputs_rx) = tokio::sync::watch::channel(std::sync::Arc::new(outputs));
    let control = start_control(&settings, &board, &outputs_rx, started, &shutdown);
    let (antenna_tx, antenna_rx) = tokio::sync::watch::channel(settings.installation.antenna_m);
    // The outputs listen: ready, whether or not the module is there (the service waits for it).
    let _ = notify::ready(&board.get().text());
    let device = start_device(
        transport.clone(),
        &settings,
        state,
        &outputs_rx,
        &antenna_rx,
        &board,
        &shutdown,
    );
    let mut running = Running {
        config,
        settings,
        transport,
        board,
        outputs_tx,
        outputs_rx,
        antenna_tx,
        antenna_rx,
        started,
        device: Some(device),
        control,
        telemetry,
    };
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
        running
            .reload(config_path.as_deref(), overrides.as_ref(), &shutdown)
            .await;
        let _ = notify::ready(&running.board.get().text());
    }
    let _ = notify::stopping();
    if let Some(d) = running.device {
        d.stop().await;
    }
    if let Some(c) = running.control {
        c.stop().await;
    }
    outputs_token.cancel();
    log_output_stats(&running.outputs_tx.borrow());
    if let Some((_, t)) = running.telemetry {
        // It says "offline" before it goes (bounded: a second).
        let _ = t.await;
    }
    Ok(())
}

/// The service's parts as they run, with the configuration they run with.
struct Running {
    config: Config,
    settings: Settings,
    transport: TransportSpec,
    board: StatusBoard,
    outputs_tx: tokio::sync::watch::Sender<std::sync::Arc<Outputs>>,
    outputs_rx: OutputsRx,
    antenna_tx: tokio::sync::watch::Sender<Option<[f64; 3]>>,
    antenna_rx: AntennaRx,
    started: std::time::Instant,
    /// The module link (`None` only while a reload restarts it).
    device: Option<Part>,
    control: Option<Part>,
    telemetry: Option<(CancellationToken, tokio::task::JoinHandle<()>)>,
}

impl Running {
    /// A reload (SIGHUP): the file read again and checked whole before anything running is stopped; only
    /// the parts whose settings changed restart. One that cannot be applied keeps the running configuration
    /// (said in the log).
    async fn reload(
        &mut self,
        config_path: Option<&Path>,
        overrides: Option<&Overrides>,
        shutdown: &CancellationToken,
    ) {
        // The checks every command makes at start (`config check`, `load_config`), the mount's too: a reload
        // took `installation.mount = "Yaw91"` that every other command refused.
        let new = match reload(config_path, overrides) {
            Ok(c) => crate::cmd::check_mount(&c, config_path)
                .map(|()| c)
                // Its text names the file, the key and what to give (and holds its cause already).
                .map_err(|e| e.to_string()),
            Err(why) => Err(chain_text(&why)),
        };
        let new = match new {
            Ok(c) => c,
            Err(why) => {
                tracing::error!("SIGHUP: {why}; keeping the running configuration");
                return;
            }
        };
        let changed = changed_keys(&self.config, &new);
        if changed.is_empty() {
            tracing::info!("SIGHUP: the configuration is unchanged; every output, client and the module link kept");
            return;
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
                return;
            }
        };
        let Some(restarted) = self
            .restart_changed(&new_settings, new_state, shutdown)
            .await
        else {
            return;
        };
        crate::logging::set_format(new_settings.service.log_format);
        crate::repeat_log::set_interval(new_settings.service.log_repeat);
        tracing::info!(
            changed = %changed.join(", "),
            restarted = %if restarted.is_empty() { "nothing".to_owned() } else { restarted.join(", ") },
            "configuration reloaded; what did not change kept running, clients connected"
        );
        self.config = new;
        self.settings = new_settings;
        let (transport, state_dir, antenna) = (
            self.transport.to_string(),
            self.settings.service.state_dir.display().to_string(),
            self.settings.installation.antenna_m,
        );
        self.board.update(|s| {
            s.device = transport;
            s.state_dir = state_dir;
            s.antenna_declared_m = antenna;
        });
    }

    /// Changes the outputs in place and restarts the module link, the control socket and telemetry when
    /// what each reads changed; what was restarted, or `None` when the new outputs cannot start (nothing
    /// changed then).
    async fn restart_changed(
        &mut self,
        new: &Settings,
        new_state: StateDir,
        shutdown: &CancellationToken,
    ) -> Option<Vec<String>> {
        let old = &self.settings;
        // `installation.antenna_m` (and `antenna_at_module`) alone reach the running estimator in place (its
        // lever arm).
        let installation_changed = compassd_config::InstallationPolicy {
            antenna_m: old.installation.antenna_m,
            ..new.installation.clone()
        } != old.installation;
        let device_changed = new.device != old.device
            || new.location != old.location
            || new.health != old.health
            || new.calibration != old.calibration
            || installation_changed
            || new.service.state_dir != old.service.state_dir;
        let mut restarted = Vec::new();
        if new.installation.antenna_m != old.installation.antenna_m {
            self.antenna_tx.send_replace(new.installation.antenna_m);
            if !device_changed {
                restarted.push("the estimator's antenna_m in place".to_owned());
            }
        }
        if new.output != old.output {
            // In place: a listener whose address did not change keeps its clients (gpsd does not reconnect
            // to a TCP source by itself); rates, sentences, talker and limits change at the next line.
            let outputs = std::sync::Arc::clone(&self.outputs_tx.borrow());
            match outputs.reconfigure(&new.output).await {
                Ok(moved) if moved.is_empty() => {
                    restarted.push("nothing of the outputs (changed in place)".to_owned());
                }
                Ok(moved) => restarted.push(format!("outputs {}", moved.join(", "))),
                Err(e) => {
                    tracing::error!(error = %chain_text(&e), "SIGHUP: the new outputs cannot start; keeping the running configuration, every output and client as it was");
                    return None;
                }
            }
        }
        if device_changed {
            // The port is opened exclusively: the old link lets it go first.
            if let Some(device) = self.device.take() {
                device.stop().await;
            }
            self.transport = TransportSpec::from(new.device.transport.clone());
            self.device = Some(start_device(
                self.transport.clone(),
                new,
                new_state,
                &self.outputs_rx,
                &self.antenna_rx,
                &self.board,
                shutdown,
            ));
            restarted.push("module link".to_owned());
        }
        if new.service.control_socket != self.settings.service.control_socket {
            if let Some(c) = self.control.take() {
                c.stop().await;
            }
            self.control =
                start_control(new, &self.board, &self.outputs_rx, self.started, shutdown);
            restarted.push("control socket".to_owned());
        }
        if new.telemetry != self.settings.telemetry {
            if let Some((token, t)) = self.telemetry.take() {
                token.cancel();
                let _ = t.await;
            }
            self.telemetry = start_telemetry(new, &self.board, shutdown);
            restarted.push("telemetry".to_owned());
        }
        Some(restarted)
    }
}

/// The configuration file again, with the command line's options over it, checked.
fn reload(
    path: Option<&Path>,
    overrides: Option<&Overrides>,
) -> Result<Config, compassd_config::ReloadError> {
    compassd_config::reload(path, overrides.map(|o| &**o as &dyn Fn(&mut Config)))
}

/// The wall-clock time a frame that arrived at `arrived` came (now, less how long it waited in the link's
/// queue and the device loop): what the GNSS clock map takes (`ClockMap` keeps the least-delayed sample), so
/// that the service's and `record`'s maps do not depend on how busy each one's loop was.
pub(crate) fn arrival_wall_time(arrived: tokio::time::Instant) -> std::time::SystemTime {
    let now = std::time::SystemTime::now();
    now.checked_sub(arrived.elapsed()).unwrap_or(now)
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
    antenna: &AntennaRx,
    board: &StatusBoard,
    shutdown: &CancellationToken,
) -> Part {
    let token = shutdown.child_token();
    let (c, g, b, o, a) = (
        settings.clone(),
        token.clone(),
        board.clone(),
        outputs.clone(),
        antenna.clone(),
    );
    // With location.source = "gpsd", the field at the vehicle's position follows gpsd's fixes.
    let here = c.location.gpsd.map(|gpsd| {
        let start = c.location.position.map(|(lat, lon, alt)| crate::gpsd::Fix {
            latitude_deg: lat,
            longitude_deg: lon,
            altitude_m: alt,
        });
        let rx = crate::gpsd::follow_position(gpsd, start, g.clone());
        let configured = crate::gpsd::ConfiguredPlace {
            declination_deg: c.location.declination_deg,
            field_ut: c.location.field_ut,
        };
        tokio::spawn(show_position(rx.clone(), configured, b.clone(), g.clone()));
        rx
    });
    let task = tokio::spawn(async move {
        reconnect::serve_device(transport, c, state, o, a, here, b, g).await
    });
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
async fn show_position(
    mut rx: FieldHereRx,
    configured: crate::gpsd::ConfiguredPlace,
    board: StatusBoard,
    shutdown: CancellationToken,
) {
    loop {
        let note = crate::gpsd::position_note(rx.borrow_and_update().as_ref(), configured);
        board.update(|s| s.position = note);
        tokio::select! {
            () = shutdown.cancelled() => return,
            r = rx.changed() => if r.is_err() { return },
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

/// The World Magnetic Model's field at the vehicle's position from gpsd, as it moves.
type FieldHereRx = tokio::sync::watch::Receiver<Option<crate::gpsd::FieldHere>>;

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
