//! Simulator tests: the state machine directly, then the whole device on a real pty pair, as a host sees
//! it. No fixed sleeps: every wait is for data, bounded by a timeout.

use std::collections::{HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::time::Duration;

use compassd_model::heading::heading_difference_deg;
use compassd_protocol::{
    encode, frame_crc, Ack, Decoder, ErrorCode, FactoryReset, Frame, Heading, HeadingFlags,
    Message, Nak, ParamBank, ParamCommit, ParamGet, ParamId, ParamImage, ParamSet, SampleStatus,
    StreamCommand, StreamControl, StreamSet, Version, MAX_FRAME_LEN,
};
use compassd_truth::{MotionScript, Station, TruthModule};
use nalgebra::Matrix3;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio_serial::SerialPortBuilderExt;
use tokio_util::sync::CancellationToken;

use super::*;

type TestResult = Result<(), Box<dyn std::error::Error>>;

/// Upper bound of any single wait in the pty tests.
const WAIT: Duration = Duration::from_secs(20);

fn decode_all(bytes: &[u8]) -> Vec<Frame> {
    let mut d = Decoder::new();
    let frames: Vec<_> = d.feed(bytes).filter_map(Result::ok).collect();
    assert_eq!(d.stats().errors(), 0, "device sent a bad frame");
    frames
}

fn cmd(msg: &Message, seq: u16) -> Vec<u8> {
    encode(msg, seq).unwrap_or_default()
}

fn sim_with(scenario: Scenario) -> Result<Simulator, SimError> {
    Simulator::new(&SimConfig::new(scenario, 5))
}

/// The parameters that exactly undo the truth module's errors: `C_a = (S·T)⁻¹`, `C_m = Rᵀ·(S·T)⁻¹` with
/// the effective (iron-folded) magnetometer parameters, as `calibrate::Corrector` builds them.
fn true_image(module: &TruthModule, factory: &ParamImage) -> Result<ParamImage, String> {
    let acc = module.effective_accel();
    let ca = acc.correction().ok_or("singular accel")?;
    let (mag, rot) = module.effective_mag().ok_or("no effective mag")?;
    let cm: Matrix3<f64> = rot.transpose() * mag.correction().ok_or("singular mag")?;
    let mut img = *factory;
    let e = |e: ErrorCode| format!("{e:?}");
    for i in 0..3u16 {
        let k = usize::from(i);
        img.set(ParamId::accel_bias(i), acc.bias[k] as f32)
            .map_err(e)?;
        img.set(ParamId::mag_bias(i), mag.bias[k] as f32)
            .map_err(e)?;
        for j in 0..3u16 {
            let l = usize::from(j);
            img.set(ParamId::accel_matrix(i, j), ca[(k, l)] as f32)
                .map_err(e)?;
            img.set(ParamId::mag_matrix(i, j), cm[(k, l)] as f32)
                .map_err(e)?;
        }
    }
    img.set(
        ParamId::DECLINATION_DEG,
        module.environment.declination_deg as f32,
    )
    .map_err(e)?;
    img.set_calibration_id(42);
    Ok(img)
}

// ---------------------------------------------------------------------------------------------------
// State machine, no I/O.

#[test]
fn streams_samples_with_consecutive_counters_and_decimated_headings() -> TestResult {
    let mut sim = sim_with(Scenario::default())?;
    let frames = decode_all(&sim.tick(999_999));
    let samples: Vec<_> = frames
        .iter()
        .filter_map(|f| match &f.message {
            Message::Sample(s) => Some(*s),
            _ => None,
        })
        .collect();
    assert_eq!(samples.len(), 100);
    for (i, s) in samples.iter().enumerate() {
        assert_eq!(s.counter, i as u32);
        assert_eq!(s.timestamp_us, i as u32 * 10_000);
        assert!(!s.status.contains(SampleStatus::CALIBRATION_VALID));
    }
    let headings = frames
        .iter()
        .filter(|f| matches!(f.message, Message::Heading(_)))
        .count();
    assert_eq!(headings, 10);
    assert!(matches!(
        frames.first().map(|f| &f.message),
        Some(Message::Status(_))
    ));
    // Sequence numbers increase by one per frame.
    for w in frames.windows(2) {
        assert_eq!(w[1].header.seq, w[0].header.seq.wrapping_add(1));
    }
    // STREAM_CONTROL: 50 Hz, samples only; then an unsupported rate; then stop.
    let start = Message::StreamControl(StreamControl {
        command: StreamCommand::Start,
        streams: StreamSet::SAMPLE,
        rate_hz: 50,
    });
    let r = decode_all(&sim.handle_bytes(&cmd(&start, 9)));
    assert!(matches!(r[0].message, Message::Ack(a) if a.seq == 9 && a.msg_type == 0x20));
    let frames = decode_all(&sim.tick(1_999_999));
    let samples: Vec<_> = frames
        .iter()
        .filter_map(|f| match &f.message {
            Message::Sample(s) => Some(*s),
            _ => None,
        })
        .collect();
    assert_eq!(samples.len(), 50);
    assert!(frames
        .iter()
        .all(|f| !matches!(f.message, Message::Heading(_))));
    assert_eq!(samples[0].counter, 100);
    assert_eq!(samples[1].timestamp_us - samples[0].timestamp_us, 20_000);
    let bad = Message::StreamControl(StreamControl {
        command: StreamCommand::Start,
        streams: StreamSet::SAMPLE,
        rate_hz: 5000,
    });
    let r = decode_all(&sim.handle_bytes(&cmd(&bad, 10)));
    assert!(matches!(r[0].message, Message::Nak(n) if n.code == ErrorCode::InvalidArgument));
    let stop = Message::StreamControl(StreamControl {
        command: StreamCommand::Stop,
        streams: StreamSet::EMPTY,
        rate_hz: 0,
    });
    decode_all(&sim.handle_bytes(&cmd(&stop, 11)));
    let frames = decode_all(&sim.tick(30_000_000));
    assert!(frames
        .iter()
        .all(|f| matches!(f.message, Message::Status(_))));
    assert_eq!(frames.len(), 3, "STATUS every 10 s while stopped");
    Ok(())
}

#[test]
fn answers_unknown_and_malformed_frames_and_counts_bad_crc() -> TestResult {
    let mut sim = sim_with(Scenario::default())?;
    sim.tick(0);
    let unknown = Message::Unknown {
        msg_type: 0x7E,
        payload: vec![1, 2, 3],
    };
    let r = decode_all(&sim.handle_bytes(&cmd(&unknown, 77)));
    assert!(matches!(r[0].message,
        Message::Nak(n) if n.msg_type == 0x7E && n.seq == 77 && n.code == ErrorCode::UnknownMessage));
    // A PARAM_SET with a 2-byte payload: CRC-valid, too short.
    let short = Message::Unknown {
        msg_type: 0x30,
        payload: vec![1, 2],
    };
    let r = decode_all(&sim.handle_bytes(&cmd(&short, 300)));
    assert!(matches!(r[0].message,
        Message::Nak(n) if n.msg_type == 0x30 && n.seq == 300 && n.code == ErrorCode::MalformedPayload));
    // A corrupted DEVICE_INFO_REQUEST is not answered, only counted.
    let mut bad = cmd(&Message::DeviceInfoRequest, 5);
    if let Some(b) = bad.last_mut() {
        *b ^= 0xFF;
    }
    assert!(sim.handle_bytes(&bad).is_empty());
    let st = sim.status();
    assert_eq!(
        (st.rx_bad_crc, st.rx_framing_errors, st.rx_frames_ok),
        (1, 1, 1)
    );
    let r = decode_all(&sim.handle_bytes(&cmd(&Message::DeviceInfoRequest, 6)));
    let Message::DeviceInfo(info) = &r[0].message else {
        return Err("no DEVICE_INFO".into());
    };
    assert!(info.is_compatible());
    assert_eq!(info.model_str(), Some("AMRC-3-SIM"));
    Ok(())
}

#[test]
fn backpressure_drops_and_flags_samples() -> TestResult {
    let mut sim = sim_with(Scenario::default())?;
    let frames = decode_all(&sim.tick_with_budget(1_000_000, 41 * 20));
    assert!(
        frames
            .iter()
            .filter(|f| matches!(f.message, Message::Sample(_)))
            .count()
            <= 20
    );
    assert!(sim.status().samples_dropped >= 70);
    let frames = decode_all(&sim.tick(1_010_000));
    let flagged = frames.iter().any(|f| {
        matches!(&f.message, Message::Sample(s) if s.status.contains(SampleStatus::SAMPLES_DROPPED))
    });
    assert!(flagged);
    Ok(())
}

#[test]
fn every_scenario_file_loads() -> TestResult {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir)? {
        let path = entry?.path();
        if path.extension().is_some_and(|e| e == "toml") {
            let scenario = Scenario::load(&path)?;
            let lossy = scenario.faults.corrupts_bytes();
            let mut sim = sim_with(scenario)?;
            let bytes = sim.tick(2_000_000);
            let frames = if lossy {
                Decoder::new().feed(&bytes).filter_map(Result::ok).collect()
            } else {
                decode_all(&bytes)
            };
            assert!(
                frames
                    .iter()
                    .any(|f| matches!(f.message, Message::Sample(_))),
                "{}",
                path.display()
            );
            n += 1;
        }
    }
    assert!(n >= 8, "expected the eight documented scenarios, found {n}");
    Ok(())
}

