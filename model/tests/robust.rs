//! The robust calibration on seeded random modules: disturbed poses found and rejected, clean ones kept, the
//! heading as good as the true parameters', the χ² gate, and a predicted heading error that bounds the real one.
#![allow(clippy::unwrap_used)]

use compassd_model::align::DirectionPair;
use compassd_model::calibrate::{
    calibrate, Calibration, CalibrationError, CalibrationSettings, Criterion, FieldReference,
    LikelyCause,
};
use compassd_model::robust::{consensus_dip, consensus_scalar};
use compassd_model::scalar::Observation;
use compassd_model::triad::ScalarParams;
use compassd_truth::evaluate::{
    disturbed_trial, grid_heading_error_deg, oracle_corrector, property_trial, rms,
    turntable_station_errors_deg, Trial, TrialSettings,
};
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn settings_for(trial: &Trial) -> CalibrationSettings {
    CalibrationSettings {
        gravity_mps2: trial.module.environment.gravity_mps2,
        field: FieldReference::Absolute {
            field_ut: trial.module.environment.field_ut,
        },
        ..CalibrationSettings::default()
    }
}

/// What one trial showed.
struct Outcome {
    missed_detectable: usize,
    clean_rejected: usize,
    heading_ok: bool,
    ratio: f64,
}

fn judge(trial: &Trial, cal: &Calibration, seed: u64) -> Outcome {
    let rejected: Vec<usize> = cal.rejected.iter().map(|r| r.pose_index).collect();
    let disturbed: Vec<usize> = trial.disturbed.iter().map(|d| d.pose).collect();
    let missed_detectable = trial
        .disturbed
        .iter()
        .filter(|d| {
            (d.field_change_ut.abs() > cal.detectable.field
                || d.dip_change_deg.abs() > cal.detectable.dip_deg)
                && !rejected.contains(&d.pose)
        })
        .count();
    let clean_rejected = rejected.iter().filter(|i| !disturbed.contains(i)).count();
    let corrector = cal.corrector().unwrap();
    let oracle = oracle_corrector(&trial.module).unwrap();
    let e = turntable_station_errors_deg(&trial.module, &[&corrector, &oracle], seed);
    let (ours, truth) = (rms(&e[0]), rms(&e[1]));
    let grid = grid_heading_error_deg(&trial.module, &corrector).unwrap();
    Outcome {
        missed_detectable,
        clean_rejected,
        heading_ok: ours <= 1.5 * truth + 0.01,
        ratio: grid / cal.predicted_heading_error_deg,
    }
}

/// The issue's property: k of n poses disturbed (k ≤ 0.3·n; 0.3-60 µT log-uniform, random directions, a third
/// turning the field only), over random modules, one run in four clean. 30-60 poses, so that at least 21 are
/// clean: with fewer, even a fit on exactly the clean poses misses the heading criterion by statistics alone
/// (measured in the accuracy program).
#[test]
fn disturbed_poses_are_found_and_the_heading_stays_at_the_truths_level() {
    const RUNS: u64 = 120;
    let (mut missed, mut runs_losing_clean, mut heading_fails, mut refused) = (0, 0, 0, 0);
    let mut ratios = Vec::new();
    for seed in 1..=RUNS {
        let trial = property_trial(seed, 30..=60);
        let cal = match calibrate(&trial.poses, &settings_for(&trial)) {
            Ok(c) => c,
            Err(e) => {
                // Only the χ² gate may refuse, at its stated rate.
                assert!(
                    matches!(e, CalibrationError::Inconsistent { .. }),
                    "seed {seed}: {e}"
                );
                refused += 1;
                continue;
            }
        };
        let o = judge(&trial, &cal, seed + 1000);
        missed += o.missed_detectable;
        runs_losing_clean += usize::from(o.clean_rejected > 0);
        heading_fails += usize::from(!o.heading_ok);
        ratios.push(o.ratio);
    }
    assert_eq!(
        missed, 0,
        "a disturbance above the stated detectable size was used"
    );
    // At most 1 % of runs lose a clean pose; at most 2 % miss the heading criterion (0.5 % over 1000 runs in
    // the accuracy program, of which most a fit on exactly the clean poses misses too).
    assert!(
        runs_losing_clean <= 1,
        "{runs_losing_clean} runs lost a clean pose"
    );
    assert!(
        heading_fails <= 2,
        "{heading_fails} runs missed the heading"
    );
    assert!(refused <= 1, "{refused} refused by the χ² gate");
    // Section 4: the real heading error is at most 3× the predicted 1σ in at least 99 % of runs.
    let over = ratios.iter().filter(|r| **r > 3.0).count();
    assert!(
        over <= ratios.len() / 100,
        "{over} of {} over 3×",
        ratios.len()
    );
}

