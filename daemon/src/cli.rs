//! Command-line interface, the only module that knows clap. `main` parses and calls [`run_cli`].
//!
//! Two stages, like ripgrep's low-level and high-level arguments: the clap structs here are what the user
//! typed; [`run_cli`] turns them into the typed, validated options of [`crate::cmd`] (parsed dates and HID
//! ids, checked ranges, resolved paths) and runs the command. Nothing below this module sees a clap type.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Parser, Subcommand, ValueEnum};
use compassd_config::HidId;
use compassd_truth::drive::{DriveParams, GnssSettings};
use compassd_truth::seaway::SeawayParams;
use compassd_truth::{MotionScript, MotionSettings};

use crate::cmd::{self, DeviceOptions};
use crate::exit::UsageError;
use compassd_core::calsetup::{self, FieldSource};

/// compassd: calibrate an AMR compass module and serve its heading.
#[derive(Debug, Parser)]
#[command(version, about, long_about = None, args_conflicts_with_subcommands = true, after_help = crate::exit::HELP)]
pub struct Cli {
    /// One-shot live calibration of the module, with verified write-back.
    #[arg(long)]
    pub calibrate: bool,
    /// Options of --calibrate.
    #[command(flatten)]
    pub live: LiveArgs,
    /// The command.
    #[command(subcommand)]
    pub command: Option<Command>,
}

/// Where the module is (flags override the config file).
#[derive(Debug, Clone, Args)]
pub struct DeviceArgs {
    /// Serial device (or udev symlink, or the simulator's pty link).
    #[arg(long, value_name = "PATH", conflicts_with = "hid")]
    pub port: Option<PathBuf>,
    /// USB HID module by VID:PID (hex), e.g. 1209:C0DE.
    #[arg(long, value_name = "VID:PID")]
    pub hid: Option<String>,
    /// Configuration file (TOML; `compassd config default` prints an example; default:
    /// /etc/compassd/compassd.toml when it exists, else the built-in defaults).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
}

/// Options of `compassd --calibrate`.
#[derive(Debug, Clone, Args)]
pub struct LiveArgs {
    /// The module.
    #[command(flatten)]
    pub device: DeviceArgs,
    /// The local field.
    #[command(flatten)]
    pub field: FieldArgs,
    /// Do everything but the write to the module.
    #[arg(long)]
    pub dry_run: bool,
    /// Calibrate the built-in simulator instead of a real module (it runs in-process on a pty).
    #[arg(long, conflicts_with_all = ["port", "hid"])]
    pub simulator: bool,
    /// With --simulator: simulated time runs this many times faster than wall time.
    #[arg(long, default_value_t = 10.0, requires = "simulator")]
    pub sim_speed: f64,
    /// Directory for the calibration file, the quality report, the raw recording and the HTML report.
    #[arg(long, value_name = "DIR", default_value = ".")]
    pub output_dir: PathBuf,
    /// The service's state directory: where the calibration is recorded for `compassd run` (and, with
    /// --vehicle, where the module's calibration is read) (default: service.state_dir of --config, else
    /// /var/lib/compassd).
    #[arg(long, value_name = "DIR")]
    pub state_dir: Option<PathBuf>,
    /// Calibrate the vehicle's own iron (the installation layer) while the vehicle drives and stops at many
    /// headings on level ground, on top of the module's calibration; it says which headings are missing.
    #[arg(long)]
    pub vehicle: bool,
    /// With --vehicle: the module's calibration file (default: calibration.toml in the service's state
    /// directory, --state-dir, where --calibrate records it).
    #[arg(long, value_name = "FILE", requires = "vehicle")]
    pub calibration: Option<PathBuf>,
    /// With --vehicle and --field-ut: the local dip (inclination), degrees, positive down.
    #[arg(
        long,
        value_name = "DEG",
        requires = "vehicle",
        allow_negative_numbers = true
    )]
    pub dip_deg: Option<f64>,
    /// With --simulator: the scenario to simulate (default: a hand-held module; with --vehicle,
    /// scenarios/vehicle.toml).
    #[arg(long, value_name = "FILE", requires = "simulator")]
    pub sim_scenario: Option<PathBuf>,
    /// With --vehicle: how the module sits in the vehicle, an ArduPilot AHRS_ORIENTATION name (None, Yaw90:
    /// the module's x axis to the vehicle's right, Roll180, …) or roll=DEG,pitch=DEG,yaw=DEG (default: the
    /// configuration's [installation] mount).
    #[arg(long, value_name = "NAME", requires = "vehicle")]
    pub mount: Option<compassd_model::mount::Mount>,
    /// With --vehicle: read gpsd at HOST:PORT during the drive (as `compassd run` does) and measure the heading
    /// offset A from its course while the vehicle drives straight (needs the declination: --lat/--lon or
    /// --declination-deg).
    #[arg(long, value_name = "HOST:PORT", requires = "vehicle")]
    pub gpsd: Option<String>,
    /// With --vehicle: measure A from a GNSS recording on the drive's clock (the CSV `swing --gnss` reads).
    #[arg(long, value_name = "FILE", requires = "vehicle")]
    pub gnss: Option<PathBuf>,
}

/// Subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Calibrate from a recorded CSV (static poses are found automatically).
    Calibrate(CalibrateArgs),
    /// The vehicle's own iron (installation layer) from a recorded drive, on top of a module calibration;
    /// prints the deviation card.
    Swing(SwingArgs),
    /// Apply a calibration to a recorded CSV: corrected vectors, heading, roll, pitch, dip, field.
    Apply(ApplyArgs),
    /// Write a recording made by the project's truth model (for trying compassd without hardware).
    Synth(SynthArgs),
    /// Score the heading of an `apply` output against a truth CSV (from `synth --truth` or `simulate --truth`).
    Score(ScoreArgs),
    /// Run the module simulator on a pseudo-terminal.
    Simulate(SimulateArgs),
    /// Record the module's raw stream to CSV (the format `calibrate` and `apply` read).
    Record(RecordArgs),
    /// Run the heading service.
    Run(RunArgs),
    /// List serial ports and HID devices without writing to them; ask only those that can be the module
    /// (its USB id, the configured port or udev symlink) who they are, or every one with --probe.
    Devices(DevicesArgs),
    /// What the running service does (device, calibration and health, clients, latency), from its control
    /// socket, found as the service of --config (the file the service runs with) places it; with --port or
    /// --hid, what the module holds (info, committed CRC-32C and id, status flags).
    Status(StatusArgs),
    /// Configuration file tools.
    Config {
        /// What to do.
        #[command(subcommand)]
        action: ConfigAction,
    },
    /// Write an HTML report of a calibration.
    Report(ReportArgs),
    /// Put a calibration file (from `calibrate` or `swing`) in force on the module: verified write-back, then
    /// recorded in the service's state directory.
    Write(WriteArgs),
}

/// `compassd write`.
#[derive(Debug, Args)]
pub struct WriteArgs {
    /// The module.
    #[command(flatten)]
    pub device: DeviceArgs,
    /// The calibration file to write (e.g. installed.toml from `compassd swing`).
    #[arg(long, short, value_name = "FILE")]
    pub calibration: PathBuf,
    /// The service's state directory, where the file is recorded (default: service.state_dir).
    #[arg(long, value_name = "DIR")]
    pub state_dir: Option<PathBuf>,
    /// Write a file that records failed quality gates (made with --force).
    #[arg(long)]
    pub force: bool,
}

/// `compassd config ...`.
#[derive(Debug, Subcommand)]
pub enum ConfigAction {
    /// Print a commented example configuration with every default.
    Default,
    /// Check a configuration file.
    Check {
        /// The file.
        file: PathBuf,
    },
}

/// `compassd simulate`.
#[derive(Debug, Args)]
pub struct SimulateArgs {
    /// Scenario TOML (see scenarios/); the built-in hand-held scenario by default.
    #[arg(long, value_name = "FILE")]
    pub scenario: Option<PathBuf>,
    /// Seed of the stream.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Make a symlink to the device, e.g. ./compass0.
    #[arg(long, value_name = "PATH")]
    pub link: Option<PathBuf>,
    /// Run simulated time this many times faster than wall time.
    #[arg(long, default_value_t = 1.0)]
    pub speed: f64,
    /// Write the truth per sample (CSV).
    #[arg(long, value_name = "PATH")]
    pub truth: Option<PathBuf>,
    /// Flash file keeping committed parameters across restarts.
    #[arg(long, value_name = "PATH")]
    pub flash: Option<PathBuf>,
    /// With a travelling scenario (a `[travel]` table: scenarios/drive.toml, scenarios/seaway.toml): a symlink
    /// to a second pty on which the vehicle's GNSS receiver sends NMEA 0183 RMC, GGA and VTG.
    #[arg(long, value_name = "PATH")]
    pub gnss_link: Option<PathBuf>,
}

/// `compassd record`.
#[derive(Debug, Args)]
pub struct RecordArgs {
    /// The module.
    #[command(flatten)]
    pub device: DeviceArgs,
    /// CSV to write.
    #[arg(long, short)]
    pub output: PathBuf,
    /// Stop after this many seconds of device time (default: until Ctrl-C).
    #[arg(long)]
    pub seconds: Option<f64>,
    /// With `location.source = "gpsd"`: the GNSS velocity recording to write beside the raw CSV, on its clock
    /// (t,speed_mps,track_deg,climb_mps, for `apply --gnss` and `swing --gnss`; default <raw stem>-gnss.csv).
    #[arg(long, value_name = "FILE")]
    pub gnss_output: Option<PathBuf>,
}

