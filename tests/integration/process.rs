//! `compassd run` as systemd runs it, as a process: readiness and watchdog over a real notification socket
//! (the sd_notify contract), and SIGTERM with the log pipe closed.

use std::io::{BufRead as _, BufReader};
use std::os::unix::net::UnixDatagram;
use std::os::unix::process::ExitStatusExt as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The compassd binary built with the suite.
pub fn compassd_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_compassd_under_test"))
}

/// A configuration for `compassd run` in `dir`: NMEA on a free loopback port, no control socket unless given.
pub fn write_config(dir: &Path, extra: &str) -> PathBuf {
    let path = dir.join("compassd.toml");
    let text = format!(
        "[output]\nnmea_tcp = \"127.0.0.1:0\"\n\n[service]\nstate_dir = {:?}\ncontrol_socket = \"\"\n\n{extra}",
        dir.join("state").display().to_string()
    );
    std::fs::write(&path, text).unwrap();
    path
}

/// Sends `signal` (a `kill` name such as `TERM`) to the child.
pub fn signal(child: &Child, signal: &str) {
    let ok = Command::new("kill")
        .args([format!("-{signal}"), child.id().to_string()])
        .status()
        .unwrap()
        .success();
    assert!(ok, "kill -{signal} failed");
}

/// Waits for the child to exit, at most `limit` (then kills it and fails).
pub fn wait_exit(child: &mut Child, limit: Duration, what: &str) -> std::process::ExitStatus {
    let start = Instant::now();
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status;
        }
        if start.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            panic!("{what}: compassd was still running {limit:?} later");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn recv_text(sock: &UnixDatagram) -> String {
    let mut buf = [0u8; 4096];
    let n = sock
        .recv(&mut buf)
        .expect("a notification within the timeout");
    String::from_utf8(buf[..n].to_vec()).unwrap()
}

#[test]
fn ready_without_the_module_then_watchdog_pings_and_stopping() {
    let dir = tempfile::tempdir().unwrap();
    let config = write_config(dir.path(), "");
    let notify_path = dir.path().join("notify.sock");
    let sock = UnixDatagram::bind(&notify_path).unwrap();
    sock.set_read_timeout(Some(Duration::from_secs(30)))
        .unwrap();
    let missing = dir.path().join("compass0");
    let mut child = crate::common::compassd_run(&config, "warn")
        .arg("--port")
        .arg(&missing)
        .env("NOTIFY_SOCKET", &notify_path)
        // Pings every 100 ms.
        .env("WATCHDOG_USEC", "200000")
        .spawn()
        .unwrap();
    // READY comes first, once the outputs listen, although the module is not there.
    let first = recv_text(&sock);
    assert!(first.starts_with("READY=1\n"), "{first:?}");
    assert!(
        first.contains(&format!(
            "STATUS=waiting for the module at {}",
            missing.display()
        )),
        "{first:?}"
    );
    // Then the watchdog, from the service itself: the module never came.
    let mut watchdog = 0;
    let mut status = Vec::new();
    while watchdog < 3 {
        let m = recv_text(&sock);
        if m == "WATCHDOG=1\n" {
            watchdog += 1;
        } else {
            assert!(m.starts_with("STATUS=waiting for the module at"), "{m:?}");
            status.push(m);
        }
    }
    signal(&child, "TERM");
    let mut stopping = false;
    while !stopping {
        let m = recv_text(&sock);
        stopping = m == "STOPPING=1\n";
        assert!(
            stopping || m == "WATCHDOG=1\n" || m.starts_with("STATUS="),
            "{m:?}"
        );
    }
    let status = wait_exit(&mut child, Duration::from_secs(10), "after SIGTERM");
    assert!(status.success(), "{status:?}");
}

/// `compassd run … 2>&1 | head -1`: once the reader is gone, SIGTERM must still end the process, cleanly,
/// and within the unit's TimeoutStopSec (10 s).
#[test]
fn sigterm_ends_the_service_after_its_log_pipe_closed() {
    let dir = tempfile::tempdir().unwrap();
    let config = write_config(dir.path(), "");
    let mut child = crate::common::compassd_run(&config, "debug")
        .arg("--port")
        .arg(dir.path().join("compass0"))
        .env_remove("JOURNAL_STREAM")
        .env_remove("NOTIFY_SOCKET")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Read the first log line (the outputs listen), then close both pipes as `head` does.
    let stderr = child.stderr.take().unwrap();
    let mut first = String::new();
    BufReader::new(stderr).read_line(&mut first).unwrap();
    assert!(first.contains("listening"), "{first:?}");
    drop(child.stdout.take());
    // The reader is dropped above (the BufReader owned it): every later log write is EPIPE, and at debug
    // level the device retries keep logging.
    signal(&child, "TERM");
    let status = wait_exit(
        &mut child,
        Duration::from_secs(10),
        "SIGTERM with a closed log pipe",
    );
    assert_eq!(status.signal(), None, "killed by a signal: {status:?}");
    assert!(status.success(), "{status:?}");
}

