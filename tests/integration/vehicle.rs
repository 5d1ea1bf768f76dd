//! Issue 10, live: the module calibrated on the bench, then bolted into a simulated car (`scenarios/vehicle.toml`:
//! the car's iron and a drive of stops at random headings on sloping roads), then `--calibrate --vehicle`. The
//! combined correction is written back verified and, checked against the simulator's truth, removes the car's
//! deviation; a drive too short to go round is refused naming the headings still missing.

use std::path::Path;

use compassd::live_vehicle::{calibrate_vehicle_live, VehicleError, VehicleOptions};
use compassd_model::install::LocalFieldRef;
use compassd_protocol::{ParamBank, ParamId};
use compassd_sim::Scenario;
use compassd_truth::evaluate::{level_heading_errors_deg, rms};
use tokio_util::sync::CancellationToken;

use crate::common::{
    calibrate_at_50_ut, compassd_cli, connect, live_options, start_scenario, swing_at_50_ut,
    synth_hand_held, synth_vehicle,
};

fn scenario(name: &str) -> Scenario {
    Scenario::load(
        &Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../scenarios")
            .join(name),
    )
    .unwrap()
}

/// The bench calibration of the car's module, from `vehicle-bench.toml`, live.
async fn bench_calibration(dir: &Path) -> compassd_core::CalibrationFile {
    std::fs::create_dir_all(dir).unwrap();
    let sim = start_scenario(dir, scenario("vehicle-bench.toml"), 6, 40.0).await;
    let (mut link, mut events) = connect(&sim);
    let opts = compassd::LiveOptions {
        rate_hz: 50,
        ..live_options(dir, 48.5)
    };
    let outcome =
        compassd::calibrate_live(&mut link, &mut events, &opts, &CancellationToken::new())
            .await
            .unwrap();
    link.close().await;
    sim.shutdown.cancel();
    outcome.file
}

fn vehicle_options(dir: &Path, module: compassd_core::CalibrationFile) -> VehicleOptions {
    VehicleOptions {
        module,
        reference: LocalFieldRef {
            field_ut: 48.5,
            dip_deg: 62.0,
        },
        dry_run: false,
        output_dir: dir.join("car"),
        calibration: compassd_config::CalibrationPolicy::default(),
        rate_hz: 50,
        source: "simulator".into(),
        mount: compassd_model::mount::Mount::NONE,
        gnss: None,
    }
}

/// Level heading error, degrees, of the installed module read through a corrector, at one heading.
fn level_errors_at(
    installed: &compassd_truth::TruthModule,
    c: &compassd_model::calibrate::Corrector,
    heading_deg: f64,
) -> f64 {
    level_heading_errors_deg(installed, &[heading_deg], |a, m| {
        c.attitude(a, m).map(|at| at.heading_deg)
    })
    .first()
    .copied()
    .unwrap_or(f64::NAN)
}

