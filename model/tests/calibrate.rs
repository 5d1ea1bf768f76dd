//! Known-answer and failure-case tests of the whole calibration on the truth model.
#![allow(clippy::unwrap_used)]

use compassd_model::calibrate::{
    calibrate, CalibrationError, CalibrationSettings, FieldReference, MissingMotion, RejectReason,
    Triad,
};
use compassd_model::heading::heading_difference_deg;
use compassd_model::pose::{DetectorSettings, Pose, PoseDetector, Sample};
use compassd_truth::{
    MotionScript, MotionSettings, SampleStream, Station, TruthModule, TruthSample,
};
use nalgebra::Vector3;

fn to_sample(s: &TruthSample) -> Sample {
    Sample {
        t_s: s.raw.t_s,
        accel: s.raw.accel,
        mag: s.raw.mag.field_reading(),
        bridge_offset: Some(s.raw.mag.bridge_offset()),
        temperature_c: Some(s.raw.temperature_c),
    }
}

fn poses_of(stream: SampleStream) -> Vec<Pose> {
    let mut d = PoseDetector::new(DetectorSettings::default());
    for s in stream {
        d.push(to_sample(&s));
    }
    d.finish();
    d.poses().to_vec()
}

fn settings(m: &TruthModule) -> CalibrationSettings {
    CalibrationSettings {
        gravity_mps2: m.environment.gravity_mps2,
        field: FieldReference::Absolute {
            field_ut: m.environment.field_ut,
        },
        ..CalibrationSettings::default()
    }
}

fn hand_held(module: &TruthModule, poses: usize, seed: u64) -> Vec<Pose> {
    poses_of(SampleStream::new(
        module.clone(),
        &MotionScript::HandHeld { poses },
        MotionSettings::default(),
        seed,
    ))
}

#[test]
fn recovers_injected_parameters_within_three_sigma() {
    for seed in [1_u64, 2, 3] {
        let module = TruthModule::random(seed);
        let poses = hand_held(&module, 60, seed + 100);
        let cal = calibrate(&poses, &settings(&module)).unwrap();
        assert!(cal.rejected.is_empty(), "seed {seed}: {:?}", cal.rejected);
        let (mag_truth, rot) = module.effective_mag().unwrap();
        for (name, est, truth, sigma) in [
            (
                "accel",
                cal.accel.params.to_vector(),
                module.effective_accel().to_vector(),
                cal.accel.quality.sigma,
            ),
            (
                "mag",
                cal.mag.params.to_vector(),
                mag_truth.to_vector(),
                cal.mag.quality.sigma,
            ),
        ] {
            for i in 0..9 {
                let z = (est[i] - truth[i]) / sigma[i];
                assert!(
                    z.abs() < 3.0,
                    "seed {seed} {name} param {i}: {} vs {} ({z:.1}σ)",
                    est[i],
                    truth[i]
                );
            }
        }
        // Alignment: the estimated M should equal the truth rotation (body → magnetometer frame).
        let err = (cal.alignment.m_matrix() - rot).norm();
        let sig = cal.alignment.angles_sigma_rad.norm();
        assert!(
            err < 3.0 * sig + 1e-6,
            "seed {seed}: alignment error {err} vs σ {sig}"
        );
        assert!(
            (cal.alignment.dip_deg - module.environment.dip_deg).abs()
                < 3.0 * cal.alignment.dip_sigma_deg
        );
        assert!(
            cal.predicted_heading_error_deg < 0.3,
            "{}",
            cal.predicted_heading_error_deg
        );
        assert!(cal.accel.quality.held_out_rms.is_some() && cal.mag.quality.held_out_rms.is_some());
    }
}

fn turntable_heading_errors(
    module: &TruthModule,
    cal: &compassd_model::calibrate::Calibration,
    temperature_c: f64,
) -> Vec<f64> {
    let corr = cal.corrector().unwrap();
    let settings = MotionSettings {
        temperature_c,
        ..MotionSettings::default()
    };
    let stream = SampleStream::new(
        module.clone(),
        &MotionScript::paper_turntable(),
        settings,
        9,
    );
    stream
        .filter(|s| s.still)
        .map(|s| {
            let at = corr
                .attitude(&s.raw.accel, &s.raw.mag.field_reading())
                .unwrap();
            heading_difference_deg(at.heading_deg, s.heading_deg)
        })
        .collect()
}

fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
}

#[test]
fn calibrated_heading_is_accurate_and_ignores_bridge_offset_drift() {
    // The bridge offset alone drifts here (sensitivity and bias tempcos have tests of their own).
    let mut module = TruthModule::random(4).without_tempco();
    // A strong temperature coefficient: 10 counts/°C.
    module.bridge_offset_tempco_counts_per_c = Vector3::new(10.0, -8.0, 6.0);
    let cal = calibrate(&hand_held(&module, 60, 40), &settings(&module)).unwrap();
    let at25 = turntable_heading_errors(&module, &cal, 25.0);
    let at60 = turntable_heading_errors(&module, &cal, 60.0);
    assert!(rms(&at25) < 0.5, "{}", rms(&at25));
    // 35 °C of drift moves the bridge offset by hundreds of counts; the heading must not move.
    assert!(
        (rms(&at60) - rms(&at25)).abs() < 0.05,
        "{} vs {}",
        rms(&at60),
        rms(&at25)
    );
}

