#![allow(clippy::unwrap_used)]
use super::*;
use crate::calibrate::{CalibrationSettings, FieldReference};
use crate::evaluate::{
    install_in_vehicle, level_heading_errors_deg, oracle_corrector, rms, to_sample,
    turntable_rms_at_deg,
};
use crate::pose::{DetectorSettings, PoseDetector};
use crate::temperature::{calibrate_with_temperature, TemperatureSettings};
use crate::testing::central_difference_jacobian;
use crate::truth::{MotionScript, MotionSettings, SampleStream, TruthModule};
use nalgebra::Matrix3;

/// Static poses of `script` in sessions ("days"), each at one temperature, one after the other in device time.
fn sessions(module: &TruthModule, script: &MotionScript, temps_c: &[f64], seed: u64) -> Vec<Pose> {
    let mut out = Vec::new();
    let mut offset = 0.0;
    for (k, &t) in temps_c.iter().enumerate() {
        let settings = MotionSettings {
            temperature_c: t,
            rate_hz: 50.0,
            time_offset_s: offset,
            ..MotionSettings::default()
        };
        let mut det = PoseDetector::new(DetectorSettings {
            min_separation_deg: 0.0,
            ..DetectorSettings::default()
        });
        for s in SampleStream::new(module.clone(), script, settings, seed + k as u64) {
            det.push(to_sample(&s));
        }
        det.finish();
        let poses = det.poses().to_vec();
        offset = poses.last().map_or(offset, |p| p.t_end_s) + 100.0;
        out.extend(poses);
    }
    out
}

fn place(module: &TruthModule) -> PlaceReference {
    PlaceReference {
        gravity_mps2: module.environment.gravity_mps2,
        field: module.environment.field_ut,
        dip_deg: module.environment.dip_deg,
    }
}

/// The prior of `[calibration]` about 25 °C for a corrector (scales from its matrices).
fn prior_about(base: &Corrector, reference_c: f64) -> TemperatureModel {
    let scale = |m: &Matrix3<f64>| {
        let inv = m.try_inverse().unwrap();
        Vector3::from_fn(|i, _| inv.column(i).norm())
    };
    TemperatureModel::from_prior(
        reference_c,
        &TemperatureSettings::default(),
        &scale(&base.accel_matrix),
        &scale(&base.mag_matrix),
        1.0,
    )
}

/// [`refine_temperature`] with the default settings, which must succeed.
fn refine(
    base: &Corrector,
    model: &TemperatureModel,
    poses: &[Pose],
    place: PlaceReference,
) -> Refinement {
    refine_temperature(base, model, poses, place, &RefineSettings::default()).unwrap()
}

#[test]
fn jacobian_matches_finite_differences() {
    let module = TruthModule::random(3);
    let poses = sessions(
        &module,
        &MotionScript::HandHeld { poses: 8 },
        &[5.0, 45.0],
        1,
    );
    let base = oracle_corrector(&module).unwrap();
    let model = prior_about(&base, 25.0);
    let mut start: [f64; REFINE_PARAM_COUNT] = std::array::from_fn(|i| flatten(&model)[i].value);
    // Away from zero, so that every column is exercised.
    for (i, v) in start.iter_mut().enumerate() {
        *v += if i % 6 < 3 { 1e-4 } else { 0.3 } * (1.0 + i as f64 / 10.0);
    }
    let all: Vec<usize> = (0..REFINE_PARAM_COUNT).collect();
    let mut problem = RefineProblem::new(
        base,
        poses.iter().collect(),
        poses
            .iter()
            .map(|p| p.temperature_c.unwrap() - 25.0)
            .collect(),
        place(&module),
        &RefineSettings::default(),
        start,
        &all,
    )
    .unwrap();
    // Away from zero for the place terms too.
    let mut x = problem.params();
    let n = x.len();
    x[n - 2] = 0.01;
    x[n - 1] = 0.003;
    problem.set_params(&x);
    let analytic = problem.jacobian().unwrap();
    let numeric = central_difference_jacobian(&mut problem, 1e-6);
    // Column by column: the scale columns are some 10³ times the bias columns.
    for c in 0..analytic.ncols() {
        let scale = analytic.column(c).norm().max(1e-12);
        let err = (analytic.column(c) - numeric.column(c)).norm() / scale;
        assert!(err < 1e-5, "column {c}: relative Jacobian error {err}");
    }
}

