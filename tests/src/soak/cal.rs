//! The calibration phase: repeated `calibrate_live` on a simulator with magnets near some poses and
//! parameter-write faults; after every attempt the flash must hold the previous image or exactly the image
//! of the calibration the host computed, and an accepted calibration must use no disturbed pose.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use compassd::live::{calibrate_live, LiveError, LiveOptions};
use compassd_core::calfile::CalibrationFile;
use compassd_core::calsetup::FieldSource;
use compassd_core::stream::detector_sample;
use compassd_host::link::DeviceLink;
use compassd_model::calibrate::{calibrate, Calibration, MIN_CALIBRATION_POSES};
use compassd_model::pose::{DetectorSettings, Pose, PoseDetector, PoseEvent};
use compassd_protocol::{ParamImage, Sample, SampleStatus};
use compassd_sim::{
    run_on_pty, BootImage, FaultCounters, FlashStore, Scenario, SimConfig, SimHandle,
};
use tokio_util::sync::CancellationToken;

use super::raw::sub_counters;
use super::SoakError;

/// What the calibration phase measured.
#[derive(Debug, Clone, Default)]
pub struct CalReport {
    /// Wall time of the phase, s.
    pub wall_s: f64,
    /// `calibrate_live` runs.
    pub attempts: u64,
    /// Runs that wrote and verified a calibration.
    pub written: u64,
    /// Runs refused by the quality gate (nothing written).
    pub quality_refused: u64,
    /// Runs whose write failed (NAK, timeout, CRC mismatch after a power loss...).
    pub write_failed: u64,
    /// Other failures (collection timeout, link error).
    pub other_failed: u64,
    /// Attempts after which the flash held the previous image.
    pub flash_kept_previous: u64,
    /// Attempts after which the flash held exactly the image of the host's calibration file.
    pub flash_is_new: u64,
    /// Of those, attempts the host reported as failed (a reply lost after the module applied the commit).
    pub new_image_but_host_failed: u64,
    /// Attempts after which the flash held anything else (partial, unverified, corrupt), or a successful
    /// write whose flash is not the new image. Must be 0.
    pub bad_flash_states: u64,
    /// Poses used by the accepted calibrations (checked against the truth).
    pub poses_checked: u64,
    /// Poses those calibrations rejected.
    pub poses_rejected: u64,
    /// Of the rejected ones, poses that overlap a disturbed interval of the truth.
    pub rejected_disturbed: u64,
    /// Poses (used or rejected) of accepted calibrations that overlap a disturbed interval.
    pub poses_disturbed_total: u64,
    /// Accepted calibrations that used at least one disturbed pose. Must be 0.
    pub accepted_with_disturbed_pose: u64,
    /// Accepted calibrations whose poses the replay of raw.csv did not reproduce. Must be 0.
    pub pose_replay_failures: u64,
    /// The simulator's counters over the phase.
    pub faults: FaultCounters,
    /// One line per attempt.
    pub outcomes: Vec<String>,
    /// The simulator's flash file (copied to the main simulator: the same module).
    pub flash_path: PathBuf,
    /// The last calibration file the host computed.
    pub last_calibration_file: Option<PathBuf>,
}

/// The scenario without stalls, unplugs and reboots (a calibration is a one-shot job on a bench); the
/// byte faults, magnets and parameter-write faults stay.
fn cal_scenario(s: &Scenario) -> Scenario {
    let mut c = s.clone();
    c.faults.stall = None;
    c.faults.unplug.clear();
    c.faults.reboot.clear();
    c
}

/// The flash as the device would boot it: `Ok(None)` = factory (empty store), `Err` = corrupt.
fn flash_image(flash: &Path) -> Result<Option<ParamImage>, ()> {
    match FlashStore::new(flash).boot() {
        BootImage::Empty => Ok(None),
        BootImage::Valid { image, .. } => Ok(Some(image)),
        BootImage::Corrupt => Err(()),
    }
}

/// Disturbed intervals `[t0, t1]` (device seconds) of boot `boot` in the truth file.
fn disturbed_intervals(truth: &Path, boot: u64) -> Result<Vec<(f64, f64)>, SoakError> {
    let mut r = csv::Reader::from_path(truth)
        .map_err(|e| SoakError::Io(format!("{}: {e}", truth.display())))?;
    let h = r
        .headers()
        .map_err(|e| SoakError::Io(format!("{}: {e}", truth.display())))?
        .clone();
    let col = |name: &str| {
        h.iter()
            .position(|c| c == name)
            .ok_or_else(|| SoakError::Io(format!("{}: no column {name}", truth.display())))
    };
    let (ct, cd, cb) = (col("t")?, col("disturbed")?, col("boot")?);
    let mut out: Vec<(f64, f64)> = Vec::new();
    let mut open: Option<(f64, f64)> = None;
    let mut rec = csv::StringRecord::new();
    while r.read_record(&mut rec).unwrap_or(false) {
        let (Some(t), Some(d), Some(b)) = (
            rec.get(ct).and_then(|v| v.parse::<f64>().ok()),
            rec.get(cd),
            rec.get(cb).and_then(|v| v.parse::<u64>().ok()),
        ) else {
            continue;
        };
        if b != boot {
            continue;
        }
        if d == "1" {
            open = Some(open.map_or((t, t), |(s, _)| (s, t)));
        } else if let Some(iv) = open.take() {
            out.push(iv);
        }
    }
    out.extend(open);
    Ok(out)
}

