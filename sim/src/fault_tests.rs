//! Fault injection tests: every fault at the state-machine level (deterministic, no I/O), then unplug on
//! a real pty. No fixed sleeps: pty waits are for data or state changes, bounded by a timeout.

use std::collections::HashSet;
use std::path::Path;
use std::time::Duration;

use compassd_protocol::{
    encode, Decoder, ErrorCode, Frame, Message, ParamBank, ParamCommit, ParamGet, ParamId,
    ParamImage, ParamSet, Sample, StreamCommand, StreamControl, StreamSet,
};
use tokio::io::AsyncReadExt;
use tokio_serial::SerialPortBuilderExt;
use tokio_util::sync::CancellationToken;

use super::*;

type TestResult = Result<(), Box<dyn std::error::Error>>;

const WAIT: Duration = Duration::from_secs(20);

fn scenario_with(faults: &str) -> Result<Scenario, crate::ScenarioError> {
    Scenario::from_toml_str(&format!("[faults]\n{faults}"))
}

fn sim(scenario: Scenario) -> Result<Simulator, SimError> {
    Simulator::new(&SimConfig::new(scenario, 9))
}

/// Ticks in 50 ms steps up to `end_us`, returning every byte sent.
fn run_to(sim: &mut Simulator, end_us: u64) -> Vec<u8> {
    let mut out = Vec::new();
    let mut t = sim.now_us();
    while t < end_us {
        t = (t + 50_000).min(end_us);
        out.extend(sim.tick(t));
    }
    out
}

fn frames_of(bytes: &[u8]) -> (Vec<Frame>, Decoder) {
    let mut d = Decoder::new();
    let frames = d.feed(bytes).filter_map(Result::ok).collect();
    (frames, d)
}

fn samples(frames: &[Frame]) -> Vec<Sample> {
    frames
        .iter()
        .filter_map(|f| match &f.message {
            Message::Sample(s) => Some(*s),
            _ => None,
        })
        .collect()
}

fn cmd(msg: &Message, seq: u16) -> Vec<u8> {
    encode(msg, seq).unwrap_or_default()
}

/// The only reply in `bytes` (stream frames ignored).
fn reply(bytes: &[u8]) -> Option<Message> {
    let (frames, _) = frames_of(bytes);
    frames.into_iter().map(|f| f.message).find(|m| {
        !matches!(
            m,
            Message::Sample(_) | Message::Heading(_) | Message::Status(_)
        )
    })
}

fn set(id: ParamId, v: f32) -> Message {
    Message::ParamSet(ParamSet::new(id, v))
}

fn commit(image: &ParamImage) -> Message {
    Message::ParamCommit(ParamCommit {
        image_crc: image.crc32c(),
    })
}

/// Bit errors, drops, duplicates and garbage: the host decoder accepts exactly the frames that were not
/// corrupted, never a corrupted one, and counts errors; the faulty stream is the clean stream (same seed)
/// with bytes damaged, nothing else.
#[test]
fn byte_faults_are_detected_and_never_accepted() -> TestResult {
    let faults = "bit_error_rate = 1e-3\ndrop_byte_rate = 5e-4\nduplicate_byte_rate = 5e-4\n\
                  garbage_burst = { rate_per_s = 2.0, max_len = 64, sync_probability = 0.7 }\n";
    let mut faulty = sim(scenario_with(faults)?)?;
    let mut clean = sim(Scenario::default())?;
    let bad = run_to(&mut faulty, 30_000_000);
    let good = run_to(&mut clean, 30_000_000);
    let (clean_frames, clean_dec) = frames_of(&good);
    assert_eq!(clean_dec.stats().errors(), 0);
    let c = faulty.fault_counters();
    assert_eq!(c.frames_transmitted, clean_frames.len() as u64);
    assert!(
        c.bytes_flipped > 50 && c.bytes_dropped > 20 && c.bytes_duplicated > 20,
        "{c:?}"
    );
    assert!(c.garbage_bursts > 30 && c.garbage_fake_syncs > 10, "{c:?}");
    assert!(c.frames_corrupted > 100, "{c:?}");
    assert!(c.frames_corrupted <= c.bytes_flipped + c.bytes_dropped + c.bytes_duplicated);

    let known: HashSet<Vec<u8>> = clean_frames
        .iter()
        .map(|f| cmd(&f.message, f.header.seq))
        .collect();
    let (accepted, dec) = frames_of(&bad);
    for f in &accepted {
        assert!(
            known.contains(&cmd(&f.message, f.header.seq)),
            "accepted a frame the device never sent: {f:?}"
        );
    }
    let st = dec.stats();
    println!(
        "injected {c:?}\ndecoder: ok {} bad_crc {} too_long {} version {} short {} skipped {}",
        st.frames_ok(),
        st.bad_crc(),
        st.payload_too_long(),
        st.unsupported_version(),
        st.payload_too_short(),
        st.bytes_skipped()
    );
    assert!(c.frames_corrupted_decodable > 0, "{c:?}");
    assert_eq!(
        st.frames_ok(),
        c.frames_transmitted - c.frames_corrupted + c.frames_corrupted_decodable
    );
    // Most corrupted frames are seen as a bad CRC (a damaged sync or length shows up otherwise).
    let bad_crc = st.bad_crc() as f64;
    let corrupted = c.frames_corrupted as f64;
    assert!(bad_crc > 0.7 * corrupted && bad_crc < 1.5 * corrupted + 20.0);
    // The same seed gives the same faults.
    let mut again = sim(scenario_with(faults)?)?;
    assert_eq!(run_to(&mut again, 30_000_000), bad);
    Ok(())
}