/// Level heading error, degrees, of the installed module read through a corrector, at 24 headings.
fn level_errors(
    installed: &compassd_truth::TruthModule,
    c: &compassd_model::calibrate::Corrector,
) -> Vec<f64> {
    let headings: Vec<f64> = (0..24).map(|k| f64::from(k) * 15.0).collect();
    level_heading_errors_deg(installed, &headings, |a, m| {
        c.attitude(a, m).map(|at| at.heading_deg)
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn calibrate_vehicle_removes_the_cars_deviation_and_writes_it_back_verified() {
    let dir = tempfile::tempdir().unwrap();
    let module = bench_calibration(&dir.path().join("bench")).await;

    let car_dir = dir.path().join("drive");
    std::fs::create_dir_all(&car_dir).unwrap();
    let car = scenario("vehicle.toml");
    let installed_truth = car.truth_module();
    let sim = start_scenario(&car_dir, car, 5, 40.0).await;
    let (mut link, mut events) = connect(&sim);
    let opts = vehicle_options(&car_dir, module.clone());
    let outcome = calibrate_vehicle_live(&mut link, &mut events, &opts, &CancellationToken::new())
        .await
        .unwrap();
    let write = outcome.write.expect("written");
    // What the module holds, read back independently of the write's own verification.
    let id = link
        .param_get(ParamId::CALIBRATION_ID, ParamBank::Committed)
        .await
        .unwrap();
    link.close().await;
    sim.shutdown.cancel();
    assert_eq!(write.calibration_id, id);
    assert_eq!(format!("{id:08x}"), outcome.file.id);
    assert!(car_dir.join("car/installed.toml").exists());
    assert!(car_dir.join("car/deviation.json").exists());
    assert!(car_dir.join("car/drive.csv").exists());

    // Against the truth: the module layer alone leaves the car's deviation (degrees), both layers remove it to
    // the 0.2° RMS at level over all headings.
    let before = rms(&level_errors(&installed_truth, &module.corrector()));
    let after = rms(&level_errors(&installed_truth, &outcome.file.corrector()));
    eprintln!("level heading error over 24 headings: module layer only {before:.2}° RMS, both layers {after:.3}° RMS");
    assert!(
        before > 3.0,
        "without the installation layer: {before:.2}° RMS"
    );
    assert!(
        after <= 0.2,
        "with it: {after:.3}° RMS (before {before:.2}°)"
    );
    // Stops alone (no driving between them): the drive cannot tell the mount's yaw, and says plainly that it
    // was not checked.
    assert!(
        outcome
            .notes
            .iter()
            .any(|n| n.contains("mount's yaw was NOT checked")),
        "{:?}",
        outcome.notes
    );
    let inst = outcome.file.installation.as_ref().unwrap();
    assert!(
        inst.held.iter().any(|h| h.starts_with("heading_offset")),
        "{:?}",
        inst.held
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_drive_that_does_not_go_round_is_refused_naming_the_missing_headings() {
    let dir = tempfile::tempdir().unwrap();
    let module = bench_calibration(&dir.path().join("bench")).await;
    let car_dir = dir.path().join("drive");
    std::fs::create_dir_all(&car_dir).unwrap();
    let sim = start_scenario(&car_dir, scenario("vehicle.toml"), 5, 40.0).await;
    let (mut link, mut events) = connect(&sim);
    let mut opts = vehicle_options(&car_dir, module);
    // 10 s of driving: two or three stops.
    opts.calibration.timeout = std::time::Duration::from_secs(10);
    let err = calibrate_vehicle_live(&mut link, &mut events, &opts, &CancellationToken::new())
        .await
        .unwrap_err();
    link.close().await;
    sim.shutdown.cancel();
    let text = err.to_string();
    assert!(matches!(err, VehicleError::Timeout { .. }), "{text}");
    assert!(
        text.contains("drive and stop at headings") && text.contains("°-"),
        "{text}"
    );
    assert!(!car_dir.join("car/installed.toml").exists());
}

/// `swing --known-heading` from the command line: the car stands still at a surveyed magnetic heading (75°, on
/// ±2° of slope); the hard iron alone is estimated, it matches the car's, and the result says how it was made.
#[test]
fn known_heading_gives_the_cars_hard_iron_from_the_command_line() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).display().to_string();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let module = rt.block_on(bench_calibration(&dir.path().join("bench")));
    std::fs::write(p("module.toml"), module.to_toml().unwrap()).unwrap();
    let mut parked = scenario("vehicle.toml");
    let car = parked.vehicle.unwrap();
    parked.motion = compassd_truth::MotionScript::Stations {
        stations: [(1.5, -1.0), (-2.0, 0.5), (0.5, 2.0)]
            .iter()
            .map(|&(pitch, roll)| compassd_truth::Station::new(75.0, pitch, roll, 4.0))
            .collect(),
    };
    let car_dir = dir.path().join("parked");
    std::fs::create_dir_all(&car_dir).unwrap();
    let sim = rt.block_on(start_scenario(&car_dir, parked, 9, 20.0));
    let port = sim.handle.device_path().display().to_string();
    compassd_cli(&[
        "record",
        "--port",
        &port,
        "--output",
        &p("parked.csv"),
        "--seconds",
        "20",
    ])
    .unwrap();
    sim.shutdown.cancel();
    compassd_cli(&[
        "swing",
        "--input",
        &p("parked.csv"),
        "--calibration",
        &p("module.toml"),
        "--field-ut",
        "48.5",
        "--dip-deg",
        "62",
        "--known-heading",
        "75",
        "--output",
        &p("quick.toml"),
    ])
    .unwrap();
    let quick = compassd_core::calsetup::load_calibration(Path::new(&p("quick.toml"))).unwrap();
    let inst = quick.installation.as_ref().unwrap();
    assert_eq!(inst.method, "known_heading");
    // Soft iron is held neutral: the estimate is the hard iron plus what the car's soft iron adds at that
    // heading, so it is the car's hard iron to within |A − I|·|m| (about 1 µT here) and exact in heading there.
    let h = nalgebra::Vector3::from(inst.hard_iron_ut);
    let soft_share_ut = (car.soft_iron - nalgebra::Matrix3::identity()).norm() * 48.5;
    assert!(
        (h - car.hard_iron_ut).norm() < soft_share_ut,
        "hard iron {h:?} µT, the car's {:?} µT",
        car.hard_iron_ut
    );
    let installed_truth = scenario("vehicle.toml").truth_module();
    let before = level_errors_at(&installed_truth, &module.corrector(), 75.0);
    let after = level_errors_at(&installed_truth, &quick.corrector(), 75.0);
    assert!(
        before.abs() > 3.0,
        "module layer only, at 75°: {before:.2}°"
    );
    assert!(
        after.abs() < 0.1,
        "with the quick hard iron, at 75°: {after:.3}°"
    );
}

/// `--calibrate --vehicle` without a module calibration: a usage error that says what to give, before any
/// device is opened.
#[test]
fn calibrate_vehicle_without_a_module_calibration_says_what_to_give() {
    use clap::Parser;
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("c.toml");
    std::fs::write(
        &config,
        format!(
            "[service]\nstate_dir = \"{}\"\n",
            dir.path().join("state").display()
        ),
    )
    .unwrap();
    let err = compassd::run_cli(compassd::Cli::parse_from([
        "compassd",
        "--calibrate",
        "--vehicle",
        "--config",
        &config.display().to_string(),
        "--port",
        "/dev/nonexistent-compass",
        "--field-ut",
        "48.5",
        "--dip-deg",
        "62",
    ]))
    .unwrap_err();
    let text = format!("{err:#}");
    assert!(text.contains("--calibration FILE"), "{text}");
    assert_eq!(compassd::exit_code::code_for(&err), compassd::exit::USAGE);
}

/// `swing --gnss` on the simulator's road drive (accelerating, braking, bends, stops; GNSS at 5 Hz with
/// 0.05 m/s of noise and a 0.08 s latency) whose module sits turned in its bracket: the course shows A.
/// The bracket is simulated by turning the recorded course (course = heading + A), which is what a module
/// turned by −A reads against it.
#[test]
fn swing_finds_a_turned_bracket_from_the_drives_gnss_course() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).display().to_string();
    compassd_cli(&[
        "synth",
        "--script",
        "drive",
        "--seed",
        "12",
        "--duration-s",
        "900",
        "--output",
        &p("drive.csv"),
        "--gnss",
        &p("gnss.csv"),
        "--module-out",
        &p("installed.toml"),
    ])
    .unwrap();
    synth_hand_held(dir.path(), 3, Some("installed.toml"), "hand.csv");
    calibrate_at_50_ut(dir.path(), "hand.csv", "module.toml");
    let a_true = -4.5;
    let fixes = compassd_core::gnss_csv::read_gnss_file(Path::new(&p("gnss.csv"))).unwrap();
    let mut turned = Vec::new();
    compassd_core::gnss_csv::write_gnss_header(&mut turned).unwrap();
    for mut f in fixes {
        f.track_deg = f.track_deg.map(|t| (t + a_true).rem_euclid(360.0));
        compassd_core::gnss_csv::write_gnss_fix(&mut turned, &f).unwrap();
    }
    std::fs::write(p("turned.csv"), turned).unwrap();
    compassd_cli(&[
        "swing",
        "--input",
        &p("drive.csv"),
        "--calibration",
        &p("module.toml"),
        "--field-ut",
        "50",
        "--dip-deg",
        "60",
        "--gnss",
        &p("turned.csv"),
        "--declination-deg",
        "0",
        "--output",
        &p("installed-a.toml"),
    ])
    .unwrap();
    let file =
        compassd_core::calsetup::load_calibration(Path::new(&p("installed-a.toml"))).unwrap();
    let inst = file.installation.unwrap();
    let (a, sigma) = (
        inst.heading_offset_deg.unwrap(),
        inst.heading_offset_sigma_deg.unwrap(),
    );
    println!("A {a:+.2}° ± {sigma:.2}° (true {a_true:+.1}°)");
    assert_eq!(inst.heading_offset_source.as_deref(), Some("gnss_course"));
    assert!(
        (a - a_true).abs() < 0.3 && (a - a_true).abs() < 3.0 * sigma.max(0.05),
        "A {a} ± {sigma}"
    );
    assert!(sigma < 0.3, "{sigma}");
}

/// A swing on another module's calibration (the bench file of the wrong module): the stops disagree with any
/// one installation, so nothing is written, the exit code is 65 and the message says which gate.
#[test]
fn a_swing_on_the_wrong_modules_calibration_writes_nothing_and_says_why() {
    let dir = tempfile::tempdir().unwrap();
    synth_hand_held(dir.path(), 5, None, "bench.csv");
    calibrate_at_50_ut(dir.path(), "bench.csv", "module5.toml");
    synth_vehicle(dir.path(), 6, 40, "drive6.csv", None);
    let e = swing_at_50_ut(dir.path(), "drive6.csv", "module5.toml", "installed.toml").unwrap_err();
    let text = format!("{e:#}");
    assert_eq!(compassd::exit_code::code_for(&e), 65, "{text}");
    assert!(
        text.contains("disagree with any one installation") && text.contains("--force"),
        "{text}"
    );
    assert!(
        !dir.path().join("installed.toml").exists(),
        "a refused swing wrote its file"
    );
}

/// Issue 29 item 3: `--calibrate --vehicle` with the GNSS (`--gnss FILE`, a recording on the drive's clock) on
/// the simulator's road drive (`scenarios/drive.toml`: the car's iron, stops at varied headings between
/// straights, bends and junctions) measures the heading offset A from the course, as `swing --gnss` does. The
/// bracket is simulated by turning the recorded course by A (what a module turned by −A reads against it);
/// without the GNSS A stays unknown (0), which the assertion on A catches.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn calibrate_vehicle_with_the_gnss_measures_the_heading_offset() {
    let dir = tempfile::tempdir().unwrap();
    let module = bench_calibration(&dir.path().join("bench")).await;
    let car_dir = dir.path().join("drive");
    std::fs::create_dir_all(&car_dir).unwrap();
    let car = scenario("drive.toml");
    let spec = car.travel.unwrap();
    let declination = car.truth_module().environment.declination_deg;
    let seed = 9;
    // The receiver's fixes over the first hour of the drive, on its clock (the simulator's device time),
    // the course turned by A.
    let a_true = 3.5;
    let mut truth = compassd_sim::TravelSource::new(&car, seed).unwrap();
    let mut rng =
        <rand_chacha::ChaCha8Rng as rand_chacha::rand_core::SeedableRng>::seed_from_u64(seed);
    let mut gnss = Vec::new();
    compassd_core::gnss_csv::write_gnss_header(&mut gnss).unwrap();
    for k in 0..(3600.0 * spec.gnss.rate_hz) as u32 {
        let t = f64::from(k) / spec.gnss.rate_hz;
        let state = truth.state_at((t - spec.gnss.offset_s).max(0.0));
        let noise = compassd_truth::drive::gnss_noise(&mut rng, spec.gnss.noise_mps);
        let mut fix = compassd_truth::drive::fix_from_state(&state, t, &noise, declination);
        fix.track_deg = fix.track_deg.map(|c| (c + a_true).rem_euclid(360.0));
        compassd_core::gnss_csv::write_gnss_fix(&mut gnss, &fix).unwrap();
    }
    let gnss_path = car_dir.join("gnss.csv");
    std::fs::write(&gnss_path, gnss).unwrap();

    let sim = start_scenario(&car_dir, car, seed, 40.0).await;
    let (mut link, mut events) = connect(&sim);
    let mut opts = vehicle_options(&car_dir, module);
    opts.calibration.timeout = std::time::Duration::from_secs(3000);
    opts.dry_run = true;
    opts.gnss = Some(compassd::live_vehicle::VehicleGnss {
        gpsd: None,
        file: Some(gnss_path),
        declination_deg: declination,
    });
    let outcome = calibrate_vehicle_live(&mut link, &mut events, &opts, &CancellationToken::new())
        .await
        .unwrap();
    link.close().await;
    sim.shutdown.cancel();
    // The drive's turns tell the mount's yaw, and the declared one fits: nothing to say of it.
    assert!(
        outcome.notes.iter().all(|n| !n.contains("mount's yaw")),
        "{:?}",
        outcome.notes
    );
    let inst = outcome.file.installation.as_ref().unwrap();
    let (a, sigma) = (
        inst.heading_offset_deg.unwrap_or(0.0),
        inst.heading_offset_sigma_deg.unwrap_or(f64::NAN),
    );
    println!(
        "A {a:+.2}° ± {sigma:.2}° (true {a_true:+.1}°) after {:.0} s of driving",
        outcome.elapsed_s
    );
    assert_eq!(inst.heading_offset_source.as_deref(), Some("gnss_course"));
    assert!(
        (a - a_true).abs() < 0.3 && (a - a_true).abs() < 4.0 * sigma.max(0.05),
        "A {a} ± {sigma} (true {a_true})"
    );
    // The file written has it too (what a write would put in force).
    let saved =
        compassd_core::calsetup::load_calibration(&car_dir.join("car/installed.toml")).unwrap();
    assert_eq!(
        saved.installation.unwrap().heading_offset_deg,
        Some(a),
        "installed.toml"
    );
}

