//! A write that goes wrong — NAK, silence, power loss between stage and commit — leaves the module's previous
//! calibration in force, and `--calibrate` fails saying why.

use std::path::Path;
use std::time::Duration;

use compassd::live::{calibrate_live, LiveError};
use compassd_protocol::{ParamId, ParamImage};
use compassd_sim::{BootImage, FlashStore, Scenario};
use tokio_util::sync::CancellationToken;

use crate::common::{connect, live_options, start_scenario};

/// A previous calibration in the module's flash: the factory image with a recognisable id.
fn previous_image() -> ParamImage {
    let mut image = ParamImage::factory(1670.0, 15.0);
    image.set_calibration_id(0x5eed_cafe);
    let _ = image.set(ParamId::DECLINATION_DEG, 1.25);
    image
}

async fn run_with(scenario_file: &str) -> (LiveError, BootImage, ParamImage) {
    let dir = tempfile::tempdir().unwrap();
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../scenarios")
        .join(scenario_file);
    let scenario = Scenario::load(&path).unwrap();
    let previous = previous_image();
    FlashStore::new(dir.path().join("flash.bin"))
        .write(&previous, 1)
        .unwrap();
    let sim = start_scenario(dir.path(), scenario, 5, 50.0).await;
    let field = sim.scenario.truth_module().environment.field_ut;
    let (mut link, mut events) = connect(&sim);
    let mut opts = live_options(dir.path(), field);
    opts.calibration.min_poses = 12;
    opts.calibration.target_heading_error_deg = 1.0;
    let err = tokio::time::timeout(
        Duration::from_secs(120),
        calibrate_live(&mut link, &mut events, &opts, &CancellationToken::new()),
    )
    .await
    .unwrap()
    .unwrap_err();
    sim.shutdown.cancel();
    let _ = sim.handle.join().await;
    (err, FlashStore::new(&sim.flash).boot(), previous)
}

fn assert_previous_kept(boot: BootImage, previous: &ParamImage) {
    match boot {
        BootImage::Valid { image, .. } => {
            assert_eq!(image.crc32c(), previous.crc32c(), "the flash changed")
        }
        other => panic!("flash after a failed write: {other:?}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_nak_keeps_the_previous_calibration() {
    let (err, boot, previous) = run_with("nak.toml").await;
    let text = crate::common::chain(&err);
    assert!(matches!(err, LiveError::Write(_)), "{text}");
    assert!(
        text.contains("refused") && text.contains("previous calibration"),
        "{text}"
    );
    assert_previous_kept(boot, &previous);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_silent_commit_times_out_and_keeps_the_previous_calibration() {
    let (err, boot, previous) = run_with("silent.toml").await;
    let text = crate::common::chain(&err);
    assert!(matches!(err, LiveError::Write(_)), "{text}");
    assert!(
        text.contains("did not answer") && text.contains("previous calibration"),
        "{text}"
    );
    assert_previous_kept(boot, &previous);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn power_loss_between_stage_and_commit_keeps_the_previous_calibration() {
    let (err, boot, previous) = run_with("power_loss.toml").await;
    let text = crate::common::chain(&err);
    assert!(matches!(err, LiveError::Write(_)), "{text}");
    assert!(text.contains("previous calibration"), "{text}");
    assert_previous_kept(boot, &previous);
}

/// A schema-2 module (docs/protocol.md 5.6) on a pty: the host finds it compatible, writes a v2 image with
/// temperature coefficients through the verified write-back, and the module's flash holds exactly it; a v1
/// image written to it goes with factory temperature slots.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_schema_2_module_takes_a_verified_v2_image() {
    use compassd_protocol::{ParamImageV2, WriteOutcome};
    let dir = tempfile::tempdir().unwrap();
    let scenario = Scenario::from_toml_str("[device]\nparam_schema = 2\n").unwrap();
    let sim = start_scenario(dir.path(), scenario, 5, 20.0).await;
    let (mut link, _events) = connect(&sim);
    let info = link.device_info_compatible().await.unwrap();
    assert_eq!((info.param_schema_version, info.param_count), (2, 39));
    assert_eq!(link.module_schema(), Some(2));
    let mut image = ParamImageV2::from_v1(previous_image());
    image.set(ParamId::TEMPERATURE_REFERENCE_C, 22.5).unwrap();
    image
        .set(ParamId(ParamId::MAG_SCALE_TEMPCO_X.0 + 1), -0.00305)
        .unwrap();
    let outcome = link.write_back_v2(image).await.unwrap();
    assert_eq!(
        outcome,
        WriteOutcome::NewInForce {
            crc: image.crc32c(),
            calibration_id: 0x5eed_cafe
        }
    );
    let mut v1 = previous_image();
    v1.set_calibration_id(0x5eed_0001);
    let outcome = link.write_back(v1).await.unwrap();
    let as_v2 = ParamImageV2::from_v1(v1);
    assert_eq!(
        outcome,
        WriteOutcome::NewInForce {
            crc: as_v2.crc32c(),
            calibration_id: 0x5eed_0001
        }
    );
    let read = link.read_committed().await.unwrap();
    assert_eq!(read.v2, Some(as_v2));
    assert_eq!(read.crc, as_v2.crc32c());
    sim.shutdown.cancel();
    let _ = sim.handle.join().await;
    match FlashStore::new(&sim.flash).boot() {
        BootImage::Valid {
            v2: Some(stored), ..
        } => assert_eq!(*stored, as_v2),
        other => panic!("flash after the v2 writes: {other:?}"),
    }
}
