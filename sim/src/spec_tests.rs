//! The module's side of the questions `docs/protocol.md` 1.2 left open (issue 31), each answered in the spec and
//! checked here against the simulator, which emulates the module: the first sequence number of a session
//! (3), a requested STATUS and the periodic one (4.13), a 1.0/1.1 module's error at power-up (4.13), the
//! heading near ±90° pitch (4.12.1), and the condition flags' history while the streams are off (4.12.1).

use compassd_protocol::{
    encode, Decoder, Frame, HeadingFlags, Message, Sample, SampleStatus, StreamCommand,
    StreamControl, StreamSet,
};

use super::*;

type TestResult = Result<(), Box<dyn std::error::Error>>;

fn decode_all(bytes: &[u8]) -> Vec<Frame> {
    let mut d = Decoder::new();
    d.feed(bytes).filter_map(Result::ok).collect()
}

fn sim_of(device: &str, seed: u64) -> Result<Simulator, Box<dyn std::error::Error>> {
    let scenario = Scenario::from_toml_str(&format!("[device]\n{device}"))?;
    Ok(Simulator::new(&SimConfig::new(scenario, seed))?)
}

fn statuses(frames: &[Frame]) -> Vec<&Frame> {
    frames
        .iter()
        .filter(|f| matches!(f.message, Message::Status(_)))
        .collect()
}

/// 4.13: a STATUS asked for with STATUS_REQUEST is an extra one; the periodic STATUS keeps its 10 s period from
/// power-up (it is not restarted).
#[test]
fn a_requested_status_does_not_restart_the_period() -> TestResult {
    let mut sim = sim_of("autostart = false\nprotocol = \"1.2\"", 1)?;
    let boot = decode_all(&sim.tick(3_000_000));
    assert_eq!(statuses(&boot).len(), 1, "the power-up STATUS");
    let asked = decode_all(&sim.handle_bytes(&encode(&Message::StatusRequest, 0x4242)?));
    let named: Vec<_> = statuses(&asked);
    assert_eq!(named.len(), 1);
    assert!(named[0].header.is_reply() && named[0].header.seq == 0x4242);
    // The next periodic STATUS comes at 10 s (power-up + 10 s), not 13 s.
    let until_10 = decode_all(&sim.tick(10_000_000));
    let periodic = statuses(&until_10);
    assert_eq!(periodic.len(), 1, "one periodic STATUS by 10 s");
    assert!(!periodic[0].header.is_reply());
    assert_eq!(statuses(&decode_all(&sim.tick(12_999_999))).len(), 0);
    Ok(())
}

/// 4.13: a 1.0 or 1.1 module reports an error present at power-up (here PARAM_STORE_CORRUPT: a flash file of
/// garbage) in the STATUS it sends at power-up and in every periodic one: `error` is the current condition.
#[test]
fn a_1_1_module_reports_an_error_present_at_power_up() -> TestResult {
    for protocol in ["1.0", "1.1"] {
        let dir = tempfile::tempdir()?;
        let flash = dir.path().join("flash.bin");
        std::fs::write(&flash, [0x5a; 300])?;
        let scenario = Scenario::from_toml_str(&format!(
            "[device]\nautostart = false\nprotocol = \"{protocol}\""
        ))?;
        let mut sim = Simulator::new(&SimConfig {
            flash_path: Some(flash),
            ..SimConfig::new(scenario, 2)
        })?;
        let frames = decode_all(&sim.tick(20_000_000));
        let errors: Vec<_> = statuses(&frames)
            .iter()
            .map(|f| match f.message {
                Message::Status(s) => s.error,
                _ => unreachable!("filtered"),
            })
            .collect();
        assert_eq!(errors.len(), 3, "{protocol}: power-up, 10 s, 20 s");
        assert!(
            errors
                .iter()
                .all(|e| *e == compassd_protocol::DeviceError::ParamStoreCorrupt),
            "{protocol}: {errors:?}"
        );
    }
    Ok(())
}

/// 4.12.1: within 0.5° of ±90° pitch (inclusive) the heading is undefined: HEADING_VALID is clear, but it is
/// not a "no solution" case (5.1): roll, pitch, field and dip are still the solution's (and TILT_LIMIT is set).
#[test]
fn a_heading_within_half_a_degree_of_vertical_is_not_valid_but_is_a_solution() -> TestResult {
    let sim = sim_of("autostart = false", 3)?;
    let scale = f64::from(sim.device_info().accel_counts_per_ms2);
    // 40 µT along y (horizontal at every pitch here): (set − reset) / 2 in counts.
    let mag = (40.0 * f64::from(sim.device_info().mag_counts_per_ut)).round() as i16;
    let sample = |pitch_deg: f64| {
        let g = 9.80665 * scale;
        let (s, c) = pitch_deg.to_radians().sin_cos();
        let accel = [(g * s).round() as i16, 0, (-g * c).round() as i16];
        Sample {
            timestamp_us: 0,
            counter: 0,
            accel_raw: accel,
            mag_set_raw: [0, mag, 0],
            mag_reset_raw: [0, -mag, 0],
            temperature_raw: 2000,
            status: SampleStatus::EMPTY,
        }
    };
    for (pitch, valid) in [(89.3, true), (89.7, false), (90.0, false), (-89.8, false)] {
        let h = sim.heading_without_history(&sample(pitch));
        assert_eq!(
            h.flags.contains(HeadingFlags::HEADING_VALID),
            valid,
            "pitch {pitch}: {h:?}"
        );
        assert!(h.flags.contains(HeadingFlags::TILT_LIMIT), "pitch {pitch}");
        // Still a solution: the pitch and the field are reported.
        assert!(
            (f64::from(h.pitch_raw) / 100.0 - pitch).abs() < 0.05,
            "{pitch}: {h:?}"
        );
        assert!(
            (f64::from(h.field_raw) / 100.0 - 40.0).abs() < 0.5,
            "{pitch}: {h:?}"
        );
    }
    Ok(())
}

