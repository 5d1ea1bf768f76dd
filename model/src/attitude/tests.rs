#![allow(clippy::unwrap_used)]
//! Known-answer tests on seeded synthetic drives generated here (independently of the truth model's drive
//! script): a car with stops, accelerations, braking, corners, road slopes, body pitch and roll with the
//! acceleration, vibration, and GNSS velocity with noise and a time offset.

use super::*;
use crate::frame::{body_from_ned, field_ned};
use crate::heading::heading_difference_deg;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

const G: f64 = 9.80665;
const DIP_DEG: f64 = 65.0;

struct Drive {
    samples: Vec<AttitudeSample>,
    /// True (heading, pitch, roll) per sample, degrees.
    truth: Vec<(f64, f64, f64)>,
    moving: Vec<bool>,
    /// NED velocity at each sample's time.
    vel: Vec<Vector3<f64>>,
}

#[derive(Clone, Copy)]
struct DriveSpec {
    seed: u64,
    rate_hz: f64,
    duration_s: f64,
    vibration_mps2: f64,
    body_deg_per_mps2: f64,
    slope_deg: f64,
}

impl DriveSpec {
    fn car(seed: u64) -> Self {
        Self {
            seed,
            rate_hz: 100.0,
            duration_s: 240.0,
            vibration_mps2: 0.3,
            body_deg_per_mps2: 0.5,
            slope_deg: 3.0,
        }
    }
}

