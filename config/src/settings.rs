//! The configuration's second stage (ripgrep's LowArgs → HiArgs): the file, with the command line's
//! overrides already applied to it, becomes one validated, typed value once, at start and at each reload.
//! Durations are [`Duration`]s, counts are `usize`, the sample rate is the protocol's `u16`, an endpoint that
//! is off is `None`, the broker URL is parsed: a key reaches its user in two hops (file → [`Settings`] →
//! user). What stays with the user is what only the user knows (the NMEA talker's type, the mount's
//! parsing in the model, the server's semaphore bound). The service and every command take a [`Settings`];
//! [`Config`] is the file's image: where the command line's overrides are applied and checked, what
//! `compassd config` prints, and what names the keys a reload changed.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use thiserror::Error;

use crate::schema::{
    CalibrationConfig, Config, DeviceConfig, HealthConfig, HealthMode, LocationConfig,
    LocationSource, LogFormat, MqttUrl, OutputConfig, ServiceConfig, TelemetryConfig, Transport,
    VehicleKind,
};

/// A configuration that passed the file's rules but cannot become settings (one built in code, or rules and
/// settings disagreeing).
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum SettingsError {
    /// `device.sample_rate_hz` does not fit the protocol's rate field.
    #[error(transparent)]
    Rate(#[from] RateError),
    /// `telemetry.mqtt` is not a broker URL.
    #[error("telemetry.mqtt = {url:?} is not a broker URL: give \"mqtt://host:port\" or \"mqtts://host:port\", or \"\" to disable telemetry")]
    BrokerUrl {
        /// The value given.
        url: String,
    },
}

/// `device.sample_rate_hz` does not fit the protocol's rate field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Error)]
#[error("device.sample_rate_hz = {0} is not a rate the module accepts: give 1 to 1000 Hz")]
pub struct RateError(pub u32);

/// The validated settings of a configuration: what the service and the commands read.
#[derive(Debug, Clone, PartialEq)]
pub struct Settings {
    /// `[device]`: the transport, the rate and the link's timing.
    pub device: DeviceSettings,
    /// `[location]`.
    pub location: LocationSettings,
    /// `[calibration]`.
    pub calibration: CalibrationPolicy,
    /// `[health]`.
    pub health: HealthPolicy,
    /// `[output]`.
    pub output: OutputSettings,
    /// `[service]`.
    pub service: ServiceSettings,
    /// `[telemetry]`: `None` when `telemetry.mqtt` is `""`.
    pub telemetry: Option<TelemetrySettings>,
    /// `[installation]`.
    pub installation: InstallationPolicy,
}

impl Settings {
    /// The settings of `config` (already checked by [`crate::parse`]'s rules or [`Config::validate`]).
    ///
    /// # Errors
    /// A sample rate the protocol cannot carry, a broker URL that does not parse.
    pub fn new(config: &Config) -> Result<Self, SettingsError> {
        Ok(Self {
            device: DeviceSettings::new(&config.device)?,
            location: LocationSettings::new(&config.location),
            calibration: CalibrationPolicy::new(&config.calibration),
            health: HealthPolicy::new(&config.health),
            output: OutputSettings::new(&config.output),
            service: ServiceSettings::new(&config.service),
            telemetry: TelemetrySettings::new(&config.telemetry)?,
            installation: InstallationPolicy {
                mount: config.installation.mount.clone(),
                vehicle: config.installation.vehicle,
                antenna_m: config.installation.antenna(),
            },
        })
    }
}

impl Default for Settings {
    /// The settings of an empty file.
    fn default() -> Self {
        // The defaults' rate (100 Hz) fits, and their telemetry is off: this cannot fail.
        Self::new(&Config::default()).unwrap_or_else(|_| unreachable!("the defaults are valid"))
    }
}

/// `[device]`: the transport, the sample rate as the protocol carries it and the link's timing.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DeviceSettings {
    /// `hid`, else `port` at `baud`, else [`crate::DEFAULT_PORT`].
    pub transport: Transport,
    /// `baud`: the serial rate (also what a silent port's diagnosis names).
    pub baud: u32,
    /// `sample_rate_hz`, 1 ..= 1000 Hz.
    pub sample_rate_hz: u16,
    /// The link's timing.
    pub timing: LinkTiming,
}

