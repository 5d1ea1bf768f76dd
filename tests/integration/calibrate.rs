//! One-shot live calibration against a simulator with random errors.

use std::time::Duration;

use compassd::live::{calibrate_live, LiveError, LiveOptions};
use compassd_core::calsetup::FieldSource;
use compassd_model::heading::heading_difference_deg;
use compassd_protocol::{HeadingFlags, ParamId, StreamSet, PARAM_COUNT};
use compassd_sim::{BootImage, FlashStore};
use tokio_util::sync::CancellationToken;

use crate::common::{
    calibrate_at_50_ut, compassd_cli, connect, read_truth, rms_max, start_sim, swing_at_50_ut,
    synth_hand_held, synth_vehicle,
};

fn options(dir: &std::path::Path, field_ut: f64) -> LiveOptions {
    crate::common::live_options(dir, field_ut)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_shot_calibration_writes_exactly_the_host_parameters_and_the_module_heading_is_accurate(
) {
    let dir = tempfile::tempdir().unwrap();
    let sim = start_sim(dir.path(), 21, 50.0).await;
    let field = sim.scenario.truth_module().environment.field_ut;
    let (mut link, mut events) = connect(&sim);
    let opts = options(dir.path(), field);
    let outcome = tokio::time::timeout(
        Duration::from_secs(120),
        calibrate_live(&mut link, &mut events, &opts, &CancellationToken::new()),
    )
    .await
    .expect("calibration took longer than 120 s of wall time")
    .unwrap();
    let written = outcome
        .write
        .expect("not a dry run: the write must have happened");
    assert_eq!(written.parameters, PARAM_COUNT);
    // The stop rule, not a fixed count, ended the run (issue 9: a clean hand-held run stops within 15 poses).
    assert!(outcome.stop_rule_met);
    assert!(outcome.calibration.poses_used >= 12);
    assert!(
        outcome.calibration.poses_total <= 15,
        "stopped after {} poses",
        outcome.calibration.poses_total
    );

    // The flash holds exactly the image computed from the calibration file, bit for bit.
    let want = outcome.file.device_image().unwrap();
    match FlashStore::new(&sim.flash).boot() {
        BootImage::Valid { image, .. } => {
            for id in (0..PARAM_COUNT as u16).map(ParamId) {
                assert_eq!(image.get_bits(id), want.get_bits(id), "parameter {}", id.0);
            }
            assert_eq!(image.crc32c(), written.stored_crc);
        }
        other => panic!("flash after a verified write: {other:?}"),
    }
    // Saved next to the calibration: the quality report and the raw recording.
    for f in ["calibration.toml", "quality.json", "raw.csv"] {
        assert!(opts.output_dir.join(f).exists(), "{f} missing");
    }

    // The module's own heading, computed with the committed parameters, scored against the truth on still
    // samples with |pitch| ≤ 60° (nearer the vertical, heading itself loses its meaning).
    link.start_stream(StreamSet::HEADING.union(StreamSet::SAMPLE), 100)
        .await
        .unwrap();
    let mut headings = Vec::new();
    while headings.len() < 3000 {
        match tokio::time::timeout(Duration::from_secs(30), events.recv())
            .await
            .unwrap()
        {
            Some(compassd_host::link::DeviceEvent::Heading(h, _)) => {
                assert!(h.flags.contains(HeadingFlags::CALIBRATION_VALID));
                headings.push(h);
            }
            Some(compassd_host::link::DeviceEvent::Closed(why)) => panic!("link closed: {why}"),
            _ => {}
        }
    }
    sim.shutdown.cancel();
    sim.handle.join().await.unwrap();
    let truth = read_truth(&sim.truth);
    let errors: Vec<f64> = headings
        .iter()
        .filter_map(|h| {
            truth
                .get(&h.counter)
                .filter(|t| t.still && t.pitch_deg.abs() <= 60.0)
                .map(|t| heading_difference_deg(h.heading_deg(), t.heading_deg))
        })
        .collect();
    assert!(
        errors.len() > 500,
        "only {} still headings matched the truth",
        errors.len()
    );
    let (rms, max) = rms_max(&errors);
    // The module quantises heading to 0.01° and uses f32 parameters; per-sample noise dominates (≈0.3° RMS).
    assert!(
        rms < 0.5 && max < 2.0,
        "module heading error RMS {rms:.3}°, max {max:.3}° over {} samples",
        errors.len()
    );
    println!("module heading after calibration: RMS {rms:.3}°, max {max:.3}° over {} still samples; predicted {:.3}°", errors.len(), outcome.calibration.predicted_heading_error_deg);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dry_run_leaves_the_module_untouched() {
    let dir = tempfile::tempdir().unwrap();
    let sim = start_sim(dir.path(), 22, 50.0).await;
    let field = sim.scenario.truth_module().environment.field_ut;
    let (mut link, mut events) = connect(&sim);
    let opts = LiveOptions {
        dry_run: true,
        ..options(dir.path(), field)
    };
    let outcome = calibrate_live(&mut link, &mut events, &opts, &CancellationToken::new())
        .await
        .unwrap();
    assert!(outcome.write.is_none());
    assert!(matches!(
        FlashStore::new(&sim.flash).boot(),
        BootImage::Empty
    ));
    sim.shutdown.cancel();
    let _ = sim.handle.join().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_timeout_says_what_is_missing() {
    let dir = tempfile::tempdir().unwrap();
    let sim = start_sim(dir.path(), 23, 50.0).await;
    let (mut link, mut events) = connect(&sim);
    // 5 s of data cannot hold 12 poses.
    let opts = LiveOptions {
        timeout_s: 5.0,
        ..options(dir.path(), 50.0)
    };
    let err = calibrate_live(&mut link, &mut events, &opts, &CancellationToken::new())
        .await
        .unwrap_err();
    assert!(matches!(err, LiveError::Timeout { .. }), "{err}");
    let text = crate::common::chain(&err);
    assert!(
        text.contains("poses") && (text.contains("hold") || text.contains("turn")),
        "{text}"
    );
    assert!(matches!(
        FlashStore::new(&sim.flash).boot(),
        BootImage::Empty
    ));
    sim.shutdown.cancel();
    let _ = sim.handle.join().await;
}

#[test]
fn a_relative_calibration_is_not_written() {
    // The module reports the field in µT: a relative calibration file is refused before anything is staged.
    let input = std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../examples/handheld.csv"
    ));
    let outcome =
        compassd_core::offline::calibrate_recording(input, &FieldSource::default()).unwrap();
    assert!(outcome.file.relative_field);
    let err = outcome.file.device_image().unwrap_err();
    assert!(crate::common::chain(&err).contains("--field-ut"), "{err}");
}

/// Writes a hand-held recording (offset-free `t,ax,ay,az,mx,my,mz` format) of a random module where the field
/// differs from pose to pose by `spread_ut` (0 for a clean recording), and returns its path.
fn recording(dir: &std::path::Path, seed: u64, spread_ut: f64) -> std::path::PathBuf {
    use compassd_truth::{MotionScript, MotionSettings, SampleStream, TruthModule};
    let module = TruthModule::random(seed);
    let mut stations = MotionScript::HandHeld { poses: 30 }.stations(
        &mut <rand_chacha::ChaCha8Rng as rand_chacha::rand_core::SeedableRng>::seed_from_u64(
            seed + 77,
        ),
    );
    for (i, s) in stations.iter_mut().enumerate() {
        // Deterministic, pose-to-pose different: a field gradient the module moves through.
        let k = i as f64;
        s.disturbance_ut = [
            spread_ut * (1.3 * k).sin(),
            spread_ut * (0.7 * k).cos(),
            spread_ut * (2.1 * k).sin(),
        ];
    }
    let path = dir.join(format!("rec-{seed}-{spread_ut}.csv"));
    let mut out = String::from("t,ax,ay,az,mx,my,mz\n");
    for s in SampleStream::from_stations_seeded(module, stations, MotionSettings::default(), seed) {
        let m = s.raw.mag.field_reading();
        out.push_str(&format!(
            "{:.3},{},{},{},{},{},{}\n",
            s.raw.t_s, s.raw.accel.x, s.raw.accel.y, s.raw.accel.z, m.x, m.y, m.z
        ));
    }
    std::fs::write(&path, out).unwrap();
    path
}

/// Issue 9: offline `calibrate` applies the gates of `--calibrate`. A recording in a field that differs from
/// pose to pose fails the χ² gate: the command fails, naming the cause, and writes nothing; with `--force` it
/// writes the file, which records the failed gate, and `apply` warns.
#[test]
fn offline_calibrate_refuses_a_failed_gate_unless_forced() {
    use clap::Parser;
    let dir = tempfile::tempdir().unwrap();
    let input = recording(dir.path(), 5, 0.02);
    let output = dir.path().join("cal.toml");
    let args = |force: bool| {
        let mut a = vec![
            "compassd".to_owned(),
            "calibrate".into(),
            "--input".into(),
            input.display().to_string(),
            "--field-ut".into(),
            "50".into(),
            "--output".into(),
            output.display().to_string(),
        ];
        if force {
            a.push("--force".into());
        }
        compassd::Cli::parse_from(a)
    };
    let err = compassd::run_cli(args(false)).unwrap_err();
    let text = format!("{err:#}");
    assert!(text.contains("--force"), "{text}");
    assert!(
        text.contains("steel") || text.contains("gradient"),
        "{text}"
    );
    assert!(
        matches!(
            err.downcast_ref::<compassd_core::OfflineError>(),
            Some(compassd_core::OfflineError::GatesFailed { .. })
        ),
        "{text}"
    );
    assert!(!output.exists(), "nothing may be written");
    assert_eq!(
        compassd::exit_code::code_for(&err),
        compassd::exit::DATAERR,
        "{text}"
    );

    compassd::run_cli(args(true)).unwrap();
    let file = compassd_core::calsetup::load_calibration(&output).unwrap();
    assert_eq!(
        file.quality.failed_gates.len(),
        1,
        "{:?}",
        file.quality.failed_gates
    );
    assert_eq!(file.quality.failed_gates[0].gate, "chi2_consistency");

    // The same module in an undisturbed place passes every gate and is written.
    let clean = recording(dir.path(), 5, 0.0);
    let outcome = compassd_core::offline::calibrate_recording(
        &clean,
        &FieldSource {
            field_ut: Some(50.0),
            ..FieldSource::default()
        },
    )
    .unwrap();
    assert!(
        outcome.failed_gates.is_empty(),
        "{:?}",
        outcome.failed_gates
    );
}

/// Issue 20, offline: `swing --mount` checks the declared mount against the stops' down and names the one that
/// fits; `--heading-offset-deg` adds A to every heading, and the file says where A comes from.
#[test]
fn swing_takes_the_mount_and_the_heading_offset() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).display().to_string();
    synth_hand_held(dir.path(), 4, None, "bench.csv");
    calibrate_at_50_ut(dir.path(), "bench.csv", "module.toml");
    synth_vehicle(dir.path(), 4, 30, "drive.csv", None);
    let swing = |extra: &[&str], out: &str| {
        let mut a: Vec<String> = [
            "swing",
            "--input",
            &p("drive.csv"),
            "--calibration",
            &p("module.toml"),
            "--field-ut",
            "50",
            "--dip-deg",
            "60",
            "--output",
            &p(out),
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        a.extend(extra.iter().map(|s| s.to_string()));
        let refs: Vec<&str> = a.iter().map(String::as_str).collect();
        compassd_cli(&refs)
    };
    // The module is upright in the car: declared upside down, the stops' down is 180° off.
    let err = swing(&["--mount", "Roll180"], "upside.toml").unwrap_err();
    let text = format!("{err:#}");
    assert!(
        text.contains("--mount None") && text.contains("not mounted as declared"),
        "{text}"
    );
    assert_eq!(compassd::exit_code::code_for(&err), compassd::exit::USAGE);
    assert!(!dir.path().join("upside.toml").exists(), "nothing written");
    swing(&["--mount", "None"], "plain.toml").unwrap();
    swing(
        &["--mount", "None", "--heading-offset-deg", "2.5"],
        "offset.toml",
    )
    .unwrap();
    let load = |name: &str| {
        compassd_core::calsetup::load_calibration(std::path::Path::new(&p(name))).unwrap()
    };
    let (plain, offset) = (load("plain.toml"), load("offset.toml"));
    let inst = offset.installation.as_ref().unwrap();
    assert_eq!(inst.mount.as_deref(), Some("None"));
    assert_eq!(inst.heading_offset_deg, Some(2.5));
    assert_eq!(inst.heading_offset_source.as_deref(), Some("by_hand"));
    assert!(plain
        .installation
        .as_ref()
        .unwrap()
        .heading_offset_source
        .is_none());
    assert_ne!(
        plain.id, offset.id,
        "A is part of the correction the id names"
    );
    // Every heading is the plain swing's + 2.5°, the tilt the same.
    let raw = std::fs::read_to_string(p("drive.csv")).unwrap();
    let mut rows = compassd_core::csvio::RawReader::new(raw.as_bytes()).unwrap();
    let sample = rows.next().unwrap().unwrap().sample();
    let a = plain
        .corrector()
        .attitude(&sample.accel, &sample.mag)
        .unwrap();
    let b = offset
        .corrector()
        .attitude(&sample.accel, &sample.mag)
        .unwrap();
    let d = compassd_model::heading::heading_difference_deg(b.heading_deg, a.heading_deg);
    // A turns about the vehicle's down axis: exactly +2.5° level, within a few thousandths on a sloping road.
    assert!((d - 2.5).abs() < 0.02, "{d}");
    let tilt = |c: compassd_model::calibrate::Corrector| {
        let g = c.accel(&sample.accel);
        (-g.z / g.norm()).acos()
    };
    assert!((tilt(plain.corrector()) - tilt(offset.corrector())).abs() < 1e-9);
}

