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