#[test]
fn scenario_rejects_unknown_fields_with_their_path() {
    let e = Scenario::from_toml_str("[device]\nrate = 10\n")
        .err()
        .map(|e| e.to_string());
    assert!(e.is_some_and(|e| e.contains("rate")));
    let e = Scenario::from_toml_str("[module]\nrandom_seed = 3\nnoise = 1\n")
        .err()
        .map(|e| e.to_string());
    assert!(e.is_some_and(|e| e.contains("noise")));
    let mut explicit =
        toml::Value::try_from(TruthModule::ideal()).unwrap_or(toml::Value::Integer(0));
    if let Some(env) = explicit
        .get_mut("environment")
        .and_then(|v| v.as_table_mut())
    {
        env.insert("fieldut".into(), toml::Value::Float(3.0));
    }
    let mut root = toml::Table::new();
    root.insert("module".into(), explicit);
    let e = Scenario::from_toml_str(&toml::to_string(&root).unwrap_or_default())
        .err()
        .map(|e| e.to_string());
    assert!(
        e.is_some_and(|e| e.contains("module.environment.fieldut")),
        "explicit module typo"
    );
    assert!(Scenario::from_toml_str("[motion]\nkind = \"hand_held\"\nposes = 0\n").is_err());
}

// ---------------------------------------------------------------------------------------------------
// On a real pty.

/// A minimal host on the pty slave path.
struct Host {
    port: tokio_serial::SerialStream,
    decoder: Decoder,
    queue: VecDeque<Frame>,
    seq: u16,
}

impl Host {
    fn open(path: &Path) -> Result<Self, Box<dyn std::error::Error>> {
        let port = tokio_serial::new(path.to_string_lossy(), 115_200).open_native_async()?;
        Ok(Self {
            port,
            decoder: Decoder::new(),
            queue: VecDeque::new(),
            seq: 1000,
        })
    }

    async fn next_frame(&mut self) -> Result<Frame, Box<dyn std::error::Error>> {
        let mut buf = vec![0u8; 2 * MAX_FRAME_LEN];
        loop {
            if let Some(f) = self.queue.pop_front() {
                return Ok(f);
            }
            let n = tokio::time::timeout(WAIT, self.port.read(&mut buf)).await??;
            for item in self.decoder.feed(buf.get(..n).unwrap_or_default()) {
                self.queue.push_back(item?);
            }
        }
    }

    async fn send(&mut self, msg: &Message) -> Result<u16, Box<dyn std::error::Error>> {
        self.seq = self.seq.wrapping_add(1);
        self.port.write_all(&encode(msg, self.seq)?).await?;
        Ok(self.seq)
    }

    /// Sends a command and returns its reply (ACK/NAK echoing the sequence, or the typed reply), keeping
    /// the stream frames received meanwhile in `seen`.
    async fn request(
        &mut self,
        msg: &Message,
        seen: &mut Vec<Frame>,
    ) -> Result<Message, Box<dyn std::error::Error>> {
        let seq = self.send(msg).await?;
        loop {
            let f = self.next_frame().await?;
            match &f.message {
                Message::Ack(a) if a.seq == seq => return Ok(f.message),
                Message::Nak(n) if n.seq == seq => return Ok(f.message),
                Message::DeviceInfo(_) | Message::ParamValue(_) | Message::CommitDone(_) => {
                    return Ok(f.message)
                }
                _ => seen.push(f),
            }
        }
    }

    async fn ack(&mut self, msg: &Message) -> Result<(), Box<dyn std::error::Error>> {
        match self.request(msg, &mut Vec::new()).await? {
            Message::Ack(_) => Ok(()),
            other => Err(format!("expected ACK for {msg:?}, got {other:?}").into()),
        }
    }

    /// Frames until `n` of them satisfy `pred`.
    async fn collect(
        &mut self,
        n: usize,
        pred: impl Fn(&Frame) -> bool,
    ) -> Result<Vec<Frame>, Box<dyn std::error::Error>> {
        let mut out = Vec::new();
        while out.len() < n {
            let f = self.next_frame().await?;
            if pred(&f) {
                out.push(f);
            }
        }
        Ok(out)
    }
}

fn is_sample(f: &Frame) -> bool {
    matches!(f.message, Message::Sample(_))
}

async fn start_sim(
    config: SimConfig,
) -> Result<(SimHandle, CancellationToken, Host), Box<dyn std::error::Error>> {
    let token = CancellationToken::new();
    let handle = run_on_pty(config, token.clone()).await?;
    let host = Host::open(&handle.device_path())?;
    Ok((handle, token, host))
}

fn fast(scenario: Scenario, speed: f64) -> SimConfig {
    SimConfig {
        speed,
        ..SimConfig::new(scenario, 11)
    }
}

#[tokio::test]
async fn pty_device_info_round_trip_and_unknown_type() -> TestResult {
    let (handle, token, mut host) = start_sim(fast(Scenario::default(), 10.0)).await?;
    let reply = host
        .request(&Message::DeviceInfoRequest, &mut Vec::new())
        .await?;
    let Message::DeviceInfo(info) = reply else {
        return Err(format!("got {reply:?}").into());
    };
    assert!(info.is_compatible());
    assert_eq!(info.param_count, 26);
    assert_eq!(info.serial, 0x00C0_FFEE);
    let unknown = Message::Unknown {
        msg_type: 0x7E,
        payload: vec![],
    };
    let reply = host.request(&unknown, &mut Vec::new()).await?;
    assert!(matches!(reply, Message::Nak(n) if n.code == ErrorCode::UnknownMessage));
    token.cancel();
    handle.join().await?;
    Ok(())
}

#[tokio::test]
async fn pty_stream_start_stop_and_rate() -> TestResult {
    let (handle, token, mut host) = start_sim(fast(Scenario::default(), 50.0)).await?;
    host.collect(20, is_sample).await?;
    // Stop: after the ACK no stream frame may arrive; the next STATUS (10 s device time) proves time passed.
    host.ack(&Message::StreamControl(StreamControl {
        command: StreamCommand::Stop,
        streams: StreamSet::EMPTY,
        rate_hz: 0,
    }))
    .await?;
    let mut statuses = 0;
    while statuses < 2 {
        let f = host.next_frame().await?;
        match f.message {
            Message::Status(_) => statuses += 1,
            Message::Sample(_) | Message::Heading(_) => {
                return Err("stream frame after STOP".into())
            }
            _ => {}
        }
    }
    // Start at 20 Hz with headings: consecutive samples are 50 ms apart, headings every 2nd.
    host.ack(&Message::StreamControl(StreamControl {
        command: StreamCommand::Start,
        streams: StreamSet::SAMPLE | StreamSet::HEADING,
        rate_hz: 20,
    }))
    .await?;
    let frames = host
        .collect(60, |f| !matches!(f.message, Message::Status(_)))
        .await?;
    let samples: Vec<_> = frames
        .iter()
        .filter_map(|f| match &f.message {
            Message::Sample(s) => Some(*s),
            _ => None,
        })
        .collect();
    for w in samples.windows(2) {
        assert_eq!(w[1].counter, w[0].counter + 1);
        assert_eq!(w[1].timestamp_us - w[0].timestamp_us, 50_000);
    }
    let headings = frames.len() - samples.len();
    assert!(headings * 2 >= samples.len() - 2 && headings * 2 <= samples.len() + 2);
    token.cancel();
    let summary = handle.join().await?;
    assert_eq!(summary.status.rx_frames_ok, 2);
    Ok(())
}

#[tokio::test]
async fn pty_nak_on_invalid_parameter() -> TestResult {
    let (handle, token, mut host) = start_sim(fast(Scenario::default(), 10.0)).await?;
    let mut seen = Vec::new();
    let cases = [
        (
            ParamSet {
                id: ParamId(26),
                value_bits: 0,
            },
            ErrorCode::UnknownParam,
        ),
        (
            ParamSet::new(ParamId::MAG_BIAS_X, 1.0e6),
            ErrorCode::OutOfRange,
        ),
        (
            ParamSet::new(ParamId::accel_matrix(0, 0), f32::NAN),
            ErrorCode::OutOfRange,
        ),
        (
            ParamSet::new(ParamId::DECLINATION_DEG, 200.0),
            ErrorCode::OutOfRange,
        ),
    ];
    for (set, code) in cases {
        let reply = host.request(&Message::ParamSet(set), &mut seen).await?;
        assert!(
            matches!(reply, Message::Nak(n) if n.code == code),
            "{set:?}: {reply:?}"
        );
    }
    let get = Message::ParamGet(ParamGet {
        id: ParamId(99),
        bank: ParamBank::Committed,
    });
    let reply = host.request(&get, &mut seen).await?;
    assert!(matches!(reply, Message::Nak(n) if n.code == ErrorCode::UnknownParam));
    let get = Message::ParamGet(ParamGet {
        id: ParamId(0),
        bank: ParamBank::Other(7),
    });
    let reply = host.request(&get, &mut seen).await?;
    assert!(matches!(reply, Message::Nak(n) if n.code == ErrorCode::InvalidArgument));
    let reply = host
        .request(&Message::FactoryReset(FactoryReset { key: 1 }), &mut seen)
        .await?;
    assert!(matches!(reply, Message::Nak(n) if n.code == ErrorCode::InvalidArgument));
    token.cancel();
    handle.join().await?;
    Ok(())
}

/// Reads a truth CSV into counter → (heading, still).
fn read_truth(path: &Path) -> Result<HashMap<u32, (f64, bool)>, Box<dyn std::error::Error>> {
    let text = std::fs::read_to_string(path)?;
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some(TRUTH_HEADER));
    let mut out = HashMap::new();
    for line in lines {
        let f: Vec<&str> = line.split(',').collect();
        let (Some(c), Some(h), Some(s)) = (f.first(), f.get(2), f.get(5)) else {
            return Err(format!("bad truth row {line}").into());
        };
        out.insert(c.parse()?, (h.parse()?, *s == "1"));
    }
    Ok(out)
}