impl DeviceSettings {
    /// The settings of a `[device]` table.
    ///
    /// # Errors
    /// A sample rate the protocol cannot carry (the file's rule allows 1 ..= 1000 Hz; this refuses rather than
    /// clamps).
    pub fn new(d: &DeviceConfig) -> Result<Self, RateError> {
        let sample_rate_hz = u16::try_from(d.sample_rate_hz)
            .ok()
            .filter(|r| *r >= 1)
            .ok_or(RateError(d.sample_rate_hz))?;
        Ok(Self {
            transport: d.transport(),
            baud: d.baud,
            sample_rate_hz,
            timing: LinkTiming::new(d),
        })
    }
}

/// `[location]`: where the compass is and where the position comes from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LocationSettings {
    /// `(latitude_deg, longitude_deg, altitude_m)` when both coordinates are configured.
    pub position: Option<(f64, f64, f64)>,
    /// `altitude_m`, also without a position (normal gravity's height).
    pub altitude_m: f64,
    /// `field_ut`: the local total field, µT, over the World Magnetic Model's.
    pub field_ut: Option<f64>,
    /// `declination_deg`, east positive, over the World Magnetic Model's.
    pub declination_deg: Option<f64>,
    /// gpsd's address when `source = "gpsd"`; `None` when the position is the configured one.
    pub gpsd: Option<SocketAddr>,
}

impl LocationSettings {
    /// The settings of a `[location]` table.
    pub fn new(l: &LocationConfig) -> Self {
        Self {
            position: l.position(),
            altitude_m: l.altitude_m,
            field_ut: l.field_ut,
            declination_deg: l.declination_deg,
            gpsd: (l.source == LocationSource::Gpsd).then_some(l.gpsd),
        }
    }
}

impl Default for LocationSettings {
    /// No position, no explicit field or declination, no gpsd.
    fn default() -> Self {
        Self::new(&LocationConfig::default())
    }
}

/// `[calibration]`, typed: the run's stop rule, gates, time limit and temperature prior.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CalibrationPolicy {
    /// `target_heading_error_deg`: the predicted heading error (1σ) at which a run stops, degrees.
    pub target_heading_error_deg: f64,
    /// `max_residual_pct`: the gate on the RMS field-magnitude residual, % of the field.
    pub max_residual_pct: f64,
    /// `max_heading_error_deg`: the gate on the estimated heading error, degrees.
    pub max_heading_error_deg: f64,
    /// `min_poses`: the fewest poses (after rejection) before a run may stop.
    pub min_poses: usize,
    /// `timeout_s`: a run gives up after this.
    pub timeout: Duration,
    /// `dry_run`: compute and report, never write.
    pub dry_run: bool,
    /// `temperature_model`: fit one when the poses have temperatures.
    pub temperature_model: bool,
    /// `prior_mag_scale_tempco_pct_per_c`, % per °C.
    pub prior_mag_scale_tempco_pct_per_c: f64,
    /// `prior_mag_scale_tempco_sigma_pct_per_c`, % per °C (1σ).
    pub prior_mag_scale_tempco_sigma_pct_per_c: f64,
    /// `prior_accel_bias_tempco_mg_per_c`, mg per °C.
    pub prior_accel_bias_tempco_mg_per_c: f64,
    /// `prior_accel_bias_tempco_sigma_mg_per_c`, mg per °C (1σ).
    pub prior_accel_bias_tempco_sigma_mg_per_c: f64,
    /// `operating_range_c`: the temperatures of use, °C, the lower first.
    pub operating_range_c: [f64; 2],
}

impl CalibrationPolicy {
    /// The settings of a `[calibration]` table.
    pub fn new(c: &CalibrationConfig) -> Self {
        Self {
            target_heading_error_deg: c.target_heading_error_deg,
            max_residual_pct: c.max_residual_pct,
            max_heading_error_deg: c.max_heading_error_deg,
            min_poses: usize::try_from(c.min_poses).unwrap_or(usize::MAX),
            timeout: Duration::from_secs(c.timeout_s),
            dry_run: c.dry_run,
            temperature_model: c.temperature_model,
            prior_mag_scale_tempco_pct_per_c: c.prior_mag_scale_tempco_pct_per_c,
            prior_mag_scale_tempco_sigma_pct_per_c: c.prior_mag_scale_tempco_sigma_pct_per_c,
            prior_accel_bias_tempco_mg_per_c: c.prior_accel_bias_tempco_mg_per_c,
            prior_accel_bias_tempco_sigma_mg_per_c: c.prior_accel_bias_tempco_sigma_mg_per_c,
            operating_range_c: c.operating_range_c,
        }
    }
}

