//! Fleet telemetry against a real Mosquitto (Debian's `mosquitto`, started here on a free loopback port and
//! stopped by pid): `compassd run` on the simulator publishes its retained status and its health under
//! `compassd/<serial>/`, and when the process dies the broker publishes its last will, "offline". Over TLS
//! too, with a CA made here by `openssl` (Debian's `openssl`, on every Debian machine). The retained status
//! says who applies a calibration's temperature model and whether the module's temperature is outside its
//! range.

use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::Duration;

use rumqttc::{AsyncClient, Event, MqttOptions, Packet, QoS};

use crate::common::{connect, free_port, start_scenario, start_sim};
use crate::process::{signal, wait_exit, write_config};

/// One broker test at a time picks its ports: each picks its free ports by binding port 0 and letting go, and two
/// tests doing that at once can pick the same port (then one subscribes on the other's broker). Held until the
/// broker listens (a port bound is never picked again), or for as long as a test lets its broker's port go to
/// take it again; not for a whole test (a 110 s drive held every other broker test up).
static PICKING_PORTS: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// Debian's package puts it in /usr/sbin (`.ci/run` installs it when missing).
fn mosquitto_binary() -> PathBuf {
    ["/usr/sbin/mosquitto", "/usr/bin/mosquitto"]
        .iter()
        .map(PathBuf::from)
        .find(|p| p.exists())
        .expect("mosquitto is not installed: apt-get install mosquitto (.ci/run does)")
}

/// A child process stopped (SIGTERM, then waited for) when the test ends, failed or not: no broker or
/// service is left running for the next test to meet.
pub(crate) struct Killed(pub(crate) std::process::Child);

impl Drop for Killed {
    fn drop(&mut self) {
        if self.0.try_wait().ok().flatten().is_none() {
            signal(&self.0, "TERM");
            if self.0.try_wait().ok().flatten().is_none() {
                let start = std::time::Instant::now();
                while self.0.try_wait().ok().flatten().is_none() {
                    if start.elapsed() > Duration::from_secs(10) {
                        let _ = self.0.kill();
                        let _ = self.0.wait();
                        break;
                    }
                    std::thread::sleep(Duration::from_millis(20));
                }
            }
        }
    }
}

