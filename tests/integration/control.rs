//! `compassd status` asking the running service over its control socket, on the simulator: the module's
//! identity as it answered, why nothing is served (an uncalibrated module, no calibration in the state
//! directory), the clients per output; and the exit code when no service runs.

use std::os::unix::fs::PermissionsExt as _;
use std::path::{Path, PathBuf};
use std::time::Duration;

use compassd::service;
use compassd_config::Config;
use compassd_host::transport::TransportSpec;
use tokio_util::sync::CancellationToken;

use crate::common::{connect, start_sim};
use crate::process::compassd_bin;

/// Runs `compassd status --socket PATH [args]`; (exit code, stdout).
async fn status(socket: &Path, args: &[&str]) -> (i32, String) {
    let mut cmd = std::process::Command::new(compassd_bin());
    cmd.arg("status").arg("--socket").arg(socket).args(args);
    // No configuration file of the machine's: an empty one.
    let dir = tempfile::tempdir().unwrap();
    let empty = dir.path().join("empty.toml");
    std::fs::write(&empty, "").unwrap();
    cmd.arg("--config").arg(&empty);
    let out = tokio::task::spawn_blocking(move || cmd.output().unwrap())
        .await
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn status_asks_the_service_and_it_says_why_it_serves_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let sim = start_sim(dir.path(), 7, 10.0).await;
    // What the module says it is, asked before the service opens the port (it is opened exclusively).
    let serial = {
        let (mut link, _events) = connect(&sim);
        let info = link.device_info().await.unwrap();
        link.close().await;
        info.serial
    };
    let socket = dir.path().join("control.sock");
    let nmea = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let nmea_addr = nmea.local_addr().unwrap();
    drop(nmea);
    let mut config = Config::default();
    config.device.port = Some(sim.handle.device_path());
    config.output.nmea_tcp = Some(nmea_addr);
    config.service.state_dir = dir.path().join("state");
    config.service.control_socket = Some(socket.clone());
    let spec = TransportSpec::Serial {
        path: sim.handle.device_path(),
        baud: 115_200,
    };
    let shutdown = CancellationToken::new();
    let service = tokio::spawn(service::serve_heading(spec, config, None, shutdown.clone()));

    // A client on the NMEA output (it gets nothing: there is no calibration).
    let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
    let _client = loop {
        match tokio::net::TcpStream::connect(nmea_addr).await {
            Ok(c) => break c,
            Err(e) => {
                assert!(
                    tokio::time::Instant::now() < deadline,
                    "no NMEA listener: {e}"
                );
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        }
    };
    let doc = loop {
        let (code, out) = status(&socket, &["--json"]).await;
        if code == 0 {
            let doc: serde_json::Value = serde_json::from_str(&out).unwrap();
            if doc["link"] == "connected" && doc["outputs"]["nmea_tcp"]["clients"] == 1 {
                break doc;
            }
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "the service never reported the module connected: {code} {out}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let mode = std::fs::metadata(&socket).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode, 0o660, "control socket mode {mode:o}");
    assert_eq!(doc["module"]["serial"], serial.to_string(), "{doc:#}");
    assert!(doc["calibration"].is_null(), "{doc:#}");
    assert_eq!(doc["service"]["serving"], false, "{doc:#}");
    let why = doc["service"]["idle_reason"].as_str().unwrap();
    assert!(
        why.starts_with("module connected but uncalibrated: run compassd --calibrate"),
        "{why}"
    );
    assert!(why.contains("state/calibration.toml"), "{why}");
    assert_eq!(doc["service"]["status"], why);
    assert!(doc["latency_us"]["histogram"].is_array(), "{doc:#}");

    let (code, text) = status(&socket, &[]).await;
    assert_eq!(code, 0);
    assert!(
        text.contains("status        module connected but uncalibrated"),
        "{text}"
    );
    assert!(text.contains(&format!("serial {serial}")), "{text}");
    assert!(text.contains("nmea_tcp"), "{text}");

    shutdown.cancel();
    service.await.unwrap().unwrap();
    assert!(
        !socket.exists(),
        "the control socket is removed at shutdown"
    );
    // No service: EX_UNAVAILABLE, and the message says what to do.
    let (code, _) = status(&socket, &[]).await;
    assert_eq!(code, 69);
    sim.shutdown.cancel();
    let _ = sim.handle.join().await;
}

/// Issue 21 item 3: the module calibrated with `--field-ut` and no position holds no declination, and the
/// service is given none: it serves magnetic heading only (gpsd ignores HDG), and says so with the fix in the
/// log, in its status (systemd's STATUS is the same text) and in `compassd status`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_true_heading_is_a_warning_naming_the_fix() {
    let dir = tempfile::tempdir().unwrap();
    let sim = start_sim(dir.path(), 8, 10.0).await;
    crate::service::calibrate_module(&sim, dir.path()).await;
    let socket = dir.path().join("control.sock");
    let mut config = Config::default();
    config.device.port = Some(sim.handle.device_path());
    config.output.nmea_tcp = None;
    config.service.state_dir = dir.path().join("state");
    config.service.control_socket = Some(socket.clone());
    let spec = TransportSpec::Serial {
        path: sim.handle.device_path(),
        baud: 115_200,
    };
    let shutdown = CancellationToken::new();
    let service = tokio::spawn(service::serve_heading(spec, config, None, shutdown.clone()));
    let deadline = tokio::time::Instant::now() + Duration::from_secs(30);
    let doc = loop {
        let (code, out) = status(&socket, &["--json"]).await;
        if code == 0 {
            let doc: serde_json::Value = serde_json::from_str(&out).unwrap();
            if doc["true_heading_warning"].is_string() {
                break doc;
            }
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "no warning about true heading: {code} {out}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    let w = doc["true_heading_warning"].as_str().unwrap();
    for part in [
        "no true heading",
        "HDG",
        "--lat/--lon",
        "[location]",
        "--declination-deg",
    ] {
        assert!(w.contains(part), "`{w}` does not say `{part}`");
    }
    let status_text = doc["service"]["status"].as_str().unwrap();
    assert!(
        status_text.starts_with("serving heading") && status_text.contains(w),
        "{status_text}"
    );
    let (code, text) = status(&socket, &[]).await;
    assert_eq!(code, 0);
    assert!(text.contains(&format!("warning       {w}")), "{text}");
    shutdown.cancel();
    service.await.unwrap().unwrap();
    sim.shutdown.cancel();
    let _ = sim.handle.join().await;
}

/// Issue 21 item 9: run by hand (no systemd, no /run/compassd) with the default `service.control_socket`, the
/// socket goes to `$XDG_RUNTIME_DIR/compassd/`, or without it to the state directory; `compassd status` with
/// the same environment and configuration finds it there. Under systemd, `$RUNTIME_DIRECTORY` comes first.
#[test]
fn the_control_socket_falls_back_by_hand_and_status_finds_it() {
    use crate::process::{signal, wait_exit};
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let config = d.join("compassd.toml");
    std::fs::write(
        &config,
        format!(
            "[output]\nnmea_tcp = \"127.0.0.1:0\"\n\n[service]\nstate_dir = {:?}\n",
            d.join("state").display().to_string()
        ),
    )
    .unwrap();
    let xdg = d.join("xdg");
    std::fs::create_dir(&xdg).unwrap();
    let runtime = d.join("runtime");
    std::fs::create_dir(&runtime).unwrap();
    let cases: [(&[(&str, &Path)], PathBuf); 3] = [
        (
            &[("RUNTIME_DIRECTORY", &runtime), ("XDG_RUNTIME_DIR", &xdg)],
            runtime.join("control.sock"),
        ),
        (
            &[("XDG_RUNTIME_DIR", &xdg)],
            xdg.join("compassd").join("control.sock"),
        ),
        (&[], d.join("state").join("control.sock")),
    ];
    if Path::new("/run/compassd").exists() {
        eprintln!("/run/compassd exists here: a compassd service's; the fallbacks are not reached, skipped");
        return;
    }
    for (env, want) in cases {
        let with_env = |cmd: &mut std::process::Command| {
            cmd.env_remove("RUNTIME_DIRECTORY")
                .env_remove("XDG_RUNTIME_DIR")
                .env_remove("JOURNAL_STREAM")
                .env_remove("NOTIFY_SOCKET");
            for (k, v) in env {
                cmd.env(k, v);
            }
        };
        let mut run = std::process::Command::new(compassd_bin());
        run.arg("run")
            .arg("--config")
            .arg(&config)
            .arg("--port")
            .arg(d.join("compass0"))
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null());
        with_env(&mut run);
        let mut child = run.spawn().unwrap();
        let deadline = std::time::Instant::now() + Duration::from_secs(30);
        while !want.exists() {
            assert!(
                std::time::Instant::now() < deadline,
                "no socket at {}",
                want.display()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        let mut status = std::process::Command::new(compassd_bin());
        status
            .arg("status")
            .arg("--json")
            .arg("--config")
            .arg(&config);
        with_env(&mut status);
        let out = status.output().unwrap();
        signal(&child, "TERM");
        assert!(wait_exit(&mut child, Duration::from_secs(10), "SIGTERM").success());
        assert!(
            out.status.success(),
            "{env:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let doc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(doc["link"], "waiting", "{doc:#}");
        assert!(!want.exists(), "{} is removed at shutdown", want.display());
    }
}

/// Issue 21 item 10: the module calibrated elsewhere (`--calibrate --output-dir` another directory), the
/// service's state directory without its record: health is judged from the configured place. With
/// `location.field_ut` and no position the dip is learnt from the first static poses, and the log says so;
/// the calibration's health is then judged (ok here), not "cannot be judged".
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_is_judged_from_the_configured_place_without_the_record() {
    let dir = tempfile::tempdir().unwrap();
    let sim = start_sim(dir.path(), 9, 10.0).await;
    crate::service::calibrate_module(&sim, dir.path()).await;
    let socket = dir.path().join("control.sock");
    let mut config = Config::default();
    config.device.port = Some(sim.handle.device_path());
    config.output.nmea_tcp = None;
    config.location.field_ut = Some(sim.scenario.truth_module().environment.field_ut);
    config.service.state_dir = dir.path().join("state");
    config.service.control_socket = Some(socket.clone());
    let spec = TransportSpec::Serial {
        path: sim.handle.device_path(),
        baud: 115_200,
    };
    let shutdown = CancellationToken::new();
    let service = tokio::spawn(service::serve_heading(spec, config, None, shutdown.clone()));
    let deadline = tokio::time::Instant::now() + Duration::from_secs(120);
    let mut seen = Vec::new();
    let doc = loop {
        let (code, out) = status(&socket, &["--json"]).await;
        if code == 0 {
            let doc: serde_json::Value = serde_json::from_str(&out).unwrap();
            let c = &doc["calibration"];
            let reason = c["health_reason"].as_str().unwrap_or_default().to_owned();
            if !seen.contains(&reason) {
                seen.push(reason.clone());
            }
            assert!(
                !reason.contains("cannot be judged") && !reason.contains("are unknown"),
                "{doc:#}"
            );
            if c["health"] == "ok" {
                break doc;
            }
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "health never judged ok; reasons seen: {seen:?}"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    eprintln!("reasons seen: {seen:?}\n{:#}", doc["calibration"]);
    assert!(
        seen.iter()
            .any(|r| r.contains("learning the dip from the first")),
        "{seen:?}"
    );
    shutdown.cancel();
    service.await.unwrap().unwrap();
    sim.shutdown.cancel();
    let _ = sim.handle.join().await;
}

/// Issue 32 item 4: a service run by hand with its own state directory (no systemd, no `$XDG_RUNTIME_DIR`):
/// `compassd status` without its configuration does not find it and says where it looked (the default
/// configuration's places, each absent) and what to pass (`--config`, `--socket`), exit 69; with `--config`
/// it finds it.
#[test]
fn status_without_the_services_configuration_says_where_it_looked_and_what_to_pass() {
    use crate::process::{signal, wait_exit};
    if Path::new(compassd_config::DEFAULT_CONFIG_PATH).exists()
        || Path::new("/run/compassd").exists()
        || Path::new("/var/lib/compassd/control.sock").exists()
    {
        eprintln!("a compassd installation is here (its configuration or sockets): skipped");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let config = d.join("compassd.toml");
    std::fs::write(
        &config,
        format!(
            "[output]\nnmea_tcp = \"127.0.0.1:0\"\n\n[service]\nstate_dir = {:?}\n",
            d.join("state").display().to_string()
        ),
    )
    .unwrap();
    let mut child = run_by_hand(&config, &d.join("state"), std::process::Stdio::null());
    let status = |args: &[&std::ffi::OsStr]| {
        let mut cmd = std::process::Command::new(compassd_bin());
        cmd.arg("status").args(args);
        by_hand(&mut cmd);
        cmd.output().unwrap()
    };
    let without = status(&[]);
    let with = status(&["--json".as_ref(), "--config".as_ref(), config.as_os_str()]);
    signal(&child, "TERM");
    assert!(wait_exit(&mut child, Duration::from_secs(10), "SIGTERM").success());
    let err = String::from_utf8_lossy(&without.stderr);
    eprintln!("{err}");
    assert_eq!(without.status.code(), Some(69), "{err}");
    for said in [
        "/run/compassd/control.sock (absent)",
        "/var/lib/compassd/control.sock (absent)",
        "--config FILE",
        "--socket PATH",
        compassd_config::DEFAULT_CONFIG_PATH,
    ] {
        assert!(err.contains(said), "`{said}` not in: {err}");
    }
    assert!(
        with.status.success(),
        "{}",
        String::from_utf8_lossy(&with.stderr)
    );
    let doc: serde_json::Value = serde_json::from_slice(&with.stdout).unwrap();
    assert_eq!(doc["link"], "waiting", "{doc:#}");
}

/// A configuration file made invalid while the service runs on it (the SIGHUP that would have reloaded it
/// refused, the running configuration kept): `compassd status --config FILE` still reaches the service through
/// the file's own `service.state_dir` and prints its status, with a warning that the file is invalid (what is
/// wrong, what to do), exit 0; `--json` carries the warning as `config_warning`. It exited 78 on the file's
/// error.
#[test]
fn status_reaches_the_service_when_its_configuration_file_became_invalid() {
    use crate::process::{signal, wait_exit};
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let config = d.join("compassd.toml");
    let service = format!(
        "[service]\nstate_dir = {:?}\n",
        d.join("state").display().to_string()
    );
    std::fs::write(
        &config,
        format!("[output]\nnmea_tcp = \"127.0.0.1:0\"\n\n{service}"),
    )
    .unwrap();
    let log = d.join("service.log");
    let mut child = run_by_hand(
        &config,
        &d.join("state"),
        std::fs::File::create(&log).unwrap(),
    );
    // The file now invalid (a value out of its range), and the service told to reload it: it keeps running.
    std::fs::write(
        &config,
        format!("[output]\nnmea_tcp = \"not an address\"\n\n{service}"),
    )
    .unwrap();
    signal(&child, "HUP");
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    while !std::fs::read_to_string(&log)
        .unwrap_or_default()
        .contains("keeping the running configuration")
    {
        assert!(
            std::time::Instant::now() < deadline,
            "the refused reload not logged: {}",
            std::fs::read_to_string(&log).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let status = |args: &[&std::ffi::OsStr]| {
        let mut cmd = std::process::Command::new(compassd_bin());
        cmd.arg("status").args(args).arg("--config").arg(&config);
        by_hand(&mut cmd);
        cmd.output().unwrap()
    };
    let text = status(&[]);
    let json = status(&["--json".as_ref()]);
    signal(&child, "TERM");
    assert!(wait_exit(&mut child, Duration::from_secs(10), "SIGTERM").success());
    for out in [&text, &json] {
        let err = String::from_utf8_lossy(&out.stderr);
        eprintln!("{err}");
        assert_eq!(out.status.code(), Some(0), "{err}");
        for said in [
            config.display().to_string(),
            "is invalid".to_owned(),
            "output.nmea_tcp".to_owned(),
            "compassd config check".to_owned(),
            "runs on the configuration it last loaded".to_owned(),
        ] {
            assert!(err.contains(&said), "`{said}` not in: {err}");
        }
    }
    let text_out = String::from_utf8_lossy(&text.stdout);
    assert!(text_out.contains("link waiting"), "{text_out}");
    let doc: serde_json::Value = serde_json::from_slice(&json.stdout).unwrap();
    assert_eq!(doc["link"], "waiting", "{doc:#}");
    assert!(
        doc["config_warning"]
            .as_str()
            .is_some_and(|w| w.contains("is invalid")),
        "{doc:#}"
    );
}

/// A command as run by hand: no systemd (`$RUNTIME_DIRECTORY`, the journal, the notify socket) and no
/// `$XDG_RUNTIME_DIR`.
fn by_hand(cmd: &mut std::process::Command) {
    cmd.env_remove("RUNTIME_DIRECTORY")
        .env_remove("XDG_RUNTIME_DIR")
        .env_remove("JOURNAL_STREAM")
        .env_remove("NOTIFY_SOCKET");
}

/// `compassd run --config <config>` by hand on a port with no module (`compass0` beside `state`), its log to
/// `stderr`, once its control socket is in `state` (the configuration's `service.state_dir`).
fn run_by_hand(
    config: &Path,
    state: &Path,
    stderr: impl Into<std::process::Stdio>,
) -> std::process::Child {
    let mut run = std::process::Command::new(compassd_bin());
    run.arg("run")
        .arg("--config")
        .arg(config)
        .arg("--port")
        .arg(state.with_file_name("compass0"))
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .stderr(stderr);
    by_hand(&mut run);
    let child = run.spawn().unwrap();
    let socket = state.join("control.sock");
    let deadline = std::time::Instant::now() + Duration::from_secs(30);
    while !socket.exists() {
        assert!(
            std::time::Instant::now() < deadline,
            "no socket at {}",
            socket.display()
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    child
}
