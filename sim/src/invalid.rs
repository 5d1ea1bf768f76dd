//! What is wrong with a scenario file's values. Its own module: the scenario and its faults both check values
//! and say which key is wrong, and neither imports the other for it.

use crate::rates::{MAX_RATE_HZ, MIN_RATE_HZ};

/// A scenario value the simulator cannot use: which key, and what it must be.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InvalidScenario {
    /// A value outside its range.
    #[error("{key} must be {requirement}")]
    Value {
        /// The key, dotted (`faults.stall.duration_s`).
        key: &'static str,
        /// What it must be.
        requirement: &'static str,
    },
    /// A value outside its range in a table that repeats (`[[faults.unplug]]`, `[[faults.magnet]]`).
    #[error("{table}.{field} must be {requirement}")]
    WindowValue {
        /// The table, dotted.
        table: &'static str,
        /// The field.
        field: &'static str,
        /// What it must be.
        requirement: &'static str,
    },
    /// `device.rate_hz` outside the simulator's rates.
    #[error("device.rate_hz = {rate_hz} is not supported: use {MIN_RATE_HZ} ..= {MAX_RATE_HZ}")]
    Rate {
        /// The rate given, Hz.
        rate_hz: u16,
    },
    /// `device.protocol` is not one the simulator speaks.
    #[error("device.protocol = \"{protocol}\": the simulator speaks \"1.0\", \"1.1\" and \"1.2\"")]
    Protocol {
        /// The version given.
        protocol: String,
    },
    /// `device.param_schema` is not 1 or 2.
    #[error("device.param_schema = {schema}: the simulator implements schema 1 and 2")]
    Schema {
        /// The schema given.
        schema: u16,
    },
    /// Both a temperature script and a ramp.
    #[error("motion_settings.temperature replaces the temperature ramp: give one of them")]
    ScriptAndRamp,
    /// The ramp twice, with different values.
    #[error(
        "the temperature ramp is given both in motion_settings and in faults with different values: give it \
         in one place"
    )]
    TwoRamps,
    /// A magnet names a station the motion script does not have.
    #[error(
        "faults.magnet.poses: station {station} does not exist (the script has {stations}, counted from 0)"
    )]
    MagnetStation {
        /// The station named.
        station: usize,
        /// Stations in the script.
        stations: usize,
    },
    /// A magnet with neither a time window nor poses, or both.
    #[error("faults.magnet: give either at_s and duration_s (and optionally every_s), or poses")]
    MagnetWhen,
    /// Nothing to stream.
    #[error("the motion script has no stations: the simulator would have nothing to stream")]
    NoStations,
    /// `[travel]`'s vehicle or GNSS parameters (the truth model's own check).
    #[error("travel: {reason}")]
    Travel {
        /// What is wrong.
        reason: &'static str,
    },
    /// `[travel]` starts off the globe.
    #[error("travel: the start must be within ±85° of latitude and ±180° of longitude")]
    TravelStart,
    /// A key the module's format does not have.
    #[error("unknown field `{path}`")]
    UnknownField {
        /// The key, dotted.
        path: String,
    },
    /// `module.environment` is not an environment.
    #[error("module.environment: {0}")]
    Environment(toml::de::Error),
    /// An explicit module that is not one.
    #[error("module: {0} (or give `random_seed = N`)")]
    Module(toml::de::Error),
    /// `module.random_seed` is not a seed.
    #[error("module.random_seed must be an integer >= 0")]
    Seed,
    /// `module.random_seed` with other module keys.
    #[error(
        "module.{key}: with random_seed only `environment` may be given (or drop random_seed and give every \
         field of the module)"
    )]
    WithSeed {
        /// The other key.
        key: String,
    },
}