/// A fault has its own random stream: the truth and the frames do not change when faults are enabled.
#[test]
fn faults_do_not_change_motion_or_noise() -> TestResult {
    let dir = tempfile::tempdir()?;
    let run = |faults: &str, truth: &str| -> Result<Vec<u8>, Box<dyn std::error::Error>> {
        let mut s = Simulator::new(&SimConfig {
            truth_path: Some(dir.path().join(truth)),
            ..SimConfig::new(scenario_with(faults)?, 4)
        })?;
        let out = run_to(&mut s, 10_000_000);
        s.flush_truth()?;
        Ok(out)
    };
    let a = run("", "a.csv")?;
    let b = run("bit_error_rate = 1e-2\nnak_param_set = 0.5\n", "b.csv")?;
    assert_ne!(a, b);
    assert_eq!(
        std::fs::read(dir.path().join("a.csv"))?,
        std::fs::read(dir.path().join("b.csv"))?
    );
    Ok(())
}

/// A stall: the device stops sending but keeps measuring; the sequence gaps the host sees add up to the
/// frames dropped, and sample counters jump over the stalled measurements.
#[test]
fn stalls_drop_frames_but_the_device_keeps_measuring() -> TestResult {
    let mut s = sim(scenario_with(
        "stall = { rate_per_s = 0.5, duration_s = 0.3 }\n",
    )?)?;
    let (frames, dec) = frames_of(&run_to(&mut s, 20_000_000));
    assert_eq!(dec.stats().errors(), 0);
    let c = s.fault_counters();
    assert!(c.stalls >= 4, "{c:?}");
    assert!(c.frames_dropped_stall > 100, "{c:?}");
    let gaps: u64 = frames
        .windows(2)
        .map(|w| u64::from(w[1].header.seq.wrapping_sub(w[0].header.seq)) - 1)
        .sum();
    assert_eq!(gaps, c.frames_dropped_stall);
    let samples = samples(&frames);
    let jumps = samples
        .windows(2)
        .filter(|w| w[1].counter != w[0].counter + 1)
        .count();
    assert!(jumps as u64 >= c.stalls - 1);
    assert_eq!(
        samples.last().map(|s| s.counter),
        Some(2000),
        "measurements continue during stalls"
    );
    Ok(())
}

