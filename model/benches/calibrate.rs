//! Calibration time for 24, 200 and 2000 poses (both triads, with rejection and alignment), the calibration with
//! the temperature model on a warming recording (60, 120 and 200 poses over a heater's 0 → 40 °C), the
//! re-estimation of the temperature coefficients with the calibration held (240 poses at −10 … 50 °C), and the
//! per-sample cost of applying a calibration (correct both triads + heading).
//!
//! `cargo bench -p compassd-model --bench calibrate`

use std::hint::black_box;

use compassd_model::calibrate::{calibrate, CalibrationSettings, FieldReference};
use compassd_model::pose::{DetectorSettings, Pose, PoseDetector, Sample};
use compassd_model::temperature::{
    calibrate_with_temperature, CoefficientSource, TemperatureSettings,
};
use compassd_model::temperature_refine::{refine_temperature, PlaceReference, RefineSettings};
use compassd_truth::evaluate::to_sample;
use compassd_truth::{MotionScript, MotionSettings, SampleStream, TemperatureScript, TruthModule};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use nalgebra::Vector3;

/// `poses` with a magnet (2-20 µT, a fixed pseudo-random direction) at every fifth station: 20 % disturbed.
fn disturbed(module: &TruthModule, n: usize, seed: u64) -> Vec<Pose> {
    let mut rng = rand_chacha::rand_core::SeedableRng::seed_from_u64(seed);
    let mut stations = MotionScript::HandHeld { poses: n }.stations(&mut rng);
    for (i, s) in stations.iter_mut().enumerate().filter(|(i, _)| i % 5 == 2) {
        let k = i as f64;
        s.disturbance_ut = [
            2.0 + 18.0 * (k * 0.37).sin().abs(),
            -5.0 * (k * 1.3).cos(),
            3.0 * (k * 0.7).sin(),
        ];
    }
    poses(module, &MotionScript::Stations { stations }, seed)
}

fn poses(module: &TruthModule, script: &MotionScript, seed: u64) -> Vec<Pose> {
    let mut d = PoseDetector::new(DetectorSettings {
        min_separation_deg: 0.5,
        ..DetectorSettings::default()
    });
    // 2-4 s poses at 20 Hz keep the set-up short; the calibration cost does not depend on the rate.
    let settings = MotionSettings {
        rate_hz: 20.0,
        ..MotionSettings::default()
    };
    for s in SampleStream::new(module.clone(), script, settings, seed) {
        d.push(Sample {
            t_s: s.raw.t_s,
            accel: s.raw.accel,
            mag: s.raw.mag.field_reading(),
            bridge_offset: None,
            temperature_c: None,
        });
    }
    d.finish();
    d.poses().to_vec()
}

/// Poses of `script` with the module's temperature in each sample (20 Hz, as in `poses`).
fn poses_with_temperature(
    module: &TruthModule,
    script: &MotionScript,
    settings: MotionSettings,
    seed: u64,
) -> Vec<Pose> {
    let mut d = PoseDetector::new(DetectorSettings {
        min_separation_deg: 0.0,
        ..DetectorSettings::default()
    });
    let settings = MotionSettings {
        rate_hz: 20.0,
        ..settings
    };
    for s in SampleStream::new(module.clone(), script, settings, seed) {
        d.push(to_sample(&s));
    }
    d.finish();
    d.poses().to_vec()
}

/// `n` hand-held poses while a heater takes the module from 0 to 40 °C over the whole recording (its rate set
/// from the recording's length, so that the poses spread over the span for every `n`).
fn warming(module: &TruthModule, n: usize, seed: u64) -> Vec<Pose> {
    let script = MotionScript::HandHeld { poses: n };
    let duration_s =
        SampleStream::new(module.clone(), &script, MotionSettings::default(), seed).duration_s();
    let settings = MotionSettings {
        temperature_script: Some(TemperatureScript::Heater {
            start_c: 0.0,
            end_c: 40.0,
            rate_c_per_s: 40.0 / duration_s,
        }),
        ..MotionSettings::default()
    };
    poses_with_temperature(module, &script, settings, seed)
}

/// Sessions of `poses_each` hand-held poses, each at one temperature, one after the other in device time.
fn sessions(module: &TruthModule, poses_each: usize, temps_c: &[f64], seed: u64) -> Vec<Pose> {
    let mut out = Vec::new();
    let mut offset_s = 0.0;
    for (k, &t) in temps_c.iter().enumerate() {
        let settings = MotionSettings {
            temperature_c: t,
            time_offset_s: offset_s,
            ..MotionSettings::default()
        };
        let script = MotionScript::HandHeld { poses: poses_each };
        let poses = poses_with_temperature(module, &script, settings, seed + k as u64);
        offset_s = poses.last().map_or(offset_s, |p| p.t_end_s) + 100.0;
        out.extend(poses);
    }
    out
}

