//! The `DeviceLink` driver against the simulator's pure state machine behind an in-memory relay that loses
//! chosen replies (issue 11's cases), and against fake modules that are not compatible. What compassd reports
//! about the committed image is checked against the simulator's flash.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use compassd_host::link::{DeviceLink, EventReceiver};
use compassd_host::writeback::{write_image, WriteError};
use compassd_protocol::{
    encode, frame_crc, Decoder, DeviceInfo, Message, ParamBank, ParamId, ParamImage, Version,
    PARAM_SCHEMA_VERSION,
};
use compassd_sim::{BootImage, DeviceSettings, FlashStore, Scenario, SimConfig, Simulator};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// What the relay does with one frame from the module.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Fate {
    Pass,
    Drop,
}

/// The previous calibration in the flash, and the new one to write.
fn images() -> (ParamImage, ParamImage) {
    let mut previous = ParamImage::factory(1670.0, 15.0);
    previous.set_calibration_id(0x5eed_cafe);
    let mut new = previous;
    new.set_calibration_id(0x0bad_f00d);
    let _ = new.set(ParamId::DECLINATION_DEG, 2.5);
    (previous, new)
}

/// The pure simulator (previous image in its flash at `dir/flash.bin`, streams off) behind an in-memory link,
/// ticked at wall time; `fate` decides every frame it sends.
fn relay(
    dir: &Path,
    flash_write_s: f64,
    timeout: Duration,
    fate: impl FnMut(&Message) -> Fate + Send + 'static,
) -> (DeviceLink, EventReceiver, PathBuf) {
    let flash = dir.join("flash.bin");
    FlashStore::new(&flash).write(&images().0, 1).unwrap();
    let scenario = Scenario {
        device: DeviceSettings {
            autostart: false,
            flash_write_s,
            ..DeviceSettings::default()
        },
        ..Scenario::default()
    };
    relay_scenario(dir, scenario, timeout, fate)
}

/// [`relay`] of any scenario, with the flash at `dir/flash.bin` as it is.
fn relay_scenario(
    dir: &Path,
    scenario: Scenario,
    timeout: Duration,
    mut fate: impl FnMut(&Message) -> Fate + Send + 'static,
) -> (DeviceLink, EventReceiver, PathBuf) {
    let flash = dir.join("flash.bin");
    let mut config = SimConfig::new(scenario, 3);
    config.flash_path = Some(flash.clone());
    let mut sim = Simulator::new(&config).unwrap();
    let (host, mut dev) = tokio::io::duplex(64 * 1024);
    tokio::spawn(async move {
        let start = tokio::time::Instant::now();
        let mut tick = tokio::time::interval(Duration::from_millis(5));
        let mut decoder = Decoder::new();
        let mut buf = vec![0u8; 4096];
        loop {
            let out = tokio::select! {
                r = dev.read(&mut buf) => match r {
                    Ok(0) | Err(_) => return,
                    Ok(n) => sim.handle_bytes(&buf[..n]),
                },
                _ = tick.tick() => sim.tick(start.elapsed().as_micros() as u64),
            };
            let mut pass = Vec::new();
            for f in decoder.feed(&out).filter_map(Result::ok) {
                if fate(&f.message) == Fate::Pass {
                    // As received: version, REPLY flag and sequence (1.2 names the request).
                    pass.extend(f.to_bytes().unwrap());
                }
            }
            if dev.write_all(&pass).await.is_err() {
                return;
            }
        }
    });
    let (link, events) = DeviceLink::new(Box::new(host), timeout);
    (link, events, flash)
}

fn flash_crc(flash: &Path) -> u32 {
    match FlashStore::new(flash).boot() {
        BootImage::Valid { image, .. } => image.crc32c(),
        other => panic!("flash: {other:?}"),
    }
}

fn exit_code(e: WriteError) -> u8 {
    compassd::exit_code::code_for(&anyhow::Error::new(e))
}

/// Issue 11 case 1: every COMMIT_DONE lost. The module committed; compassd finds out and says so.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_commit_done_lost_reports_the_new_calibration_in_force() {
    let dir = tempfile::tempdir().unwrap();
    let (mut link, _ev, flash) = relay(dir.path(), 0.0, Duration::from_millis(100), |m| {
        if matches!(m, Message::CommitDone(_)) {
            Fate::Drop
        } else {
            Fate::Pass
        }
    });
    let new = images().1;
    let w = write_image(&mut link, &new).await.unwrap();
    assert_eq!(w.stored_crc, new.crc32c());
    assert_eq!(w.calibration_id, 0x0bad_f00d);
    assert_eq!(flash_crc(&flash), new.crc32c());
}

