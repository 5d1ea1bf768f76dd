//! The heading service over the simulator: NMEA sentences that an independent checker accepts, headings that
//! match the truth, and a service that survives an unplug and resumes without a restart.

use std::path::Path;
use std::time::Duration;

use compassd::live::calibrate_live;
use compassd::service;
use compassd_config::Config;
use compassd_host::transport::TransportSpec;
use compassd_model::heading::heading_difference_deg;
use tokio::io::{AsyncBufReadExt, BufReader};
use tokio::net::TcpStream;
use tokio_util::sync::CancellationToken;

use crate::common::{connect, connect_retry, free_port, start_sim, Sim};

/// An NMEA 0183 sentence check written from the standard, independent of compassd: `$`, body, `*hh`, CRLF,
/// at most 82 characters, checksum = XOR of the body.
fn check_nmea(line: &str) -> Result<Vec<String>, String> {
    if line.len() > 82 {
        return Err(format!("longer than 82 characters: {line:?}"));
    }
    let line = line
        .strip_suffix("\r\n")
        .ok_or_else(|| format!("no CRLF: {line:?}"))?;
    let body = line
        .strip_prefix('$')
        .ok_or_else(|| format!("no $: {line:?}"))?;
    let (body, hex) = body
        .rsplit_once('*')
        .ok_or_else(|| format!("no checksum: {line:?}"))?;
    let want = u8::from_str_radix(hex, 16).map_err(|_| format!("bad checksum digits: {line:?}"))?;
    let got = body.bytes().fold(0u8, |a, b| a ^ b);
    if got != want || hex.len() != 2 || hex != hex.to_uppercase() {
        return Err(format!(
            "checksum {hex} but the body gives {got:02X}: {line:?}"
        ));
    }
    Ok(body.split(',').map(str::to_owned).collect())
}

fn point_link(link: &Path, target: &Path) {
    let tmp = link.with_extension("new");
    let _ = std::fs::remove_file(&tmp);
    std::os::unix::fs::symlink(target, &tmp).unwrap();
    std::fs::rename(&tmp, link).unwrap();
}