/// 4.12.1: the ACCEL_DYNAMIC window and the FIELD_ANOMALY references follow every measured sample, streamed or
/// not: a module whose streams were off for 30 s has the same history as one that streamed.
#[test]
fn the_condition_history_moves_while_the_streams_are_off() -> TestResult {
    let mut streaming = sim_of("autostart = true\nprotocol = \"1.2\"", 4)?;
    let mut quiet = sim_of("autostart = true\nprotocol = \"1.2\"", 4)?;
    let stop = Message::StreamControl(StreamControl {
        command: StreamCommand::Stop,
        streams: StreamSet::EMPTY,
        rate_hz: 0,
    });
    let _ = quiet.tick(0);
    let _ = streaming.tick(0);
    let _ = quiet.handle_bytes(&encode(&stop, 7)?);
    let _ = quiet.tick(30_000_000);
    let _ = streaming.tick(30_000_000);
    assert_eq!(quiet.streams(), StreamSet::EMPTY);
    let (a, b) = (quiet.field_reference(), streaming.field_reference());
    assert!(
        a.is_some(),
        "the references moved while nothing was streamed"
    );
    assert_eq!(a, b);
    let (wa, wb): (Vec<_>, Vec<_>) = (
        quiet.accel_window().collect(),
        streaming.accel_window().collect(),
    );
    assert!(wa.len() > 10, "{}", wa.len());
    assert_eq!(wa, wb);
    Ok(())
}

/// 3: the module emulator sees each host session begin at its own first sequence number (the host's
/// `DeviceLink` draws one from the OS RNG per session; here two clients with distinct draws).
#[test]
fn each_session_starts_at_its_own_sequence_number() -> TestResult {
    let mut sim = sim_of("autostart = false", 5)?;
    let t0 = std::time::Instant::now();
    for first in [0x1D3Au16, 0xF00D] {
        let mut client =
            compassd_protocol::Client::new(compassd_protocol::ClientConfig::default(), first);
        let _ = client.send(Message::DeviceInfoRequest, t0);
        while let Some(bytes) = client.poll_transmit() {
            let _ = sim.handle_bytes(&bytes);
        }
    }
    assert_eq!(sim.handshake_seqs(), &[0x1D3A, 0xF00D]);
    Ok(())
}

/// 3.1: a PARAM_COMMIT resent while the write is in progress is answered NAK `BUSY` naming the resend (header
/// and payload), and the COMMIT_DONE names the first PARAM_COMMIT of the write.
#[test]
fn a_commit_resent_during_the_write_gets_busy_under_its_own_number() -> TestResult {
    use compassd_protocol::{ErrorCode, ParamCommit, ParamId, ParamSet};
    let mut sim = sim_of(
        "autostart = false\nprotocol = \"1.2\"\nflash_write_s = 0.5",
        6,
    )?;
    let _ = sim.tick(0);
    let mut image = *sim.committed();
    image
        .set(ParamId::MAG_BIAS_X, 1.0)
        .map_err(|c| format!("{c:?}"))?;
    let set = Message::ParamSet(ParamSet {
        id: ParamId::MAG_BIAS_X,
        value_bits: 1.0f32.to_bits(),
    });
    let _ = sim.handle_bytes(&encode(&set, 0x7000)?);
    let commit = Message::ParamCommit(ParamCommit {
        image_crc: image.crc32c(),
    });
    assert!(decode_all(&sim.handle_bytes(&encode(&commit, 0x7001)?)).is_empty());
    let busy = decode_all(&sim.handle_bytes(&encode(&commit, 0x7002)?));
    match &busy[..] {
        [f] => {
            assert!(f.header.is_reply() && f.header.seq == 0x7002, "{f:?}");
            assert!(
                matches!(f.message, Message::Nak(n) if n.seq == 0x7002 && n.code == ErrorCode::Busy),
                "{f:?}"
            );
        }
        other => panic!("{other:?}"),
    }
    let done = decode_all(&sim.tick(1_000_000));
    let done: Vec<_> = done
        .iter()
        .filter(|f| matches!(f.message, Message::CommitDone(_)))
        .collect();
    assert_eq!(done.len(), 1);
    assert!(
        done[0].header.is_reply() && done[0].header.seq == 0x7001,
        "{:?}",
        done[0]
    );
    Ok(())
}