/// The poses the live run detected, rebuilt from its raw.csv by running the detector as `calibrate_live`
/// does (same settings, the same provisional centres after every calibration), up to the calibration's
/// pose count.
fn replay_poses(raw: &Path, cal: &Calibration) -> Result<Vec<Pose>, String> {
    let mut r = csv::Reader::from_path(raw).map_err(|e| e.to_string())?;
    let mut detector = PoseDetector::new(DetectorSettings::default());
    let mut rec = csv::StringRecord::new();
    while r.read_record(&mut rec).map_err(|e| e.to_string())? {
        let f = |i: usize| rec.get(i).and_then(|v| v.parse::<f64>().ok());
        let c = |i: usize| f(i).map(|v| v as i16);
        let (Some(t), Some(temp)) = (f(0), f(10)) else {
            return Err("a raw.csv row without t or temperature".into());
        };
        let counts: Option<Vec<i16>> = (1..10).map(c).collect();
        let Some(k) = counts else {
            return Err("a raw.csv row without counts".into());
        };
        let arr = |o: usize| [k[o], k[o + 1], k[o + 2]];
        let t_us = (t * 1e6).round() as u64;
        let s = Sample {
            timestamp_us: t_us as u32,
            counter: 0,
            accel_raw: arr(0),
            mag_set_raw: arr(3),
            mag_reset_raw: arr(6),
            temperature_raw: (temp * 100.0).round() as i16,
            status: SampleStatus::EMPTY,
        };
        let t_s = t_us as f64 * 1e-6;
        if let Some(PoseEvent::Accepted(_)) = detector.push(detector_sample(&s, t_s)) {
            let n = detector.poses().len();
            if n >= MIN_CALIBRATION_POSES {
                if let Ok(c) = calibrate(detector.poses(), &cal.settings) {
                    detector.set_centers(c.accel.params.bias, c.mag.params.bias);
                }
            }
            if n == cal.poses_total {
                return Ok(detector.poses().to_vec());
            }
        }
    }
    Err(format!(
        "the replay found {} poses, the calibration used {}",
        detector.poses().len(),
        cal.poses_total
    ))
}

fn overlaps(p: &Pose, ivs: &[(f64, f64)]) -> bool {
    ivs.iter()
        .any(|(a, b)| p.t_start_s <= *b && *a <= p.t_end_s)
}

fn live_options(out: &Path, field_ut: f64) -> LiveOptions {
    LiveOptions {
        field: FieldSource {
            field_ut: Some(field_ut),
            ..FieldSource::default()
        },
        dry_run: false,
        output_dir: out.to_path_buf(),
        calibration: compassd_config::CalibrationPolicy::default(),
        timeout_s: 900.0,
        rate_hz: 100,
        source: "soak simulator".into(),
    }
}

async fn attempt(
    handle: &SimHandle,
    opts: &LiveOptions,
    limit: Duration,
) -> Result<compassd::live::LiveOutcome, String> {
    let io = compassd_host::transport::open_serial(&handle.device_path(), 115_200)
        .map_err(|e| format!("cannot open the simulator: {e}"))?;
    let (mut link, mut events) = DeviceLink::new(io, Duration::from_millis(500));
    match tokio::time::timeout(
        limit,
        calibrate_live(&mut link, &mut events, opts, &CancellationToken::new()),
    )
    .await
    {
        Ok(Ok(o)) => Ok(o),
        Ok(Err(e)) => Err(classify(&e)),
        Err(_) => Err(format!(
            "other: no result within {} s wall",
            limit.as_secs()
        )),
    }
}

fn classify(e: &LiveError) -> String {
    match e {
        LiveError::GatesFailed(_) => format!("quality: {e}"),
        LiveError::Write(w) => format!("write: {w}"),
        other => format!("other: {other}"),
    }
}

