//! `compassd write`: an offline swing put in force on the module (verified write-back) and recorded for the
//! service; a module that refuses the write keeps its previous calibration, and the command says so (79).

use std::path::Path;

use compassd_protocol::ParamImage;
use compassd_sim::{BootImage, FlashStore, Scenario};

use crate::common::{
    calibrate_at_50_ut, compassd_cli, start_scenario, start_sim, swing_at_50_ut, synth_hand_held,
    synth_vehicle,
};

/// A swung calibration (module and installation layers) made offline from synthetic recordings: the car's
/// drive, the module's bench recording, `calibrate`, `swing`. Returns its path.
fn swung_file(dir: &Path) -> std::path::PathBuf {
    synth_vehicle(dir, 6, 40, "drive.csv", Some("truth.toml"));
    synth_hand_held(dir, 6, Some("truth.toml"), "hand.csv");
    calibrate_at_50_ut(dir, "hand.csv", "module.toml");
    swing_at_50_ut(dir, "drive.csv", "module.toml", "installed.toml").unwrap();
    dir.join("installed.toml")
}

/// The swung file goes to the module: the module's flash then holds its image (id and CRC), the state directory
/// holds the file, and `compassd status --port` reports that id and that the service judges its health.
#[test]
fn write_puts_a_swung_calibration_in_force_and_records_it_for_the_service() {
    let dir = tempfile::tempdir().unwrap();
    let installed = swung_file(dir.path());
    let file = compassd_core::calsetup::load_calibration(&installed).unwrap();
    assert!(file.installation.is_some(), "not a swung file");
    let state = dir.path().join("state");
    std::fs::create_dir_all(&state).unwrap();
    let config = dir.path().join("c.toml");
    std::fs::write(
        &config,
        format!("[service]\nstate_dir = \"{}\"\n", state.display()),
    )
    .unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let sim_dir = dir.path().join("sim");
    std::fs::create_dir_all(&sim_dir).unwrap();
    let sim = rt.block_on(start_sim(&sim_dir, 3, 20.0));
    let port = sim.handle.device_path().display().to_string();
    compassd_cli(&[
        "write",
        "--calibration",
        &installed.display().to_string(),
        "--port",
        &port,
        "--config",
        &config.display().to_string(),
    ])
    .unwrap();
    // What the module holds, read from its flash: the file's image, by CRC and id.
    let image = file.device_image_v2().unwrap();
    match FlashStore::new(&sim.flash).boot() {
        BootImage::Valid { image: held, .. } => {
            assert_eq!(format!("{:08x}", held.calibration_id()), file.id);
            assert_eq!(held.crc32c(), image.v1.crc32c());
        }
        other => panic!("flash after the write: {other:?}"),
    }
    let recorded =
        compassd_core::calsetup::load_calibration(&state.join("calibration.toml")).unwrap();
    assert_eq!(recorded.id, file.id);
    assert!(recorded.installation.is_some());
    // The module itself, asked as `compassd status --port --json` asks it.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_compassd_under_test"))
        .args(["status", "--json", "--port", &port, "--config"])
        .arg(&config)
        .output()
        .unwrap();
    sim.shutdown.cancel();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text} {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(
        v["service_health_judged"],
        serde_json::Value::Bool(true),
        "{v:#}"
    );
    assert!(text.contains(&file.id), "{v:#}");
}

/// A module that refuses the commit (NAK): the previous calibration stays, the error says so and the exit code
/// is 79; nothing is recorded in the state directory.
#[test]
fn a_refused_write_keeps_the_previous_calibration_and_exits_79() {
    let dir = tempfile::tempdir().unwrap();
    let installed = swung_file(dir.path());
    let state = dir.path().join("state");
    std::fs::create_dir_all(&state).unwrap();
    let sim_dir = dir.path().join("sim");
    std::fs::create_dir_all(&sim_dir).unwrap();
    let mut previous = ParamImage::factory(1670.0, 15.0);
    previous.set_calibration_id(0x5eed_cafe);
    FlashStore::new(sim_dir.join("flash.bin"))
        .write(&previous, 1)
        .unwrap();
    let scenario =
        Scenario::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/nak.toml"))
            .unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let sim = rt.block_on(start_scenario(&sim_dir, scenario, 5, 20.0));
    let port = sim.handle.device_path().display().to_string();
    let err = compassd_cli(&[
        "write",
        "--calibration",
        &installed.display().to_string(),
        "--port",
        &port,
        "--state-dir",
        &state.display().to_string(),
    ])
    .unwrap_err();
    sim.shutdown.cancel();
    let text = format!("{err:#}");
    assert_eq!(
        compassd::exit_code::code_for(&err),
        compassd::exit::PREVIOUS_IN_FORCE,
        "{text}"
    );
    assert!(
        text.contains("5eedcafe") && text.contains("previous calibration"),
        "{text}"
    );
    match FlashStore::new(sim_dir.join("flash.bin")).boot() {
        BootImage::Valid { image, .. } => assert_eq!(image.crc32c(), previous.crc32c()),
        other => panic!("flash after a refused write: {other:?}"),
    }
    assert!(
        !state.join("calibration.toml").exists(),
        "a refused write was recorded"
    );
}