/// `compassd status`.
#[derive(Debug, Args)]
pub struct StatusArgs {
    /// With --port or --hid: ask the module itself instead of the service.
    #[command(flatten)]
    pub device: DeviceArgs,
    /// The running service's control socket (default: where the service of --config puts it, tried in its
    /// order: $RUNTIME_DIRECTORY, service.control_socket, $XDG_RUNTIME_DIR/compassd, service.state_dir).
    #[arg(long, value_name = "PATH", conflicts_with_all = ["port", "hid"])]
    pub socket: Option<PathBuf>,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

/// `compassd devices`.
#[derive(Debug, Args)]
pub struct DevicesArgs {
    /// Where the module is configured (only it, and ports with the module's USB id, are asked).
    #[command(flatten)]
    pub device: DeviceArgs,
    /// Ask every serial port and HID device for its device info (this writes a request to each).
    #[arg(long)]
    pub probe: bool,
}

/// `compassd run`.
#[derive(Debug, Args)]
pub struct RunArgs {
    /// The module.
    #[command(flatten)]
    pub device: DeviceArgs,
    /// NMEA 0183 over TCP, e.g. 127.0.0.1:10110.
    #[arg(long, value_name = "ADDR:PORT")]
    pub nmea_tcp: Option<std::net::SocketAddr>,
    /// NMEA 0183 over UDP to this address.
    #[arg(long, value_name = "ADDR:PORT")]
    pub nmea_udp: Option<std::net::SocketAddr>,
    /// JSON lines over TCP.
    #[arg(long, value_name = "ADDR:PORT")]
    pub json_tcp: Option<std::net::SocketAddr>,
    /// State directory (calibration history).
    #[arg(long, value_name = "DIR")]
    pub state_dir: Option<PathBuf>,
    /// Latitude, degrees north (location.latitude_deg). With --lon, the World Magnetic Model gives the
    /// declination, so true heading (HDT) is served.
    #[arg(
        long,
        value_name = "DEG",
        requires = "lon",
        allow_negative_numbers = true
    )]
    pub lat: Option<f64>,
    /// Longitude, degrees east (location.longitude_deg).
    #[arg(
        long,
        value_name = "DEG",
        requires = "lat",
        allow_negative_numbers = true
    )]
    pub lon: Option<f64>,
    /// Altitude above the WGS 84 ellipsoid, metres (location.altitude_m).
    #[arg(
        long,
        value_name = "M",
        requires = "lat",
        allow_negative_numbers = true
    )]
    pub alt_m: Option<f64>,
    /// Magnetic declination, degrees east (location.declination_deg; overrides the model's).
    #[arg(long, value_name = "DEG", allow_negative_numbers = true)]
    pub declination_deg: Option<f64>,
}

impl RunArgs {
    /// The location options, checked against the configuration's ranges.
    fn location(&self) -> anyhow::Result<cmd::run::RunLocation> {
        let check = |flag: &str, v: Option<f64>, min: f64, max: f64| match v {
            Some(x) if !(min..=max).contains(&x) => Err(anyhow::Error::new(UsageError(format!(
                "{flag} {x}: expected a number between {min} and {max}"
            )))),
            _ => Ok(v),
        };
        Ok(cmd::run::RunLocation {
            position: match (
                check("--lat", self.lat, -90.0, 90.0)?,
                check("--lon", self.lon, -180.0, 180.0)?,
            ) {
                (Some(lat), Some(lon)) => Some((lat, lon)),
                _ => None,
            },
            altitude_m: check("--alt-m", self.alt_m, -1000.0, 850_000.0)?,
            declination_deg: check("--declination-deg", self.declination_deg, -180.0, 180.0)?,
        })
    }
}

/// `compassd report`.
#[derive(Debug, Args)]
pub struct ReportArgs {
    /// Calibration file.
    #[arg(long, short)]
    pub calibration: PathBuf,
    /// The raw recording it was computed from.
    #[arg(long, short)]
    pub input: PathBuf,
    /// A turntable recording (raw columns plus ref_heading_deg, ref_roll_deg, ref_pitch_deg).
    #[arg(long)]
    pub turntable: Option<PathBuf>,
    /// HTML file to write.
    #[arg(long, short)]
    pub output: PathBuf,
}

/// `compassd score`.
#[derive(Debug, Args)]
pub struct ScoreArgs {
    /// Output of `compassd apply`.
    #[arg(long)]
    pub heading: PathBuf,
    /// Truth CSV with `t,heading_deg,...,still`.
    #[arg(long)]
    pub truth: PathBuf,
}

/// Reference-field options shared by commands that calibrate.
#[derive(Debug, Clone, Args)]
pub struct FieldArgs {
    /// Local field intensity, µT (e.g. 48.5).
    #[arg(long, value_name = "UT", conflicts_with_all = ["lat", "lon"])]
    pub field_ut: Option<f64>,
    /// Latitude, degrees north, for the World Magnetic Model and normal gravity.
    #[arg(
        long,
        value_name = "DEG",
        requires = "lon",
        allow_negative_numbers = true
    )]
    pub lat: Option<f64>,
    /// Longitude, degrees east.
    #[arg(
        long,
        value_name = "DEG",
        requires = "lat",
        allow_negative_numbers = true
    )]
    pub lon: Option<f64>,
    /// Altitude above the WGS 84 ellipsoid, metres.
    #[arg(
        long,
        value_name = "M",
        default_value_t = 0.0,
        allow_negative_numbers = true
    )]
    pub alt_m: f64,
    /// Date for the World Magnetic Model, YYYY-MM-DD (default: today).
    #[arg(long, value_name = "YYYY-MM-DD", requires = "lat")]
    pub date: Option<String>,
    /// Magnetic declination, degrees east (overrides the WMM's).
    #[arg(long, value_name = "DEG", allow_negative_numbers = true)]
    pub declination_deg: Option<f64>,
}

