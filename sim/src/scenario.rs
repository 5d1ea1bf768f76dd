//! Scenario files: which module is simulated, how it moves, and what the device reports about itself.
//!
//! A scenario is TOML with unknown keys rejected everywhere, so a typo is an error rather than a silently
//! ignored setting. See `scenarios/README.md` for the format with examples.

use std::path::Path;

use compassd_truth::drive::{DriveParams, GnssSettings};
use compassd_truth::seaway::SeawayParams;
use compassd_truth::{Environment, MotionScript, MotionSettings, TemperatureScript, TruthModule};
use serde::{Deserialize, Deserializer, Serialize};

use super::faults::Faults;
use super::invalid::InvalidScenario;
use super::SimError;
use crate::rates::{MAX_RATE_HZ, MIN_RATE_HZ};

/// Why a scenario text is not a scenario.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    /// Not TOML, or not this format (a key the format does not know, a value of the wrong type).
    #[error(transparent)]
    Toml(#[from] toml::de::Error),
    /// Well-formed, but a value the simulator cannot use.
    #[error(transparent)]
    Invalid(#[from] InvalidScenario),
}

/// Everything a simulated module needs except the stream seed and the run options.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// Default seed of the stream (motion and noise) when the command line gives none.
    #[serde(default)]
    pub seed: Option<u64>,
    /// What the device says about itself and how it streams.
    #[serde(default)]
    pub device: DeviceSettings,
    /// The simulated module and its environment.
    #[serde(default)]
    pub module: ModuleSpec,
    /// The motion script (`kind = "hand_held" | "cube24" | "car_circles" | "turntable" | "stations"`).
    #[serde(default = "default_motion")]
    pub motion: MotionScript,
    /// Timing of moves and temperature; the sample rate is `device.rate_hz`.
    #[serde(default)]
    pub motion_settings: MotionTiming,
    /// Fault injection; nothing is injected by default (see [`Faults`]).
    #[serde(default)]
    pub faults: Faults,
    /// The vehicle the module is bolted into: its own iron on top of the module's. Absent = on the bench.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vehicle: Option<VehicleSpec>,
    /// A vehicle that travels (a road drive or a boat in a seaway) and its GNSS receiver: replaces `motion`
    /// when given. Absent = the stations of `motion`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub travel: Option<TravelSpec>,
}

/// A travelling vehicle: `[travel]` with `[travel.vehicle]` (`kind = "drive" | "seaway"` and the parameters of
/// [`DriveParams`] or [`SeawayParams`]) and `[travel.gnss]` ([`GnssSettings`]). The drive or seaway runs for its
/// `duration_s`, then the next leg (drawn from the next seed) continues from where it ended.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TravelSpec {
    /// The vehicle and its manoeuvres.
    pub vehicle: TravelKind,
    /// How its GNSS receiver reports (the `--gnss-link` pty).
    #[serde(default)]
    pub gnss: GnssSettings,
    /// Where the GNSS antenna is from the vehicle's reference point (a drive's, a seaway's centre of rotation),
    /// body axes (x forward, y starboard, z down), m: the receiver reports the antenna's velocity and position,
    /// which on a rolling hull swing with the waves. `[0, 0, 0]` (the default) is the reference point; a
    /// seaway's `lever_arm_m` puts the antenna at the module.
    #[serde(default)]
    pub antenna_m: [f64; 3],
    /// Where the trajectory starts, degrees north.
    #[serde(default = "default_lat")]
    pub start_lat_deg: f64,
    /// Where it starts, degrees east.
    #[serde(default = "default_lon")]
    pub start_lon_deg: f64,
    /// Altitude at the start, metres.
    #[serde(default)]
    pub start_alt_m: f64,
}

fn default_lat() -> f64 {
    52.37
}

fn default_lon() -> f64 {
    4.90
}