/// The issue's measured case: a magnet at 3 of 24 hand-held poses (10-25 µT on a 54 µT field). The plain fit
/// kept all three in 5 of 10 recordings and erred by up to 12.8°; now all three are rejected, always.
#[test]
fn the_three_magnet_poses_of_the_issue_are_rejected() {
    for seed in 1..=10 {
        let trial = disturbed_trial(
            seed,
            &TrialSettings {
                poses: 24,
                disturbed: 3,
                range_ut: (10.0, 25.0),
                direction_only_share: 0.0,
                field_ut: 54.0,
            },
        );
        let cal = calibrate(&trial.poses, &settings_for(&trial)).unwrap();
        let mut rejected: Vec<usize> = cal.rejected.iter().map(|r| r.pose_index).collect();
        let mut disturbed: Vec<usize> = trial.disturbed.iter().map(|d| d.pose).collect();
        rejected.sort_unstable();
        disturbed.sort_unstable();
        assert_eq!(rejected, disturbed, "seed {seed}");
        let o = judge(&trial, &cal, seed);
        assert!(o.heading_ok, "seed {seed}");
    }
}

/// A field that differs from pose to pose by a few times the noise at every pose (a gradient, steel around):
/// no single pose stands out, so nothing is rejected, and the χ² gate refuses naming the field.
#[test]
fn a_field_varying_from_pose_to_pose_is_refused_by_the_chi2_gate() {
    for seed in [3, 4, 5] {
        let trial = disturbed_trial(
            seed,
            &TrialSettings {
                poses: 40,
                disturbed: 40,
                range_ut: (0.04, 0.12),
                direction_only_share: 0.0,
                field_ut: 50.0,
            },
        );
        let err = calibrate(&trial.poses, &settings_for(&trial)).unwrap_err();
        match err {
            CalibrationError::Inconsistent {
                criterion, cause, ..
            } => {
                assert!(
                    matches!(criterion, Criterion::FieldMagnitude | Criterion::Dip),
                    "seed {seed}: {err}"
                );
                assert_eq!(cause, LikelyCause::FieldVaries, "seed {seed}: {err}");
                assert!(err.to_string().contains("steel"), "{err}");
            }
            CalibrationError::TooManyDisturbed { .. } => {}
            other => panic!("seed {seed}: {other}"),
        }
    }
}

/// More disturbed poses than the stated share: refused, never a calibration bent by them.
#[test]
fn beyond_the_breakdown_share_the_calibration_is_refused() {
    for seed in [1, 2, 3] {
        let trial = disturbed_trial(
            seed,
            &TrialSettings {
                poses: 30,
                disturbed: 14,
                range_ut: (5.0, 30.0),
                direction_only_share: 0.0,
                field_ut: 50.0,
            },
        );
        let err = calibrate(&trial.poses, &settings_for(&trial)).unwrap_err();
        assert!(
            matches!(
                err,
                CalibrationError::TooManyDisturbed { .. } | CalibrationError::Inconsistent { .. }
            ),
            "seed {seed}: {err}"
        );
    }
}

fn sphere_observations(truth: &ScalarParams, n: usize, q: f64, seed: u64) -> Vec<Observation> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let d = Vector3::<f64>::from_fn(|_, _| rng.random_range(-1.0..1.0)).normalize();
            Observation {
                reading: truth.sensitivity() * (d * q) + truth.bias,
                sigma: Vector3::repeat(1e-3),
            }
        })
        .collect()
}