/// `compassd calibrate`.
#[derive(Debug, Args)]
pub struct CalibrateArgs {
    /// Raw recording (CSV).
    #[arg(long, short)]
    pub input: PathBuf,
    /// The local field.
    #[command(flatten)]
    pub field: FieldArgs,
    /// Where to write the calibration file (TOML).
    #[arg(long, short, default_value = "calibration.toml")]
    pub output: PathBuf,
    /// Print the full quality report as JSON on standard output.
    #[arg(long)]
    pub json: bool,
    /// Write the calibration even when it fails a quality gate; the file then records the gates it failed
    /// and `apply` warns.
    #[arg(long)]
    pub force: bool,
    /// Configuration whose `[calibration]` table sets the gates (default: /etc/compassd/compassd.toml when it
    /// exists, else the built-in defaults), the same gates as `--calibrate`'s.
    #[arg(long)]
    pub config: Option<PathBuf>,
}

/// `compassd swing`.
#[derive(Debug, Args)]
pub struct SwingArgs {
    /// The drive: stops at many headings (or circles) on roughly level ground, raw CSV.
    #[arg(long, short)]
    pub input: PathBuf,
    /// The module's calibration file (from `calibrate` or `--calibrate`).
    #[arg(long, short)]
    pub calibration: PathBuf,
    /// The local field (intensity from --field-ut with --dip-deg, or both from the World Magnetic Model at
    /// --lat/--lon).
    #[command(flatten)]
    pub field: FieldArgs,
    /// Local dip (inclination), degrees, positive down; with --field-ut.
    #[arg(long, value_name = "DEG", allow_negative_numbers = true)]
    pub dip_deg: Option<f64>,
    /// The vehicle stood still at this magnetic heading (true heading minus declination) for the whole
    /// recording: estimate hard iron only, as a quick calibration.
    #[arg(long, value_name = "DEG")]
    pub known_heading: Option<f64>,
    /// Where to write the calibration with both layers (TOML).
    #[arg(long, short, default_value = "installed.toml")]
    pub output: PathBuf,
    /// Print the result and the deviation card as JSON.
    #[arg(long)]
    pub json: bool,
    /// How the module sits in the vehicle: an ArduPilot AHRS_ORIENTATION name (None, Yaw90: the module's x
    /// axis to the vehicle's right, Roll180, Roll180Yaw90, Pitch90, …) or roll=DEG,pitch=DEG,yaw=DEG (module
    /// axes → vehicle axes; default: the calibration file's, else None).
    #[arg(long, value_name = "NAME")]
    pub mount: Option<compassd_model::mount::Mount>,
    /// The drive's GNSS recording (t,speed_mps,track_deg,climb_mps on the raw CSV's clock): the residual
    /// heading offset A from the course while driving straight (a land vehicle; needs the declination).
    #[arg(long, value_name = "FILE", conflicts_with_all = ["heading_offset_deg", "known_heading"])]
    pub gnss: Option<PathBuf>,
    /// The residual heading offset A by hand, degrees, added to the heading (δ = magnetic − compass: a module
    /// turned 3° clockwise needs −3).
    #[arg(long, value_name = "DEG", allow_negative_numbers = true)]
    pub heading_offset_deg: Option<f64>,
    /// Write the calibration even when the installation fails a quality gate (the stops disagree with one
    /// installation, the residual deviation or the field residual above its limit).
    #[arg(long)]
    pub force: bool,
    /// Configuration whose `[calibration]` table sets the gates (default: /etc/compassd/compassd.toml when it
    /// exists, else the built-in defaults), the same gates as `--calibrate --vehicle`'s and the service's.
    #[arg(long)]
    pub config: Option<PathBuf>,
}

impl SwingArgs {
    fn options(&self) -> anyhow::Result<compassd_core::swing::SwingOptions> {
        let reference = calsetup::local_field_ref(&self.field.source()?, self.dip_deg)?;
        if let Some(h) = self.known_heading {
            anyhow::ensure!(
                h.is_finite() && (0.0..360.0).contains(&h),
                "--known-heading {h}: a heading is between 0° and 360°"
            );
        }
        if let Some(a) = self.heading_offset_deg {
            anyhow::ensure!(
                a.is_finite() && a.abs() <= 180.0,
                UsageError(format!(
                    "--heading-offset-deg {a}: an offset is between -180° and 180°"
                ))
            );
        }
        let source = self.field.source()?;
        let declination_deg = source.declination_deg.or_else(|| {
            let (lat, lon, alt) = source.location?;
            let date = source.date.unwrap_or_else(calsetup::today);
            compassd_model::geo::local_field(lat, lon, alt, date)
                .ok()
                .map(|w| w.declination_deg)
        });
        let heading_offset = match (&self.gnss, self.heading_offset_deg) {
            (Some(p), _) => compassd_core::swing::HeadingOffsetSource::Gnss(p.clone()),
            (None, Some(a)) => compassd_core::swing::HeadingOffsetSource::ByHand(a),
            (None, None) => compassd_core::swing::HeadingOffsetSource::Unknown,
        };
        Ok(compassd_core::swing::SwingOptions {
            input: self.input.clone(),
            calibration: self.calibration.clone(),
            reference,
            known_heading_deg: self.known_heading,
            output: self.output.clone(),
            mount: self.mount,
            heading_offset,
            declination_deg,
            force: self.force,
            gates: cmd::calibration_policy(self.config.as_deref())?,
        })
    }
}

