//! The typed configuration schema: plain data structs with public fields and defaults.

use std::fmt;
use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::path::PathBuf;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::rule::{AsNumber, Number, Rule};

/// Declares one `[table]` of the configuration in one place: each key with its type, default, rule (type or
/// range, used by the checks and the error messages) and doc. Generates the struct, its `Default` and
/// [`Section`].
macro_rules! section {
    (
        $(#[$smeta:meta])*
        $name:ident = $table:literal {
            $(
                $(#[$fmeta:meta])*
                $field:ident : $ty:ty = $default:expr, $rule:expr;
            )*
        }
    ) => {
        $(#[$smeta])*
        #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
        #[serde(default, deny_unknown_fields)]
        pub struct $name {
            $(
                $(#[$fmeta])*
                pub $field: $ty,
            )*
        }

        impl Default for $name {
            fn default() -> Self {
                Self {
                    $($field: $default,)*
                }
            }
        }

        impl Section for $name {
            const TABLE: &'static str = $table;
            const KEYS: &'static [(&'static str, Rule)] =
                &[$((concat!($table, ".", stringify!($field)), $rule),)*];

            fn numbers(&self) -> Vec<(&'static str, Option<Number>)> {
                vec![$((concat!($table, ".", stringify!($field)), self.$field.number()),)*]
            }
        }
    };
}

impl AsNumber for Option<HidId> {}
impl AsNumber for HealthMode {}
impl AsNumber for LocationSource {}
impl AsNumber for VehicleKind {}
impl AsNumber for SocketAddr {}
impl AsNumber for LogFormat {}
impl AsNumber for [f64; 2] {}
impl AsNumber for [f64; 3] {}

/// What the generic checks know of a `[table]` (implemented by [`section!`]).
pub(crate) trait Section {
    /// The table's name.
    const TABLE: &'static str;
    /// Every key (`table.key`) with what it accepts, in documentation order.
    const KEYS: &'static [(&'static str, Rule)];
    /// Every key's value as a number, for the range rules (`None` for the others).
    fn numbers(&self) -> Vec<(&'static str, Option<Number>)>;
}

/// Serial device used when neither `device.port` nor `device.hid` is configured.
pub const DEFAULT_PORT: &str = "/dev/compass0";
/// Default NMEA 0183 TCP listen address (loopback, the conventional NMEA port 10110).
pub const DEFAULT_NMEA_TCP: SocketAddr = SocketAddr::new(IpAddr::V4(Ipv4Addr::LOCALHOST), 10110);

/// The whole daemon configuration. `Config::default()` is what an empty file yields.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// `[device]`: how to reach the compass module.
    pub device: DeviceConfig,
    /// `[location]`: where the compass is, for field intensity and declination.
    pub location: LocationConfig,
    /// `[calibration]`: calibration run parameters and quality gates.
    pub calibration: CalibrationConfig,
    /// `[health]`: calibration health monitoring.
    pub health: HealthConfig,
    /// `[output]`: heading outputs (NMEA 0183 and JSON lines).
    pub output: OutputConfig,
    /// `[service]`: daemon housekeeping.
    pub service: ServiceConfig,
    /// `[telemetry]`: fleet telemetry over MQTT.
    pub telemetry: TelemetryConfig,
    /// `[installation]`: how the module sits in the vehicle.
    pub installation: InstallationConfig,
}

