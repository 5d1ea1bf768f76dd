//! `compassd status`: what the running service is doing, asked over its read-only control socket; or, with
//! `--port`/`--hid`, what the module holds — its info, the committed image's CRC-32C and calibration id, and
//! the status flags of one SAMPLE (the command to run when a write-back ended "unknown").

use std::path::{Path, PathBuf};
use std::time::Duration;

use compassd_host::link::{Committed, DeviceEvent, DeviceLink, EventReceiver, LinkError};
use compassd_host::transport::TransportSpec;
use compassd_protocol::{DeviceInfo, SampleStatus, Status, StreamSet};

use compassd_config::Settings;

use super::{connect, DeviceOptions};

/// Options of `compassd status`.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct StatusOptions {
    /// The module (config file; with a port or HID id the module itself is asked).
    pub device: DeviceOptions,
    /// Ask the module itself, not the service.
    pub ask_module: bool,
    /// The service's control socket (else `service.control_socket` of the configuration).
    pub socket: Option<PathBuf>,
    /// One JSON object instead of text.
    pub json: bool,
}

/// Errors asking the service.
#[derive(Debug, thiserror::Error)]
pub(crate) enum ServiceStatusError {
    /// Nothing answers at the socket.
    #[error(
        "no compassd service answers at {path}: is it running (`systemctl status compassd`)? \
         `compassd status --port PATH` asks the module itself"
    )]
    NotRunning {
        /// The socket.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// No socket configured.
    #[error("service.control_socket is \"\" (disabled): give --socket PATH, or ask the module with --port")]
    Disabled,
    /// No service answers at any place the service would have put its socket.
    #[error(
        "no compassd service answers; looked where a service with {config} puts its control socket: {looked}. \
         A service run with another configuration is found with `compassd status --config FILE` (the file it \
         runs with: its service.state_dir and service.control_socket say where), or `--socket PATH` (the path \
         its log gives at start: \"control socket listening\"); `systemctl status compassd` says whether the \
         unit runs; `compassd status --port PATH` asks the module itself"
    )]
    NotFound {
        /// Which configuration the places came from.
        config: String,
        /// Each place and what was there.
        looked: String,
        /// Why the last place that exists did not answer (none when no place exists).
        #[source]
        source: Option<std::io::Error>,
    },
    /// The answer is not the document the service writes.
    #[error("{path}: the answer is not a compassd status document")]
    Garbled {
        /// The socket.
        path: PathBuf,
        /// Why.
        #[source]
        source: serde_json::Error,
    },
}

/// How long to wait for one SAMPLE (its status bits), and for the stream to start.
const SAMPLE_WAIT: Duration = Duration::from_secs(2);

const SAMPLE_FLAGS: [(SampleStatus, &str); 7] = [
    (SampleStatus::ACCEL_SATURATED, "ACCEL_SATURATED"),
    (SampleStatus::MAG_SATURATED, "MAG_SATURATED"),
    (SampleStatus::SET_RESET_FAULT, "SET_RESET_FAULT"),
    (SampleStatus::PARAMS_STAGED, "PARAMS_STAGED"),
    (SampleStatus::CALIBRATION_VALID, "CALIBRATION_VALID"),
    (SampleStatus::SAMPLES_DROPPED, "SAMPLES_DROPPED"),
    (SampleStatus::TEMPERATURE_INVALID, "TEMPERATURE_INVALID"),
];

/// `compassd status`: asks the service (or, with `ask_module`, the module) and prints the answer.
pub(crate) async fn status(a: StatusOptions) -> anyhow::Result<()> {
    if !a.ask_module {
        return service_status(&a).await;
    }
    let (config, _) = super::load_config(&a.device)?;
    let settings = Settings::new(&config)?;
    let spec = TransportSpec::from(settings.device.transport.clone());
    let (mut link, mut events) = connect(&spec, &settings).await?;
    let text = module_status(&mut link, &mut events, &spec.to_string(), a.json).await?;
    // Whether the service can judge this calibration's health: it needs the calibration file by its id.
    let health = match link.read_committed().await {
        Ok(c) => Some(health_reference(
            c.calibration_id,
            &settings.service.state_dir,
        )),
        Err(_) => None,
    };
    link.close().await;
    match (health, a.json) {
        (Some((ok, why)), true) => {
            let mut v: serde_json::Value = serde_json::from_str(&text)?;
            v["service_health_judged"] = serde_json::Value::Bool(ok);
            v["service_health_reason"] = serde_json::Value::String(why);
            println!("{v:#}");
        }
        (Some((_, why)), false) => println!("{text}service health {why}"),
        (None, _) => print!("{text}"),
    }
    Ok(())
}

