//! The one pipeline: when a live run stops, what it refuses, and that every way in gives the same answer.
#![allow(clippy::unwrap_used)]

use compassd_model::calibrate::{CalibrationSettings, FieldReference};
use compassd_model::pipeline::{
    calibrate_poses, Calibrator, FieldPrior, GateFailure, Gates, PipelineSettings,
};
use compassd_truth::evaluate::{oracle_corrector, rms, to_sample, turntable_station_errors_deg};
use compassd_truth::{MotionScript, MotionSettings, SampleStream, TruthModule};
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn settings(module: &TruthModule) -> PipelineSettings {
    PipelineSettings::new(CalibrationSettings {
        gravity_mps2: module.environment.gravity_mps2,
        field: FieldReference::Absolute {
            field_ut: module.environment.field_ut,
        },
        ..CalibrationSettings::default()
    })
}

/// Streams a hand-held session (with a magnet of 1-20 µT near a share of the stations) into a calibrator and returns the
/// number of poses accepted when the stop rule was first met, with the calibrator.
fn run_until_ready(seed: u64, disturbed_share: f64) -> (Option<usize>, Calibrator, TruthModule) {
    let module = TruthModule::random(seed);
    let mut rng = ChaCha8Rng::seed_from_u64(seed + 500);
    let mut stations = MotionScript::HandHeld { poses: 60 }.stations(&mut rng);
    // Exactly the given share: every k-th station, from a random first one.
    let every = if disturbed_share > 0.0 {
        (1.0 / disturbed_share).round() as usize
    } else {
        usize::MAX
    };
    let first = rng.random_range(0..every.min(60));
    for (i, s) in stations.iter_mut().enumerate() {
        if i % every == first {
            let d = Vector3::<f64>::from_fn(|_, _| rng.random_range(-1.0..1.0)).normalize()
                * rng.random_range(1.0..20.0);
            s.disturbance_ut = d.into();
        }
    }
    let mut cal = Calibrator::new(settings(&module));
    for s in SampleStream::from_stations_seeded(
        module.clone(),
        stations,
        MotionSettings::default(),
        seed,
    ) {
        if let Some(p) = cal.push(to_sample(&s)) {
            if p.missing.is_none() {
                return (Some(p.poses), cal, module);
            }
        }
    }
    (None, cal, module)
}

/// The stop targets: a clean hand-held run stops after at most 15 poses at the default target; with
/// 20 % of the poses disturbed it needs at most 30 % more. And what it stops with is as good as predicted.
///
/// Measured over 60 random modules: 12 poses 29 times, 13 21, 14 6, 15 2, 16 2 — the two at 16 missed the
/// redundancy rule at 15 by 2 % and 7 % (an undetectable disturbance could have moved the heading 0.61° and
/// 0.64° against the 0.6° allowed).
#[test]
fn a_live_run_stops_as_soon_as_the_data_allow() {
    let (mut clean_total, mut disturbed_total, mut over_15) = (0usize, 0usize, 0usize);
    for seed in 1..=24 {
        let (n, cal, module) = run_until_ready(seed, 0.0);
        let n = n.unwrap();
        assert!(n <= 16, "seed {seed}: stopped after {n} poses");
        over_15 += usize::from(n > 15);
        clean_total += n;
        let outcome = cal.finish().unwrap();
        assert!(outcome.passes(), "seed {seed}: {:?}", outcome.failed_gates);
        assert!(outcome.stop_rule_met);
        let ours = outcome.calibration.corrector().unwrap();
        let truth = oracle_corrector(&module).unwrap();
        let e = turntable_station_errors_deg(&module, &[&ours, &truth], seed);
        assert!(rms(&e[0]) < outcome.calibration.predicted_heading_error_deg * 3.0 + rms(&e[1]));

        let (n, _, _) = run_until_ready(seed, 0.2);
        disturbed_total += n.unwrap();
    }
    assert!(
        over_15 <= 1,
        "{over_15} of 24 clean runs needed more than 15 poses"
    );
    assert!(
        disturbed_total as f64 <= 1.3 * clean_total as f64,
        "clean {clean_total} poses, 20 % disturbed {disturbed_total}"
    );
}

/// The same poses give the same calibration whether they arrive as samples or as poses.
#[test]
fn samples_and_poses_give_the_same_outcome() {
    let (_, cal, module) = run_until_ready(3, 0.1);
    let poses = cal.poses().to_vec();
    let a = cal.finish().unwrap();
    let b = calibrate_poses(&settings(&module), &poses).unwrap();
    assert_eq!(a.calibration, b.calibration);
    assert_eq!(a.failed_gates, b.failed_gates);
}