#[test]
fn nak_and_silent_parameter_writes() -> TestResult {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios");
    // nak.toml: every PARAM_SET is refused with BUSY and nothing is staged.
    let mut s = sim(Scenario::load(&dir.join("nak.toml"))?)?;
    s.tick(0);
    let r = reply(&s.handle_bytes(&cmd(&set(ParamId::MAG_BIAS_X, 3.0), 7)));
    assert!(
        matches!(r, Some(Message::Nak(n)) if n.seq == 7 && n.code == ErrorCode::Busy),
        "{r:?}"
    );
    assert_eq!(s.staged(), s.committed());
    assert_eq!(s.fault_counters().param_set_naks, 1);

    // silent.toml: PARAM_SET works, PARAM_COMMIT is never answered and commits nothing.
    let mut s = sim(Scenario::load(&dir.join("silent.toml"))?)?;
    s.tick(0);
    let r = reply(&s.handle_bytes(&cmd(&set(ParamId::MAG_BIAS_X, 3.0), 1)));
    assert!(matches!(r, Some(Message::Ack(_))));
    let staged = *s.staged();
    for seq in 2..5 {
        assert_eq!(reply(&s.handle_bytes(&cmd(&commit(&staged), seq))), None);
    }
    assert_ne!(s.committed(), &staged);
    assert_eq!(s.fault_counters().commit_silenced, 3);

    // silent_param_set: no reply, nothing staged; with silent_applies the value is staged.
    for (applies, staged_changes) in [(false, false), (true, true)] {
        let mut s = sim(scenario_with(&format!(
            "silent_param_set = \"always\"\nsilent_applies = {applies}\n"
        ))?)?;
        s.tick(0);
        assert_eq!(
            reply(&s.handle_bytes(&cmd(&set(ParamId::MAG_BIAS_X, 3.0), 1))),
            None
        );
        assert_eq!(s.staged() != s.committed(), staged_changes);
        assert_eq!(s.fault_counters().param_set_silenced, 1);
    }

    // nak_commit: BUSY, nothing written; a rate of 0.5 refuses about half.
    let mut s = sim(scenario_with("nak_commit = 0.5\n")?)?;
    s.tick(0);
    s.handle_bytes(&cmd(&set(ParamId::MAG_BIAS_X, 3.0), 1));
    let staged = *s.staged();
    let mut naks = 0;
    for seq in 0..200 {
        match reply(&s.handle_bytes(&cmd(&commit(&staged), seq))) {
            Some(Message::Nak(n)) if n.code == ErrorCode::Busy => naks += 1,
            Some(Message::CommitDone(d)) if d.status == ErrorCode::Ok => {}
            other => return Err(format!("unexpected {other:?}").into()),
        }
    }
    assert!((70..=130).contains(&naks), "{naks} NAKs of 200");
    assert_eq!(s.fault_counters().commit_naks, naks);
    assert_eq!(s.committed(), &staged);
    Ok(())
}

/// power_loss.toml: the 10th PARAM_SET is answered, then the device resets: staged values lost,
/// committed image kept, sequence numbers, counters and timestamps restart, STATUS at boot; a commit of
/// what the host believes it staged is refused.
#[test]
fn power_loss_after_stage() -> TestResult {
    let dir = tempfile::tempdir()?;
    let flash = dir.path().join("flash.bin");
    let scenario = Scenario::load(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/power_loss.toml"),
    )?;
    let mut s = Simulator::new(&SimConfig {
        flash_path: Some(flash.clone()),
        ..SimConfig::new(scenario, 2)
    })?;
    run_to(&mut s, 1_000_000);
    // PARAM_SETs 1..=3 and a commit: image A.
    for i in 0..3u16 {
        let r = reply(&s.handle_bytes(&cmd(&set(ParamId::mag_bias(i), 1.5), i)));
        assert!(matches!(r, Some(Message::Ack(_))));
    }
    let a = *s.staged();
    let r = reply(&s.handle_bytes(&cmd(&commit(&a), 3)));
    assert!(matches!(r, Some(Message::CommitDone(d)) if d.stored_crc == a.crc32c()));
    // PARAM_SETs 4..=10: the 10th is acknowledged, then power goes.
    let mut intended = a;
    for i in 0..7u16 {
        let id = ParamId::accel_bias(i % 3);
        let v = f32::from(i) + 0.25;
        intended.set(id, v).map_err(|e| format!("{e:?}"))?;
        let r = reply(&s.handle_bytes(&cmd(&set(id, v), 10 + i)));
        assert!(
            matches!(r, Some(Message::Ack(a)) if a.seq == 10 + i),
            "{i}: {r:?}"
        );
    }
    assert!(!s.powered());
    assert_eq!(s.fault_counters().power_losses, 1);
    assert!(s
        .handle_bytes(&cmd(&Message::DeviceInfoRequest, 50))
        .is_empty());
    // Off for 0.5 s: silence, then STATUS with sequence 0 and samples from counter 0, timestamp 0.
    let (frames, _) = frames_of(&run_to(&mut s, 1_400_000));
    assert!(frames.is_empty());
    let (frames, _) = frames_of(&run_to(&mut s, 2_000_000));
    let first = frames.first().ok_or("nothing after the boot")?;
    assert!(
        matches!(first.message, Message::Status(st) if st.uptime_s == 0 && st.rx_frames_ok == 0)
    );
    assert_eq!(first.header.seq, 0);
    let smp = samples(&frames);
    assert_eq!(
        smp.first().map(|x| (x.counter, x.timestamp_us)),
        Some((0, 0))
    );
    assert!(s.powered() && s.boots() == 1);
    assert_eq!(s.staged(), &a);
    assert_eq!(s.committed(), &a);
    let r = reply(&s.handle_bytes(&cmd(&commit(&intended), 60)));
    assert!(
        matches!(r, Some(Message::Nak(n)) if n.code == ErrorCode::CrcMismatch),
        "{r:?}"
    );
    // Only once.
    for i in 0..20u16 {
        let r = reply(&s.handle_bytes(&cmd(&set(ParamId::mag_bias(0), 2.0), 100 + i)));
        assert!(matches!(r, Some(Message::Ack(_))));
    }
    assert_eq!(s.fault_counters().power_losses, 1);
    Ok(())
}