/// The service's status, found where the service of `--config` puts its control socket (or at `--socket`).
/// A configuration file that is invalid now does not stop the service, which keeps the configuration it
/// started (or last reloaded) with: the file's own `service.state_dir` and `service.control_socket`, where
/// they are valid, else the defaults, say where to look; the answer is printed with a warning naming what
/// is wrong with the file, and the exit is 0. No service answering there: the file's error (exit 78).
async fn service_status(a: &StatusOptions) -> anyhow::Result<()> {
    let (config, config_path, invalid) =
        match super::load_config(&a.device).and_then(|(c, p)| Ok((Settings::new(&c)?, p))) {
            Ok((settings, path)) => (settings, path, None),
            Err(e) => {
                let path = a.device.config.clone().or_else(|| {
                    let p = PathBuf::from(compassd_config::DEFAULT_CONFIG_PATH);
                    p.exists().then_some(p)
                });
                (service_places(path.as_deref()), path, Some(e))
            }
        };
    let found = match a.socket.as_deref() {
        Some(path) => ask_service(path).await,
        None => {
            // Looked for where the service puts it (see `serve::control::socket_candidates`).
            let candidates = crate::serve::control::socket_candidates(
                config.service.control_socket.as_deref(),
                &config.service.state_dir,
            );
            let which = match &config_path {
                Some(p) => format!("the configuration {}", p.display()),
                None => format!(
                    "the default configuration ({} does not exist)",
                    compassd_config::DEFAULT_CONFIG_PATH
                ),
            };
            find_service(&candidates, which).await
        }
    };
    let mut doc = match found {
        Ok(doc) => doc,
        // The file's error says more than where the service was not found.
        Err(e) => return Err(invalid.unwrap_or_else(|| e.into())),
    };
    let warning = invalid.as_ref().map(|e| {
        let file = config_path.as_deref().map_or_else(
            || "the configuration".to_owned(),
            |p| p.display().to_string(),
        );
        invalid_config_warning(&file, &format!("{e:#}"))
    });
    if let Some(w) = &warning {
        eprintln!("warning: {w}");
        // Machine-visible too, in the document (the exit stays 0: the service runs and answered).
        doc["config_warning"] = serde_json::Value::String(w.clone());
    }
    let text = if a.json {
        format!("{doc:#}\n")
    } else {
        service_text(&doc)
    };
    super::devices::print_quietly(&text);
    Ok(())
}

/// What `status` says of a configuration file that is invalid while a service answers: what is wrong, that
/// the service keeps the configuration it runs with, and what to do.
fn invalid_config_warning(file: &str, error: &str) -> String {
    format!(
        "{file} is invalid: {error}. The service below runs on the configuration it last loaded (a reload \
         with this file is refused: its log says \"SIGHUP: ...; keeping the running configuration\"); fix the \
         file (`compassd config check {file}` says what is wrong), then reload the service (`systemctl reload \
         compassd`, or SIGHUP)"
    )
}

/// Where the service of an invalid configuration file puts its control socket: the file's own
/// `service.state_dir` and `service.control_socket` where each is valid on its own, else the defaults.
fn service_places(path: Option<&Path>) -> Settings {
    let service = path
        .and_then(|p| std::fs::read_to_string(p).ok())
        .and_then(|t| t.parse::<toml::Table>().ok())
        .and_then(|mut t| match t.remove("service") {
            Some(toml::Value::Table(s)) => Some(s),
            _ => None,
        })
        .unwrap_or_default();
    let keys = ["state_dir", "control_socket"];
    let settings_with = |keys: &[&str]| -> Option<Settings> {
        let mut table = toml::Table::new();
        for k in keys {
            table.insert((*k).to_owned(), service.get(*k)?.clone());
        }
        let mut doc = toml::Table::new();
        doc.insert("service".to_owned(), toml::Value::Table(table));
        let config = compassd_config::parse(&toml::to_string(&doc).ok()?).ok()?;
        config.validate().ok()?;
        Settings::new(&config).ok()
    };
    settings_with(&keys)
        .or_else(|| settings_with(&keys[..1]))
        .or_else(|| settings_with(&keys[1..]))
        .unwrap_or_default()
}