/// `compassd apply`.
#[derive(Debug, Args)]
pub struct ApplyArgs {
    /// Calibration file (TOML) written by `compassd calibrate`.
    #[arg(long, short)]
    pub calibration: PathBuf,
    /// Raw recording (CSV).
    #[arg(long, short)]
    pub input: PathBuf,
    /// Output CSV (default: standard output).
    #[arg(long, short)]
    pub output: Option<PathBuf>,
    /// Magnetic declination, degrees east, for true heading (default: the calibration's, if known).
    #[arg(long, value_name = "DEG", allow_negative_numbers = true)]
    pub declination_deg: Option<f64>,
    /// GNSS velocity recording (`t,speed_mps,track_deg,climb_mps`, `t` on the recording's clock) that aids
    /// the attitude estimator while the vehicle moves.
    #[arg(long, value_name = "FILE")]
    pub gnss: Option<PathBuf>,
    /// Who makes heading, roll and pitch: `auto` (the attitude estimator on a vehicle: the calibration has an
    /// installation layer, or --gnss is given; else each row's own tilt compensation), `estimator`, `plain`.
    /// On a boat give `plain`: in a seaway the estimator's road model is worse than the plain compensation.
    #[arg(long, value_enum, default_value_t = ApplyAttitude::Auto)]
    pub attitude: ApplyAttitude,
}

/// `apply --attitude`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ApplyAttitude {
    /// The estimator on a vehicle, else plain.
    Auto,
    /// The attitude estimator (a road vehicle's model).
    Estimator,
    /// Each row's own tilt compensation (hand-held, turntable, a boat).
    Plain,
}

/// Motion scripts for `synth`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Script {
    /// A person turning the module to random orientations.
    HandHeld,
    /// The paper's 24-position cube.
    Cube,
    /// A car turning circles on flat ground (yaw only: not enough for a full calibration).
    Car,
    /// The paper's turntable: 8 headings at 0°, 10°, 20°, 30° of roll.
    Turntable,
    /// The same module bolted into a vehicle whose own iron (drawn from the seed: hard iron 2-20 µT, soft
    /// iron up to ±3 %) adds to it, driven to --poses stops at random headings on slopes up to ±5°, braking
    /// and cornering in between: a recording for `compassd swing`.
    Vehicle,
    /// The same module and vehicle iron on a road drive of --duration-s: straights at 5-25 m/s, accelerating
    /// and braking at 1.5-3 m/s², bends and junctions (lateral 1.5-4 m/s², yaw rate ≤ 25 °/s), stops of 10-30 s,
    /// slopes ±3°, body pitch and roll with the acceleration, road vibration; with --gnss the receiver's fixes.
    Drive,
    /// The same module and vehicle iron on a boat in a seaway for --duration-s: 2-8 m/s, course changes, roll
    /// ±5-15° and pitch ±3-8° at wave periods of 4-10 s, the waves' orbits, the module 2.7 m from the centre of
    /// rotation; with --gnss the receiver's fixes.
    Seaway,
}

/// `compassd synth`.
#[derive(Debug, Args)]
pub struct SynthArgs {
    /// Motion script.
    #[arg(long, value_enum, default_value = "hand-held")]
    pub script: Script,
    /// Number of static poses (hand-held and car).
    #[arg(long, default_value_t = 60)]
    pub poses: usize,
    /// Seed of the module's random errors, the motion and the noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Module to simulate (TOML written by --module-out); random from --seed when absent.
    #[arg(long)]
    pub module: Option<PathBuf>,
    /// Sample rate, Hz.
    #[arg(long, default_value_t = 50.0)]
    pub rate_hz: f64,
    /// Temperature, °C.
    #[arg(long, default_value_t = 25.0, allow_negative_numbers = true)]
    pub temperature_c: f64,
    /// Temperature ramp from --temperature-c on, °C per second (a module warming or cooling while recorded).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub temperature_ramp_c_per_s: f64,
    /// Raw recording to write.
    #[arg(long, short)]
    pub output: PathBuf,
    /// Truth per sample (t, heading_deg, roll_deg, pitch_deg, still, disturbed).
    #[arg(long)]
    pub truth: Option<PathBuf>,
    /// Write the simulated module's parameters (TOML).
    #[arg(long)]
    pub module_out: Option<PathBuf>,
    /// With `--script turntable`: write the turntable format for `compassd report --turntable` (raw columns plus
    /// ref_heading_deg, ref_roll_deg, ref_pitch_deg; 100 Hz).
    #[arg(long)]
    pub reference: bool,
    /// Drive: length, s (it ends at the end of the stop that follows).
    #[arg(long, default_value_t = 240.0)]
    pub duration_s: f64,
    /// Drive: GNSS recording to write (t,speed_mps,track_deg,climb_mps on the raw CSV's clock).
    #[arg(long, value_name = "PATH")]
    pub gnss: Option<PathBuf>,
    /// Drive: GNSS fixes per second, Hz.
    #[arg(long, default_value_t = 5.0)]
    pub gnss_rate_hz: f64,
    /// Drive: GNSS time offset, s: a fix stamped t carries the velocity of true time t − offset.
    #[arg(long, default_value_t = 0.08, allow_negative_numbers = true)]
    pub gnss_offset_s: f64,
    /// Drive: GNSS velocity noise, m/s (1σ per NED axis).
    #[arg(long, default_value_t = 0.05)]
    pub gnss_noise_mps: f64,
    /// Drive: highest forward acceleration and braking, m/s² (default 3; the lowest is 1.5 or this).
    #[arg(long, value_name = "MPS2")]
    pub max_accel_mps2: Option<f64>,
    /// Drive: largest road slope, degrees (default 3).
    #[arg(long, value_name = "DEG")]
    pub max_slope_deg: Option<f64>,
    /// Drive: body pitch and roll per acceleration, °/(m/s²) (default 0.5).
    #[arg(long, value_name = "DEG_PER_MPS2")]
    pub compliance_deg_per_mps2: Option<f64>,
    /// Drive: road vibration at 25 m/s, m/s² RMS per axis (default 0.45; scales with √speed).
    #[arg(long, value_name = "MPS2")]
    pub vibration_mps2: Option<f64>,
}