/// Issue 11 case 2: a flash write of 0.7 s, with the usual 500 ms reply timeout: the resent commit and
/// anything else meanwhile get BUSY; COMMIT_DONE comes, the read-back confirms.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_slow_flash_write_reports_the_new_calibration_in_force() {
    let dir = tempfile::tempdir().unwrap();
    let (mut link, _ev, flash) = relay(dir.path(), 0.7, Duration::from_millis(500), |_| Fate::Pass);
    let new = images().1;
    let w = write_image(&mut link, &new).await.unwrap();
    assert_eq!(w.stored_crc, new.crc32c());
    assert_eq!(flash_crc(&flash), new.crc32c());
}

/// Issue 11 case 3: COMMIT_DONE OK arrives, then the read-back of the committed bank is lost for a while.
/// compassd does not guess: it asks again and reports the new calibration, which the flash holds.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lost_read_back_reports_the_new_calibration_in_force() {
    let dir = tempfile::tempdir().unwrap();
    let (mut committed, mut to_drop) = (false, 12);
    let (mut link, _ev, flash) = relay(dir.path(), 0.0, Duration::from_millis(100), move |m| {
        match m {
            Message::CommitDone(_) => committed = true,
            Message::ParamValue(v)
                if committed && v.bank == ParamBank::Committed && to_drop > 0 =>
            {
                to_drop -= 1;
                return Fate::Drop;
            }
            _ => {}
        }
        Fate::Pass
    });
    let new = images().1;
    let w = write_image(&mut link, &new).await.unwrap();
    assert_eq!(w.stored_crc, new.crc32c());
    assert_eq!(flash_crc(&flash), new.crc32c());
}

/// The module stops answering after COMMIT_DONE: compassd does not claim either calibration (exit 80), and
/// tells the user how to find out.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_module_that_goes_silent_after_the_commit_is_unknown() {
    let dir = tempfile::tempdir().unwrap();
    let mut silent = false;
    let (mut link, _ev, flash) = relay(dir.path(), 0.0, Duration::from_millis(20), move |m| {
        if matches!(m, Message::CommitDone(_)) {
            silent = true;
        }
        if silent {
            Fate::Drop
        } else {
            Fate::Pass
        }
    });
    let new = images().1;
    let e = write_image(&mut link, &new)
        .await
        .unwrap_err()
        .on_port("/dev/ttyACM0");
    let text = e.to_string();
    assert!(matches!(e, WriteError::Unknown { .. }), "{text}");
    assert!(
        text.contains("compassd status --port /dev/ttyACM0"),
        "{text}"
    );
    assert_eq!(exit_code(e), compassd::exit::UNKNOWN_IN_FORCE);
    // The truth it did not claim.
    assert_eq!(flash_crc(&flash), new.crc32c());
}

/// Every PARAM_SET's ACK lost: nothing was committed; compassd read the previous image back (exit 79).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failed_staging_reports_the_previous_calibration_verified() {
    let dir = tempfile::tempdir().unwrap();
    let (mut link, _ev, flash) = relay(dir.path(), 0.0, Duration::from_millis(20), |m| match m {
        Message::Ack(a) if a.msg_type == 0x30 => Fate::Drop,
        _ => Fate::Pass,
    });
    let (previous, new) = images();
    let e = write_image(&mut link, &new).await.unwrap_err();
    let text = e.to_string();
    assert!(
        matches!(e, WriteError::PreviousInForce { crc, .. } if crc == previous.crc32c()),
        "{text}"
    );
    assert!(
        text.contains("previous calibration is in force (verified"),
        "{text}"
    );
    assert_eq!(exit_code(e), compassd::exit::PREVIOUS_IN_FORCE);
    assert_eq!(flash_crc(&flash), previous.crc32c());
}

/// The previous image in the flash, the simulator speaking `protocol` with the link faults `faults`.
fn relay_faulty(dir: &Path, protocol: &str, faults: &str) -> (DeviceLink, EventReceiver, PathBuf) {
    let flash = dir.join("flash.bin");
    FlashStore::new(&flash).write(&images().0, 1).unwrap();
    let text =
        format!("[device]\nautostart = false\nprotocol = \"{protocol}\"\n[faults]\n{faults}");
    let scenario = Scenario::from_toml_str(&text).unwrap();
    relay_scenario(dir, scenario, Duration::from_millis(200), |_| Fate::Pass)
}