section! {
    /// `[installation]` table.
    InstallationConfig = "installation" {
        /// How the module sits in the vehicle, module axes → vehicle axes: an ArduPilot AHRS_ORIENTATION name
        /// ("None", "Yaw90": the module's x axis to the vehicle's right, "Roll180", …) or
        /// "roll=DEG,pitch=DEG,yaw=DEG". The default of `compassd --calibrate --vehicle --mount`; the
        /// calibration file then carries it (the daemon checks the name when it uses it).
        mount: String = "None".to_owned(), Rule::Text("an ArduPilot AHRS_ORIENTATION name such as \"Yaw90\" or \"roll=0,pitch=0,yaw=3.5\"");
        /// What carries the module: "land" (a car, a truck: driving straight, the GNSS course is the heading,
        /// so with location.source = "gpsd" the service learns the heading offset A from it and writes a
        /// change through the gates and the verified write when health.mode = "auto") or "boat" (leeway and
        /// current: course is not heading, A is never learnt from it).
        vehicle: VehicleKind = VehicleKind::Land, Rule::Text("one of \"land\", \"boat\"");
        /// Where the GNSS antenna is from the module, in the vehicle's axes (x forward, y starboard, z down),
        /// metres: the receiver reports the antenna's velocity, which differs from the module's by `ω × r` in a
        /// turn (1.2 m behind at 50°/s: 1 m/s). The attitude estimator predicts each fix with it. [0, 0, 0] (the
        /// default, and what the example config always wrote): not declared, the estimator estimates it from the
        /// fixes; an antenna at the module is declared with `antenna_at_module`.
        #[serde(with = "three_numbers")]
        antenna_m: [f64; 3] = [0.0; 3], Rule::Text(ANTENNA_RULE);
        /// The GNSS antenna is at the module (a mast-head unit with the receiver inside): declared at
        /// [0, 0, 0], not estimated. A separate key because `antenna_m = [0, 0, 0]` has always meant "not
        /// declared"; with a non-zero `antenna_m` it is an error.
        antenna_at_module: bool = false, Rule::Text("true or false");
    }
}

/// What `installation.antenna_m` accepts (checked in `check.rs`: the bound is [`ANTENNA_LIMIT_M`]).
pub(crate) const ANTENNA_RULE: &str =
    "three distances in metres [forward, starboard, down] from the module, each within ±50, such as [-1.2, 0.0, -1.0]";

/// The farthest an antenna is taken to be from the module along any axis, m.
pub(crate) const ANTENNA_LIMIT_M: f64 = 50.0;

impl InstallationConfig {
    /// Where the GNSS antenna is declared from the module, vehicle axes, m: `antenna_at_module` is `[0, 0, 0]`,
    /// a non-zero `antenna_m` itself; `None`: not declared (`antenna_m` zero, as old configs wrote it), the
    /// estimator estimates it.
    #[must_use]
    pub fn antenna(&self) -> Option<[f64; 3]> {
        if self.antenna_at_module {
            Some([0.0; 3])
        } else {
            (self.antenna_m != [0.0; 3]).then_some(self.antenna_m)
        }
    }
}

/// What carries the module, for what the GNSS course may teach.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum VehicleKind {
    /// A road vehicle: its course while driving straight is its heading.
    #[default]
    Land,
    /// A boat: leeway and current make course differ from heading.
    Boat,
}

section! {
    /// `[device]` table.
    DeviceConfig = "device" {
        /// Serial device path (a stable udev symlink is recommended). Mutually exclusive with `hid`.
        #[serde(skip_serializing_if = "Option::is_none")]
        port: Option<PathBuf> = None, Rule::Text("an absolute device path such as \"/dev/compass0\"");
        /// Serial baud rate.
        baud: u32 = 115_200, Rule::Int { min: 1200, max: 4_000_000 };
        /// USB HID vendor/product ID instead of a serial port. Mutually exclusive with `port`.
        #[serde(skip_serializing_if = "Option::is_none")]
        hid: Option<HidId> = None, Rule::Text("a USB \"VID:PID\" string of two 4-digit hex numbers such as \"1209:C0DE\"");
        /// Requested sensor sample rate in Hz.
        sample_rate_hz: u32 = 100, Rule::Int { min: 1, max: 1000 };
        /// First reconnect delay in milliseconds (doubles on each failure).
        reconnect_initial_ms: u64 = 250, Rule::Int { min: 10, max: 60_000 };
        /// Upper bound of the reconnect delay in milliseconds.
        reconnect_max_ms: u64 = 5_000, Rule::Int { min: 10, max: 3_600_000 };
        /// Timeout for a single request/response exchange with the module, in milliseconds.
        request_timeout_ms: u64 = 500, Rule::Int { min: 10, max: 60_000 };
    }
}

/// How the daemon reaches the module, resolved from `port`/`hid`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Transport {
    /// A serial port (tty) at the given baud rate.
    Serial {
        /// Device path.
        path: PathBuf,
        /// Baud rate.
        baud: u32,
    },
    /// A USB HID device.
    Hid(HidId),
}