/// Mosquitto with `conf`, once it listens on every port of `ports` (it fails fast if a port is taken).
fn start_mosquitto(conf: &std::path::Path, ports: &[u16]) -> Killed {
    let mut broker = Command::new(mosquitto_binary())
        .arg("-c")
        .arg(conf)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    while ports
        .iter()
        .any(|p| std::net::TcpStream::connect(("127.0.0.1", *p)).is_err())
    {
        let exited = broker.try_wait().unwrap();
        assert!(
            exited.is_none(),
            "mosquitto exited: {exited:?} (a port taken?)"
        );
        assert!(
            std::time::Instant::now() < deadline,
            "mosquitto never listened"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    Killed(broker)
}

/// The next PUBLISH on `topic`, as (payload, retained).
async fn next_on(events: &mut rumqttc::EventLoop, topic: &str) -> (String, bool) {
    loop {
        let Ok(ev) = tokio::time::timeout(Duration::from_secs(30), events.poll()).await else {
            panic!("nothing on {topic} within 30 s");
        };
        let ev = ev.unwrap();
        if let Event::Incoming(Packet::Publish(p)) = ev {
            if p.topic == topic {
                return (String::from_utf8(p.payload.to_vec()).unwrap(), p.retain);
            }
        }
    }
}

/// A broker on a free loopback port, anonymous and without persistence, its configuration in
/// `dir/mosquitto.conf` (to start it again): the port and the broker.
pub(crate) async fn plain_broker(dir: &std::path::Path) -> (u16, Killed) {
    let _picking = PICKING_PORTS.lock().await;
    plain_broker_picked(dir)
}

/// [`plain_broker`] for a test that holds [`PICKING_PORTS`] itself.
fn plain_broker_picked(dir: &std::path::Path) -> (u16, Killed) {
    let port = free_port();
    let conf = dir.join("mosquitto.conf");
    std::fs::write(
        &conf,
        format!("listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\n"),
    )
    .unwrap();
    let broker = start_mosquitto(&conf, &[port]);
    (port, broker)
}

pub(crate) async fn subscriber(port: u16, id: &str) -> (AsyncClient, rumqttc::EventLoop) {
    let (client, events) = AsyncClient::new(MqttOptions::new(id, "127.0.0.1", port), 64);
    client
        .subscribe("compassd/#", QoS::AtLeastOnce)
        .await
        .unwrap();
    (client, events)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn status_and_health_reach_mosquitto_and_the_last_will_says_offline() {
    let dir = tempfile::tempdir().unwrap();
    let (port, broker) = plain_broker(dir.path()).await;

    let sim = start_sim(dir.path(), 11, 10.0).await;
    let serial = {
        let (mut link, _events) = connect(&sim);
        let info = link.device_info().await.unwrap();
        link.close().await;
        info.serial.to_string()
    };
    let (_sub, mut events) = subscriber(port, "dashboard").await;
    let config = write_config(
        dir.path(),
        &format!("[telemetry]\nmqtt = \"mqtt://127.0.0.1:{port}\"\ninterval_s = 1\n"),
    );
    let mut child = Killed(
        crate::common::compassd_run(&config, "warn")
            .arg("--port")
            .arg(sim.handle.device_path())
            .spawn()
            .unwrap(),
    );
    let status_topic = format!("compassd/{serial}/status");
    let (status, _) = next_on(&mut events, &status_topic).await;
    let v: serde_json::Value = serde_json::from_str(&status).unwrap();
    assert_eq!(v["state"], "online", "{status}");
    assert_eq!(v["module"]["serial"], serial, "{status}");
    let (health, retained) = next_on(&mut events, &format!("compassd/{serial}/health")).await;
    let h: serde_json::Value = serde_json::from_str(&health).unwrap();
    assert_eq!(h["link"], "connected", "{health}");
    assert!(!retained);

    // The process dies without a word: the broker publishes the last will.
    child.0.kill().unwrap();
    let _ = child.0.wait();
    loop {
        let (m, _) = next_on(&mut events, &status_topic).await;
        if m == r#"{"state":"offline"}"# {
            break;
        }
    }
    // A dashboard that connects later gets the retained status: offline.
    let (_late, mut late_events) = subscriber(port, "late-dashboard").await;
    let (m, retained) = next_on(&mut late_events, &status_topic).await;
    assert_eq!(m, r#"{"state":"offline"}"#);
    assert!(retained);

    // Started without telemetry, then given it by a reload (SIGHUP); a clean stop says offline too (without
    // the last will).
    let with_telemetry = std::fs::read_to_string(&config).unwrap();
    let without = write_config(dir.path(), "");
    let mut child = Killed(
        crate::common::compassd_run(&without, "info")
            .arg("--port")
            .arg(sim.handle.device_path())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );
    {
        use std::io::BufRead as _;
        // Once the outputs listen, SIGHUP is handled (its handler is installed before).
        let mut log = std::io::BufReader::new(child.0.stderr.take().unwrap());
        let mut line = String::new();
        while !line.contains("listening") {
            line.clear();
            assert!(log.read_line(&mut line).unwrap() > 0, "compassd ended");
        }
    }
    std::fs::write(&without, with_telemetry).unwrap();
    signal(&child.0, "HUP");
    loop {
        let (m, _) = next_on(&mut events, &status_topic).await;
        if m.contains("\"online\"") {
            break;
        }
    }
    signal(&child.0, "TERM");
    assert!(wait_exit(&mut child.0, Duration::from_secs(10), "SIGTERM").success());
    loop {
        let (m, _) = next_on(&mut events, &status_topic).await;
        if m == r#"{"state":"offline"}"# {
            break;
        }
    }

    sim.shutdown.cancel();
    let _ = sim.handle.join().await;
    drop(broker);
}

/// `openssl` with `args` in `dir`.
fn openssl(dir: &std::path::Path, args: &[&str]) {
    let out = Command::new("openssl")
        .current_dir(dir)
        .args(args)
        .output()
        .expect("openssl (Debian package openssl)");
    assert!(
        out.status.success(),
        "openssl {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn telemetry_goes_over_tls_to_a_broker_signed_by_the_configured_ca() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // A CA, and a certificate for 127.0.0.1 that it signs.
    openssl(
        d,
        &[
            "req",
            "-x509",
            "-newkey",
            "ec",
            "-pkeyopt",
            "ec_paramgen_curve:prime256v1",
            "-nodes",
            "-keyout",
            "ca.key",
            "-out",
            "ca.pem",
            "-days",
            "2",
            "-subj",
            "/CN=compassd test CA",
        ],
    );
    openssl(
        d,
        &[
            "req",
            "-newkey",
            "ec",
            "-pkeyopt",
            "ec_paramgen_curve:prime256v1",
            "-nodes",
            "-keyout",
            "server.key",
            "-out",
            "server.csr",
            "-subj",
            "/CN=127.0.0.1",
        ],
    );
    std::fs::write(d.join("san.ext"), "subjectAltName=IP:127.0.0.1\n").unwrap();
    openssl(
        d,
        &[
            "x509",
            "-req",
            "-in",
            "server.csr",
            "-CA",
            "ca.pem",
            "-CAkey",
            "ca.key",
            "-CAcreateserial",
            "-out",
            "server.pem",
            "-days",
            "2",
            "-extfile",
            "san.ext",
        ],
    );
    let picking = PICKING_PORTS.lock().await;
    let (plain, tls) = (free_port(), free_port());
    let conf = d.join("mosquitto.conf");
    std::fs::write(
        &conf,
        format!(
            // `user root`: as root mosquitto would otherwise drop to user mosquitto, who cannot read the
            // test's private directory; not root, it keeps the user it runs as anyway.
            "user root\nper_listener_settings false\nallow_anonymous true\npersistence false\n\
             listener {plain} 127.0.0.1\n\
             listener {tls} 127.0.0.1\ncafile {ca}\ncertfile {cert}\nkeyfile {key}\n",
            ca = d.join("ca.pem").display(),
            cert = d.join("server.pem").display(),
            key = d.join("server.key").display(),
        ),
    )
    .unwrap();
    let broker = start_mosquitto(&conf, &[plain, tls]);
    drop(picking);
    let sim = start_sim(d, 12, 10.0).await;
    let serial = {
        let (mut link, _events) = connect(&sim);
        let info = link.device_info().await.unwrap();
        link.close().await;
        info.serial.to_string()
    };
    let (_sub, mut events) = subscriber(plain, "dashboard").await;
    let config = write_config(
        d,
        &format!(
            "[telemetry]\nmqtt = \"mqtts://127.0.0.1:{tls}\"\nca_file = {:?}\n",
            d.join("ca.pem").display().to_string()
        ),
    );
    let mut child = Killed(
        crate::common::compassd_run(&config, "warn")
            .arg("--port")
            .arg(sim.handle.device_path())
            .spawn()
            .unwrap(),
    );
    let (status, _) = next_on(&mut events, &format!("compassd/{serial}/status")).await;
    assert!(status.contains("\"state\":\"online\""), "{status}");
    signal(&child.0, "TERM");
    assert!(wait_exit(&mut child.0, Duration::from_secs(10), "SIGTERM").success());
    sim.shutdown.cancel();
    let _ = sim.handle.join().await;
    drop(broker);
}

/// A module of parameter schema `schema` whose calibration has a temperature model made over 0-40 °C, served
/// at 60 °C by the service with telemetry to mosquitto: the retained status's calibration says the temperature
/// model is applied by `applied_by`, that it extrapolates and at what temperature (°C), as a dashboard
/// connecting later reads it.
async fn the_retained_status_says_who_applies_the_temperature_model(schema: u16, applied_by: &str) {
    use compassd::StateDir;

    use crate::temperature::{calibrate_over_0_to_40_c, scenario, SERVED_AT_C};

    let dir = tempfile::tempdir().unwrap();
    let (port, broker) = plain_broker(dir.path()).await;

    let seed = 23;
    let mut s = scenario(seed, SERVED_AT_C);
    s.device.param_schema = schema;
    let sim = start_scenario(dir.path(), s, seed, 10.0).await;
    let q = sim.scenario.truth_module().environment.field_ut;
    let file = calibrate_over_0_to_40_c(&sim.scenario, q);
    let model = file.temperature_model().expect("a temperature model");
    assert!(
        model.range_c.1 < SERVED_AT_C - 10.0,
        "calibrated over {:?} °C",
        model.range_c
    );
    assert_eq!(file.host_must_compensate(schema), applied_by == "host");
    // Written as `--calibrate` writes it, and kept in the state directory.
    let serial = {
        let info = crate::common::write_calibration(&sim, &file).await;
        info.serial.to_string()
    };
    let mut config = compassd_config::Config::default();
    config.service.state_dir = dir.path().join("state");
    config.service.control_socket = None;
    config.location.field_ut = Some(q);
    config.device.port = Some(sim.handle.device_path().to_path_buf());
    config.output.nmea_tcp = None;
    config.output.json_tcp = None;
    config.telemetry.mqtt = format!("mqtt://127.0.0.1:{port}");
    StateDir::open(&config.service.state_dir)
        .unwrap()
        .save(&file)
        .unwrap();

    let (_sub, mut events) = subscriber(port, "dashboard").await;
    let shutdown = tokio_util::sync::CancellationToken::new();
    let service = tokio::spawn(compassd::service::serve_heading(
        compassd_host::transport::TransportSpec::Serial {
            path: sim.handle.device_path().to_path_buf(),
            baud: 115_200,
        },
        config,
        None,
        shutdown.clone(),
    ));
    // The first statuses may precede the first heading (whether it extrapolates is not known yet: null).
    let status_topic = format!("compassd/{serial}/status");
    let mut before = Vec::new();
    while before.len() < 20 {
        let (m, _) = next_on(&mut events, &status_topic).await;
        let v: serde_json::Value = serde_json::from_str(&m).unwrap();
        if !v["calibration"]["temperature_extrapolated"].is_null() {
            break;
        }
        before.push(m);
    }
    // A dashboard connecting now gets the retained status.
    let (_late, mut late_events) = subscriber(port, "late-dashboard").await;
    let (m, retained) = next_on(&mut late_events, &status_topic).await;
    assert!(retained, "{m}");
    let v: serde_json::Value = serde_json::from_str(&m).unwrap();
    let cal = &v["calibration"];
    assert_eq!(v["state"], "online", "{m}");
    assert_eq!(cal["id"], file.id.as_str(), "{m}");
    assert_eq!(cal["applied_by"], applied_by, "{m}");
    assert_eq!(cal["temperature_applied_by"], applied_by, "{m}");
    assert_eq!(
        cal["temperature_extrapolated"], true,
        "{m} (after {before:?})"
    );
    // The module's temperature, to the whole degree.
    let t = cal["temperature_c"].as_f64();
    assert!(
        t.is_some_and(|t| (t - SERVED_AT_C).abs() <= 1.0 && t == t.round()),
        "{m}"
    );
    // What the model knows: calibrated over 0-40 °C, every coefficient fitted.
    assert_eq!(
        cal["temperature_model"].as_str(),
        Some("12 of 12 coefficients fitted, 0.4 to 40.0 °C"),
        "{m}"
    );
    let text = v["status"].as_str().unwrap_or_default();
    assert!(
        text.contains(&format!(
            "temperature model (12 of 12 coefficients fitted, 0.4 to 40.0 °C) applied by the {applied_by}"
        )) && text.contains("outside its temperature range (extrapolated)"),
        "{text}"
    );

    shutdown.cancel();
    service.await.unwrap().unwrap();
    sim.shutdown.cancel();
    let _ = sim.handle.join().await;
    drop(broker);
}

/// Schema 1: the module cannot apply the model; compassd computes heading from SAMPLE frames with it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_retained_status_says_the_host_applies_the_temperature_model_and_60_c_extrapolates() {
    the_retained_status_says_who_applies_the_temperature_model(1, "host").await;
}

/// Schema 2: the module holds the model and applies it itself.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_retained_status_says_the_module_applies_the_temperature_model_and_60_c_extrapolates() {
    the_retained_status_says_who_applies_the_temperature_model(2, "module").await;
}

/// Issue 21 item 8, MQTT for a fleet: a service whose module is absent publishes its status anyway (under
/// `host-<hostname>`, or `telemetry.topic_id` when given, as for simulators sharing a serial), every message
/// carries `time_utc`, health carries the measured residuals' keys, and after a broker outage no stale
/// health messages arrive in a burst (none is queued while the broker is away).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn fleet_status_without_a_module_dated_and_no_stale_burst_after_an_outage() {
    // Held throughout: the broker's port is let go during the outage and taken again.
    let _picking = PICKING_PORTS.lock().await;
    let dir = tempfile::tempdir().unwrap();
    let (port, broker) = plain_broker_picked(dir.path());
    let (_sub, mut events) = subscriber(port, "fleet").await;
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap();
    // Without a module, without a topic id: the host's name.
    let config = write_config(
        dir.path(),
        &format!("[telemetry]\nmqtt = \"mqtt://127.0.0.1:{port}\"\ninterval_s = 1\n"),
    );
    let mut child = Killed(
        crate::common::compassd_run(&config, "warn")
            .arg("--port")
            .arg(dir.path().join("compass0"))
            .spawn()
            .unwrap(),
    );
    let id = format!("host-{}", host.trim());
    let (status, _) = next_on(&mut events, &format!("compassd/{id}/status")).await;
    let v: serde_json::Value = serde_json::from_str(&status).unwrap();
    assert_eq!(v["state"], "online", "{status}");
    assert!(v["module"].is_null(), "{status}");
    assert!(
        v["status"]
            .as_str()
            .unwrap()
            .starts_with("waiting for the module"),
        "{status}"
    );
    assert!(
        v["time_utc"].as_str().is_some_and(|t| t.ends_with('Z')),
        "{status}"
    );
    let (health, _) = next_on(&mut events, &format!("compassd/{id}/health")).await;
    let h: serde_json::Value = serde_json::from_str(&health).unwrap();
    for key in [
        "time_utc",
        "field_residual_pct",
        "dip_deviation_deg",
        "health_reason",
    ] {
        assert!(h.get(key).is_some(), "health has no {key}: {health}");
    }
    signal(&child.0, "TERM");
    assert!(wait_exit(&mut child.0, Duration::from_secs(10), "SIGTERM").success());

    // A topic id of its own; then the broker goes away for 5 intervals and comes back.
    let named = write_config(
        dir.path(),
        &format!("[telemetry]\nmqtt = \"mqtt://127.0.0.1:{port}\"\ninterval_s = 1\ntopic_id = \"sim-a\"\n"),
    );
    let mut child = Killed(
        crate::common::compassd_run(&named, "warn")
            .arg("--port")
            .arg(dir.path().join("compass0"))
            .spawn()
            .unwrap(),
    );
    let (status, _) = next_on(&mut events, "compassd/sim-a/status").await;
    assert!(status.contains("\"online\""), "{status}");
    let _ = next_on(&mut events, "compassd/sim-a/health").await;
    drop(broker);
    drop(events);
    tokio::time::sleep(Duration::from_secs(5)).await;
    let broker = start_mosquitto(&dir.path().join("mosquitto.conf"), &[port]);
    let (_sub2, mut events) = subscriber(port, "fleet-again").await;
    // The first health after the outage, then what follows within 0.5 s: no burst of queued ones.
    let (first, _) = next_on(&mut events, "compassd/sim-a/health").await;
    let arrived = std::time::Instant::now();
    let mut burst = 0;
    while let Ok(Ok(ev)) = tokio::time::timeout(Duration::from_millis(500), events.poll()).await {
        if let Event::Incoming(Packet::Publish(p)) = ev {
            burst += usize::from(p.topic == "compassd/sim-a/health");
        }
    }
    let h: serde_json::Value = serde_json::from_str(&first).unwrap();
    let stamp = h["time_utc"].as_str().unwrap().to_owned();
    eprintln!(
        "after the outage: first health {stamp}, {burst} more within 0.5 s (at {:?})",
        arrived.elapsed()
    );
    assert!(
        burst <= 1,
        "{burst} health messages in a burst after the outage"
    );
    signal(&child.0, "TERM");
    assert!(wait_exit(&mut child.0, Duration::from_secs(10), "SIGTERM").success());
    drop(broker);
}

