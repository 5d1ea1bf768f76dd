//! Fleet telemetry: the service's status, health and calibration published to an MQTT broker
//! (`[telemetry] mqtt = "mqtt://host:port"`), so a fleet's compasses can be watched in one place through a
//! broker the operator already runs.
//!
//! Topics, under `compassd/<id>/`: `telemetry.topic_id`, else the module's serial as its DEVICE_INFO gave it,
//! and `host-<hostname>` while no module has answered (that retained status is cleared when the module's
//! topics take over). Every message carries `time_utc` (RFC 3339); `health` is published only while the
//! broker is connected, so none queues up through an outage to arrive stale.
//! - `status` (retained, QoS 1): `{"state":"online", ...}` at connect and when what the service's status
//!   says changes, at most once a second (a change within the second goes out at its end, as the status
//!   then is); `{"state":"offline"}` at shutdown, and as the broker-held last will when the process dies.
//!   Its `calibration` says, when the calibration in force has a temperature model, who applies it
//!   (`temperature_applied_by`: `module` or `host`), whether the module's temperature is outside the
//!   model's range (`temperature_extrapolated`) and that temperature (`temperature_c`, °C, to the whole
//!   degree); both `null` until the first heading.
//! - `health` (QoS 0), every `telemetry.interval_s`: calibration health and why, the latest pose's field
//!   residual (`field_residual_pct`) and dip deviation (`dip_deviation_deg`), link, serving, and how the
//!   heading is made (`heading`: `source` `module`/`host`/`estimator`, `estimator`, `attitude_quality`,
//!   `gnss_aided`, `heading_sigma_deg`; `null` while none is served). `status` carries the same object as of
//!   its latest publication (it is published again when the source, quality or aiding changes, not the 1σ).
//! - `calibration` (QoS 1): the calibration serving heading, each time it changes (the history, as it goes),
//!   with the deviation summary of its installation layer when the state directory holds its file.
//!
//! Publish only: compassd never subscribes, so nothing from the broker can reach the service or the module.
//! TLS (`mqtts://`) is rustls with the Mozilla roots or `telemetry.ca_file`.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use compassd_config::TelemetrySettings;
use rumqttc::{AsyncClient, Event, LastWill, MqttOptions, Packet, QoS, Transport};
use thiserror::Error;
use tokio_util::sync::CancellationToken;

use crate::repeat_log::{Occurrence, RateLimitedLog};
use crate::status_board::{ServiceStatus, StatusBoard};

