//! Typed configuration for `compassd`.
//!
//! The config file is TOML. Every key has a default, so an empty file is valid; unknown
//! keys are rejected. [`parse`]/[`load`] return a [`Config`] or a [`ConfigError`] that
//! names the file, line, column and key and says what was expected:
//!
//! ```text
//! config.toml:7:8: device.baud: expected an integer between 1200 and 4000000, found "fast"
//! ```
//!
//! The structs are plain data with public fields, so the daemon can apply command-line
//! overrides and then call [`Config::validate`]; [`Settings::new`] then makes the one typed value
//! that the service and the commands read (the second stage: durations, parsed URLs, `None` for
//! what is off).
//!
//! # Network exposure
//!
//! Only `output.nmea_tcp` is enabled by default, and it listens on `127.0.0.1`. A listener on
//! any other address (e.g. `0.0.0.0:10110`) exists only when it is written explicitly in the
//! config (or passed explicitly on the command line); [`OutputConfig::non_loopback_listeners`]
//! lists them so the daemon can log a warning. The JSON Unix socket is the preferred local
//! interface; its access is controlled by file mode 0660 and the `compassd` group.

mod check;
mod error;
mod rule;
mod schema;
mod settings;

use std::path::Path;

pub use error::{ConfigError, ErrorKind, IoFailure, Location, Problem};
pub use rule::{Number, Rule};
pub use schema::{
    CalibrationConfig, Config, DeviceConfig, HealthConfig, HealthMode, HidId, HidIdParseError,
    InstallationConfig, LocationConfig, LocationSource, LogFormat, MqttUrl, OutputConfig,
    ServiceConfig, TelemetryConfig, Transport, VehicleKind, DEFAULT_CONTROL_SOCKET, DEFAULT_GPSD,
    DEFAULT_NMEA_TCP, DEFAULT_PORT,
};
pub use settings::{
    CalibrationPolicy, DeviceSettings, HealthPolicy, InstallationPolicy, LinkTiming,
    LocationSettings, OutputSettings, RateError, ServiceSettings, Settings, SettingsError,
    TelemetrySettings,
};

/// Config file path used by the shipped systemd unit (`dist/compassd.service`).
pub const DEFAULT_CONFIG_PATH: &str = "/etc/compassd/compassd.toml";

/// Origin name used by [`parse`] in error messages.
pub const DEFAULT_ORIGIN: &str = "config.toml";

/// The commented example config: every key with its default value and meaning.
///
/// Parses to exactly [`Config::default()`]; shipped as `dist/compassd.toml`.
pub fn default_toml() -> &'static str {
    include_str!("default.toml")
}

/// Parse config text; errors are reported against the name [`DEFAULT_ORIGIN`].
pub fn parse(text: &str) -> Result<Config, ConfigError> {
    parse_with_origin(text, DEFAULT_ORIGIN)
}

/// Parse config text, naming it `origin` (usually the file path) in errors.
pub fn parse_with_origin(text: &str, origin: &str) -> Result<Config, ConfigError> {
    let root = toml::de::DeTable::parse(text).map_err(|err| {
        check::located(
            origin,
            text,
            err.span().map(|s| s.start),
            None,
            ErrorKind::Syntax,
            Problem::Syntax(err),
        )
    })?;
    let root = root.get_ref();
    if let Some(err) = check::unknown_key(origin, text, root) {
        return Err(err);
    }
    let config: Config =
        toml::from_str(text).map_err(|err| check::map_de_error(origin, text, root, &err))?;

    let mut errors: Vec<ConfigError> = check::validate(&config)
        .into_iter()
        .map(|v| {
            let span = check::value_span(root, v.key)
                .or_else(|| v.alt.and_then(|alt| check::value_span(root, alt)));
            check::located(
                origin,
                text,
                span.map(|s| s.start),
                Some(v.key.to_owned()),
                ErrorKind::Invalid,
                v.problem,
            )
        })
        .collect();
    // Report the first problem in document order; problems not in the document go last.
    errors.sort_by_key(|e| (e.location.is_none(), e.location));
    match errors.into_iter().next() {
        Some(err) => Err(err),
        None => Ok(config),
    }
}

/// Read and parse the config file at `path`.
pub fn load(path: &Path) -> Result<Config, ConfigError> {
    let origin = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|err| ConfigError {
        origin: Some(path.to_owned()),
        location: None,
        key: None,
        kind: ErrorKind::Io,
        problem: Box::new(Problem::Unreadable(error::IoFailure(std::sync::Arc::new(
            err,
        )))),
    })?;
    parse_with_origin(&text, &origin)
}

/// Why the configuration could not be read again (the service's reload on SIGHUP).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReloadError {
    /// The service was started without a configuration file.
    #[error(
        "no configuration file to reload (the service started without one: give --config FILE, or write \
         {DEFAULT_CONFIG_PATH})"
    )]
    NoFile,
    /// The file, with the command line's options over it, does not pass its checks.
    #[error("the new configuration is invalid")]
    Invalid(#[source] ConfigError),
}

/// The configuration file at `path` again, with the command line's options (`overrides`) applied over it, and
/// checked: what the service runs on after a reload.
pub fn reload(
    path: Option<&Path>,
    overrides: Option<&dyn Fn(&mut Config)>,
) -> Result<Config, ReloadError> {
    let path = path.ok_or(ReloadError::NoFile)?;
    let mut c = load(path).map_err(ReloadError::Invalid)?;
    if let Some(o) = overrides {
        o(&mut c);
    }
    c.validate().map_err(ReloadError::Invalid)?;
    Ok(c)
}

impl Config {
    /// Check ranges and cross-field rules (e.g. after applying command-line overrides).
    ///
    /// Errors carry the key but no origin or location.
    pub fn validate(&self) -> Result<(), ConfigError> {
        match check::validate(self).into_iter().next() {
            Some(v) => Err(ConfigError {
                origin: None,
                location: None,
                key: Some(v.key.to_owned()),
                kind: ErrorKind::Invalid,
                problem: Box::new(v.problem),
            }),
            None => Ok(()),
        }
    }

    /// Serialize to TOML (without comments); parses back to an equal `Config`.
    pub fn to_toml(&self) -> String {
        // Serializing these plain structs cannot fail; fall back to an empty document anyway.
        toml::to_string(self).unwrap_or_default()
    }
}