impl DeviceConfig {
    /// The transport to use: `hid` if set, otherwise `port`, otherwise [`DEFAULT_PORT`].
    pub fn transport(&self) -> Transport {
        match (&self.hid, &self.port) {
            (Some(id), _) => Transport::Hid(*id),
            (None, Some(path)) => Transport::Serial {
                path: path.clone(),
                baud: self.baud,
            },
            (None, None) => Transport::Serial {
                path: PathBuf::from(DEFAULT_PORT),
                baud: self.baud,
            },
        }
    }
}

/// A USB vendor/product ID pair, written `"VVVV:PPPP"` in hexadecimal (e.g. `"1209:C0DE"`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct HidId {
    /// USB vendor ID.
    pub vendor_id: u16,
    /// USB product ID.
    pub product_id: u16,
}

/// Error parsing a [`HidId`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("expected VID:PID as two 4-digit hexadecimal numbers, e.g. \"1209:C0DE\"")]
pub struct HidIdParseError;

impl FromStr for HidId {
    type Err = HidIdParseError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let (vid, pid) = s.split_once(':').ok_or(HidIdParseError)?;
        let hex = |part: &str| {
            if part.len() == 4 && part.bytes().all(|b| b.is_ascii_hexdigit()) {
                u16::from_str_radix(part, 16).map_err(|_| HidIdParseError)
            } else {
                Err(HidIdParseError)
            }
        };
        Ok(Self {
            vendor_id: hex(vid)?,
            product_id: hex(pid)?,
        })
    }
}

impl TryFrom<String> for HidId {
    type Error = HidIdParseError;

    fn try_from(s: String) -> Result<Self, Self::Error> {
        s.parse()
    }
}

impl From<HidId> for String {
    fn from(id: HidId) -> Self {
        id.to_string()
    }
}

impl fmt::Display for HidId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:04X}:{:04X}", self.vendor_id, self.product_id)
    }
}

section! {
    /// `[location]` table. Everything is optional.
    ///
    /// With `latitude_deg`/`longitude_deg` the daemon derives field intensity and declination
    /// from the World Magnetic Model; `field_ut`/`declination_deg`, when set, override the model.
    LocationConfig = "location" {
        /// Geodetic latitude in degrees, north positive. Requires `longitude_deg`.
        #[serde(skip_serializing_if = "Option::is_none")]
        latitude_deg: Option<f64> = None, Rule::Float { min: -90.0, max: 90.0 };
        /// Longitude in degrees, east positive. Requires `latitude_deg`.
        #[serde(skip_serializing_if = "Option::is_none")]
        longitude_deg: Option<f64> = None, Rule::Float { min: -180.0, max: 180.0 };
        /// Height above the WGS-84 ellipsoid in metres.
        altitude_m: f64 = 0.0, Rule::Float { min: -1000.0, max: 850_000.0 };
        /// Explicit local total field intensity in microtesla.
        #[serde(skip_serializing_if = "Option::is_none")]
        field_ut: Option<f64> = None, Rule::Float { min: 1.0, max: 100.0 };
        /// Explicit magnetic declination in degrees, east positive.
        #[serde(skip_serializing_if = "Option::is_none")]
        declination_deg: Option<f64> = None, Rule::Float { min: -180.0, max: 180.0 };
        /// Where the position comes from: "config" (latitude_deg/longitude_deg) or "gpsd" (a running gpsd;
        /// the model is recomputed as the vehicle moves, and the configured position, if any, is the start).
        source: LocationSource = LocationSource::Config, Rule::Text("one of \"config\", \"gpsd\"");
        /// gpsd's address, with source = "gpsd".
        gpsd: SocketAddr = DEFAULT_GPSD, Rule::Text("an \"IP:port\" address such as \"127.0.0.1:2947\"");
    }
}

/// Where the service takes the vehicle's position from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LocationSource {
    /// `latitude_deg`/`longitude_deg` of the `[location]` table.
    #[default]
    Config,
    /// A running gpsd's TPV reports.
    Gpsd,
}