/// Whether `compassd run` can judge the health of calibration `id` (it needs its file, with the field and dip,
/// in the state directory), and why, with what to do.
fn health_reference(id: u32, state_dir: &std::path::Path) -> (bool, String) {
    let current = state_dir.join("calibration.toml");
    if id == 0 {
        return (
            false,
            "not judged: the module holds factory values; run `compassd --calibrate`".into(),
        );
    }
    let recorded = std::fs::read_to_string(&current)
        .ok()
        .and_then(|t| compassd_core::calfile::CalibrationFile::from_toml(&t).ok());
    match recorded {
        Some(f) if f.id == format!("{id:08x}") && f.conditions.field_ut.is_some() => (
            true,
            format!("judged: calibration {id:08x} is recorded in {}", current.display()),
        ),
        Some(f) if f.id == format!("{id:08x}") => (
            false,
            format!(
                "not judged: calibration {id:08x} was made without the local field; calibrate again with --field-ut or a location"
            ),
        ),
        _ => (
            false,
            format!(
                "not judged: calibration {id:08x} is not recorded in {} (service.state_dir); record it there with `compassd --calibrate` or `compassd write --calibration FILE` and the service's configuration (or their --state-dir), or copy that run's calibration.toml there; a service with another configuration: `compassd status --port PATH --config FILE`",
                state_dir.display()
            ),
        ),
    }
}

/// The first of `candidates` (in the service's order) at which a service answers; or where it looked.
async fn find_service(
    candidates: &[PathBuf],
    config: String,
) -> Result<serde_json::Value, ServiceStatusError> {
    if candidates.is_empty() {
        return Err(ServiceStatusError::Disabled);
    }
    let mut looked = Vec::new();
    let mut last = None;
    for path in candidates {
        match path.try_exists() {
            Ok(true) => {}
            Ok(false) => {
                looked.push(format!("{} (absent)", path.display()));
                continue;
            }
            // A directory this user may not search (the unit's /run/compassd is 0750, group compassd): the
            // socket may be there. Said with its cause, which gives the exit code when nothing else answers.
            Err(source) => {
                looked.push(format!("{} ({source})", path.display()));
                last = Some(source);
                continue;
            }
        }
        match ask_service(path).await {
            Ok(doc) => return Ok(doc),
            // A stale socket, or one not ours to read: said, and the next place tried.
            Err(ServiceStatusError::NotRunning { source, .. }) => {
                looked.push(format!("{} ({source})", path.display()));
                last = Some(source);
            }
            Err(e) => return Err(e),
        }
    }
    // One place only, which exists but does not answer: the plain "not running", with its cause and exit code.
    if let ([path], Some(source)) = (candidates, last.take()) {
        return Err(ServiceStatusError::NotRunning {
            path: path.clone(),
            source,
        });
    }
    Err(ServiceStatusError::NotFound {
        config,
        looked: looked.join(", "),
        source: last,
    })
}

/// The service's status document, read from its control socket.
async fn ask_service(path: &Path) -> Result<serde_json::Value, ServiceStatusError> {
    use tokio::io::AsyncReadExt as _;
    let not_running = |source| ServiceStatusError::NotRunning {
        path: path.to_owned(),
        source,
    };
    let mut stream = tokio::net::UnixStream::connect(path)
        .await
        .map_err(not_running)?;
    let mut text = String::new();
    tokio::time::timeout(Duration::from_secs(5), stream.read_to_string(&mut text))
        .await
        .map_err(|_| not_running(std::io::ErrorKind::TimedOut.into()))?
        .map_err(not_running)?;
    serde_json::from_str(&text).map_err(|source| ServiceStatusError::Garbled {
        path: path.to_owned(),
        source,
    })
}

/// The installation of the calibration serving (`id`), when the state directory's file is that calibration and
/// has one: the mount, the heading offset A with its source, and the residual deviation.
fn installation_line(state_dir: &std::path::Path, id: &str) -> Option<String> {
    let text = std::fs::read_to_string(state_dir.join("calibration.toml")).ok()?;
    let file = compassd_core::calfile::CalibrationFile::from_toml(&text).ok()?;
    if file.id != id {
        return None;
    }
    let inst = file.installation.as_ref()?;
    Some(format!(
        "installation  mount {}, heading offset A {}, residual deviation {:.2}° (largest 1σ), {} stops ({})",
        inst.mount(),
        inst.heading_offset_text(),
        inst.residual_deviation_sigma_deg,
        inst.poses,
        inst.method
    ))
}

