//! Issue "heading in motion", item 4: `compassd record` with gpsd as the position source writes the GNSS
//! recording beside the raw CSV on its clock, and `compassd apply --gnss` replays the pair. The drive scenario
//! on `compassd simulate --gnss-link`, a real gpsd on the GNSS pty, all in real time (the fixes are put on the
//! module's clock by the host's).

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use compassd_model::heading::heading_difference_deg;

use crate::common::free_port;
use crate::process::{compassd_bin, signal, wait_exit};

/// Seconds of device time recorded.
const RECORD_S: f64 = 28.0;
/// Drive seed 11 leaves its first stop at 13.6 s: the recording has a stop and driving.
const SEED: &str = "11";

/// One truth row: device time, NED velocity (magnetic north, as the simulator's truth).
struct Velocity {
    t: f64,
    north: f64,
    east: f64,
}

fn read_velocities(path: &Path) -> Vec<Velocity> {
    let mut r = csv::Reader::from_path(path).unwrap();
    let h = r.headers().unwrap().clone();
    let col = |name: &str| h.iter().position(|c| c == name).unwrap();
    let (t, n, e) = (col("t"), col("vel_n_mps"), col("vel_e_mps"));
    r.records()
        .filter_map(Result::ok)
        .filter_map(|rec| {
            Some(Velocity {
                t: rec.get(t)?.parse().ok()?,
                north: rec.get(n)?.parse().ok()?,
                east: rec.get(e)?.parse().ok()?,
            })
        })
        .collect()
}

/// The first column (`t`) of a CSV with a header: its first and last value.
fn time_span(path: &Path) -> (f64, f64) {
    let mut r = csv::Reader::from_path(path).unwrap();
    let t: Vec<f64> = r
        .records()
        .filter_map(Result::ok)
        .filter_map(|rec| rec.get(0)?.parse().ok())
        .collect();
    (t[0], t[t.len() - 1])
}