/// The live swing checks the mount's yaw on its drive as offline `swing` does: on the simulator's road drive
/// (`scenarios/drive.toml`, the module square in the car) declared `Yaw90` (a module turned 90° about the
/// vertical, which the stops' down cannot tell), the drive's turns refuse it, exit 64, naming the mount that
/// fits (`--mount None`) and keeping the drive for an offline swing; nothing is written.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn calibrate_vehicle_refuses_a_mount_turned_about_the_vertical() {
    let dir = tempfile::tempdir().unwrap();
    let module = bench_calibration(&dir.path().join("bench")).await;
    let car_dir = dir.path().join("drive");
    std::fs::create_dir_all(&car_dir).unwrap();
    let sim = start_scenario(&car_dir, scenario("drive.toml"), 9, 40.0).await;
    let (mut link, mut events) = connect(&sim);
    let mut opts = vehicle_options(&car_dir, module);
    opts.calibration.timeout = std::time::Duration::from_secs(3000);
    opts.mount = compassd_model::mount::Mount::parse("Yaw90").unwrap();
    let err = calibrate_vehicle_live(&mut link, &mut events, &opts, &CancellationToken::new())
        .await
        .unwrap_err();
    link.close().await;
    sim.shutdown.cancel();
    let text = err.to_string();
    println!("{text}");
    assert!(matches!(err, VehicleError::MountYaw { .. }), "{text}");
    assert!(
        text.contains("give --mount None") && text.contains("drive.csv"),
        "{text}"
    );
    assert!(!car_dir.join("car/installed.toml").exists());
    assert!(car_dir.join("car/drive.csv").exists());
    let err = anyhow::Error::new(err);
    assert_eq!(compassd::exit_code::code_for(&err), compassd::exit::USAGE);
}

