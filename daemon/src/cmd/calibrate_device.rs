//! `compassd --calibrate`: the one-shot live calibration with verified write-back.

use std::path::PathBuf;

use anyhow::Context;
use compassd_host::transport::TransportSpec;
use tokio_util::sync::CancellationToken;

use super::{connect, load_settings, shutdown_on_signals, start_simulator, DeviceOptions};
use crate::live::{calibrate_live_replug, LiveError, LiveOptions, Replug, REPLUG_WAIT};
use compassd_core::calsetup::FieldSource;

/// Options of `compassd --calibrate`.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct CalibrateDeviceOptions {
    /// The module.
    pub device: DeviceOptions,
    /// The local field (the configuration's location fills in what this leaves out).
    pub field: FieldSource,
    /// Do everything but the write to the module.
    pub dry_run: bool,
    /// Calibrate the built-in simulator, at this speed-up (checked), instead of a real module.
    pub simulator_speed: Option<f64>,
    /// The simulator's scenario (default: a hand-held module).
    pub sim_scenario: Option<PathBuf>,
    /// Directory for the calibration file, the quality report, the raw recording and the HTML report.
    pub output_dir: PathBuf,
    /// The service's state directory (`--state-dir`), over the configuration's `service.state_dir`.
    pub state_dir: Option<PathBuf>,
}

/// `compassd --calibrate`: calibrates the module (or the built-in simulator) live and writes the result back.
pub(crate) async fn calibrate_device(args: CalibrateDeviceOptions) -> anyhow::Result<()> {
    let mut settings = load_settings(&args.device)?;
    if let Some(d) = &args.state_dir {
        settings.service.state_dir.clone_from(d);
    }
    let sim_shutdown = CancellationToken::new();
    let _stop_sim = sim_shutdown.clone().drop_guard();
    let (spec, _sim) = if let Some(sim_speed) = args.simulator_speed {
        let scenario = match &args.sim_scenario {
            Some(p) => compassd_sim::Scenario::load(p)?,
            None => compassd_sim::Scenario::default(),
        };
        // The simulator runs until this command ends (the drop guard cancels it).
        let (spec, handle) = start_simulator(
            scenario,
            sim_speed,
            &args.output_dir,
            true,
            sim_shutdown.clone(),
        )
        .await?;
        (spec, Some(handle))
    } else {
        (TransportSpec::from(settings.device.transport.clone()), None)
    };
    let mut field = args.field.clone();
    // The config's location fills in what the flags leave out.
    if field.field_ut.is_none() && field.location.is_none() {
        field.field_ut = settings.location.field_ut;
        field.location = settings.location.position;
    }
    field.declination_deg = field.declination_deg.or(settings.location.declination_deg);
    let opts = LiveOptions {
        field,
        dry_run: args.dry_run || settings.calibration.dry_run,
        output_dir: args.output_dir.clone(),
        calibration: settings.calibration,
        timeout_s: settings.calibration.timeout.as_secs_f64(),
        rate_hz: settings.device.sample_rate_hz,
        source: spec.to_string(),
    };
    let shutdown = shutdown_on_signals();
    let (mut link, mut events) = connect(&spec, &settings).await?;
    let started = std::time::Instant::now();
    // A module that goes away is waited for: the same port, or the simulator's new pty.
    let sim_plug = _sim.as_ref().map(compassd_sim::SimHandle::subscribe_plug);
    let mut reopen = || {
        let spec = match &sim_plug {
            Some(plug) => {
                let state = plug.borrow().clone();
                anyhow::ensure!(state.connected, "the simulator is unplugged");
                TransportSpec::Serial {
                    path: state.path,
                    baud: 115_200,
                }
            }
            None => spec.clone(),
        };
        let io = compassd_host::transport::open(&spec)?;
        Ok(compassd_host::link::DeviceLink::new(
            io,
            settings.device.timing.request_timeout,
        ))
    };
    let replug = Replug {
        wait: REPLUG_WAIT,
        reopen: &mut reopen,
    };
    // A failed write still has a calibration behind it: print its report, then the verdict, then fail.
    let (outcome, write_failure) =
        match calibrate_live_replug(&mut link, &mut events, &opts, &shutdown, Some(replug)).await {
            Ok(o) => (o, None),
            Err(LiveError::Write(f)) => {
                let f = *f;
                (f.outcome, Some(f.error.on_module(&spec)))
            }
            Err(e) => return Err(e.into()),
        };
    let wall_s = started.elapsed().as_secs_f64();
    print!("{}", outcome.summary(opts.calibration.operating_range_c));
    let report = compassd_report::ReportOptions {
        calibration: opts.output_dir.join("calibration.toml"),
        input: opts.output_dir.join("raw.csv"),
        turntable: None,
        output: opts.output_dir.join("report.html"),
    };
    match compassd_report::write_report_with(&report, &opts.calibration) {
        Ok(_) => println!("report written to {}", report.output.display()),
        Err(e) => eprintln!(
            "warning: the HTML report could not be written: {:#}",
            anyhow::Error::new(e)
        ),
    }
    println!(
        "calibration {} saved in {} ({:.0} s of data, {:.1} s wall time)",
        outcome.file.id,
        opts.output_dir.display(),
        outcome.elapsed_s,
        wall_s
    );
    if let Some(e) = write_failure {
        // main prints it as the error, with its exit code (79 previous in force, 80 unknown).
        return Err(e.into());
    }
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
            // The built-in simulator's module is not the one the service serves: its flash is in --output-dir.
            if args.simulator_speed.is_none() {
                record_for_the_service(
                    &settings.service.state_dir,
                    &outcome.file,
                    &opts.output_dir.join("calibration.toml"),
                );
            }
        }
        None => println!("dry run: nothing was written to the module"),
    }
    Ok(())
}

/// Records the calibration now in force in the service's state directory: the service judges calibration
/// health with its field and dip, and knows the module's calibration by its id. A directory it cannot write
/// (not root, say) does not undo the write: it says what to do instead.
pub(crate) fn record_for_the_service(
    state_dir: &std::path::Path,
    file: &compassd_core::calfile::CalibrationFile,
    saved_as: &std::path::Path,
) {
    let recorded = crate::service::StateDir::open(state_dir)
        .map_err(anyhow::Error::new)
        .and_then(|d| d.save(file).map_err(anyhow::Error::new))
        .with_context(|| {
            format!(
                "cannot record the calibration in the service's state directory {} (create it, make it \
                 writable, or set service.state_dir)",
                state_dir.display()
            )
        });
    match recorded {
        Ok(()) => println!(
            "recorded in the service's state directory {} (service.state_dir): `compassd run` judges its health",
            state_dir.display()
        ),
        Err(e) => eprintln!(
            "warning: {e:#}; the service cannot judge this calibration's health until {} is copied to {}",
            saved_as.display(),
            state_dir.join("calibration.toml").display()
        ),
    }
}