/// Power loss during the second commit: COMMIT_DONE never comes, the flash holds the old image (the new
/// one only half written to the temporary file, never renamed in), and after the restart the committed
/// CRC is the old one, also for a fresh power-up from the same flash file.
#[test]
fn power_loss_during_commit_keeps_the_old_image() -> TestResult {
    let dir = tempfile::tempdir()?;
    let flash = dir.path().join("flash.bin");
    let config = SimConfig {
        flash_path: Some(flash.clone()),
        ..SimConfig::new(
            scenario_with("power_loss = { at = \"during_commit\", commit = 2, off_s = 0.1 }\n")?,
            2,
        )
    };
    let mut s = Simulator::new(&config)?;
    run_to(&mut s, 200_000);
    s.handle_bytes(&cmd(&set(ParamId::MAG_BIAS_X, 4.0), 1));
    let old = *s.staged();
    let r = reply(&s.handle_bytes(&cmd(&commit(&old), 2)));
    assert!(matches!(r, Some(Message::CommitDone(d)) if d.status == ErrorCode::Ok));
    s.handle_bytes(&cmd(&set(ParamId::MAG_BIAS_X, -9.0), 3));
    let new = *s.staged();
    let out = s.handle_bytes(&cmd(&commit(&new), 4));
    assert_eq!(reply(&out), None, "no COMMIT_DONE");
    assert!(!s.powered());
    let store = FlashStore::new(&flash);
    assert!(matches!(store.boot(), BootImage::Valid { image, .. } if image == old));
    let partial = std::fs::metadata(store.temp_path())?.len();
    assert!(partial > 0 && partial < std::fs::metadata(&flash)?.len());
    run_to(&mut s, 1_000_000);
    assert!(s.powered());
    assert_eq!(s.committed().crc32c(), old.crc32c());
    assert_eq!(s.staged(), &old);
    let get = Message::ParamGet(ParamGet {
        id: ParamId::MAG_BIAS_X,
        bank: ParamBank::Committed,
    });
    let r = reply(&s.handle_bytes(&cmd(&get, 5)));
    assert!(
        matches!(r, Some(Message::ParamValue(v)) if Some(v.value_bits) == old.get_bits(ParamId::MAG_BIAS_X))
    );
    drop(s);
    let fresh = Simulator::new(&config)?;
    assert_eq!(fresh.committed().crc32c(), old.crc32c());
    // The next commit works (the temporary file is simply overwritten).
    let mut s = fresh;
    s.tick(0);
    s.handle_bytes(&cmd(&set(ParamId::MAG_BIAS_X, -9.0), 1));
    let r = reply(&s.handle_bytes(&cmd(&commit(&new), 2)));
    assert!(matches!(r, Some(Message::CommitDone(d)) if d.stored_crc == new.crc32c()));
    assert!(matches!(store.boot(), BootImage::Valid { image, .. } if image == new));
    Ok(())
}

