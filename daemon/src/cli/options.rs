//! The second stage: the flags of [`super::flags`] turned into the typed, validated options of
//! [`crate::cmd`] (dates and HID ids parsed, ranges checked, paths made absolute), one [`Job`] per command
//! line. A wrong value is a [`UsageError`] that names the flag and says what it takes.

use anyhow::Context;
use compassd_config::HidId;
use compassd_core::calsetup::{self, FieldSource};
use compassd_truth::drive::{DriveParams, GnssSettings};
use compassd_truth::seaway::SeawayParams;
use compassd_truth::{MotionScript, MotionSettings};

use super::flags::{
    ApplyAttitude, ApplyVehicle, Cli, Command, ConfigAction, DeviceArgs, FieldArgs, LiveArgs,
    RunArgs, Script, SwingArgs, SynthArgs,
};
use crate::cmd::{self, DeviceOptions};
use crate::exit::UsageError;

/// What a command line asks for, every option checked: [`super::run_cli`] runs it.
pub(super) enum Job {
    CalibrateVehicle(cmd::calibrate_vehicle::CalibrateVehicleOptions),
    CalibrateDevice(cmd::calibrate_device::CalibrateDeviceOptions),
    Simulate(compassd_sim::SimulateOptions, Option<std::path::PathBuf>),
    Record(cmd::record::RecordOptions),
    Run(cmd::run::RunOptions),
    /// The configuration is read when the job runs (it is the command's first step).
    Devices {
        device: DeviceOptions,
        probe_all: bool,
    },
    Status(cmd::status::StatusOptions),
    Config(cmd::config::ConfigCommand),
    Report(compassd_report::ReportOptions),
    Calibrate(cmd::calibrate::CalibrateOptions),
    Swing(compassd_core::swing::SwingOptions, bool),
    Apply(cmd::apply::ApplyOptions),
    Score(cmd::score::ScoreOptions),
    Synth(cmd::synth::SynthOptions),
    Write(cmd::write::WriteOptions),
}

/// `apply --antenna-m X,Y,Z` and `--antenna-at-module`, as `installation.antenna_m` and
/// `installation.antenna_at_module`: three finite distances within ±50 m; none given or `0,0,0`, not declared
/// (the estimator estimates it); at the module, declared at zero (with a non-zero `--antenna-m`, refused).
fn antenna_m(given: Option<&[f64]>, at_module: bool) -> Result<Option<[f64; 3]>, UsageError> {
    let Some(v) = given else {
        return Ok(at_module.then_some([0.0; 3]));
    };
    match <[f64; 3]>::try_from(v) {
        Ok(r) if r.iter().all(|x| x.is_finite() && x.abs() <= 50.0) => {
            if at_module && r != [0.0; 3] {
                return Err(UsageError(format!(
                    "--antenna-at-module and --antenna-m {} say two places for the GNSS antenna: give one",
                    v.iter().map(f64::to_string).collect::<Vec<_>>().join(",")
                )));
            }
            Ok(if at_module {
                Some([0.0; 3])
            } else {
                (r != [0.0; 3]).then_some(r)
            })
        }
        _ => Err(UsageError(format!(
            "--antenna-m takes three distances in metres from the module, X,Y,Z (forward, starboard, down), each within ±50 m, such as -1.2,0,-1; got {}",
            v.iter().map(f64::to_string).collect::<Vec<_>>().join(",")
        ))),
    }
}

/// `--declination-deg D`: a finite angle within ±180° (east positive), as `location.declination_deg` and
/// `run --declination-deg` take it; `calibrate`, `swing`, `--calibrate` and `apply` took 400 or NaN as given.
fn declination_deg(given: Option<f64>) -> Result<Option<f64>, UsageError> {
    match given {
        Some(d) if !(-180.0..=180.0).contains(&d) => Err(UsageError(format!(
            "--declination-deg {d}: expected a number between -180 and 180 (degrees, east positive)"
        ))),
        _ => Ok(given),
    }
}