pub async fn calibrate_module(sim: &Sim, dir: &Path) {
    let (mut link, mut events) = connect(sim);
    let mut opts =
        crate::common::live_options(dir, sim.scenario.truth_module().environment.field_ut);
    opts.output_dir = dir.join("cal");
    let out = calibrate_live(&mut link, &mut events, &opts, &CancellationToken::new())
        .await
        .unwrap();
    assert!(out.write.is_some());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serves_valid_nmea_matching_the_truth_and_survives_an_unplug() {
    let dir = tempfile::tempdir().unwrap();
    let sim = start_sim(dir.path(), 31, 10.0).await;
    calibrate_module(&sim, dir.path()).await;

    let link = dir.path().join("compass0");
    point_link(&link, &sim.handle.device_path());
    let (nmea_port, json_port) = (free_port(), free_port());
    let mut config = Config::default();
    config.device.port = Some(link.clone());
    config.device.reconnect_initial_ms = 50;
    config.device.reconnect_max_ms = 200;
    config.output.nmea_tcp = Some(format!("127.0.0.1:{nmea_port}").parse().unwrap());
    config.output.json_tcp = Some(format!("127.0.0.1:{json_port}").parse().unwrap());
    config.location.declination_deg = Some(3.5);
    config.service.state_dir = dir.path().join("state");
    let control = dir.path().join("control.sock");
    config.service.control_socket = Some(control.clone());
    let shutdown = CancellationToken::new();
    let spec = TransportSpec::Serial {
        path: link.clone(),
        baud: 115_200,
    };
    let service = tokio::spawn(service::serve_heading(spec, config, None, shutdown.clone()));

    let mut nmea = BufReader::new(connect_retry(nmea_port).await).lines();
    let mut json = BufReader::new(connect_retry(json_port).await).lines();
    let mut hdg = 0;
    let mut hdt = 0;
    while hdg < 50 {
        let line = tokio::time::timeout(Duration::from_secs(30), nmea.next_line())
            .await
            .unwrap()
            .unwrap()
            .unwrap();
        let fields = check_nmea(&format!("{line}\r\n")).unwrap();
        match fields[0].as_str() {
            "HCHDG" => {
                let h: f64 = fields[1].parse().unwrap();
                assert!((0.0..360.0).contains(&h));
                assert_eq!(
                    (fields[4].as_str(), fields[5].as_str()),
                    ("3.5", "E"),
                    "{line}"
                );
                hdg += 1;
            }
            "HCHDT" => {
                assert_eq!(fields[2], "T");
                hdt += 1;
            }
            // On by default (issue 32): attitude and its status letters for gpsd.
            "PTNTHTM" => {
                for i in [2, 4, 6] {
                    assert!(
                        matches!(fields[i].as_str(), "N" | "M" | "L" | "C"),
                        "{line}"
                    );
                }
            }
            other => panic!("unexpected sentence {other}: {line}"),
        }
    }
    assert!(hdt > 0, "HDT must be sent when the declination is known");

    // JSON lines: module heading against the truth, by device time.
    let mut matched = Vec::new();
    let mut lines = Vec::new();
    while lines.len() < 400 {
        let line = tokio::time::timeout(Duration::from_secs(30), json.next_line())
            .await
            .unwrap()
            .unwrap()
            .unwrap();
        lines.push(line);
    }
    // Let the truth log catch up with the last line, then score.
    tokio::time::sleep(Duration::from_millis(300)).await;
    let truth = crate::common::read_truth_by_time(&sim.truth);
    for line in &lines {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        if let (Some(t), Some(h)) = (v["t"].as_f64(), v["heading_deg"].as_f64()) {
            if let Some(row) = crate::common::nearest(&truth, t) {
                if row.still && row.pitch_deg.abs() <= 60.0 {
                    matched.push(heading_difference_deg(h, row.heading_deg));
                }
            }
        }
    }
    assert!(
        matched.len() > 50,
        "only {} JSON headings matched still truth rows",
        matched.len()
    );
    let (rms, max) = crate::common::rms_max(&matched);
    assert!(
        rms < 0.6 && max < 2.5,
        "served heading error RMS {rms:.3}°, max {max:.3}°"
    );
    println!(
        "served heading vs truth: RMS {rms:.3}°, max {max:.3}° over {} lines",
        matched.len()
    );
    // What `compassd status` is told meanwhile: the module's calibration, applied by the module, and one
    // client on each output.
    let mut stream = tokio::net::UnixStream::connect(&control).await.unwrap();
    let mut text = String::new();
    tokio::io::AsyncReadExt::read_to_string(&mut stream, &mut text)
        .await
        .unwrap();
    let doc: serde_json::Value = serde_json::from_str(&text).unwrap();
    let served_id =
        serde_json::from_str::<serde_json::Value>(&lines[0]).unwrap()["calibration_id"].clone();
    assert_eq!(doc["calibration"]["id"], served_id, "{doc:#}");
    assert_eq!(doc["calibration"]["applied_by"], "module", "{doc:#}");
    assert_eq!(doc["service"]["serving"], true, "{doc:#}");
    assert!(
        doc["service"]["status"]
            .as_str()
            .unwrap()
            .starts_with("serving heading (calibration "),
        "{doc:#}"
    );
    assert_eq!(doc["outputs"]["nmea_tcp"]["clients"], 1, "{doc:#}");
    assert_eq!(doc["outputs"]["json_tcp"]["clients"], 1, "{doc:#}");
    assert!(
        doc["latency_us"]["samples"].as_u64().unwrap() > 0,
        "{doc:#}"
    );

    // Unplug: the simulator goes away; a new one (same flash: the same calibrated module) appears and the
    // symlink is pointed at it, as udev would. The same TCP client must get sentences again.
    sim.shutdown.cancel();
    let _ = sim.handle.join().await;
    let sim2 = crate::common::start_sim(dir.path(), 31, 10.0).await;
    point_link(&link, &sim2.handle.device_path());
    let mut resumed = 0;
    while resumed < 20 {
        let line = tokio::time::timeout(Duration::from_secs(30), nmea.next_line())
            .await
            .expect("the service did not resume serving within 30 s of the replug")
            .unwrap()
            .unwrap();
        check_nmea(&format!("{line}\r\n")).unwrap();
        resumed += 1;
    }
    shutdown.cancel();
    service.await.unwrap().unwrap();
    sim2.shutdown.cancel();
    let _ = sim2.handle.join().await;
}

/// Issue 10: with a location (and no declination given), the service takes the declination from the World
/// Magnetic Model, sends HDT and HDG's variation, and a real gpsd (Debian's, started here on loopback)
/// reports `ATT.heading` from compassd's NMEA.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn gpsd_reports_the_heading_with_the_declination_from_the_location() {
    let dir = tempfile::tempdir().unwrap();
    let sim = start_sim(dir.path(), 32, 10.0).await;
    calibrate_module(&sim, dir.path()).await;
    let (nmea_port, gpsd_port) = (free_port(), free_port());
    let mut config = Config::default();
    config.device.port = Some(sim.handle.device_path().to_path_buf());
    config.output.nmea_tcp = Some(format!("127.0.0.1:{nmea_port}").parse().unwrap());
    config.location.latitude_deg = Some(52.37);
    config.location.longitude_deg = Some(4.90);
    config.service.state_dir = dir.path().join("state");
    let (wmm_declination, _, _) = compassd_core::calsetup::location_field(
        &compassd_config::LocationSettings::new(&config.location),
        compassd_core::calsetup::today(),
    );
    let wmm_declination = wmm_declination.unwrap();
    let shutdown = CancellationToken::new();
    let spec = TransportSpec::Serial {
        path: sim.handle.device_path().to_path_buf(),
        baud: 115_200,
    };
    let service = tokio::spawn(service::serve_heading(spec, config, None, shutdown.clone()));

    // Our own view of the stream: HDT values and HDG's variation.
    let mut nmea = BufReader::new(connect_retry(nmea_port).await).lines();
    let mut hdt: Vec<f64> = Vec::new();
    while hdt.len() < 20 {
        let line = tokio::time::timeout(Duration::from_secs(30), nmea.next_line())
            .await
            .unwrap()
            .unwrap()
            .unwrap();
        let f = check_nmea(&format!("{line}\r\n")).unwrap();
        match f[0].as_str() {
            "HCHDG" => {
                let v: f64 = f[4].parse().expect("HDG carries the variation");
                let signed = if f[5] == "W" { -v } else { v };
                assert!(
                    (signed - wmm_declination).abs() < 0.06,
                    "{line} vs WMM {wmm_declination}"
                );
            }
            "HCHDT" => hdt.push(f[1].parse().unwrap()),
            _ => {}
        }
    }

    // gpsd reads compassd's NMEA as a read-only TCP source.
    let pid_file = dir.path().join("gpsd.pid");
    let mut gpsd =
        crate::common::start_gpsd(gpsd_port, &pid_file, format!("tcp://127.0.0.1:{nmea_port}"));
    let result = async {
        let (mut lines, _watch) = crate::common::gpsd_watch(gpsd_port).await;
        let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
        loop {
            // Keep our own HDT list fresh while waiting for gpsd.
            while let Ok(Ok(Some(line))) =
                tokio::time::timeout(Duration::from_millis(1), nmea.next_line()).await
            {
                if let Ok(f) = check_nmea(&format!("{line}\r\n")) {
                    if f[0] == "HCHDT" {
                        hdt.push(f[1].parse().unwrap());
                    }
                }
            }
            let line = tokio::time::timeout_at(deadline, lines.next_line())
                .await
                .expect("gpsd reported no ATT with a heading within 30 s")
                .unwrap()
                .expect("gpsd closed the connection");
            let v: serde_json::Value = serde_json::from_str(&line).unwrap_or_default();
            if v["class"] == "ATT" {
                if let Some(h) = v["heading"].as_f64() {
                    return h;
                }
            }
        }
    }
    .await;
    // gpsd may report a sentence that our own reader has not read yet (both read the same stream, each at its
    // own pace): keep reading compassd's HDT for 2 s after gpsd's ATT before comparing.
    let drain_until = tokio::time::Instant::now() + Duration::from_secs(2);
    while let Ok(Ok(Some(line))) = tokio::time::timeout_at(drain_until, nmea.next_line()).await {
        if let Ok(f) = check_nmea(&format!("{line}\r\n")) {
            if f[0] == "HCHDT" {
                hdt.push(f[1].parse().unwrap());
            }
        }
    }
    // Stop gpsd by its pid before judging, so a failure leaves nothing running.
    let _ = gpsd.kill();
    let _ = gpsd.wait();
    let nearest = hdt
        .iter()
        .map(|h| heading_difference_deg(*h, result).abs())
        .fold(f64::INFINITY, f64::min);
    assert!(
        nearest < 0.06,
        "gpsd's ATT.heading {result}° is none of compassd's HDT values"
    );
    shutdown.cancel();
    service.await.unwrap().unwrap();
    sim.shutdown.cancel();
    let _ = sim.handle.join().await;
}