impl Default for CalibrationPolicy {
    /// An empty `[calibration]` table's.
    fn default() -> Self {
        Self::new(&CalibrationConfig::default())
    }
}

/// `[output]`, typed: the endpoints (`None`: off), the NMEA talker and the rates.
#[derive(Debug, Clone, PartialEq)]
pub struct OutputSettings {
    /// `nmea_tcp`: the NMEA 0183 TCP listener.
    pub nmea_tcp: Option<SocketAddr>,
    /// `nmea_udp`: the NMEA 0183 UDP destination.
    pub nmea_udp: Option<SocketAddr>,
    /// `json_tcp`: the JSON-lines TCP listener.
    pub json_tcp: Option<SocketAddr>,
    /// `json_unix`: the JSON-lines Unix socket.
    pub json_unix: Option<PathBuf>,
    /// `talker`: two uppercase letters (the file's rule checks them).
    pub talker: String,
    /// `max_clients`: per listener.
    pub max_clients: usize,
    /// `client_buffer_bytes`: a client further behind is disconnected.
    pub client_buffer_bytes: usize,
    /// `nmea_ptnthtm`: also send `$PTNTHTM`.
    pub nmea_ptnthtm: bool,
    /// `attitude_estimator`: the estimator makes a road vehicle's heading while it moves.
    pub attitude_estimator: bool,
    /// `nmea_rate_hz`: NMEA sentences per second.
    pub nmea_rate_hz: f64,
    /// `json_rate_hz`: JSON lines per second; `None`, every heading.
    pub json_rate_hz: Option<f64>,
}

impl OutputSettings {
    /// The settings of an `[output]` table.
    pub fn new(o: &OutputConfig) -> Self {
        Self {
            nmea_tcp: o.nmea_tcp,
            nmea_udp: o.nmea_udp,
            json_tcp: o.json_tcp,
            json_unix: o.json_unix.clone(),
            talker: o.talker.clone(),
            max_clients: usize::try_from(o.max_clients).unwrap_or(usize::MAX).max(1),
            client_buffer_bytes: o.client_buffer_bytes,
            nmea_ptnthtm: o.nmea_ptnthtm,
            attitude_estimator: o.attitude_estimator,
            nmea_rate_hz: o.nmea_rate_hz,
            json_rate_hz: o.json_rate_hz,
        }
    }

    /// The TCP listeners on a non-loopback address, as `(key, address)`: only an explicit setting makes one,
    /// and the service logs them at start.
    pub fn non_loopback_listeners(&self) -> Vec<(&'static str, SocketAddr)> {
        [
            ("output.nmea_tcp", self.nmea_tcp),
            ("output.json_tcp", self.json_tcp),
        ]
        .into_iter()
        .filter_map(|(key, addr)| addr.map(|a| (key, a)))
        .filter(|(_, addr)| !addr.ip().is_loopback())
        .collect()
    }
}

impl Default for OutputSettings {
    /// An empty `[output]` table's: NMEA on TCP at 127.0.0.1:10110, nothing else.
    fn default() -> Self {
        Self::new(&OutputConfig::default())
    }
}

/// `[telemetry]` when it is on: the broker parsed, the interval a duration.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TelemetrySettings {
    /// `mqtt`: the broker.
    pub broker: MqttUrl,
    /// `interval_s`: between two `health` messages.
    pub interval: Duration,
    /// `topic_id`; `None` (`""`): the module's serial once it answered, the host's name until then.
    pub topic_id: Option<String>,
    /// `ca_file`: the PEM file of trusted authorities for `mqtts://`; `None`, the Mozilla roots.
    pub ca_file: Option<PathBuf>,
}