/// gpsd's default address.
pub const DEFAULT_GPSD: SocketAddr = SocketAddr::new(IpAddr::V4(Ipv4Addr::LOCALHOST), 2947);

impl LocationConfig {
    /// `(latitude_deg, longitude_deg, altitude_m)` if a position is configured.
    pub fn position(&self) -> Option<(f64, f64, f64)> {
        match (self.latitude_deg, self.longitude_deg) {
            (Some(lat), Some(lon)) => Some((lat, lon, self.altitude_m)),
            _ => None,
        }
    }
}

section! {
    /// `[calibration]` table.
    CalibrationConfig = "calibration" {
        /// Heading error in degrees (predicted, 1σ) at which a calibration run stops collecting poses; it also
        /// stops only once a disturbance the outlier test could miss at one pose moves the heading by at most
        /// 3× this.
        target_heading_error_deg: f64 = 0.2, Rule::Float { min: 0.01, max: 10.0 };
        /// Quality gate: largest acceptable RMS field-magnitude residual, in percent of the field.
        max_residual_pct: f64 = 2.0, Rule::Float { min: 0.01, max: 100.0 };
        /// Quality gate: largest acceptable estimated heading error in degrees.
        max_heading_error_deg: f64 = 1.0, Rule::Float { min: 0.01, max: 45.0 };
        /// Fewest poses used (after rejection) before a calibration run may stop; below 12 counts as 12 (nine
        /// parameters per triad, one degree of freedom to judge them, one to hold out).
        min_poses: u32 = 12, Rule::Int { min: 6, max: 1000 };
        /// Give up a calibration run after this many seconds.
        timeout_s: u64 = 600, Rule::Int { min: 10, max: 86_400 };
        /// Compute and report a calibration but never write it to the device.
        dry_run: bool = false, Rule::Text("true or false");
        /// Model temperature (first-order sensitivity and bias tempco per axis) when the poses have temperatures.
        temperature_model: bool = true, Rule::Text("true or false");
        /// Prior of the AMR sensitivity tempco, % per °C, every axis: held where the poses do not determine it.
        prior_mag_scale_tempco_pct_per_c: f64 = -0.3, Rule::Float { min: -2.0, max: 2.0 };
        /// 1σ of that prior, % per °C: a coefficient is fitted when the poses know it to half this.
        prior_mag_scale_tempco_sigma_pct_per_c: f64 = 0.05, Rule::Float { min: 0.0001, max: 2.0 };
        /// Prior of the accelerometer bias tempco, mg per °C, every axis.
        prior_accel_bias_tempco_mg_per_c: f64 = 0.0, Rule::Float { min: -10.0, max: 10.0 };
        /// 1σ of that prior, mg per °C.
        prior_accel_bias_tempco_sigma_mg_per_c: f64 = 0.5, Rule::Float { min: 0.001, max: 10.0 };
        /// The temperatures the module will see in use, °C, the lower first: a calibration also reports the
        /// heading error its temperature model's uncertainty leaves at both ends (information only, no gate).
        #[serde(with = "two_numbers")]
        operating_range_c: [f64; 2] = [-30.0, 70.0], Rule::Text(OPERATING_RANGE_RULE);
    }
}

/// What `calibration.operating_range_c` accepts (checked in `check.rs`: the bounds are [`OPERATING_RANGE_LIMITS_C`]).
pub(crate) const OPERATING_RANGE_RULE: &str =
    "two temperatures in °C, the lower first, each between -100 and 200, such as [-30.0, 70.0]";

/// The lowest and highest temperature `calibration.operating_range_c` accepts, °C: beyond any first-order model.
pub(crate) const OPERATING_RANGE_LIMITS_C: (f64, f64) = (-100.0, 200.0);

/// What the health monitor does when the calibration looks stale.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum HealthMode {
    /// No monitoring.
    Off,
    /// Log and report a suggestion to recalibrate.
    #[default]
    Suggest,
    /// Start a recalibration automatically.
    Auto,
}