/// Staged values are not used until committed; a wrong CRC is refused; the committed image survives a
/// restart and staged edits do not; after committing the true parameters the module's own heading on
/// still samples matches the truth file.
#[tokio::test]
async fn pty_staged_commit_restart_and_heading_accuracy() -> TestResult {
    let dir = tempfile::tempdir()?;
    let flash = dir.path().join("flash.bin");
    let truth = dir.path().join("truth.csv");
    // Level turntable stations: heading is well conditioned everywhere, moves are short.
    let scenario = Scenario {
        motion: MotionScript::Stations {
            stations: (0..8)
                .map(|i| {
                    Station::new(
                        f64::from(i) * 45.0 + 5.0,
                        10.0 * f64::from(i % 3),
                        -8.0,
                        2.0,
                    )
                })
                .collect(),
        },
        ..Scenario::default()
    };
    let config = SimConfig {
        flash_path: Some(flash.clone()),
        truth_path: Some(truth.clone()),
        ..fast(scenario.clone(), 50.0)
    };
    let module = scenario.truth_module();
    let (handle, token, mut host) = start_sim(config.clone()).await?;
    let reply = host
        .request(&Message::DeviceInfoRequest, &mut Vec::new())
        .await?;
    let Message::DeviceInfo(info) = reply else {
        return Err("no DEVICE_INFO".into());
    };
    let factory = ParamImage::factory(info.accel_counts_per_ms2, info.mag_counts_per_ut);
    let image = true_image(&module, &factory)?;

    host.ack(&Message::ParamDiscard).await?;
    for i in 0..26u16 {
        let id = ParamId(i);
        let bits = image.get_bits(id).ok_or("id")?;
        host.ack(&Message::ParamSet(ParamSet {
            id,
            value_bits: bits,
        }))
        .await?;
    }
    // Staged, not committed: HEADING still from factory values, SAMPLE says PARAMS_STAGED.
    let frames = host
        .collect(30, |f| !matches!(f.message, Message::Status(_)))
        .await?;
    for f in &frames {
        match &f.message {
            Message::Sample(s) => {
                assert!(s.status.contains(SampleStatus::PARAMS_STAGED));
                assert!(!s.status.contains(SampleStatus::CALIBRATION_VALID));
            }
            Message::Heading(h) => assert!(!h.flags.contains(HeadingFlags::CALIBRATION_VALID)),
            _ => {}
        }
    }
    let get = |id, bank| Message::ParamGet(ParamGet { id, bank });
    let reply = host
        .request(
            &get(ParamId::MAG_BIAS_X, ParamBank::Staged),
            &mut Vec::new(),
        )
        .await?;
    assert!(
        matches!(reply, Message::ParamValue(v) if Some(v.value_bits) == image.get_bits(ParamId::MAG_BIAS_X))
    );

    // Wrong CRC: refused, nothing changes.
    let wrong = Message::ParamCommit(ParamCommit {
        image_crc: image.crc32c() ^ 1,
    });
    let reply = host.request(&wrong, &mut Vec::new()).await?;
    assert!(matches!(reply, Message::Nak(n) if n.code == ErrorCode::CrcMismatch));
    let reply = host
        .request(
            &get(ParamId::MAG_BIAS_X, ParamBank::Committed),
            &mut Vec::new(),
        )
        .await?;
    assert!(
        matches!(reply, Message::ParamValue(v) if Some(v.value_bits) == factory.get_bits(ParamId::MAG_BIAS_X))
    );

    // Right CRC: committed.
    let commit = Message::ParamCommit(ParamCommit {
        image_crc: image.crc32c(),
    });
    let reply = host.request(&commit, &mut Vec::new()).await?;
    assert!(
        matches!(reply, Message::CommitDone(d) if d.status == ErrorCode::Ok && d.stored_crc == image.crc32c()),
        "{reply:?}"
    );
    // From now on HEADING uses the true parameters.
    let headings = host
        .collect(200, |f| matches!(f.message, Message::Heading(_)))
        .await?;
    // A staged edit that must not survive the restart.
    host.ack(&Message::ParamSet(ParamSet::new(ParamId::mag_bias(1), 7.0)))
        .await?;
    token.cancel();
    handle.join().await?;

    let truth_rows = read_truth(&truth)?;
    let mut errors = Vec::new();
    for f in &headings {
        let Message::Heading(h) = &f.message else {
            continue;
        };
        assert!(h.flags.contains(HeadingFlags::CALIBRATION_VALID));
        let (true_heading, still) = *truth_rows
            .get(&h.counter)
            .ok_or("heading without truth row")?;
        if still && h.flags.contains(HeadingFlags::HEADING_VALID) {
            errors.push(heading_difference_deg(h.heading_deg(), true_heading).abs());
            let th = h.true_heading_deg().ok_or("declination was committed")?;
            let want = true_heading + module.environment.declination_deg;
            assert!(heading_difference_deg(th, want).abs() < 3.0);
        }
    }
    assert!(errors.len() > 50, "only {} still headings", errors.len());
    let mean = errors.iter().sum::<f64>() / errors.len() as f64;
    let max = errors.iter().copied().fold(0.0, f64::max);
    println!(
        "heading error with the true parameters, still samples: mean {mean:.3}° max {max:.3}°"
    );
    assert!(
        mean < 0.5 && max < 1.5,
        "heading error mean {mean:.3}° max {max:.3}°"
    );

    // Restart with the same flash file: committed image kept, staged edit gone.
    let (handle, token, mut host) = start_sim(SimConfig {
        truth_path: None,
        ..config
    })
    .await?;
    for (id, bank, want) in [
        (
            ParamId::MAG_BIAS_X,
            ParamBank::Committed,
            image.get_bits(ParamId::MAG_BIAS_X),
        ),
        (
            ParamId::mag_bias(1),
            ParamBank::Staged,
            image.get_bits(ParamId::mag_bias(1)),
        ),
        (ParamId::CALIBRATION_ID, ParamBank::Committed, Some(42)),
    ] {
        let reply = host.request(&get(id, bank), &mut Vec::new()).await?;
        assert!(
            matches!(reply, Message::ParamValue(v) if Some(v.value_bits) == want),
            "{id:?}: {reply:?}"
        );
    }
    let samples = host.collect(5, is_sample).await?;
    for f in samples {
        let Message::Sample(s) = f.message else {
            continue;
        };
        assert!(s.status.contains(SampleStatus::CALIBRATION_VALID));
        assert!(!s.status.contains(SampleStatus::PARAMS_STAGED));
    }
    // Factory reset brings the factory image back, and it is what a restart finds.
    host.ack(&Message::FactoryReset(FactoryReset::confirmed()))
        .await?;
    let reply = host
        .request(
            &get(ParamId::MAG_BIAS_X, ParamBank::Committed),
            &mut Vec::new(),
        )
        .await?;
    assert!(
        matches!(reply, Message::ParamValue(v) if Some(v.value_bits) == factory.get_bits(ParamId::MAG_BIAS_X))
    );
    token.cancel();
    handle.join().await?;
    assert!(
        matches!(FlashStore::new(&flash).boot(), BootImage::Valid { image, .. } if image == factory)
    );
    Ok(())
}

/// Every sample the host receives has exactly one truth row with the same counter and timestamp.
#[tokio::test]
async fn pty_truth_rows_match_sample_counters() -> TestResult {
    let dir = tempfile::tempdir()?;
    let truth = dir.path().join("truth.csv");
    let config = SimConfig {
        truth_path: Some(truth.clone()),
        ..fast(Scenario::default(), 20.0)
    };
    let (handle, token, mut host) = start_sim(config).await?;
    let samples = host.collect(300, is_sample).await?;
    token.cancel();
    handle.join().await?;
    let text = std::fs::read_to_string(&truth)?;
    let rows: HashMap<u32, f64> = text
        .lines()
        .skip(1)
        .filter_map(|l| {
            let mut f = l.split(',');
            Some((f.next()?.parse().ok()?, f.next()?.parse().ok()?))
        })
        .collect();
    for f in samples {
        let Message::Sample(s) = f.message else {
            continue;
        };
        let t = rows.get(&s.counter).ok_or("sample without truth row")?;
        assert!((t * 1e6 - f64::from(s.timestamp_us)).abs() < 1.0);
    }
    Ok(())
}

fn python3_available() -> bool {
    std::process::Command::new("python3")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success())
}

/// The independent Python decoder (written from docs/protocol.md alone) accepts the simulator's stream.
#[tokio::test]
async fn python_decoder_reads_the_simulator() -> TestResult {
    if !python3_available() {
        println!("skipped: python3 is not on PATH");
        return Ok(());
    }
    let token = CancellationToken::new();
    let handle = run_on_pty(fast(Scenario::default(), 10.0), token.clone()).await?;
    let script: PathBuf = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tools/decode_frames.py");
    let out = tokio::time::timeout(
        WAIT,
        tokio::process::Command::new("python3")
            .arg(&script)
            .arg("--device")
            .arg(handle.device_path())
            .args(["--frames", "200", "--seconds", "15"])
            .output(),
    )
    .await??;
    token.cancel();
    handle.join().await?;
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "decode_frames.py failed: {}\n{stdout}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("SAMPLE"), "{stdout}");
    Ok(())
}