/// Issue 22, item 1: a link that replays every PARAM_VALUE after COMMIT_DONE (a buffering bridge). compassd
/// said "the previous calibration is in force (verified)", exit 79, with the new image in the flash. Now: the
/// new calibration, verified, against a 1.2 module (the replays name old requests) and a 1.1 one (the
/// contradiction is seen and the bank read again).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_replaying_link_after_the_commit_reports_the_new_calibration() {
    for protocol in ["1.2", "1.1"] {
        let dir = tempfile::tempdir().unwrap();
        let (mut link, _ev, flash) =
            relay_faulty(dir.path(), protocol, "replay_after_commit = true");
        let info = link.device_info_compatible().await.unwrap();
        assert_eq!(info.protocol_version.to_string(), protocol);
        let new = images().1;
        let w = write_image(&mut link, &new)
            .await
            .unwrap_or_else(|e| panic!("{protocol}: {e} (exit {})", exit_code(e.clone())));
        assert_eq!(w.stored_crc, new.crc32c(), "{protocol}");
        assert_eq!(flash_crc(&flash), new.crc32c(), "{protocol}");
    }
}

/// Issue 22, item 2: late copies of earlier PARAM_VALUEs during the read-back. compassd said "neither the new
/// one nor the previous one", exit 80, about a flash that held the new image.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn late_copies_during_the_read_back_are_no_false_statement() {
    for protocol in ["1.2", "1.1"] {
        let dir = tempfile::tempdir().unwrap();
        let (mut link, _ev, flash) = relay_faulty(dir.path(), protocol, "stale_reply_rate = 0.1");
        link.device_info_compatible().await.unwrap();
        let new = images().1;
        match write_image(&mut link, &new).await {
            Ok(w) => assert_eq!(w.stored_crc, new.crc32c(), "{protocol}"),
            // Never a claim the flash contradicts: only "unknown" may stand instead.
            Err(e @ WriteError::Unknown { .. }) => {
                assert!(!e.to_string().contains("neither"), "{protocol}: {e}")
            }
            Err(e) => panic!("{protocol}: {e}"),
        }
        assert_eq!(flash_crc(&flash), new.crc32c(), "{protocol}");
    }
}

/// Issue 22, item 5: a module whose store is corrupt (factory values, PARAM_STORE_CORRUPT) and that sends no
/// STATUS while connected (every hour here): `status --port` asks it (protocol 1.2) and says so; of a 1.1
/// module it says the error is unknown rather than implying there is none.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn status_port_always_knows_the_device_error_of_a_1_2_module() {
    for protocol in ["1.2", "1.1"] {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("flash.bin"), [0x5a; 300]).unwrap();
        let text = format!(
            "[device]\nautostart = false\nstatus_interval_s = 3600\nprotocol = \"{protocol}\"\n"
        );
        let scenario = Scenario::from_toml_str(&text).unwrap();
        let (mut link, mut events, _flash) =
            relay_scenario(dir.path(), scenario, Duration::from_millis(200), move |m| {
                // The power-up STATUS is lost: nothing tells the host unless it asks.
                if matches!(m, Message::Status(_)) && protocol == "1.1" {
                    Fate::Drop
                } else {
                    Fate::Pass
                }
            });
        let text = compassd::module_status(&mut link, &mut events, "sim", false)
            .await
            .unwrap();
        assert!(text.contains("calibration id 00000000"), "{text}");
        if protocol == "1.2" {
            assert!(text.contains("error ParamStoreCorrupt"), "{text}");
            assert!(text.contains("parameter store is corrupt"), "{text}");
        } else {
            assert!(text.contains("error unknown"), "{text}");
        }
        let json = compassd::module_status(&mut link, &mut events, "sim", true)
            .await
            .unwrap();
        let v: serde_json::Value = serde_json::from_str(&json).unwrap();
        assert_eq!(v["device_status_asked"], protocol == "1.2", "{json}");
        if protocol == "1.2" {
            assert_eq!(v["device_error"], "ParamStoreCorrupt", "{json}");
        }
    }
}