/// Which vehicle travels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum TravelKind {
    /// A road vehicle.
    Drive(DriveParams),
    /// A boat in a seaway.
    Seaway(SeawayParams),
}

impl TravelSpec {
    /// What is wrong with it, if anything.
    pub fn invalid(&self) -> Option<InvalidScenario> {
        let why = match &self.vehicle {
            TravelKind::Drive(p) => p.invalid(),
            TravelKind::Seaway(p) => p.invalid(),
        };
        if let Some(reason) = why.or(self.gnss.invalid()) {
            return Some(InvalidScenario::Travel { reason });
        }
        if self
            .antenna_m
            .iter()
            .any(|v| !v.is_finite() || v.abs() > 50.0)
        {
            return Some(InvalidScenario::Travel {
                reason: "the GNSS antenna's offset (antenna_m) must be finite numbers within ±50 m",
            });
        }
        let inside = self.start_lat_deg.abs() <= 85.0 && self.start_lon_deg.abs() <= 180.0;
        if !inside || !self.start_alt_m.is_finite() {
            return Some(InvalidScenario::TravelStart);
        }
        None
    }
}

/// A vehicle's iron at the module (the installation layer of `../shared/docs/vehicle-notes.md`): the field the
/// module sees is `A·m + h` for the Earth's field `m` in body axes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VehicleSpec {
    /// Hard iron `h` of the vehicle at the module, µT in body axes.
    pub hard_iron_ut: nalgebra::Vector3<f64>,
    /// Soft iron `A` of the vehicle (9 numbers, column-major; the identity is none).
    pub soft_iron: nalgebra::Matrix3<f64>,
}

impl VehicleSpec {
    /// The deviation the vehicle's iron causes, degrees (δ = magnetic − compass heading, east positive), for a
    /// body at `body_from_ned` in the field of `env`: what a compass with a perfect module calibration but no
    /// installation layer would be off by there.
    pub fn deviation_deg(&self, body_from_ned: &nalgebra::Matrix3<f64>, env: &Environment) -> f64 {
        use compassd_model::frame::field_ned;
        use compassd_model::heading::{attitude, heading_difference_deg};
        let accel = body_from_ned * nalgebra::Vector3::new(0.0, 0.0, -env.gravity_mps2);
        let earth = body_from_ned * field_ned(env.field_ut, env.dip_deg);
        match (
            attitude(&accel, &earth),
            attitude(&accel, &(self.soft_iron * earth + self.hard_iron_ut)),
        ) {
            (Some(truth), Some(compass)) => {
                heading_difference_deg(truth.heading_deg, compass.heading_deg)
            }
            _ => f64::NAN,
        }
    }
}

fn default_motion() -> MotionScript {
    MotionScript::HandHeld { poses: 12 }
}

impl Default for Scenario {
    fn default() -> Self {
        Self {
            seed: None,
            device: DeviceSettings::default(),
            module: ModuleSpec::default(),
            motion: default_motion(),
            motion_settings: MotionTiming::default(),
            faults: Faults::default(),
            vehicle: None,
            travel: None,
        }
    }
}

impl Scenario {
    /// Parses a scenario from TOML text and checks its values.
    pub fn from_toml_str(text: &str) -> Result<Self, ScenarioError> {
        let scenario: Scenario = toml::from_str(text)?;
        scenario.check()?;
        Ok(scenario)
    }