/// `--calibrate --vehicle` takes `--gnss FILE` and `--gpsd HOST:PORT` (its own advice names them): both reach
/// the command, which asks for the declination the course needs, and refuses a gpsd address that does not
/// resolve, before any device is opened.
#[test]
fn calibrate_vehicle_takes_the_gnss_flags_its_advice_names() {
    use clap::Parser;
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).display().to_string();
    let run = |args: &[&str]| {
        let mut a = vec!["compassd"];
        a.extend_from_slice(args);
        compassd::run_cli(compassd::Cli::parse_from(a))
    };
    run(&[
        "synth",
        "--script",
        "hand-held",
        "--seed",
        "5",
        "--output",
        &p("bench.csv"),
    ])
    .unwrap();
    run(&[
        "calibrate",
        "--input",
        &p("bench.csv"),
        "--field-ut",
        "50",
        "--output",
        &p("module.toml"),
    ])
    .unwrap();
    let module = p("module.toml");
    let vehicle = |extra: &[&str]| {
        let mut a = vec![
            "--calibrate",
            "--vehicle",
            "--calibration",
            module.as_str(),
            "--port",
            "/dev/nonexistent-compass",
            "--field-ut",
            "48.5",
            "--dip-deg",
            "62",
        ];
        a.extend_from_slice(extra);
        run(&a).unwrap_err()
    };
    let err = vehicle(&["--gnss", &p("gnss.csv")]);
    let text = format!("{err:#}");
    assert!(text.contains("needs the declination"), "{text}");
    assert_eq!(compassd::exit_code::code_for(&err), compassd::exit::USAGE);
    let err = vehicle(&[
        "--gpsd",
        "no-such-host.invalid:2947",
        "--declination-deg",
        "2.8",
    ]);
    let text = format!("{err:#}");
    assert!(text.contains("--gpsd no-such-host.invalid:2947"), "{text}");
    assert_eq!(compassd::exit_code::code_for(&err), compassd::exit::USAGE);
}

