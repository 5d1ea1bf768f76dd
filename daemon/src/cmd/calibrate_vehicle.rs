//! `compassd --calibrate --vehicle`: the installation layer estimated live while driving, written back verified.

use std::path::PathBuf;

use anyhow::Context;
use compassd_host::transport::TransportSpec;
use tokio_util::sync::CancellationToken;

use super::{connect, load_settings, shutdown_on_signals, start_simulator, DeviceOptions};
use crate::live_vehicle::{calibrate_vehicle_live, VehicleError, VehicleOptions};
use compassd_core::calsetup::{
    load_calibration, local_field_ref, ArgumentError, FieldSource, SetupError,
};

/// The simulated vehicle `--simulator --vehicle` drives when no scenario is given.
const VEHICLE_SCENARIO: &str = include_str!("../../../scenarios/vehicle.toml");

/// Options of `compassd --calibrate --vehicle`.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct CalibrateVehicleOptions {
    /// The module.
    pub device: DeviceOptions,
    /// The local field (the configuration's location fills in what this leaves out).
    pub field: FieldSource,
    /// The local dip, with an explicit field.
    pub dip_deg: Option<f64>,
    /// The module's calibration file; `None`: the state directory's.
    pub calibration: Option<PathBuf>,
    /// Do everything but the write to the module.
    pub dry_run: bool,
    /// Drive the built-in simulator, at this speed-up (checked), instead of a real vehicle.
    pub simulator_speed: Option<f64>,
    /// The simulator's scenario (default: [`VEHICLE_SCENARIO`]).
    pub sim_scenario: Option<PathBuf>,
    /// Directory for the calibration with both layers, the deviation card and the drive's recording.
    pub output_dir: PathBuf,
    /// The service's state directory (`--state-dir`), over the configuration's `service.state_dir`.
    pub state_dir: Option<PathBuf>,
    /// How the module sits in the vehicle; `None`: the configuration's `[installation] mount`.
    pub mount: Option<compassd_model::mount::Mount>,
    /// gpsd's address (`--gpsd HOST:PORT`), for the heading offset A from the course.
    pub gpsd: Option<String>,
    /// A GNSS recording on the drive's clock (`--gnss FILE`), for A.
    pub gnss: Option<PathBuf>,
}

/// The GNSS for A (`--gpsd`, `--gnss`), with the declination (`--declination-deg`, else the World Magnetic
/// Model's at the location given or configured); `None` without either flag.
fn vehicle_gnss(
    args: &CalibrateVehicleOptions,
    field: &FieldSource,
    settings: &compassd_config::Settings,
) -> anyhow::Result<Option<crate::live_vehicle::VehicleGnss>> {
    if args.gpsd.is_none() && args.gnss.is_none() {
        return Ok(None);
    }
    let declination_deg = field
        .declination_deg
        .or(settings.location.declination_deg)
        .or_else(|| {
            compassd_core::calsetup::references(field, "vehicle")
                .ok()
                .and_then(|r| r.conditions.declination_deg)
        })
        .ok_or(SetupError::Usage(ArgumentError::GnssWithoutDeclination))?;
    let gpsd = match &args.gpsd {
        Some(a) => Some(
            std::net::ToSocketAddrs::to_socket_addrs(a.as_str())
                .ok()
                .and_then(|mut it| it.next())
                .ok_or_else(|| {
                    crate::exit::UsageError(format!(
                        "--gpsd {a}: not a HOST:PORT that resolves (gpsd listens on localhost:2947 by default)"
                    ))
                })?,
        ),
        None => None,
    };
    Ok(Some(crate::live_vehicle::VehicleGnss {
        gpsd,
        file: args.gnss.clone(),
        declination_deg,
    }))
}