/// A module calibrated at one temperature (the prior only), then seen hand-held on days at −10 … 50 °C: every
/// magnetometer sensitivity coefficient and accelerometer bias coefficient is estimated, within 4σ of the truth
/// re-expressed in the calibration's form, and the heading on the paper's turntable at −20 °C and 60 °C comes
/// within 2× of the true parameters' where the prior alone was several times worse.
#[test]
fn days_at_many_temperatures_determine_the_coefficients_of_a_hand_held_module() {
    let module = TruthModule::random(21);
    let session = sessions(&module, &MotionScript::HandHeld { poses: 40 }, &[25.0], 4);
    let settings = CalibrationSettings {
        gravity_mps2: module.environment.gravity_mps2,
        field: FieldReference::Absolute {
            field_ut: module.environment.field_ut,
        },
        ..CalibrationSettings::default()
    };
    let (cal, _) =
        calibrate_with_temperature(&session, &settings, &TemperatureSettings::default()).unwrap();
    let model = cal.temperature.unwrap();
    assert!(!model.any_fitted(), "one temperature: the prior only");
    let base = cal.corrector().unwrap();
    let days = sessions(
        &module,
        &MotionScript::HandHeld { poses: 12 },
        &[-10.0, 0.0, 10.0, 20.0, 30.0, 40.0, 50.0],
        9,
    );
    let r = refine(&base, &model, &days, place(&module));
    let names = r.estimated_names();
    for k in 0..3 {
        let c = r.model.mag.scale_per_c[k];
        assert_eq!(c.source, CoefficientSource::Fitted, "{names:?}");
        let want = module.mag_tempco.scale_per_c[k]
            / (1.0 + module.mag_tempco.scale_per_c[k] * (model.reference_c - 25.0));
        assert!(
            (c.value - want).abs() < 4.0 * c.sigma + 2e-5,
            "mag k_s {k}: {} vs {want} ± {}",
            c.value,
            c.sigma
        );
        let c = r.model.accel.bias_counts_per_c[k];
        assert_eq!(c.source, CoefficientSource::Fitted, "{names:?}");
        let shift = model.reference_c - 25.0;
        let (ks, kb) = (
            module.accel_tempco.scale_per_c[k],
            module.accel_tempco.bias_counts_per_c[k],
        );
        let want = kb - ks / (1.0 + ks * shift) * (module.accel.scalar.bias[k] + kb * shift);
        assert!(
            (c.value - want).abs() < 4.0 * c.sigma + 0.05,
            "accel k_b {k}: {} vs {want} ± {}",
            c.value,
            c.sigma
        );
    }
    assert!(r.rejected.is_empty(), "{:?}", r.rejected);
    assert_eq!(r.poses_range_c, (-10.0, 50.0));
    assert_eq!(r.model.range_c.0, -10.0);
    for t in [-20.0, 60.0] {
        let truth = crate::evaluate::oracle_corrector_at(&module, t).unwrap();
        let before = model.corrector_at(&base, t).unwrap();
        let after = r.model.corrector_at(&base, t).unwrap();
        let e = turntable_rms_at_deg(&module, &[&truth, &before, &after], 5, t);
        let (et, eb, ea) = (e[0], e[1], e[2]);
        eprintln!("{t} °C: truth {et:.3}°, prior only {eb:.3}°, refined {ea:.3}°");
        assert!(
            ea <= 2.0 * et.max(0.01),
            "{t} °C: refined {ea:.3}° vs truth {et:.3}°"
        );
        assert!(eb > 3.0 * ea, "{t} °C: prior {eb:.3}° vs refined {ea:.3}°");
    }
}

