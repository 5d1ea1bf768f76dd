//! Every error a user can meet says what is wrong and what to do.
//!
//! Each test provokes the error the way a user would meet it and checks the message for both halves: the
//! problem (with the file, line, column, key or device) and the remedy. The messages are printed, so
//! `cargo test -p compassd-tests errors -- --nocapture` shows what a user sees.

use std::path::{Path, PathBuf};
use std::time::Duration;

use compassd::live::LiveError;
use compassd_host::link::{DeviceLink, EventReceiver, LinkError};
use compassd_host::transport::{open_serial, TransportError};
use compassd_protocol::{
    encode, Decoder, DeviceInfo, Message, Version, PARAM_COUNT, PARAM_SCHEMA_VERSION,
};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio_util::sync::CancellationToken;

/// Asserts that `message` contains every one of `parts`, and prints it.
fn says(message: &str, parts: &[&str]) {
    eprintln!("message: {message}");
    for part in parts {
        assert!(message.contains(part), "`{message}` does not say `{part}`");
    }
}

/// Whether this process bypasses file permissions (root, or CAP_DAC_OVERRIDE): a mode-000 file opens.
fn bypasses_permissions(dir: &Path) -> bool {
    use std::os::unix::fs::PermissionsExt;
    let probe = dir.join("mode-000");
    std::fs::write(&probe, b"").unwrap();
    std::fs::set_permissions(&probe, std::fs::Permissions::from_mode(0o000)).unwrap();
    std::fs::File::open(&probe).is_ok()
}

fn open_error(path: &Path) -> TransportError {
    match open_serial(path, 115_200) {
        Ok(_) => panic!("{} opened", path.display()),
        Err(e) => e,
    }
}

#[tokio::test]
async fn missing_device_says_plug_it_in_and_how_to_list_devices() {
    let path = PathBuf::from("/dev/compassd-test-no-such-port");
    let e = open_error(&path);
    assert_eq!(e, TransportError::NotFound(path.clone()));
    says(
        &crate::common::chain(&e),
        &[
            "/dev/compassd-test-no-such-port",
            "no such device",
            "plugged in",
            "`compassd devices`",
        ],
    );
    // A missing directory on the way is the same error.
    let e = open_error(Path::new("/nonexistent-dir/ttyUSB0"));
    assert!(matches!(e, TransportError::NotFound(_)), "{e:?}");
}

#[tokio::test]
async fn permission_denied_says_dialout_or_udev_rule() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    let pair = compassd_sim::open_pty_pair().unwrap();
    let path = pair.host_path.clone();
    let before = std::fs::metadata(&path).unwrap().permissions();
    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o000)).unwrap();
    let root = bypasses_permissions(dir.path());
    let result = open_serial(&path, 115_200);
    std::fs::set_permissions(&path, before).unwrap();
    match result {
        Err(e) => {
            assert_eq!(e, TransportError::PermissionDenied(path.clone()));
            says(
                &crate::common::chain(&e),
                &["permission denied", "`dialout` group", "99-compassd.rules"],
            );
        }
        Ok(_) if root => {
            // Root (CAP_DAC_OVERRIDE) opens a mode-000 node, so EACCES cannot be provoked; the classification is
            // private to compassd::transport, so the message is checked on the variant itself.
            eprintln!(
                "skipped the open: running with permission bypass (root), a mode-000 pty opens; checking the message"
            );
            says(
                &TransportError::PermissionDenied(path).to_string(),
                &["permission denied", "`dialout` group", "99-compassd.rules"],
            );
        }
        Ok(_) => panic!("a mode-000 pty opened without root"),
    }
}

const BUSY_PARTS: &[&str] = &[
    "busy",
    "ModemManager",
    "another compassd",
    "stop it and try again",
];