/// Errors setting telemetry up (at start: the CA file).
#[derive(Debug, Error)]
pub(crate) enum TelemetryError {
    /// `telemetry.ca_file` cannot be read or holds no certificate.
    #[error("telemetry.ca_file {path}: cannot read PEM certificates; give a PEM file of the broker's CA")]
    CaFile {
        /// The file.
        path: std::path::PathBuf,
        /// Why.
        #[source]
        source: rustls_pki_types::pem::Error,
    },
    /// rustls refused the configuration.
    #[error("TLS configuration")]
    Tls(#[source] rustls::Error),
}

/// The topic prefix of a module.
pub(crate) fn topic(serial: &str, leaf: &str) -> String {
    format!("compassd/{serial}/{leaf}")
}

const OFFLINE: &str = r#"{"state":"offline"}"#;

/// The deviation card's summary of the calibration serving heading, when the state directory holds its file
/// with an installation layer: the vehicle's deviation before (coefficients A-E of
/// `δ(ψ) = A + B sin ψ + C cos ψ + D sin 2ψ + E cos 2ψ`, degrees, with 1σ) and the largest 1σ left after.
/// `null` when there is none or the file is not that calibration's (nothing is said that was not measured).
fn deviation_summary(s: &crate::status_board::ServiceStatus) -> serde_json::Value {
    let id = s.calibration.as_ref().and_then(|c| c.id.as_deref());
    let path = std::path::Path::new(&s.state_dir).join("calibration.toml");
    let file = std::fs::read_to_string(path)
        .ok()
        .and_then(|t| compassd_core::calfile::CalibrationFile::from_toml(&t).ok())
        .filter(|f| Some(f.id.as_str()) == id);
    match file.as_ref().and_then(|f| f.installation.as_ref()) {
        Some(inst) => serde_json::json!({
            "method": inst.method,
            "coefficients_before_deg": inst.deviation_before_deg,
            "coefficients_before_sigma_deg": inst.deviation_before_sigma_deg,
            "residual_deviation_sigma_deg": inst.residual_deviation_sigma_deg,
            "stops": inst.poses,
        }),
        None => serde_json::Value::Null,
    }
}

/// The `status` payload.
fn status_payload(s: &ServiceStatus) -> String {
    let mut v = serde_json::json!({
        "state": "online",
        "time_utc": now_utc(),
        "status": s.text(),
        "serving": s.serving(),
        "link": s.link,
        "device": s.device,
        "module": s.module,
        "calibration": s.calibration,
        "true_heading_warning": s.true_heading_warning,
        "heading": s.heading,
    });
    round_numbers(&mut v);
    v.to_string()
}

/// Every non-integer number of a payload rounded to [`DECIMALS`] decimals, as the JSON lines are: the
/// status carried `predicted_heading_error_deg` 0.06200358848452546 (qa6).
fn round_numbers(v: &mut serde_json::Value) {
    match v {
        serde_json::Value::Number(n) if n.is_f64() => {
            if let Some(x) = n.as_f64() {
                let scale = 10f64.powi(DECIMALS);
                // −0.0 + 0.0 is 0.0: no "-0.0" in a payload.
                if let Some(r) = serde_json::Number::from_f64((x * scale).round() / scale + 0.0) {
                    *n = r;
                }
            }
        }
        serde_json::Value::Array(a) => a.iter_mut().for_each(round_numbers),
        serde_json::Value::Object(o) => o.values_mut().for_each(round_numbers),
        _ => {}
    }
}

/// Decimals of the telemetry's numbers: 0.1 m°, 0.0001 % — finer than any figure compassd measures.
const DECIMALS: i32 = 4;

/// The retained status at most this often (a state that flaps is told once a second, not at each flap).
const STATUS_EVERY: Duration = Duration::from_secs(1);

/// What the status says, without its time and the heading's 1σ: published again only when this changes.
fn status_content(s: &ServiceStatus) -> String {
    let mut v: serde_json::Value = serde_json::from_str(&status_payload(s)).unwrap_or_default();
    if let Some(o) = v.as_object_mut() {
        o.remove("time_utc");
        // The 1σ alone is no news (the health topic carries it).
        if let Some(h) = o
            .get_mut("heading")
            .and_then(serde_json::Value::as_object_mut)
        {
            h.remove("heading_sigma_deg");
        }
        // Nor are the latest pose's residuals, new at each judged pose (the health topic carries them).
        if let Some(c) = o
            .get_mut("calibration")
            .and_then(serde_json::Value::as_object_mut)
        {
            c.remove("field_residual_pct");
            c.remove("dip_deviation_deg");
        }
    }
    v.to_string()
}

/// The `health` payload.
fn health_payload(s: &ServiceStatus) -> String {
    let c = s.calibration.as_ref();
    let mut v = serde_json::json!({
        "time_utc": now_utc(),
        "health": c.map(|c| c.health),
        "health_reason": c.and_then(|c| c.health_reason.clone()),
        // The latest judged pose's residuals: |field| against the reference, %; dip against it, degrees.
        "field_residual_pct": c.and_then(|c| c.field_residual_pct),
        "dip_deviation_deg": c.and_then(|c| c.dip_deviation_deg),
        "true_heading_warning": s.true_heading_warning,
        "calibration_id": s.calibration.as_ref().and_then(|c| c.id.clone()),
        "serving": s.serving(),
        "link": s.link,
        "predicted_heading_error_deg": s.calibration.as_ref().and_then(|c| c.predicted_heading_error_deg),
        // How the heading is made now: source, the estimator's quality and aiding, the latest 1σ.
        "heading": s.heading,
    });
    round_numbers(&mut v);
    v.to_string()
}

/// The broker connection's options for `serial`.
fn options(cfg: &TelemetrySettings, serial: &str) -> Result<MqttOptions, TelemetryError> {
    let url = &cfg.broker;
    let mut o = MqttOptions::new(format!("compassd-{serial}"), url.host.clone(), url.port);
    o.set_keep_alive(Duration::from_secs(30));
    o.set_last_will(LastWill::new(
        topic(serial, "status"),
        OFFLINE,
        QoS::AtLeastOnce,
        true,
    ));
    if url.tls {
        o.set_transport(Transport::tls_with_config(
            rumqttc::TlsConfiguration::Rustls(Arc::new(tls_config(cfg)?)),
        ));
    }
    Ok(o)
}

/// rustls with ring, trusting `telemetry.ca_file` or the Mozilla roots.
fn tls_config(cfg: &TelemetrySettings) -> Result<rustls::ClientConfig, TelemetryError> {
    use rustls_pki_types::pem::PemObject as _;
    let mut roots = rustls::RootCertStore::empty();
    match &cfg.ca_file {
        Some(path) => {
            let ca_err = |source| TelemetryError::CaFile {
                path: path.clone(),
                source,
            };
            for cert in rustls_pki_types::CertificateDer::pem_file_iter(path).map_err(ca_err)? {
                let _ = roots.add(cert.map_err(ca_err)?);
            }
            if roots.is_empty() {
                return Err(ca_err(rustls_pki_types::pem::Error::NoItemsFound));
            }
        }
        None => roots.extend(webpki_roots::TLS_SERVER_ROOTS.iter().cloned()),
    }
    // ring, not aws-lc-rs: no cmake/C build on the vehicle PC's toolchain. Its lack of post-quantum key
    // exchange (the deprecation) is acceptable for telemetry that carries no secret.
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    Ok(rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .map_err(TelemetryError::Tls)?
        .with_root_certificates(roots)
        .with_no_client_auth())
}

/// Starts telemetry when it is on (`telemetry.mqtt` set); the task ends after publishing "offline" once
/// `token` is cancelled.
pub(crate) fn start(
    cfg: Option<&TelemetrySettings>,
    board: StatusBoard,
    token: CancellationToken,
) -> Result<Option<tokio::task::JoinHandle<()>>, TelemetryError> {
    let Some(cfg) = cfg else {
        return Ok(None);
    };
    if cfg.broker.tls {
        // Fail at start, not at the first connection, on a bad CA file.
        tls_config(cfg)?;
    }
    let cfg = cfg.clone();
    Ok(Some(tokio::spawn(async move {
        run(cfg, board, token).await;
    })))
}

/// The topics' name: `telemetry.topic_id`, else the module's serial, else (no module yet) `host-<hostname>`.
fn topic_id(cfg: &TelemetrySettings, s: &ServiceStatus) -> String {
    if let Some(id) = &cfg.topic_id {
        return id.clone();
    }
    match &s.module {
        Some(m) => m.serial.clone(),
        None => {
            let host = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap_or_default();
            let host: String = host
                .trim()
                .chars()
                .map(|c| {
                    if c.is_ascii_alphanumeric() || c == '-' || c == '.' {
                        c
                    } else {
                        '_'
                    }
                })
                .collect();
            format!("host-{}", if host.is_empty() { "unknown" } else { &host })
        }
    }
}

async fn run(cfg: TelemetrySettings, board: StatusBoard, token: CancellationToken) {
    let mut changes = board.subscribe();
    // Published from the start, with or without a module: under the module's serial once it answered.
    let mut serial = topic_id(&cfg, &board.get());
    loop {
        let opts = match options(&cfg, &serial) {
            Ok(o) => o,
            Err(e) => {
                tracing::error!(error = %e, "telemetry disabled");
                return;
            }
        };
        let (client, events) = AsyncClient::new(opts, 64);
        // The event loop in a task of its own, polled and nothing else: a poll dropped half-way (as a
        // `select!` with other branches would) drops the connection, and the broker publishes the last will.
        let (connected_tx, mut connected) = tokio::sync::mpsc::unbounded_channel();
        let online = Arc::new(AtomicBool::new(false));
        let mut poller = tokio::spawn(poll_broker(
            events,
            cfg.broker.to_string(),
            topic(&serial, "#"),
            connected_tx,
            online.clone(),
        ));
        let mut publisher = Publisher::new(&client, &serial, online, cfg.interval);
        let next = loop {
            let event = tokio::select! {
                () = token.cancelled() => break None,
                Some(()) = connected.recv() => Wake::Connected,
                () = tokio::time::sleep_until(publisher.status_at()), if publisher.status_due => Wake::StatusDue,
                r = changes.changed() => match r {
                    Ok(()) => Wake::Changed,
                    Err(_) => break None,
                },
                _ = publisher.tick.tick() => Wake::Tick,
            };
            if let Some(id) = publisher.wake(event, &cfg, &board) {
                break Some(id);
            }
        };
        // The host's name gives way to the module's: its retained status is cleared, not left "offline".
        publisher.close(next.is_some() && serial.starts_with("host-") && cfg.topic_id.is_none());
        let _ = client.try_disconnect();
        if tokio::time::timeout(Duration::from_secs(1), &mut poller)
            .await
            .is_err()
        {
            poller.abort();
        }
        match next {
            Some(s) => serial = s,
            None => return,
        }
    }
}

/// What woke the publisher.
enum Wake {
    /// A new connection to the broker.
    Connected,
    /// The status held back by the once-a-second limit is due.
    StatusDue,
    /// The service's status changed.
    Changed,
    /// Time for the health message.
    Tick,
}

/// Publishing under one topic id (one MQTT client): what was published last and what is due.
struct Publisher<'a> {
    client: &'a AsyncClient,
    serial: &'a str,
    /// Whether the broker acknowledged the connection (and it has not dropped since).
    online: Arc<AtomicBool>,
    /// The health message's interval.
    tick: tokio::time::Interval,
    /// The retained status: at each connection, then on a change of what it says, at most once per
    /// STATUS_EVERY (a change inside that second goes out at its end, as the status is then); nothing is
    /// queued while the broker is away (the next connection tells the status as it is then).
    last_status: Option<(tokio::time::Instant, String)>,
    status_due: bool,
    /// The status due goes out even unchanged (a new connection).
    status_forced: bool,
    last_calibration: Option<(Option<String>, &'static str)>,
}

impl<'a> Publisher<'a> {
    fn new(
        client: &'a AsyncClient,
        serial: &'a str,
        online: Arc<AtomicBool>,
        every: Duration,
    ) -> Self {
        Self {
            client,
            serial,
            online,
            tick: tokio::time::interval(every),
            last_status: None,
            status_due: false,
            status_forced: false,
            last_calibration: None,
        }
    }

