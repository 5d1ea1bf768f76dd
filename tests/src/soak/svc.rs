//! The service phase: `service::serve_heading` on the main simulator through a symlink that follows unplug/replug,
//! with an NMEA and a JSON client on loopback.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use compassd::service;
use compassd_config::{Config, HealthMode};
use compassd_host::transport::TransportSpec;
use compassd_sim::{run_on_pty, Scenario, SimConfig, SimHandle};
use tokio::io::{AsyncBufReadExt, BufReader};
use tokio::net::TcpStream;
use tokio_util::sync::CancellationToken;

use super::report::Percentiles;
use super::{CalReport, SoakError};

/// Length of an availability window.
const WINDOW: Duration = Duration::from_millis(100);
/// Most latency values kept (bounded memory).
const MAX_LATENCIES: usize = 50_000;

/// The simulator the raw and service phases share.
#[derive(Debug)]
pub(crate) struct MainSim {
    pub(crate) handle: SimHandle,
    pub(crate) shutdown: CancellationToken,
    /// Taken just before the simulator task started: its device time is at most `speed × (now − start)`.
    pub(crate) start: Instant,
    pub(crate) state_dir: PathBuf,
    /// Its flash file (the twin of the raw phase boots from a copy).
    pub(crate) flash: PathBuf,
}

/// What the service phase measured.
#[derive(Debug, Clone, Default)]
pub struct ServiceReport {
    /// Wall time of the phase, s.
    pub wall_s: f64,
    /// Wall ms from starting the service to the first NMEA sentence.
    pub first_sentence_ms: f64,
    /// NMEA sentences received (HDG and HDT).
    pub nmea_sentences: u64,
    /// Sentences that fail the independent NMEA 0183 check.
    pub nmea_invalid: u64,
    /// 100 ms windows from the first sentence to the end of the phase.
    pub windows: u64,
    /// Percentage of them with at least one sentence.
    pub availability_pct: f64,
    /// Longest wall gap between two sentences, ms.
    pub longest_gap_ms: f64,
    /// Unplugs the simulator reported during the phase.
    pub unplugs: u64,
    /// Replugs during the phase.
    pub replugs: u64,
    /// Replugs after which no sentence came before the end.
    pub reconnects_missing: u64,
    /// Wall ms from a replug (new pty, symlink re-pointed) to the first sentence after it.
    pub reconnect_ms: Percentiles,
    /// Reboots of the scenario that ended during the phase.
    pub reboots: u64,
    /// Wall ms from the end of a reboot (device boots) to the first sentence after it.
    pub reboot_recovery_ms: Percentiles,
    /// JSON lines received.
    pub json_lines: u64,
    /// Wall ms from the HEADING's device time (converted to wall time by the simulator's start and speed)
    /// to the JSON line's arrival at the client.
    pub latency_ms: Percentiles,
    /// The service's error, if it stopped with one.
    pub service_error: Option<String>,
}

/// Starts the main simulator, with the calibration phase's flash (the same module, calibrated) and its
/// last calibration file in the service's state directory.
pub(crate) async fn start_main_sim(
    scenario: &Scenario,
    seed: u64,
    speed: f64,
    dir: &Path,
    cal: &CalReport,
) -> Result<MainSim, SoakError> {
    let io = |e: std::io::Error| SoakError::Io(e.to_string());
    let flash = dir.join("main-flash.bin");
    let _ = std::fs::remove_file(&flash);
    if cal.flash_path.exists() {
        std::fs::copy(&cal.flash_path, &flash).map_err(io)?;
    }
    let state_dir = dir.join("state");
    std::fs::create_dir_all(&state_dir).map_err(io)?;
    if let Some(f) = &cal.last_calibration_file {
        std::fs::copy(f, state_dir.join("calibration.toml")).map_err(io)?;
    }
    let config = SimConfig {
        scenario: scenario.clone(),
        seed,
        speed,
        flash_path: Some(flash.clone()),
        truth_path: None,
    };
    let shutdown = CancellationToken::new();
    let start = Instant::now();
    let handle = run_on_pty(config, shutdown.clone()).await?;
    Ok(MainSim {
        handle,
        shutdown,
        start,
        state_dir,
        flash,
    })
}