/// Highest `synth --rate-hz`, Hz.
const MAX_SYNTH_RATE_HZ: f64 = 10_000.0;

impl DeviceArgs {
    /// The typed device options: the HID id parsed, the port made absolute (but not resolved: a symlink is
    /// followed anew at every reconnect).
    fn options(&self) -> anyhow::Result<DeviceOptions> {
        let port = match &self.port {
            Some(p) if p.is_absolute() => Some(p.clone()),
            Some(p) => Some(
                std::env::current_dir()
                    .context("cannot read the current directory")?
                    .join(p),
            ),
            None => None,
        };
        let hid = match &self.hid {
            Some(hid) => Some(hid.parse::<HidId>().map_err(|e| {
                anyhow::Error::new(UsageError(format!(
                    "--hid {hid}: {e}; give the vendor and product id in hex, e.g. 1209:C0DE"
                )))
            })?),
            None => None,
        };
        Ok(DeviceOptions {
            port,
            hid,
            config: self.config.clone(),
        })
    }
}

impl FieldArgs {
    /// The field source these options describe (the date parsed).
    fn source(&self) -> anyhow::Result<FieldSource> {
        Ok(FieldSource {
            field_ut: self.field_ut,
            location: self
                .lat
                .zip(self.lon)
                .map(|(lat, lon)| (lat, lon, self.alt_m)),
            date: self.date.as_deref().map(calsetup::parse_date).transpose()?,
            declination_deg: self.declination_deg,
        })
    }
}

impl LiveArgs {
    /// `--sim-speed`, checked, with `--simulator`.
    fn simulator_speed(&self) -> anyhow::Result<Option<f64>> {
        if !self.simulator {
            return Ok(None);
        }
        compassd_sim::check_speed(self.sim_speed)?;
        Ok(Some(self.sim_speed))
    }

    fn options(&self) -> anyhow::Result<cmd::calibrate_device::CalibrateDeviceOptions> {
        let simulator_speed = self.simulator_speed()?;
        Ok(cmd::calibrate_device::CalibrateDeviceOptions {
            device: self.device.options()?,
            field: self.field.source()?,
            dry_run: self.dry_run,
            simulator_speed,
            sim_scenario: self.sim_scenario.clone(),
            output_dir: self.output_dir.clone(),
            state_dir: self.state_dir.clone(),
        })
    }

    fn vehicle_options(&self) -> anyhow::Result<cmd::calibrate_vehicle::CalibrateVehicleOptions> {
        let simulator_speed = self.simulator_speed()?;
        Ok(cmd::calibrate_vehicle::CalibrateVehicleOptions {
            device: self.device.options()?,
            field: self.field.source()?,
            dip_deg: self.dip_deg,
            calibration: self.calibration.clone(),
            dry_run: self.dry_run,
            simulator_speed,
            sim_scenario: self.sim_scenario.clone(),
            output_dir: self.output_dir.clone(),
            state_dir: self.state_dir.clone(),
            mount: self.mount,
            gpsd: self.gpsd.clone(),
            gnss: self.gnss.clone(),
        })
    }
}

