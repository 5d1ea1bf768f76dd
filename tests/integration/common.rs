//! Starting the simulator in-process and reading its truth.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

use compassd_host::link::{DeviceLink, EventReceiver};
use compassd_sim::{run_on_pty, Scenario, SimConfig, SimHandle};
use tokio_util::sync::CancellationToken;

/// A running simulator and what it writes.
pub struct Sim {
    pub handle: SimHandle,
    pub shutdown: CancellationToken,
    pub truth: PathBuf,
    pub flash: PathBuf,
    pub scenario: Scenario,
}

/// Starts the default (hand-held) scenario with a random module from `seed`, `speed` × real time. The flash
/// file is `dir/flash.bin`: starting again in the same `dir` is the same module replugged, its flash kept.
pub async fn start_sim(dir: &Path, seed: u64, speed: f64) -> Sim {
    let scenario = Scenario {
        module: compassd_sim::ModuleSpec::Random {
            random_seed: seed,
            environment: None,
        },
        ..Scenario::default()
    };
    start_scenario(dir, scenario, seed, speed).await
}

/// Starts a given scenario.
pub async fn start_scenario(dir: &Path, scenario: Scenario, seed: u64, speed: f64) -> Sim {
    let truth = dir.join("truth.csv");
    let flash = dir.join("flash.bin");
    let config = SimConfig {
        scenario: scenario.clone(),
        seed,
        speed,
        flash_path: Some(flash.clone()),
        truth_path: Some(truth.clone()),
    };
    let shutdown = CancellationToken::new();
    let handle = run_on_pty(config, shutdown.clone()).await.unwrap();
    Sim {
        handle,
        shutdown,
        truth,
        flash,
        scenario,
    }
}

/// Opens the simulator's device path as compassd opens a serial port.
pub fn connect(sim: &Sim) -> (DeviceLink, EventReceiver) {
    let io = compassd_host::transport::open_serial(&sim.handle.device_path(), 115_200).unwrap();
    DeviceLink::new(io, Duration::from_millis(500))
}

/// One truth row.
#[derive(Debug, Clone, Copy)]
pub struct TruthRow {
    pub heading_deg: f64,
    pub pitch_deg: f64,
    pub still: bool,
}

/// The truth CSV keyed by sample counter.
pub fn read_truth(path: &Path) -> HashMap<u32, TruthRow> {
    let mut r = csv::Reader::from_path(path).unwrap();
    let h = r.headers().unwrap().clone();
    let col = |name: &str| h.iter().position(|c| c == name).unwrap();
    let (c, hd, st, pt) = (
        col("sample_counter"),
        col("heading_deg"),
        col("still"),
        col("pitch_deg"),
    );
    r.records()
        .filter_map(Result::ok)
        .filter_map(|rec| {
            Some((
                rec.get(c)?.parse().ok()?,
                TruthRow {
                    heading_deg: rec.get(hd)?.parse().ok()?,
                    pitch_deg: rec.get(pt)?.parse().ok()?,
                    still: rec.get(st)? == "1",
                },
            ))
        })
        .collect()
}

/// RMS and max of a list of errors.
pub fn rms_max(v: &[f64]) -> (f64, f64) {
    let rms = (v.iter().map(|e| e * e).sum::<f64>() / v.len().max(1) as f64).sqrt();
    (rms, v.iter().fold(0.0, |m, e| m.max(e.abs())))
}

/// One truth row with its time.
#[derive(Debug, Clone, Copy)]
pub struct TimedTruth {
    pub t_s: f64,
    pub row: TruthRow,
}

/// The truth CSV in time order.
pub fn read_truth_by_time(path: &Path) -> Vec<TimedTruth> {
    let mut r = csv::Reader::from_path(path).unwrap();
    let h = r.headers().unwrap().clone();
    let col = |name: &str| h.iter().position(|c| c == name).unwrap();
    let (t, hd, st, pt) = (col("t"), col("heading_deg"), col("still"), col("pitch_deg"));
    r.records()
        .filter_map(Result::ok)
        .filter_map(|rec| {
            Some(TimedTruth {
                t_s: rec.get(t)?.parse().ok()?,
                row: TruthRow {
                    heading_deg: rec.get(hd)?.parse().ok()?,
                    pitch_deg: rec.get(pt)?.parse().ok()?,
                    still: rec.get(st)? == "1",
                },
            })
        })
        .collect()
}

/// The truth row at device time `t_s` (within 1 ms).
pub fn nearest(truth: &[TimedTruth], t_s: f64) -> Option<TruthRow> {
    let i = truth.partition_point(|r| r.t_s < t_s);
    [i.checked_sub(1), Some(i)]
        .into_iter()
        .flatten()
        .filter_map(|j| truth.get(j))
        .filter(|r| (r.t_s - t_s).abs() < 1e-3)
        .map(|r| r.row)
        .next()
}