/// The second open of a port compassd holds (TIOCEXCL) is refused, also as root, and the busy message says who
/// may have it. What the refusal is reported as is checked by `busy_port_is_reported_as_busy`.
#[tokio::test]
async fn a_second_open_is_refused_and_the_busy_message_says_who_may_have_it() {
    let pair = compassd_sim::open_pty_pair().unwrap();
    let first = open_serial(&pair.host_path, 115_200).unwrap();
    let e = open_error(&pair.host_path);
    eprintln!("second open: {e}");
    says(
        &TransportError::Busy(pair.host_path.clone()).to_string(),
        BUSY_PARTS,
    );
    drop(first);
}

/// serialport maps the EBUSY of a TIOCEXCL port to `ErrorKind::NoDevice`, and `open_serial` maps `NoDevice` to
/// `NotFound`, so a busy port says "no such device: is the module plugged in?".
#[tokio::test]
async fn busy_port_is_reported_as_busy() {
    let pair = compassd_sim::open_pty_pair().unwrap();
    let first = open_serial(&pair.host_path, 115_200).unwrap();
    let e = open_error(&pair.host_path);
    assert_eq!(e, TransportError::Busy(pair.host_path.clone()));
    says(&crate::common::chain(&e), BUSY_PARTS);
    drop(first);
}

#[test]
fn bad_config_says_file_line_column_key_and_what_is_expected() {
    let text = "[device]\nbaud = 115200\n\n[calibration]\nmin_poses = \"many\"\n";
    let e = compassd_config::parse_with_origin(text, "/etc/compassd/compassd.toml").unwrap_err();
    says(
        &crate::common::chain(&e),
        &["/etc/compassd/compassd.toml:5:13: calibration.min_poses: expected"],
    );
    let e = compassd_config::parse("[device]\nbuad = 9600\n").unwrap_err();
    says(
        &crate::common::chain(&e),
        &["config.toml:2:1: device.buad", "unknown"],
    );
    let e = compassd_config::parse("[device]\nbaud = 300\n").unwrap_err();
    says(
        &crate::common::chain(&e),
        &["config.toml:2:8: device.baud", "1200"],
    );
    let e = compassd_config::parse("[device\n").unwrap_err();
    says(&crate::common::chain(&e), &["config.toml:1:"]);
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nope.toml");
    let e = compassd_config::load(&missing).unwrap_err();
    says(
        &crate::common::chain(&e),
        &["nope.toml", "cannot read config file"],
    );
}

#[test]
fn bad_csv_row_says_file_line_and_column() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("raw.csv");
    std::fs::write(
        &path,
        "t,ax,ay,az,mx,my,mz\n0,0,0,9.8,20,0,40\n0.01,0,oops,9.8,20,0,40\n",
    )
    .unwrap();
    let source = compassd_core::calsetup::FieldSource {
        field_ut: Some(50.0),
        ..Default::default()
    };
    let e = compassd_core::offline::calibrate_recording(&path, &source).unwrap_err();
    says(
        &crate::common::chain(&e),
        &[
            &format!("{}: line 3, column `ay`", path.display()),
            "`oops`",
            "not a finite number",
        ],
    );
    std::fs::write(&path, "time,x,y\n").unwrap();
    let e = compassd_core::offline::calibrate_recording(&path, &source).unwrap_err();
    says(
        &crate::common::chain(&e),
        &["raw.csv", "line 1", "t,ax,ay,az,mx,my,mz"],
    );
}

#[tokio::test]
async fn a_device_that_never_answers_says_check_the_cable() {
    // A pty with nothing behind it: the device end is never read.
    let pair = compassd_sim::open_pty_pair().unwrap();
    let io = open_serial(&pair.host_path, 115_200).unwrap();
    let (mut link, _events) = DeviceLink::new(io, Duration::from_millis(100));
    let e = link.device_info().await.unwrap_err();
    assert!(matches!(e, LinkError::Timeout { .. }), "{e:?}");
    says(
        &crate::common::chain(&e),
        &[
            "did not answer",
            "the device-info request",
            "check the cable",
            "the port",
        ],
    );
    drop(pair);
}