/// Reads NMEA until HDG's variation is within 0.06° of `want` (the service takes a few seconds to get a fix).
async fn wait_for_variation(nmea: &mut tokio::io::Lines<BufReader<TcpStream>>, want: f64) {
    loop {
        let line = nmea.next_line().await.unwrap().unwrap();
        let f = check_nmea(&format!("{line}\r\n")).unwrap();
        if f[0] == "HCHDG" && !f[4].is_empty() {
            let v: f64 = f[4].parse().unwrap();
            let signed = if f[5] == "W" { -v } else { v };
            if (signed - want).abs() < 0.06 {
                return;
            }
        }
    }
}

/// A GNSS receiver on loopback for gpsd: RMC and GGA at 4 Hz at the position in `at` (degrees).
async fn fake_gnss(at: std::sync::Arc<std::sync::Mutex<(f64, f64)>>) -> u16 {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let port = listener.local_addr().unwrap().port();
    tokio::spawn(async move {
        while let Ok((mut sock, _)) = listener.accept().await {
            let at = at.clone();
            tokio::spawn(async move {
                let nmea = |body: String| {
                    let ck = body.bytes().fold(0u8, |a, b| a ^ b);
                    format!("${body}*{ck:02X}\r\n")
                };
                let dm = |v: f64, pos: char, neg: char, width: usize| {
                    let a = v.abs();
                    let d = a.trunc();
                    let m = (a - d) * 60.0;
                    (
                        format!("{:0width$}{:07.4}", d as u32, m, width = width),
                        if v >= 0.0 { pos } else { neg },
                    )
                };
                for k in 0u32.. {
                    let (lat, lon) = *at.lock().unwrap();
                    let (la, ns) = dm(lat, 'N', 'S', 2);
                    let (lo, ew) = dm(lon, 'E', 'W', 3);
                    let t = format!("12{:02}{:02}.00", (k / 240) % 60, (k / 4) % 60);
                    let text = nmea(format!(
                        "GPRMC,{t},A,{la},{ns},{lo},{ew},0.0,0.0,150626,,,A"
                    )) + &nmea(format!(
                        "GPGGA,{t},{la},{ns},{lo},{ew},1,08,0.9,10.0,M,20.0,M,,"
                    ));
                    if tokio::io::AsyncWriteExt::write_all(&mut sock, text.as_bytes())
                        .await
                        .is_err()
                    {
                        return;
                    }
                    tokio::time::sleep(Duration::from_millis(250)).await;
                }
            });
        }
    });
    port
}

/// Issue 10: `location.source = "gpsd"`: the service follows the vehicle's position from a real gpsd (fed by a
/// GNSS receiver on loopback) and HDG's variation is the World Magnetic Model's declination there, also after
/// the vehicle has moved. Issue 32 item 5: until gpsd's first fix the service does not warn "no true heading"
/// (it waits for the fix, up to 30 s): the control socket never shows the warning.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_declination_follows_the_position_from_gpsd() {
    let dir = tempfile::tempdir().unwrap();
    let sim = start_sim(dir.path(), 33, 10.0).await;
    calibrate_module(&sim, dir.path()).await;
    // Oslo, then Boston: declinations of about +4° and -14°.
    let (oslo, boston) = ((59.91, 10.75), (42.36, -71.06));
    let at = std::sync::Arc::new(std::sync::Mutex::new(oslo));
    let gnss_port = fake_gnss(at.clone()).await;
    let (nmea_port, gpsd_port) = (free_port(), free_port());
    let mut gpsd = crate::common::start_gpsd(
        gpsd_port,
        &dir.path().join("gpsd.pid"),
        format!("tcp://127.0.0.1:{gnss_port}"),
    );
    let mut config = Config::default();
    config.device.port = Some(sim.handle.device_path().to_path_buf());
    config.output.nmea_tcp = Some(format!("127.0.0.1:{nmea_port}").parse().unwrap());
    config.location.source = compassd_config::LocationSource::Gpsd;
    config.location.gpsd = format!("127.0.0.1:{gpsd_port}").parse().unwrap();
    config.service.state_dir = dir.path().join("state");
    let control = dir.path().join("control.sock");
    config.service.control_socket = Some(control.clone());
    let shutdown = CancellationToken::new();
    let spec = TransportSpec::Serial {
        path: sim.handle.device_path().to_path_buf(),
        baud: 115_200,
    };
    let service = tokio::spawn(service::serve_heading(spec, config, None, shutdown.clone()));
    // Every 50 ms until the end: the warnings the control socket showed, and whether a heading was served.
    let warned = std::sync::Arc::new(std::sync::Mutex::new((Vec::<String>::new(), 0usize)));
    let watcher = {
        let (warned, control) = (warned.clone(), control.clone());
        tokio::spawn(async move {
            loop {
                if let Ok(mut s) = tokio::net::UnixStream::connect(&control).await {
                    let mut text = String::new();
                    let _ = tokio::io::AsyncReadExt::read_to_string(&mut s, &mut text).await;
                    let doc: serde_json::Value = serde_json::from_str(&text).unwrap_or_default();
                    let mut w = warned.lock().unwrap();
                    if let Some(t) = doc["true_heading_warning"].as_str() {
                        w.0.push(t.to_owned());
                    }
                    w.1 += usize::from(doc["heading"].is_object());
                }
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        })
    };
    let wmm = |(lat, lon): (f64, f64)| {
        compassd_model::geo::local_field(lat, lon, 0.0, compassd_core::calsetup::today())
            .unwrap()
            .declination_deg
    };
    let mut nmea = BufReader::new(connect_retry(nmea_port).await).lines();
    let result = async {
        wait_for_variation(&mut nmea, wmm(oslo)).await;
        *at.lock().unwrap() = boston;
        wait_for_variation(&mut nmea, wmm(boston)).await;
    };
    let outcome = tokio::time::timeout(Duration::from_secs(90), result).await;
    let _ = gpsd.kill();
    let _ = gpsd.wait();
    outcome.expect("the declination did not follow the position");
    watcher.abort();
    let (warnings, served) = warned.lock().unwrap().clone();
    assert!(
        served > 0,
        "the control socket never showed a heading served"
    );
    assert!(
        warnings.is_empty(),
        "warned before gpsd's first fix: {:?}",
        warnings.first()
    );
    shutdown.cancel();
    service.await.unwrap().unwrap();
    sim.shutdown.cancel();
    let _ = sim.handle.join().await;
}