section! {
    /// `[health]` table.
    HealthConfig = "health" {
        /// Monitoring mode.
        mode: HealthMode = HealthMode::Suggest, Rule::Text("one of \"off\", \"suggest\", \"auto\"");
        /// Warn when the field-magnitude residual exceeds this percentage of the expected field.
        field_residual_warn_pct: f64 = 3.0, Rule::Float { min: 0.01, max: 100.0 };
        /// Warn when the measured dip angle deviates from the expected one by more than this, in degrees.
        dip_warn_deg: f64 = 2.0, Rule::Float { min: 0.01, max: 90.0 };
        /// Warn when a bridge offset drifts by more than this many raw ADC counts.
        bridge_offset_drift_warn_counts: u32 = 200, Rule::Int { min: 1, max: 1_000_000 };
        /// The state changes only when this many consecutive poses disagree with it ...
        confirm_poses: u32 = 3, Rule::Int { min: 1, max: 1000 };
        /// ... and they span at least this much time, in seconds.
        confirm_s: f64 = 10.0, Rule::Float { min: 0.0, max: 86_400.0 };
        /// `auto`: a change must have lasted this long, in seconds, before a recalibration is written.
        persist_s: f64 = 60.0, Rule::Float { min: 0.0, max: 604_800.0 };
        /// `auto`: at most one automatic recalibration per this many seconds.
        min_interval_s: f64 = 3600.0, Rule::Float { min: 0.0, max: 31_536_000.0 };
    }
}

section! {
    /// `[output]` table. Every endpoint accepts `""` meaning "disabled".
    ///
    /// Only `nmea_tcp` is enabled by default, on loopback. Listening on a non-loopback
    /// address happens only if such an address is written explicitly in the config
    /// (see [`OutputConfig::non_loopback_listeners`]).
    OutputConfig = "output" {
        /// TCP listen address for NMEA 0183 sentences.
        #[serde(with = "opt_addr")]
        nmea_tcp: Option<SocketAddr> = Some(DEFAULT_NMEA_TCP), Rule::Text("an \"IP:port\" listen address such as \"127.0.0.1:10110\", or \"\" to disable");
        /// UDP destination address (unicast or broadcast) for NMEA 0183 sentences.
        #[serde(with = "opt_addr")]
        nmea_udp: Option<SocketAddr> = None, Rule::Text("an \"IP:port\" destination address with a non-zero port such as \"192.168.1.255:10110\", or \"\" to disable");
        /// TCP listen address for JSON lines.
        #[serde(with = "opt_addr")]
        json_tcp: Option<SocketAddr> = None, Rule::Text("an \"IP:port\" listen address such as \"127.0.0.1:10111\", or \"\" to disable");
        /// Unix socket path for JSON lines (created with mode 0660).
        #[serde(with = "opt_path")]
        json_unix: Option<PathBuf> = None, Rule::Text("an absolute socket path of at most 107 bytes such as \"/run/compassd/compassd.sock\", or \"\" to disable");
        /// Two-letter NMEA talker ID.
        talker: String = "HC".to_owned(), Rule::Text("a two-letter uppercase NMEA talker ID such as \"HC\"");
        /// Maximum simultaneous clients per listener.
        max_clients: u32 = 16, Rule::Int { min: 1, max: 1024 };
        /// Per-client output buffer in bytes; slower clients are disconnected.
        client_buffer_bytes: usize = 65_536, Rule::Int { min: 1024, max: 16_777_216 };
        /// Also send `$PTNTHTM` (true heading, pitch, roll, dip and status letters: N good, M no GNSS, L
        /// degraded, C calibration alarm) after HDG and HDT: gpsd reads it into its ATT report (pitch, roll
        /// and a quality, which no HDG/HDT carries). On by default: Signal K's nmea0183-signalk and OpenCPN
        /// ignore it (checked), so it reaches only gpsd.
        nmea_ptnthtm: bool = true, Rule::Text("true or false");
        /// On a road vehicle (a swung calibration, or `location.source = "gpsd"`) the attitude estimator makes
        /// the heading while it moves (GNSS velocity from gpsd when there is one); false: always the plain tilt
        /// compensation. On a boat keep it true and set `installation.vehicle = "boat"`: the marine model
        /// serves from the start (an undeclared hull is told from its motion).
        attitude_estimator: bool = true, Rule::Text("true or false");
        /// NMEA sentences per second (decimated from the heading rate by device time): NMEA 0183 listeners
        /// expect a few sentences a second, not the sensor rate.
        nmea_rate_hz: f64 = 10.0, Rule::Float { min: 0.1, max: 1000.0 };
        /// JSON lines per second; unset, every heading is sent (the full rate).
        #[serde(skip_serializing_if = "Option::is_none")]
        json_rate_hz: Option<f64> = None, Rule::Float { min: 0.1, max: 1000.0 };
    }
}