/// Issue 10, offline: a bench calibration, then the same module driven in a simulated vehicle, then `swing`:
/// the file keeps both layers and `apply` then reads level heading at the sensor-noise level; a drive that
/// covers too few headings is refused naming them.
#[test]
fn swing_adds_the_installation_layer() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).display().to_string();
    synth_hand_held(dir.path(), 3, None, "bench.csv");
    calibrate_at_50_ut(dir.path(), "bench.csv", "module.toml");
    synth_vehicle(dir.path(), 3, 40, "drive.csv", None);
    swing_at_50_ut(dir.path(), "drive.csv", "module.toml", "installed.toml").unwrap();
    let installed =
        compassd_core::calsetup::load_calibration(std::path::Path::new(&p("installed.toml")))
            .unwrap();
    let module =
        compassd_core::calsetup::load_calibration(std::path::Path::new(&p("module.toml"))).unwrap();
    let inst = installed
        .installation
        .as_ref()
        .expect("the installation layer");
    assert_eq!(inst.method, "swing");
    assert!(inst.held.iter().any(|h| h.starts_with("heading_offset")));
    assert_ne!(
        installed.id, module.id,
        "the id names the combined correction"
    );
    // The vehicle's deviation is degrees before (B or C), the residual's 1σ hundredths after.
    assert!(
        inst.deviation_before_deg[1]
            .abs()
            .max(inst.deviation_before_deg[2].abs())
            > 1.0
    );
    assert!(inst.residual_deviation_sigma_deg < 0.1);

    // The first two stops of the drive: too few for the readings taken while driving to fill in (at least
    // three stops give the vertical), so refused, naming the headings still missing.
    let half = std::fs::read_to_string(p("drive.csv")).unwrap();
    let lines: Vec<&str> = half.lines().collect();
    std::fs::write(p("short.csv"), lines[..lines.len() / 20].join("\n") + "\n").unwrap();
    let err = swing_at_50_ut(dir.path(), "short.csv", "module.toml", "x.toml").unwrap_err();
    let text = format!("{err:#}");
    assert!(
        text.contains("still missing") && text.contains("°-"),
        "{text}"
    );
    assert!(!dir.path().join("x.toml").exists());
}