    /// Reads and parses a scenario file.
    pub fn load(path: &Path) -> Result<Self, SimError> {
        let text = std::fs::read_to_string(path).map_err(|source| SimError::ScenarioRead {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_toml_str(&text).map_err(|source| SimError::ScenarioParse {
            path: path.to_path_buf(),
            source: Box::new(source),
        })
    }

    /// Value checks serde cannot express.
    fn check(&self) -> Result<(), InvalidScenario> {
        use InvalidScenario as E;
        let value = |key, requirement| E::Value { key, requirement };
        if let Some(why) = self.travel.as_ref().and_then(TravelSpec::invalid) {
            return Err(why);
        }
        let d = &self.device;
        if !(MIN_RATE_HZ..=MAX_RATE_HZ).contains(&d.rate_hz) {
            return Err(E::Rate { rate_hz: d.rate_hz });
        }
        if !(d.heading_rate_hz.is_finite() && d.heading_rate_hz > 0.0) {
            return Err(value("device.heading_rate_hz", "a positive number of Hz"));
        }
        if !(d.status_interval_s.is_finite() && d.status_interval_s > 0.0) {
            return Err(value(
                "device.status_interval_s",
                "a positive number of seconds",
            ));
        }
        if !matches!(d.protocol.as_str(), "1.0" | "1.1" | "1.2") {
            return Err(E::Protocol {
                protocol: d.protocol.clone(),
            });
        }
        if !(d.param_schema == 1 || d.param_schema == 2) {
            return Err(E::Schema {
                schema: d.param_schema,
            });
        }
        if !(d.flash_write_s.is_finite() && (0.0..=60.0).contains(&d.flash_write_s)) {
            return Err(value("device.flash_write_s", "0 ..= 60 seconds"));
        }
        let m = &self.motion_settings;
        if !(m.move_s.is_finite() && m.move_s > 0.0) {
            return Err(value(
                "motion_settings.move_s",
                "a positive number of seconds",
            ));
        }
        if let Some(script) = &m.temperature {
            if !script.is_valid() {
                return Err(value(
                    "motion_settings.temperature",
                    "finite in every value, with time constants and rates at least 0",
                ));
            }
            if m.temperature_ramp_c_per_s != 0.0 || self.faults.temperature_ramp_c_per_s.is_some() {
                return Err(E::ScriptAndRamp);
            }
        }
        let stations = match &self.motion {
            MotionScript::HandHeld { poses } => *poses,
            MotionScript::CarCircles { stops } => *stops,
            MotionScript::Cube24 => 24,
            MotionScript::Turntable {
                headings_deg,
                rolls_deg,
            } => headings_deg.len() * rolls_deg.len(),
            MotionScript::Stations { stations } => {
                if stations
                    .iter()
                    .any(|s| !(s.still_s.is_finite() && s.still_s >= 0.0))
                {
                    return Err(value(
                        "motion.stations.still_s",
                        "a finite time >= 0 s at every station",
                    ));
                }
                stations.len()
            }
        };
        self.faults.check()?;
        if let Some(r) = self.faults.temperature_ramp_c_per_s {
            if m.temperature_ramp_c_per_s != 0.0 && m.temperature_ramp_c_per_s != r {
                return Err(E::TwoRamps);
            }
        }
        if let Some(&station) = self
            .faults
            .magnet
            .iter()
            .flat_map(|mg| mg.poses.iter())
            .find(|&&p| p >= stations)
        {
            return Err(E::MagnetStation { station, stations });
        }
        if stations == 0 {
            return Err(E::NoStations);
        }
        Ok(())
    }

    /// The truth module this scenario describes: the module, with the vehicle's iron folded in when it is
    /// installed in one.
    pub fn truth_module(&self) -> TruthModule {
        let bench = self.module.build();
        match &self.vehicle {
            Some(v) => {
                compassd_truth::evaluate::install_in_vehicle(&bench, v.soft_iron, v.hard_iron_ut)
            }
            None => bench,
        }
    }

    /// Motion settings at the device's current rate.
    pub fn motion_settings(&self, rate_hz: u16) -> MotionSettings {
        let m = &self.motion_settings;
        MotionSettings {
            rate_hz: f64::from(rate_hz),
            move_s: m.move_s,
            move_accel_mps2: m.move_accel_mps2,
            temperature_c: m.temperature_c,
            temperature_ramp_c_per_s: self
                .faults
                .temperature_ramp_c_per_s
                .unwrap_or(m.temperature_ramp_c_per_s),
            temperature_script: m.temperature,
            time_offset_s: 0.0,
        }
    }

    /// [`Scenario::motion_settings`] for a stream that starts at device time `t0_s` (a restart or the next
    /// run of the script), so that the temperature continues where it was.
    pub fn motion_settings_from(&self, rate_hz: u16, t0_s: f64) -> MotionSettings {
        MotionSettings {
            time_offset_s: t0_s,
            ..self.motion_settings(rate_hz)
        }
    }
}

/// DEVICE_INFO strings and streaming defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DeviceSettings {
    /// Model name, ASCII, at most 16 bytes (longer is truncated on the wire).
    pub model: String,
    /// Serial number.
    pub serial: u32,
    /// Firmware version as `"major.minor.patch"`.
    pub firmware: String,
    /// Measurement (SAMPLE) rate at power-up, Hz; STREAM_CONTROL can change it.
    pub rate_hz: u16,
    /// HEADING is sent for every n-th measurement so that it runs at about this rate (at most `rate_hz`).
    pub heading_rate_hz: f64,
    /// Period of STATUS reports, seconds of device time (the spec says 10 s).
    pub status_interval_s: f64,
    /// Whether SAMPLE and HEADING stream from power-up (a host may STOP them).
    pub autostart: bool,
    /// Parameters locked: PARAM_SET, PARAM_COMMIT and FACTORY_RESET get NAK `WRITE_PROTECTED`.
    pub write_protected: bool,
    /// How long a commit's flash write takes, seconds of device time (0 = at once). While it runs the device
    /// answers PARAM_SET, PARAM_COMMIT, PARAM_DISCARD and FACTORY_RESET with NAK `BUSY`
    /// (`docs/protocol.md` 5.5) and COMMIT_DONE comes when it is done.
    pub flash_write_s: f64,
    /// Parameter schema the device implements: 1, or 2 (with the temperature coefficient slots of
    /// docs/protocol.md 5.6, applied to every HEADING at the module's temperature).
    pub param_schema: u16,
    /// Protocol version the device speaks: "1.2" (replies name their request, STATUS request), "1.1" or
    /// "1.0" (no `supported_rates`, no idle flush), as firmware of those versions does.
    pub protocol: String,
}

impl Default for DeviceSettings {
    fn default() -> Self {
        Self {
            model: "AMRC-3-SIM".into(),
            serial: 0x00C0_FFEE,
            firmware: "1.0.0".into(),
            rate_hz: 100,
            heading_rate_hz: 10.0,
            status_interval_s: 10.0,
            autostart: true,
            write_protected: false,
            flash_write_s: 0.0,
            param_schema: 1,
            protocol: "1.2".into(),
        }
    }
}

impl DeviceSettings {
    /// The firmware triple; fields that do not parse are 0.
    pub fn firmware_version(&self) -> (u8, u8, u8) {
        let mut parts = self
            .firmware
            .split('.')
            .map(|p| p.trim().parse::<u8>().unwrap_or(0));
        (
            parts.next().unwrap_or(0),
            parts.next().unwrap_or(0),
            parts.next().unwrap_or(0),
        )
    }
}

/// [`MotionSettings`] without the rate (the rate is the device's, see [`DeviceSettings::rate_hz`]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MotionTiming {
    /// Duration of each move between stations, seconds.
    pub move_s: f64,
    /// Peak linear acceleration during moves, m/s².
    pub move_accel_mps2: f64,
    /// Temperature at power-up, °C.
    pub temperature_c: f64,
    /// Temperature ramp, °C per second of device time.
    pub temperature_ramp_c_per_s: f64,
    /// A temperature script over device time (`kind = "warm_up" | "sun" | "heater"`), replacing
    /// `temperature_c` and the ramp.
    pub temperature: Option<TemperatureScript>,
}