/// `apply --attitude plain` solves each row on its own: it has no use for a GNSS recording or where its
/// antenna was, and taking them silently would let a user believe the heading was aided.
fn plain_takes_no_gnss(a: &super::flags::ApplyArgs) -> Result<(), UsageError> {
    if !matches!(a.attitude, ApplyAttitude::Plain) {
        return Ok(());
    }
    let ignored: Vec<&str> = [
        a.gnss.is_some().then_some("--gnss"),
        a.antenna_m.is_some().then_some("--antenna-m"),
        a.antenna_at_module.then_some("--antenna-at-module"),
    ]
    .into_iter()
    .flatten()
    .collect();
    if ignored.is_empty() {
        return Ok(());
    }
    Err(UsageError(format!(
        "--attitude plain uses no GNSS, so {} would be ignored: leave {} out, or use --attitude estimator \
         (or auto) for a heading aided by the GNSS recording",
        ignored.join(" and "),
        if ignored.len() == 1 { "it" } else { "them" }
    )))
}

impl Cli {
    /// The job this command line asks for, its options checked.
    pub(super) fn job(self) -> anyhow::Result<Job> {
        if self.calibrate && self.live.vehicle {
            return Ok(Job::CalibrateVehicle(self.live.vehicle_options()?));
        }
        if self.calibrate {
            return Ok(Job::CalibrateDevice(self.live.options()?));
        }
        let Some(command) = self.command else {
            return Err(UsageError(
                "nothing to do: give a command (see `compassd --help`), or --calibrate".into(),
            )
            .into());
        };
        Ok(match command {
            Command::Simulate(a) => Job::Simulate(
                compassd_sim::SimulateOptions {
                    scenario: a.scenario,
                    seed: a.seed,
                    device_symlink: a.link,
                    speed: a.speed,
                    truth: a.truth,
                    flash: a.flash,
                },
                a.gnss_link,
            ),
            Command::Record(a) => Job::Record(cmd::record::RecordOptions {
                device: a.device.options()?,
                output: a.output,
                seconds: a.seconds,
                gnss_output: a.gnss_output,
            }),
            Command::Run(a) => Job::Run(cmd::run::RunOptions {
                device: a.device.options()?,
                nmea_tcp: a.nmea_tcp,
                nmea_udp: a.nmea_udp,
                json_tcp: a.json_tcp,
                location: a.location()?,
                state_dir: a.state_dir,
            }),
            Command::Devices(a) => Job::Devices {
                device: a.device.options()?,
                probe_all: a.probe,
            },
            Command::Status(a) => Job::Status(cmd::status::StatusOptions {
                ask_module: a.device.port.is_some() || a.device.hid.is_some(),
                device: a.device.options()?,
                socket: a.socket,
                json: a.json,
            }),
            Command::Config { action } => Job::Config(match action {
                ConfigAction::Default => cmd::config::ConfigCommand::PrintDefault,
                ConfigAction::Check { file } => cmd::config::ConfigCommand::Check(file),
            }),
            Command::Report(a) => Job::Report(compassd_report::ReportOptions {
                calibration: a.calibration,
                input: a.input,
                turntable: a.turntable,
                output: a.output,
            }),
            Command::Calibrate(a) => Job::Calibrate(cmd::calibrate::CalibrateOptions {
                field: a.field.source()?,
                input: a.input,
                output: a.output,
                json: a.json,
                force: a.force,
                calibration: cmd::calibration_policy(a.config.as_deref())?,
            }),
            Command::Swing(a) => Job::Swing(a.options()?, a.json),
            Command::Apply(a) => Job::Apply(cmd::apply::ApplyOptions {
                declination_deg: {
                    plain_takes_no_gnss(&a)?;
                    declination_deg(a.declination_deg)?
                },
                calibration: a.calibration,
                input: a.input,
                output: a.output,
                gnss: a.gnss,
                mode: match a.attitude {
                    ApplyAttitude::Auto => compassd_core::offline::AttitudeMode::Auto,
                    ApplyAttitude::Estimator => compassd_core::offline::AttitudeMode::Estimator,
                    ApplyAttitude::Plain => compassd_core::offline::AttitudeMode::Plain,
                },
                antenna_m: antenna_m(a.antenna_m.as_deref(), a.antenna_at_module)?,
                vehicle: match a.vehicle {
                    ApplyVehicle::Land => compassd_config::VehicleKind::Land,
                    ApplyVehicle::Boat => compassd_config::VehicleKind::Boat,
                },
            }),
            Command::Score(a) => Job::Score(cmd::score::ScoreOptions {
                heading: a.heading,
                truth: a.truth,
            }),
            Command::Synth(a) => Job::Synth(a.options()?),
            Command::Write(a) => Job::Write(cmd::write::WriteOptions {
                device: a.device.options()?,
                calibration: a.calibration,
                state_dir: a.state_dir,
                force: a.force,
            }),
        })
    }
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
        let p = &self.position;
        Ok(cmd::run::RunLocation {
            position: match (
                check("--lat", p.lat, -90.0, 90.0)?,
                check("--lon", p.lon, -180.0, 180.0)?,
            ) {
                (Some(lat), Some(lon)) => Some((lat, lon)),
                _ => None,
            },
            altitude_m: check("--alt-m", p.alt_m, -1000.0, 850_000.0)?,
            declination_deg: check("--declination-deg", p.declination_deg, -180.0, 180.0)?,
        })
    }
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
        let p = &self.position;
        Ok(FieldSource {
            field_ut: self.field_ut,
            location: p
                .lat
                .zip(p.lon)
                .map(|(lat, lon)| (lat, lon, p.alt_m.unwrap_or(0.0))),
            date: self.date.as_deref().map(calsetup::parse_date).transpose()?,
            declination_deg: declination_deg(p.declination_deg)?,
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
                    "--rate-hz {}: give a rate above 0 and at most 10000 Hz (a module streams 10-100 Hz)",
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

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn the_antenna_flag_takes_three_finite_distances_within_50_m() {
        // As the config's keys: 0,0,0 is not declared (estimated), the module is its own flag.
        assert_eq!(antenna_m(None, false), Ok(None));
        assert_eq!(antenna_m(Some(&[0.0, 0.0, 0.0]), false), Ok(None));
        assert_eq!(antenna_m(None, true), Ok(Some([0.0; 3])));
        assert_eq!(antenna_m(Some(&[0.0, 0.0, 0.0]), true), Ok(Some([0.0; 3])));
        assert_eq!(
            antenna_m(Some(&[-1.2, 0.0, -1.0]), false),
            Ok(Some([-1.2, 0.0, -1.0]))
        );
        let e = antenna_m(Some(&[-1.2, 0.0, -1.0]), true).unwrap_err();
        assert!(
            e.0.starts_with("--antenna-at-module and --antenna-m -1.2,0,-1 say two places"),
            "{e}"
        );
        for bad in [
            &[1.0, 2.0][..],
            &[1.0, 2.0, 3.0, 4.0],
            &[0.0, 0.0, 50.5],
            &[f64::NAN, 0.0, 0.0],
            &[f64::INFINITY, 0.0, 0.0],
        ] {
            let e = antenna_m(Some(bad), false).unwrap_err();
            assert!(e.0.starts_with("--antenna-m takes three distances"), "{e}");
        }
    }

    /// The job a command line gives, or the usage error's text.
    fn usage_error(args: &[&str]) -> Option<String> {
        use clap::Parser as _;
        let cli = Cli::try_parse_from(std::iter::once("compassd").chain(args.iter().copied()))
            .unwrap_or_else(|e| panic!("{args:?} does not parse: {e}"));
        match cli.job() {
            Ok(_) => None,
            Err(e) => {
                assert!(e.is::<UsageError>(), "{args:?}: not a usage error: {e:#}");
                Some(e.to_string())
            }
        }
    }

    /// Every command with `--declination-deg` refuses what is not an angle within ±180° (`calibrate`,
    /// `swing`, `--calibrate` and `apply` took 400 and NaN), and takes a western declination.
    #[test]
    fn every_declination_flag_takes_an_angle_within_180_degrees() {
        let commands: [&[&str]; 4] = [
            &["apply", "--calibration", "c.toml", "--input", "r.csv"],
            &["calibrate", "--input", "r.csv", "--field-ut", "50"],
            &[
                "swing",
                "--input",
                "d.csv",
                "--calibration",
                "c.toml",
                "--field-ut",
                "50",
                "--dip-deg",
                "60",
            ],
            &["--calibrate", "--field-ut", "50", "--port", "/dev/null"],
        ];
        for command in commands {
            for bad in ["400", "-180.5", "NaN", "inf"] {
                let args: Vec<&str> = command
                    .iter()
                    .copied()
                    .chain(["--declination-deg", bad])
                    .collect();
                let e = usage_error(&args).unwrap_or_else(|| panic!("{args:?} was taken"));
                assert!(
                    e.starts_with(&format!(
                        "--declination-deg {}",
                        bad.parse::<f64>().unwrap()
                    )),
                    "{e}"
                );
                assert!(e.contains("between -180 and 180"), "{e}");
            }
            let args: Vec<&str> = command
                .iter()
                .copied()
                .chain(["--declination-deg", "-3.5"])
                .collect();
            assert_eq!(usage_error(&args), None, "{args:?}");
        }
    }

    /// `apply --attitude plain` with `--gnss` or `--antenna-m` is refused naming what would be ignored (it
    /// wrote a plain heading and said nothing); with the estimator both are taken.
    #[test]
    fn apply_plain_refuses_a_gnss_recording_it_would_ignore() {
        fn with<'a>(extra: &[&'a str]) -> Vec<&'a str> {
            ["apply", "--calibration", "c.toml", "--input", "r.csv"]
                .into_iter()
                .chain(extra.iter().copied())
                .collect()
        }
        let e = usage_error(&with(&["--attitude", "plain", "--gnss", "g.csv"])).unwrap();
        assert!(
            e.starts_with("--attitude plain uses no GNSS, so --gnss would be ignored"),
            "{e}"
        );
        assert!(e.contains("--attitude estimator"), "{e}");
        let e = usage_error(&with(&[
            "--attitude",
            "plain",
            "--gnss",
            "g.csv",
            "--antenna-m",
            "-1,0,-1",
        ]))
        .unwrap();
        assert!(e.contains("--gnss and --antenna-m would be ignored"), "{e}");
        let e = usage_error(&with(&["--attitude", "plain", "--antenna-at-module"])).unwrap();
        assert!(e.contains("so --antenna-at-module would be ignored"), "{e}");
        assert_eq!(usage_error(&with(&["--attitude", "plain"])), None);
        for attitude in ["auto", "estimator"] {
            assert_eq!(
                usage_error(&with(&[
                    "--attitude",
                    attitude,
                    "--gnss",
                    "g.csv",
                    "--antenna-m",
                    "-1,0,-1"
                ])),
                None
            );
        }
    }

    /// `synth --rate-hz 0` was refused with "give a rate between 0 and 10000 Hz", which 0 is; `-5` (and
    /// `calibrate --field-ut -5`) with clap's "unexpected argument '-5' found" instead of the range.
    #[test]
    fn synth_says_which_rates_it_takes() {
        for bad in ["0", "-5", "20000", "NaN"] {
            let e = usage_error(&["synth", "--output", "r.csv", "--rate-hz", bad]).unwrap();
            assert!(
                e.ends_with(
                    "give a rate above 0 and at most 10000 Hz (a module streams 10-100 Hz)"
                ),
                "{e}"
            );
        }
        assert_eq!(
            usage_error(&["synth", "--output", "r.csv", "--rate-hz", "100"]),
            None
        );
        // It parses now, so the field's own check (1-1000 µT) is what answers, when the command runs.
        let _ = usage_error(&["calibrate", "--input", "r.csv", "--field-ut", "-5"]);
    }
}