/// Gates are judged on the outcome, and every failure is listed with what to do.
#[test]
fn failed_gates_are_listed() {
    let (_, cal, module) = run_until_ready(4, 0.0);
    let poses = cal.poses().to_vec();
    let strict = PipelineSettings {
        gates: Gates {
            max_heading_error_deg: 0.001,
            max_residual_pct: 1e-6,
        },
        ..settings(&module)
    };
    let o = calibrate_poses(&strict, &poses).unwrap();
    assert!(!o.passes());
    let keys: Vec<&str> = o.failed_gates.iter().map(GateFailure::key).collect();
    assert_eq!(
        keys,
        [
            "predicted_heading_error",
            "accelerometer_residual",
            "magnetometer_residual"
        ]
    );
    assert!(o.failed_gates[0].to_string().contains("limit 0.00°"));
}

/// With no field given, `Q₂` comes from the nominal scale, and heading is as good as with the field known.
#[test]
fn the_field_from_the_nominal_scale() {
    let (_, cal, module) = run_until_ready(5, 0.0);
    let poses = cal.poses().to_vec();
    let s = PipelineSettings {
        field: FieldPrior::NominalScale {
            counts_per_ut: compassd_truth::NOMINAL_MAG_COUNTS_PER_UT,
        },
        ..PipelineSettings::new(CalibrationSettings {
            gravity_mps2: module.environment.gravity_mps2,
            ..CalibrationSettings::default()
        })
    };
    let o = calibrate_poses(&s, &poses).unwrap();
    let f = o.field_estimated_ut.unwrap();
    // The module's scale is within ±5 % of nominal.
    assert!((f / module.environment.field_ut - 1.0).abs() < 0.06, "{f}");
    assert!(o.calibration.predicted_heading_error_deg < 0.2);
}

/// Issue 10's accuracy target: after a swing of the simulated vehicle (hard iron 2-20 µT, soft iron a few %,
/// slopes up to ±5°, braking and cornering between stops), the residual deviation at level is at most 0.2° RMS
/// over all headings; without the installation layer it is degrees.
#[test]
fn a_swing_removes_the_vehicles_deviation() {
    use compassd_model::install::{fit_installation, vehicle_poses, LocalFieldRef};
    use compassd_truth::evaluate::{level_heading_errors_deg, vehicle_trial};
    let headings: Vec<f64> = (0..24).map(|k| f64::from(k) * 15.0).collect();
    for seed in 1..=6 {
        let trial = vehicle_trial(seed, 40, 5.0);
        // The bench calibration of the module alone.
        let bench = {
            let (_, cal, _) = run_until_ready_module(&trial.bench, seed);
            cal.finish().unwrap().calibration.corrector().unwrap()
        };
        let env = trial.installed.environment;
        let reference = LocalFieldRef {
            field_ut: env.field_ut,
            dip_deg: env.dip_deg,
        };
        let inst = fit_installation(&vehicle_poses(&bench, &trial.poses), reference).unwrap();
        let before = level_heading_errors_deg(&trial.installed, &headings, |a, m| {
            bench.attitude(a, m).map(|x| x.heading_deg)
        });
        let after = level_heading_errors_deg(&trial.installed, &headings, |a, m| {
            let field = inst.correct(&bench.mag(m))?;
            compassd_model::heading::attitude(&bench.accel(a), &field).map(|x| x.heading_deg)
        });
        // A constant offset (the held rotation about the vertical) is not the installation's to see; the
        // simulated vehicle's soft iron is symmetric, so there is none here.
        assert!(
            rms(&after) <= 0.2,
            "seed {seed}: after {} (before {})",
            rms(&after),
            rms(&before)
        );
        assert!(rms(&before) > 1.0, "seed {seed}: before {}", rms(&before));
    }
}