/// `compassd status` prints the committed CRC-32C that the simulator's flash holds.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn status_prints_the_committed_crc_the_flash_holds() {
    let dir = tempfile::tempdir().unwrap();
    let (mut link, mut events, flash) =
        relay(dir.path(), 0.0, Duration::from_millis(200), |_| Fate::Pass);
    let crc = flash_crc(&flash);
    let text = compassd::module_status(&mut link, &mut events, "sim", false)
        .await
        .unwrap();
    assert!(text.contains(&format!("CRC-32C {crc:08x}")), "{text}");
    assert!(text.contains("calibration id 5eedcafe"), "{text}");
    assert!(text.contains("Hz"), "{text}");
    let json = compassd::module_status(&mut link, &mut events, "sim", true)
        .await
        .unwrap();
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert_eq!(v["committed_crc32c"], format!("{crc:08x}"));
}

/// A fake module on a pty that answers DEVICE_INFO with `info` (in frames of major `header_major`) and
/// counts (DEVICE_INFO requests, other commands). The returned file keeps the pty's slave open.
fn fake_on_pty(
    info: DeviceInfo,
    header_major: u8,
) -> (std::fs::File, PathBuf, Arc<Mutex<(u32, u32)>>) {
    let pair = compassd_sim::open_pty_pair().unwrap();
    let counts = Arc::new(Mutex::new((0u32, 0u32)));
    let c = counts.clone();
    let (mut rd, mut wr) = tokio::io::split(pair.device);
    tokio::spawn(async move {
        let mut decoder = Decoder::new();
        let mut buf = [0u8; 512];
        loop {
            let n = match rd.read(&mut buf).await {
                // No host has the slave open: wait for one.
                Ok(0) => {
                    tokio::time::sleep(Duration::from_millis(5)).await;
                    continue;
                }
                Err(_) => return,
                Ok(n) => n,
            };
            let frames: Vec<_> = decoder.feed(&buf[..n]).filter_map(Result::ok).collect();
            for f in frames {
                if f.message != Message::DeviceInfoRequest {
                    c.lock().unwrap().1 += 1;
                    continue;
                }
                c.lock().unwrap().0 += 1;
                let mut reply = encode(&Message::DeviceInfo(info), f.header.seq).unwrap();
                if header_major != Version::CURRENT.major() {
                    reply[2] = header_major << 4;
                    let n = reply.len();
                    let crc = frame_crc(&reply[2..n - 2]).to_le_bytes();
                    reply[n - 2..].copy_from_slice(&crc);
                }
                if wr.write_all(&reply).await.is_err() {
                    return;
                }
            }
        }
    });
    (pair.keepalive, pair.host_path, counts)
}

/// `record` against a module reporting protocol 2.0, schema 2, 27 parameters, or answering in 2.0 frames:
/// a clear error, exit code 69 (unavailable), no CSV, and nothing sent but DEVICE_INFO_REQUEST.
#[test]
fn record_refuses_an_incompatible_module() {
    let cases = [
        (
            crate::common::fake_device_info(Version::new(2, 0), PARAM_SCHEMA_VERSION, 26),
            1,
            "protocol 2.0",
        ),
        (
            crate::common::fake_device_info(Version::CURRENT, 2, 26),
            1,
            "schema 2",
        ),
        (
            crate::common::fake_device_info(Version::CURRENT, 1, 27),
            1,
            "27 parameters",
        ),
        (
            crate::common::fake_device_info(Version::CURRENT, 1, 26),
            2,
            "protocol 2.0",
        ),
    ];
    let rt = tokio::runtime::Runtime::new().unwrap();
    for (info, header_major, said) in cases {
        let dir = tempfile::tempdir().unwrap();
        let (_keep, path, counts) = rt.block_on(async { fake_on_pty(info, header_major) });
        let out = dir.path().join("raw.csv");
        let cli = <compassd::Cli as clap::Parser>::try_parse_from([
            "compassd",
            "record",
            "--port",
            path.to_str().unwrap(),
            "-o",
            out.to_str().unwrap(),
            "--seconds",
            "1",
        ])
        .unwrap();
        let e = compassd::run_cli(cli).unwrap_err();
        let text = format!("{e:#}");
        assert!(
            text.contains("not compatible") || text.contains("does not speak"),
            "{text}"
        );
        assert!(text.contains(said), "{said}: {text}");
        assert!(text.contains("upgrade compassd"), "{text}");
        assert_eq!(
            compassd::exit_code::code_for(&e),
            compassd::exit::UNAVAILABLE,
            "{text}"
        );
        assert!(!out.exists());
        assert_eq!(
            counts.lock().unwrap().1,
            0,
            "a command other than DEVICE_INFO was sent"
        );
    }
}