/// A reboot mid-stream: sequence numbers, sample counter and timestamps restart, STATUS at boot, the
/// stream comes back at the power-up rate, the truth file counts boots; repeated with `every_s`.
#[test]
fn reboot_restarts_counters() -> TestResult {
    let dir = tempfile::tempdir()?;
    let truth = dir.path().join("truth.csv");
    let mut s = Simulator::new(&SimConfig {
        truth_path: Some(truth.clone()),
        ..SimConfig::new(
            scenario_with("[[faults.reboot]]\nat_s = 2.0\noff_s = 0.25\nevery_s = 3.0\n")?,
            3,
        )
    })?;
    run_to(&mut s, 1_000_000);
    let start = Message::StreamControl(StreamControl {
        command: StreamCommand::Start,
        streams: StreamSet::SAMPLE,
        rate_hz: 20,
    });
    assert!(matches!(
        reply(&s.handle_bytes(&cmd(&start, 1))),
        Some(Message::Ack(_))
    ));
    let (before, _) = frames_of(&run_to(&mut s, 2_000_000));
    assert!(before
        .iter()
        .all(|f| !matches!(f.message, Message::Heading(_))));
    let (after, _) = frames_of(&run_to(&mut s, 3_000_000));
    let first = after.first().ok_or("nothing after the reboot")?;
    assert_eq!(first.header.seq, 0);
    assert!(matches!(first.message, Message::Status(st) if st.uptime_s == 0));
    let smp = samples(&after);
    // Back at 100 Hz from 2.25 s to 3.0 s inclusive: 76 samples, counters and timestamps from 0, HEADING.
    assert_eq!(smp.len(), 76);
    assert!(smp
        .iter()
        .enumerate()
        .all(|(i, x)| x.counter == i as u32 && x.timestamp_us == i as u32 * 10_000));
    assert!(after
        .iter()
        .any(|f| matches!(f.message, Message::Heading(_))));
    for w in after.windows(2) {
        assert_eq!(w[1].header.seq, w[0].header.seq.wrapping_add(1));
    }
    assert_eq!((s.boots(), s.fault_counters().reboots), (1, 1));
    assert_eq!(s.uptime_us(), 750_000);
    run_to(&mut s, 5_500_000);
    assert_eq!(s.fault_counters().reboots, 2);
    s.flush_truth()?;
    let text = std::fs::read_to_string(&truth)?;
    // The `boot` column, found by its name in the header.
    let column = crate::TRUTH_HEADER
        .split(',')
        .position(|c| c == "boot")
        .ok_or("no boot column")?;
    let boot_of = |l: &str| l.split(',').nth(column).map(str::to_owned);
    let boots: Vec<String> = text.lines().skip(1).filter_map(boot_of).collect();
    assert!(["0", "1", "2"].iter().all(|b| boots.iter().any(|x| x == b)));
    let row_after = text
        .lines()
        .skip(1)
        .find(|l| boot_of(l).as_deref() == Some("1"))
        .ok_or("no row after the reboot")?;
    assert!(row_after.starts_with("0,0.000000,"), "{row_after}");
    Ok(())
}

/// Unplug at the state-machine level: frames during the window are lost and counted, input is not
/// heard, the stream resumes afterwards; with `reboot = true` the module boots at the replug.
#[test]
fn unplug_window_loses_frames() -> TestResult {
    for reboot in [false, true] {
        let mut s = sim(scenario_with(&format!(
            "[[faults.unplug]]\nat_s = 1.0\nduration_s = 0.5\nreboot = {reboot}\n"
        ))?)?;
        let (before, _) = frames_of(&run_to(&mut s, 1_200_000));
        assert!(!s.plugged_in());
        assert!(samples(&before).iter().all(|x| x.timestamp_us < 1_000_000));
        assert!(s
            .handle_bytes(&cmd(&Message::DeviceInfoRequest, 1))
            .is_empty());
        let (after, _) = frames_of(&run_to(&mut s, 2_000_000));
        assert!(s.plugged_in());
        let c = s.fault_counters();
        assert_eq!(c.unplugs, 1);
        assert_eq!(
            c.frames_dropped_unplugged,
            50 + 5,
            "50 samples + 5 headings"
        );
        let smp = samples(&after);
        if reboot {
            assert_eq!(c.reboots, 1);
            assert_eq!(after.first().map(|f| f.header.seq), Some(0));
            assert_eq!(smp.first().map(|x| x.counter), Some(0));
        } else {
            assert_eq!(c.reboots, 0);
            assert_eq!(smp.first().map(|x| x.counter), Some(150));
        }
    }
    Ok(())
}

/// A truth row: counter, heading, still, disturbed.
type Row = (u32, f64, bool, bool);
type Error = Box<dyn std::error::Error>;

fn truth_rows(path: &Path) -> Result<Vec<Row>, Error> {
    let text = std::fs::read_to_string(path)?;
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some(TRUTH_HEADER));
    let mut out = Vec::new();
    for l in lines {
        let f: Vec<&str> = l.split(',').collect();
        let (Some(c), Some(h), Some(st), Some(d)) = (f.first(), f.get(2), f.get(5), f.get(6))
        else {
            return Err(format!("bad row {l}").into());
        };
        out.push((c.parse()?, h.parse()?, *st == "1", *d == "1"));
    }
    Ok(out)
}

