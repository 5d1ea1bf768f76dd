//! The device-facing commands: `--calibrate`, `simulate`, `record`, `run`, `devices`, `config`, `report`.
//! Each builds its inputs from flags and the config file, runs the library function, and reports.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use compassd_config::{Config, HidId};
use tokio_util::sync::CancellationToken;

use crate::cli::{
    ConfigAction, DeviceArgs, LiveArgs, RecordArgs, ReportArgs, RunArgs, SimulateArgs,
};
use crate::link::{DeviceEvent, DeviceLink};
use crate::live::{calibrate_live as run_live, DeviceClock, LiveOptions, RawRecorder};
use crate::transport::{self, TransportSpec};

/// Runs a future on a fresh multi-threaded runtime.
pub fn block_on<F: std::future::Future<Output = anyhow::Result<()>>>(f: F) -> anyhow::Result<()> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("cannot start the async runtime")?
        .block_on(f)
}

/// A token cancelled by SIGINT or SIGTERM.
fn shutdown_on_signals() -> CancellationToken {
    let token = CancellationToken::new();
    let t = token.clone();
    tokio::spawn(async move {
        #[cfg(unix)]
        {
            use tokio::signal::unix::{signal, SignalKind};
            let (Ok(mut term), Ok(mut int)) = (
                signal(SignalKind::terminate()),
                signal(SignalKind::interrupt()),
            ) else {
                return;
            };
            tokio::select! {
                _ = term.recv() => tracing::info!("SIGTERM: shutting down"),
                _ = int.recv() => tracing::info!("SIGINT: shutting down"),
            }
        }
        #[cfg(not(unix))]
        let _ = tokio::signal::ctrl_c().await;
        t.cancel();
    });
    token
}

/// The config file (given, or the default path when it exists, or defaults) with device flags applied.
fn load_config(device: &DeviceArgs) -> anyhow::Result<(Config, Option<PathBuf>)> {
    let path = device.config.clone().or_else(|| {
        let p = PathBuf::from(compassd_config::DEFAULT_CONFIG_PATH);
        p.exists().then_some(p)
    });
    let mut config = match &path {
        Some(p) => compassd_config::load(p)?,
        None => Config::default(),
    };
    if let Some(port) = &device.port {
        // Absolute, but not resolved: a symlink is followed anew at every reconnect.
        let port = if port.is_absolute() {
            port.clone()
        } else {
            std::env::current_dir()
                .context("cannot read the current directory")?
                .join(port)
        };
        config.device.port = Some(port);
        config.device.hid = None;
    }
    if let Some(hid) = &device.hid {
        let id: HidId = hid.parse().map_err(|e| {
            anyhow::anyhow!(
                "--hid {hid}: {e}; give the vendor and product id in hex, e.g. 1209:C0DE"
            )
        })?;
        config.device.hid = Some(id);
        config.device.port = None;
    }
    config.validate()?;
    Ok((config, path))
}

async fn connect(
    spec: &TransportSpec,
    config: &Config,
) -> anyhow::Result<(DeviceLink, tokio::sync::mpsc::Receiver<DeviceEvent>)> {
    let io = transport::open(spec)?;
    Ok(DeviceLink::new(
        io,
        Duration::from_millis(config.device.request_timeout_ms.max(10)),
    ))
}

