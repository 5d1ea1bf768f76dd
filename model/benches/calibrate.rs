//! Calibration time for 24, 200 and 2000 poses (both triads, with rejection and alignment), and the per-sample
//! cost of applying a calibration (correct both triads + heading).
//!
//! `cargo bench -p compassd-model --bench calibrate`

use std::hint::black_box;

use compassd_model::calibrate::{calibrate, CalibrationSettings, FieldReference};
use compassd_model::pose::{DetectorSettings, Pose, PoseDetector, Sample};
use compassd_model::truth::{MotionScript, MotionSettings, SampleStream, TruthModule};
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

criterion_group!(benches, bench_calibrate);
criterion_main!(benches);