/// Magnets by time window and by pose: the SAMPLE magnetometer moves by the magnet's counts exactly there
/// (and nowhere else: same noise as without), and the truth file marks those rows `disturbed`.
#[test]
fn magnets_by_window_and_by_pose() -> TestResult {
    let dir = tempfile::tempdir()?;
    let stations = "[motion]\nkind = \"stations\"\n\
        [[motion.stations]]\nyaw_pitch_roll_deg = [10.0, 0.0, 0.0]\nstill_s = 2.0\ndisturbance_ut = [0.0, 0.0, 0.0]\n\
        [[motion.stations]]\nyaw_pitch_roll_deg = [100.0, 0.0, 0.0]\nstill_s = 2.0\ndisturbance_ut = [0.0, 0.0, 0.0]\n\
        [[motion.stations]]\nyaw_pitch_roll_deg = [200.0, 0.0, 0.0]\nstill_s = 2.0\ndisturbance_ut = [0.0, 0.0, 0.0]\n";
    let run = |faults: &str, name: &str| -> Result<(Vec<Sample>, Vec<Row>, FaultCounters), Error> {
        let path = dir.path().join(name);
        let mut s = Simulator::new(&SimConfig {
            truth_path: Some(path.clone()),
            ..SimConfig::new(
                Scenario::from_toml_str(&format!("{stations}[faults]\n{faults}"))?,
                6,
            )
        })?;
        let (frames, _) = frames_of(&run_to(&mut s, 9_000_000));
        s.flush_truth()?;
        Ok((samples(&frames), truth_rows(&path)?, s.fault_counters()))
    };
    let (clean, clean_truth, _) = run("", "clean.csv")?;
    assert!(clean_truth.iter().all(|r| !r.3));
    let (win, win_truth, wc) = run(
        "[[faults.magnet]]\nfield_ut = [30.0, 0.0, -20.0]\nat_s = 1.0\nduration_s = 0.5\n",
        "win.csv",
    )?;
    let (pose, pose_truth, pc) = run(
        "[[faults.magnet]]\nfield_ut = [0.0, 40.0, 0.0]\nposes = [1]\n",
        "pose.csv",
    )?;
    for (faulty, truth, counters, inside) in [
        (
            &win,
            &win_truth,
            wc,
            Box::new(|x: &Sample, _: &Row| (1_000_000..1_500_000).contains(&x.timestamp_us))
                as Box<dyn Fn(&Sample, &Row) -> bool>,
        ),
        (
            &pose,
            &pose_truth,
            pc,
            Box::new(|_: &Sample, r: &Row| r.2 && (r.1 - 100.0).abs() < 1e-6),
        ),
    ] {
        assert_eq!(faulty.len(), clean.len());
        let mut disturbed = 0;
        for ((f, c), r) in faulty.iter().zip(&clean).zip(truth.iter()) {
            assert_eq!(f.counter, r.0);
            let moved = f.mag_set_raw != c.mag_set_raw || f.mag_reset_raw != c.mag_reset_raw;
            assert_eq!(f.accel_raw, c.accel_raw, "accelerometer untouched");
            if inside(f, r) {
                assert!(moved && r.3, "sample {} not disturbed", f.counter);
                disturbed += 1;
                // The offset (set + reset) / 2 does not move, the differential field does.
                for k in 0..3 {
                    let so = i32::from(f.mag_set_raw[k]) + i32::from(f.mag_reset_raw[k]);
                    let co = i32::from(c.mag_set_raw[k]) + i32::from(c.mag_reset_raw[k]);
                    assert!((so - co).abs() <= 1);
                }
            } else {
                assert!(!moved && !r.3, "sample {} disturbed", f.counter);
            }
        }
        // The script repeats: pose 1 comes again in the second run.
        assert!(disturbed >= 50);
        assert_eq!(counters.magnet_samples, disturbed);
    }
    Ok(())
}