/// How the heading is made, from the document's `heading` (the status board's [`HeadingState`]):
/// `heading       estimator (gnss_aided, GNSS-aided), 1σ 1.25°`; nothing while no heading is served.
///
/// [`HeadingState`]: crate::status_board::HeadingState
fn heading_line(h: &serde_json::Value) -> Option<String> {
    let source = h["source"].as_str()?;
    let made = match source {
        "module" => "the module's own tilt-compensated HEADING",
        "host" => "compassd's correction, each sample's own tilt compensation",
        "estimator" => "the attitude estimator",
        other => other,
    };
    let mut t = format!("heading       {source}: {made}");
    if let Some(q) = h["attitude_quality"].as_str() {
        let aided = if h["gnss_aided"].as_bool() == Some(true) {
            "GNSS-aided"
        } else {
            "no GNSS aiding"
        };
        t += &format!(" (estimator {q}, {aided})");
    }
    if let Some(s) = h["heading_sigma_deg"].as_f64() {
        t += &format!(", 1σ {s:.2}°");
        // THS's rule, for the estimator's heading and the plain one alike.
        let limit = compassd_core::output::nmea::THS_VALID_SIGMA_DEG;
        if s > limit {
            t += &format!(" (not valid: above {limit:.0}°, NMEA THS mode V)");
        }
    }
    Some(t)
}

/// The estimator's GNSS antenna offset when not declared, from the document's `antenna`
/// ([`compassd_core::status::AntennaState`]); nothing when it is declared or not estimated.
fn antenna_line(a: &serde_json::Value) -> Option<String> {
    let three = |v: &serde_json::Value| -> Option<[f64; 3]> {
        let v = v.as_array()?;
        Some([
            v.first()?.as_f64()?,
            v.get(1)?.as_f64()?,
            v.get(2)?.as_f64()?,
        ])
    };
    let state = compassd_core::status::AntennaState {
        antenna_m: three(&a["antenna_m"])?,
        antenna_sigma_m: three(&a["antenna_sigma_m"])?,
    };
    Some(format!(
        "antenna       GNSS antenna from the module (estimated, not declared): {}; declare it as \
         installation.antenna_m when it is known",
        state.text()
    ))
}

/// A latency percentile given as its histogram bucket's upper bound `upper_us` (quarter-octave buckets, see
/// the server's histogram), capped at the largest value measured: `27554-32767 µs`.
fn latency_bucket_text(upper_us: u64, max_us: u64) -> String {
    let hi = upper_us.min(max_us);
    // The bucket below ends at upper / 2^¼ (rounded up there): this one starts just above it.
    let lo = ((upper_us as f64 + 1.0) / 2f64.powf(0.25)).floor() as u64;
    if lo >= hi {
        format!("{hi} µs")
    } else {
        format!("{lo}-{hi} µs")
    }
}