impl Default for MotionTiming {
    fn default() -> Self {
        let d = MotionSettings::default();
        Self {
            move_s: d.move_s,
            move_accel_mps2: d.move_accel_mps2,
            temperature_c: d.temperature_c,
            temperature_ramp_c_per_s: d.temperature_ramp_c_per_s,
            temperature: None,
        }
    }
}

/// The simulated module: random errors from a seed, or every error given explicitly.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(untagged)]
pub enum ModuleSpec {
    /// `random_seed = N` (and optionally an `[module.environment]` table): [`TruthModule::random`].
    Random {
        /// Seed of the module's errors (not of the stream).
        random_seed: u64,
        /// Where the module is; the model's default when absent.
        #[serde(skip_serializing_if = "Option::is_none")]
        environment: Option<Environment>,
    },
    /// Every field of [`TruthModule`].
    Explicit(Box<TruthModule>),
}

impl Default for ModuleSpec {
    fn default() -> Self {
        ModuleSpec::Random {
            random_seed: 1,
            environment: None,
        }
    }
}

impl ModuleSpec {
    /// The truth module.
    pub fn build(&self) -> TruthModule {
        match self {
            ModuleSpec::Random {
                random_seed,
                environment,
            } => {
                let mut m = TruthModule::random(*random_seed);
                if let Some(env) = environment {
                    m.environment = *env;
                }
                m
            }
            ModuleSpec::Explicit(m) => (**m).clone(),
        }
    }
}

