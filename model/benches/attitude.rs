//! Per-sample cost of the attitude estimator (`compassd_model::attitude`): a car turning and accelerating
//! (a 20 s circle at 10 m/s with a 1.5 m/s² start), with GNSS velocity at 5 Hz and without, and the same
//! samples through the seaway model (a declared boat, the antenna 2.7 m from the module), with GNSS and without.
//!
//! `cargo bench -p compassd-model --bench attitude`

use std::hint::black_box;

use compassd_model::attitude::{AttitudeEstimator, AttitudeSample, AttitudeSettings, VehicleModel};
use compassd_model::frame::{body_from_ned, field_ned};
use compassd_model::gnss::GnssFix;
use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use nalgebra::Vector3;

const G: f64 = 9.80665;

/// 100 Hz samples and 5 Hz fixes of a car that starts, then circles at 10 m/s (18°/s).
fn drive(n: usize) -> (Vec<AttitudeSample>, Vec<GnssFix>) {
    let m_ned = field_ned(50.0, 65.0);
    let mut samples = Vec::with_capacity(n);
    let mut fixes = Vec::new();
    for i in 0..n {
        let t = i as f64 * 0.01;
        let speed = (1.5 * t).min(10.0);
        let along = if speed < 10.0 { 1.5 } else { 0.0 };
        let rate = if speed >= 10.0 {
            18f64.to_radians()
        } else {
            0.0
        };
        let yaw = rate * (t - 10.0 / 1.5).max(0.0);
        let a_n = Vector3::new(
            along * yaw.cos() - speed * rate * yaw.sin(),
            along * yaw.sin() + speed * rate * yaw.cos(),
            0.0,
        );
        let c = body_from_ned(yaw.to_degrees().rem_euclid(360.0), 1.0, -0.5);
        samples.push(AttitudeSample {
            t_s: t,
            accel_mps2: c * (a_n - Vector3::new(0.0, 0.0, G)),
            field: c * m_ned,
        });
        if i % 20 == 0 {
            fixes.push(GnssFix {
                t_s: t,
                speed_mps: speed,
                track_deg: (speed > 0.5).then(|| yaw.to_degrees().rem_euclid(360.0)),
                climb_mps: Some(0.0),
            });
        }
    }
    (samples, fixes)
}

fn bench_attitude(c: &mut Criterion) {
    let (samples, fixes) = drive(6000);
    let mut group = c.benchmark_group("attitude_per_sample");
    group.throughput(Throughput::Elements(samples.len() as u64));
    let settings = AttitudeSettings {
        dip_deg: Some(65.0),
        declination_deg: Some(0.0),
        ..AttitudeSettings::road_vehicle(G)
    };
    // `settings` leaves the antenna undeclared: its offset is estimated (three more states). The GNSS antenna
    // declared 1.2 m behind and 1 m above the module: each fix predicted with its lever arm.
    let lever = AttitudeSettings {
        antenna_m: Some(Vector3::new(-1.2, 0.0, -1.0)),
        ..settings
    };
    // The same samples through the seaway model (a declared boat): the marine filter with a lever arm.
    let boat = AttitudeSettings {
        vehicle: VehicleModel::Boat,
        antenna_m: Some(Vector3::new(-1.0, 0.0, 2.5)),
        ..settings
    };
    for (name, with) in [
        ("gnss_5hz", settings),
        ("gnss_5hz_antenna_lever", lever),
        ("boat_gnss_5hz", boat),
    ] {
        group.bench_function(name, |b| {
            b.iter(|| {
                let Ok(mut e) = AttitudeEstimator::new(with) else {
                    return;
                };
                let mut next = 0;
                for s in &samples {
                    while next < fixes.len() && fixes[next].t_s <= s.t_s {
                        e.push_fix(fixes[next]);
                        next += 1;
                    }
                    let _ = black_box(e.push_sample(*s));
                }
            });
        });
    }
    for (name, with) in [("no_gnss", settings), ("boat_no_gnss", boat)] {
        group.bench_function(name, |b| {
            b.iter(|| {
                let Ok(mut e) = AttitudeEstimator::new(with) else {
                    return;
                };
                for s in &samples {
                    let _ = black_box(e.push_sample(*s));
                }
            });
        });
    }
    group.finish();
}

criterion_group!(benches, bench_attitude);
criterion_main!(benches);