/// Speed (m/s) and yaw rate (rad/s) commands per segment.
fn drive(spec: DriveSpec) -> Drive {
    let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
    let dt = 1.0 / spec.rate_hz;
    let n = (spec.duration_s * spec.rate_hz) as usize;
    // Segments: (duration, longitudinal accel, yaw rate) chosen as a driver would.
    let mut speed = 0.0f64;
    let mut yaw = rng.random_range(0.0..std::f64::consts::TAU);
    let mut seg_left = 0.0;
    let mut accel = 0.0;
    let mut yaw_rate = 0.0;
    let mut target_speed: f64 = 0.0;
    let mut stopped_for = 0.0;
    let mut speeds = Vec::with_capacity(n);
    let mut yaws = Vec::with_capacity(n);
    let mut dist = Vec::with_capacity(n);
    let mut s_dist = 0.0;
    let slope_phase: [f64; 3] = [rng.random(), rng.random(), rng.random()];
    for _ in 0..n {
        if seg_left <= 0.0 {
            let choice: f64 = rng.random();
            if speed < 0.5 && stopped_for < 8.0 {
                // Stay stopped 8-20 s.
                seg_left = rng.random_range(8.0..20.0);
                accel = 0.0;
                yaw_rate = 0.0;
                target_speed = 0.0;
                stopped_for = seg_left;
            } else if choice < 0.35 || speed < 2.0 {
                target_speed = rng.random_range(8.0..22.0);
                accel = rng.random_range(1.5..3.0);
                seg_left = rng.random_range(3.0..8.0);
                yaw_rate = 0.0;
                stopped_for = 0.0;
            } else if choice < 0.7 {
                // A corner: lateral acceleration up to 4 m/s².
                let lat: f64 = rng.random_range(1.5..4.0);
                let rate = (lat / speed.max(1.0)).min(25f64.to_radians());
                let angle = rng.random_range(45f64..180.0).to_radians();
                yaw_rate = if rng.random::<bool>() { rate } else { -rate };
                seg_left = angle / rate;
                accel = 0.0;
                target_speed = speed;
            } else if choice < 0.85 {
                target_speed = 0.0;
                accel = -rng.random_range(1.5..3.0);
                seg_left = speed / -accel + 1.0;
                yaw_rate = 0.0;
            } else {
                seg_left = rng.random_range(3.0..10.0);
                accel = 0.0;
                yaw_rate = 0.0;
                target_speed = speed;
            }
        }
        seg_left -= dt;
        if accel > 0.0 && speed < target_speed {
            speed = (speed + accel * dt).min(target_speed);
        } else if accel < 0.0 {
            speed = (speed + accel * dt).max(target_speed);
        }
        if speed < 0.5 && accel <= 0.0 {
            speed = (speed - 2.0 * dt).max(0.0);
        }
        // A car turns only while it rolls.
        yaw += yaw_rate * dt * speed.min(1.0);
        s_dist += speed * dt;
        speeds.push(speed);
        yaws.push(yaw);
        dist.push(s_dist);
    }
    // Smooth the speed a little (a driver's jerk), so the acceleration has no steps.
    let smooth = |x: &[f64], tc: f64| -> Vec<f64> {
        let a = dt / (tc + dt);
        let mut y = x[0];
        x.iter()
            .map(|v| {
                y += a * (v - y);
                y
            })
            .collect()
    };
    let speeds = smooth(&smooth(&speeds, 0.3), 0.3);
    let yaws = smooth(&yaws, 0.2);
    let slope = |s: f64| -> (f64, f64) {
        let p = spec.slope_deg.to_radians();
        let pitch = p
            * (0.6 * (s / 180.0 + slope_phase[0] * 6.0).sin()
                + 0.4 * (s / 67.0 + slope_phase[1] * 6.0).sin());
        let bank = 0.3 * p * (s / 90.0 + slope_phase[2] * 6.0).sin();
        (pitch, bank)
    };
    let vel: Vec<Vector3<f64>> = (0..n)
        .map(|i| {
            let (pitch, _) = slope(dist[i]);
            let v = speeds[i];
            Vector3::new(
                v * pitch.cos() * yaws[i].cos(),
                v * pitch.cos() * yaws[i].sin(),
                -v * pitch.sin(),
            )
        })
        .collect();
    let mut samples = Vec::with_capacity(n);
    let mut truth = Vec::with_capacity(n);
    let mut moving = Vec::with_capacity(n);
    let noise = Normal::new(0.0, 1.0).unwrap();
    let m_ned = field_ned(50.0, DIP_DEG);
    let mut body_lp = Vector2::zeros();
    for i in 0..n {
        let (ip, im) = (i.saturating_sub(1), (i + 1).min(n - 1));
        let span = (im - ip) as f64 * dt;
        let a_n = (vel[im] - vel[ip]) / span;
        let yaw_rate = angle_diff(yaws[im], yaws[ip]) / span;
        let a_long = (speeds[im] - speeds[ip]) / span;
        let a_lat = speeds[i] * yaw_rate;
        // Suspension: pitch up with braking? A car squats (nose up) accelerating and dives braking; rolls out
        // of a corner. First-order lag of 0.25 s.
        let k = spec.body_deg_per_mps2.to_radians();
        let target = Vector2::new(k * a_long, -k * a_lat);
        body_lp += (target - body_lp) * (dt / (0.25 + dt));
        let (road_pitch, road_bank) = slope(dist[i]);
        let pitch = road_pitch + body_lp.x;
        let roll = road_bank + body_lp.y;
        let yaw_deg = wrap_360(yaws[i].to_degrees());
        let c = body_from_ned(yaw_deg, pitch.to_degrees(), roll.to_degrees());
        let is_moving = speeds[i] > 0.1 || a_n.norm() > 0.2;
        let vib = if is_moving { spec.vibration_mps2 } else { 0.02 };
        let f = c * (a_n - Vector3::new(0.0, 0.0, G))
            + Vector3::from_fn(|_, _| vib * noise.sample(&mut rng));
        let m = c * m_ned + Vector3::from_fn(|_, _| 0.05 * noise.sample(&mut rng));
        samples.push(AttitudeSample {
            t_s: i as f64 * dt,
            accel_mps2: f,
            field: m,
        });
        truth.push((yaw_deg, pitch.to_degrees(), roll.to_degrees()));
        moving.push(is_moving);
    }
    Drive {
        samples,
        truth,
        moving,
        vel,
    }
}

/// GNSS fixes at `rate_hz` with `noise_mps` per axis; a fix stamped `t` is the velocity at `t + tau_s`.
fn gnss(d: &Drive, rate_hz: f64, noise_mps: f64, tau_s: f64, seed: u64) -> Vec<GnssFix> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x9e37);
    let noise = Normal::new(0.0, noise_mps).unwrap();
    let dt = d.samples[1].t_s - d.samples[0].t_s;
    let end = d.samples.last().unwrap().t_s;
    let mut out = Vec::new();
    let mut t = 1.0;
    while t < end - 1.0 {
        let tv = t + tau_s;
        let i = ((tv / dt) as usize).min(d.vel.len() - 2);
        let w = tv / dt - i as f64;
        let v = d.vel[i] * (1.0 - w) + d.vel[i + 1] * w;
        let (n, e, dn) = (
            v.x + noise.sample(&mut rng),
            v.y + noise.sample(&mut rng),
            v.z + noise.sample(&mut rng),
        );
        let speed = n.hypot(e);
        out.push(GnssFix {
            t_s: t,
            speed_mps: speed,
            track_deg: (speed >= 0.5).then(|| wrap_360(e.atan2(n).to_degrees())),
            climb_mps: Some(-dn),
        });
        t += 1.0 / rate_hz;
    }
    out
}