/// A fake module on an in-memory link that answers DEVICE_INFO with `info` and ignores everything else.
fn fake_device(info: DeviceInfo) -> (DeviceLink, EventReceiver) {
    let (host, mut device) = tokio::io::duplex(4096);
    tokio::spawn(async move {
        let mut decoder = Decoder::new();
        let mut buf = [0u8; 512];
        loop {
            let n = match device.read(&mut buf).await {
                Ok(0) | Err(_) => return,
                Ok(n) => n,
            };
            let requests: Vec<u16> = decoder
                .feed(&buf[..n])
                .filter_map(Result::ok)
                .filter(|f| f.message == Message::DeviceInfoRequest)
                .map(|f| f.header.seq)
                .collect();
            for seq in requests {
                let reply = encode(&Message::DeviceInfo(info), seq).unwrap();
                if device.write_all(&reply).await.is_err() {
                    return;
                }
            }
        }
    });
    DeviceLink::new(Box::new(host), Duration::from_millis(500))
}

fn device_info(protocol: Version, schema: u16) -> DeviceInfo {
    crate::common::fake_device_info(protocol, schema, PARAM_COUNT as u16)
}

#[tokio::test]
async fn an_incompatible_module_says_upgrade() {
    let dir = tempfile::tempdir().unwrap();
    let opts = crate::common::live_options(dir.path(), 50.0);
    let cases = [
        (Version::new(2, 0), PARAM_SCHEMA_VERSION, "protocol 2.0"),
        (
            Version::CURRENT,
            PARAM_SCHEMA_VERSION + 1,
            &*format!("schema {}", PARAM_SCHEMA_VERSION + 1),
        ),
    ];
    for (protocol, schema, said) in cases {
        let (mut link, mut events) = fake_device(device_info(protocol, schema));
        let e = compassd::live::calibrate_live(
            &mut link,
            &mut events,
            &opts,
            &CancellationToken::new(),
        )
        .await
        .unwrap_err();
        assert!(matches!(e, LiveError::Incompatible(_)), "{e:?}");
        says(
            &crate::common::chain(&e),
            &[
                "not compatible",
                said,
                "upgrade compassd or the module's firmware",
            ],
        );
        assert!(!opts.output_dir.join("calibration.toml").exists());
    }
}

#[test]
fn a_newer_calibration_file_says_upgrade() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("cal.toml");
    std::fs::write(
        &path,
        "schema = \"compassd-calibration\"\nversion = 2\nnew_section = { x = 1 }\n",
    )
    .unwrap();
    let e = compassd_core::calsetup::load_calibration(&path).unwrap_err();
    says(
        &crate::common::chain(&e),
        &[
            "cal.toml",
            "version 2 is not supported",
            "version 1",
            "upgrade compassd",
        ],
    );
}

#[test]
fn a_relative_calibration_is_refused_for_write_back() {
    let input = Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/handheld.csv");
    // No field given: the calibration is relative.
    let outcome = compassd_core::offline::calibrate_recording(&input, &Default::default()).unwrap();
    assert!(outcome.file.relative_field);
    let e = outcome.file.device_image().unwrap_err();
    says(
        &crate::common::chain(&e),
        &[
            "cannot be written",
            "relative calibration",
            "--field-ut or --lat/--lon",
        ],
    );
}