/// The lines of a child's stderr, collected by a thread as they come.
fn collect_log(stderr: std::process::ChildStderr) -> std::sync::Arc<std::sync::Mutex<Vec<String>>> {
    use std::io::BufRead as _;
    let lines = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let sink = lines.clone();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stderr).lines() {
            let Ok(line) = line else { return };
            sink.lock().unwrap().push(line);
        }
    });
    lines
}

/// Waits until a log line contains `what` (at most 30 s); returns it.
async fn log_line(log: &std::sync::Mutex<Vec<String>>, what: &str, from: usize) -> String {
    let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
    loop {
        if let Some(l) = log
            .lock()
            .unwrap()
            .iter()
            .skip(from)
            .find(|l| l.contains(what))
        {
            return l.clone();
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "no log line with `{what}`:\n{}",
            log.lock().unwrap().join("\n")
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// gpsd's ATT reports with a heading within `limit` on its watch stream.
async fn count_att(
    lines: &mut tokio::io::Lines<BufReader<tokio::net::tcp::OwnedReadHalf>>,
    want: usize,
    limit: Duration,
) -> usize {
    let deadline = tokio::time::Instant::now() + limit;
    let mut n = 0;
    while n < want {
        let Ok(line) = tokio::time::timeout_at(deadline, lines.next_line()).await else {
            break;
        };
        let line = line.unwrap().expect("gpsd closed its client connection");
        let v: serde_json::Value = serde_json::from_str(&line).unwrap_or_default();
        if v["class"] == "ATT" && v["heading"].is_f64() {
            n += 1;
        }
    }
    n
}

/// The control socket's `service.uptime_s`.
fn uptime_s(socket: &Path) -> u64 {
    use std::io::Read as _;
    let mut text = String::new();
    std::os::unix::net::UnixStream::connect(socket)
        .unwrap()
        .read_to_string(&mut text)
        .unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v["service"]["uptime_s"].as_u64().unwrap()
}

/// Issue 21 items 1 and 2: `compassd run --port … --nmea-tcp P --lat --lon`, then SIGHUP (systemctl reload).
/// The command line keeps its precedence over the file (which names another port and no position), nothing
/// whose settings did not change is restarted: a real gpsd reading compassd's NMEA as a TCP client (it does
/// not reconnect) keeps getting ATT, HDT goes on (the position is kept), the module link stays; the log says
/// which key changed; the uptime goes on.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sighup_keeps_the_command_line_the_clients_and_the_link() {
    use crate::process::{signal, wait_exit};
    let dir = tempfile::tempdir().unwrap();
    let sim = start_sim(dir.path(), 34, 10.0).await;
    calibrate_module(&sim, dir.path()).await;
    let (nmea_port, gpsd_port) = (free_port(), free_port());
    let control = dir.path().join("control.sock");
    let config = dir.path().join("compassd.toml");
    let text_with = |repeat_s: u32, vehicle: &str| {
        format!(
            "[device]\nport = \"/dev/compassd-test-not-this-one\"\n\n[output]\nnmea_tcp = \"127.0.0.1:0\"\n\n\
             [service]\nstate_dir = {:?}\ncontrol_socket = {:?}\nlog_repeat_s = {repeat_s}\n\n\
             [installation]\nvehicle = \"{vehicle}\"\n",
            dir.path().join("state").display().to_string(),
            control.display().to_string()
        )
    };
    let text = |repeat_s: u32| text_with(repeat_s, "land");
    std::fs::write(&config, text(60)).unwrap();
    let mut child = crate::common::compassd_run(&config, "info")
        .arg("--port")
        .arg(sim.handle.device_path())
        .args([
            "--nmea-tcp",
            &format!("127.0.0.1:{nmea_port}"),
            "--lat",
            "52.37",
            "--lon",
            "4.9",
        ])
        .env_remove("JOURNAL_STREAM")
        .env_remove("NOTIFY_SOCKET")
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let log = collect_log(child.stderr.take().unwrap());
    log_line(&log, "streaming", 0).await;
    let mut gpsd = crate::common::start_gpsd(
        gpsd_port,
        &dir.path().join("gpsd.pid"),
        format!("tcp://127.0.0.1:{nmea_port}"),
    );
    let result = async {
        let (mut att, _watch) = crate::common::gpsd_watch(gpsd_port).await;
        let before = count_att(&mut att, 10, Duration::from_secs(30)).await;
        let up_before = uptime_s(&control);
        // A key that restarts nothing changes; then a reload that changes nothing.
        std::fs::write(&config, text(30)).unwrap();
        let mark = log.lock().unwrap().len();
        signal(&child, "HUP");
        let reloaded = log_line(&log, "configuration reloaded", mark).await;
        let after = count_att(&mut att, 10, Duration::from_secs(30)).await;
        let mark2 = log.lock().unwrap().len();
        signal(&child, "HUP");
        let unchanged = log_line(&log, "unchanged", mark2).await;
        let after2 = count_att(&mut att, 10, Duration::from_secs(30)).await;
        // HDT (true heading: the position from the command line) still on the command line's port.
        let mut nmea = BufReader::new(connect_retry(nmea_port).await).lines();
        let mut hdt = 0;
        while hdt < 3 {
            let line = tokio::time::timeout(Duration::from_secs(30), nmea.next_line())
                .await
                .expect("no HDT after the reload")
                .unwrap()
                .unwrap();
            hdt += usize::from(line.starts_with("$HCHDT"));
        }
        let up_after = uptime_s(&control);
        // What the module link reads when the module answers (here: `installation.vehicle`) restarts it.
        let mark3 = log.lock().unwrap().len();
        std::fs::write(&config, text_with(30, "boat")).unwrap();
        signal(&child, "HUP");
        let relinked = log_line(&log, "configuration reloaded", mark3).await;
        let streaming_again = log_line(&log, "streaming", mark3).await;
        (
            (before, after, after2),
            (reloaded, unchanged, relinked, streaming_again),
            (up_before, up_after),
            mark3,
        )
    }
    .await;
    let _ = gpsd.kill();
    let _ = gpsd.wait();
    signal(&child, "TERM");
    assert!(wait_exit(&mut child, Duration::from_secs(10), "SIGTERM").success());
    let (
        (before, after, after2),
        (reloaded, unchanged, relinked, streaming_again),
        (up_before, up_after),
        mark3,
    ) = result;
    // The first two reloads' log (the third restarts the link on purpose).
    let text = log.lock().unwrap()[..mark3].join("\n");
    eprintln!("ATT before {before}, after a reload {after}, after an unchanged reload {after2}\n{reloaded}\n{unchanged}");
    assert_eq!((before, after, after2), (10, 10, 10), "{text}");
    assert!(
        reloaded.contains("service.log_repeat_s") && reloaded.contains("restarted=nothing"),
        "{reloaded}"
    );
    assert!(
        up_after >= up_before,
        "uptime went back from {up_before} s to {up_after} s"
    );
    // One connection to the module, one set of listeners, the whole time.
    assert_eq!(text.matches("streaming").count(), 1, "{text}");
    assert_eq!(
        text.matches("listening").count() - text.matches("control socket listening").count(),
        1,
        "{text}"
    );
    assert!(!text.contains("compassd-test-not-this-one"), "{text}");
    assert!(
        relinked.contains("installation.vehicle") && relinked.contains("restarted=module link"),
        "{relinked}"
    );
    assert!(streaming_again.contains("streaming"), "{streaming_again}");
    sim.shutdown.cancel();
    let _ = sim.handle.join().await;
}

/// Issue 21 item 5: a port that is not the module (a pty sending random bytes). The log says once, from what
/// the decoder saw, that bytes arrive but no frame decodes (wrong baud rate or not a compassd module), not
/// "connected" / "lost the module" at every attempt; the attempts back off exponentially; the status says it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_port_sending_noise_is_diagnosed_once_with_back_off() {
    use crate::process::{signal, wait_exit};
    use tokio::io::AsyncWriteExt as _;
    let dir = tempfile::tempdir().unwrap();
    let mut pair = compassd_sim::open_pty_pair().unwrap();
    let noise = tokio::spawn(async move {
        let mut x = 0x9e37_79b9_7f4a_7c15_u64;
        loop {
            let chunk: Vec<u8> = (0..64)
                .map(|_| {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    x as u8
                })
                .collect();
            if pair.device.write_all(&chunk).await.is_err() {
                return;
            }
            // About 5 kB/s, a 57600-baud device's worth.
            tokio::time::sleep(Duration::from_millis(12)).await;
        }
    });
    let control = dir.path().join("control.sock");
    let config = dir.path().join("compassd.toml");
    std::fs::write(
        &config,
        format!(
            "[device]\nreconnect_initial_ms = 50\nreconnect_max_ms = 1600\nrequest_timeout_ms = 100\n\n\
             [output]\nnmea_tcp = \"127.0.0.1:0\"\n\n[service]\nstate_dir = {:?}\ncontrol_socket = {:?}\n",
            dir.path().join("state").display().to_string(),
            control.display().to_string()
        ),
    )
    .unwrap();
    let mut child = crate::common::compassd_run(&config, "info")
        .arg("--port")
        .arg(&pair.host_path)
        .env_remove("JOURNAL_STREAM")
        .env_remove("NOTIFY_SOCKET")
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let log = collect_log(child.stderr.take().unwrap());
    let first = log_line(&log, "no module answers", 0).await;
    // 6 s more: at 50 ms doubling to 1.6 s, about 6 more attempts, none of them logged.
    tokio::time::sleep(Duration::from_secs(6)).await;
    let doc: serde_json::Value = {
        use std::io::Read as _;
        let mut text = String::new();
        std::os::unix::net::UnixStream::connect(&control)
            .unwrap()
            .read_to_string(&mut text)
            .unwrap();
        serde_json::from_str(&text).unwrap()
    };
    signal(&child, "TERM");
    assert!(wait_exit(&mut child, Duration::from_secs(10), "SIGTERM").success());
    noise.abort();
    let text = log.lock().unwrap().join("\n");
    eprintln!("{text}");
    assert!(
        first.contains("bytes arrive but no valid frame in")
            && first.contains("wrong baud rate or not a compassd module"),
        "{first}"
    );
    let device_lines = log
        .lock()
        .unwrap()
        .iter()
        .filter(|l| l.contains("WARN") || l.contains("connected") || l.contains("lost"))
        .count();
    assert_eq!(device_lines, 1, "one line, not one per attempt:\n{text}");
    let link_error = doc["link_error"].as_str().unwrap_or_default();
    assert!(link_error.contains("no valid frame in"), "{doc:#}");
    assert_eq!(doc["link"], "waiting", "{doc:#}");
}

/// Issue 21 item 4, issue 32 item 3: by default (`output.nmea_ptnthtm` is on) compassd's NMEA carries
/// `$PTNTHTM` after HDG and HDT, and a real gpsd (3.22, its NMEA driver's processTNTHTM) reports ATT with
/// pitch and roll besides the heading, as the JSON output gives them, and the status letters: here the plain
/// tilt compensation, `N` (normal) for the tilt.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn gpsd_gets_pitch_and_roll_from_ptnthtm() {
    let dir = tempfile::tempdir().unwrap();
    let sim = start_sim(dir.path(), 35, 10.0).await;
    calibrate_module(&sim, dir.path()).await;
    let (nmea_port, json_port, gpsd_port) = (free_port(), free_port(), free_port());
    let mut config = Config::default();
    config.device.port = Some(sim.handle.device_path().to_path_buf());
    config.output.nmea_tcp = Some(format!("127.0.0.1:{nmea_port}").parse().unwrap());
    config.output.json_tcp = Some(format!("127.0.0.1:{json_port}").parse().unwrap());
    config.location.declination_deg = Some(2.0);
    config.service.state_dir = dir.path().join("state");
    let shutdown = CancellationToken::new();
    let spec = TransportSpec::Serial {
        path: sim.handle.device_path().to_path_buf(),
        baud: 115_200,
    };
    let service = tokio::spawn(service::serve_heading(spec, config, None, shutdown.clone()));
    let mut json = BufReader::new(connect_retry(json_port).await).lines();
    let mut gpsd = crate::common::start_gpsd(
        gpsd_port,
        &dir.path().join("gpsd.pid"),
        format!("tcp://127.0.0.1:{nmea_port}"),
    );
    let att = async {
        let (mut lines, _watch) = crate::common::gpsd_watch(gpsd_port).await;
        let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
        loop {
            let line = tokio::time::timeout_at(deadline, lines.next_line())
                .await
                .expect("gpsd reported no ATT with pitch and roll within 30 s")
                .unwrap()
                .expect("gpsd closed the connection");
            let v: serde_json::Value = serde_json::from_str(&line).unwrap_or_default();
            if v["class"] == "ATT" && v["pitch"].is_f64() && v["roll"].is_f64() {
                return v;
            }
        }
    }
    .await;
    let _ = gpsd.kill();
    let _ = gpsd.wait();
    // compassd's own pitch and roll over the same seconds, from its JSON lines.
    let mut ranges = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    for _ in 0..200 {
        let line = tokio::time::timeout(Duration::from_secs(30), json.next_line())
            .await
            .unwrap()
            .unwrap()
            .unwrap();
        let v: serde_json::Value = serde_json::from_str(&line).unwrap();
        if let (Some(p), Some(r)) = (v["pitch_deg"].as_f64(), v["roll_deg"].as_f64()) {
            ranges = (
                ranges.0.min(p),
                ranges.1.max(p),
                ranges.2.min(r),
                ranges.3.max(r),
            );
        }
    }
    shutdown.cancel();
    service.await.unwrap().unwrap();
    sim.shutdown.cancel();
    let _ = sim.handle.join().await;
    eprintln!(
        "gpsd ATT: {att}; compassd pitch {:.1}..{:.1}°, roll {:.1}..{:.1}°",
        ranges.0, ranges.1, ranges.2, ranges.3
    );
    let (p, r) = (
        att["pitch"].as_f64().unwrap(),
        att["roll"].as_f64().unwrap(),
    );
    assert!(att["heading"].is_f64(), "{att}");
    // The tilt's letters: the plain tilt compensation, N. The heading's: N, or C when the module flags a field
    // anomaly or health doubts the calibration (a hand-held module turned through every attitude).
    for status in ["pitch_st", "roll_st"] {
        assert_eq!(att[status], "N", "{status}: {att}");
    }
    assert!(
        att["mag_st"] == "N" || att["mag_st"] == "C",
        "mag_st: {att}"
    );
    assert!(
        (-90.0..=90.0).contains(&p) && (-180.0..=180.0).contains(&r),
        "{att}"
    );
    assert!(
        p != 0.0 || r != 0.0,
        "pitch and roll both exactly 0: not read from the sentence? {att}"
    );
}