struct Score {
    moving_rms: f64,
    moving_p95: f64,
    moving_max: f64,
    within_2sigma: f64,
    still_rms: f64,
    plain_moving_rms: f64,
    plain_still_rms: f64,
    max_step_deg: f64,
    median_sigma: f64,
}

fn rms(x: &[f64]) -> f64 {
    (x.iter().map(|v| v * v).sum::<f64>() / x.len().max(1) as f64).sqrt()
}

fn p95(x: &[f64]) -> f64 {
    let mut a: Vec<f64> = x.iter().map(|v| v.abs()).collect();
    a.sort_by(f64::total_cmp);
    a.get(((a.len() as f64) * 0.95) as usize)
        .copied()
        .unwrap_or(0.0)
}

fn run(d: &Drive, fixes: &[GnssFix], settings: AttitudeSettings) -> (Score, AttitudeEstimator) {
    let mut est = AttitudeEstimator::new(settings).unwrap();
    // Fixes are handed over as a receiver would: each once its time (plus 0.2 s of latency) has come.
    let mut next_fix = 0;
    let (mut mv, mut st, mut pm, mut ps) = (vec![], vec![], vec![], vec![]);
    let mut within = 0usize;
    let mut sigmas = vec![];
    let mut prev: Option<f64> = None;
    let mut max_step: f64 = 0.0;
    for (i, s) in d.samples.iter().enumerate() {
        while next_fix < fixes.len() && fixes[next_fix].t_s + 0.2 <= s.t_s {
            est.push_fix(fixes[next_fix]);
            next_fix += 1;
        }
        let out = est.push_sample(*s).unwrap();
        let err = heading_difference_deg(out.heading_deg, d.truth[i].0);
        if let Some(p) = prev.filter(|_| s.t_s >= 5.0) {
            let true_step = heading_difference_deg(d.truth[i].0, d.truth[i - 1].0);
            let step = (heading_difference_deg(out.heading_deg, p) - true_step).abs();
            if step > max_step && std::env::var("ATT_DEBUG").is_ok() {
                println!(
                    "step {step:.2}° at {:.2} s: {:?} truth {:?}",
                    s.t_s, out, d.truth[i]
                );
            }
            max_step = max_step.max(step);
        }
        prev = Some(out.heading_deg);
        let plain = crate::heading::attitude(&s.accel_mps2, &s.field).unwrap();
        let plain_err = heading_difference_deg(plain.heading_deg, d.truth[i].0);
        if s.t_s < 5.0 {
            continue;
        }
        if d.moving[i] {
            mv.push(err);
            pm.push(plain_err);
            sigmas.push(out.heading_sigma_deg);
            if err.abs() <= 2.0 * out.heading_sigma_deg {
                within += 1;
            }
        } else {
            if err.abs() > 1.0 && std::env::var("ATT_DEBUG_STILL").is_ok() {
                println!("still err {err:.2} at {:.2}: {:?}", s.t_s, out);
            }
            st.push(err);
            ps.push(plain_err);
        }
    }
    let score = Score {
        moving_rms: rms(&mv),
        moving_p95: p95(&mv),
        moving_max: mv.iter().fold(0.0f64, |a, b| a.max(b.abs())),
        within_2sigma: within as f64 / mv.len().max(1) as f64,
        still_rms: rms(&st),
        plain_moving_rms: rms(&pm),
        plain_still_rms: rms(&ps),
        max_step_deg: max_step,
        median_sigma: {
            sigmas.sort_by(f64::total_cmp);
            sigmas.get(sigmas.len() / 2).copied().unwrap_or(0.0)
        },
    };
    (score, est)
}

