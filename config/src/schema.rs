//! The typed configuration schema: plain data structs with public fields and defaults.

use std::fmt;
use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::path::PathBuf;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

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
}

/// `[device]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DeviceConfig {
    /// Serial device path (a stable udev symlink is recommended). Mutually exclusive with `hid`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub port: Option<PathBuf>,
    /// Serial baud rate.
    pub baud: u32,
    /// USB HID vendor/product ID instead of a serial port. Mutually exclusive with `port`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub hid: Option<HidId>,
    /// Requested sensor sample rate in Hz.
    pub sample_rate_hz: u32,
    /// First reconnect delay in milliseconds (doubles on each failure).
    pub reconnect_initial_ms: u64,
    /// Upper bound of the reconnect delay in milliseconds.
    pub reconnect_max_ms: u64,
    /// Timeout for a single request/response exchange with the module, in milliseconds.
    pub request_timeout_ms: u64,
}

impl Default for DeviceConfig {
    fn default() -> Self {
        Self {
            port: None,
            baud: 115_200,
            hid: None,
            sample_rate_hz: 100,
            reconnect_initial_ms: 250,
            reconnect_max_ms: 5_000,
            request_timeout_ms: 500,
        }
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

/// `[location]` table. Everything is optional.
///
/// With `latitude_deg`/`longitude_deg` the daemon derives field intensity and declination
/// from the World Magnetic Model; `field_ut`/`declination_deg`, when set, override the model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LocationConfig {
    /// Geodetic latitude in degrees, north positive. Requires `longitude_deg`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub latitude_deg: Option<f64>,
    /// Longitude in degrees, east positive. Requires `latitude_deg`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub longitude_deg: Option<f64>,
    /// Height above the WGS-84 ellipsoid in metres.
    pub altitude_m: f64,
    /// Explicit local total field intensity in microtesla.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub field_ut: Option<f64>,
    /// Explicit magnetic declination in degrees, east positive.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub declination_deg: Option<f64>,
}

impl Default for LocationConfig {
    fn default() -> Self {
        Self {
            latitude_deg: None,
            longitude_deg: None,
            altitude_m: 0.0,
            field_ut: None,
            declination_deg: None,
        }
    }
}

impl LocationConfig {
    /// `(latitude_deg, longitude_deg, altitude_m)` if a position is configured.
    pub fn position(&self) -> Option<(f64, f64, f64)> {
        match (self.latitude_deg, self.longitude_deg) {
            (Some(lat), Some(lon)) => Some((lat, lon, self.altitude_m)),
            _ => None,
        }
    }
}

/// `[calibration]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CalibrationConfig {
    /// Heading error in degrees at which a calibration run stops collecting poses.
    pub target_heading_error_deg: f64,
    /// Quality gate: largest acceptable RMS field-magnitude residual, in percent of the field.
    pub max_residual_pct: f64,
    /// Quality gate: largest acceptable estimated heading error in degrees.
    pub max_heading_error_deg: f64,
    /// Minimum number of distinct orientations before a fit is attempted.
    pub min_poses: u32,
    /// Give up a calibration run after this many seconds.
    pub timeout_s: u64,
    /// Compute and report a calibration but never write it to the device.
    pub dry_run: bool,
}

impl Default for CalibrationConfig {
    fn default() -> Self {
        Self {
            target_heading_error_deg: 0.2,
            max_residual_pct: 2.0,
            max_heading_error_deg: 1.0,
            min_poses: 24,
            timeout_s: 600,
            dry_run: false,
        }
    }
}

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

/// `[health]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HealthConfig {
    /// Monitoring mode.
    pub mode: HealthMode,
    /// Warn when the field-magnitude residual exceeds this percentage of the expected field.
    pub field_residual_warn_pct: f64,
    /// Warn when the measured dip angle deviates from the expected one by more than this, in degrees.
    pub dip_warn_deg: f64,
    /// Warn when a bridge offset drifts by more than this many raw ADC counts.
    pub bridge_offset_drift_warn_counts: u32,
}

impl Default for HealthConfig {
    fn default() -> Self {
        Self {
            mode: HealthMode::Suggest,
            field_residual_warn_pct: 3.0,
            dip_warn_deg: 2.0,
            bridge_offset_drift_warn_counts: 200,
        }
    }
}

/// `[output]` table. Every endpoint accepts `""` meaning "disabled".
///
/// Only `nmea_tcp` is enabled by default, on loopback. Listening on a non-loopback
/// address happens only if such an address is written explicitly in the config
/// (see [`OutputConfig::non_loopback_listeners`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OutputConfig {
    /// TCP listen address for NMEA 0183 sentences.
    #[serde(with = "opt_addr")]
    pub nmea_tcp: Option<SocketAddr>,
    /// UDP destination address (unicast or broadcast) for NMEA 0183 sentences.
    #[serde(with = "opt_addr")]
    pub nmea_udp: Option<SocketAddr>,
    /// TCP listen address for JSON lines.
    #[serde(with = "opt_addr")]
    pub json_tcp: Option<SocketAddr>,
    /// Unix socket path for JSON lines (created with mode 0660).
    #[serde(with = "opt_path")]
    pub json_unix: Option<PathBuf>,
    /// Two-letter NMEA talker ID.
    pub talker: String,
    /// Maximum simultaneous clients per listener.
    pub max_clients: u32,
    /// Per-client output buffer in bytes; slower clients are disconnected.
    pub client_buffer_bytes: usize,
}

impl Default for OutputConfig {
    fn default() -> Self {
        Self {
            nmea_tcp: Some(DEFAULT_NMEA_TCP),
            nmea_udp: None,
            json_tcp: None,
            json_unix: None,
            talker: "HC".to_owned(),
            max_clients: 16,
            client_buffer_bytes: 65_536,
        }
    }
}

impl OutputConfig {
    /// The TCP listeners configured on a non-loopback address, as `(key, address)`.
    ///
    /// These can only come from an explicit setting; the daemon should log them at startup.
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

/// `[service]` table.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServiceConfig {
    /// Directory for persistent state (calibration history, health baselines).
    pub state_dir: PathBuf,
    /// Log format.
    pub log_format: LogFormat,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        Self {
            state_dir: PathBuf::from("/var/lib/compassd"),
            log_format: LogFormat::Text,
        }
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