impl OutputConfig {
    /// The TCP listeners configured on a non-loopback address, as `(key, address)`.
    ///
    /// These can only come from an explicit setting; the daemon should log them at startup.
    pub fn non_loopback_listeners(&self) -> Vec<(&'static str, SocketAddr)> {
        crate::OutputSettings::new(self).non_loopback_listeners()
    }
}

/// Log output format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    /// Human-readable text (journald adds timestamps).
    #[default]
    Text,
    /// One JSON object per line.
    Json,
}

section! {
    /// `[service]` table.
    ServiceConfig = "service" {
        /// Directory for persistent state (calibration history, health baselines).
        state_dir: PathBuf = PathBuf::from("/var/lib/compassd"), Rule::Text("an absolute directory path such as \"/var/lib/compassd\"");
        /// Log format.
        log_format: LogFormat = LogFormat::Text, Rule::Text("one of \"text\", \"json\"");
        /// A warning that repeats (a failing UDP send, a device retry) is logged once, then summarised with
        /// its count at most once per this many seconds.
        log_repeat_s: u64 = 60, Rule::Int { min: 1, max: 86_400 };
        /// Read-only Unix control socket that `compassd status` asks (created with mode 0660).
        #[serde(with = "opt_path")]
        control_socket: Option<PathBuf> = Some(PathBuf::from(DEFAULT_CONTROL_SOCKET)), Rule::Text("an absolute socket path of at most 107 bytes such as \"/run/compassd/control.sock\", or \"\" to disable");
    }
}

/// Where the service's control socket is by default (`RuntimeDirectory=compassd` in the unit).
pub const DEFAULT_CONTROL_SOCKET: &str = "/run/compassd/control.sock";

section! {
    /// `[telemetry]` table: fleet telemetry to an MQTT broker (publish only; nothing is ever subscribed).
    TelemetryConfig = "telemetry" {
        /// Broker URL: `mqtt://host:port` (plain TCP) or `mqtts://host:port` (TLS); `""` disables telemetry.
        mqtt: String = String::new(), Rule::Text("an \"mqtt://host:port\" or \"mqtts://host:port\" broker URL such as \"mqtt://127.0.0.1:1883\", or \"\" to disable");
        /// Seconds between `health` messages (status and calibration are sent when they change).
        interval_s: u64 = 60, Rule::Int { min: 1, max: 86_400 };
        /// The topics' name, `compassd/<topic_id>/…`; `""`: the module's serial once it answered, and
        /// `host-<hostname>` until then (so a service without its module is seen too). Give each one its own
        /// when several share a serial (simulators).
        topic_id: String = String::new(), Rule::Text("a topic level without '/', '+' or '#' such as \"van-12\", or \"\" for the module's serial");
        /// PEM file of the certificate authorities trusted for `mqtts://`; unset, the Mozilla roots.
        #[serde(with = "opt_path")]
        ca_file: Option<PathBuf> = None, Rule::Text("an absolute path of a PEM file, or \"\" for the built-in roots");
    }
}

/// `Option<SocketAddr>` as a string, `""` meaning `None`.
mod opt_addr {
    use std::net::SocketAddr;

    use serde::{de::Error as _, Deserialize, Deserializer, Serializer};

    pub(super) fn serialize<S: Serializer>(
        v: &Option<SocketAddr>,
        s: S,
    ) -> Result<S::Ok, S::Error> {
        match v {
            Some(addr) => s.collect_str(addr),
            None => s.serialize_str(""),
        }
    }

    pub(super) fn deserialize<'de, D: Deserializer<'de>>(
        d: D,
    ) -> Result<Option<SocketAddr>, D::Error> {
        let text = String::deserialize(d)?;
        if text.is_empty() {
            return Ok(None);
        }
        text.parse()
            .map(Some)
            .map_err(|_| D::Error::custom("invalid socket address"))
    }
}