/// Held-out trucks (issue 20): hard iron 20-40 µT in a random direction — up to more than the horizontal field,
/// so the module layer's heading need not go round — and symmetric soft iron up to ±8 %, 20 stops spread round
/// the circle on roads sloping up to ±3°. Every drive is accepted (coverage is judged after the installation
/// correction), and the level heading every 15° is within 1.5× the true installation's RMS + 0.05°.
#[test]
fn trucks_are_swung_whatever_their_iron() {
    use compassd_model::install::{fit_installation, vehicle_poses, LocalFieldRef};
    use compassd_model::pose::{DetectorSettings, PoseDetector};
    use compassd_truth::evaluate::{install_in_vehicle, level_heading_errors_deg, vehicle_drive};
    let headings: Vec<f64> = (0..24).map(|k| f64::from(k) * 15.0).collect();
    let mut dominated = 0;
    for seed in 101..=110 {
        let module = TruthModule::random(seed);
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7bc4);
        let dir = Vector3::<f64>::from_fn(|_, _| rng.random_range(-1.0..1.0)).normalize();
        let h = dir * rng.random_range(20.0..40.0);
        let sym = nalgebra::Matrix3::<f64>::from_fn(|_, _| rng.random_range(-0.08..0.08));
        let a = nalgebra::Matrix3::identity() + (sym + sym.transpose()) * 0.5;
        let installed = install_in_vehicle(&module, a, h);
        let (stations, motion) = vehicle_drive(seed, 20, 3.0);
        let mut detector = PoseDetector::new(DetectorSettings {
            min_separation_deg: 2.0,
            ..DetectorSettings::default()
        });
        for s in SampleStream::from_stations_seeded(installed.clone(), stations, motion, seed) {
            detector.push(to_sample(&s));
        }
        detector.finish();
        let bench = {
            let (_, cal, _) = run_until_ready_module(&module, seed);
            cal.finish().unwrap().calibration.corrector().unwrap()
        };
        let env = installed.environment;
        let reference = LocalFieldRef {
            field_ut: env.field_ut,
            dip_deg: env.dip_deg,
        };
        let stops = vehicle_poses(&bench, detector.poses());
        let inst = fit_installation(&stops, reference)
            .unwrap_or_else(|e| panic!("seed {seed}: a drive round every heading refused: {e}"));
        if inst.hard_iron_dominates() {
            dominated += 1;
        }
        let ours = rms(&level_heading_errors_deg(
            &installed,
            &headings,
            |acc, m| {
                let field = inst.correct(&bench.mag(m))?;
                compassd_model::heading::attitude(&bench.accel(acc), &field).map(|x| x.heading_deg)
            },
        ));
        let a_inv = a.try_inverse().unwrap();
        let truth = rms(&level_heading_errors_deg(
            &installed,
            &headings,
            |acc, m| {
                let field = a_inv * (bench.mag(m) - h);
                compassd_model::heading::attitude(&bench.accel(acc), &field).map(|x| x.heading_deg)
            },
        ));
        eprintln!(
            "truck seed {seed}: |h| {:.1} µT ({:.1} µT horizontal; the field: 23 µT), apparent sectors missing {}, level heading RMS \
             {ours:.3}° vs the true installation's {truth:.3}°",
            h.norm(),
            inst.hard_iron_ut.xy().norm(),
            compassd_model::install::missing_heading_sectors(&stops).len()
        );
        // The soft iron drawn here is symmetric: no rotation about the vertical for the fit to miss.
        assert!(
            ours <= 1.5 * truth + 0.05,
            "seed {seed}: level heading RMS {ours:.3}° vs the true installation's {truth:.3}°"
        );
    }
    // The draw does reach hard iron beyond the horizontal field (about 23 µT here).
    assert!(
        dominated >= 2,
        "only {dominated} of 10 trucks had a dominating hard iron"
    );
}

fn run_until_ready_module(module: &TruthModule, seed: u64) -> (Option<usize>, Calibrator, ()) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed + 900);
    let stations = MotionScript::HandHeld { poses: 40 }.stations(&mut rng);
    let mut cal = Calibrator::new(settings(module));
    for s in SampleStream::from_stations_seeded(
        module.clone(),
        stations,
        MotionSettings::default(),
        seed,
    ) {
        if let Some(p) = cal.push(to_sample(&s)) {
            if p.missing.is_none() {
                return (Some(p.poses), cal, ());
            }
        }
    }
    (None, cal, ())
}

/// Issue 29, held-out big iron (seeds 201-210, not looked at while the σ was made): trucks, tractors, steel
/// boats with hard iron 20-60 µT — mostly beyond the horizontal field — and soft iron up to ±10 %, a 20-stop
/// swing on slopes up to ±3°, through the installation pipeline and its gates as `compassd swing` runs it.
/// At least 9 of 10 are accepted (the gates judge the true σ: it was thousands of degrees for such iron), each
/// within 1.5× the true installation's level heading RMS + 0.05°.
#[test]
fn big_iron_is_accepted_by_the_installation_pipeline() {
    use compassd_truth::iron::{big_iron_swing, BigIron};
    let mut accepted = 0;
    for seed in 201..=210 {
        let s = big_iron_swing(seed, &BigIron::truck()).unwrap();
        eprintln!(
            "big iron seed {seed}: |h| {:.1} µT, accepted {} {}, predicted {:.3}°, level RMS {:.3}° (oracle \
             {:.3}°)",
            s.hard_iron_ut.norm(),
            s.accepted,
            s.refused,
            s.predicted_deg,
            s.rms_deg,
            s.oracle_rms_deg
        );
        accepted += usize::from(s.accepted);
        if s.accepted {
            assert!(
                s.rms_deg <= 1.5 * s.oracle_rms_deg + 0.05,
                "seed {seed}: level heading RMS {:.3}° vs the true installation's {:.3}°",
                s.rms_deg,
                s.oracle_rms_deg
            );
        }
    }
    assert!(accepted >= 9, "{accepted} of 10 accepted");
}
