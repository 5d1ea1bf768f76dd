//! A short soak (tests/src/soak): must-be-zero checks on the faulty simulator, bounded to about a minute.

use compassd_tests::soak::{soak, SoakOptions};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn short_soak_accepts_no_corrupted_frame_and_never_holds_a_bad_calibration() {
    let scenario = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/soak.toml");
    let opts = SoakOptions {
        minutes: 0.75,
        scenario,
        speed: 20.0,
        seed: None,
        work_dir: None,
    };
    let report = soak(&opts).await.unwrap();
    println!("{report}");
    assert_eq!(report.raw.corrupted_accepted, 0, "{report}");
    assert!(report.raw.frames_accepted > 1000, "{report}");
    assert_eq!(report.cal.bad_flash_states, 0, "{report}");
    assert_eq!(report.cal.accepted_with_disturbed_pose, 0, "{report}");
    assert_eq!(report.cal.pose_replay_failures, 0, "{report}");
    assert!(report.cal.attempts >= 1, "{report}");
    assert_eq!(report.service.nmea_invalid, 0, "{report}");
    assert!(report.service.nmea_sentences > 0, "{report}");
    assert!(report.passed(), "{report}");
}