/// `simulate_command` makes the `--link` symlink (replacing a stale one), serves a host through it, and
/// removes it on shutdown.
#[tokio::test]
async fn simulate_command_links_serves_and_cleans_up() -> TestResult {
    let dir = tempfile::tempdir()?;
    let link = dir.path().join("compass");
    std::os::unix::fs::symlink("/nonexistent/stale", &link)?;
    let scenario = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/cube24.toml");
    let token = CancellationToken::new();
    let opts = SimulateOptions {
        scenario: Some(scenario),
        device_symlink: Some(link.clone()),
        speed: 10.0,
        flash: Some(dir.path().join("flash.bin")),
        ..SimulateOptions::default()
    };
    let task = tokio::spawn(simulate_command(opts, token.clone()));
    // The link is replaced before the path is printed; wait for it (bounded), then talk through it.
    let target = tokio::time::timeout(WAIT, async {
        loop {
            match std::fs::read_link(&link) {
                Ok(t) if t != Path::new("/nonexistent/stale") => return t,
                _ => tokio::task::yield_now().await,
            }
        }
    })
    .await?;
    assert!(target.starts_with("/dev/pts"), "{}", target.display());
    let mut host = Host::open(&link)?;
    let reply = host
        .request(&Message::DeviceInfoRequest, &mut Vec::new())
        .await?;
    assert!(matches!(reply, Message::DeviceInfo(_)));
    token.cancel();
    task.await??;
    assert!(
        std::fs::symlink_metadata(&link).is_err(),
        "link not removed"
    );
    // A regular file is never replaced.
    std::fs::write(&link, b"keep")?;
    let opts = SimulateOptions {
        device_symlink: Some(link.clone()),
        ..SimulateOptions::default()
    };
    let r = simulate_command(opts, CancellationToken::new()).await;
    assert!(matches!(r, Err(SimError::SymlinkOccupied(_))));
    assert_eq!(std::fs::read(&link)?, b"keep");
    Ok(())
}

/// A CRC-valid frame of the next major is answered NAK `UNSUPPORTED_VERSION` in the device's own version,
/// echoing its type and sequence, and nothing else is done (docs/protocol.md 6).
#[test]
fn answers_a_foreign_major_with_unsupported_version() -> TestResult {
    let mut sim = sim_with(Scenario {
        device: DeviceSettings {
            autostart: false,
            ..DeviceSettings::default()
        },
        ..Scenario::default()
    })?;
    sim.tick(0);
    let mut frame = cmd(&Message::DeviceInfoRequest, 12);
    frame[2] = 0x20; // protocol 2.0
    let n = frame.len();
    let crc = frame_crc(&frame[2..n - 2]).to_le_bytes();
    frame[n - 2..].copy_from_slice(&crc);
    let r = decode_all(&sim.handle_bytes(&frame));
    assert_eq!(r.len(), 1, "{r:?}");
    assert_eq!(r[0].header.version, Version::CURRENT);
    assert!(matches!(r[0].message,
        Message::Nak(n) if n.msg_type == 0x10 && n.seq == 12 && n.code == ErrorCode::UnsupportedVersion));
    Ok(())
}

/// A false header on a quiet line holds the command behind it only until T_idle = 50 ms has passed.
#[test]
fn a_false_header_is_flushed_after_the_idle_gap() -> TestResult {
    let mut sim = sim_with(Scenario {
        device: DeviceSettings {
            autostart: false,
            ..DeviceSettings::default()
        },
        ..Scenario::default()
    })?;
    sim.tick(0);
    // A header announcing 64 payload bytes that never come, then a genuine request.
    let mut bytes = vec![0xC0, 0x4D, 0x11, 0x10, 0x00, 0x01, 0x00, 0x40, 0x00];
    bytes.extend(cmd(&Message::DeviceInfoRequest, 9));
    assert!(
        sim.handle_bytes(&bytes).is_empty(),
        "held behind the false header"
    );
    assert!(decode_all(&sim.tick(20_000)).is_empty());
    let r = decode_all(&sim.tick(80_000));
    assert!(
        r.iter()
            .any(|f| matches!(f.message, Message::DeviceInfo(_))),
        "{r:?}"
    );
    Ok(())
}

/// With a slow flash, a commit is answered when the write is done; meanwhile PARAM_SET, PARAM_DISCARD and
/// PARAM_COMMIT get BUSY and the committed bank reads as the old image (docs/protocol.md 5.5).
#[test]
fn a_slow_flash_write_answers_busy_until_commit_done() -> TestResult {
    let mut sim = sim_with(Scenario {
        device: DeviceSettings {
            autostart: false,
            flash_write_s: 0.7,
            ..DeviceSettings::default()
        },
        ..Scenario::default()
    })?;
    sim.tick(0);
    let id = ParamId::CALIBRATION_ID;
    let set = Message::ParamSet(ParamSet {
        id,
        value_bits: 0x1234,
    });
    let r = decode_all(&sim.handle_bytes(&cmd(&set, 1)));
    assert!(matches!(r[0].message, Message::Ack(_)));
    let crc = sim.staged().crc32c();
    let commit = Message::ParamCommit(ParamCommit { image_crc: crc });
    assert!(decode_all(&sim.handle_bytes(&cmd(&commit, 2))).is_empty());
    for (seq, m) in [
        (3, Message::ParamDiscard),
        (4, set.clone()),
        (5, commit.clone()),
    ] {
        let r = decode_all(&sim.handle_bytes(&cmd(&m, seq)));
        assert!(
            matches!(r[0].message, Message::Nak(n) if n.seq == seq && n.code == ErrorCode::Busy),
            "{m:?}: {r:?}"
        );
    }
    let get = Message::ParamGet(ParamGet {
        id,
        bank: ParamBank::Committed,
    });
    let r = decode_all(&sim.handle_bytes(&cmd(&get, 6)));
    assert!(matches!(r[0].message, Message::ParamValue(v) if v.value_bits == 0));
    assert!(decode_all(&sim.tick(600_000))
        .iter()
        .all(|f| !matches!(f.message, Message::CommitDone(_))));
    let r = decode_all(&sim.tick(700_000));
    assert!(
        r.iter().any(|f| matches!(f.message,
            Message::CommitDone(d) if d.status == ErrorCode::Ok && d.stored_crc == crc)),
        "{r:?}"
    );
    assert_eq!(sim.committed().calibration_id(), 0x1234);
    let r = decode_all(&sim.handle_bytes(&cmd(&Message::ParamDiscard, 7)));
    assert!(matches!(r[0].message, Message::Ack(_)));
    Ok(())
}

/// CALIBRATION_VALID (4.12.1) follows the committed `calibration_id`, not "differs from the factory image":
/// a committed image with id 0 is not a calibration.
#[test]
fn calibration_valid_follows_the_committed_calibration_id() -> TestResult {
    let mut sim = sim_with(Scenario::default())?;
    sim.tick(0);
    let mut seq = 0;
    let mut commit = |sim: &mut Simulator, id: u32| {
        let mut image = *sim.factory_image();
        let _ = image.set(ParamId::DECLINATION_DEG, 1.5);
        image.set_calibration_id(id);
        for pid in (0..compassd_protocol::PARAM_COUNT as u16).map(ParamId) {
            seq += 1;
            let bits = image.get_bits(pid).unwrap_or(0);
            sim.handle_bytes(&cmd(
                &Message::ParamSet(ParamSet {
                    id: pid,
                    value_bits: bits,
                }),
                seq,
            ));
        }
        seq += 1;
        let c = Message::ParamCommit(ParamCommit {
            image_crc: image.crc32c(),
        });
        decode_all(&sim.handle_bytes(&cmd(&c, seq)));
    };
    let flags = |sim: &mut Simulator, t_us: u64| -> Vec<bool> {
        decode_all(&sim.tick(t_us))
            .iter()
            .filter_map(|f| match f.message {
                Message::Heading(h) => Some(h.flags.contains(HeadingFlags::CALIBRATION_VALID)),
                _ => None,
            })
            .collect()
    };
    commit(&mut sim, 0);
    let v = flags(&mut sim, 1_000_000);
    assert!(!v.is_empty() && v.iter().all(|f| !f), "{v:?}");
    commit(&mut sim, 7);
    let v = flags(&mut sim, 2_000_000);
    assert!(!v.is_empty() && v.iter().all(|f| *f), "{v:?}");
    Ok(())
}

/// `device.param_schema = 2`: DEVICE_INFO says schema 2 with 39 parameters, the temperature slots are set,
/// committed with the CRC of the 156-byte image and in force; a schema-1 device refuses the same ids.
#[test]
fn schema_2_device_commits_temperature_coefficients() -> Result<(), String> {
    use compassd_protocol::ParamImageV2;
    let scenario = |schema: u16| {
        Scenario::from_toml_str(&format!("[device]\nparam_schema = {schema}\n"))
            .map_err(|e| e.to_string())
    };
    let replies = |bytes: &[u8]| -> Vec<Message> {
        decode_all(bytes).into_iter().map(|f| f.message).collect()
    };
    let set = |id: u16, value_bits: u32, seq: u16| {
        cmd(
            &Message::ParamSet(ParamSet {
                id: ParamId(id),
                value_bits,
            }),
            seq,
        )
    };
    let mut v1 = sim_with(scenario(1)?).map_err(|e| e.to_string())?;
    let out = v1.handle_bytes(&set(33, (-0.003f32).to_bits(), 1));
    assert!(
        replies(&out)
            .iter()
            .any(|m| matches!(m, Message::Nak(n) if n.code == ErrorCode::UnknownParam)),
        "{:?}",
        replies(&out)
    );
    assert!(Scenario::from_toml_str("[device]\nparam_schema = 3\n").is_err());

    let mut sim = sim_with(scenario(2)?).map_err(|e| e.to_string())?;
    assert_eq!(sim.device_info().param_schema_version, 2);
    assert_eq!(sim.device_info().param_count, 39);
    let module = sim.module().clone();
    let mut image = *sim.committed_v2();
    image
        .set(ParamId::TEMPERATURE_REFERENCE_C, 20.0)
        .map_err(|e| format!("{e:?}"))?;
    for k in 0..3u16 {
        image
            .set(
                ParamId(ParamId::MAG_SCALE_TEMPCO_X.0 + k),
                module.mag_tempco.scale_per_c[usize::from(k)] as f32,
            )
            .map_err(|e| format!("{e:?}"))?;
    }
    let mut out = Vec::new();
    for id in 26..39u16 {
        let bits = image.get_bits(ParamId(id)).ok_or("slot")?;
        out.extend(sim.handle_bytes(&set(id, bits, 10 + id)));
    }
    out.extend(sim.handle_bytes(&cmd(
        &Message::ParamCommit(ParamCommit {
            image_crc: image.crc32c(),
        }),
        60,
    )));
    let r = replies(&out);
    assert!(
        r.iter().any(|m| matches!(m, Message::CommitDone(d)
            if d.status == ErrorCode::Ok && d.stored_crc == image.crc32c())),
        "{r:?}"
    );
    assert!(!r.iter().any(|m| matches!(m, Message::Nak(_))), "{r:?}");
    assert_eq!(sim.committed_v2(), &image);
    assert_ne!(image, ParamImageV2::from_v1(image.v1));
    Ok(())
}