/// Runs calibration attempts for `budget` of wall time (at least one).
pub(crate) async fn run(
    scenario: &Scenario,
    seed: u64,
    speed: f64,
    dir: &Path,
    budget: Duration,
) -> Result<CalReport, SoakError> {
    let started = Instant::now();
    let deadline = started + budget;
    let flash = dir.join("cal-flash.bin");
    let truth = dir.join("cal-truth.csv");
    let _ = std::fs::remove_file(&flash);
    let config = SimConfig {
        scenario: cal_scenario(scenario),
        seed,
        speed,
        flash_path: Some(flash.clone()),
        truth_path: Some(truth.clone()),
    };
    let shutdown = CancellationToken::new();
    let handle = run_on_pty(config, shutdown.clone()).await?;
    let field_ut = scenario.truth_module().environment.field_ut;
    // Long enough for a power loss to end and the truth file to be flushed (1 s of device time).
    let settle = Duration::from_secs_f64((2.0 / speed).max(0.3));
    let mut rep = CalReport {
        flash_path: flash.clone(),
        ..CalReport::default()
    };
    let counters_start = handle.fault_counters();
    while rep.attempts == 0 || Instant::now() < deadline {
        rep.attempts += 1;
        let k = rep.attempts;
        let prev = match flash_image(&flash) {
            Ok(p) => p,
            Err(()) => {
                rep.bad_flash_states += 1;
                None
            }
        };
        let c = handle.fault_counters();
        let boot = c.reboots + c.power_losses;
        let out = dir.join(format!("cal-{k}"));
        let opts = live_options(&out, field_ut);
        // An attempt may overrun the phase by at most 60 s.
        let limit = deadline.saturating_duration_since(Instant::now()) + Duration::from_secs(60);
        let result = attempt(&handle, &opts, limit).await;
        tokio::time::sleep(settle).await;

        // The flash against the previous image and the host's computed image.
        let cal_file = out.join("calibration.toml");
        let new_image = std::fs::read_to_string(&cal_file)
            .ok()
            .and_then(|t| CalibrationFile::from_toml(&t).ok())
            .and_then(|f| f.device_image().ok());
        if new_image.is_some() {
            rep.last_calibration_file = Some(cal_file.clone());
        }
        let now = flash_image(&flash);
        let ok = result.is_ok();
        let flash_state = match &now {
            Err(()) => {
                rep.bad_flash_states += 1;
                "flash CORRUPT"
            }
            Ok(img) if new_image.is_some() && *img == new_image && (ok || *img != prev) => {
                rep.flash_is_new += 1;
                if !ok {
                    rep.new_image_but_host_failed += 1;
                }
                "flash = new image"
            }
            Ok(img) if *img == prev => {
                rep.flash_kept_previous += 1;
                if ok {
                    // Reported written and verified, but the module does not hold it.
                    rep.bad_flash_states += 1;
                    "flash = previous image although the host verified the write (BAD)"
                } else {
                    "flash = previous image"
                }
            }
            Ok(_) => {
                rep.bad_flash_states += 1;
                "flash = NEITHER the previous nor the new image (BAD)"
            }
        };
        let line = match result {
            Ok(o) => {
                rep.written += 1;
                let mut text = format!(
                    "attempt {k}: written and verified, {} poses ({} rejected), predicted heading error {:.3}°",
                    o.calibration.poses_total,
                    o.calibration.rejected.len(),
                    o.calibration.predicted_heading_error_deg
                );
                match replay_poses(&out.join("raw.csv"), &o.calibration) {
                    Err(why) => {
                        rep.pose_replay_failures += 1;
                        text.push_str(&format!("; pose replay failed: {why}"));
                    }
                    Ok(poses) => {
                        let rejected_ok = o.calibration.rejected.iter().all(|r| {
                            poses
                                .get(r.pose_index)
                                .is_some_and(|p| (p.t_start_s - r.t_start_s).abs() < 1e-6)
                        });
                        if !rejected_ok {
                            rep.pose_replay_failures += 1;
                            text.push_str("; replayed poses do not match the rejected list");
                        }
                        let ivs = disturbed_intervals(&truth, boot)?;
                        let mut used_disturbed = 0;
                        for (i, p) in poses.iter().enumerate() {
                            let rejected = o.calibration.rejected.iter().any(|r| r.pose_index == i);
                            let d = overlaps(p, &ivs);
                            rep.poses_disturbed_total += u64::from(d);
                            if rejected {
                                rep.poses_rejected += 1;
                                rep.rejected_disturbed += u64::from(d);
                            } else {
                                rep.poses_checked += 1;
                                used_disturbed += u64::from(d);
                            }
                        }
                        if used_disturbed > 0 {
                            rep.accepted_with_disturbed_pose += 1;
                        }
                        text.push_str(&format!(
                            "; {} disturbed intervals in the truth, {used_disturbed} used poses disturbed",
                            ivs.len()
                        ));
                    }
                }
                text
            }
            Err(e) => {
                if e.starts_with("quality") {
                    rep.quality_refused += 1;
                } else if e.starts_with("write") {
                    rep.write_failed += 1;
                } else {
                    rep.other_failed += 1;
                }
                format!("attempt {k}: {e}")
            }
        };
        rep.outcomes.push(format!("{line}; {flash_state}"));
    }
    rep.faults = sub_counters(&handle.fault_counters(), &counters_start);
    shutdown.cancel();
    let _ = handle.join().await;
    rep.wall_s = started.elapsed().as_secs_f64();
    Ok(rep)
}