/// Issue 29 item 5, offline: a drive whose stops cover too few headings (its first quarter: a few stops
/// clustered where it started) and a GNSS file that is not the drive's (its clock 10000 s off) are refused,
/// exit 65, with the reason and the fix, and nothing is written.
#[test]
fn swing_refuses_clustered_headings_and_a_foreign_gnss_file_writing_nothing() {
    use clap::Parser;
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).display().to_string();
    let run = |args: &[&str]| {
        let mut a = vec!["compassd"];
        a.extend_from_slice(args);
        compassd::run_cli(compassd::Cli::parse_from(a))
    };
    run(&[
        "synth",
        "--script",
        "hand-held",
        "--seed",
        "6",
        "--output",
        &p("bench.csv"),
    ])
    .unwrap();
    run(&[
        "calibrate",
        "--input",
        &p("bench.csv"),
        "--field-ut",
        "50",
        "--output",
        &p("module.toml"),
    ])
    .unwrap();
    run(&[
        "synth",
        "--script",
        "drive",
        "--seed",
        "12",
        "--duration-s",
        "900",
        "--output",
        &p("drive.csv"),
        "--gnss",
        &p("gnss.csv"),
    ])
    .unwrap();
    let swing = |input: &str, gnss: &str, out: &str| {
        run(&[
            "swing",
            "--input",
            &p(input),
            "--calibration",
            &p("module.toml"),
            "--field-ut",
            "50",
            "--dip-deg",
            "60",
            "--gnss",
            &p(gnss),
            "--declination-deg",
            "0",
            "--output",
            &p(out),
        ])
    };
    // The first quarter of the drive: its stops cluster at the few headings driven first.
    let raw = std::fs::read_to_string(p("drive.csv")).unwrap();
    let lines: Vec<&str> = raw.lines().collect();
    let quarter = lines[..lines.len() / 4].join("\n") + "\n";
    std::fs::write(p("quarter.csv"), quarter).unwrap();
    let err = swing("quarter.csv", "gnss.csv", "q.toml").unwrap_err();
    let text = format!("{err:#}");
    assert!(text.contains("headings"), "{text}");
    assert_eq!(
        compassd::exit_code::code_for(&err),
        compassd::exit::DATAERR,
        "{text}"
    );
    assert!(!dir.path().join("q.toml").exists());
    // The drive's own GNSS on another clock.
    let fixes = compassd_core::gnss_csv::read_gnss_file(Path::new(&p("gnss.csv"))).unwrap();
    let mut moved = Vec::new();
    compassd_core::gnss_csv::write_gnss_header(&mut moved).unwrap();
    for mut f in fixes {
        f.t_s += 10_000.0;
        compassd_core::gnss_csv::write_gnss_fix(&mut moved, &f).unwrap();
    }
    std::fs::write(p("moved.csv"), moved).unwrap();
    let err = swing("drive.csv", "moved.csv", "m.toml").unwrap_err();
    let text = format!("{err:#}");
    assert!(
        text.contains("nothing was written") && text.contains("same clock"),
        "{text}"
    );
    assert_eq!(
        compassd::exit_code::code_for(&err),
        compassd::exit::DATAERR,
        "{text}"
    );
    assert!(!dir.path().join("m.toml").exists());
    // The same drive with its own GNSS is swung (the refusals were the input's).
    swing("drive.csv", "gnss.csv", "ok.toml").unwrap();
    assert!(dir.path().join("ok.toml").exists());
}
