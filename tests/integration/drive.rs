//! Issue 19 item 6: the simulator drives. The drive scenario's GNSS link read by a real gpsd: its TPV carries
//! the speed, track, climb and time of the simulated vehicle (the truth, delayed by the scenario's latency).

use std::path::Path;
use std::time::Duration;

use compassd_model::heading::heading_difference_deg;
use compassd_sim::{run_gnss_link_from, Scenario, TravelSource};
use tokio::io::{AsyncBufReadExt, BufReader};
use tokio_util::sync::CancellationToken;

use crate::common::{connect_retry, free_port};

/// The gpsd binary: Debian's package puts it in /usr/sbin (`.ci/run` installs it when missing).
fn gpsd_binary() -> std::path::PathBuf {
    ["/usr/sbin/gpsd", "/usr/bin/gpsd", "/usr/local/sbin/gpsd"]
        .iter()
        .map(std::path::PathBuf::from)
        .find(|p| p.exists())
        .expect("gpsd is not installed: `apt-get install gpsd` (.ci/run does it)")
}

/// Unix seconds of an ISO 8601 UTC time as gpsd writes it (`2026-12-19T00:35:03.370Z`).
fn unix_s(iso: &str) -> Option<f64> {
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
    let mut gpsd = std::process::Command::new(gpsd_binary())
        .args(["-N", "-n", "-b", "-S", &gpsd_port.to_string(), "-P"])
        .arg(&pid_file)
        .arg(std::fs::canonicalize(&link).unwrap())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("gpsd starts");
    let tpvs = async {
        let stream = connect_retry(gpsd_port).await;
        let (rd, mut wr) = stream.into_split();
        tokio::io::AsyncWriteExt::write_all(&mut wr, compassd::gpsd::WATCH_REQUEST)
            .await
            .unwrap();
        let mut lines = BufReader::new(rd).lines();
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
