//! The soak program (issue 5): compassd against the faulty module simulator for a bounded time, with every
//! figure measured against what the simulator injected.
//!
//! Phases, in this order (the service needs a calibrated module):
//! 1. [`cal`]: repeated one-shot calibrations (`calibrate_live`) on a simulator with magnets near some poses
//!    and parameter-write faults; after every attempt the flash image is checked, and every pose of an
//!    accepted calibration is checked against the truth's `disturbed` rows.
//! 2. [`raw`]: a bare decoder on the faulty link, every accepted frame compared with the frames a fault-free
//!    twin simulator emits; resynchronisation after skipped bytes.
//! 3. [`svc`]: `service::serve_heading` on the same simulator through a symlink that follows unplug/replug, with an
//!    NMEA and a JSON client on loopback: availability, reconnect times and latency.
//!
//! Resident memory (VmRSS) is sampled at the start, after a warm-up and at the end.

mod cal;
mod raw;
mod report;
mod svc;

use std::path::PathBuf;
use std::time::Duration;

use compassd_sim::{Faults, Scenario};

pub use cal::CalReport;
pub use raw::{RawReport, ResyncStats};
pub use report::{Check, Percentiles};
pub use svc::ServiceReport;

/// What to run.
#[derive(Debug, Clone)]
pub struct SoakOptions {
    /// Total wall time, minutes (split over the three phases).
    pub minutes: f64,
    /// Scenario file (the `[faults]` table drives everything).
    pub scenario: PathBuf,
    /// Simulator speed (device time = speed × wall time).
    pub speed: f64,
    /// Stream seed; the scenario's `seed` when absent.
    pub seed: Option<u64>,
    /// Working directory for flash, truth and calibration files; a temporary one when absent.
    pub work_dir: Option<PathBuf>,
}

/// Everything measured.
#[derive(Debug, Clone)]
pub struct SoakReport {
    /// The options, echoed.
    pub minutes: f64,
    /// Speed.
    pub speed: f64,
    /// Seed used.
    pub seed: u64,
    /// Scenario file.
    pub scenario: PathBuf,
    /// Phase 1: calibrations.
    pub cal: CalReport,
    /// Phase 2: the raw link.
    pub raw: RawReport,
    /// Phase 3: the service.
    pub service: ServiceReport,
    /// VmRSS at program start, kB.
    pub rss_start_kb: u64,
    /// VmRSS after the warm-up (first calibration attempt and 5 s of the raw phase), kB.
    pub rss_warm_kb: u64,
    /// VmRSS at the end, kB.
    pub rss_end_kb: u64,
    /// Wall time of the whole run, s.
    pub wall_s: f64,
}

/// Largest growth of VmRSS from the warm-up to the end that still counts as flat, kB.
pub const RSS_FLAT_LIMIT_KB: u64 = 8 * 1024;

impl SoakReport {
    /// The must-be-zero / must-be-never checks, each with its verdict.
    pub fn checks(&self) -> Vec<Check> {
        let mut v = vec![
            Check::new(
                "corrupted frames accepted as valid (raw link)",
                self.raw.corrupted_accepted == 0,
                format!("{}", self.raw.corrupted_accepted),
            ),
            Check::new(
                "frames accepted = transmitted - corrupted + corrupted_decodable - lost in the queue at unplugs, within 0.5 % or 200 (raw link)",
                self.raw.accepted_vs_counters_consistent(),
                self.raw.consistency_text(),
            ),
            Check::new(
                "module ever held a partial or unverified image (flash != previous and != host's computed image)",
                self.cal.bad_flash_states == 0,
                format!("{}", self.cal.bad_flash_states),
            ),
            Check::new(
                "calibration accepted with a pose in a disturbed (magnet) interval",
                self.cal.accepted_with_disturbed_pose == 0,
                format!("{}", self.cal.accepted_with_disturbed_pose),
            ),
            Check::new(
                "accepted calibrations whose poses could not be reconstructed from raw.csv",
                self.cal.pose_replay_failures == 0,
                format!("{}", self.cal.pose_replay_failures),
            ),
            Check::new(
                "invalid NMEA sentences (framing/checksum)",
                self.service.nmea_invalid == 0,
                format!("{}", self.service.nmea_invalid),
            ),
            Check::new(
                "service served at least one sentence after every replug",
                self.service.reconnects_missing == 0,
                format!("{} replugs without a sentence after them", self.service.reconnects_missing),
            ),
            Check::new(
                "service task ended with an error",
                self.service.service_error.is_none(),
                self.service.service_error.clone().unwrap_or_else(|| "none".into()),
            ),
        ];
        let growth = self.rss_end_kb.saturating_sub(self.rss_warm_kb);
        v.push(Check::new(
            "resident memory flat (VmRSS growth warm-up -> end within 8 MB)",
            growth <= RSS_FLAT_LIMIT_KB,
            format!("+{growth} kB"),
        ));
        v
    }