/// A vehicle (yaw only, level stops) calibrated at 25 °C, then stopping on days at 0 … 50 °C: the coefficients
/// level data determine are estimated (the accelerometer's x/y bias drift through the dip, the magnetometer's
/// x/y sensitivity), of each z axis's scale and bias drift at most one (they enter as one combination), and
/// the level heading at 0 °C and 50 °C improves.
#[test]
fn a_vehicle_estimates_what_level_stops_determine_and_holds_the_rest() {
    let bench = TruthModule::random(33);
    let soft = Matrix3::new(1.02, 0.01, 0.0, 0.01, 0.98, 0.005, 0.0, 0.005, 1.01);
    let installed = install_in_vehicle(&bench, soft, Vector3::new(8.0, -5.0, 3.0));
    // The calibration in force: module and installation right at 25 °C, the prior for temperature.
    let base = oracle_corrector(&installed).unwrap();
    let model = prior_about(&base, 25.0);
    let days = sessions(
        &installed,
        &MotionScript::CarCircles { stops: 12 },
        &[0.0, 10.0, 20.0, 30.0, 40.0, 50.0],
        2,
    );
    let r = refine(&base, &model, &days, place(&installed));
    let names = r.estimated_names();
    eprintln!("estimated: {names:?}");
    // What is not estimated is exactly as it was.
    for (after, before) in [(r.model.accel, model.accel), (r.model.mag, model.mag)] {
        for (a, b) in after.coefficients().iter().zip(before.coefficients()) {
            if a.source == CoefficientSource::Prior {
                assert_eq!(*a, b);
            }
        }
    }
    for want in [
        "accelerometer bias_x",
        "accelerometer bias_y",
        "magnetometer scale_x",
        "magnetometer scale_y",
    ] {
        assert!(names.iter().any(|n| n == want), "{want} not in {names:?}");
    }
    // Level, the accelerometer's x/y axes read about 0: their scale drift is invisible. Its z axis reads −g
    // throughout, so its scale and bias drift are one combination: at most one of them is estimated (the
    // other held), and likewise for the magnetometer's z axis, whose reading the dip fixes.
    for held in ["accelerometer scale_x", "accelerometer scale_y"] {
        assert!(!names.iter().any(|n| n == held), "{held} in {names:?}");
    }
    for pair in [
        ["accelerometer scale_z", "accelerometer bias_z"],
        ["magnetometer scale_z", "magnetometer bias_z"],
    ] {
        assert!(
            !pair.iter().all(|p| names.iter().any(|n| n == p)),
            "both of {pair:?} in {names:?}"
        );
    }
    for t in [0.0, 50.0] {
        let m = installed.at_temperature(t);
        let headings: Vec<f64> = (0..24).map(|k| f64::from(k) * 15.0).collect();
        let err = |c: &Corrector| {
            rms(&level_heading_errors_deg(&m, &headings, |a, y| {
                Some(c.attitude(a, y)?.heading_deg)
            }))
        };
        let (eb, ea) = (
            err(&model.corrector_at(&base, t).unwrap()),
            err(&r.model.corrector_at(&base, t).unwrap()),
        );
        eprintln!("{t} °C: level heading prior only {eb:.3}°, refined {ea:.3}°");
        assert!(
            ea < 0.5 * eb && ea < 0.2,
            "{t} °C: refined {ea:.3}° vs prior {eb:.3}°"
        );
    }
}

/// A pose beside a magnet among the days' poses is left out, and the result is as without it.
#[test]
fn a_disturbed_pose_is_left_out() {
    let module = TruthModule::random(8);
    let base = oracle_corrector(&module).unwrap();
    let model = prior_about(&base, 25.0);
    let mut days = sessions(
        &module,
        &MotionScript::HandHeld { poses: 10 },
        &[0.0, 25.0, 50.0],
        3,
    );
    let clean = refine(&base, &model, &days, place(&module));
    days[7].mag += Vector3::new(40.0, -30.0, 20.0);
    let r = refine(&base, &model, &days, place(&module));
    assert!(r.rejected.contains(&7), "{:?}", r.rejected);
    assert!(
        r.rejected.len() <= clean.rejected.len() + 2,
        "{:?} vs {:?}",
        r.rejected,
        clean.rejected
    );
    for k in 0..3 {
        let (a, b) = (r.model.mag.scale_per_c[k], clean.model.mag.scale_per_c[k]);
        assert!((a.value - b.value).abs() < 2.0 * b.sigma, "{a:?} vs {b:?}");
    }
}