/// `compassd --calibrate`.
pub async fn calibrate_live(args: LiveArgs) -> anyhow::Result<()> {
    let (config, _) = load_config(&args.device)?;
    let sim_shutdown = CancellationToken::new();
    let _stop_sim = sim_shutdown.clone().drop_guard();
    let (spec, _sim) = if args.simulator {
        std::fs::create_dir_all(&args.output_dir)
            .with_context(|| format!("{}: cannot create", args.output_dir.display()))?;
        let mut sim = crate::sim::SimConfig::new(crate::sim::Scenario::default(), 1);
        sim.speed = args.sim_speed;
        sim.flash_path = Some(args.output_dir.join("simulator-flash.bin"));
        sim.truth_path = Some(args.output_dir.join("simulator-truth.csv"));
        let handle = crate::sim::run_on_pty(sim, sim_shutdown.clone()).await?;
        eprintln!(
            "simulator on {} at {}x real time (truth in {})",
            handle.device_path().display(),
            args.sim_speed,
            args.output_dir.join("simulator-truth.csv").display()
        );
        let path = handle.device_path().to_path_buf();
        // The simulator runs until this command ends (the drop guard cancels it).
        (
            TransportSpec::Serial {
                path,
                baud: 115_200,
            },
            Some(handle),
        )
    } else {
        (TransportSpec::from(config.device.transport()), None)
    };
    let mut field = args.field.source()?;
    // The config's location fills in what the flags leave out.
    if field.field_ut.is_none() && field.location.is_none() {
        field.field_ut = config.location.field_ut;
        field.location = config.location.position();
    }
    field.declination_deg = field.declination_deg.or(config.location.declination_deg);
    let opts = LiveOptions {
        field,
        dry_run: args.dry_run || config.calibration.dry_run,
        output_dir: args.output_dir.clone(),
        target_heading_error_deg: config.calibration.target_heading_error_deg,
        max_heading_error_deg: config.calibration.max_heading_error_deg,
        max_residual_pct: config.calibration.max_residual_pct,
        min_poses: config.calibration.min_poses as usize,
        timeout_s: config.calibration.timeout_s as f64,
        rate_hz: u16::try_from(config.device.sample_rate_hz).unwrap_or(100),
        source: spec.to_string(),
    };
    let shutdown = shutdown_on_signals();
    let (mut link, mut events) = connect(&spec, &config).await?;
    let started = std::time::Instant::now();
    let outcome = run_live(&mut link, &mut events, &opts, &shutdown).await?;
    let wall_s = started.elapsed().as_secs_f64();
    let summary = crate::offline::CalibrateOutcome {
        file: outcome.file.clone(),
        calibration: outcome.calibration.clone(),
        rows: outcome.samples,
        duration_s: outcome.elapsed_s,
        duplicates: 0,
        moving: 0,
    };
    print!("{}", crate::offline::summary(&summary));
    let report = crate::report::ReportOptions {
        calibration: opts.output_dir.join("calibration.toml"),
        input: opts.output_dir.join("raw.csv"),
        turntable: None,
        output: opts.output_dir.join("report.html"),
    };
    match crate::report::write_report(&report) {
        Ok(_) => println!("report written to {}", report.output.display()),
        Err(e) => eprintln!("warning: the HTML report could not be written: {e}"),
    }
    println!(
        "calibration {} saved in {} ({:.0} s of data, {:.1} s wall time)",
        outcome.file.id,
        opts.output_dir.display(),
        outcome.elapsed_s,
        wall_s
    );
    match outcome.write {
        Some(w) => println!(
            "written to the module and verified: {} parameters, stored CRC-32C {:08x}",
            w.parameters, w.stored_crc
        ),
        None => println!("dry run: nothing was written to the module"),
    }
    Ok(())
}

/// `compassd simulate`.
pub async fn simulate(a: SimulateArgs) -> anyhow::Result<()> {
    let shutdown = shutdown_on_signals();
    crate::sim::simulate_command(
        crate::sim::SimulateOptions {
            scenario: a.scenario,
            seed: a.seed,
            link: a.link,
            speed: a.speed,
            truth: a.truth,
            flash: a.flash,
        },
        shutdown,
    )
    .await?;
    Ok(())
}