fn free_port() -> Result<u16, SoakError> {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .map_err(|e| SoakError::Io(format!("no free loopback port: {e}")))
}

/// NMEA 0183 check written from the standard: `$`, body, `*hh` (upper-case hex XOR of the body), at most
/// 82 characters with CRLF.
fn nmea_ok(line: &str) -> bool {
    if line.len() + 2 > 82 {
        return false;
    }
    let Some(body) = line.strip_prefix('$') else {
        return false;
    };
    let Some((body, hex)) = body.rsplit_once('*') else {
        return false;
    };
    let Ok(want) = u8::from_str_radix(hex, 16) else {
        return false;
    };
    hex.len() == 2 && hex == hex.to_uppercase() && body.bytes().fold(0u8, |a, b| a ^ b) == want
}

fn point_link(link: &Path, target: &Path) {
    let tmp = link.with_extension("new");
    let _ = std::fs::remove_file(&tmp);
    if std::os::unix::fs::symlink(target, &tmp).is_ok() {
        let _ = std::fs::rename(&tmp, link);
    }
}

async fn connect_retry(port: u16, deadline: Instant) -> Option<TcpStream> {
    while Instant::now() < deadline {
        if let Ok(s) = TcpStream::connect(("127.0.0.1", port)).await {
            return Some(s);
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    None
}

/// Simulation times (s) at which the scenario's reboots end (the device boots), up to `horizon_s`.
fn boot_times_s(scenario: &Scenario, horizon_s: f64) -> Vec<f64> {
    let mut v = Vec::new();
    for r in &scenario.faults.reboot {
        let mut at = r.at_s;
        while at <= horizon_s {
            v.push(at + r.off_s);
            match r.every_s {
                Some(e) if e > 0.0 => at += e,
                _ => break,
            }
        }
    }
    v.sort_by(f64::total_cmp);
    v
}

#[derive(Default)]
struct NmeaStats {
    first: Option<Instant>,
    sentences: u64,
    invalid: u64,
    /// Sentences per window, from the phase start.
    windows: Vec<u16>,
    longest_gap_ms: f64,
    reconnect_ms: Vec<f64>,
    reconnects_missing: u64,
    reboot_ms: Vec<f64>,
    reboots: u64,
}

/// Runs the service phase on `sim` for `budget`.
pub(crate) async fn run(
    sim: &MainSim,
    scenario: &Scenario,
    speed: f64,
    dir: &Path,
    budget: Duration,
) -> Result<ServiceReport, SoakError> {
    let phase_start = Instant::now();
    let deadline = phase_start + budget;
    let link = dir.join("compass0");
    point_link(&link, &sim.handle.device_path());

    // Follow the simulator's link like udev: re-point the symlink at every replug; note the times.
    let replugs: Arc<Mutex<Vec<Instant>>> = Arc::default();
    let unplugs = Arc::new(Mutex::new(0u64));
    let watcher = {
        let mut rx = sim.handle.subscribe_plug();
        let (replugs, unplugs, link) = (replugs.clone(), unplugs.clone(), link.clone());
        tokio::spawn(async move {
            let mut last = rx.borrow_and_update().clone();
            while rx.changed().await.is_ok() {
                let s = rx.borrow_and_update().clone();
                if s.connected && s.connections > last.connections {
                    point_link(&link, &s.path);
                    replugs
                        .lock()
                        .unwrap_or_else(|p| p.into_inner())
                        .push(Instant::now());
                } else if !s.connected && last.connected {
                    *unplugs.lock().unwrap_or_else(|p| p.into_inner()) += 1;
                }
                last = s;
            }
        })
    };

    let (nmea_port, json_port) = (free_port()?, free_port()?);
    let mut config = Config::default();
    config.device.port = Some(link.clone());
    config.device.reconnect_initial_ms = 50;
    config.device.reconnect_max_ms = 200;
    config.output.nmea_tcp = format!("127.0.0.1:{nmea_port}").parse().ok();
    config.output.json_tcp = format!("127.0.0.1:{json_port}").parse().ok();
    config.health.mode = HealthMode::Off;
    config.service.state_dir = sim.state_dir.clone();
    let shutdown = CancellationToken::new();
    let spec = TransportSpec::Serial {
        path: link.clone(),
        baud: 115_200,
    };
    let service = tokio::spawn(service::serve_heading(spec, config, None, shutdown.clone()));

    // Boots during the phase, as wall instants.
    let sim_s_at = |t: Instant| t.duration_since(sim.start).as_secs_f64() * speed;
    let horizon_s = sim_s_at(deadline) + 1.0;
    let boots_s = boot_times_s(scenario, horizon_s);
    let phase_sim_start = sim_s_at(phase_start);
    let boot_walls: Vec<Instant> = boots_s
        .iter()
        .filter(|b| **b >= phase_sim_start && **b <= sim_s_at(deadline))
        .map(|b| sim.start + Duration::from_secs_f64(b / speed))
        .collect();

    let nmea_task = {
        let replugs = replugs.clone();
        let boot_walls = boot_walls.clone();
        tokio::spawn(async move {
            let mut st = NmeaStats::default();
            let Some(stream) = connect_retry(nmea_port, deadline).await else {
                return st;
            };
            let mut lines = BufReader::new(stream).lines();
            let mut seen_replugs = 0usize;
            let mut pending: Vec<Instant> = Vec::new();
            let mut boots_pending: Vec<Instant> = boot_walls;
            let mut last: Option<Instant> = None;
            loop {
                let line = match tokio::time::timeout_at(deadline.into(), lines.next_line()).await {
                    Ok(Ok(Some(l))) => l,
                    _ => break,
                };
                let now = Instant::now();
                st.sentences += 1;
                if !nmea_ok(&line) {
                    st.invalid += 1;
                }
                st.first.get_or_insert(now);
                let w =
                    (now.duration_since(phase_start).as_secs_f64() / WINDOW.as_secs_f64()) as usize;
                if st.windows.len() <= w {
                    st.windows.resize(w + 1, 0);
                }
                if let Some(c) = st.windows.get_mut(w) {
                    *c = c.saturating_add(1);
                }
                if let Some(l) = last {
                    st.longest_gap_ms = st
                        .longest_gap_ms
                        .max(now.duration_since(l).as_secs_f64() * 1e3);
                }
                last = Some(now);
                {
                    let r = replugs.lock().unwrap_or_else(|p| p.into_inner());
                    pending.extend(r.iter().skip(seen_replugs).copied());
                    seen_replugs = r.len();
                }
                pending.retain(|r| {
                    if *r < now {
                        st.reconnect_ms
                            .push(now.duration_since(*r).as_secs_f64() * 1e3);
                        false
                    } else {
                        true
                    }
                });
                boots_pending.retain(|b| {
                    if *b < now {
                        st.reboot_ms
                            .push(now.duration_since(*b).as_secs_f64() * 1e3);
                        st.reboots += 1;
                        false
                    } else {
                        true
                    }
                });
            }
            let r = replugs.lock().unwrap_or_else(|p| p.into_inner());
            pending.extend(r.iter().skip(seen_replugs).copied());
            // A replug in the last second of the phase has had no time to be served: not counted missing.
            st.reconnects_missing = pending
                .iter()
                .filter(|r| deadline.duration_since(**r) > Duration::from_secs(1))
                .count() as u64;
            st
        })
    };

    let json_task = {
        let start = sim.start;
        tokio::spawn(async move {
            let mut latencies: Vec<f64> = Vec::new();
            let mut n = 0u64;
            let Some(stream) = connect_retry(json_port, deadline).await else {
                return (n, latencies);
            };
            let mut lines = BufReader::new(stream).lines();
            // Boot index from the device time: it restarts at every boot.
            let mut prev_t: Option<f64> = None;
            let mut boot: Option<usize> = None;
            loop {
                let line = match tokio::time::timeout_at(deadline.into(), lines.next_line()).await {
                    Ok(Ok(Some(l))) => l,
                    _ => break,
                };
                let now = Instant::now();
                n += 1;
                let Some(t) = serde_json::from_str::<serde_json::Value>(&line)
                    .ok()
                    .and_then(|v| v["t"].as_f64())
                else {
                    continue;
                };
                // Which boot: the last one that ended before this line's simulation time could have been.
                let b = match (boot, prev_t) {
                    (Some(b), Some(p)) if t < p - 0.5 => b + 1,
                    (Some(b), _) => b,
                    (None, _) => {
                        let sim_now = now.duration_since(start).as_secs_f64() * speed;
                        boots_s.iter().filter(|s| **s + t <= sim_now + 0.5).count()
                    }
                };
                boot = Some(b);
                prev_t = Some(t);
                let offset = if b == 0 {
                    0.0
                } else {
                    boots_s.get(b - 1).copied().unwrap_or(f64::NAN)
                };
                let due = (offset + t) / speed;
                if due.is_finite() && latencies.len() < MAX_LATENCIES {
                    let due_wall = start + Duration::from_secs_f64(due.max(0.0));
                    let ms = if now >= due_wall {
                        now.duration_since(due_wall).as_secs_f64() * 1e3
                    } else {
                        -(due_wall.duration_since(now).as_secs_f64() * 1e3)
                    };
                    latencies.push(ms);
                }
            }
            (n, latencies)
        })
    };

    let nmea = nmea_task
        .await
        .map_err(|e| SoakError::Run(format!("NMEA client: {e}")))?;
    let (json_lines, mut latencies) = json_task
        .await
        .map_err(|e| SoakError::Run(format!("JSON client: {e}")))?;
    shutdown.cancel();
    let service_error = match tokio::time::timeout(Duration::from_secs(10), service).await {
        Ok(Ok(Ok(()))) => None,
        Ok(Ok(Err(e))) => Some(e.to_string()),
        Ok(Err(e)) => Some(format!("the service task failed: {e}")),
        Err(_) => Some("the service did not stop within 10 s of shutdown".into()),
    };
    watcher.abort();

    let mut rep = ServiceReport {
        wall_s: phase_start.elapsed().as_secs_f64(),
        nmea_sentences: nmea.sentences,
        nmea_invalid: nmea.invalid,
        longest_gap_ms: nmea.longest_gap_ms,
        unplugs: *unplugs.lock().unwrap_or_else(|p| p.into_inner()),
        replugs: replugs.lock().unwrap_or_else(|p| p.into_inner()).len() as u64,
        reconnects_missing: nmea.reconnects_missing,
        reboots: nmea.reboots,
        json_lines,
        service_error,
        ..ServiceReport::default()
    };
    if let Some(first) = nmea.first {
        rep.first_sentence_ms = first.duration_since(phase_start).as_secs_f64() * 1e3;
        let first_w =
            (first.duration_since(phase_start).as_secs_f64() / WINDOW.as_secs_f64()) as usize;
        let last_w = (budget.as_secs_f64() / WINDOW.as_secs_f64()) as usize;
        let total = last_w.saturating_sub(first_w);
        let with = (first_w..last_w)
            .filter(|w| nmea.windows.get(*w).is_some_and(|c| *c > 0))
            .count();
        rep.windows = total as u64;
        rep.availability_pct = if total > 0 {
            100.0 * with as f64 / total as f64
        } else {
            0.0
        };
    } else {
        rep.reconnects_missing = rep.reconnects_missing.max(1);
    }
    let mut rc = nmea.reconnect_ms;
    rep.reconnect_ms = Percentiles::of(&mut rc);
    let mut rb = nmea.reboot_ms;
    rep.reboot_recovery_ms = Percentiles::of(&mut rb);
    rep.latency_ms = Percentiles::of(&mut latencies);
    Ok(rep)
}