#[test]
fn record_writes_the_gnss_beside_the_raw_csv_and_apply_replays_them() {
    let started = Instant::now();
    let dir = tempfile::tempdir().unwrap();
    let scenario_path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/drive.toml");
    let scenario = compassd_sim::Scenario::load(&scenario_path).unwrap();
    let (device, gnss_link, truth) = (
        dir.path().join("compass0"),
        dir.path().join("gnss0"),
        dir.path().join("truth.csv"),
    );
    let mut sim = Command::new(compassd_bin())
        .arg("simulate")
        .arg("--scenario")
        .arg(&scenario_path)
        .args(["--seed", SEED, "--link"])
        .arg(&device)
        .arg("--gnss-link")
        .arg(&gnss_link)
        .arg("--truth")
        .arg(&truth)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let deadline = Instant::now() + Duration::from_secs(10);
    while std::fs::symlink_metadata(&device).is_err()
        || std::fs::symlink_metadata(&gnss_link).is_err()
    {
        assert!(Instant::now() < deadline, "the simulator made no links");
        std::thread::sleep(Duration::from_millis(10));
    }
    let gpsd_port = free_port();
    let mut gpsd = crate::common::start_gpsd(
        gpsd_port,
        &dir.path().join("gpsd.pid"),
        std::fs::canonicalize(&gnss_link).unwrap(),
    );
    let config = dir.path().join("compassd.toml");
    std::fs::write(
        &config,
        format!("[location]\nsource = \"gpsd\"\ngpsd = \"127.0.0.1:{gpsd_port}\"\n"),
    )
    .unwrap();
    let raw = dir.path().join("drive.csv");
    let record = Command::new(compassd_bin())
        .arg("record")
        .arg("--config")
        .arg(&config)
        .arg("--port")
        .arg(&device)
        .arg("--output")
        .arg(&raw)
        .args(["--seconds", &RECORD_S.to_string()])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let recorded = record.wait_with_output().unwrap();
    // Stop gpsd by its pid and the simulator before judging, so a failure leaves nothing running.
    let _ = gpsd.kill();
    let _ = gpsd.wait();
    signal(&sim, "TERM");
    wait_exit(&mut sim, Duration::from_secs(10), "simulate");
    let stderr = String::from_utf8_lossy(&recorded.stderr).into_owned();
    assert!(recorded.status.success(), "record: {stderr}");
    let gnss = dir.path().join("drive-gnss.csv");
    assert!(
        stderr.contains(&format!("written to {}", gnss.display())) && stderr.contains("GNSS fixes"),
        "record says where the GNSS went and how many fixes: {stderr}"
    );
    assert!(!stderr.contains("no GNSS fix"), "{stderr}");

    let fixes = compassd_core::gnss_csv::read_gnss_file(&gnss).unwrap();
    let (raw_first, raw_last) = time_span(&raw);
    let (first, last) = (fixes[0].t_s, fixes[fixes.len() - 1].t_s);
    let rate = (fixes.len() - 1) as f64 / (last - first);
    assert!(
        fixes
            .iter()
            .all(|f| (raw_first..=raw_last).contains(&f.t_s)),
        "fixes {first:.3}-{last:.3} s outside the raw CSV's {raw_first:.3}-{raw_last:.3} s"
    );
    // The simulator's 5 Hz, from within 2 s of the recording's start to its end.
    assert!((4.7..=5.2).contains(&rate), "{rate:.2} Hz");
    assert!(
        first - raw_first < 2.0 && raw_last - last < 1.0,
        "fixes {first:.3}-{last:.3} s of {raw_first:.3}-{raw_last:.3} s"
    );
    assert!(
        fixes.len() as f64 >= 0.9 * 5.0 * (raw_last - raw_first - 2.0),
        "{} fixes",
        fixes.len()
    );

    // Against the truth: a fix stamped t carries the velocity of t − offset (the scenario's receiver), and
    // its stamp is put on the module's clock through the host's (a few ms).
    let spec = scenario.travel.unwrap();
    let declination = scenario.truth_module().environment.declination_deg;
    let truth = read_velocities(&truth);
    let at = |t: f64| {
        let i = truth.partition_point(|r| r.t < t);
        truth.get(i).filter(|r| (r.t - t).abs() < 0.05)
    };
    let (mut speed_err, mut track_err, mut slow_without_track) = (vec![], vec![], 0usize);
    for f in &fixes {
        let Some(v) = at(f.t_s - spec.gnss.offset_s) else {
            continue;
        };
        let want = v.north.hypot(v.east);
        speed_err.push(f.speed_mps - want);
        if want > 3.0 {
            let track = f.track_deg.expect("a moving fix has a track");
            let want_track = v.east.atan2(v.north).to_degrees() + declination;
            track_err.push(heading_difference_deg(track, want_track));
        } else if want < 0.1 && f.track_deg.is_none() {
            slow_without_track += 1;
        }
    }
    let (speed_rms, speed_max) = crate::common::rms_max(&speed_err);
    let (track_rms, track_max) = crate::common::rms_max(&track_err);
    eprintln!(
        "record: {} fixes at {rate:.2} Hz over {first:.2}-{last:.2} s (raw {raw_first:.2}-{raw_last:.2} s); \
         speed vs truth RMS {speed_rms:.3} m/s, max {speed_max:.3} m/s over {}; track RMS {track_rms:.2}°, \
         max {track_max:.2}° over {} moving; {slow_without_track} stopped fixes without a track",
        fixes.len(),
        speed_err.len(),
        track_err.len()
    );
    assert!(
        speed_err.len() * 10 >= fixes.len() * 9,
        "{} fixes matched",
        speed_err.len()
    );
    // 0.05 m/s per axis of noise, the knots' rounding, and up to 3 m/s² over the clock mapping's few ms.
    assert!(speed_max < 0.4, "speed max error {speed_max:.3} m/s");
    assert!(track_err.len() > 20, "{} moving fixes", track_err.len());
    assert!(track_max < 6.0, "track max error {track_max:.2}°");
    assert!(
        slow_without_track > 10,
        "{slow_without_track} stopped fixes without a track"
    );

    // The pair replays: `apply --gnss` writes the estimator's 1σ, GNSS-aided while moving.
    let q = scenario.truth_module().environment.field_ut;
    let file = crate::temperature::calibrate_hand_held(
        &scenario,
        q,
        compassd_truth::MotionSettings::default(),
        "test: hand-held poses of the installed module",
    );
    let cal = dir.path().join("cal.toml");
    std::fs::write(&cal, file.to_toml().unwrap()).unwrap();
    let out = dir.path().join("applied.csv");
    let applied = Command::new(compassd_bin())
        .arg("apply")
        .arg("--calibration")
        .arg(&cal)
        .arg("--input")
        .arg(&raw)
        .arg("--gnss")
        .arg(&gnss)
        .arg("--output")
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        applied.status.success(),
        "apply: {}",
        String::from_utf8_lossy(&applied.stderr)
    );
    let mut r = csv::Reader::from_path(&out).unwrap();
    let h = r.headers().unwrap().clone();
    let col = |name: &str| {
        h.iter()
            .position(|c| c == name)
            .unwrap_or_else(|| panic!("apply wrote no {name}: {h:?}"))
    };
    let (sigma, aided) = (col("heading_sigma_deg"), col("gnss_aided"));
    let rows: Vec<csv::StringRecord> = r.records().map(Result::unwrap).collect();
    let sigmas = rows
        .iter()
        .filter(|rec| {
            rec.get(sigma)
                .and_then(|s| s.parse::<f64>().ok())
                .is_some_and(f64::is_finite)
        })
        .count();
    let aided_rows = rows
        .iter()
        .filter(|rec| matches!(rec.get(aided), Some("1" | "true")))
        .count();
    eprintln!(
        "apply --gnss: {} rows, {sigmas} with heading_sigma_deg, {aided_rows} GNSS-aided; {:.1} s wall in all",
        rows.len(),
        started.elapsed().as_secs_f64()
    );
    assert_eq!(sigmas, rows.len(), "every row has its 1σ");
    assert!(aided_rows > 0, "no row GNSS-aided");
}