impl SynthArgs {
    /// The drive (or seaway) and the GNSS asked for, checked.
    fn travel(&self, settings: MotionSettings) -> anyhow::Result<cmd::synth::SynthOutput> {
        let d = DriveParams::default();
        let params = DriveParams {
            duration_s: self.duration_s,
            max_accel_mps2: self.max_accel_mps2.unwrap_or(d.max_accel_mps2),
            min_accel_mps2: d
                .min_accel_mps2
                .min(self.max_accel_mps2.unwrap_or(d.max_accel_mps2)),
            max_slope_deg: self.max_slope_deg.unwrap_or(d.max_slope_deg),
            compliance_deg_per_mps2: self
                .compliance_deg_per_mps2
                .unwrap_or(d.compliance_deg_per_mps2),
            vibration_mps2: self.vibration_mps2.unwrap_or(d.vibration_mps2),
            ..d
        };
        let gnss = GnssSettings {
            rate_hz: self.gnss_rate_hz,
            offset_s: self.gnss_offset_s,
            noise_mps: self.gnss_noise_mps,
        };
        if let Some(why) = gnss.invalid() {
            return Err(UsageError(format!(
                "{why} (check --gnss-rate-hz, --gnss-offset-s, --gnss-noise-mps)"
            ))
            .into());
        }
        let motion = if self.script == Script::Seaway {
            let p = SeawayParams {
                duration_s: self.duration_s,
                vibration_mps2: self
                    .vibration_mps2
                    .unwrap_or(SeawayParams::default().vibration_mps2),
                ..SeawayParams::default()
            };
            if let Some(why) = p.invalid() {
                return Err(UsageError(format!(
                    "--script seaway: {why} (check --duration-s, --vibration-mps2)"
                ))
                .into());
            }
            cmd::synth::TravelMotion::Seaway(p)
        } else {
            if let Some(why) = params.invalid() {
                return Err(UsageError(format!(
                    "--script drive: {why} (check --duration-s, --max-accel-mps2, --max-slope-deg, \
                     --compliance-deg-per-mps2, --vibration-mps2)"
                ))
                .into());
            }
            cmd::synth::TravelMotion::Drive(params)
        };
        Ok(cmd::synth::SynthOutput::Travel {
            motion,
            settings,
            truth: self.truth.clone(),
            gnss: self.gnss.clone().map(|p| (p, gnss)),
        })
    }

    fn options(self) -> anyhow::Result<cmd::synth::SynthOptions> {
        anyhow::ensure!(
            self.gnss.is_none() || matches!(self.script, Script::Drive | Script::Seaway),
            UsageError("--gnss is for --script drive or seaway (a vehicle that travels)".into())
        );
        let what = if self.reference {
            anyhow::ensure!(
                self.script == Script::Turntable,
                UsageError(
                    "--reference is for --script turntable (a recording at known headings and rolls)"
                        .into()
                )
            );
            cmd::synth::SynthOutput::Turntable
        } else {
            anyhow::ensure!(
                self.rate_hz > 0.0 && self.rate_hz <= MAX_SYNTH_RATE_HZ,
                UsageError(format!(
                    "--rate-hz {}: give a rate between 0 and 10000 Hz",
                    self.rate_hz
                ))
            );
            let settings = MotionSettings {
                rate_hz: self.rate_hz,
                temperature_c: self.temperature_c,
                temperature_ramp_c_per_s: self.temperature_ramp_c_per_s,
                ..MotionSettings::default()
            };
            let (script, settings, vehicle) = match self.script {
                Script::HandHeld => (
                    MotionScript::HandHeld { poses: self.poses },
                    settings,
                    false,
                ),
                Script::Cube => (MotionScript::Cube24, settings, false),
                Script::Car => (
                    MotionScript::CarCircles { stops: self.poses },
                    settings,
                    false,
                ),
                Script::Turntable => (MotionScript::paper_turntable(), settings, false),
                Script::Drive | Script::Seaway => {
                    return Ok(cmd::synth::SynthOptions {
                        what: self.travel(settings)?,
                        module: self.module,
                        seed: self.seed,
                        output: self.output,
                        module_out: self.module_out,
                    })
                }
                Script::Vehicle => {
                    let (stations, drive) =
                        compassd_truth::evaluate::vehicle_drive(self.seed, self.poses, 5.0);
                    let settings = MotionSettings {
                        move_s: drive.move_s,
                        move_accel_mps2: drive.move_accel_mps2,
                        ..settings
                    };
                    (MotionScript::Stations { stations }, settings, true)
                }
            };
            cmd::synth::SynthOutput::Recording {
                script,
                settings,
                truth: self.truth,
                vehicle,
            }
        };
        Ok(cmd::synth::SynthOptions {
            module: self.module,
            seed: self.seed,
            what,
            output: self.output,
            module_out: self.module_out,
        })
    }
}