/// A plain row's σ holds the sample's noise, not only the calibration's: on a hand-held recording of a held-out
/// seed (3; the figures were looked at on 5 and 41 and the shipped turntable), at least 90 % of still rows are
/// within 2σ of the truth, and the median σ is at most twice the error's RMS (the calibration's σ alone: 12 % on
/// seed 5). The σ's RMS is larger: a row within a second of a turn takes the turn for an acceleration.
#[test]
fn plain_rows_claim_their_noise() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).display().to_string();
    compassd_cli(&[
        "synth",
        "--script",
        "hand-held",
        "--seed",
        "3",
        "--output",
        &p("raw.csv"),
        "--truth",
        &p("truth.csv"),
    ])
    .unwrap();
    calibrate_at_50_ut(dir.path(), "raw.csv", "cal.toml");
    compassd_cli(&[
        "apply",
        "--input",
        &p("raw.csv"),
        "--calibration",
        &p("cal.toml"),
        "--attitude",
        "plain",
        "--output",
        &p("out.csv"),
    ])
    .unwrap();
    let truth = crate::common::read_truth_by_time(&dir.path().join("truth.csv"));
    let mut r = csv::Reader::from_path(dir.path().join("out.csv")).unwrap();
    let h = r.headers().unwrap().clone();
    let col = |name: &str| h.iter().position(|c| c == name).unwrap();
    let (t, hd, sg) = (col("t"), col("heading_deg"), col("heading_sigma_deg"));
    let (mut n, mut within, mut err2, mut sigmas) = (0usize, 0usize, 0.0, Vec::new());
    for rec in r.records().map(Result::unwrap) {
        let (Ok(t_s), Ok(h_deg), Ok(s_deg)) = (
            rec[t].parse::<f64>(),
            rec[hd].parse::<f64>(),
            rec[sg].parse::<f64>(),
        ) else {
            continue;
        };
        let Some(row) = crate::common::nearest(&truth, t_s).filter(|r| r.still) else {
            continue;
        };
        let e = heading_difference_deg(h_deg, row.heading_deg);
        n += 1;
        within += usize::from(e.abs() <= 2.0 * s_deg);
        err2 += e * e;
        sigmas.push(s_deg);
    }
    assert!(n > 1000, "only {n} still rows scored");
    let coverage = within as f64 / n as f64;
    sigmas.sort_by(f64::total_cmp);
    let ratio = sigmas[n / 2] / (err2 / n as f64).sqrt();
    assert!(
        coverage >= 0.9,
        "{:.1} % of still rows within 2σ",
        100.0 * coverage
    );
    assert!(ratio <= 2.0, "the median σ is {ratio:.2}× the error's RMS");
}