/// Runs the compassd binary; returns its exit code and stderr.
fn exit_of(args: &[&std::ffi::OsStr]) -> (Option<i32>, String) {
    let out = std::process::Command::new(crate::process::compassd_bin())
        .args(args)
        .env_remove("JOURNAL_STREAM")
        .stdin(std::process::Stdio::null())
        .output()
        .unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// The README's exit-code table, one class at a time, as a script meets it: the code, and a message that says
/// what is wrong. (79 and 80 need a write-back that fails: `writeback.rs` provokes them on the simulator.)
#[test]
fn exit_codes_are_the_readmes_per_class() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let input = Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/handheld.csv");
    let head = std::fs::read_to_string(&input).unwrap();
    let header = head.lines().next().unwrap().to_owned();
    let second = head.lines().nth(1).unwrap().to_owned();
    let write = |name: &str, text: &str| {
        let p = d.join(name);
        std::fs::write(&p, text).unwrap();
        p
    };
    let header_only = write("header-only.csv", &format!("{header}\n"));
    let few = write(
        "few.csv",
        &head
            .lines()
            .take(200)
            .map(|l| format!("{l}\n"))
            .collect::<String>(),
    );
    // The second row with its first magnetometer count made absurd, and the same row cut in its last number.
    let mut fields: Vec<String> = second.split(',').map(str::to_owned).collect();
    fields[4] = "99999999".into();
    let absurd = write("absurd.csv", &format!("{header}\n{}\n", fields.join(",")));
    fields[4] = "1e300".into();
    let absurd300 = write(
        "absurd300.csv",
        &format!("{header}\n{}\n", fields.join(",")),
    );
    let cut = write(
        "cut.csv",
        &format!("{header}\n{second}\n{}", &second[..second.len() - 2]),
    );
    let bad_config = write("bad.toml", "[device]\nbaud = 300\n");
    let cal = d.join("cal.toml");
    let o = |s: &str| std::ffi::OsString::from(s);
    let p = |p: &Path| p.as_os_str().to_owned();
    let calibrate = |i: &Path, out: &Path| {
        vec![
            o("calibrate"),
            o("-i"),
            p(i),
            o("--field-ut"),
            o("50"),
            o("-o"),
            p(out),
        ]
    };
    let cases: Vec<(Vec<std::ffi::OsString>, i32, Vec<&str>)> = vec![
        (calibrate(&input, &cal), 0, vec![]),
        (
            vec![o("calibrate"), o("--no-such-flag")],
            64,
            vec!["--no-such-flag"],
        ),
        (calibrate(&header_only, &d.join("x.toml")), 65, vec!["pose"]),
        (calibrate(&few, &d.join("x.toml")), 65, vec!["pose"]),
        (
            calibrate(&absurd, &d.join("x.toml")),
            65,
            vec!["line 2, column `mx_set`", "99999999", "out of range"],
        ),
        (
            calibrate(&absurd300, &d.join("x.toml")),
            65,
            vec!["line 2, column `mx_set`: 1e300 counts", "out of range"],
        ),
        (
            calibrate(&cut, &d.join("x.toml")),
            65,
            vec!["line 3", "ends inside this row"],
        ),
        (
            calibrate(&d.join("missing.csv"), &d.join("x.toml")),
            66,
            vec!["missing.csv"],
        ),
        (
            vec![o("status"), o("--port"), p(&d.join("compass0"))],
            69,
            vec!["compass0"],
        ),
        (
            calibrate(&input, &d.join("no-dir").join("x.toml")),
            73,
            vec!["no-dir"],
        ),
        (
            vec![o("config"), o("check"), p(&bad_config)],
            78,
            vec!["bad.toml:2:8", "device.baud"],
        ),
    ];
    for (args, code, parts) in &cases {
        let args: Vec<&std::ffi::OsStr> = args.iter().map(|a| a.as_os_str()).collect();
        let (got, err) = exit_of(&args);
        eprintln!("{args:?} → {got:?}: {}", err.lines().last().unwrap_or(""));
        assert_eq!(got, Some(*code), "{args:?}: {err}");
        for part in parts {
            assert!(err.contains(part), "{args:?} does not say `{part}`: {err}");
        }
        assert!(
            !err.contains("turned about one axis"),
            "{args:?}: misdiagnosed: {err}"
        );
    }
    // 77: an input nobody may read (root reads it anyway: then nothing to check).
    if !bypasses_permissions(d) {
        use std::os::unix::fs::PermissionsExt;
        let locked = write("locked.csv", &head);
        std::fs::set_permissions(&locked, std::fs::Permissions::from_mode(0o000)).unwrap();
        let args = calibrate(&locked, &d.join("x.toml"));
        let args: Vec<&std::ffi::OsStr> = args.iter().map(|a| a.as_os_str()).collect();
        let (got, err) = exit_of(&args);
        assert_eq!(got, Some(77), "{err}");
    }
}