/// The service's status document as text; a value the service did not give is "unknown".
fn service_text(d: &serde_json::Value) -> String {
    use std::fmt::Write as _;
    let s = |v: &serde_json::Value| match v {
        serde_json::Value::String(t) => t.clone(),
        serde_json::Value::Null => "unknown".to_owned(),
        other => other.to_string(),
    };
    let mut out = String::new();
    macro_rules! line {
        ($($t:tt)*) => {{ let _ = writeln!(out, $($t)*); }};
    }
    let svc = &d["service"];
    line!(
        "service       pid {}, up {} s, compassd {}",
        s(&svc["pid"]),
        s(&svc["uptime_s"]),
        s(&svc["version"])
    );
    // The service's one-line status (systemd's STATUS) carries the no-true-heading warning too; here the
    // warning has a line of its own, so the status line is shown without it (qa6: said twice).
    let warning = d["true_heading_warning"].as_str();
    let status = s(&svc["status"]);
    let status = match warning {
        Some(w) => status.replace(&format!("; {w}"), ""),
        None => status,
    };
    line!("status        {status}");
    if let Some(w) = warning {
        line!("warning       {w}");
    }
    line!("device        {}: link {}", s(&d["device"]), s(&d["link"]));
    let m = &d["module"];
    if m.is_null() {
        line!("module        not connected");
    } else {
        line!(
            "module        {}, serial {}, firmware {}",
            s(&m["model"]),
            s(&m["serial"]),
            s(&m["firmware"])
        );
    }
    let c = &d["calibration"];
    if c.is_null() {
        line!(
            "calibration   none serving (state directory {})",
            s(&d["state_dir"])
        );
    } else {
        let err = c["predicted_heading_error_deg"]
            .as_f64()
            .map_or("unknown".to_owned(), |e| format!("{e:.2}°"));
        // Who applies the temperature model, and whether the temperature is outside its range, when it has one.
        let knows = c["temperature_model"]
            .as_str()
            .map(|k| format!(" ({k})"))
            .unwrap_or_default();
        let temperature = match (
            c["temperature_applied_by"].as_str(),
            c["temperature_extrapolated"].as_bool(),
        ) {
            (Some(by), Some(true)) => format!(
                ", temperature model{knows} applied by the {by}, outside its range (extrapolated)"
            ),
            (Some(by), _) => format!(", temperature model{knows} applied by the {by}"),
            (None, _) => String::new(),
        };
        line!(
            "calibration   {} (applied by the {}{temperature}), predicted heading error {err}, health {}",
            s(&c["id"]),
            s(&c["applied_by"]),
            s(&c["health"])
        );
        if let (Some(dir), Some(id)) = (d["state_dir"].as_str(), c["id"].as_str()) {
            if let Some(text) = installation_line(std::path::Path::new(dir), id) {
                line!("{text}");
            }
        }
    }
    if let Some(text) = heading_line(&d["heading"]) {
        line!("{text}");
    }
    if let Some(text) = antenna_line(&d["antenna"]) {
        line!("{text}");
    } else if let Some(declared) = d.get("antenna_declared_m") {
        // Declared, or not declared and no estimate yet (a service older than the key says neither).
        let r = declared.as_array().and_then(|v| {
            Some([
                v.first()?.as_f64()?,
                v.get(1)?.as_f64()?,
                v.get(2)?.as_f64()?,
            ])
        });
        let text = compassd_core::status::antenna_declaration_text(r);
        if r.is_some() {
            line!("antenna       GNSS antenna {text}");
        } else {
            line!("antenna       GNSS antenna {text}; no estimate yet");
        }
    }
    if let Some(since) = d["course_mismatch"]["since_device_s"].as_f64() {
        let state = compassd_core::status::CourseMismatchState {
            since_device_s: since,
        };
        line!("course        {}", state.text());
    }
    if let Some(outputs) = d["outputs"].as_object() {
        for (name, o) in outputs {
            if name == "nmea_udp" {
                line!(
                    "output        {name} to {}: {} datagrams sent, {} send errors",
                    s(&o["destination"]),
                    s(&o["datagrams"]),
                    s(&o["errors"])
                );
            } else {
                line!(
                    "output        {name} {}: {} clients",
                    s(&o["address"]),
                    s(&o["clients"])
                );
            }
        }
    }
    let k = &d["counters"];
    line!(
        "clients       {} accepted, {} refused (too many), {} disconnected as too slow, {} lines lost behind",
        s(&k["accepted"]),
        s(&k["refused"]),
        s(&k["slow_disconnects"]),
        s(&k["lagged_messages"])
    );
    let l = &d["latency_us"];
    if l["samples"].as_u64().unwrap_or(0) == 0 {
        line!("latency       no line sent yet");
    } else {
        // The percentiles are the upper bounds of quarter-octave histogram buckets: said as the bucket (a
        // bare 32767 µs read as a capped value), never above the largest value measured.
        let bound = |v: &serde_json::Value| match (v.as_u64(), l["max"].as_u64()) {
            (Some(p), Some(m)) => latency_bucket_text(p, m),
            _ => format!("{} µs", s(v)),
        };
        line!(
            "latency       p50 {}, p99 {}, max {} µs over {} lines (frame arrival to socket)",
            bound(&l["p50"]),
            bound(&l["p99"]),
            s(&l["max"]),
            s(&l["samples"])
        );
    }
    out
}

/// What the module holds, as `compassd status` prints it (text, or one JSON object with `json`): DEVICE_INFO
/// (after the compatibility check), the committed bank's CRC-32C, calibration id and declination, the
/// module's STATUS (asked for with a STATUS_REQUEST from a protocol-1.2 module, so its error flags are always
/// known; from an older one only if it sends one while connected), and the status bits of one SAMPLE (the
/// SAMPLE stream is started at the current rate and stopped again).
pub async fn module_status(
    link: &mut DeviceLink,
    events: &mut EventReceiver,
    port: &str,
    json: bool,
) -> Result<String, LinkError> {
    let reading = ModuleReading::read(link, events).await?;
    Ok(if json {
        reading.json(port)
    } else {
        reading.text(port)
    })
}

/// What was read from the module for `compassd status`.
struct ModuleReading {
    info: DeviceInfo,
    committed: Committed,
    /// The STATUS a 1.2 module answered to STATUS_REQUEST; `None` from a 1.0 or 1.1 module.
    asked: Option<Status>,
    /// The asked STATUS, else one the module sent while the SAMPLE was awaited.
    device_status: Option<Status>,
    /// The status bits of one SAMPLE; `None` when none came within [`SAMPLE_WAIT`].
    flags: Option<SampleStatus>,
}