fn settings() -> AttitudeSettings {
    AttitudeSettings {
        dip_deg: Some(DIP_DEG),
        declination_deg: Some(0.0),
        ..AttitudeSettings::road_vehicle(G)
    }
}

fn print(label: &str, s: &Score) {
    println!(
        "{label}: moving RMS {:.2}° p95 {:.2}° max {:.2}°, |err| ≤ 2σ {:.1} %, still RMS {:.3}° (plain: moving {:.2}°, still {:.3}°), largest step {:.2}°, median σ {:.2}°",
        s.moving_rms,
        s.moving_p95,
        s.moving_max,
        100.0 * s.within_2sigma,
        s.still_rms,
        s.plain_moving_rms,
        s.plain_still_rms,
        s.max_step_deg,
        s.median_sigma
    );
}

#[test]
fn gnss_aided_drives_meet_the_targets() {
    for seed in 1..=3 {
        let d = drive(DriveSpec::car(seed));
        let fixes = gnss(&d, 5.0, 0.05, -0.08, seed);
        let (s, est) = run(&d, &fixes, settings());
        print(&format!("seed {seed}, GNSS 5 Hz"), &s);
        let (tau, tau_sigma) = est.time_offset_s();
        println!(
            "  time offset {tau:.3} ± {tau_sigma:.3} s (true -0.080 s), fixes {:?}",
            est.fix_counts()
        );
        assert!(
            s.plain_moving_rms > 5.0,
            "the drive must be hard for the plain tilt compensation"
        );
        assert!(s.moving_rms <= 1.0, "moving RMS {:.2}°", s.moving_rms);
        assert!(s.moving_p95 <= 2.1, "moving p95 {:.2}°", s.moving_p95);
        assert!(s.within_2sigma >= 0.9, "2σ coverage {:.3}", s.within_2sigma);
        assert!(
            s.still_rms <= 1.2 * s.plain_still_rms,
            "still {:.3}° vs plain {:.3}°",
            s.still_rms,
            s.plain_still_rms
        );
        assert!((tau + 0.08).abs() < 0.04, "time offset {tau}");
    }
}

#[test]
fn any_receiver_rate_and_offset_sign() {
    let d = drive(DriveSpec::car(7));
    for (rate, tau) in [(1.0, -0.08), (10.0, -0.08), (5.0, 0.12), (5.0, -0.2)] {
        let fixes = gnss(&d, rate, 0.05, tau, 7);
        let (s, est) = run(&d, &fixes, settings());
        print(&format!("GNSS {rate} Hz, offset {tau} s"), &s);
        println!("  time offset {:.3} s", est.time_offset_s().0);
        // 1 Hz gives a fifth of the velocity information of 5 Hz.
        let limit = if rate < 2.0 { 1.6 } else { 1.2 };
        assert!(
            s.moving_rms <= limit,
            "{rate} Hz {tau} s: moving RMS {:.2}°",
            s.moving_rms
        );
        assert!(
            s.within_2sigma >= 0.85,
            "{rate} Hz: 2σ coverage {:.3}",
            s.within_2sigma
        );
    }
}

#[test]
fn without_gnss_the_tilt_is_carried_honestly() {
    for seed in 1..=3 {
        let d = drive(DriveSpec::car(seed));
        let (s, _) = run(&d, &[], settings());
        print(&format!("seed {seed}, no GNSS"), &s);
        assert!(s.moving_rms <= 4.0, "moving RMS {:.2}°", s.moving_rms);
        assert!(s.moving_rms < 0.5 * s.plain_moving_rms);
        assert!(s.within_2sigma >= 0.8, "2σ coverage {:.3}", s.within_2sigma);
        // The first second of a stop still carries the manoeuvre's tilt (the filter's lag and the detector's
        // half-second window): measured up to 1.7x the plain compensation on still samples without GNSS.
        assert!(
            s.still_rms <= 1.8 * s.plain_still_rms,
            "still {:.3}° vs plain {:.3}°",
            s.still_rms,
            s.plain_still_rms
        );
        assert!(s.max_step_deg < 3.0, "a jump of {:.2}°", s.max_step_deg);
    }
}

