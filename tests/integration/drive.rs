//! Issue 19 item 6: the simulator drives. The drive scenario's GNSS link read by a real gpsd: its TPV carries
//! the speed, track, climb and time of the simulated vehicle (the truth, delayed by the scenario's latency).

use std::path::Path;
use std::time::Duration;

use compassd_model::heading::heading_difference_deg;
use compassd_sim::{run_gnss_link_from, Scenario, TravelSource};
use tokio_util::sync::CancellationToken;

use crate::common::free_port;

/// The gpsd binary: Debian's package puts it in /usr/sbin (`.ci/run` installs it when missing).
pub(crate) fn gpsd_binary() -> std::path::PathBuf {
    ["/usr/sbin/gpsd", "/usr/bin/gpsd", "/usr/local/sbin/gpsd"]
        .iter()
        .map(std::path::PathBuf::from)
        .find(|p| p.exists())
        .expect("gpsd is not installed: `apt-get install gpsd` (.ci/run does it)")
}

/// Unix seconds of an ISO 8601 UTC time as gpsd writes it (`2026-12-19T00:35:03.370Z`).
pub(crate) fn unix_s(iso: &str) -> Option<f64> {
    let (date, time) = iso.trim_end_matches('Z').split_once('T')?;
    let mut d = date.split('-').map(|x| x.parse::<i64>());
    let (y, m, day) = (d.next()?.ok()?, d.next()?.ok()?, d.next()?.ok()?);
    let mut t = time.split(':');
    let (hh, mm, ss) = (
        t.next()?.parse::<f64>().ok()?,
        t.next()?.parse::<f64>().ok()?,
        t.next()?.parse::<f64>().ok()?,
    );
    // H. Hinnant's days_from_civil.
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let mp = (m + 9) % 12;
    let doy = (153 * mp + 2) / 5 + day - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    let days = era * 146_097 + doe - 719_468;
    Some(days as f64 * 86_400.0 + hh * 3600.0 + mm * 60.0 + ss)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn gpsd_reads_the_simulated_drives_gnss() {
    let dir = tempfile::tempdir().unwrap();
    let scenario_path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/drive.toml");
    let scenario = Scenario::load(&scenario_path).unwrap();
    let spec = scenario.travel.unwrap();
    let declination = scenario.truth_module().environment.declination_deg;
    let seed = 7;
    // Ten times real time: the first stop and a minute of driving in a few seconds.
    let speed = 10.0;
    let link = dir.path().join("gnss0");
    let utc_start_s = (std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs_f64())
    .floor();
    let shutdown = CancellationToken::new();
    let task = {
        let (scenario, link, token) = (scenario.clone(), link.clone(), shutdown.clone());
        tokio::spawn(async move {
            run_gnss_link_from(&scenario, seed, speed, &link, utc_start_s, token).await
        })
    };
    while std::fs::symlink_metadata(&link).is_err() {
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let gpsd_port = free_port();
    let pid_file = dir.path().join("gpsd.pid");
    let mut gpsd =
        crate::common::start_gpsd(gpsd_port, &pid_file, std::fs::canonicalize(&link).unwrap());
    let tpvs = async {
        let (mut lines, _watch) = crate::common::gpsd_watch(gpsd_port).await;
        let mut tpvs = Vec::new();
        // Until 60 s of device time are past (the drive's first stop ends within 30 s).
        let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
        while let Ok(Ok(Some(line))) = tokio::time::timeout_at(deadline, lines.next_line()).await {
            let v: serde_json::Value = serde_json::from_str(&line).unwrap_or_default();
            if v["class"] == "TPV" && v["time"].is_string() {
                let t = unix_s(v["time"].as_str().unwrap_or_default()).unwrap() - utc_start_s;
                tpvs.push((t, v));
                if t > 60.0 {
                    break;
                }
            }
        }
        tpvs
    }
    .await;
    // Stop gpsd by its pid before judging, so a failure leaves nothing running.
    let _ = gpsd.kill();
    let _ = gpsd.wait();
    shutdown.cancel();
    task.await.unwrap().unwrap();

    let mut truth = TravelSource::new(&scenario, seed).unwrap();
    let (mut moving, mut tracks, mut climbs) = (0, 0, 0);
    assert!(tpvs.len() > 100, "{} TPVs from gpsd", tpvs.len());
    for (t, v) in &tpvs {
        // Stamped on the device clock's 0.2 s grid (RMC's centiseconds).
        let k = t * spec.gnss.rate_hz;
        assert!(
            (k - k.round()).abs() < 0.05,
            "TPV at {t} s is off the 5 Hz grid: {v}"
        );
        let state = truth.state_at(t - spec.gnss.offset_s);
        let vel = state.velocity_ned_mps;
        let want_speed = vel.x.hypot(vel.y);
        let Some(speed) = v["speed"].as_f64() else {
            continue;
        };
        // 0.05 m/s per axis of noise: 5σ, plus the knots' rounding.
        assert!(
            (speed - want_speed).abs() < 0.3,
            "at {t} s: speed {speed} vs {want_speed} m/s: {v}"
        );
        if want_speed > 3.0 {
            moving += 1;
            let track = v["track"].as_f64().expect("a moving TPV has a track");
            let want = vel.y.atan2(vel.x).to_degrees() + declination;
            let e = heading_difference_deg(track, want);
            assert!(e.abs() < 6.0, "at {t} s: track {track}° vs {want}°: {v}");
            tracks += 1;
            if let Some(climb) = v["climb"].as_f64() {
                // gpsd differentiates GGA's altitude over the 0.2 s between fixes.
                let before = truth
                    .state_at(t - spec.gnss.offset_s - 0.1)
                    .velocity_ned_mps
                    .z;
                assert!(
                    (climb + before).abs() < 0.3,
                    "at {t} s: climb {climb} vs {} m/s: {v}",
                    -before
                );
                climbs += 1;
            }
        }
    }
    eprintln!(
        "{} TPVs, {moving} moving, {tracks} with a track, {climbs} with a climb",
        tpvs.len()
    );
    assert!(
        moving > 20 && tracks > 20,
        "{moving} moving TPVs, {tracks} with a track"
    );
    assert!(
        climbs > 10,
        "gpsd gave a climb on only {climbs} moving TPVs"
    );
}

/// One served JSON line of the shared drive ([`served_drive`]).
pub(crate) struct Served {
    pub t: f64,
    pub heading_deg: Option<f64>,
    pub sigma_deg: Option<f64>,
    pub gnss_aided: bool,
    pub quality: String,
    /// The estimator's own per-sample `dynamic`.
    pub dynamic: Option<bool>,
}

/// What the shared drive served, with the simulator's truth.
pub(crate) struct ServedDrive {
    /// Its JSON lines over 110 s of device time.
    pub lines: Vec<Served>,
    pub truth: Vec<crate::common::TimedTruth>,
    /// Every status the broker got on `compassd/drive/status`.
    pub statuses: Vec<serde_json::Value>,
}

static SERVED_DRIVE: std::sync::OnceLock<ServedDrive> = std::sync::OnceLock::new();

/// The drive scenario (seed 7) in real time, its GNSS on the second pty read by a real gpsd, `compassd run`
/// with `location.source = "gpsd"` (the module calibrated from hand-held poses, not swung) and telemetry to a
/// real Mosquitto: its served JSON lines over 110 s of device time (seed 7 stands 21 s, drives a minute and
/// stops for 20 s at 82-103 s) and every status published. Run once for the tests that only read it (each
/// run is two minutes of real time); a test that comes while it runs waits for it.
pub(crate) fn served_drive() -> &'static ServedDrive {
    SERVED_DRIVE.get_or_init(|| {
        tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap()
            .block_on(serve_the_drive())
    })
}

async fn serve_the_drive() -> ServedDrive {
    use rumqttc::{Event, Packet};
    let dir = tempfile::tempdir().unwrap();
    let (port, broker) = crate::telemetry::plain_broker(dir.path()).await;
    let scenario_path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/drive.toml");
    let scenario = Scenario::load(&scenario_path).unwrap();
    let seed = 7;
    // Real time: the service puts gpsd's UTC fixes on the module's clock by the host's clock.
    let speed = 1.0;
    let q = scenario.truth_module().environment.field_ut;
    let file = crate::temperature::calibrate_hand_held(
        &scenario,
        q,
        compassd_truth::MotionSettings::default(),
        "test: hand-held poses of the installed module",
    );
    let utc_start_s = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs_f64();
    let sim = crate::common::start_scenario(dir.path(), scenario.clone(), seed, speed).await;
    let link = dir.path().join("gnss0");
    let shutdown = CancellationToken::new();
    let gnss_task = {
        let (scenario, link, token) = (scenario.clone(), link.clone(), shutdown.clone());
        tokio::spawn(async move {
            run_gnss_link_from(&scenario, seed, speed, &link, utc_start_s, token).await
        })
    };
    while std::fs::symlink_metadata(&link).is_err() {
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    crate::common::write_calibration(&sim, &file).await;
    let state = dir.path().join("state");
    compassd::StateDir::open(&state)
        .unwrap()
        .save(&file)
        .unwrap();
    let gpsd_port = free_port();
    let gpsd = crate::telemetry::Killed(crate::common::start_gpsd(
        gpsd_port,
        &dir.path().join("gpsd.pid"),
        std::fs::canonicalize(&link).unwrap(),
    ));
    let mut config = compassd_config::Config::default();
    config.service.state_dir = state;
    config.service.control_socket = None;
    config.location.field_ut = Some(q);
    config.location.source = compassd_config::LocationSource::Gpsd;
    config.location.gpsd = format!("127.0.0.1:{gpsd_port}").parse().unwrap();
    config.telemetry.mqtt = format!("mqtt://127.0.0.1:{port}");
    config.telemetry.topic_id = "drive".into();
    // Every status the broker gets, with the time compassd made it.
    let (_sub, mut events) = crate::telemetry::subscriber(port, "dashboard").await;
    let statuses = std::sync::Arc::new(std::sync::Mutex::new(Vec::<serde_json::Value>::new()));
    let collector = {
        let statuses = statuses.clone();
        tokio::spawn(async move {
            while let Ok(ev) = events.poll().await {
                if let Event::Incoming(Packet::Publish(p)) = ev {
                    if p.topic == "compassd/drive/status" {
                        let v = serde_json::from_slice(&p.payload).unwrap_or_default();
                        statuses.lock().unwrap().push(v);
                    }
                }
            }
        })
    };
    let parse = |v: &serde_json::Value| Served {
        t: v["t"].as_f64().unwrap_or(f64::NAN),
        heading_deg: v["heading_deg"].as_f64(),
        sigma_deg: v["heading_sigma_deg"].as_f64(),
        gnss_aided: v["gnss_aided"].as_bool().unwrap_or(false),
        quality: v["attitude_quality"].as_str().unwrap_or("").to_owned(),
        dynamic: v["dynamic"].as_bool(),
    };
    let lines = crate::common::serve_json(
        &sim,
        config,
        parse,
        |l: &[Served]| matches!((l.first(), l.last()), (Some(a), Some(b)) if b.t - a.t >= 110.0),
    )
    .await;
    // The last statuses on their way.
    tokio::time::sleep(Duration::from_millis(500)).await;
    collector.abort();
    drop(gpsd);
    shutdown.cancel();
    let _ = gnss_task.await;
    sim.shutdown.cancel();
    let _ = sim.handle.join().await;
    drop(broker);
    let statuses = statuses.lock().unwrap().clone();
    ServedDrive {
        lines,
        truth: crate::common::read_truth_by_time(&sim.truth),
        statuses,
    }
}

/// Issue 19 item 6, end to end: the served JSON heading of the shared drive ([`served_drive`]) over its first
/// 90 s of device time (the first stop and a minute of driving), scored against the simulator's truth.
#[test]
fn the_service_serves_the_estimators_heading_while_driving() {
    let drive = served_drive();
    let first_t = drive.lines.first().map_or(0.0, |l| l.t);
    let lines: Vec<&Served> = drive
        .lines
        .iter()
        .filter(|l| l.t - first_t <= 90.0)
        .collect();
    let truth = &drive.truth;
    let (mut moving, mut still, mut within, mut aided) = (vec![], vec![], 0usize, 0usize);
    for l in lines.iter().filter(|l| l.t > first_t + 5.0) {
        let (Some(h), Some(row)) = (l.heading_deg, crate::common::nearest(truth, l.t)) else {
            continue;
        };
        let e = heading_difference_deg(h, row.heading_deg);
        if row.still {
            still.push(e);
        } else {
            moving.push(e);
            aided += usize::from(l.gnss_aided);
            if l.sigma_deg.is_some_and(|s| e.abs() <= 2.0 * s) {
                within += 1;
            }
        }
    }
    let (rms_moving, max_moving) = crate::common::rms_max(&moving);
    let (rms_still, _) = crate::common::rms_max(&still);
    let qualities: std::collections::BTreeSet<&str> =
        lines.iter().map(|l| l.quality.as_str()).collect();
    eprintln!(
        "served while driving: {} moving lines, RMS {rms_moving:.2}°, max {max_moving:.2}°, {:.1} % within 2σ, {aided} GNSS-aided; {} still lines, RMS {rms_still:.2}°; qualities {qualities:?}",
        moving.len(),
        100.0 * within as f64 / moving.len().max(1) as f64,
        still.len()
    );
    assert!(moving.len() > 500, "{} moving lines", moving.len());
    assert!(
        aided * 2 > moving.len(),
        "{aided} of {} moving lines GNSS-aided",
        moving.len()
    );
    assert!(rms_moving < 1.5, "moving heading RMS {rms_moving:.2}°");
    assert!(
        within * 10 >= moving.len() * 8,
        "{within} of {} within 2σ",
        moving.len()
    );
}

/// Issue 32 item 6: the drive scenario's declination is the World Magnetic Model's at its start position
/// (what compassd computes from gpsd's fix there, and gpsd's own magvar), so HDT matches the simulated truth.
/// The model's secular change there is about 0.2° a year: the file gives the value for 2026-12 and this
/// allows 0.5°, a couple of years' drift, before the file wants the new value.
#[test]
fn the_drive_scenarios_declination_is_the_world_magnetic_models_at_its_position() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/drive.toml");
    let scenario = Scenario::load(&path).unwrap();
    let src = TravelSource::new(&scenario, 1).unwrap();
    let spec = src.spec();
    let wmm = compassd_model::geo::local_field(
        spec.start_lat_deg,
        spec.start_lon_deg,
        spec.start_alt_m,
        compassd_core::calsetup::today(),
    )
    .unwrap();
    let file = scenario.truth_module().environment.declination_deg;
    eprintln!(
        "drive.toml: declination {file}°; World Magnetic Model at {} N, {} E today: {:.2}° (field {:.1} µT, dip {:.1}°)",
        spec.start_lat_deg, spec.start_lon_deg, wmm.declination_deg, wmm.intensity_ut, wmm.inclination_deg
    );
    assert!(
        (file - wmm.declination_deg).abs() <= 0.5,
        "drive.toml's declination {file}° is not the World Magnetic Model's {:.2}° at its position",
        wmm.declination_deg
    );
}

/// Issue 29 item 4, end to end: the car of `scenarios/drive.toml` with its module's bench calibration only (the
/// car's iron not in it), `compassd run` with gpsd on the driving simulator: the served heading's 1σ covers the
/// deviation the unswung iron makes (at least 90 % of the moving lines within 2σ), health flags it within 30 s of
/// driving, and its advice is the swing.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_unswung_installation_is_never_confident_through_the_service() {
    let dir = tempfile::tempdir().unwrap();
    let scenario_path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/drive.toml");
    let scenario = Scenario::load(&scenario_path).unwrap();
    let seed = 7;
    // Real time: the service puts gpsd's UTC fixes on the module's clock by the host's clock.
    let speed = 1.0;
    let q = scenario.truth_module().environment.field_ut;
    // The bench calibration of the module alone: the car's iron is not in it (never swung).
    let mut bench = scenario.clone();
    bench.vehicle = None;
    let file = crate::temperature::calibrate_hand_held(
        &bench,
        q,
        compassd_truth::MotionSettings::default(),
        "test: hand-held poses of the installed module",
    );
    let utc_start_s = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs_f64();
    let sim = crate::common::start_scenario(dir.path(), scenario.clone(), seed, speed).await;
    let link = dir.path().join("gnss0");
    let shutdown = CancellationToken::new();
    let gnss_task = {
        let (scenario, link, token) = (scenario.clone(), link.clone(), shutdown.clone());
        tokio::spawn(async move {
            run_gnss_link_from(&scenario, seed, speed, &link, utc_start_s, token).await
        })
    };
    while std::fs::symlink_metadata(&link).is_err() {
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    {
        let (mut module, _events) = crate::common::connect(&sim);
        module.device_info_compatible().await.unwrap();
        compassd_host::writeback::write_image_v2(&mut module, &file.device_image_v2().unwrap())
            .await
            .unwrap();
        module.close().await;
    }
    let state = dir.path().join("state");
    compassd::StateDir::open(&state)
        .unwrap()
        .save(&file)
        .unwrap();
    let gpsd_port = free_port();
    let mut gpsd = crate::common::start_gpsd(
        gpsd_port,
        &dir.path().join("gpsd.pid"),
        std::fs::canonicalize(&link).unwrap(),
    );
    let mut config = compassd_config::Config::default();
    config.service.state_dir = state;
    config.location.field_ut = Some(q);
    config.location.source = compassd_config::LocationSource::Gpsd;
    config.location.gpsd = format!("127.0.0.1:{gpsd_port}").parse().unwrap();
    let parse = |v: &serde_json::Value| UnswungLine {
        t: v["t"].as_f64().unwrap_or(f64::NAN),
        heading_deg: v["heading_deg"].as_f64(),
        sigma_deg: v["heading_sigma_deg"].as_f64(),
        quality: v["attitude_quality"].as_str().unwrap_or("").to_owned(),
        installation: v["installation"].as_str().unwrap_or("").to_owned(),
        health: format!(
            "{} {}",
            v["health"].as_str().unwrap_or(""),
            v["health_reason"].as_str().unwrap_or("")
        ),
    };
    // 90 s of device time: the first stop (10-30 s) and a minute of driving.
    let lines = crate::common::serve_json(
        &sim,
        config,
        parse,
        |l: &[UnswungLine]| matches!((l.first(), l.last()), (Some(a), Some(b)) if b.t - a.t >= 90.0),
    )
    .await;
    let _ = gpsd.kill();
    let _ = gpsd.wait();
    shutdown.cancel();
    let _ = gnss_task.await;
    sim.shutdown.cancel();
    let _ = sim.handle.join().await;

    let truth = crate::common::read_truth_by_time(&sim.truth);
    let first_t = lines.first().map_or(0.0, |l| l.t);
    let (mut moving, mut within, mut errs) = (0usize, 0usize, Vec::new());
    let mut first_moving: Option<f64> = None;
    for l in lines.iter().filter(|l| l.t > first_t + 5.0) {
        let (Some(h), Some(row)) = (l.heading_deg, crate::common::nearest(&truth, l.t)) else {
            continue;
        };
        if row.still {
            continue;
        }
        first_moving.get_or_insert(l.t);
        let e = heading_difference_deg(h, row.heading_deg);
        errs.push(e);
        moving += 1;
        if l.sigma_deg.is_some_and(|s| e.abs() <= 2.0 * s) {
            within += 1;
        }
    }
    let flagged = lines
        .iter()
        .find(|l| l.health.contains("installation not calibrated"));
    // The served line says it too, with the health: `installation` `unswung` before, `not_calibrated` after,
    // never `swung`.
    let said = lines.iter().find(|l| l.installation == "not_calibrated");
    let words: std::collections::BTreeSet<&str> =
        lines.iter().map(|l| l.installation.as_str()).collect();
    assert!(!words.contains("swung"), "installation words {words:?}");
    match (said, flagged) {
        (Some(s), Some(f)) => assert!(
            (s.t - f.t).abs() <= 1.0,
            "said at {} s, flagged at {} s",
            s.t,
            f.t
        ),
        _ => panic!(
            "installation words {words:?}, flagged {:?}",
            flagged.map(|f| f.t)
        ),
    }
    let (rms, _) = crate::common::rms_max(&errs);
    let pct = 100.0 * within as f64 / moving.max(1) as f64;
    let after_driving_s = match (flagged, first_moving) {
        (Some(f), Some(m)) => f.t - m,
        _ => f64::NAN,
    };
    eprintln!(
        "unswung, served while driving: {moving} moving lines, RMS {rms:.2}°, {pct:.1} % within 2σ; flagged {:.1} s \
         after the driving began ({:?}); qualities {:?}",
        after_driving_s,
        flagged.map(|f| f.health.clone()),
        lines.iter().map(|l| l.quality.as_str()).collect::<std::collections::BTreeSet<_>>()
    );
    assert!(moving > 500, "{moving} moving lines");
    assert!(pct >= 90.0, "{pct:.1} % within 2σ");
    let flagged = flagged.expect("health flags the unswung installation");
    assert!(
        after_driving_s <= 30.0,
        "flagged {after_driving_s} s into the drive"
    );
    assert!(
        flagged.health.contains("compassd swing")
            || flagged.health.contains("--calibrate --vehicle"),
        "{}",
        flagged.health
    );
}

/// One served JSON line with its health.
struct UnswungLine {
    t: f64,
    heading_deg: Option<f64>,
    sigma_deg: Option<f64>,
    quality: String,
    installation: String,
    health: String,
}