impl ModuleReading {
    async fn read(link: &mut DeviceLink, events: &mut EventReceiver) -> Result<Self, LinkError> {
        let info = link.device_info_compatible().await?;
        let committed = link.read_committed().await?;
        // 1.2: the module's error flags now (issue 22, item 5); `None` from a 1.0 or 1.1 module.
        let asked = link.status().await?;
        // One SAMPLE for its status bits: start the stream at the module's current rate (0 = keep), stop it after.
        let mut flags: Option<SampleStatus> = None;
        let mut device_status = asked;
        if link.start_stream(StreamSet::SAMPLE, 0).await.is_ok() {
            let _ = tokio::time::timeout(SAMPLE_WAIT, async {
                while let Some(e) = events.recv().await {
                    match e {
                        DeviceEvent::Sample(s, _) => {
                            flags = Some(s.status);
                            return;
                        }
                        DeviceEvent::Status(s) if asked.is_none() => device_status = Some(s),
                        DeviceEvent::Status(_) => {}
                        DeviceEvent::Closed(_) => return,
                        DeviceEvent::Heading(..) => {}
                    }
                }
            })
            .await;
            let _ = link.stop_stream().await;
        }
        Ok(Self {
            info,
            committed,
            asked,
            device_status,
            flags,
        })
    }

    fn model(&self) -> &str {
        self.info.model_str().unwrap_or("?")
    }

    fn firmware(&self) -> String {
        let f = &self.info.firmware;
        format!("{}.{}.{}", f.major, f.minor, f.patch)
    }

    /// The output rates the module announces, Hz (`None` from a 1.0 module).
    fn rates(&self) -> Option<Vec<u16>> {
        self.info
            .supported_rates
            .filter(|r| !r.is_empty())
            .map(|r| r.iter_hz().collect())
    }