    /// True when every check passed.
    pub fn passed(&self) -> bool {
        self.checks().iter().all(|c| c.ok)
    }
}

/// Why the soak could not run (not a failed check: those are in the report).
#[derive(Debug, thiserror::Error)]
pub enum SoakError {
    /// Bad options.
    #[error("{0}")]
    Options(String),
    /// The scenario could not be loaded.
    #[error(transparent)]
    Sim(#[from] compassd_sim::SimError),
    /// File system.
    #[error("{0}")]
    Io(String),
    /// Something else went wrong while running a phase.
    #[error("{0}")]
    Run(String),
}

/// VmRSS of this process, kB (0 when /proc is unavailable).
pub fn vm_rss_kb() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("VmRSS:"))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        })
        .unwrap_or(0)
}

/// The scenario without the link faults (bytes, garbage, stalls, unplugs) but with everything that changes
/// what the device sends (reboots, magnets, temperature): a twin of it emits exactly the frames the faulty
/// one hands to its link, before damage.
pub(crate) fn without_link_faults(s: &Scenario) -> Scenario {
    let mut t = s.clone();
    t.faults = Faults {
        bit_error_rate: 0.0,
        drop_byte_rate: 0.0,
        duplicate_byte_rate: 0.0,
        garbage_burst: None,
        stall: None,
        unplug: Vec::new(),
        ..s.faults.clone()
    };
    t
}

/// Runs the soak.
pub async fn soak(opts: &SoakOptions) -> Result<SoakReport, SoakError> {
    let rss_start_kb = vm_rss_kb();
    let started = std::time::Instant::now();
    if !(opts.minutes.is_finite() && opts.minutes > 0.0 && opts.minutes <= 24.0 * 60.0) {
        return Err(SoakError::Options(format!(
            "--minutes {} is not supported: give a positive number of minutes up to 1440",
            opts.minutes
        )));
    }
    compassd_sim::check_speed(opts.speed)?;
    let scenario = Scenario::load(&opts.scenario)?;
    let seed = opts.seed.or(scenario.seed).unwrap_or(0);
    let tmp;
    let dir = match &opts.work_dir {
        Some(d) => {
            std::fs::create_dir_all(d)
                .map_err(|e| SoakError::Io(format!("{}: {e}", d.display())))?;
            d.clone()
        }
        None => {
            tmp = tempfile::tempdir()
                .map_err(|e| SoakError::Io(format!("temporary directory: {e}")))?;
            tmp.path().to_path_buf()
        }
    };
    let total = Duration::from_secs_f64(opts.minutes * 60.0);
    // Calibrations 30 %, raw link 30 %, service 40 %.
    let cal_budget = total.mul_f64(0.3);
    let raw_budget = total.mul_f64(0.3);
    let svc_budget = total.mul_f64(0.4);

    let cal = cal::run(&scenario, seed, opts.speed, &dir, cal_budget).await?;
    let mut rss_warm_kb = 0;
    let raw_sim = svc::start_main_sim(&scenario, seed, opts.speed, &dir, &cal).await?;
    let raw = raw::run(
        &raw_sim,
        &scenario,
        seed,
        opts.speed,
        raw_budget,
        &mut rss_warm_kb,
    )
    .await?;
    let service = svc::run(&raw_sim, &scenario, opts.speed, &dir, svc_budget).await?;
    raw_sim.shutdown.cancel();
    let _ = raw_sim.handle.join().await;
    Ok(SoakReport {
        minutes: opts.minutes,
        speed: opts.speed,
        seed,
        scenario: opts.scenario.clone(),
        cal,
        raw,
        service,
        rss_start_kb,
        rss_warm_kb,
        rss_end_kb: vm_rss_kb(),
        wall_s: started.elapsed().as_secs_f64(),
    })
}