/// Issue 32 item 1: a real gpsd reads compassd's NMEA as a TCP source (it does not reconnect by itself) while
/// each `[output]` key is changed in turn by SIGHUP: the NMEA listener, whose address stays, keeps gpsd's
/// connection (one client accepted the whole time, none disconnected), gpsd's ATT goes on with no gap over
/// 1 s, the module link is never restarted, and each reload's log names the key and what was restarted.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_reload_changing_each_output_key_keeps_gpsd_and_its_att() {
    use crate::process::{signal, wait_exit};
    let dir = tempfile::tempdir().unwrap();
    let sim = start_sim(dir.path(), 36, 10.0).await;
    calibrate_module(&sim, dir.path()).await;
    let (nmea_port, json_port, udp_port, gpsd_port) =
        (free_port(), free_port(), free_port(), free_port());
    let control = dir.path().join("control.sock");
    let config = dir.path().join("compassd.toml");
    let base = format!(
        "[device]\nport = {:?}\n\n[location]\nlatitude_deg = 52.37\nlongitude_deg = 4.9\n\n\
         [service]\nstate_dir = {:?}\ncontrol_socket = {:?}\n\n[output]\nnmea_tcp = \"127.0.0.1:{nmea_port}\"\n",
        sim.handle.device_path().display().to_string(),
        dir.path().join("state").display().to_string(),
        control.display().to_string()
    );
    // Each step changes one key more (the keys before it stay as changed).
    let defaults = Config::default().output;
    let steps: Vec<(&str, String)> = vec![
        ("output.nmea_rate_hz", "nmea_rate_hz = 5.0".into()),
        ("output.talker", "talker = \"II\"".into()),
        (
            "output.nmea_ptnthtm",
            format!("nmea_ptnthtm = {}", !defaults.nmea_ptnthtm),
        ),
        (
            "output.json_tcp",
            format!("json_tcp = \"127.0.0.1:{json_port}\""),
        ),
        ("output.json_rate_hz", "json_rate_hz = 5.0".into()),
        (
            "output.json_unix",
            format!(
                "json_unix = {:?}",
                dir.path().join("json.sock").display().to_string()
            ),
        ),
        (
            "output.nmea_udp",
            format!("nmea_udp = \"127.0.0.1:{udp_port}\""),
        ),
        ("output.max_clients", "max_clients = 8".into()),
        (
            "output.client_buffer_bytes",
            "client_buffer_bytes = 32768".into(),
        ),
        (
            "output.attitude_estimator",
            format!("attitude_estimator = {}", !defaults.attitude_estimator),
        ),
    ];
    std::fs::write(&config, &base).unwrap();
    let mut child = crate::common::compassd_run(&config, "info")
        .env_remove("JOURNAL_STREAM")
        .env_remove("NOTIFY_SOCKET")
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let log = collect_log(child.stderr.take().unwrap());
    log_line(&log, "streaming", 0).await;
    let mut gpsd = crate::common::start_gpsd(
        gpsd_port,
        &dir.path().join("gpsd.pid"),
        format!("tcp://127.0.0.1:{nmea_port}"),
    );
    let result = async {
        let (mut att, _watch) = crate::common::gpsd_watch(gpsd_port).await;
        assert_eq!(count_att(&mut att, 10, Duration::from_secs(30)).await, 10);
        // From here every ATT's arrival is kept, by a task of its own.
        let times = std::sync::Arc::new(std::sync::Mutex::new(vec![std::time::Instant::now()]));
        let sink = times.clone();
        let reader = tokio::spawn(async move {
            while let Ok(Some(line)) = att.next_line().await {
                let v: serde_json::Value = serde_json::from_str(&line).unwrap_or_default();
                if v["class"] == "ATT" && v["heading"].is_f64() {
                    sink.lock().unwrap().push(std::time::Instant::now());
                }
            }
        });
        let mut text = base.clone();
        let mut reloads = Vec::new();
        for (key, line) in &steps {
            text.push_str(line);
            text.push('\n');
            std::fs::write(&config, &text).unwrap();
            let mark = log.lock().unwrap().len();
            let seen = times.lock().unwrap().len();
            signal(&child, "HUP");
            let reloaded = log_line(&log, "configuration reloaded", mark).await;
            // Twenty ATT after the reload, at most 30 s.
            let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
            while times.lock().unwrap().len() < seen + 20 && tokio::time::Instant::now() < deadline
            {
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            reloads.push((*key, reloaded));
        }
        let doc = {
            use std::io::Read as _;
            let mut t = String::new();
            std::os::unix::net::UnixStream::connect(&control)
                .unwrap()
                .read_to_string(&mut t)
                .unwrap();
            serde_json::from_str::<serde_json::Value>(&t).unwrap()
        };
        reader.abort();
        let times = times.lock().unwrap().clone();
        // The log up to here: gpsd's connection closes when it is stopped below.
        let end = log.lock().unwrap().len();
        (reloads, times, doc, end)
    }
    .await;
    let _ = gpsd.kill();
    let _ = gpsd.wait();
    signal(&child, "TERM");
    assert!(wait_exit(&mut child, Duration::from_secs(10), "SIGTERM").success());
    let (reloads, times, doc, end) = result;
    let text = log.lock().unwrap()[..end].join("\n");
    let gaps: Vec<f64> = times
        .windows(2)
        .map(|w| (w[1] - w[0]).as_secs_f64())
        .collect();
    let largest = gaps.iter().copied().fold(0.0, f64::max);
    eprintln!(
        "{} ATT over {} reloads, largest gap {largest:.3} s; control: {}",
        times.len(),
        reloads.len(),
        doc["outputs"]
    );
    for (key, line) in &reloads {
        eprintln!("{line}");
        assert!(line.contains(key), "{key}: {line}");
        assert!(!line.contains("module link"), "{key}: {line}");
    }
    assert!(
        largest <= 1.0,
        "gpsd's ATT stopped for {largest:.3} s during the reloads\n{text}"
    );
    assert!(times.len() > 20 * steps.len(), "{} ATT", times.len());
    // gpsd's one connection, kept the whole time.
    assert_eq!(doc["outputs"]["nmea_tcp"]["clients"], 1, "{doc:#}");
    assert_eq!(text.matches("streaming").count(), 1, "{text}");
    assert!(
        !text
            .lines()
            .any(|l| l.contains("nmea_tcp") && l.contains("client disconnected")),
        "{text}"
    );
    assert_eq!(
        text.lines()
            .filter(|l| l.contains("nmea_tcp") && l.contains("client connected"))
            .count(),
        1,
        "{text}"
    );
    sim.shutdown.cancel();
    let _ = sim.handle.join().await;
}