#[test]
fn too_few_poses_is_a_typed_error() {
    let module = TruthModule::random(5);
    let poses = hand_held(&module, 8, 1);
    assert!(matches!(
        calibrate(&poses, &settings(&module)),
        Err(CalibrationError::TooFewPoses { have: 8, .. })
    ));
}

#[test]
fn yaw_only_is_refused_naming_the_motion() {
    let module = TruthModule::random(6);
    let poses = poses_of(SampleStream::new(
        module.clone(),
        &MotionScript::CarCircles { stops: 30 },
        MotionSettings::default(),
        2,
    ));
    let err = calibrate(&poses, &settings(&module)).unwrap_err();
    assert_eq!(
        err,
        CalibrationError::MissingMotion {
            triad: Triad::Accelerometer,
            missing: MissingMotion::YawOnly
        }
    );
    assert!(err.to_string().contains("tilt"), "{err}");
}

#[test]
fn rotation_about_one_axis_is_refused() {
    let module = TruthModule::random(7);
    // Pitch only, heading fixed: gravity stays in the body x-z plane.
    let stations: Vec<Station> = (0..24)
        .map(|i| Station::new(30.0, -80.0 + 7.0 * f64::from(i), 0.0, 2.0))
        .collect();
    let poses = poses_of(SampleStream::new(
        module.clone(),
        &MotionScript::Stations { stations },
        MotionSettings::default(),
        3,
    ));
    let err = calibrate(&poses, &settings(&module)).unwrap_err();
    assert!(
        matches!(
            err,
            CalibrationError::MissingMotion {
                triad: Triad::Accelerometer,
                missing: MissingMotion::SingleAxis { .. }
            }
        ),
        "{err:?}"
    );
    assert!(err.to_string().contains("side"), "{err}");
}

#[test]
fn disturbed_poses_are_rejected_and_listed() {
    let module = TruthModule::random(8);
    let mut rng_stations = MotionScript::HandHeld { poses: 50 }
        .stations(&mut rand_chacha::rand_core::SeedableRng::seed_from_u64(5));
    // A magnet near three poses: one changes the magnitude, two mostly the direction.
    rng_stations[5].disturbance_ut = [3.0, 0.0, 0.0];
    rng_stations[17].disturbance_ut = [0.0, -2.0, 1.0];
    rng_stations[33].disturbance_ut = [-1.5, 1.5, -1.5];
    let poses = poses_of(SampleStream::new(
        module.clone(),
        &MotionScript::Stations {
            stations: rng_stations.clone(),
        },
        MotionSettings::default(),
        6,
    ));
    assert_eq!(poses.len(), 50);
    let cal = calibrate(&poses, &settings(&module)).unwrap();
    let rejected: Vec<usize> = cal.rejected.iter().map(|r| r.pose_index).collect();
    assert_eq!(rejected, vec![5, 17, 33], "{:?}", cal.rejected);
    assert!(cal.rejected.iter().all(|r| matches!(
        r.reason,
        RejectReason::FieldMagnitude { .. } | RejectReason::Dip { .. }
    )));
    assert_eq!(cal.poses_used, 47);
    let errs = turntable_heading_errors(&module, &cal, 25.0);
    assert!(rms(&errs) < 0.5, "{}", rms(&errs));
}

#[test]
fn a_pose_with_linear_acceleration_is_rejected() {
    let module = TruthModule::random(9);
    let mut poses = hand_held(&module, 40, 7);
    // As if the module was accelerating steadily at 0.3 m/s² during pose 12.
    poses[12].accel *= 1.03;
    let cal = calibrate(&poses, &settings(&module)).unwrap();
    assert_eq!(cal.rejected.len(), 1, "{:?}", cal.rejected);
    assert_eq!(cal.rejected[0].pose_index, 12);
    assert!(matches!(
        cal.rejected[0].reason,
        RejectReason::GravityMagnitude { .. }
    ));
}

#[test]
fn nan_pose_is_a_typed_error() {
    let module = TruthModule::random(10);
    let mut poses = hand_held(&module, 20, 8);
    poses[3].mag.z = f64::NAN;
    assert_eq!(
        calibrate(&poses, &settings(&module)),
        Err(CalibrationError::NotFinite { index: 3 })
    );
}

#[test]
fn relative_calibration_gives_the_same_heading() {
    let module = TruthModule::random(11);
    let poses = hand_held(&module, 40, 9);
    let abs = calibrate(&poses, &settings(&module)).unwrap();
    let rel = calibrate(
        &poses,
        &CalibrationSettings {
            field: FieldReference::Relative,
            ..settings(&module)
        },
    )
    .unwrap();
    assert!(rel.is_relative() && !abs.is_relative());
    let a = turntable_heading_errors(&module, &abs, 25.0);
    let r = turntable_heading_errors(&module, &rel, 25.0);
    assert!((rms(&a) - rms(&r)).abs() < 0.01);
}

#[test]
fn the_cube_alone_cannot_calibrate_the_accelerometer() {
    // 24 positions but only 6 gravity directions: scalar calibration needs 9 (the cube is for eq. 9).
    let module = TruthModule::random(12);
    let poses = poses_of(SampleStream::new(
        module.clone(),
        &MotionScript::Cube24,
        MotionSettings::default(),
        4,
    ));
    let err = calibrate(&poses, &settings(&module)).unwrap_err();
    assert!(
        matches!(
            err,
            CalibrationError::IllConditioned {
                triad: Triad::Accelerometer,
                distinct: 6,
                ..
            }
        ),
        "{err:?}"
    );
    assert!(err.to_string().contains("45°"), "{err}");
}