/// A module that reboots while `compassd record` runs (the `faults` scenario's reboot, here alone and sooner)
/// starts its clock again near 0: the raw CSV went back in time there and `calibrate --input` and `apply`
/// refused it. Its time goes on across the restart as `--calibrate`'s does (said), for a module that streams
/// at power-up and for one that does not (its STATUS says it restarted and the stream is started again).
#[test]
fn record_keeps_its_time_going_on_through_a_module_restart() {
    for autostart in [true, false] {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let scenario = d.join("reboot.toml");
        std::fs::write(
            &scenario,
            format!(
                "[device]\nautostart = {autostart}\n[faults]\n[[faults.reboot]]\nat_s = 12.0\noff_s = 0.2\n"
            ),
        )
        .unwrap();
        let device = d.join("compass0");
        let mut sim = Command::new(compassd_bin())
            .arg("simulate")
            .arg("--scenario")
            .arg(&scenario)
            .args(["--speed", "5", "--link"])
            .arg(&device)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let deadline = Instant::now() + Duration::from_secs(10);
        while std::fs::symlink_metadata(&device).is_err() {
            assert!(Instant::now() < deadline, "the simulator made no link");
            std::thread::sleep(Duration::from_millis(10));
        }
        let config = d.join("compassd.toml");
        std::fs::write(&config, "").unwrap();
        let raw = d.join("raw.csv");
        let stderr_path = d.join("record.err");
        let mut record = Command::new(compassd_bin())
            .arg("record")
            .arg("--config")
            .arg(&config)
            .arg("--port")
            .arg(&device)
            .arg("--output")
            .arg(&raw)
            .args(["--seconds", "20"])
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&stderr_path).unwrap())
            .spawn()
            .unwrap();
        // 20 s at 5× real time; a recording whose stream never came back would run on.
        let deadline = Instant::now() + Duration::from_secs(60);
        let status = loop {
            if let Some(status) = record.try_wait().unwrap() {
                break Some(status);
            }
            if Instant::now() > deadline {
                let _ = record.kill();
                let _ = record.wait();
                break None;
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        signal(&sim, "TERM");
        wait_exit(&mut sim, Duration::from_secs(10), "simulate");
        let err = std::fs::read_to_string(&stderr_path).unwrap();
        let status = status.unwrap_or_else(|| {
            panic!("autostart {autostart}: record still running after 60 s: {err}")
        });
        assert!(status.success(), "autostart {autostart}: {err}");
        assert!(
            err.contains("the module restarted (its clock went back to")
                && err.contains("the recording's time goes on from"),
            "autostart {autostart}: {err}"
        );
        // The recording reads back (its time increasing) and runs past the restart to the 20 s asked for.
        let rows: Vec<_> = compassd_core::csvio::RawReader::new(std::fs::File::open(&raw).unwrap())
            .unwrap()
            .collect::<Result<_, _>>()
            .unwrap_or_else(|e| panic!("autostart {autostart}: {e}"));
        let (first, last) = time_span(&raw);
        assert!(
            last - first >= 20.0 && rows.len() > 1900,
            "autostart {autostart}: {first}-{last} s, {} rows",
            rows.len()
        );
    }
}