/// Under systemd, stderr is the journal stream (`$JOURNAL_STREAM` = its device:inode). Where journald's
/// native socket is missing (this machine) the stream gets the text, without compassd's timestamps (the
/// journal stamps each line itself) and without colours.
#[test]
fn on_the_journal_stream_lines_carry_no_timestamp_of_their_own() {
    use std::io::Read as _;
    use std::os::fd::{AsRawFd as _, OwnedFd};
    use std::os::unix::fs::MetadataExt as _;
    if Path::new("/run/systemd/journal/socket").exists() {
        println!("journald runs here: the native protocol is used, not the stream; skipped");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let config = write_config(dir.path(), "");
    let (mut ours, theirs) = std::os::unix::net::UnixStream::pair().unwrap();
    let meta = std::fs::metadata(format!("/proc/self/fd/{}", theirs.as_raw_fd())).unwrap();
    let mut child = crate::common::compassd_run(&config, "info")
        .arg("--port")
        .arg(dir.path().join("compass0"))
        .env("JOURNAL_STREAM", format!("{}:{}", meta.dev(), meta.ino()))
        .stderr(Stdio::from(OwnedFd::from(theirs)))
        .spawn()
        .unwrap();
    ours.set_read_timeout(Some(Duration::from_secs(30)))
        .unwrap();
    let mut text = String::new();
    let mut buf = [0u8; 4096];
    while !text.contains("device not available") {
        let n = ours.read(&mut buf).expect("log lines on the stream");
        assert!(n > 0, "the stream closed: {text:?}");
        text.push_str(&String::from_utf8_lossy(&buf[..n]));
    }
    signal(&child, "TERM");
    assert!(wait_exit(&mut child, Duration::from_secs(10), "SIGTERM").success());
    for line in text.lines() {
        assert!(
            line.trim_start().starts_with("INFO") || line.trim_start().starts_with("WARN"),
            "a line with something before its level (a timestamp?): {line:?}"
        );
        assert!(!line.contains('\u{1b}'), "colours on the journal: {line:?}");
    }
}

/// `compassd devices` asks the configured port (here the simulator's pty behind a symlink, as udev makes
/// /dev/compass0) and marks it as answering.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn devices_asks_the_configured_port_and_marks_the_module() {
    let dir = tempfile::tempdir().unwrap();
    let sim = crate::common::start_sim(dir.path(), 5, 10.0).await;
    let link = dir.path().join("compass0");
    std::os::unix::fs::symlink(sim.handle.device_path(), &link).unwrap();
    let config = write_config(dir.path(), "");
    let text = std::fs::read_to_string(&config).unwrap();
    std::fs::write(
        &config,
        format!(
            "[device]\nport = {:?}\n\n{text}",
            link.display().to_string()
        ),
    )
    .unwrap();
    let mut cmd = Command::new(compassd_bin());
    cmd.arg("devices").arg("--config").arg(&config);
    let out = tokio::task::spawn_blocking(move || cmd.output().unwrap())
        .await
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}");
    let line = stdout
        .lines()
        .find(|l| l.contains(&format!("(configured as {})", link.display())))
        .unwrap_or_else(|| panic!("the configured port is not listed:\n{stdout}"));
    assert!(line.starts_with("* "), "it did not answer: {line}");
    assert!(line.contains("serial"), "{line}");
    sim.shutdown.cancel();
    let _ = sim.handle.join().await;
}

/// `run --lat/--lon/--declination-deg` are checked like the config keys they mirror: out of range is a usage
/// error (64) that names the flag and the range.
#[test]
fn run_location_options_out_of_range_are_usage_errors() {
    for (args, flag) in [
        (&["--lat", "95", "--lon", "4.9"][..], "--lat 95"),
        (&["--lat", "52", "--lon", "-181"][..], "--lon -181"),
        (&["--declination-deg", "200"][..], "--declination-deg 200"),
    ] {
        let out = Command::new(compassd_bin())
            .arg("run")
            .args(args)
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(64), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains(flag) && err.contains("expected a number between"),
            "{err}"
        );
    }
}