/// Issue 28 item 5: a SIGHUP that changes only `installation.antenna_m` reaches the running estimator (the
/// service on a vehicle: `location.source = "gpsd"`) without a reconnection: the log reads the new lever arm
/// back from the estimator, the reload restarts nothing of the module link, and the module is streamed once.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_reload_of_the_antenna_reaches_the_estimator_without_a_reconnection() {
    use crate::process::signal;
    let dir = tempfile::tempdir().unwrap();
    // No gpsd on that port: the estimator runs without fixes, which is all a lever arm needs to be held.
    let gpsd_port = free_port();
    let config = dir.path().join("compassd.toml");
    let text = |antenna: &str| {
        format!(
            "[location]\nfield_ut = 50\ndeclination_deg = 2\nsource = \"gpsd\"\ngpsd = \"127.0.0.1:{gpsd_port}\"\n\n\
             [output]\nnmea_tcp = \"127.0.0.1:0\"\n\n[service]\nstate_dir = {:?}\ncontrol_socket = \"\"\n\n\
             [installation]\n{antenna}\n",
            dir.path().join("state").display().to_string(),
        )
    };
    let (sim, child, log) = start_service_with(
        dir.path(),
        35,
        &config,
        &text("antenna_m = [0.0, 0.0, 0.0]"),
    )
    .await;
    std::fs::write(&config, text("antenna_m = [-1.2, 0.0, -1.0]")).unwrap();
    let mark = log.lock().unwrap().len();
    signal(&child, "HUP");
    let reloaded = log_line(&log, "configuration reloaded", mark).await;
    let held = log_line(&log, "the estimator's lever arm follows", mark).await;
    // Then declared at the module by its own key: held at zero, in place too.
    std::fs::write(
        &config,
        text("antenna_m = [0.0, 0.0, 0.0]\nantenna_at_module = true"),
    )
    .unwrap();
    let mark = log.lock().unwrap().len();
    signal(&child, "HUP");
    let reloaded_at_module = log_line(&log, "configuration reloaded", mark).await;
    let held_at_module = log_line(&log, "the estimator's lever arm follows", mark).await;
    let text = stop_service(sim, child, &log).await;
    assert!(
        reloaded.contains("installation.antenna_m") && reloaded.contains("antenna_m in place"),
        "{reloaded}"
    );
    assert!(!reloaded.contains("module link\""), "{reloaded}");
    assert!(!reloaded.contains("restarted=module link"), "{reloaded}");
    assert!(held.contains("-1.2, 0.0, -1.0"), "{held}");
    assert!(
        reloaded_at_module.contains("installation.antenna_at_module")
            && reloaded_at_module.contains("antenna_m in place"),
        "{reloaded_at_module}"
    );
    assert!(
        held_at_module.matches("[0.0, 0.0, 0.0]").count() == 2,
        "{held_at_module}"
    );
    assert_eq!(text.matches("streaming").count(), 1, "{text}");
}