#[test]
fn typed_errors_for_what_the_poses_cannot_determine() {
    let module = TruthModule::random(5);
    let base = oracle_corrector(&module).unwrap();
    let model = prior_about(&base, 25.0);
    let s = RefineSettings::default();
    let one_day = sessions(&module, &MotionScript::HandHeld { poses: 12 }, &[25.0], 1);
    assert!(matches!(
        refine_temperature(&base, &model, &one_day[..3], place(&module), &s),
        Err(RefineError::TooFewPoses { have: 3, .. })
    ));
    assert!(matches!(
        refine_temperature(&base, &model, &one_day, place(&module), &s),
        Err(RefineError::NotDetermined { .. })
    ));
    let mut no_t = one_day.clone();
    no_t[2].temperature_c = None;
    assert_eq!(
        refine_temperature(&base, &model, &no_t, place(&module), &s),
        Err(RefineError::NoTemperature { index: 2 })
    );
    // A pose where the model has no solution (250 °C: a denominator below 0.5) is left out, and said.
    let mut days = sessions(
        &module,
        &MotionScript::HandHeld { poses: 10 },
        &[0.0, 50.0],
        2,
    );
    days[4].temperature_c = Some(250.0);
    let r = refine_temperature(&base, &model, &days, place(&module), &s).unwrap();
    assert_eq!(r.unsolvable, vec![4]);
    assert!(!r.rejected.contains(&4));
}

/// The poses are taken where the field is 1.5 % stronger and the dip 0.5° steeper than at the calibration (the
/// vehicle travelled): the place terms take that up, and the heading at −20 °C and 60 °C is as good as at home.
#[test]
fn a_constant_difference_of_place_is_not_taken_for_temperature() {
    let module = TruthModule::random(21);
    let base = oracle_corrector(&module).unwrap();
    let model = prior_about(&base, 25.0);
    let days = sessions(
        &module,
        &MotionScript::HandHeld { poses: 12 },
        &[0.0, 10.0, 20.0, 30.0, 40.0],
        9,
    );
    let home = refine(&base, &model, &days, place(&module));
    let away_place = PlaceReference {
        field: module.environment.field_ut / 1.015,
        dip_deg: module.environment.dip_deg - 0.5,
        ..place(&module)
    };
    let away =
        refine_temperature(&base, &model, &days, away_place, &RefineSettings::default()).unwrap();
    assert!(
        (away.field_offset_pct - 1.5).abs() < 0.1,
        "{}",
        away.field_offset_pct
    );
    assert!(
        (away.dip_offset_deg - 0.5).abs() < 0.05,
        "{}",
        away.dip_offset_deg
    );
    assert!(home.field_offset_pct.abs() < 0.1 && home.dip_offset_deg.abs() < 0.05);
    for t in [-20.0, 60.0] {
        let truth = crate::evaluate::oracle_corrector_at(&module, t).unwrap();
        let e = turntable_rms_at_deg(
            &module,
            &[
                &truth,
                &home.model.corrector_at(&base, t).unwrap(),
                &away.model.corrector_at(&base, t).unwrap(),
            ],
            5,
            t,
        );
        let (et, eh, ea) = (e[0], e[1], e[2]);
        eprintln!("{t} °C: truth {et:.3}°, at home {eh:.3}°, away {ea:.3}°");
        assert!(
            ea <= 1.3 * eh + 0.005 && ea < 0.1,
            "{t} °C: {ea:.3}° vs {eh:.3}° at home"
        );
    }
}