/// `service.log_format = "json"`: one JSON object per line on stderr, with the level and the fields.
#[test]
fn log_format_json_writes_one_object_per_line() {
    let dir = tempfile::tempdir().unwrap();
    let config = write_config(dir.path(), "");
    let text = std::fs::read_to_string(&config)
        .unwrap()
        .replace("[service]\n", "[service]\nlog_format = \"json\"\n");
    std::fs::write(&config, text).unwrap();
    let mut child = crate::common::compassd_run(&config, "info")
        .arg("--port")
        .arg(dir.path().join("compass0"))
        .env_remove("JOURNAL_STREAM")
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
    let mut seen = Vec::new();
    while !seen.iter().any(|v: &serde_json::Value| {
        v["message"]
            .as_str()
            .is_some_and(|m| m.starts_with("device not available"))
    }) {
        let line = lines.next().expect("a log line").unwrap();
        let v: serde_json::Value = serde_json::from_str(&line)
            .unwrap_or_else(|e| panic!("not a JSON object ({e}): {line:?}"));
        assert!(v["level"].is_string() && v["timestamp"].is_string(), "{v}");
        seen.push(v);
    }
    let warn = seen.last().unwrap();
    assert_eq!(warn["level"], "WARN", "{warn}");
    assert!(
        warn["retry_in_ms"].is_u64(),
        "the fields are JSON fields: {warn}"
    );
    signal(&child, "TERM");
    assert!(wait_exit(&mut child, Duration::from_secs(10), "SIGTERM").success());
}

/// Runs `compassd args` with its standard output a pipe whose reader is already gone (`… | head` after head
/// exited): returns the exit status and stderr.
fn run_with_stdout_closed(args: &[&std::ffi::OsStr]) -> (std::process::ExitStatus, String) {
    use std::io::Read as _;
    let mut child = Command::new(compassd_bin())
        .args(args)
        .env_remove("JOURNAL_STREAM")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let mut err = String::new();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut err)
        .unwrap();
    (child.wait().unwrap(), err)
}

/// `compassd calibrate … | head -1`, `compassd apply … | head`: a reader that closes the pipe early is not a
/// crash (it was exit 101, "failed printing to stdout: Broken pipe"). Every command that prints exits as it
/// would with its output read (0 when it succeeds), without a panic, and `calibrate` still writes its file.
#[test]
fn a_closed_stdout_pipe_is_not_a_panic_for_any_command_that_prints() {
    let dir = tempfile::tempdir().unwrap();
    let examples = Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples");
    let input = examples.join("handheld.csv");
    let cal = dir.path().join("cal.toml");
    let json_cal = dir.path().join("json.toml");
    let report = dir.path().join("report.html");
    let config = write_config(dir.path(), "");
    let missing = dir.path().join("compass0");
    let o = |s: &str| std::ffi::OsString::from(s);
    let p = |p: &Path| p.as_os_str().to_owned();
    let cases: Vec<Vec<std::ffi::OsString>> = vec![
        vec![
            o("calibrate"),
            o("-i"),
            p(&input),
            o("--field-ut"),
            o("50"),
            o("-o"),
            p(&cal),
        ],
        vec![
            o("calibrate"),
            o("-i"),
            p(&input),
            o("--field-ut"),
            o("50"),
            o("--json"),
            o("-o"),
            p(&json_cal),
        ],
        vec![o("apply"), o("-c"), p(&cal), o("-i"), p(&input)],
        vec![
            o("report"),
            o("-c"),
            p(&cal),
            o("-i"),
            p(&input),
            o("-o"),
            p(&report),
        ],
        vec![o("config"), o("default")],
        vec![o("config"), o("check"), p(&config)],
        vec![o("devices"), o("--config"), p(&config)],
        vec![
            o("status"),
            o("--config"),
            p(&config),
            o("--port"),
            p(&missing),
        ],
        vec![o("--help")],
    ];
    for args in &cases {
        let args: Vec<&std::ffi::OsStr> = args.iter().map(|a| a.as_os_str()).collect();
        let (status, err) = run_with_stdout_closed(&args);
        let read = Command::new(compassd_bin()).args(&args).output().unwrap();
        eprintln!("{args:?}: closed pipe {status:?}, read {:?}", read.status);
        assert!(!err.contains("panicked"), "{args:?}: {err}");
        assert_ne!(status.code(), Some(101), "{args:?}: {err}");
        assert_eq!(status.code(), read.status.code(), "{args:?}: {err}");
        if args[0] == "calibrate" {
            assert!(status.success(), "{args:?}: {err}");
            assert!(
                cal.exists() && json_cal.exists() == (args.len() > 7),
                "{args:?}: the calibration file was not written"
            );
        }
    }
}