/// A SIGHUP with `installation.mount = "Yaw91"` was logged "configuration reloaded … changed=installation.mount
/// restarted=module link" and run as no mount, while every other command refuses that file (78) (reviewer qa5,
/// 2026-12-25). The reload makes the same check: it logs the file, the key and what to give, and keeps the
/// running configuration (nothing restarted, the module link kept).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_reload_with_a_mount_that_is_no_mount_keeps_the_running_configuration() {
    use crate::process::signal;
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("compassd.toml");
    let text = |mount: &str| {
        format!(
            "[location]\nfield_ut = 50\ndeclination_deg = 2\n\n[output]\nnmea_tcp = \"127.0.0.1:0\"\n\n\
             [service]\nstate_dir = {:?}\ncontrol_socket = \"\"\n\n[installation]\nmount = \"{mount}\"\n",
            dir.path().join("state").display().to_string(),
        )
    };
    let (sim, child, log) = start_service_with(dir.path(), 36, &config, &text("Yaw90")).await;
    std::fs::write(&config, text("Yaw91")).unwrap();
    let mark = log.lock().unwrap().len();
    signal(&child, "HUP");
    let refused = log_line(&log, "keeping the running configuration", mark).await;
    let text = stop_service(sim, child, &log).await;
    assert!(
        refused.contains(&format!(
            "{}: installation.mount: `Yaw91` is not a mount",
            config.display()
        )) && refused.contains("give an ArduPilot AHRS_ORIENTATION name"),
        "{refused}"
    );
    assert!(!text.contains("configuration reloaded"), "{text}");
    assert_eq!(text.matches("streaming").count(), 1, "{text}");
}