/// Strict by hand: serde's `untagged` + `deny_unknown_fields` gives useless messages, and [`TruthModule`]
/// itself accepts unknown keys. An explicit module is parsed, written back, and every input key must appear
/// in what was written, so a misspelt field is reported by its path.
impl<'de> Deserialize<'de> for ModuleSpec {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        use serde::de::Error;
        let table = toml::Table::deserialize(d)?;
        if let Some(seed) = table.get("random_seed") {
            let random_seed = seed
                .as_integer()
                .and_then(|s| u64::try_from(s).ok())
                .ok_or_else(|| D::Error::custom(InvalidScenario::Seed))?;
            let environment = match table.get("environment") {
                Some(v) => Some(
                    Environment::deserialize(v.clone())
                        .map_err(|e| D::Error::custom(InvalidScenario::Environment(e)))?,
                ),
                None => None,
            };
            if let Some(extra) = table
                .keys()
                .find(|k| *k != "random_seed" && *k != "environment")
            {
                return Err(D::Error::custom(InvalidScenario::WithSeed {
                    key: extra.clone(),
                }));
            }
            if let Some(env) = table.get("environment") {
                check_known_keys(
                    env,
                    &toml::Value::try_from(environment).map_err(D::Error::custom)?,
                    "module.environment",
                )
                .map_err(D::Error::custom)?;
            }
            return Ok(ModuleSpec::Random {
                random_seed,
                environment,
            });
        }
        let value = toml::Value::Table(table);
        let module = TruthModule::deserialize(value.clone())
            .map_err(|e| D::Error::custom(InvalidScenario::Module(e)))?;
        let back = toml::Value::try_from(&module).map_err(D::Error::custom)?;
        check_known_keys(&value, &back, "module").map_err(D::Error::custom)?;
        Ok(ModuleSpec::Explicit(Box::new(module)))
    }
}

/// Every key of `input` (recursively through tables) must exist in `known`.
fn check_known_keys(
    input: &toml::Value,
    known: &toml::Value,
    path: &str,
) -> Result<(), InvalidScenario> {
    if let (Some(i), Some(k)) = (input.as_table(), known.as_table()) {
        for (key, v) in i {
            let sub = format!("{path}.{key}");
            match k.get(key) {
                Some(kv) => check_known_keys(v, kv, &sub)?,
                None => return Err(InvalidScenario::UnknownField { path: sub }),
            }
        }
    }
    Ok(())
}