    /// The names of the SAMPLE status bits set.
    fn flag_names(&self) -> Option<Vec<&'static str>> {
        self.flags.map(|f| {
            SAMPLE_FLAGS
                .iter()
                .filter(|(bit, _)| f.contains(*bit))
                .map(|(_, name)| *name)
                .collect()
        })
    }

    fn json(&self, port: &str) -> String {
        let (info, committed) = (&self.info, &self.committed);
        let v = serde_json::json!({
            "port": port,
            "model": self.model(),
            "serial": info.serial,
            "firmware": self.firmware(),
            "protocol": info.protocol_version.to_string(),
            "param_schema": info.param_schema_version,
            "param_count": info.param_count,
            "supported_rates_hz": self.rates(),
            "accel_counts_per_ms2": info.accel_counts_per_ms2,
            "mag_counts_per_ut": info.mag_counts_per_ut,
            "committed_crc32c": format!("{:08x}", committed.crc),
            "calibration_id": format!("{:08x}", committed.calibration_id),
            "factory_values": committed.calibration_id == 0,
            "declination_deg": committed.image.declination_deg(),
            "sample_status_bits": self.flags.map(|f| f.0),
            "sample_status": self.flag_names(),
            "device_error": self.device_status.map(|s| format!("{:?}", s.error)),
            "device_status_asked": self.asked.is_some(),
        });
        format!("{v:#}\n")
    }

    fn text(&self, port: &str) -> String {
        use std::fmt::Write as _;
        let (info, committed) = (&self.info, &self.committed);
        let mut out = String::new();
        // Writing to a String cannot fail.
        macro_rules! line {
            ($($t:tt)*) => {{ let _ = writeln!(out, $($t)*); }};
        }
        line!("port          {port}");
        line!(
            "module        {}, serial {} (0x{:08x}), firmware {}",
            self.model(),
            info.serial,
            info.serial,
            self.firmware()
        );
        line!(
            "protocol      {}, parameter schema {}, {} parameters (compatible)",
            info.protocol_version,
            info.param_schema_version,
            info.param_count
        );
        match self.rates() {
            Some(r) => line!(
                "rates         {} Hz",
                r.iter().map(u16::to_string).collect::<Vec<_>>().join(", ")
            ),
            None => {
                line!("rates         unknown (the module does not announce them: protocol 1.0)")
            }
        }
        line!(
            "sensitivity   accelerometer {} counts/(m/s²), magnetometer {} counts/µT (nominal)",
            info.accel_counts_per_ms2,
            info.mag_counts_per_ut
        );
        line!(
            "committed     CRC-32C {:08x}, calibration id {:08x}{}",
            committed.crc,
            committed.calibration_id,
            match (
                committed.calibration_id,
                self.device_status.map(|s| s.error)
            ) {
                (0, Some(compassd_protocol::DeviceError::ParamStoreCorrupt)) => {
                    " (factory values: the module's parameter store is corrupt, run `compassd --calibrate`)"
                }
                (0, _) => " (factory values)",
                _ => "",
            }
        );
        match committed.image.declination_deg() {
            Some(d) => line!("declination   {d:.2}° east (committed)"),
            None => line!("declination   unknown (committed NaN: no true heading)"),
        }
        match self.flag_names() {
            Some(names) if names.is_empty() => line!("sample status none set"),
            Some(names) => line!("sample status {}", names.join(", ")),
            None => line!(
                "sample status not available (no SAMPLE within {} s)",
                SAMPLE_WAIT.as_secs()
            ),
        }
        match self.device_status {
            Some(s) => line!(
                "device        {}, up {} s, {} frames received, {} with bad CRC",
                // "error None" read as a missing value: say "no error".
                match s.error {
                    compassd_protocol::DeviceError::None => "no error".to_owned(),
                    e => format!("error {e:?}"),
                },
                s.uptime_s,
                s.rx_frames_ok,
                s.rx_bad_crc
            ),
            None => line!(
                "device        error unknown (a protocol {} module cannot be asked for STATUS and sent none while connected; it sends one every 10 s)",
                info.protocol_version
            ),
        }
        out
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    /// `status` says whether the service can judge the module's calibration, and what to do when it cannot.
    #[test]
    fn status_says_whether_the_service_can_judge_health() {
        let dir = tempfile::tempdir().unwrap();
        let (ok, why) = health_reference(0, dir.path());
        assert!(!ok && why.contains("--calibrate"), "{why}");
        let file = compassd_core::offline::example_calibration();
        let id = u32::from_str_radix(&file.id, 16).unwrap();
        let (ok, why) = health_reference(id, dir.path());
        assert!(!ok && why.contains("not recorded"), "{why}");
        // A calibration put in force by `write` (or recorded in another --state-dir) is recorded by `write`
        // too, and the service's own state directory is the one of `--config`: the advice names both.
        assert!(
            why.contains("compassd write --calibration") && why.contains("--config FILE"),
            "{why}"
        );
        crate::service::StateDir::open(dir.path())
            .unwrap()
            .save(&file)
            .unwrap();
        let (ok, why) = health_reference(id, dir.path());
        assert!(ok, "{why}");
    }

    /// An invalid configuration file still says where its service's socket is: its own `service.state_dir`
    /// and `service.control_socket` where each is valid, else the defaults.
    #[test]
    fn an_invalid_file_still_says_where_the_service_is() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("compassd.toml");
        let places = |text: &str| {
            std::fs::write(&file, text).unwrap();
            let s = service_places(Some(&file));
            (s.service.state_dir, s.service.control_socket)
        };
        let defaults = Settings::default().service;
        assert_eq!(
            places("[output]\nnmea_tcp = \"nowhere\"\n[service]\nstate_dir = \"/srv/c\"\ncontrol_socket = \"/srv/c.sock\"\n"),
            (PathBuf::from("/srv/c"), Some(PathBuf::from("/srv/c.sock")))
        );
        // The socket's path invalid (relative): the state directory kept, the default socket.
        assert_eq!(
            places("[service]\nstate_dir = \"/srv/c\"\ncontrol_socket = \"c.sock\"\n"),
            (PathBuf::from("/srv/c"), defaults.control_socket.clone())
        );
        assert_eq!(
            places("[service]\nstate_dir = 3\ncontrol_socket = \"\"\n"),
            (defaults.state_dir.clone(), None)
        );
        // Not TOML at all: the defaults.
        assert_eq!(
            places("[service\nstate_dir = \"/srv/c\""),
            (defaults.state_dir, defaults.control_socket)
        );
    }

    /// A percentile is a histogram bucket's upper bound: shown no higher than the largest latency measured
    /// (it read "p99 ≤ 90 µs, max 80 µs"); the no-true-heading warning gets a line of its own.
    #[test]
    fn latency_percentiles_never_exceed_the_maximum() {
        let d = serde_json::json!({
            "latency_us": { "samples": 10, "p50": 64, "p99": 90, "max": 80 },
            "true_heading_warning": "no true heading: …",
        });
        let text = service_text(&d);
        assert!(
            text.contains("latency       p50 54-64 µs, p99 76-80 µs, max 80 µs over 10 lines"),
            "{text}"
        );
        assert!(text.contains("warning       no true heading: …"), "{text}");
    }

    /// qa6: "p50 ≤ 32767 µs" read as a capped value; the bucket is said. The no-true-heading warning, which
    /// the service's status line carries too, is said once: on its own line.
    #[test]
    fn a_percentile_is_said_as_its_bucket_and_a_warning_once() {
        let d = serde_json::json!({
            "service": { "status": "serving heading (calibration 1a2b3c4d); no true heading: gpsd has given no fix" },
            "latency_us": { "samples": 10, "p50": 32767, "p99": 32767, "max": 40000 },
            "true_heading_warning": "no true heading: gpsd has given no fix",
        });
        let text = service_text(&d);
        assert!(text.contains("p50 27554-32767 µs"), "{text}");
        assert_eq!(text.matches("no true heading").count(), 1, "{text}");
        assert!(
            text.contains("status        serving heading (calibration 1a2b3c4d)\n")
                && text.contains("warning       no true heading: gpsd has given no fix"),
            "{text}"
        );
    }

    /// The calibration line says who applies the temperature model and when it extrapolates.
    #[test]
    fn the_calibration_line_says_who_applies_the_temperature_model() {
        let d = serde_json::json!({
            "calibration": {
                "id": "1a2b3c4d", "applied_by": "host", "predicted_heading_error_deg": 0.2,
                "health": "ok", "temperature_applied_by": "host", "temperature_extrapolated": true,
                "temperature_model": "8 of 12 coefficients fitted, -10.0 to 50.0 °C"
            }
        });
        let text = service_text(&d);
        assert!(
            text.contains(
                "calibration   1a2b3c4d (applied by the host, temperature model (8 of 12 coefficients fitted, \
                 -10.0 to 50.0 °C) applied by the host, outside its range (extrapolated)), predicted heading error \
                 0.20°, health ok"
            ),
            "{text}"
        );
        let d = serde_json::json!({"calibration": {"id": "1a2b3c4d", "applied_by": "module", "health": "ok"}});
        assert!(
            service_text(&d).contains("(applied by the module), predicted heading error unknown")
        );
        assert!(
            !service_text(&d).contains("heading       "),
            "no heading served: no line"
        );
        // How the heading is made: the estimator's state and 1σ as the board has them.
        let d = serde_json::json!({"heading": {"source": "estimator", "estimator": true,
            "attitude_quality": "gnss_aided", "gnss_aided": true, "heading_sigma_deg": 1.25}});
        let text = service_text(&d);
        assert!(
            text.contains("heading       estimator: the attitude estimator (estimator gnss_aided, GNSS-aided), 1σ 1.25°"),
            "{text}"
        );
        let d = serde_json::json!({"heading": {"source": "module", "estimator": true,
            "attitude_quality": "still", "gnss_aided": false, "heading_sigma_deg": 0.3}});
        assert!(service_text(&d).contains(
            "heading       module: the module's own tilt-compensated HEADING (estimator still, no GNSS aiding), 1σ 0.30°"
        ));
        assert!(!service_text(&d).contains("not valid"));
        assert!(
            !service_text(&d).contains("antenna       "),
            "none estimated"
        );
        let d = serde_json::json!({"antenna": {"antenna_m": [0.95, -0.02, -1.1],
            "antenna_sigma_m": [0.2, 0.3, 1.5]}});
        let text = service_text(&d);
        assert!(
            text.contains("antenna       GNSS antenna from the module (estimated, not declared): +0.95, -0.02, \
                 -1.10 m (forward, starboard, down) ± 0.20, 0.30, 1.50 m (1σ)"),
            "{text}"
        );
        assert!(!text.contains("course        "), "{text}");
        // Declared (`installation.antenna_m`, `antenna_at_module`): what the service was told; not declared and
        // nothing estimated yet: said so; a service without the key: nothing.
        for (declared, said) in [
            (
                serde_json::json!([0.0, 0.0, 0.0]),
                "antenna       GNSS antenna declared at the module\n",
            ),
            (
                serde_json::json!([-1.2, 0.0, -1.0]),
                "antenna       GNSS antenna declared -1.2, 0, -1 m (forward, starboard, down)\n",
            ),
            (
                serde_json::Value::Null,
                "antenna       GNSS antenna estimated (not declared); no estimate yet",
            ),
        ] {
            let text = service_text(&serde_json::json!({ "antenna_declared_m": declared }));
            assert!(text.contains(said), "{text}");
        }
        assert!(!service_text(&serde_json::json!({})).contains("antenna       "));
        // The estimator's GNSS course check said a disagreement: its start and what to do.
        let d = serde_json::json!({"course_mismatch": {"since_device_s": 122.4}});
        let text = service_text(&d);
        assert!(
            text.contains("course        since device time 122.4 s, the GNSS course disagrees with the heading")
                && text.contains("`compassd swing --mount NAME`"),
            "{text}"
        );
        // A plain heading whose 1σ is above THS's limit says so as the estimator's would.
        let d = serde_json::json!({"heading": {"source": "host", "estimator": false,
            "attitude_quality": null, "gnss_aided": null, "heading_sigma_deg": 7.46}});
        let text = service_text(&d);
        assert!(
            text.contains("each sample's own tilt compensation, 1σ 7.46° (not valid: above 5°, NMEA THS mode V)"),
            "{text}"
        );
    }
}