/// The simulated module of `seed`, calibrated, under `compassd run --config <config>` (`text` written there,
/// logging at info off the journal and without systemd's notify socket) once it streams: the simulator, the
/// service and its log.
async fn start_service_with(
    dir: &Path,
    seed: u64,
    config: &Path,
    text: &str,
) -> (
    Sim,
    std::process::Child,
    std::sync::Arc<std::sync::Mutex<Vec<String>>>,
) {
    let sim = start_sim(dir, seed, 10.0).await;
    calibrate_module(&sim, dir).await;
    std::fs::write(config, text).unwrap();
    let mut child = crate::common::compassd_run(config, "info")
        .arg("--port")
        .arg(sim.handle.device_path())
        .env_remove("JOURNAL_STREAM")
        .env_remove("NOTIFY_SOCKET")
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let log = collect_log(child.stderr.take().unwrap());
    log_line(&log, "streaming", 0).await;
    (sim, child, log)
}

/// Stops the service of [`start_service_with`] (SIGTERM, a clean exit) 2 s after what the test did, so that a
/// reconnection it caused would be in the log ("streaming" again), then the simulator: the log's text.
async fn stop_service(
    sim: Sim,
    mut child: std::process::Child,
    log: &std::sync::Mutex<Vec<String>>,
) -> String {
    use crate::process::{signal, wait_exit};
    tokio::time::sleep(Duration::from_secs(2)).await;
    signal(&child, "TERM");
    assert!(wait_exit(&mut child, Duration::from_secs(10), "SIGTERM").success());
    sim.stop().await;
    log.lock().unwrap().join("\n")
}