/// Live-calibration options for a simulated module with field `field_ut`, writing into `dir/out`.
pub fn live_options(dir: &Path, field_ut: f64) -> compassd::live::LiveOptions {
    compassd::live::LiveOptions {
        field: compassd_core::calsetup::FieldSource {
            field_ut: Some(field_ut),
            ..compassd_core::calsetup::FieldSource::default()
        },
        dry_run: false,
        output_dir: dir.join("out"),
        calibration: compassd_config::CalibrationPolicy::default(),
        timeout_s: 3000.0,
        rate_hz: 100,
        source: "simulator".into(),
    }
}

/// An error with its causes, as `compassd` prints it (`{:#}` of the error chain: `outer: cause: cause`).
pub fn chain(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        text.push_str(": ");
        text.push_str(&s.to_string());
        source = s.source();
    }
    text
}

/// DEVICE_INFO of a fake module: protocol, parameter schema and parameter count as given.
pub fn fake_device_info(
    protocol: compassd_protocol::Version,
    schema: u16,
    count: u16,
) -> compassd_protocol::DeviceInfo {
    compassd_protocol::DeviceInfo {
        model: compassd_protocol::DeviceInfo::model_field("AMR-9000"),
        serial: 42,
        firmware: compassd_protocol::FirmwareVersion {
            major: 9,
            minor: 0,
            patch: 0,
        },
        protocol_version: protocol,
        accel_counts_per_ms2: 1000.0,
        mag_counts_per_ut: 100.0,
        param_schema_version: schema,
        param_count: count,
        supported_rates: None,
    }
}