/// `compassd --calibrate --vehicle`.
pub(crate) async fn calibrate_vehicle(args: CalibrateVehicleOptions) -> anyhow::Result<()> {
    let mut settings = load_settings(&args.device)?;
    if let Some(d) = &args.state_dir {
        settings.service.state_dir.clone_from(d);
    }
    let (module, module_path) = module_calibration(&args, &settings)?;
    let mut field = args.field.clone();
    if field.field_ut.is_none() && field.location.is_none() {
        field.field_ut = settings.location.field_ut;
        field.location = settings.location.position;
    }
    let reference = local_field_ref(&field, args.dip_deg)?;
    let gnss = vehicle_gnss(&args, &field, &settings)?;
    std::fs::create_dir_all(&args.output_dir)
        .with_context(|| format!("{}: cannot create", args.output_dir.display()))?;
    let sim_shutdown = CancellationToken::new();
    let _stop_sim = sim_shutdown.clone().drop_guard();
    let (spec, _sim) = the_module(&args, &settings, &sim_shutdown).await?;
    eprintln!(
        "module calibration {} from {}; local field {:.2} µT, dip {:.2}°",
        module.id,
        module_path.display(),
        reference.field_ut,
        reference.dip_deg
    );
    let opts = VehicleOptions {
        module,
        reference,
        dry_run: args.dry_run || settings.calibration.dry_run,
        output_dir: args.output_dir.clone(),
        calibration: settings.calibration,
        rate_hz: settings.device.sample_rate_hz,
        source: spec.to_string(),
        mount: match args.mount {
            Some(m) => m,
            None => compassd_model::mount::Mount::parse(&settings.installation.mount)
                .context("[installation] mount in the configuration")?,
        },
        gnss,
    };
    eprintln!("mount {} (module axes → vehicle axes)", opts.mount);
    let shutdown = shutdown_on_signals();
    let (mut link, mut events) = connect(&spec, &settings).await?;
    let outcome = calibrate_vehicle_live(&mut link, &mut events, &opts, &shutdown)
        .await
        .map_err(|e| match e {
            // The advice names the module as `compassd status` takes it (`--hid` for a HID module).
            VehicleError::Write { saved, error } => VehicleError::Write {
                saved,
                error: error.on_module(&spec),
            },
            other => other,
        })?;
    print_outcome(&outcome, &opts);
    match outcome.write {
        Some(w) => {
            println!(
                "the new calibration is in force (verified): {} parameters read back, committed CRC-32C {:08x}, calibration id {:08x}",
                w.parameters, w.stored_crc, w.calibration_id
            );
            // Verified regardless (every claim was read back), but a link that replays or delays frames is worth
            // knowing about before the next write.
            if let Some(warning) = w.link_warning() {
                eprintln!("warning: {warning}");
            }
            // The simulated vehicle is not the module the service serves.
            if args.simulator_speed.is_none() {
                super::calibrate_device::record_for_the_service(
                    &settings.service.state_dir,
                    &outcome.file,
                    &opts.output_dir.join("installed.toml"),
                );
            }
        }
        None => println!("dry run: nothing was written to the module"),
    }
    Ok(())
}

/// The module's own calibration: `--calibration`, else the state directory's; its path.
fn module_calibration(
    args: &CalibrateVehicleOptions,
    settings: &compassd_config::Settings,
) -> anyhow::Result<(compassd_core::calfile::CalibrationFile, PathBuf)> {
    // The state directory holds the served module's calibration (`--calibrate --simulator` records none), not
    // the simulated vehicle's module: under it the swing would fit that module's errors as the car's iron.
    if args.simulator_speed.is_some() && args.calibration.is_none() {
        return Err(crate::exit::UsageError(format!(
            "--vehicle --simulator needs the simulated module's own calibration: give --calibration FILE (the \
             state directory's, {}, is the served module's, and `--calibrate --simulator` records nothing \
             there); for the default scenario: `compassd --calibrate --simulator --sim-scenario \
             scenarios/vehicle-bench.toml --field-ut 48.5 --output-dir bench`, then --calibration \
             bench/calibration.toml",
            settings.service.state_dir.join("calibration.toml").display()
        ))
        .into());
    }
    let module_path = args
        .calibration
        .clone()
        .unwrap_or_else(|| settings.service.state_dir.join("calibration.toml"));
    if args.calibration.is_none() && !module_path.exists() {
        return Err(
            SetupError::from(ArgumentError::NoModuleCalibration { path: module_path }).into(),
        );
    }
    Ok((load_calibration(&module_path)?, module_path))
}

