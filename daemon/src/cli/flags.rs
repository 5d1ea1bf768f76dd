//! The first stage: the command line as the user typed it, one clap struct per command. Nothing here checks
//! a range or parses a value clap cannot (a date, a HID id): [`super::options`] does, into the commands' typed
//! options. A flag two commands share is one struct, flattened into both ([`DeviceArgs`], [`PositionArgs`],
//! [`FieldArgs`]).

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand, ValueEnum};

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
    /// to a second pty on which the vehicle's GNSS receiver sends NMEA 0183 RMC, GGA and VTG. Its UTC runs at
    /// `--speed` × wall time: for `record` or the service through gpsd use `--speed 1` (they map fixes at wall time).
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
// The position flags are `run`'s overrides of the configuration's keys, and say which.
#[command(
    mut_arg("lat", |a| a.help(
        "Latitude, degrees north (location.latitude_deg). With --lon, the World Magnetic Model gives the \
         declination, so true heading (HDT) is served"
    )),
    mut_arg("lon", |a| a.help("Longitude, degrees east (location.longitude_deg)")),
    mut_arg("alt_m", |a| a.help("Altitude above the WGS 84 ellipsoid, metres (location.altitude_m)")),
    mut_arg("declination_deg", |a| a.help(
        "Magnetic declination, degrees east (location.declination_deg; overrides the model's)"
    ))
)]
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
    /// Where the vehicle is (the configuration's `[location]` keys), for the declination.
    #[command(flatten)]
    pub position: PositionArgs,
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
    #[arg(long, value_name = "UT", conflicts_with_all = ["lat", "lon"], allow_negative_numbers = true)]
    pub field_ut: Option<f64>,
    /// Where the field is taken from the World Magnetic Model.
    #[command(flatten)]
    pub position: PositionArgs,
    /// Date for the World Magnetic Model, YYYY-MM-DD (default: today).
    #[arg(long, value_name = "YYYY-MM-DD", requires = "lat")]
    pub date: Option<String>,
}

/// A place on the WGS 84 ellipsoid and the declination there: the position flags of the commands that
/// calibrate (in [`FieldArgs`]) and of `run` (which words their help as the configuration keys they override).
#[derive(Debug, Clone, Args)]
pub struct PositionArgs {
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
    /// Altitude above the WGS 84 ellipsoid, metres (default: 0).
    #[arg(
        long,
        value_name = "M",
        requires = "lat",
        allow_negative_numbers = true
    )]
    pub alt_m: Option<f64>,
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
    /// A boat with its --gnss and --antenna-m: `estimator` (a seaway is detected and served by the marine
    /// filter, from the first sample with --vehicle boat); a boat without GNSS: --vehicle boat (the plain
    /// tilt compensation's headings with the marine model's 1σ; undeclared, the seconds before the detection
    /// make the estimator worse).
    #[arg(long, value_enum, default_value_t = ApplyAttitude::Auto)]
    pub attitude: ApplyAttitude,
    /// Where the GNSS antenna was from the module, metres in the vehicle's axes: forward, starboard, down (a
    /// roof antenna 1.2 m behind and 1 m above: -1.2,0,-1), as `installation.antenna_m` tells the service.
    /// The estimator predicts each --gnss fix as the module's velocity plus the antenna's turn about it.
    /// Not given, or 0,0,0 (as `installation.antenna_m = [0, 0, 0]`): not declared, the estimator estimates
    /// it; an antenna at the module is --antenna-at-module.
    #[arg(
        long,
        value_name = "X,Y,Z",
        value_delimiter = ',',
        allow_hyphen_values = true
    )]
    pub antenna_m: Option<Vec<f64>>,
    /// The GNSS antenna was at the module (a mast-head unit with the receiver inside), as
    /// `installation.antenna_at_module = true` tells the service: declared there, not estimated.
    #[arg(long)]
    pub antenna_at_module: bool,
    /// What the vehicle is, as `installation.vehicle` tells the service: `land` (the seaway detected from the
    /// --gnss fixes or the swing; undecided until then) or `boat` (the marine model from the first sample, the
    /// estimator under `--attitude auto` with or without --gnss or a swing). The calibration file does not
    /// record it.
    #[arg(long, value_enum, default_value_t = ApplyVehicle::Land)]
    pub vehicle: ApplyVehicle,
}

/// `apply --vehicle`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ApplyVehicle {
    /// A land vehicle (`installation.vehicle = "land"`): a seaway only when detected.
    Land,
    /// A declared boat (`installation.vehicle = "boat"`).
    Boat,
}

/// `apply --attitude`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ApplyAttitude {
    /// The estimator on a vehicle, else plain.
    Auto,
    /// The attitude estimator (the road model; a seaway detected: the marine filter with GNSS, else plain).
    Estimator,
    /// Each row's own tilt compensation (hand-held, turntable). A boat without GNSS: `--vehicle boat` serves
    /// the same headings with the marine model's 1σ.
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
    #[arg(long, default_value_t = 50.0, allow_negative_numbers = true)]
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