/// A TCP port free on loopback now (for a service to bind next).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// Connects to a loopback port, retrying for up to 30 s while the service starts.
pub async fn connect_retry(port: u16) -> tokio::net::TcpStream {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
    loop {
        if let Ok(s) = tokio::net::TcpStream::connect(("127.0.0.1", port)).await {
            return s;
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "the service never listened on {port}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// RMS (°) and count of the heading errors of served `(device time s, heading °)` lines against the truth
/// rows nearest in time that are still with pitch within 60°.
pub fn still_heading_rms(
    sim: &Sim,
    lines: impl Iterator<Item = (f64, Option<f64>)>,
) -> (f64, usize) {
    let truth = read_truth_by_time(&sim.truth);
    let errors: Vec<f64> = lines
        .filter_map(|(t, heading)| {
            let row = nearest(&truth, t)?;
            let h = heading?;
            (row.still && row.pitch_deg.abs() <= 60.0)
                .then(|| compassd_model::heading::heading_difference_deg(h, row.heading_deg))
        })
        .collect();
    (rms_max(&errors).0, errors.len())
}

/// Runs `compassd run`'s service on `sim` with `config` (device and JSON output filled in), reading its JSON
/// lines (each through `parse`) until `done`; then stops it.
pub async fn serve_json<L>(
    sim: &Sim,
    mut config: compassd_config::Config,
    parse: impl Fn(&serde_json::Value) -> L,
    done: impl Fn(&[L]) -> bool,
) -> Vec<L> {
    use tokio::io::AsyncBufReadExt as _;
    let json_port = free_port();
    config.device.port = Some(sim.handle.device_path().to_path_buf());
    config.output.nmea_tcp = None;
    config.output.json_tcp = Some(format!("127.0.0.1:{json_port}").parse().unwrap());
    let shutdown = CancellationToken::new();
    let spec = compassd_host::transport::TransportSpec::Serial {
        path: sim.handle.device_path().to_path_buf(),
        baud: 115_200,
    };
    let service = tokio::spawn(compassd::service::serve_heading(
        spec,
        config,
        None,
        shutdown.clone(),
    ));
    let mut json = tokio::io::BufReader::new(connect_retry(json_port).await).lines();
    let mut lines = Vec::new();
    loop {
        let line = tokio::time::timeout(Duration::from_secs(30), json.next_line())
            .await
            .expect("no JSON line within 30 s")
            .unwrap()
            .unwrap();
        let v: serde_json::Value = serde_json::from_str(&line).unwrap();
        lines.push(parse(&v));
        if done(&lines) {
            break;
        }
    }
    shutdown.cancel();
    service.await.unwrap().unwrap();
    lines
}

/// `compassd run --config <config>` as the tests start it: logging at `log` (`RUST_LOG`), stdin, stdout and
/// stderr closed. The caller adds the port and its own arguments, and pipes what it reads.
pub fn compassd_run(config: &Path, log: &str) -> std::process::Command {
    let mut run = std::process::Command::new(crate::process::compassd_bin());
    run.arg("run")
        .arg("--config")
        .arg(config)
        .env("RUST_LOG", log)
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null());
    run
}

/// A real gpsd (Debian's) in the foreground on loopback port `port`, reading `source` (a device path or
/// `tcp://host:port`), its pid file at `pid_file`, quiet.
pub fn start_gpsd(
    port: u16,
    pid_file: &Path,
    source: impl AsRef<std::ffi::OsStr>,
) -> std::process::Child {
    std::process::Command::new(crate::drive::gpsd_binary())
        .args(["-N", "-n", "-b", "-S", &port.to_string(), "-P"])
        .arg(pid_file)
        .arg(source)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("gpsd starts")
}

/// `compassd <args>` run in this process, as the command line parses them.
pub fn compassd_cli(args: &[&str]) -> anyhow::Result<()> {
    let mut a = vec!["compassd"];
    a.extend_from_slice(args);
    compassd::run_cli(<compassd::Cli as clap::Parser>::parse_from(a))
}

/// `compassd synth --script hand-held` of the module of `seed` (or of the module file `module` in `dir`) to
/// `output` in `dir`.
pub fn synth_hand_held(dir: &Path, seed: u64, module: Option<&str>, output: &str) {
    let p = |name: &str| dir.join(name).display().to_string();
    let mut args = vec!["synth".to_owned(), "--script".into(), "hand-held".into()];
    if let Some(m) = module {
        args.extend(["--module".into(), p(m)]);
    }
    args.extend([
        "--seed".into(),
        seed.to_string(),
        "--output".into(),
        p(output),
    ]);
    compassd_cli(&args.iter().map(String::as_str).collect::<Vec<_>>()).unwrap();
}

/// `compassd calibrate` of the recording `input` in `dir` at the synthetic field (50 µT) to `output` in `dir`.
pub fn calibrate_at_50_ut(dir: &Path, input: &str, output: &str) {
    let p = |name: &str| dir.join(name).display().to_string();
    compassd_cli(&[
        "calibrate",
        "--input",
        &p(input),
        "--field-ut",
        "50",
        "--output",
        &p(output),
    ])
    .unwrap();
}

/// Writes `file` to the module of `sim` as `--calibrate` does: the link learns the module's schema from
/// DEVICE_INFO first. Returns that DEVICE_INFO.
pub async fn write_calibration(
    sim: &Sim,
    file: &compassd_core::CalibrationFile,
) -> compassd_protocol::DeviceInfo {
    let (mut link, _events) = connect(sim);
    let info = link.device_info_compatible().await.unwrap();
    compassd_host::writeback::write_image_v2(&mut link, &file.device_image_v2().unwrap())
        .await
        .unwrap();
    link.close().await;
    info
}

impl Sim {
    /// Stops the simulator and waits for it.
    pub async fn stop(self) {
        self.shutdown.cancel();
        let _ = self.handle.join().await;
    }
}

/// `compassd synth --script vehicle` of `poses` stops, seed `seed`, to `output` in `dir` (and the installed
/// module to `module_out` in `dir` when given).
pub fn synth_vehicle(dir: &Path, seed: u64, poses: usize, output: &str, module_out: Option<&str>) {
    let p = |name: &str| dir.join(name).display().to_string();
    let mut args = vec![
        "synth".to_owned(),
        "--script".into(),
        "vehicle".into(),
        "--poses".into(),
        poses.to_string(),
        "--seed".into(),
        seed.to_string(),
        "--output".into(),
        p(output),
    ];
    if let Some(m) = module_out {
        args.extend(["--module-out".into(), p(m)]);
    }
    compassd_cli(&args.iter().map(String::as_str).collect::<Vec<_>>()).unwrap();
}

/// `compassd swing` of the drive `input` on the calibration `calibration` at the synthetic field (50 µT, dip
/// 60°) to `output`, all in `dir`.
pub fn swing_at_50_ut(
    dir: &Path,
    input: &str,
    calibration: &str,
    output: &str,
) -> anyhow::Result<()> {
    let p = |name: &str| dir.join(name).display().to_string();
    compassd_cli(&[
        "swing",
        "--input",
        &p(input),
        "--calibration",
        &p(calibration),
        "--field-ut",
        "50",
        "--dip-deg",
        "60",
        "--output",
        &p(output),
    ])
}

/// A client of the gpsd on loopback `port` that has asked it to `?WATCH` (JSON): gpsd's lines, and the write
/// half, to keep for as long as the lines are read.
pub async fn gpsd_watch(
    port: u16,
) -> (
    tokio::io::Lines<tokio::io::BufReader<tokio::net::tcp::OwnedReadHalf>>,
    tokio::net::tcp::OwnedWriteHalf,
) {
    use tokio::io::AsyncBufReadExt as _;
    let (rd, mut wr) = connect_retry(port).await.into_split();
    tokio::io::AsyncWriteExt::write_all(&mut wr, compassd::gpsd::WATCH_REQUEST)
        .await
        .unwrap();
    (tokio::io::BufReader::new(rd).lines(), wr)
}