    /// Never waits: with the broker away, what does not fit the queue is dropped (the status is sent again,
    /// retained, at the next connection).
    fn publish(&self, leaf: &str, qos: QoS, retain: bool, payload: String) {
        let _ = self
            .client
            .try_publish(topic(self.serial, leaf), qos, retain, payload);
    }

    fn online(&self) -> bool {
        self.online.load(Ordering::Relaxed)
    }

    /// When the next status may go out (once per STATUS_EVERY).
    fn status_at(&self) -> tokio::time::Instant {
        self.last_status
            .as_ref()
            .map_or_else(tokio::time::Instant::now, |(at, _)| *at + STATUS_EVERY)
    }

    /// The retained status, when what it says changed (or `force`).
    fn publish_status(&mut self, s: &ServiceStatus, force: bool) {
        let content = status_content(s);
        if force || self.last_status.as_ref().is_none_or(|(_, c)| *c != content) {
            self.publish("status", QoS::AtLeastOnce, true, status_payload(s));
            self.last_status = Some((tokio::time::Instant::now(), content));
        }
    }

    /// Publishes what `event` calls for; `Some(id)` when a module answered, or another one, whose own topics
    /// (and last will) the next client takes.
    fn wake(
        &mut self,
        event: Wake,
        cfg: &TelemetrySettings,
        board: &StatusBoard,
    ) -> Option<String> {
        match event {
            Wake::Connected => {
                // A new connection: the broker is told the status, whatever was published before (within the
                // second's limit).
                if tokio::time::Instant::now() >= self.status_at() {
                    self.publish_status(&board.get(), true);
                } else {
                    self.status_due = true;
                    self.status_forced = true;
                }
            }
            Wake::StatusDue => {
                self.status_due = false;
                if self.online() {
                    self.publish_status(&board.get(), self.status_forced);
                    self.status_forced = false;
                }
            }
            Wake::Changed => return self.changed(cfg, &board.get()),
            Wake::Tick => {
                // Only while connected: health queued through an outage would arrive in a stale burst.
                if self.online() {
                    self.publish(
                        "health",
                        QoS::AtMostOnce,
                        false,
                        health_payload(&board.get()),
                    );
                }
            }
        }
        None
    }