/// Log lines, captured.
#[derive(Clone, Default)]
struct Captured(Arc<Mutex<Vec<u8>>>);

impl std::io::Write for Captured {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(buf);
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

/// `run` against a module with parameter schema 2: it keeps polling DEVICE_INFO (and sends nothing else),
/// and says so in one log line, not one per poll.
#[test]
fn run_waits_for_an_incompatible_module_with_one_log_line() {
    let logs = Captured::default();
    let writer = logs.clone();
    let subscriber = tracing_subscriber::fmt()
        .with_writer(move || writer.clone())
        .with_ansi(false)
        .with_max_level(tracing::Level::INFO)
        .finish();
    let _guard = tracing::subscriber::set_default(subscriber);
    // One thread: every task logs through the subscriber set above.
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let dir = tempfile::tempdir().unwrap();
    rt.block_on(async {
        let (_keep, path, counts) =
            fake_on_pty(crate::common::fake_device_info(Version::CURRENT, 2, 26), 1);
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap();
        let mut config = compassd_config::Config::default();
        config.device.port = Some(path.clone());
        config.device.reconnect_initial_ms = 20;
        config.device.reconnect_max_ms = 100;
        config.output.nmea_tcp = Some(port);
        config.service.state_dir = dir.path().join("state");
        let shutdown = tokio_util::sync::CancellationToken::new();
        let spec = compassd_host::transport::TransportSpec::Serial {
            path,
            baud: 115_200,
        };
        let service = tokio::spawn(compassd::service::serve_heading(
            spec,
            config,
            None,
            shutdown.clone(),
        ));
        tokio::time::sleep(Duration::from_millis(1500)).await;
        shutdown.cancel();
        let _ = service.await;
        let (infos, others) = *counts.lock().unwrap();
        assert!(infos >= 4, "it must keep polling DEVICE_INFO: {infos}");
        assert_eq!(others, 0, "a command other than DEVICE_INFO was sent");
    });
    let text = String::from_utf8_lossy(&logs.0.lock().unwrap()).into_owned();
    assert_eq!(text.matches("incompatible module").count(), 1, "{text}");
    assert!(text.contains("schema 2"), "{text}");
}

/// A failed write's error chain names the verdict once (issue 11 item 10: no cause printed twice).
#[test]
fn a_failed_write_says_its_verdict_once() {
    let e = compassd::live::LiveError::Write(Box::new(compassd::live::WriteFailed {
        error: WriteError::PreviousInForce {
            crc: 0x1234_5678,
            calibration_id: 1,
            why: compassd_protocol::WriteFailure::Commit {
                error: compassd_protocol::RequestError::NoReply {
                    attempts: 10,
                    heard: compassd_protocol::LinkFaults::default(),
                },
            },
            link: compassd_protocol::LinkFaults::default(),
        },
        outcome: dummy_outcome(),
    }));
    let e = anyhow::Error::new(e);
    let text = format!("{e:#}");
    assert_eq!(
        text.matches("previous calibration is in force").count(),
        1,
        "{text}"
    );
    assert_eq!(
        compassd::exit_code::code_for(&e),
        compassd::exit::PREVIOUS_IN_FORCE
    );
}

fn dummy_outcome() -> compassd::LiveOutcome {
    let input = Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/handheld.csv");
    let source = compassd_core::calsetup::FieldSource {
        field_ut: Some(50.0),
        ..Default::default()
    };
    let o = compassd_core::offline::calibrate_recording(&input, &source).unwrap();
    compassd::LiveOutcome {
        file: o.file,
        calibration: o.calibration,
        stop_rule_met: true,
        detector: compassd_model::pose::DetectorStats::default(),
        write: None,
        elapsed_s: o.duration_s,
        samples: o.rows,
        device: crate::common::fake_device_info(Version::CURRENT, 1, 26),
    }
}

/// One host session against a shared simulated module, through a link that records the module's replies
/// (`playing` false) or plays the recorded ones back, each ahead of the module's own reply (`playing` true): a
/// buffering adapter or relay that delivers an earlier session's replies into this one.
fn replaying_session(
    sim: Arc<Mutex<Simulator>>,
    recorded: Arc<Mutex<std::collections::VecDeque<Vec<u8>>>>,
    playing: bool,
    start: tokio::time::Instant,
) -> (DeviceLink, EventReceiver) {
    let (host, mut dev) = tokio::io::duplex(64 * 1024);
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_millis(5));
        let mut buf = vec![0u8; 4096];
        loop {
            let (reply, streamed) = tokio::select! {
                r = dev.read(&mut buf) => match r {
                    Ok(0) | Err(_) => return,
                    Ok(n) => (sim.lock().unwrap().handle_bytes(&buf[..n]), Vec::new()),
                },
                _ = tick.tick() => (Vec::new(), sim.lock().unwrap().tick(start.elapsed().as_micros() as u64)),
            };
            let mut out = streamed;
            if !reply.is_empty() {
                let mut recorded = recorded.lock().unwrap();
                if playing {
                    out.extend(recorded.pop_front().unwrap_or_default());
                } else {
                    recorded.push_back(reply.clone());
                }
            }
            out.extend(reply);
            if dev.write_all(&out).await.is_err() {
                return;
            }
        }
    });
    DeviceLink::new(Box::new(host), Duration::from_millis(100))
}

