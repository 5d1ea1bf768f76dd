//! The installation layer from a drive of circles with only a few stops: the readings taken while driving
//! cover the headings the stops miss (intensity equation only), the stops give the vertical.
#![allow(clippy::unwrap_used)]

use compassd_model::install::{
    driving_readings, fit_installation, vehicle_poses, InstallError, LocalFieldRef,
    MIN_STOPS_WITH_DRIVING,
};
use compassd_model::pose::{DetectorSettings, PoseDetector};
use compassd_truth::evaluate::{
    level_heading_errors_deg, oracle_corrector, rms, to_sample, vehicle_installation,
};
use compassd_truth::{MotionScript, MotionSettings, SampleStream, TruthModule};

/// Four stops of a car turning circles (137.5° of yaw between stops, so they leave sectors uncovered), through
/// the detector, with every raw magnetometer reading of the drive.
/// The bench module, the installed one, the stops and every raw magnetometer reading `(t_s, reading)`.
type Drive = (
    TruthModule,
    TruthModule,
    Vec<compassd_model::pose::Pose>,
    Vec<(f64, nalgebra::Vector3<f64>)>,
);

fn circles(seed: u64, stops: usize) -> Drive {
    let bench = TruthModule::random(seed);
    let (installed, _, _) = vehicle_installation(seed, &bench);
    let settings = MotionSettings {
        rate_hz: 50.0,
        move_s: 6.0,
        move_accel_mps2: 2.5,
        ..MotionSettings::default()
    };
    let mut detector = PoseDetector::new(DetectorSettings {
        min_separation_deg: 2.0,
        ..DetectorSettings::default()
    });
    let mut samples = Vec::new();
    for s in SampleStream::new(
        installed.clone(),
        &MotionScript::CarCircles { stops },
        settings,
        seed,
    ) {
        let sample = to_sample(&s);
        samples.push((sample.t_s, sample.mag));
        detector.push(sample);
    }
    detector.finish();
    (bench, installed, detector.poses().to_vec(), samples)
}

#[test]
fn driving_readings_fill_the_headings_a_few_stops_miss() {
    for seed in [3u64, 8, 13] {
        let (bench, installed, stops, samples) = circles(seed, 4);
        let module = oracle_corrector(&bench).unwrap();
        let env = installed.environment;
        let reference = LocalFieldRef {
            field_ut: env.field_ut,
            dip_deg: env.dip_deg,
        };
        let at_stops = vehicle_poses(&module, &stops);
        assert!(
            at_stops.len() >= MIN_STOPS_WITH_DRIVING,
            "seed {seed}: {} stops",
            at_stops.len()
        );
        // The stops alone do not go round.
        assert!(matches!(
            fit_installation(&at_stops, reference),
            Err(InstallError::TooFewHeadings { .. })
        ));
        let driving = driving_readings(&module, &stops, &samples, 5.0, 2);
        assert!(
            driving.len() >= 60,
            "seed {seed}: {} readings while driving",
            driving.len()
        );
        let mut all = at_stops.clone();
        all.extend_from_slice(&driving);
        let inst = fit_installation(&all, reference).unwrap();
        // Both layers against the truth, noise-free, at 24 level headings.
        let headings: Vec<f64> = (0..24).map(|k| f64::from(k) * 15.0).collect();
        let before = rms(&level_heading_errors_deg(&installed, &headings, |a, m| {
            module.attitude(a, m).map(|at| at.heading_deg)
        }));
        let after = rms(&level_heading_errors_deg(&installed, &headings, |a, m| {
            let field = inst.correct(&module.mag(m))?;
            compassd_model::heading::attitude(&module.accel(a), &field).map(|at| at.heading_deg)
        }));
        eprintln!("seed {seed}: {} stops, {} readings while driving, level heading error {before:.2}° RMS module layer only, {after:.3}° with both", at_stops.len(), driving.len());
        assert!(before > 1.0, "seed {seed}: {before:.2}° RMS before");
        assert!(
            after <= 0.2,
            "seed {seed}: {after:.3}° RMS after (before {before:.2}°)"
        );
    }
}

#[test]
fn without_enough_stops_the_driving_readings_are_not_used() {
    let (bench, _, stops, samples) = circles(5, 2);
    let module = oracle_corrector(&bench).unwrap();
    assert!(vehicle_poses(&module, &stops).len() < MIN_STOPS_WITH_DRIVING);
    assert!(driving_readings(&module, &stops, &samples, 5.0, 2).is_empty());
}