fn bench_calibrate(c: &mut Criterion) {
    let module = TruthModule::random(1);
    let settings = CalibrationSettings {
        field: FieldReference::Absolute { field_ut: 50.0 },
        ..CalibrationSettings::default()
    };
    let mut group = c.benchmark_group("calibrate");
    group.sample_size(20);
    for (name, script) in [
        ("24", MotionScript::HandHeld { poses: 24 }),
        ("200", MotionScript::HandHeld { poses: 200 }),
        ("2000", MotionScript::HandHeld { poses: 2000 }),
    ] {
        let p = poses(&module, &script, 7);
        group.throughput(Throughput::Elements(p.len() as u64));
        group.bench_with_input(BenchmarkId::new("poses", name), &p, |b, p| {
            b.iter(|| calibrate(black_box(p), &settings))
        });
    }
    // The robust path: 20 % of the poses disturbed, so the consensus runs for the magnetometer.
    for n in [200, 2000] {
        let p = disturbed(&module, n, 7);
        assert!(calibrate(&p, &settings).is_ok_and(|c| !c.rejected.is_empty()));
        group.throughput(Throughput::Elements(p.len() as u64));
        group.bench_with_input(BenchmarkId::new("disturbed_poses", n), &p, |b, p| {
            b.iter(|| calibrate(black_box(p), &settings))
        });
    }
    group.finish();

    let cal = calibrate(
        &poses(&module, &MotionScript::HandHeld { poses: 60 }, 3),
        &settings,
    );
    let Some(corrector) = cal.ok().and_then(|c| c.corrector()) else {
        return;
    };
    let samples: Vec<(Vector3<f64>, Vector3<f64>)> = SampleStream::new(
        module.clone(),
        &MotionScript::paper_turntable(),
        MotionSettings::default(),
        4,
    )
    .take(1000)
    .map(|s| (s.raw.accel, s.raw.mag.field_reading()))
    .collect();
    let mut group = c.benchmark_group("apply");
    group.throughput(Throughput::Elements(samples.len() as u64));
    group.bench_function("correct_and_heading_1000_samples", |b| {
        b.iter(|| {
            let mut sum = 0.0;
            for (a, m) in &samples {
                if let Some(at) = corrector.attitude(black_box(a), black_box(m)) {
                    sum += at.heading_deg;
                }
            }
            sum
        })
    });
    group.finish();
}

/// The two temperature paths: the calibration with the temperature model on a warming recording, and the
/// re-estimation of the 12 coefficients from poses kept at many temperatures.
fn bench_temperature(c: &mut Criterion) {
    let module = TruthModule::random(21);
    let env = module.environment;
    let settings = CalibrationSettings {
        gravity_mps2: env.gravity_mps2,
        field: FieldReference::Absolute {
            field_ut: env.field_ut,
        },
        ..CalibrationSettings::default()
    };
    let temperature = TemperatureSettings::default();
    let mut group = c.benchmark_group("calibrate_with_temperature");
    group.sample_size(20);
    for n in [60, 120, 200] {
        let p = warming(&module, n, 8);
        // Measure the path that fits the coefficients, not an early exit.
        assert_eq!(p.len(), n, "poses detected");
        let temps_c: Vec<f64> = p.iter().filter_map(|p| p.temperature_c).collect();
        let lo_c = temps_c.iter().copied().fold(f64::INFINITY, f64::min);
        let hi_c = temps_c.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        assert!(lo_c < 2.0 && hi_c > 38.0, "{n} poses at {lo_c}…{hi_c} °C");
        assert!(
            calibrate_with_temperature(&p, &settings, &temperature).is_ok_and(|(c, _)| c
                .temperature
                .is_some_and(|t| t
                    .mag
                    .scale_per_c
                    .iter()
                    .all(|k| k.source == CoefficientSource::Fitted))),
            "{n} warming poses: no fitted temperature model"
        );
        group.throughput(Throughput::Elements(p.len() as u64));
        group.bench_with_input(BenchmarkId::new("heater_0_40c_poses", n), &p, |b, p| {
            b.iter(|| calibrate_with_temperature(black_box(p), &settings, &temperature))
        });
    }
    group.finish();

    // The calibration in force: 40 poses at 25 °C (the prior only), as the service would hold it.
    let at_25 = sessions(&module, 40, &[25.0], 4);
    let Ok((cal, _)) = calibrate_with_temperature(&at_25, &settings, &temperature) else {
        panic!("the 25 °C calibration failed");
    };
    let (Some(base), Some(model)) = (cal.corrector(), cal.temperature) else {
        panic!("the 25 °C calibration has no corrector or temperature model");
    };
    let place = PlaceReference {
        gravity_mps2: env.gravity_mps2,
        field: env.field_ut,
        dip_deg: env.dip_deg,
    };
    let refine = RefineSettings::default();
    let days = sessions(&module, 40, &[-10.0, 2.0, 14.0, 26.0, 38.0, 50.0], 9);
    assert_eq!(days.len(), 240, "poses detected");
    let r = refine_temperature(&base, &model, &days, place, &refine);
    assert!(
        r.as_ref()
            .is_ok_and(|r| r.poses_used == 240 && !r.estimated.is_empty()),
        "refinement on 240 poses: {r:?}"
    );
    let mut group = c.benchmark_group("refine_temperature");
    group.sample_size(20);
    group.throughput(Throughput::Elements(days.len() as u64));
    group.bench_function("240_poses_m10_50c", |b| {
        b.iter(|| refine_temperature(&base, &model, black_box(&days), place, &refine))
    });
    group.finish();
}

criterion_group!(benches, bench_calibrate, bench_temperature);
criterion_main!(benches);