/// `faults.temperature_ramp_c_per_s`: the temperature rises and the bridge offset `(set + reset) / 2`
/// follows the module's tempco, while `(set - reset) / 2` moves only by the sensitivity and bias tempco.
#[test]
fn temperature_ramp_moves_the_bridge_offset() -> TestResult {
    let scenario = Scenario::from_toml_str(
        "[motion]\nkind = \"stations\"\n[[motion.stations]]\nyaw_pitch_roll_deg = [30.0, 0.0, 0.0]\n\
         still_s = 30.0\ndisturbance_ut = [0.0, 0.0, 0.0]\n[faults]\ntemperature_ramp_c_per_s = 1.0\n",
    )?;
    let mut s = sim(scenario.clone())?;
    let module = s.module().clone();
    let smp = samples(&frames_of(&run_to(&mut s, 20_000_000)).0);
    let mean =
        |xs: &[Sample], f: &dyn Fn(&Sample) -> f64| xs.iter().map(f).sum::<f64>() / xs.len() as f64;
    let (early, late) = (smp.get(..100).ok_or("few")?, smp.get(1900..).ok_or("few")?);
    let dt = mean(late, &|x| f64::from(x.temperature_raw) / 100.0)
        - mean(early, &|x| f64::from(x.temperature_raw) / 100.0);
    assert!((dt - 19.0).abs() < 0.2, "temperature rose {dt} °C");
    for k in 0..3 {
        let off = |x: &Sample| (f64::from(x.mag_set_raw[k]) + f64::from(x.mag_reset_raw[k])) / 2.0;
        let diff = |x: &Sample| (f64::from(x.mag_set_raw[k]) - f64::from(x.mag_reset_raw[k])) / 2.0;
        let want = module.bridge_offset_tempco_counts_per_c[k] * dt;
        let got = mean(late, &off) - mean(early, &off);
        assert!(
            (got - want).abs() < 0.5,
            "axis {k}: offset moved {got}, want {want}"
        );
        // The field reading moves only by the module's sensitivity and bias tempco (about 25 °C).
        let temp = |xs: &[Sample]| mean(xs, &|x| f64::from(x.temperature_raw) / 100.0) - 25.0;
        let (ks, kb, b) = (
            module.mag_tempco.scale_per_c[k],
            module.mag_tempco.bias_counts_per_c[k],
            module.mag.scalar.bias[k],
        );
        let want_late = (mean(early, &diff) - b - kb * temp(early)) * (1.0 + ks * temp(late))
            / (1.0 + ks * temp(early))
            + b
            + kb * temp(late);
        assert!(
            (mean(late, &diff) - want_late).abs() < 0.5,
            "axis {k}: field reading {} at the end, want {want_late}",
            mean(late, &diff)
        );
    }
    // Both places at once with different values is refused.
    assert!(Scenario::from_toml_str(
        "[motion_settings]\ntemperature_ramp_c_per_s = 0.5\n[faults]\ntemperature_ramp_c_per_s = 1.0\n"
    )
    .is_err());
    Ok(())
}

#[test]
fn fault_keys_are_checked() {
    for bad in [
        "bit_error_rate = 2.0\n",
        "drop_byte_rate = -0.1\n",
        "bit_errors = 1e-3\n",
        "nak_param_set = \"sometimes\"\n",
        "nak_commit = 1.5\n",
        "stall = { rate_per_s = 1.0, duration_s = 0.0 }\n",
        "stall = { rate_per_s = 1.0 }\n",
        "garbage_burst = { rate_per_s = 1.0, max_len = 0 }\n",
        "[[unplug]]\nat_s = 1.0\nduration_s = 2.0\nevery_s = 1.0\n",
        "[[unplug]]\nat_s = -1.0\nduration_s = 2.0\n",
        "[[reboot]]\nat = 1.0\n",
        "power_loss = { at = \"before_boot\" }\n",
        "power_loss = { at = \"after_stage\", param_set = 0 }\n",
        "[[magnet]]\nfield_ut = [1.0, 0.0, 0.0]\n",
        "[[magnet]]\nfield_ut = [1.0, 0.0, 0.0]\nposes = [1]\nat_s = 1.0\nduration_s = 1.0\n",
        "[[magnet]]\nfield_ut = [1.0, 0.0, 0.0]\nposes = [99]\n",
    ] {
        let text = bad
            .replace("[[unplug]]", "[[faults.unplug]]")
            .replace("[[reboot]]", "[[faults.reboot]]")
            .replace("[[magnet]]", "[[faults.magnet]]");
        let text = if text.starts_with("[[") {
            text
        } else {
            format!("[faults]\n{text}")
        };
        assert!(Scenario::from_toml_str(&text).is_err(), "accepted: {bad}");
    }
    assert_eq!(
        Scenario::from_toml_str("")
            .map(|s| s.faults)
            .unwrap_or_else(|_| Faults {
                bit_error_rate: 1.0,
                ..Faults::default()
            }),
        Faults::default()
    );
}

/// faults.toml runs for 70 s of device time with every stream fault it lists.
#[test]
fn faults_toml_injects_what_it_says() -> TestResult {
    let scenario =
        Scenario::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/faults.toml"))?;
    let mut s = sim(scenario)?;
    let (frames, dec) = frames_of(&run_to(&mut s, 70_000_000));
    let c = s.fault_counters();
    println!("faults.toml, 70 s: {c:?}");
    assert_eq!((c.unplugs, c.reboots), (1, 1));
    assert!(
        c.garbage_bursts >= 5 && c.stalls >= 1 && c.frames_corrupted >= 5,
        "{c:?}"
    );
    assert!(c.magnet_samples == 500, "{c:?}");
    assert_eq!(
        dec.stats().frames_ok(),
        c.frames_transmitted - c.frames_corrupted
    );
    assert!(!frames.is_empty());
    Ok(())
}