/// Issue 31: the replies of an earlier session, recorded by a link and played back ahead of the module's own
/// in the next one, never produce a false verdict, on 1.2, 1.1 and 1.0 modules: "verified" (new, exit 0, or
/// previous, 79) is what the flash holds, or the verdict is "unknown" (80). Each `DeviceLink` draws its first
/// sequence number from the OS RNG. Before, every session began at 1, and on a 1.2 module this relay made
/// compassd exit 80 "neither the new one nor the previous one" while the flash held the previous image
/// (`compassd-sim` `link_tests::the_relay_fools_sessions_that_share_their_sequence_numbers`).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn replies_replayed_from_an_earlier_session_give_no_false_verdict() {
    let (previous, new) = images();
    let mut other = new;
    other.set_calibration_id(0x0bad_0002);
    let _ = other.set(ParamId::mag_bias(1), 7.5);
    for protocol in ["1.2", "1.1", "1.0"] {
        let dir = tempfile::tempdir().unwrap();
        let flash = dir.path().join("flash.bin");
        FlashStore::new(&flash).write(&previous, 1).unwrap();
        let scenario = Scenario::from_toml_str(&format!(
            "[device]\nautostart = false\nprotocol = \"{protocol}\"\n"
        ))
        .unwrap();
        let mut config = SimConfig::new(scenario, 3);
        config.flash_path = Some(flash.clone());
        let sim = Arc::new(Mutex::new(Simulator::new(&config).unwrap()));
        let recorded = Arc::new(Mutex::new(std::collections::VecDeque::new()));
        let start = tokio::time::Instant::now();
        let (mut link, _ev) = replaying_session(sim.clone(), recorded.clone(), false, start);
        link.device_info_compatible().await.unwrap();
        let first = write_image(&mut link, &new).await.unwrap();
        assert_eq!(
            first.stored_crc,
            new.crc32c(),
            "{protocol}: the recording session"
        );
        link.close().await;
        let played_before = recorded.lock().unwrap().len();
        assert!(
            played_before > 80,
            "{protocol}: {played_before} replies recorded"
        );
        let (mut link, _ev) = replaying_session(sim.clone(), recorded.clone(), true, start);
        let verdict = match link.device_info_compatible().await {
            Ok(_) => Some(write_image(&mut link, &other).await),
            // A handshake that never accepts a reply writes nothing: no claim.
            Err(e) => {
                eprintln!("{protocol}: handshake: {e}");
                None
            }
        };
        link.close().await;
        let held = flash_crc(&flash);
        match verdict {
            Some(Ok(v)) => {
                eprintln!(
                    "{protocol}: verified {:08x}; {:?}",
                    v.stored_crc,
                    v.link_warning()
                );
                assert_eq!(
                    v.stored_crc, held,
                    "{protocol}: verified, but the flash holds another"
                );
                assert_eq!(held, other.crc32c(), "{protocol}");
            }
            Some(Err(e @ WriteError::PreviousInForce { crc, .. })) => {
                assert_eq!(crc, held, "{protocol}: {e}");
                assert_eq!(exit_code(e), 79);
            }
            Some(Err(e @ WriteError::Unknown { .. })) => {
                let text = e.to_string();
                // An "unknown" that names an image must name the one the flash holds.
                assert!(
                    !text.contains("neither") || text.contains(&format!("{held:08x}")),
                    "{protocol}: {text}"
                );
                eprintln!("{protocol}: {text}");
                assert_eq!(exit_code(e), 80);
            }
            None => {}
        }
        assert!(
            recorded.lock().unwrap().len() < played_before,
            "{protocol}: the relay played nothing back"
        );
    }
}