/// Issue 32 item 2, end to end: the shared drive ([`crate::drive::served_drive`]: the drive scenario in real
/// time, its first stop, a minute of driving, a 20 s stop, its GNSS read by a real gpsd, the service with
/// `location.source = "gpsd"` and telemetry to a real Mosquitto). While the vehicle stands, the served
/// `attitude_quality` switches at most twice (it flapped `still` ↔ `gnss_aided` 99 times in a 20 s stop); the
/// retained status is published on change only, never twice within a second (by its own `time_utc`).
#[test]
fn the_quality_holds_through_a_stop_and_the_status_is_published_at_most_once_a_second() {
    let drive = crate::drive::served_drive();
    // The estimator's own per-sample `dynamic` rides along in the quality's text: its flips in a stop are what
    // made the unheld quality flap (still when not dynamic, gnss_aided when dynamic).
    let lines: Vec<(f64, String, Option<bool>)> = drive
        .lines
        .iter()
        .map(|l| (l.t, l.quality.clone(), l.dynamic))
        .collect();
    // The stops, by the truth: each stretch of lines the vehicle stands through.
    let truth = &drive.truth;
    let mut stops: Vec<Vec<&(f64, String, Option<bool>)>> = Vec::new();
    let mut was_still = false;
    for l in lines.iter().filter(|l| !l.1.is_empty()) {
        let still = crate::common::nearest(truth, l.0).is_some_and(|r| r.still);
        match (still, was_still) {
            (true, false) => stops.push(vec![l]),
            (true, true) => stops.last_mut().unwrap().push(l),
            _ => {}
        }
        was_still = still;
    }
    let switches =
        |s: &[&(f64, String, Option<bool>)]| s.windows(2).filter(|w| w[0].1 != w[1].1).count();
    let flips =
        |s: &[&(f64, String, Option<bool>)]| s.windows(2).filter(|w| w[0].2 != w[1].2).count();
    for s in &stops {
        eprintln!(
            "stop {:.1}-{:.1} s: {} lines, {} quality switches ({} flips of the estimator's dynamic), said: {:?}",
            s[0].0,
            s[s.len() - 1].0,
            s.len(),
            switches(s),
            flips(s),
            s.iter()
                .map(|l| l.1.as_str())
                .collect::<std::collections::BTreeSet<_>>()
        );
    }
    // The stop after driving (the first one is the start, before any GNSS velocity).
    let first_t = lines.first().map_or(0.0, |l| l.0);
    let longest = stops
        .iter()
        .filter(|s| s[0].0 > first_t + 30.0)
        .max_by_key(|s| s.len())
        .expect("no stop after driving seen");
    let span = longest[longest.len() - 1].0 - longest[0].0;
    assert!(span >= 15.0, "the stop after driving lasted {span:.1} s");
    assert!(
        switches(longest) <= 2,
        "{} quality switches in a {span:.1} s stop",
        switches(longest)
    );
    // The retained status: never twice within a second, each one a change.
    let statuses = &drive.statuses;
    let times: Vec<f64> = statuses
        .iter()
        .filter(|v| v["state"] == "online")
        .filter_map(|v| v["time_utc"].as_str().and_then(crate::drive::unix_s))
        .collect();
    let gaps: Vec<f64> = times.windows(2).map(|w| w[1] - w[0]).collect();
    let closest = gaps.iter().copied().fold(f64::INFINITY, f64::min);
    let wall = lines.last().map_or(0.0, |l| l.0) - lines.first().map_or(0.0, |l| l.0);
    eprintln!(
        "{} status publications over {wall:.0} s of driving; closest two {closest:.3} s apart",
        times.len()
    );
    assert!(times.len() >= 2, "{statuses:?}");
    assert!(
        closest >= 0.99,
        "two statuses {closest:.3} s apart: {statuses:#?}"
    );
}