/// The host's verified write-back of a schema-v2 image ([`compassd_protocol::Client::write_back_v2`]) against a
/// schema-2 device: every slot staged, verified, committed with the 156-byte image's CRC and read back.
#[test]
fn host_write_back_v2_is_verified_on_a_schema_2_device() -> Result<(), String> {
    use compassd_protocol::{Client, Event, ParamImageV2, WriteOutcome};
    let scenario = Scenario::from_toml_str("[device]\nparam_schema = 2\nautostart = false\n")
        .map_err(|e| e.to_string())?;
    let mut sim = sim_with(scenario).map_err(|e| e.to_string())?;
    let mut image = ParamImageV2::from_v1(*sim.factory_image());
    image.v1.set_calibration_id(0xC0DE_0002);
    image
        .set(ParamId::TEMPERATURE_REFERENCE_C, 21.0)
        .map_err(|e| format!("{e:?}"))?;
    image
        .set(ParamId(ParamId::MAG_SCALE_TEMPCO_X.0 + 2), -0.0031)
        .map_err(|e| format!("{e:?}"))?;
    image
        .set(ParamId(ParamId::ACCEL_BIAS_TEMPCO_X.0), 7.5)
        .map_err(|e| format!("{e:?}"))?;
    let mut client = Client::new(compassd_protocol::ClientConfig::default(), 0x3C5A);
    let now = std::time::Instant::now();
    client.write_back_v2(&image, now);
    let mut outcome = None;
    for _ in 0..1000 {
        while let Some(bytes) = client.poll_transmit() {
            let reply = sim.handle_bytes(&bytes);
            client.handle_bytes(&reply, now);
        }
        while let Some(e) = client.poll_event() {
            if let Event::WriteBack { outcome: o, .. } = e {
                outcome = Some(o);
            }
        }
        if outcome.is_some() || client.is_idle() {
            break;
        }
    }
    assert_eq!(
        outcome,
        Some(WriteOutcome::NewInForce {
            crc: image.crc32c(),
            calibration_id: 0xC0DE_0002
        })
    );
    assert_eq!(sim.committed_v2(), &image);
    Ok(())
}

/// A hard iron along the body's y axis (right) turns the field the module sees towards the right: at level,
/// heading north, the compass reads `−θ` where `tan θ = h_y / H`, so the deviation (magnetic − compass) is `+θ`.
#[test]
fn vehicle_deviation_known_answer_and_the_scenario_folds_the_iron_in() -> TestResult {
    let env = compassd_truth::Environment {
        gravity_mps2: 9.81,
        field_ut: 50.0,
        dip_deg: 60.0,
        declination_deg: 0.0,
    };
    let horizontal = 50.0 * 60f64.to_radians().cos();
    let theta_deg: f64 = 10.0;
    let v = VehicleSpec {
        hard_iron_ut: nalgebra::Vector3::new(0.0, horizontal * theta_deg.to_radians().tan(), 0.0),
        soft_iron: Matrix3::identity(),
    };
    let level_north = compassd_model::frame::body_from_ned(0.0, 0.0, 0.0);
    let d = v.deviation_deg(&level_north, &env);
    assert!((d - theta_deg).abs() < 1e-9, "deviation {d}°");
    // No iron, no deviation, at any attitude.
    let none = VehicleSpec {
        hard_iron_ut: nalgebra::Vector3::zeros(),
        soft_iron: Matrix3::identity(),
    };
    let tilted = compassd_model::frame::body_from_ned(123.0, 4.0, -3.0);
    assert!(none.deviation_deg(&tilted, &env).abs() < 1e-9);

    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios");
    let car = Scenario::load(&dir.join("vehicle.toml"))?;
    let bench = Scenario::load(&dir.join("vehicle-bench.toml"))?;
    let vehicle = car.vehicle.ok_or("vehicle.toml has no [vehicle]")?;
    assert!(bench.vehicle.is_none());
    assert_eq!(
        car.truth_module(),
        compassd_truth::evaluate::install_in_vehicle(
            &bench.truth_module(),
            vehicle.soft_iron,
            vehicle.hard_iron_ut
        )
    );
    // The car's iron is worth several degrees of deviation somewhere round the circle.
    let env = car.truth_module().environment;
    let worst = (0..24)
        .map(|k| {
            vehicle
                .deviation_deg(
                    &compassd_model::frame::body_from_ned(f64::from(k) * 15.0, 0.0, 0.0),
                    &env,
                )
                .abs()
        })
        .fold(0.0, f64::max);
    assert!(worst > 5.0, "largest deviation {worst}°");
    Ok(())
}