impl TelemetrySettings {
    /// The settings of a `[telemetry]` table; `None` when `mqtt` is `""`.
    ///
    /// # Errors
    /// A broker URL that does not parse.
    pub fn new(t: &TelemetryConfig) -> Result<Option<Self>, SettingsError> {
        if t.mqtt.is_empty() {
            return Ok(None);
        }
        let broker = MqttUrl::parse(&t.mqtt).ok_or_else(|| SettingsError::BrokerUrl {
            url: t.mqtt.clone(),
        })?;
        Ok(Some(Self {
            broker,
            interval: Duration::from_secs(t.interval_s.max(1)),
            topic_id: (!t.topic_id.is_empty()).then(|| t.topic_id.clone()),
            ca_file: t.ca_file.clone(),
        }))
    }
}

/// `[installation]`: the declared mount and what carries the module.
#[derive(Debug, Clone, PartialEq)]
pub struct InstallationPolicy {
    /// `mount`: module axes → vehicle axes, an ArduPilot AHRS_ORIENTATION name or `roll=…,pitch=…,yaw=…`
    /// (parsed by its user, the model's `Mount`, which this crate does not depend on).
    pub mount: String,
    /// `vehicle`: land (A learnt from the course, the estimator) or boat (neither).
    pub vehicle: VehicleKind,
    /// `antenna_m` and `antenna_at_module`: the GNSS antenna from the module, vehicle axes (x forward,
    /// y starboard, z down), m; `None`: not declared (estimated from the fixes), `Some([0, 0, 0])`: declared at
    /// the module.
    pub antenna_m: Option<[f64; 3]>,
}

/// `[device]`'s timing of the link to the module.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LinkTiming {
    /// `reconnect_initial_ms`: the first reconnect delay.
    pub reconnect_initial: Duration,
    /// `reconnect_max_ms`: the reconnect delay's upper bound (never below the first).
    pub reconnect_max: Duration,
    /// `request_timeout_ms`: one request/response exchange.
    pub request_timeout: Duration,
}

impl LinkTiming {
    /// The timing of a `[device]` table.
    pub fn new(d: &DeviceConfig) -> Self {
        // The rules keep these at 10 ms or more; the floor stands for a Config built in code.
        let ms = |v: u64| Duration::from_millis(v.max(10));
        Self {
            reconnect_initial: ms(d.reconnect_initial_ms),
            reconnect_max: ms(d.reconnect_max_ms.max(d.reconnect_initial_ms)),
            request_timeout: ms(d.request_timeout_ms),
        }
    }
}

/// `[health]`, typed: what the health monitor and the service's automatic writes use.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HealthPolicy {
    /// `mode`.
    pub mode: HealthMode,
    /// `field_residual_warn_pct`, % of the field.
    pub field_residual_warn_pct: f64,
    /// `dip_warn_deg`, degrees.
    pub dip_warn_deg: f64,
    /// `bridge_offset_drift_warn_counts`, counts.
    pub offset_warn_counts: f64,
    /// `confirm_poses`, at least 1.
    pub confirm_poses: usize,
    /// `confirm_s`.
    pub confirm: Duration,
    /// `persist_s`.
    pub persist: Duration,
    /// `min_interval_s`: the least time between two automatic writes (a recalibration, a learnt heading
    /// offset).
    pub min_interval: Duration,
}

impl HealthPolicy {
    /// The policy of a `[health]` table.
    pub fn new(h: &HealthConfig) -> Self {
        let secs = |v: f64| Duration::try_from_secs_f64(v.max(0.0)).unwrap_or(Duration::MAX);
        Self {
            mode: h.mode,
            field_residual_warn_pct: h.field_residual_warn_pct,
            dip_warn_deg: h.dip_warn_deg,
            offset_warn_counts: f64::from(h.bridge_offset_drift_warn_counts),
            confirm_poses: usize::try_from(h.confirm_poses).unwrap_or(1).max(1),
            confirm: secs(h.confirm_s),
            persist: secs(h.persist_s),
            min_interval: secs(h.min_interval_s),
        }
    }
}

/// `[service]`, typed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceSettings {
    /// `state_dir`: the calibration, its history, health's baselines.
    pub state_dir: PathBuf,
    /// `log_format`.
    pub log_format: LogFormat,
    /// `log_repeat_s`: a repeating warning is summarised at most once per this.
    pub log_repeat: Duration,
    /// `control_socket`: the read-only socket `compassd status` asks; `None`, none.
    pub control_socket: Option<PathBuf>,
}