    /// The service's status changed: the status (now, or when the second's limit allows) and a new
    /// calibration.
    fn changed(&mut self, cfg: &TelemetrySettings, s: &ServiceStatus) -> Option<String> {
        let id = topic_id(cfg, s);
        if s.module.is_some() && id != self.serial {
            return Some(id);
        }
        if !self.online() {
            // Not connected: the connection, when it comes, publishes the status as it is then.
        } else if tokio::time::Instant::now() >= self.status_at() {
            self.publish_status(s, false);
        } else {
            self.status_due = true;
        }
        let cal = s.calibration.as_ref().map(|c| (c.id.clone(), c.applied_by));
        if cal.is_some() && cal != self.last_calibration {
            self.last_calibration = cal;
            self.publish(
                "calibration",
                QoS::AtLeastOnce,
                false,
                serde_json::json!({
                    "time_utc": now_utc(),
                    "calibration": s.calibration,
                    "state_dir": s.state_dir,
                    "deviation": deviation_summary(s),
                })
                .to_string(),
            );
        }
        None
    }

    /// The last retained status of this topic id: cleared (`clear`), else offline, given a second to get out
    /// before the clean disconnect.
    fn close(&self, clear: bool) {
        let payload = if clear {
            String::new()
        } else {
            OFFLINE.to_owned()
        };
        self.publish("status", QoS::AtLeastOnce, true, payload);
    }
}

/// Now, UTC, RFC 3339 (`2026-12-18T23:45:00.123Z`): every message says when it was made.
fn now_utc() -> String {
    time::OffsetDateTime::now_utc()
        .format(&time::format_description::well_known::Rfc3339)
        .unwrap_or_default()
}

/// Polls the broker connection until the DISCONNECT is out; reports each CONNACK. rumqttc reconnects at the
/// next poll after an error.
async fn poll_broker(
    mut events: rumqttc::EventLoop,
    broker: String,
    topics: String,
    connected: tokio::sync::mpsc::UnboundedSender<()>,
    online: Arc<std::sync::atomic::AtomicBool>,
) {
    let mut failures = RateLimitedLog::new();
    loop {
        match events.poll().await {
            Ok(Event::Incoming(Packet::ConnAck(_))) => {
                let lost = failures.reset();
                tracing::info!(%broker, %topics, failures_not_logged = lost, "telemetry connected");
                online.store(true, std::sync::atomic::Ordering::Relaxed);
                let _ = connected.send(());
            }
            Ok(Event::Outgoing(rumqttc::Outgoing::Disconnect)) => return,
            Ok(_) => {}
            Err(e) => {
                online.store(false, std::sync::atomic::Ordering::Relaxed);
                match failures.hit(std::time::Instant::now()) {
                    Occurrence::First => {
                        tracing::warn!(%broker, error = %e, "telemetry: broker not reachable; retrying")
                    }
                    Occurrence::Summary { repeated } => {
                        tracing::warn!(%broker, error = %e, attempts = repeated, "telemetry: broker still not reachable")
                    }
                    Occurrence::Quiet => {}
                }
                tokio::time::sleep(Duration::from_secs(2)).await;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The calibration topic's deviation summary: the installation layer of the state directory's file when it
    /// is the calibration serving heading, nothing when it is another one or has no installation.
    #[test]
    #[allow(clippy::unwrap_used)]
    fn the_deviation_summary_is_that_of_the_calibration_in_force_only() {
        use compassd_model::install::{deviation_card, Installation, LocalFieldRef};
        let dir = tempfile::tempdir().unwrap();
        let module = compassd_core::offline::example_calibration();
        let mut inst = Installation::neutral(LocalFieldRef {
            field_ut: 50.0,
            dip_deg: 60.0,
        });
        inst.hard_iron_ut = nalgebra::Vector3::new(0.0, 3.0, 0.0);
        let card = deviation_card(&inst);
        let installed = module.with_installation(
            compassd_core::calfile::InstallationSection::from_estimate(&inst, &card, "swing"),
        );
        crate::service::StateDir::open(dir.path())
            .unwrap()
            .save(&installed)
            .unwrap();
        let board = crate::status_board::StatusBoard::new(
            "/dev/compass0".into(),
            dir.path().display().to_string(),
        );
        let serving = |id: &str| {
            board.update(|s| {
                s.calibration = Some(crate::status_board::CalibrationState {
                    id: Some(id.to_owned()),
                    applied_by: "module",
                    predicted_heading_error_deg: None,
                    health: "ok",
                    health_reason: None,
                    temperature_applied_by: None,
                    temperature_extrapolated: None,
                    temperature_c: None,
                    temperature_model: None,
                    field_residual_pct: None,
                    dip_deviation_deg: None,
                    installation: None,
                });
            });
            deviation_summary(&board.get())
        };
        let summary = serving(&installed.id);
        assert_eq!(summary["method"], "swing");
        // The card of the file in force, as it is.
        assert_eq!(
            summary["coefficients_before_deg"][1].as_f64(),
            Some(card.coefficients_before[1])
        );
        assert!(
            serving("00000000").is_null(),
            "another calibration: nothing said"
        );
        // The health payload says how the heading is made, as the board has it.
        let health: serde_json::Value =
            serde_json::from_str(&health_payload(&board.get())).unwrap();
        assert!(health["heading"].is_null(), "no heading served yet");
        board.update(|s| s.link = crate::status_board::LinkState::Connected);
        let mut r = crate::serve::HeadingOutput::new(
            1.0,
            std::time::SystemTime::now(),
            crate::serve::HeadingSource::Host,
        );
        r.attitude = Some(crate::serve::AttitudeInfo {
            heading_sigma_deg: 1.5,
            pitch_sigma_deg: 0.4,
            roll_sigma_deg: 0.4,
            quality: compassd_model::attitude::AttitudeQuality::Carried,
            dynamic: true,
            gnss_aided: false,
        });
        board.note_heading(crate::status_board::HeadingState::of(&r));
        let s = board.get();
        let health: serde_json::Value = serde_json::from_str(&health_payload(&s)).unwrap();
        assert_eq!(
            health["heading"],
            serde_json::json!({"source": "estimator", "estimator": true, "attitude_quality": "carried",
                "gnss_aided": false, "heading_sigma_deg": 1.5})
        );
        let status: serde_json::Value = serde_json::from_str(&status_payload(&s)).unwrap();
        assert_eq!(status["heading"], health["heading"]);
        // A new pose's residuals alone are no news for the retained status (the hand-held simulator's status
        // went out every second, differing only in them).
        let before = status_content(&s);
        board.update(|s| {
            if let Some(c) = s.calibration.as_mut() {
                c.field_residual_pct = Some(1.2);
                c.dip_deviation_deg = Some(0.4);
            }
        });
        assert_eq!(status_content(&board.get()), before);
        board.update(|s| {
            if let Some(c) = s.calibration.as_mut() {
                c.health = "warn";
            }
        });
        assert_ne!(
            status_content(&board.get()),
            before,
            "a change of health is news"
        );
    }

    #[test]
    fn tls_needs_a_readable_ca_file_and_plain_needs_none() {
        let mut cfg = TelemetrySettings::new(&compassd_config::TelemetryConfig {
            mqtt: "mqtts://127.0.0.1:8883".into(),
            ..compassd_config::TelemetryConfig::default()
        })
        .ok()
        .flatten()
        .unwrap_or_else(|| panic!("a valid broker URL"));
        assert!(tls_config(&cfg).is_ok(), "the Mozilla roots");
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let bad = dir.path().join("ca.pem");
        std::fs::write(&bad, "not a certificate").unwrap_or_else(|e| panic!("{e}"));
        cfg.ca_file = Some(bad);
        let e = tls_config(&cfg).err().map(|e| e.to_string());
        assert!(
            e.as_deref()
                .is_some_and(|e| e.contains("telemetry.ca_file")),
            "{e:?}"
        );
        assert_eq!(topic("1234", "status"), "compassd/1234/status");
    }

    /// qa6: the retained status carried 0.06200358848452546°; numbers are rounded like the JSON lines.
    #[test]
    #[allow(clippy::unwrap_used)]
    fn the_payloads_numbers_are_rounded() {
        let mut v = serde_json::json!({
            "calibration": { "predicted_heading_error_deg": 0.06200358848452546, "pid": 42 },
            "list": [1.234567891, -0.00004],
        });
        round_numbers(&mut v);
        assert_eq!(
            v.to_string(),
            r#"{"calibration":{"pid":42,"predicted_heading_error_deg":0.062},"list":[1.2346,0.0]}"#
        );
    }
}