/// 5.6: a temperature denominator `1 + k_s·ΔT` ≤ 0.5 leaves the device no solution: its HEADING has
/// HEADING_VALID clear and FIELD_ANOMALY set (k_s = −0.02 /°C about 25 °C at 60 °C gives 0.3).
#[test]
fn schema_2_device_has_no_solution_below_half_sensitivity() -> Result<(), String> {
    let scenario = Scenario::from_toml_str(
        "[device]\nparam_schema = 2\n[motion_settings]\ntemperature_c = 60.0\n",
    )
    .map_err(|e| e.to_string())?;
    let mut sim = sim_with(scenario).map_err(|e| e.to_string())?;
    let headings = |frames: Vec<Frame>| -> Vec<Heading> {
        frames
            .into_iter()
            .filter_map(|f| match f.message {
                Message::Heading(h) => Some(h),
                _ => None,
            })
            .collect()
    };
    let before = headings(decode_all(&sim.tick(999_999)));
    assert!(!before.is_empty());
    assert!(before
        .iter()
        .all(|h| h.flags.contains(HeadingFlags::HEADING_VALID)));

    let mut image = *sim.committed_v2();
    let id = ParamId(ParamId::MAG_SCALE_TEMPCO_X.0 + 2);
    image.set(id, -0.02).map_err(|e| format!("{e:?}"))?;
    let mut out = sim.handle_bytes(&cmd(
        &Message::ParamSet(ParamSet {
            id,
            value_bits: (-0.02f32).to_bits(),
        }),
        1,
    ));
    out.extend(sim.handle_bytes(&cmd(
        &Message::ParamCommit(ParamCommit {
            image_crc: image.crc32c(),
        }),
        2,
    )));
    out.extend(sim.tick(1_000_000));
    let r = decode_all(&out);
    assert!(
        r.iter().any(|f| matches!(f.message, Message::CommitDone(d)
            if d.status == ErrorCode::Ok && d.stored_crc == image.crc32c())),
        "{r:?}"
    );
    assert_eq!(sim.committed_v2(), &image);
    let after = headings(decode_all(&sim.tick(1_999_999)));
    assert!(!after.is_empty());
    for h in &after {
        assert!(!h.flags.contains(HeadingFlags::HEADING_VALID), "{h:?}");
        assert!(h.flags.contains(HeadingFlags::FIELD_ANOMALY), "{h:?}");
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------------
// Schema 2: what a refusal part-way through a write leaves in the two banks (docs/protocol.md 4.6, 4.8,
// 5.5, 5.6). Every bank is read back over the wire, all `param_count` slots, bit for bit.

/// A device driven one command at a time, without streams, reading each command's single reply.
struct Bench {
    sim: Simulator,
    seq: u16,
}

impl Bench {
    fn new(schema: u16, flash_path: Option<PathBuf>) -> Result<Self, String> {
        Self::with(schema, "", "", flash_path)
    }

    /// With more `[device]` settings and more sections (e.g. `[faults]`).
    fn with(
        schema: u16,
        device: &str,
        sections: &str,
        flash_path: Option<PathBuf>,
    ) -> Result<Self, String> {
        let scenario = Scenario::from_toml_str(&format!(
            "[device]\nparam_schema = {schema}\nautostart = false\n{device}{sections}"
        ))
        .map_err(|e| e.to_string())?;
        let config = SimConfig {
            flash_path,
            ..SimConfig::new(scenario, 5)
        };
        let mut sim = Simulator::new(&config).map_err(|e| e.to_string())?;
        sim.tick(0);
        Ok(Self { sim, seq: 100 })
    }

    /// Sends `m` and returns its reply (the one frame that is not a stream frame or STATUS); a NAK must echo
    /// the command's type and sequence.
    fn ask(&mut self, m: &Message) -> Result<Message, String> {
        self.seq = self.seq.wrapping_add(1);
        let replies: Vec<Message> = decode_all(&self.sim.handle_bytes(&cmd(m, self.seq)))
            .into_iter()
            .map(|f| f.message)
            .filter(|r| {
                !matches!(
                    r,
                    Message::Sample(_) | Message::Heading(_) | Message::Status(_)
                )
            })
            .collect();
        match replies.as_slice() {
            [Message::Nak(Nak { msg_type, seq, .. }) | Message::Ack(Ack { msg_type, seq })]
                if (*msg_type, *seq) != (m.msg_type(), self.seq) =>
            {
                Err(format!(
                    "{m:?}: the reply echoes another command: {replies:?}"
                ))
            }
            [r] => Ok(r.clone()),
            _ => Err(format!("{m:?}: expected one reply, got {replies:?}")),
        }
    }

    fn set(&mut self, id: u16, value_bits: u32) -> Result<Message, String> {
        self.ask(&Message::ParamSet(ParamSet {
            id: ParamId(id),
            value_bits,
        }))
    }

    fn commit(&mut self, image_crc: u32) -> Result<Message, String> {
        self.ask(&Message::ParamCommit(ParamCommit { image_crc }))
    }

    fn ack(&mut self, m: &Message) -> Result<(), String> {
        match self.ask(m)? {
            Message::Ack(_) => Ok(()),
            other => Err(format!("{m:?}: {other:?}")),
        }
    }

    /// Slot `id` of `bank`: `Ok(bits)` or the NAK code.
    fn get(&mut self, id: u16, bank: ParamBank) -> Result<Result<u32, ErrorCode>, String> {
        match self.ask(&Message::ParamGet(ParamGet {
            id: ParamId(id),
            bank,
        }))? {
            Message::ParamValue(v) if v.id == ParamId(id) && v.bank == bank => Ok(Ok(v.value_bits)),
            Message::Nak(n) => Ok(Err(n.code)),
            other => Err(format!("PARAM_GET {id}: {other:?}")),
        }
    }

    /// Every slot of `bank` (ids 0 .. param_count).
    fn bank(&mut self, bank: ParamBank) -> Result<Vec<u32>, String> {
        (0..self.sim.device_info().param_count)
            .map(|id| self.get(id, bank)?.map_err(|c| format!("slot {id}: {c:?}")))
            .collect()
    }

    /// PARAM_DISCARD, every slot of `slots` ACKed, PARAM_COMMIT with `crc` answered by COMMIT_DONE OK.
    fn write(&mut self, slots: &[u32], crc: u32) -> Result<(), String> {
        self.ack(&Message::ParamDiscard)?;
        for (id, bits) in (0u16..).zip(slots) {
            self.ack(&Message::ParamSet(ParamSet {
                id: ParamId(id),
                value_bits: *bits,
            }))?;
        }
        match self.commit(crc)? {
            Message::CommitDone(d) if d.status == ErrorCode::Ok && d.stored_crc == crc => Ok(()),
            other => Err(format!("commit {crc:08x}: {other:?}")),
        }
    }
}

/// The slots of a v2 image in id order.
fn slots_v2(image: &compassd_protocol::ParamImageV2) -> Vec<u32> {
    (0..compassd_protocol::PARAM_COUNT_V2 as u16)
        .map(|id| image.get_bits(ParamId(id)).unwrap_or(0))
        .collect()
}

/// A v2 image in which every slot differs from the factory image's (so "unchanged" is checked on every
/// slot), all in range; `k` makes different images.
fn v2_image(factory: &ParamImage, k: f32) -> Result<compassd_protocol::ParamImageV2, String> {
    let mut image = compassd_protocol::ParamImageV2::from_v1(*factory);
    let e = |e: ErrorCode| format!("{e:?}");
    for i in 0..3u16 {
        let f = f32::from(i);
        image.set(ParamId::accel_bias(i), 10.0 * k + f).map_err(e)?;
        image.set(ParamId::mag_bias(i), -20.0 * k - f).map_err(e)?;
        for j in 0..3u16 {
            let off = if i == j { 1.0 } else { 0.01 * k };
            let a = factory.get(ParamId::accel_matrix(i, i)).unwrap_or(1.0);
            let m = factory.get(ParamId::mag_matrix(i, i)).unwrap_or(1.0);
            image
                .set(ParamId::accel_matrix(i, j), a * (off + 0.001 * k))
                .map_err(e)?;
            image
                .set(ParamId::mag_matrix(i, j), m * (off - 0.001 * k))
                .map_err(e)?;
        }
        image
            .set(
                ParamId(ParamId::ACCEL_SCALE_TEMPCO_X.0 + i),
                0.0001 * k + 0.00001 * f,
            )
            .map_err(e)?;
        image
            .set(ParamId(ParamId::ACCEL_BIAS_TEMPCO_X.0 + i), 1.5 * k - f)
            .map_err(e)?;
        image
            .set(
                ParamId(ParamId::MAG_SCALE_TEMPCO_X.0 + i),
                -0.001 * k - 0.0001 * f,
            )
            .map_err(e)?;
        image
            .set(ParamId(ParamId::MAG_BIAS_TEMPCO_X.0 + i), -0.5 * k - f)
            .map_err(e)?;
    }
    image.set(ParamId::DECLINATION_DEG, 2.5 * k).map_err(e)?;
    image
        .set(ParamId::TEMPERATURE_REFERENCE_C, 18.0 + k)
        .map_err(e)?;
    image.v1.set_calibration_id(0xC0DE_0000 + k as u32);
    Ok(image)
}

/// The next `f32` away from zero: just beyond a bound that is itself accepted.
fn beyond(bound: f32) -> u32 {
    bound.to_bits() + 1
}

/// 4.6, 5.6: a PARAM_SET refused part-way through staging a v2 image (a value out of its slot's range, or an
/// id beyond the 39 of schema 2) leaves the staged bank exactly as it was, the refused slot with its previous
/// value, and the committed bank untouched; committing what the host meant to stage is then refused
/// (CRC_MISMATCH), PARAM_DISCARD brings staged = committed back, and a correct write commits and reads back.
#[test]
fn schema_2_refused_param_set_changes_neither_bank() -> Result<(), String> {
    let mut dev = Bench::new(2, None)?;
    let factory = *dev.sim.factory_image();
    let previous = v2_image(&factory, 1.0)?;
    dev.write(&slots_v2(&previous), previous.crc32c())?;
    assert_eq!(dev.bank(ParamBank::Committed)?, slots_v2(&previous));
    let new = v2_image(&factory, 2.0)?;
    let cases: [(u16, u32, ErrorCode); 14] = [
        (26, f32::NAN.to_bits(), ErrorCode::OutOfRange),
        (26, 0x7FC0_1234, ErrorCode::OutOfRange), // a NaN with a payload
        (26, beyond(100.0), ErrorCode::OutOfRange),
        (26, beyond(-60.0), ErrorCode::OutOfRange),
        (26, f32::NEG_INFINITY.to_bits(), ErrorCode::OutOfRange),
        (27, beyond(0.02), ErrorCode::OutOfRange),
        (29, f32::INFINITY.to_bits(), ErrorCode::OutOfRange),
        (31, beyond(-100.0), ErrorCode::OutOfRange),
        (35, beyond(-0.02), ErrorCode::OutOfRange),
        (38, beyond(100.0), ErrorCode::OutOfRange),
        (12, 1.0e6f32.to_bits(), ErrorCode::OutOfRange), // a v1 id keeps v1's range
        (39, 0, ErrorCode::UnknownParam),
        (40, 25.0f32.to_bits(), ErrorCode::UnknownParam),
        (u16::MAX, 0, ErrorCode::UnknownParam),
    ];
    for (n, (id, bits, code)) in cases.into_iter().enumerate() {
        // Part-way: the first few slots of the new image are staged (ACKed), sometimes including the slot
        // then refused, whose staged value is then the new image's.
        dev.ack(&Message::ParamDiscard)?;
        let staged_part = (7 * n + 1) % 40;
        let mut want_staged = slots_v2(&previous);
        for (i, bits) in slots_v2(&new).into_iter().enumerate().take(staged_part) {
            dev.ack(&Message::ParamSet(ParamSet {
                id: ParamId(i as u16),
                value_bits: bits,
            }))?;
            want_staged[i] = bits;
        }
        let r = dev.set(id, bits)?;
        assert!(
            matches!(r, Message::Nak(k) if k.code == code),
            "PARAM_SET {id} = {bits:#010x}: {r:?}"
        );
        assert_eq!(
            dev.bank(ParamBank::Staged)?,
            want_staged,
            "staged after {id}"
        );
        assert_eq!(
            dev.bank(ParamBank::Committed)?,
            slots_v2(&previous),
            "committed after {id}"
        );
        // An id beyond the schema stays unknown in both banks.
        if code == ErrorCode::UnknownParam {
            for bank in [ParamBank::Staged, ParamBank::Committed] {
                assert_eq!(dev.get(id, bank)?, Err(ErrorCode::UnknownParam));
            }
        }
    }
    // The host believed the new image staged: its CRC no longer matches, nothing is committed.
    let r = dev.commit(new.crc32c())?;
    assert!(
        matches!(r, Message::Nak(k) if k.code == ErrorCode::CrcMismatch),
        "{r:?}"
    );
    assert_eq!(dev.bank(ParamBank::Committed)?, slots_v2(&previous));
    dev.ack(&Message::ParamDiscard)?;
    assert_eq!(dev.bank(ParamBank::Staged)?, slots_v2(&previous));
    // The following correct write.
    dev.write(&slots_v2(&new), new.crc32c())?;
    assert_eq!(dev.bank(ParamBank::Committed)?, slots_v2(&new));
    assert_eq!(dev.bank(ParamBank::Staged)?, slots_v2(&new));
    assert_eq!(dev.sim.committed_v2(), &new);
    Ok(())
}

/// 4.8, 5.5: PARAM_COMMIT with a CRC that is not the staged 156-byte image's (a flipped bit, the v1 CRC of
/// the first 104 bytes, the committed image's) is refused with CRC_MISMATCH and changes nothing: the staged
/// image is kept (not discarded) and the committed one stays; the right CRC then commits it.
#[test]
fn schema_2_commit_with_a_wrong_crc_changes_neither_bank() -> Result<(), String> {
    let mut dev = Bench::new(2, None)?;
    let factory = *dev.sim.factory_image();
    let previous = v2_image(&factory, 3.0)?;
    dev.write(&slots_v2(&previous), previous.crc32c())?;
    let new = v2_image(&factory, 4.0)?;
    dev.ack(&Message::ParamDiscard)?;
    for (id, bits) in (0u16..).zip(slots_v2(&new)) {
        dev.ack(&Message::ParamSet(ParamSet {
            id: ParamId(id),
            value_bits: bits,
        }))?;
    }
    assert_eq!(dev.bank(ParamBank::Staged)?, slots_v2(&new));
    let wrong = [
        new.crc32c() ^ 1,
        new.crc32c() ^ 0x8000_0000,
        new.v1.crc32c(),
        previous.crc32c(),
    ];
    assert!(!wrong.contains(&new.crc32c()));
    for crc in wrong {
        let r = dev.commit(crc)?;
        assert!(
            matches!(r, Message::Nak(k) if k.code == ErrorCode::CrcMismatch),
            "commit {crc:08x}: {r:?}"
        );
        assert_eq!(dev.bank(ParamBank::Staged)?, slots_v2(&new), "{crc:08x}");
        assert_eq!(
            dev.bank(ParamBank::Committed)?,
            slots_v2(&previous),
            "{crc:08x}"
        );
    }
    let r = dev.commit(new.crc32c())?;
    assert!(
        matches!(r, Message::CommitDone(d) if d.status == ErrorCode::Ok && d.stored_crc == new.crc32c()),
        "{r:?}"
    );
    assert_eq!(dev.bank(ParamBank::Committed)?, slots_v2(&new));
    assert_eq!(dev.bank(ParamBank::Staged)?, slots_v2(&new));
    Ok(())
}

/// 5.5: BUSY (injected at random on a third of the PARAM_SETs and half of the PARAM_COMMITs) and
/// WRITE_PROTECTED are refusals like the others on a schema-2 device: a refused PARAM_SET leaves its slot's
/// staged value as it was while the ACKed ones are staged, a refused commit changes neither bank, and the
/// image staged through the refusals commits once accepted.
#[test]
fn schema_2_busy_and_write_protected_change_neither_bank() -> Result<(), String> {
    let mut dev = Bench::with(
        2,
        "",
        "[faults]\nnak_param_set = 0.3\nnak_commit = 0.5\n",
        None,
    )?;
    let factory = compassd_protocol::ParamImageV2::from_v1(*dev.sim.factory_image());
    let new = v2_image(dev.sim.factory_image(), 11.0)?;
    let mut want_staged = slots_v2(&factory);
    let (mut acked, mut busy) = (0, 0);
    // Twice over the slots, so a slot refused the first time is staged the second.
    for (id, bits) in (0u16..)
        .zip(slots_v2(&new))
        .chain((0u16..).zip(slots_v2(&new)))
    {
        match dev.set(id, bits)? {
            Message::Ack(_) => {
                want_staged[usize::from(id)] = bits;
                acked += 1;
            }
            Message::Nak(n) if n.code == ErrorCode::Busy => busy += 1,
            other => return Err(format!("PARAM_SET {id}: {other:?}")),
        }
        assert_eq!(dev.bank(ParamBank::Staged)?, want_staged, "after {id}");
    }
    assert!(acked > 39 && busy > 5, "{acked} ACKs, {busy} BUSY");
    assert_eq!(dev.bank(ParamBank::Committed)?, slots_v2(&factory));
    let staged = compassd_protocol::ParamImageV2::from_bytes(
        &want_staged
            .iter()
            .flat_map(|b| b.to_le_bytes())
            .collect::<Vec<u8>>()
            .try_into()
            .map_err(|_| "39 slots")?,
    );
    // Forty commits of the same image: before the first accepted one a BUSY leaves the factory image in
    // force, after it the image (committing what is in force is allowed, a no-op write).
    let (mut refused, mut in_force) = (0, false);
    for _ in 0..40 {
        match dev.commit(staged.crc32c())? {
            Message::Nak(n) if n.code == ErrorCode::Busy => refused += 1,
            Message::CommitDone(d) if d.status == ErrorCode::Ok => {
                assert_eq!(d.stored_crc, staged.crc32c());
                in_force = true;
            }
            other => return Err(format!("commit: {other:?}")),
        }
        let committed = if in_force {
            want_staged.clone()
        } else {
            slots_v2(&factory)
        };
        assert_eq!(dev.bank(ParamBank::Committed)?, committed);
        assert_eq!(dev.bank(ParamBank::Staged)?, want_staged);
    }
    assert!(in_force && refused > 5, "{refused} of 40 commits BUSY");
    assert_eq!(dev.bank(ParamBank::Committed)?, want_staged);
    assert_eq!(dev.sim.committed_v2(), &staged);

    let mut dev = Bench::with(2, "write_protected = true\n", "", None)?;
    for (id, bits) in (0u16..).zip(slots_v2(&new)) {
        let r = dev.set(id, bits)?;
        assert!(
            matches!(r, Message::Nak(n) if n.code == ErrorCode::WriteProtected),
            "{id}: {r:?}"
        );
    }
    for crc in [new.crc32c(), factory.crc32c()] {
        let r = dev.commit(crc)?;
        assert!(
            matches!(r, Message::Nak(n) if n.code == ErrorCode::WriteProtected),
            "{r:?}"
        );
    }
    for bank in [ParamBank::Staged, ParamBank::Committed] {
        assert_eq!(dev.bank(bank)?, slots_v2(&factory));
    }
    Ok(())
}

/// 4.8, 5.5: a commit whose flash write fails answers COMMIT_DONE STORAGE_FAILURE with the CRC of the image
/// still in force; the committed bank (and the flash) keep the previous image and the staged image is kept,
/// so the same commit succeeds once the flash works again.
#[test]
fn schema_2_storage_failure_keeps_the_previous_image_and_the_staged_one() -> Result<(), String> {
    let dir = tempfile::tempdir().map_err(|e| e.to_string())?;
    // The flash file's directory does not exist yet: every write fails until it is created.
    let flash_dir = dir.path().join("not-yet");
    let flash = flash_dir.join("flash.bin");
    let mut dev = Bench::new(2, Some(flash.clone()))?;
    let factory = compassd_protocol::ParamImageV2::from_v1(*dev.sim.factory_image());
    let new = v2_image(dev.sim.factory_image(), 5.0)?;
    dev.ack(&Message::ParamDiscard)?;
    for (id, bits) in (0u16..).zip(slots_v2(&new)) {
        dev.ack(&Message::ParamSet(ParamSet {
            id: ParamId(id),
            value_bits: bits,
        }))?;
    }
    let r = dev.commit(new.crc32c())?;
    assert!(
        matches!(r, Message::CommitDone(d)
            if d.status == ErrorCode::StorageFailure && d.stored_crc == factory.crc32c()),
        "{r:?}"
    );
    assert_eq!(dev.bank(ParamBank::Committed)?, slots_v2(&factory));
    assert_eq!(dev.bank(ParamBank::Staged)?, slots_v2(&new));
    assert!(matches!(FlashStore::new(&flash).boot(), BootImage::Empty));
    std::fs::create_dir(&flash_dir).map_err(|e| e.to_string())?;
    let r = dev.commit(new.crc32c())?;
    assert!(
        matches!(r, Message::CommitDone(d) if d.status == ErrorCode::Ok && d.stored_crc == new.crc32c()),
        "{r:?}"
    );
    assert_eq!(dev.bank(ParamBank::Committed)?, slots_v2(&new));
    assert!(matches!(FlashStore::new(&flash).boot(),
        BootImage::Valid { v2: Some(stored), .. } if *stored == new));
    Ok(())
}

/// 5.6: the "no solution below half the sensitivity" rule is not a refusal. Each PARAM_SET is checked against
/// its own slot's range only, so coefficients that put a denominator `1 + k_s·ΔT` at or below 0.5 over most
/// of the temperature range (k_s,a,x = +0.02 about 100 °C: d ≤ 0.5 below 75 °C; k_s,m,z = −0.02: d = 0.5 at
/// 125 °C) are ACKed, committed and read back bit for bit; the rule then acts on each sample (here at 25 °C:
/// HEADING_VALID clear, FIELD_ANOMALY set).
#[test]
fn schema_2_temperature_guard_is_applied_per_sample_not_refused() -> Result<(), String> {
    let mut dev = Bench::new(2, None)?;
    let mut image = compassd_protocol::ParamImageV2::from_v1(*dev.sim.factory_image());
    let e = |e: ErrorCode| format!("{e:?}");
    image
        .set(ParamId::TEMPERATURE_REFERENCE_C, 100.0)
        .map_err(e)?;
    image.set(ParamId::ACCEL_SCALE_TEMPCO_X, 0.02).map_err(e)?;
    image
        .set(ParamId(ParamId::MAG_SCALE_TEMPCO_X.0 + 2), -0.02)
        .map_err(e)?;
    image.v1.set_calibration_id(0x6A4D);
    dev.write(&slots_v2(&image), image.crc32c())?;
    assert_eq!(dev.bank(ParamBank::Committed)?, slots_v2(&image));
    assert_eq!(dev.sim.committed_v2(), &image);
    let start = Message::StreamControl(StreamControl {
        command: StreamCommand::Start,
        streams: StreamSet::SAMPLE | StreamSet::HEADING,
        rate_hz: 0,
    });
    dev.ack(&start)?;
    let frames = decode_all(&dev.sim.tick(1_000_000));
    let mut headings = 0;
    for f in &frames {
        match &f.message {
            // The simulator's module sits at 25 °C unless a scenario says otherwise.
            Message::Sample(s) => {
                assert!(s.valid_temperature_c().is_some_and(|t| t < 75.0), "{s:?}")
            }
            Message::Heading(h) => {
                headings += 1;
                assert!(!h.flags.contains(HeadingFlags::HEADING_VALID), "{h:?}");
                assert!(h.flags.contains(HeadingFlags::FIELD_ANOMALY), "{h:?}");
            }
            _ => {}
        }
    }
    assert!(headings > 0);
    Ok(())
}

/// 5.2, 5.6 rule 2: a schema-1 module sent a whole v2 image refuses ids 26–38 (and any id beyond) with
/// UNKNOWN_PARAM (its staged bank keeps the 26 slots it accepted, nothing more), refuses the 156-byte image's
/// CRC with CRC_MISMATCH and keeps its committed image; after PARAM_DISCARD the image's first 26 slots with
/// the 104-byte CRC (what a host writes to a v1 module) commit and read back.
#[test]
fn schema_1_device_refuses_a_v2_image_and_keeps_its_own() -> Result<(), String> {
    let mut dev = Bench::new(1, None)?;
    assert_eq!(dev.sim.device_info().param_count, 26);
    let factory = *dev.sim.factory_image();
    let previous = v2_image(&factory, 6.0)?.v1;
    let v1_slots = |image: &ParamImage| -> Vec<u32> {
        (0..26u16)
            .map(|id| image.get_bits(ParamId(id)).unwrap_or(0))
            .collect()
    };
    dev.write(&v1_slots(&previous), previous.crc32c())?;
    assert_eq!(dev.bank(ParamBank::Committed)?, v1_slots(&previous));
    let new = v2_image(&factory, 7.0)?;
    assert_ne!(new.crc32c(), new.v1.crc32c());
    dev.ack(&Message::ParamDiscard)?;
    for (id, bits) in (0u16..).zip(slots_v2(&new)) {
        let r = dev.set(id, bits)?;
        if id < 26 {
            assert!(matches!(r, Message::Ack(_)), "{id}: {r:?}");
        } else {
            assert!(
                matches!(r, Message::Nak(k) if k.code == ErrorCode::UnknownParam),
                "{id}: {r:?}"
            );
        }
    }
    // Beyond the v2 count too.
    for id in [39, 40, u16::MAX] {
        let r = dev.set(id, 0)?;
        assert!(
            matches!(r, Message::Nak(k) if k.code == ErrorCode::UnknownParam),
            "{id}: {r:?}"
        );
    }
    assert_eq!(dev.bank(ParamBank::Staged)?, v1_slots(&new.v1));
    for id in (26..39u16).chain([39, u16::MAX]) {
        for bank in [ParamBank::Staged, ParamBank::Committed] {
            assert_eq!(dev.get(id, bank)?, Err(ErrorCode::UnknownParam), "{id}");
        }
    }
    let r = dev.commit(new.crc32c())?;
    assert!(
        matches!(r, Message::Nak(k) if k.code == ErrorCode::CrcMismatch),
        "{r:?}"
    );
    assert_eq!(dev.bank(ParamBank::Committed)?, v1_slots(&previous));
    assert_eq!(dev.bank(ParamBank::Staged)?, v1_slots(&new.v1));
    dev.ack(&Message::ParamDiscard)?;
    assert_eq!(dev.bank(ParamBank::Staged)?, v1_slots(&previous));
    dev.write(&v1_slots(&new.v1), new.v1.crc32c())?;
    assert_eq!(dev.bank(ParamBank::Committed)?, v1_slots(&new.v1));
    assert_eq!(dev.sim.committed(), &new.v1);
    Ok(())
}

/// Runs a host [`compassd_protocol::Client`] against the simulator until its write-back concludes.
fn run_write_back(
    sim: &mut Simulator,
    client: &mut compassd_protocol::Client,
) -> Option<compassd_protocol::WriteOutcome> {
    let now = std::time::Instant::now();
    for _ in 0..10_000 {
        while let Some(bytes) = client.poll_transmit() {
            let reply = sim.handle_bytes(&bytes);
            client.handle_bytes(&reply, now);
        }
        while let Some(e) = client.poll_event() {
            if let compassd_protocol::Event::WriteBack { outcome, .. } = e {
                return Some(outcome);
            }
        }
        if client.is_idle() {
            break;
        }
    }
    None
}

/// The host's write-back of a v2 image (`Client::write_back_v2`, what `write_image_v2` runs for a schema-2
/// module) refused part-way by an out-of-range temperature slot: it reports the previous calibration in force
/// with the refused slot, having discarded (staged = committed = previous, read over the wire); the next,
/// correct image is then verified in force.
#[test]
fn host_write_back_v2_refused_part_way_reports_the_previous_image() -> Result<(), String> {
    use compassd_protocol::{
        Client, ParamImageV2, RequestError, WriteFailure, WriteOutcome, PARAM_IMAGE_LEN_V2,
    };
    let mut dev = Bench::new(2, None)?;
    let factory = *dev.sim.factory_image();
    let previous = v2_image(&factory, 8.0)?;
    let mut client = Client::new(compassd_protocol::ClientConfig::default(), 0x3C5A);
    client.write_back_v2(&previous, std::time::Instant::now());
    assert_eq!(
        run_write_back(&mut dev.sim, &mut client),
        Some(WriteOutcome::NewInForce {
            crc: previous.crc32c(),
            calibration_id: previous.v1.calibration_id()
        })
    );
    let new = v2_image(&factory, 9.0)?;
    // The same image with slot 33 (k_s,m,x) just beyond 0.02 /°C; `from_bytes` does not validate.
    let mut bytes: [u8; PARAM_IMAGE_LEN_V2] = new.to_bytes();
    bytes[4 * 33..4 * 34].copy_from_slice(&beyond(0.02).to_le_bytes());
    let bad = ParamImageV2::from_bytes(&bytes);
    client.write_back_v2(&bad, std::time::Instant::now());
    assert_eq!(
        run_write_back(&mut dev.sim, &mut client),
        Some(WriteOutcome::PreviousInForce {
            crc: previous.crc32c(),
            calibration_id: previous.v1.calibration_id(),
            why: WriteFailure::Staging {
                id: 33,
                error: RequestError::Nak {
                    code: ErrorCode::OutOfRange
                }
            }
        })
    );
    assert_eq!(dev.bank(ParamBank::Committed)?, slots_v2(&previous));
    assert_eq!(dev.bank(ParamBank::Staged)?, slots_v2(&previous));
    client.write_back_v2(&new, std::time::Instant::now());
    assert_eq!(
        run_write_back(&mut dev.sim, &mut client),
        Some(WriteOutcome::NewInForce {
            crc: new.crc32c(),
            calibration_id: new.v1.calibration_id()
        })
    );
    assert_eq!(dev.bank(ParamBank::Committed)?, slots_v2(&new));
    assert_eq!(dev.bank(ParamBank::Staged)?, slots_v2(&new));
    Ok(())
}

/// To a schema-1 module the host must not run the 39-slot write-back (5.6 rules 1–2): if it does, the module
/// refuses slot 26 of the baseline read and nothing is written or claimed (the outcome is "unknown", the
/// banks are as before); the 26-slot write-back of the image's v1 part (what `write_image_v2` sends to a
/// schema-1 module) is verified with the 104-byte CRC.
#[test]
fn host_write_back_to_a_schema_1_module_writes_only_the_v1_slots() -> Result<(), String> {
    use compassd_protocol::{Client, WriteOutcome};
    let mut dev = Bench::new(1, None)?;
    let factory = *dev.sim.factory_image();
    let v1_slots = |image: &ParamImage| -> Vec<u32> {
        (0..26u16)
            .map(|id| image.get_bits(ParamId(id)).unwrap_or(0))
            .collect()
    };
    let new = v2_image(&factory, 10.0)?;
    let mut client = Client::new(compassd_protocol::ClientConfig::default(), 0x3C5A);
    client.write_back_v2(&new, std::time::Instant::now());
    let outcome = run_write_back(&mut dev.sim, &mut client);
    assert!(
        matches!(outcome, Some(WriteOutcome::Unknown { .. })),
        "{outcome:?}"
    );
    assert_eq!(dev.bank(ParamBank::Committed)?, v1_slots(&factory));
    assert_eq!(dev.bank(ParamBank::Staged)?, v1_slots(&factory));
    client.write_back(new.v1, std::time::Instant::now());
    assert_eq!(
        run_write_back(&mut dev.sim, &mut client),
        Some(WriteOutcome::NewInForce {
            crc: new.v1.crc32c(),
            calibration_id: new.v1.calibration_id()
        })
    );
    assert_eq!(dev.bank(ParamBank::Committed)?, v1_slots(&new.v1));
    Ok(())
}