/// The module to drive with: the configured one, or the built-in simulator (`--simulator`), stopped with
/// `sim_shutdown`.
async fn the_module(
    args: &CalibrateVehicleOptions,
    settings: &compassd_config::Settings,
    sim_shutdown: &CancellationToken,
) -> anyhow::Result<(TransportSpec, Option<compassd_sim::SimHandle>)> {
    let Some(sim_speed) = args.simulator_speed else {
        return Ok((TransportSpec::from(settings.device.transport.clone()), None));
    };
    let scenario = match &args.sim_scenario {
        Some(p) => compassd_sim::Scenario::load(p)?,
        None => compassd_sim::Scenario::from_toml_str(VEHICLE_SCENARIO)
            .context("the built-in vehicle scenario")?,
    };
    let (spec, handle) = start_simulator(
        scenario,
        sim_speed,
        &args.output_dir,
        false,
        sim_shutdown.clone(),
    )
    .await?;
    Ok((spec, Some(handle)))
}

/// The installation found, the card and where both were saved.
fn print_outcome(outcome: &crate::live_vehicle::VehicleOutcome, opts: &VehicleOptions) {
    for note in &outcome.notes {
        eprintln!("{note}");
    }
    print!(
        "{}",
        compassd_core::swing::summary_with(
            &outcome.installation,
            &outcome.card,
            "swing",
            if opts.gnss.is_some() {
                "measured from the GNSS course (the heading offset below)"
            } else {
                compassd_core::swing::LIVE_A_ADVICE
            }
        )
    );
    if let Some(section) = &outcome.file.installation {
        print!("{}", compassd_core::swing::mounting_summary(section));
    }
    // The HTML report draws a module calibration over its own recording's poses: the drive is not that
    // recording (its stops are level, at many headings), so there is none here; the card is deviation.json.
    println!(
        "deviation card written to {} (the HTML report is the bench calibration's: compassd report on its \
         recording)",
        opts.output_dir.join("deviation.json").display()
    );
    println!(
        "calibration {} (module and installation) saved in {} ({:.0} s of driving)",
        outcome.file.id,
        opts.output_dir.join("installed.toml").display(),
        outcome.elapsed_s
    );
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use crate::exit::USAGE;
    use crate::exit_code::code_for;

    fn options(state_dir: &std::path::Path, simulator: bool) -> CalibrateVehicleOptions {
        CalibrateVehicleOptions {
            device: DeviceOptions {
                port: None,
                hid: None,
                config: None,
            },
            field: FieldSource::default(),
            dip_deg: None,
            calibration: None,
            dry_run: false,
            simulator_speed: simulator.then_some(10.0),
            sim_scenario: None,
            output_dir: state_dir.join("out"),
            state_dir: Some(state_dir.to_path_buf()),
            mount: None,
            gpsd: None,
            gnss: None,
        }
    }

    fn settings(state_dir: &std::path::Path) -> compassd_config::Settings {
        let mut s = compassd_config::Settings::new(&compassd_config::Config::default()).unwrap();
        s.service.state_dir = state_dir.to_path_buf();
        s
    }

    /// `--calibrate --vehicle --simulator` took the state directory's calibration, the served module's (or
    /// none: exit 64 asking for `--calibration` with no word of how to make the simulated module's), and
    /// fitted the other module's errors as the car's iron.
    #[test]
    fn the_simulator_is_not_given_the_state_directorys_calibration() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("calibration.toml"), "the served module's\n").unwrap();
        let args = options(dir.path(), true);
        let e = module_calibration(&args, &settings(dir.path())).unwrap_err();
        assert!(
            e.downcast_ref::<crate::exit::UsageError>().is_some(),
            "{e:#}"
        );
        assert_eq!(code_for(&e), USAGE, "{e:#}");
        let text = format!("{e:#}");
        assert!(text.contains("--calibration FILE"), "{text}");
        assert!(text.contains("scenarios/vehicle-bench.toml"), "{text}");
    }

    /// A real module still defaults to the state directory's calibration, and says where it looked.
    #[test]
    fn a_real_module_without_a_recorded_calibration_is_told_where_it_was_looked_for() {
        let dir = tempfile::tempdir().unwrap();
        let args = options(dir.path(), false);
        let e = module_calibration(&args, &settings(dir.path())).unwrap_err();
        let text = format!("{e:#}");
        assert!(text.contains("calibration.toml does not exist"), "{text}");
    }
}
