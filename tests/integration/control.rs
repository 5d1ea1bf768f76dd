//! `compassd status` asking the running service over its control socket, on the simulator: the module's
//! identity as it answered, why nothing is served (an uncalibrated module, no calibration in the state
//! directory), the clients per output; and the exit code when no service runs.

use std::os::unix::fs::PermissionsExt as _;
use std::path::Path;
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