// ---------------------------------------------------------------------------------------------------
// Unplug on a real pty.

/// Reads from the port until it ends (EOF or an error), bounded by [`WAIT`]; returns the bytes read.
async fn read_until_gone(
    port: &mut tokio_serial::SerialStream,
) -> Result<usize, Box<dyn std::error::Error>> {
    let mut buf = vec![0u8; 4096];
    let mut total = 0;
    tokio::time::timeout(WAIT, async {
        loop {
            match port.read(&mut buf).await {
                Ok(0) | Err(_) => return,
                Ok(n) => total += n,
            }
        }
    })
    .await?;
    Ok(total)
}

async fn first_sample(path: &Path) -> Result<Sample, Box<dyn std::error::Error>> {
    let mut port = tokio_serial::new(path.to_string_lossy(), 115_200).open_native_async()?;
    let mut dec = Decoder::new();
    let mut buf = vec![0u8; 4096];
    tokio::time::timeout(WAIT, async {
        loop {
            let n = port.read(&mut buf).await?;
            if n == 0 {
                return Err("end of file".into());
            }
            for f in dec.feed(buf.get(..n).unwrap_or_default()).flatten() {
                if let Message::Sample(s) = f.message {
                    return Ok(s);
                }
            }
        }
    })
    .await?
}

/// The host's read ends when the link is unplugged; the handle reports the unplug and the new pty, which
/// streams again (the module kept running: its sample counter went on).
#[tokio::test]
async fn pty_unplug_ends_the_read_and_the_new_path_works() -> TestResult {
    let scenario = scenario_with("[[faults.unplug]]\nat_s = 2.0\nduration_s = 2.0\n")?;
    let token = CancellationToken::new();
    let handle = run_on_pty(
        SimConfig {
            speed: 10.0,
            ..SimConfig::new(scenario, 1)
        },
        token.clone(),
    )
    .await?;
    let first = handle.plug_state();
    assert!(first.connected && first.connections == 1);
    let mut port = tokio_serial::new(first.path.to_string_lossy(), 115_200).open_native_async()?;
    let n = read_until_gone(&mut port).await?;
    assert!(n > 1000, "read {n} bytes before the unplug");
    let gone = tokio::time::timeout(WAIT, handle.wait_unplugged()).await??;
    assert!(!gone.connected);
    drop(port);
    let back = tokio::time::timeout(WAIT, handle.wait_replugged(2)).await??;
    assert!(back.connected && back.connections == 2);
    assert_eq!(handle.device_path(), back.path);
    let s = first_sample(&back.path).await?;
    assert!(
        s.counter >= 400,
        "the module kept measuring: counter {}",
        s.counter
    );
    assert!(handle.fault_counters().frames_dropped_unplugged >= 200);
    token.cancel();
    let summary = handle.join().await?;
    assert_eq!(summary.faults.unplugs, 1);
    Ok(())
}

/// `compassd simulate --link`: the symlink disappears while unplugged and comes back pointing at the new
/// pty, so a host that reopens the same path reconnects.
#[tokio::test]
async fn simulate_link_follows_an_unplug() -> TestResult {
    let dir = tempfile::tempdir()?;
    let scenario = dir.path().join("unplug.toml");
    std::fs::write(
        &scenario,
        "[[faults.unplug]]\nat_s = 2.0\nduration_s = 2.0\nreboot = true\n",
    )?;
    let link = dir.path().join("compass");
    let token = CancellationToken::new();
    let task = tokio::spawn(simulate_command(
        SimulateOptions {
            scenario: Some(scenario),
            device_symlink: Some(link.clone()),
            speed: 10.0,
            ..SimulateOptions::default()
        },
        token.clone(),
    ));
    let wait_symlink = |present: bool| {
        let link = link.clone();
        tokio::time::timeout(WAIT, async move {
            while std::fs::metadata(&link).is_ok() != present {
                tokio::task::yield_now().await;
            }
        })
    };
    wait_symlink(true).await?;
    let mut port = tokio_serial::new(link.to_string_lossy(), 115_200).open_native_async()?;
    read_until_gone(&mut port).await?;
    drop(port);
    wait_symlink(true).await?;
    // Bus powered: the module rebooted at the replug, its counter restarted.
    let s = first_sample(&link).await?;
    assert!(s.counter < 300, "counter {}", s.counter);
    token.cancel();
    task.await??;
    assert!(
        std::fs::symlink_metadata(&link).is_err(),
        "link not removed"
    );
    Ok(())
}