/// Runs the command line: converts the arguments into a command's options, then runs it.
pub fn run_cli(cli: Cli) -> anyhow::Result<()> {
    if cli.calibrate && cli.live.vehicle {
        let opts = cli.live.vehicle_options()?;
        return cmd::block_on(cmd::calibrate_vehicle::calibrate_vehicle(opts));
    }
    if cli.calibrate {
        let opts = cli.live.options()?;
        return cmd::block_on(cmd::calibrate_device::calibrate_device(opts));
    }
    let Some(command) = cli.command else {
        return Err(UsageError(
            "nothing to do: give a command (see `compassd --help`), or --calibrate".into(),
        )
        .into());
    };
    match command {
        Command::Simulate(a) => {
            let opts = compassd_sim::SimulateOptions {
                scenario: a.scenario,
                seed: a.seed,
                device_symlink: a.link,
                speed: a.speed,
                truth: a.truth,
                flash: a.flash,
            };
            cmd::block_on(cmd::simulate::simulate(opts, a.gnss_link))
        }
        Command::Record(a) => {
            let opts = cmd::record::RecordOptions {
                device: a.device.options()?,
                output: a.output,
                seconds: a.seconds,
                gnss_output: a.gnss_output,
            };
            cmd::block_on(cmd::record::record(opts))
        }
        Command::Run(a) => {
            let opts = cmd::run::RunOptions {
                device: a.device.options()?,
                nmea_tcp: a.nmea_tcp,
                nmea_udp: a.nmea_udp,
                json_tcp: a.json_tcp,
                location: a.location()?,
                state_dir: a.state_dir,
            };
            cmd::block_on(cmd::run::run_service(opts))
        }
        Command::Devices(a) => {
            let device = a.device.options()?;
            cmd::block_on(async move {
                let settings = cmd::load_settings(&device)?;
                cmd::devices::list_devices(cmd::devices::DevicesOptions {
                    probe_all: a.probe,
                    settings,
                })
                .await
            })
        }
        Command::Status(a) => {
            let opts = cmd::status::StatusOptions {
                ask_module: a.device.port.is_some() || a.device.hid.is_some(),
                device: a.device.options()?,
                socket: a.socket,
                json: a.json,
            };
            cmd::block_on(cmd::status::status(opts))
        }
        Command::Config { action } => cmd::config::config_command(match action {
            ConfigAction::Default => cmd::config::ConfigCommand::PrintDefault,
            ConfigAction::Check { file } => cmd::config::ConfigCommand::Check(file),
        }),
        Command::Report(a) => cmd::report::write_report_command(compassd_report::ReportOptions {
            calibration: a.calibration,
            input: a.input,
            turntable: a.turntable,
            output: a.output,
        }),
        Command::Calibrate(a) => {
            cmd::calibrate::calibrate_file(&cmd::calibrate::CalibrateOptions {
                field: a.field.source()?,
                input: a.input,
                output: a.output,
                json: a.json,
                force: a.force,
                calibration: cmd::calibration_policy(a.config.as_deref())?,
            })
        }
        Command::Swing(a) => cmd::swing::swing(&a.options()?, a.json),
        Command::Apply(a) => cmd::apply::apply_file(&cmd::apply::ApplyOptions {
            calibration: a.calibration,
            input: a.input,
            output: a.output,
            declination_deg: a.declination_deg,
            gnss: a.gnss,
            mode: match a.attitude {
                ApplyAttitude::Auto => compassd_core::offline::AttitudeMode::Auto,
                ApplyAttitude::Estimator => compassd_core::offline::AttitudeMode::Estimator,
                ApplyAttitude::Plain => compassd_core::offline::AttitudeMode::Plain,
            },
        }),
        Command::Score(a) => cmd::score::score_heading(&cmd::score::ScoreOptions {
            heading: a.heading,
            truth: a.truth,
        }),
        Command::Synth(a) => cmd::synth::synthesize(&a.options()?),
        Command::Write(a) => {
            cmd::block_on(cmd::write::write_calibration(cmd::write::WriteOptions {
                device: a.device.options()?,
                calibration: a.calibration,
                state_dir: a.state_dir,
                force: a.force,
            }))
        }
    }
}

/// The `compassd` program: logging, the command line, the command, and the exit code
/// [`crate::exit_code::code_for`] assigns to its error. Nothing here fails because stdout or stderr is closed:
/// a reader that went away (`compassd calibrate … | head -1`) ends the command with exit 0, as `head` asked.
pub fn main() -> std::process::ExitCode {
    use std::io::Write as _;
    use std::process::ExitCode;
    crate::logging::init();
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        // --help and --version are not errors; a wrong command line is EX_USAGE, not clap's 2.
        Err(e) => {
            let _ = e.print();
            return if e.use_stderr() {
                ExitCode::from(crate::exit::USAGE)
            } else {
                ExitCode::SUCCESS
            };
        }
    };
    // `println!` panics on a closed pipe (Rust ignores SIGPIPE, and `unsafe_code` is forbidden, so the default
    // action cannot be restored): that panic is the reader's choice, not a bug, so it is silent and exits 0.
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        if !is_closed_pipe_panic(info.payload()) {
            default_hook(info);
        }
    }));
    match std::panic::catch_unwind(move || run_cli(cli)) {
        Ok(Ok(())) => ExitCode::SUCCESS,
        Ok(Err(e)) if is_closed_pipe_error(&e) => ExitCode::SUCCESS,
        Ok(Err(e)) => {
            let _ = writeln!(std::io::stderr(), "error: {e:#}");
            ExitCode::from(crate::exit_code::code_for(&e))
        }
        Err(payload) if is_closed_pipe_panic(payload.as_ref()) => ExitCode::SUCCESS,
        Err(payload) => std::panic::resume_unwind(payload),
    }
}

/// The panic of `print!`/`eprint!` on a closed pipe ("failed printing to stdout: Broken pipe (os error 32)").
fn is_closed_pipe_panic(payload: &(dyn std::any::Any + Send)) -> bool {
    let text = payload
        .downcast_ref::<String>()
        .map(String::as_str)
        .or_else(|| payload.downcast_ref::<&str>().copied())
        .unwrap_or("");
    text.starts_with("failed printing to std") && text.contains("Broken pipe")
}

/// An error that is a write to a closed pipe: the commands other than `run` write to no socket, so this is
/// their standard output (or error) closed by its reader (`compassd apply … | head`).
fn is_closed_pipe_error(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
            || c.downcast_ref::<csv::Error>().is_some_and(|e| {
                matches!(e.kind(), csv::ErrorKind::Io(io) if io.kind() == std::io::ErrorKind::BrokenPipe)
            })
    })
}