/// `[f64; 2]` as an array of exactly two numbers (serde's own would take the first two of a longer one).
mod two_numbers {
    use serde::{de::Error as _, Deserialize, Deserializer, Serialize, Serializer};

    pub(super) fn serialize<S: Serializer>(v: &[f64; 2], s: S) -> Result<S::Ok, S::Error> {
        v.serialize(s)
    }

    pub(super) fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<[f64; 2], D::Error> {
        let v = Vec::<f64>::deserialize(d)?;
        <[f64; 2]>::try_from(v.as_slice())
            .map_err(|_| D::Error::custom(format!("expected two numbers, found {}", v.len())))
    }
}

/// `[f64; 3]` as an array of exactly three numbers.
mod three_numbers {
    use serde::{de::Error as _, Deserialize, Deserializer, Serialize, Serializer};

    pub(super) fn serialize<S: Serializer>(v: &[f64; 3], s: S) -> Result<S::Ok, S::Error> {
        v.serialize(s)
    }

    pub(super) fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<[f64; 3], D::Error> {
        let v = Vec::<f64>::deserialize(d)?;
        <[f64; 3]>::try_from(v.as_slice())
            .map_err(|_| D::Error::custom(format!("expected three numbers, found {}", v.len())))
    }
}

/// `Option<PathBuf>` as a string, `""` meaning `None`.
mod opt_path {
    use std::path::PathBuf;

    use serde::{Deserialize, Deserializer, Serializer};

    pub(super) fn serialize<S: Serializer>(v: &Option<PathBuf>, s: S) -> Result<S::Ok, S::Error> {
        match v {
            Some(path) => s.collect_str(&path.display()),
            None => s.serialize_str(""),
        }
    }

    pub(super) fn deserialize<'de, D: Deserializer<'de>>(
        d: D,
    ) -> Result<Option<PathBuf>, D::Error> {
        let text = String::deserialize(d)?;
        Ok((!text.is_empty()).then(|| PathBuf::from(text)))
    }
}

/// A `telemetry.mqtt` broker URL, parsed: `mqtt://host[:port]` or `mqtts://host[:port]`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MqttUrl {
    /// `mqtts://`: TLS.
    pub tls: bool,
    /// Host name or IP address (IPv6 without its brackets).
    pub host: String,
    /// TCP port (1883 for `mqtt://`, 8883 for `mqtts://` when not written).
    pub port: u16,
}

impl MqttUrl {
    /// The URL's parts, or `None` when it is not an `mqtt://` or `mqtts://` URL with a host.
    pub fn parse(url: &str) -> Option<Self> {
        let (tls, rest) = if let Some(r) = url.strip_prefix("mqtts://") {
            (true, r)
        } else {
            (false, url.strip_prefix("mqtt://")?)
        };
        let rest = rest.strip_suffix('/').unwrap_or(rest);
        let default_port = if tls { 8883 } else { 1883 };
        let (host, port) = if let Some(v6) = rest.strip_prefix('[') {
            let (host, after) = v6.split_once(']')?;
            match after {
                "" => (host, default_port),
                p => (host, p.strip_prefix(':')?.parse().ok()?),
            }
        } else {
            match rest.rsplit_once(':') {
                Some((h, p)) => (h, p.parse().ok()?),
                None => (rest, default_port),
            }
        };
        let valid = !host.is_empty()
            && port != 0
            && !host.contains(['/', '@', '?', '#', ' '])
            && (rest.starts_with('[') || !host.contains(':'));
        valid.then(|| Self {
            tls,
            host: host.to_owned(),
            port,
        })
    }
}

impl fmt::Display for MqttUrl {
    /// `mqtt://host:port` or `mqtts://host:port` (an IPv6 host in brackets).
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let scheme = if self.tls { "mqtts" } else { "mqtt" };
        if self.host.contains(':') {
            write!(f, "{scheme}://[{}]:{}", self.host, self.port)
        } else {
            write!(f, "{scheme}://{}:{}", self.host, self.port)
        }
    }
}