impl ServiceSettings {
    /// The settings of a `[service]` table.
    pub fn new(s: &ServiceConfig) -> Self {
        Self {
            state_dir: s.state_dir.clone(),
            log_format: s.log_format,
            log_repeat: Duration::from_secs(s.log_repeat_s),
            control_socket: s.control_socket.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn the_defaults_become_typed_settings() {
        let s = Settings::new(&Config::default()).unwrap();
        assert_eq!(s.device.sample_rate_hz, 100);
        assert_eq!(
            s.device.timing.reconnect_initial,
            Duration::from_millis(250)
        );
        assert_eq!(s.device.timing.reconnect_max, Duration::from_secs(5));
        assert_eq!(s.device.timing.request_timeout, Duration::from_millis(500));
        assert_eq!(s.health.confirm_poses, 3);
        assert_eq!(s.health.confirm, Duration::from_secs(10));
        assert_eq!(s.health.persist, Duration::from_secs(60));
        assert_eq!(s.health.min_interval, Duration::from_secs(3600));
        assert_eq!(s.service.log_repeat, Duration::from_secs(60));
    }

    #[test]
    fn a_rate_the_protocol_cannot_carry_is_refused_not_clamped() {
        let mut c = Config::default();
        c.device.sample_rate_hz = 70_000;
        assert_eq!(
            Settings::new(&c),
            Err(SettingsError::Rate(RateError(70_000)))
        );
        c.device.sample_rate_hz = 0;
        assert_eq!(Settings::new(&c), Err(SettingsError::Rate(RateError(0))));
    }

    #[test]
    fn every_table_becomes_typed_once() {
        let c = crate::parse(
            "[device]\nport = \"/dev/ttyUSB3\"\nbaud = 9600\n\
             [location]\nlatitude_deg = 52.0\nlongitude_deg = 4.0\nsource = \"gpsd\"\n\
             [calibration]\ntimeout_s = 90\nmin_poses = 20\n\
             [output]\nnmea_tcp = \"\"\njson_rate_hz = 5.0\n\
             [service]\ncontrol_socket = \"\"\n\
             [telemetry]\nmqtt = \"mqtts://broker.example\"\ninterval_s = 30\n\
             [installation]\nvehicle = \"boat\"\n",
        )
        .unwrap();
        let s = Settings::new(&c).unwrap();
        assert_eq!(
            s.device.transport,
            Transport::Serial {
                path: PathBuf::from("/dev/ttyUSB3"),
                baud: 9600
            }
        );
        assert_eq!(s.location.position, Some((52.0, 4.0, 0.0)));
        assert_eq!(s.location.gpsd, Some(crate::DEFAULT_GPSD));
        assert_eq!(s.calibration.timeout, Duration::from_secs(90));
        assert_eq!(s.calibration.min_poses, 20);
        assert_eq!(s.output.nmea_tcp, None);
        assert_eq!(s.output.json_rate_hz, Some(5.0));
        assert_eq!(s.service.control_socket, None);
        let t = s.telemetry.unwrap();
        assert!(t.broker.tls);
        assert_eq!(
            (t.broker.host.as_str(), t.broker.port),
            ("broker.example", 8883)
        );
        assert_eq!(t.interval, Duration::from_secs(30));
        assert_eq!(t.topic_id, None);
        assert_eq!(s.installation.vehicle, VehicleKind::Boat);
        // An altitude without a position still reaches normal gravity.
        let c = crate::parse("[location]\naltitude_m = 2500.0\nsource = \"gpsd\"\n").unwrap();
        let l = Settings::new(&c).unwrap().location;
        assert_eq!((l.position, l.altitude_m), (None, 2500.0));
        assert_eq!(Settings::default().telemetry, None);
        assert_eq!(Settings::default().location.gpsd, None);
    }

    #[test]
    fn a_broker_url_built_in_code_that_does_not_parse_is_refused() {
        let mut c = Config::default();
        c.telemetry.mqtt = "http://x".into();
        assert_eq!(
            Settings::new(&c),
            Err(SettingsError::BrokerUrl {
                url: "http://x".into()
            })
        );
    }

    #[test]
    fn a_reconnect_bound_below_the_first_delay_is_the_first_delay() {
        let mut c = Config::default();
        c.device.reconnect_initial_ms = 2000;
        c.device.reconnect_max_ms = 500;
        assert_eq!(
            LinkTiming::new(&c.device).reconnect_max,
            Duration::from_secs(2)
        );
    }
}