/// `compassd record`.
pub async fn record(a: RecordArgs) -> anyhow::Result<()> {
    let (config, _) = load_config(&a.device)?;
    let spec = TransportSpec::from(config.device.transport());
    let shutdown = shutdown_on_signals();
    let (mut link, mut events) = connect(&spec, &config).await?;
    let info = link.device_info().await?;
    let mut recorder = RawRecorder::create(&a.output)
        .with_context(|| format!("{}: cannot create", a.output.display()))?;
    link.start_stream(
        compassd_protocol::StreamSet::SAMPLE,
        u16::try_from(config.device.sample_rate_hz).unwrap_or(100),
    )
    .await?;
    let terminal = std::io::stderr().is_terminal();
    eprintln!(
        "recording {} serial {} to {} (Ctrl-C to stop)",
        info.model_str().unwrap_or("?"),
        info.serial,
        a.output.display()
    );
    let mut clock = DeviceClock::default();
    let (mut n, mut t0) = (0u64, None);
    loop {
        let ev = tokio::select! {
            () = shutdown.cancelled() => break,
            e = events.recv() => e,
        };
        match ev {
            Some(DeviceEvent::Sample(s, _)) => {
                let t = clock.seconds(s.timestamp_us);
                let start = *t0.get_or_insert(t);
                recorder
                    .write(t, &s)
                    .with_context(|| format!("{}: cannot write", a.output.display()))?;
                n += 1;
                if terminal && n % 100 == 0 {
                    eprint!("\r{n} samples, {:.1} s", t - start);
                }
                if a.seconds.is_some_and(|limit| t - start >= limit) {
                    break;
                }
            }
            Some(DeviceEvent::Closed(why)) => {
                anyhow::bail!("the module went away after {n} samples: {why}")
            }
            None => break,
            Some(_) => {}
        }
    }
    let _ = link.stop_stream().await;
    recorder
        .flush()
        .with_context(|| format!("{}: cannot write", a.output.display()))?;
    if terminal {
        eprintln!();
    }
    eprintln!("{n} samples written to {}", a.output.display());
    Ok(())
}

/// `compassd run`.
pub async fn run(a: RunArgs) -> anyhow::Result<()> {
    let (mut config, path) = load_config(&a.device)?;
    if a.nmea_tcp.is_some() {
        config.output.nmea_tcp = a.nmea_tcp;
    }
    if a.nmea_udp.is_some() {
        config.output.nmea_udp = a.nmea_udp;
    }
    if a.json_tcp.is_some() {
        config.output.json_tcp = a.json_tcp;
    }
    if let Some(d) = a.state_dir {
        config.service.state_dir = d;
    }
    config.validate()?;
    for (name, addr) in config.output.non_loopback_listeners() {
        tracing::warn!(output = name, %addr, "listening beyond loopback, as configured");
    }
    let spec = TransportSpec::from(config.device.transport());
    let shutdown = shutdown_on_signals();
    crate::service::run(spec, config, path, shutdown).await?;
    Ok(())
}

/// `compassd devices`.
pub async fn devices() -> anyhow::Result<()> {
    let found = transport::list_devices(Duration::from_millis(300)).await;
    if found.is_empty() {
        println!("no serial ports or HID devices found");
    }
    for f in found {
        let mark = if f.answer.is_some() { "*" } else { " " };
        println!(
            "{mark} {:<24} {}{}",
            f.spec.to_string(),
            f.description,
            f.answer.map(|a| format!("  [{a}]")).unwrap_or_default()
        );
    }
    println!("(* = answered the device-info request)");
    Ok(())
}

/// `compassd config ...`.
pub fn config(action: ConfigAction) -> anyhow::Result<()> {
    match action {
        ConfigAction::Default => print!("{}", compassd_config::default_toml()),
        ConfigAction::Check { file } => {
            compassd_config::load(&file)?;
            println!("{}: ok", file.display());
        }
    }
    Ok(())
}

/// `compassd report`.
pub fn report(a: ReportArgs) -> anyhow::Result<()> {
    let opts = crate::report::ReportOptions {
        calibration: a.calibration,
        input: a.input,
        turntable: a.turntable,
        output: a.output,
    };
    crate::report::write_report(&opts)?;
    println!("report written to {}", opts.output.display());
    Ok(())
}