/// Known answer: 30 % of the poses moved by 5-50 % of Q, the consensus still lands on the truth and names
/// exactly the clean poses.
#[test]
fn the_scalar_consensus_ignores_30_percent_of_gross_outliers() {
    let truth = ScalarParams {
        scale: Vector3::new(1.04, 0.96, 1.02),
        nonorthogonality_cos: Vector3::new(0.012, -0.008, 0.015),
        bias: Vector3::new(2.0, -3.0, 1.5),
    };
    let q = 50.0;
    for seed in 1..=5 {
        let mut obs = sphere_observations(&truth, 30, q, seed);
        let mut rng = ChaCha8Rng::seed_from_u64(100 + seed);
        let bad: Vec<usize> = (0..9).map(|k| k * 3 + 1).collect();
        for &i in &bad {
            let d = Vector3::<f64>::from_fn(|_, _| rng.random_range(-1.0..1.0)).normalize();
            obs[i].reading += d * q * rng.random_range(0.05..0.5);
        }
        let c = consensus_scalar(&obs, q, 9).unwrap();
        let clean: Vec<usize> = (0..30).filter(|i| !bad.contains(i)).collect();
        assert_eq!(c.inliers, clean, "seed {seed}");
        let (a, b) = (c.estimate.to_vector(), truth.to_vector());
        for k in 0..9 {
            assert!((a[k] - b[k]).abs() < 1e-6, "seed {seed} parameter {k}");
        }
    }
}

/// Known answer for the alignment consensus: a misalignment of about 1° and a 60° dip, 30 % of the poses with
/// the field turned by 1-10°.
#[test]
fn the_dip_consensus_ignores_30_percent_of_turned_fields() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let dip = 60.0_f64.to_radians();
    let m = compassd_model::triad::misalignment_matrix(&Vector3::new(0.01, -0.015, 0.02));
    let mut pairs = Vec::new();
    let bad: Vec<usize> = (0..8).map(|k| k * 3).collect();
    for i in 0..26 {
        let c = compassd_truth::body_from_ned(
            rng.random_range(0.0..360.0),
            rng.random_range(-80.0..80.0),
            rng.random_range(-180.0..180.0),
        );
        let down = c * Vector3::z();
        let mut field_body = c * Vector3::new(dip.cos(), 0.0, dip.sin());
        if bad.contains(&i) {
            let axis = nalgebra::Unit::new_normalize(field_body.cross(&Vector3::x()));
            let turn = rng.random_range(1.0_f64..10.0).to_radians();
            field_body = nalgebra::Rotation3::from_axis_angle(&axis, turn) * field_body;
        }
        pairs.push(DirectionPair {
            down,
            field: m * field_body,
            sigma_rad: 1e-6,
        });
    }
    let c = consensus_dip(&pairs, 1).unwrap();
    let clean: Vec<usize> = (0..26).filter(|i| !bad.contains(i)).collect();
    assert_eq!(c.inliers, clean);
    // The consensus is the small-angle linear model: its error is second order in the ~1° misalignment
    // (≈ 3·10⁻⁴ here); the least-squares fit that restarts from it removes that.
    assert!(
        (c.estimate[3] - dip.sin()).abs() < 1e-3,
        "{}",
        c.estimate[3]
    );
    let sub: Vec<DirectionPair> = c.inliers.iter().map(|&i| pairs[i]).collect();
    let fit = compassd_model::align::fit_dip_alignment(&sub).unwrap();
    assert!((fit.dip_deg - 60.0).abs() < 1e-3, "{}", fit.dip_deg);
}

/// The studentized residuals' leverages are those of the hat matrix: they sum to the nine parameters.
#[test]
fn leverages_sum_to_the_parameter_count() {
    let trial = disturbed_trial(11, &TrialSettings::default());
    let cal = calibrate(&trial.poses, &settings_for(&trial)).unwrap();
    assert!(cal.rejected.is_empty());
    let obs: Vec<Observation> = trial
        .poses
        .iter()
        .map(|p| Observation {
            reading: p.mag,
            sigma: p.mag_sigma,
        })
        .collect();
    let fit = compassd_model::scalar::fit_scalar(&obs, 50.0, &cal.mag.params).unwrap();
    let sum: f64 = obs.iter().map(|o| fit.judge(o).unwrap().leverage).sum();
    assert!((sum - 9.0).abs() < 0.05, "{sum}");
}