#[test]
fn an_outage_grows_the_sigma_and_makes_no_jump() {
    let d = drive(DriveSpec::car(4));
    let fixes: Vec<GnssFix> = gnss(&d, 5.0, 0.05, -0.08, 4)
        .into_iter()
        .filter(|f| !(100.0..140.0).contains(&f.t_s))
        .collect();
    let (s, _) = run(&d, &fixes, settings());
    print("GNSS with a 40 s outage", &s);
    assert!(s.moving_rms <= 2.0);
    assert!(s.within_2sigma >= 0.85);
    assert!(s.max_step_deg < 3.0, "a jump of {:.2}°", s.max_step_deg);
}

#[test]
fn the_jacobian_matches_numeric_differences() {
    let d = drive(DriveSpec::car(2));
    let fixes = gnss(&d, 5.0, 0.05, -0.08, 2);
    let mut est = AttitudeEstimator::new(settings()).unwrap();
    let mut fi = 0;
    for s in d.samples.iter().take(9000) {
        while fi < fixes.len() && fixes[fi].t_s <= s.t_s {
            est.push_fix(fixes[fi]);
            fi += 1;
        }
        est.push_sample(*s).unwrap();
    }
    // Give the state a compliance and a low-passed force so every column is exercised.
    est.k = Matrix2::new(0.01, -0.002, 0.003, -0.008);
    est.lp = Vector2::new(1.7, -2.4);
    est.psi = 0.05;
    let b = Buffered {
        t_s: 0.0,
        f: Vector3::new(1.5, -2.0, -9.6),
        m: Vector3::new(18.0, -7.0, 44.0),
    };
    check_columns(&est, &b, 5e-3);
    // Without compliance the basis's turn under a tilt change (second order in K·lp) is absent: tight.
    est.k = Matrix2::zeros();
    check_columns(&est, &b, 1e-3);
}

fn check_columns(est: &AttitudeEstimator, b: &Buffered, tolerance: f64) {
    let (_, j) = est.accel_and_jacobian(b).unwrap();
    let h = 1e-6;
    for col in 0..I_V {
        let mut plus = est.clone();
        let mut minus = est.clone();
        let mut dx = Vec10::zeros();
        dx[col] = h;
        plus.inject(&dx);
        dx[col] = -h;
        minus.inject(&dx);
        let ap = plus.accel_and_jacobian(b).unwrap().0.a_ne;
        let am = minus.accel_and_jacobian(b).unwrap().0.a_ne;
        let numeric = (ap - am) / (2.0 * h);
        for r in 0..2 {
            assert!(
                (numeric[r] - j[(r, col)]).abs() <= tolerance * (1.0 + numeric[r].abs()),
                "column {col} row {r}: analytic {} numeric {}",
                j[(r, col)],
                numeric[r]
            );
        }
    }
}

#[test]
fn bad_input_is_a_typed_error() {
    let mut est = AttitudeEstimator::new(settings()).unwrap();
    let ok = AttitudeSample {
        t_s: 1.0,
        accel_mps2: Vector3::new(0.0, 0.0, -G),
        field: Vector3::new(20.0, 0.0, 40.0),
    };
    assert!(est.push_sample(ok).is_ok());
    assert_eq!(
        est.push_sample(ok),
        Err(AttitudeError::TimeOrder {
            t_s: 1.0,
            previous_s: 1.0
        })
    );
    let nan = AttitudeSample {
        t_s: 2.0,
        accel_mps2: Vector3::new(f64::NAN, 0.0, -G),
        ..ok
    };
    assert_eq!(
        est.push_sample(nan),
        Err(AttitudeError::NotFinite { t_s: 2.0 })
    );
    let mut fresh = AttitudeEstimator::new(settings()).unwrap();
    let pole = AttitudeSample {
        field: Vector3::new(0.0, 0.0, 40.0),
        ..ok
    };
    assert_eq!(
        fresh.push_sample(pole),
        Err(AttitudeError::NoHeading { t_s: 1.0 })
    );
    let bad = AttitudeSettings {
        lag_s: f64::NAN,
        ..settings()
    };
    assert!(matches!(
        AttitudeEstimator::new(bad),
        Err(AttitudeError::Setting { .. })
    ));
    assert_eq!(
        est.push_fix(GnssFix {
            t_s: 3.0,
            speed_mps: 300.0,
            track_deg: Some(0.0),
            climb_mps: None
        }),
        FixDisposition::Implausible("the speed is above 150 m/s")
    );
}
