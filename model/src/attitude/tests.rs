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
/// The synthetic drives' field, µT.
const FIELD_UT: f64 = 50.0;

struct Drive {
    samples: Vec<AttitudeSample>,
    /// True (heading, pitch, roll) per sample, degrees.
    truth: Vec<(f64, f64, f64)>,
    moving: Vec<bool>,
    /// NED velocity at each sample's time.
    vel: Vec<Vector3<f64>>,
    /// Road pitch and bank, radians, per sample (the body's own tilt excluded).
    road: Vec<(f64, f64)>,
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
    let m_ned = field_ned(FIELD_UT, DIP_DEG);
    let mut body_lp = Vector2::zeros();
    let mut road = Vec::with_capacity(n);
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
        road.push((road_pitch, road_bank));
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
        road,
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
        field_ut: Some(FIELD_UT),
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

/// The drive as seen by a module mounted at `(yaw, pitch, roll)` degrees in the vehicle: vectors and truth in
/// the module's axes.
fn mounted(d: &Drive, yaw: f64, pitch: f64, roll: f64) -> Drive {
    let r = body_from_ned(yaw, pitch, roll);
    let samples = d
        .samples
        .iter()
        .map(|s| AttitudeSample {
            accel_mps2: r * s.accel_mps2,
            field: r * s.field,
            ..*s
        })
        .collect();
    let truth = d
        .truth
        .iter()
        .map(|&(h, p, ro)| crate::frame::euler_deg(&(r * body_from_ned(h, p, ro))))
        .collect();
    Drive {
        samples,
        truth,
        moving: d.moving.clone(),
        vel: d.vel.clone(),
        road: d.road.clone(),
    }
}

#[test]
fn the_climb_learns_the_modules_pitch_in_the_vehicle_and_is_optional() {
    // The velocity then leaves the body's xy plane by the mount's pitch (3° below it: the module's nose is
    // up): μ takes it, the targets hold.
    let base = drive(DriveSpec::car(5));
    let d = mounted(&base, 0.0, 3.0, 1.5);
    let fixes = gnss(&d, 5.0, 0.05, -0.08, 5);
    let (s, est) = run(&d, &fixes, settings());
    print("module pitched 3° and rolled 1.5° in the vehicle", &s);
    println!(
        "  mu {:.2}° ± {:.2}°",
        est.mu.to_degrees(),
        est.p[(I_MU, I_MU)].sqrt().to_degrees()
    );
    assert!(s.moving_rms <= 1.0, "moving RMS {:.2}°", s.moving_rms);
    assert!(s.moving_p95 <= 2.0, "moving p95 {:.2}°", s.moving_p95);
    assert!(s.within_2sigma >= 0.9);
    assert!(
        (est.mu.to_degrees() + 3.0).abs() < 0.5,
        "mu {}",
        est.mu.to_degrees()
    );
    // Turned 20° in the vehicle (declination unknown, so ψ₀'s prior is wide): the compliance is R·K·Rᵀ, still
    // symmetric, and the climb's direction in body axes follows from the track.
    let turned = mounted(&base, 20.0, 0.0, 0.0);
    let fixes_t = gnss(&turned, 5.0, 0.05, -0.08, 5);
    let wide = AttitudeSettings {
        declination_deg: None,
        ..settings()
    };
    let (s_t, est_t) = run(&turned, &fixes_t, wide);
    print("module turned 20° in the vehicle", &s_t);
    println!(
        "  psi0 {:.2}° (the declination: the field, not the module, defines the level frame)",
        est_t.psi.to_degrees()
    );
    assert!(s_t.moving_rms <= 1.0, "moving RMS {:.2}°", s_t.moving_rms);
    assert!(s_t.moving_p95 <= 2.0, "moving p95 {:.2}°", s_t.moving_p95);
    // A receiver without a climb: the road's slope only through the velocity, as before.
    let no_climb: Vec<GnssFix> = fixes
        .iter()
        .map(|f| GnssFix {
            climb_mps: None,
            ..*f
        })
        .collect();
    let (s, _) = run(&d, &no_climb, settings());
    print("the same without climb", &s);
    assert!(s.moving_rms <= 1.3, "moving RMS {:.2}°", s.moving_rms);
    assert!(s.within_2sigma >= 0.9);
}

/// The estimator after 90 s (9000 samples) of the seed-2 car with 5 Hz GNSS: a state with every part
/// exercised, for the tests that check its internals.
fn aided_car_after_90_s() -> AttitudeEstimator {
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
    est
}

#[test]
fn the_jacobian_matches_numeric_differences() {
    let mut est = aided_car_after_90_s();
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

#[test]
fn the_lever_arms_jacobian_matches_numeric_differences() {
    // The antenna 1.2 m behind and 1 m above the module, turning at 40°/s while the body rolls and pitches:
    // the fix's predicted velocity moves with the tilt, the compliance and ψ₀ as the Jacobian says.
    let mut est = aided_car_after_90_s();
    est.r = Vector3::new(-1.2, 0.3, -1.0);
    // Estimated: the offset's own columns are checked too.
    est.r_estimated = true;
    est.k = Matrix2::new(0.01, -0.002, 0.003, -0.008);
    est.lp = Vector2::new(1.7, -2.4);
    est.psi = 0.05;
    let inp = LeverInput {
        heading_rate: 40f64.to_radians(),
        lp_rate: Vector2::new(3.0, -5.0),
        road_rate: Vector2::new(0.02, -0.01),
        m: Vector3::new(18.0, -7.0, 44.0),
    };
    let lever = est.lever(&inp).unwrap();
    assert!(lever.ne.norm() > 0.5, "{}", lever.ne);
    let h = 1e-6;
    for col in 0..N {
        let mut plus = est.clone();
        let mut minus = est.clone();
        let mut dx = VecN::zeros();
        dx[col] = h;
        plus.inject(&dx);
        dx[col] = -h;
        minus.inject(&dx);
        let numeric = (plus.lever(&inp).unwrap().ne - minus.lever(&inp).unwrap().ne) / (2.0 * h);
        for r in 0..2 {
            assert!(
                (numeric[r] - lever.j[(r, col)]).abs() <= 1e-4 * (1.0 + numeric[r].abs()),
                "column {col} row {r}: analytic {} numeric {}",
                lever.j[(r, col)],
                numeric[r]
            );
        }
    }
    // At the module (no arm) nothing moves, but the offset's columns still say how a fix would see one.
    est.r = Vector3::zeros();
    let none = est.lever(&inp).unwrap();
    assert_eq!(none.ne, Vector2::zeros());
    assert_eq!(
        none.j.fixed_view::<2, I_R>(0, 0).into_owned(),
        SMatrix::<f64, 2, I_R>::zeros()
    );
    assert_eq!(
        none.j.fixed_view::<2, 3>(0, I_R).into_owned(),
        lever.j.fixed_view::<2, 3>(0, I_R).into_owned()
    );
    assert!(none.j.fixed_view::<2, 3>(0, I_R).norm() > 0.5);
    // Declared, the offset is not a state: its columns are zero.
    est.r_estimated = false;
    let declared = est.lever(&inp).unwrap();
    assert_eq!(
        declared.j.fixed_view::<2, 3>(0, I_R).into_owned(),
        SMatrix::<f64, 2, 3>::zeros()
    );
}

#[test]
fn the_climbs_jacobian_in_the_antenna_offset_matches_numeric_differences() {
    // A fix of the antenna climbing at 0.8 m/s at 12 m/s, the body turning at 40°/s, rolling and pitching:
    // the module's climb angle (the fix less the lever) moves with the offset as `climb_angle_dr` says.
    let mut est = aided_car_after_90_s();
    est.r_estimated = true;
    est.k = Matrix2::new(0.01, -0.002, 0.003, -0.008);
    est.lp = Vector2::new(1.7, -2.4);
    let inp = LeverInput {
        heading_rate: 40f64.to_radians(),
        lp_rate: Vector2::new(3.0, -5.0),
        road_rate: Vector2::new(0.02, -0.01),
        m: Vector3::new(18.0, -7.0, 44.0),
    };
    let (n, e, climb) = (7.0, -9.75, 0.8);
    let angle = |est: &AttitudeEstimator| {
        let l = est.lever(&inp).unwrap();
        let (n, e, c) = climb_at_module(n, e, climb, Some(&l));
        c.atan2(n.hypot(e))
    };
    for r in [Vector3::new(-1.2, 0.3, -1.0), Vector3::new(0.4, -0.8, 1.5)] {
        est.r = r;
        let l = est.lever(&inp).unwrap();
        assert!(l.j_down_r.norm() > 0.01, "{}", l.j_down_r);
        let (mn, me, mc) = climb_at_module(n, e, climb, Some(&l));
        let analytic = climb_angle_dr(mn, me, mc, &l);
        let h = 1e-6;
        for c in 0..3 {
            let (mut plus, mut minus) = (est.clone(), est.clone());
            plus.r[c] += h;
            minus.r[c] -= h;
            let numeric = (angle(&plus) - angle(&minus)) / (2.0 * h);
            assert!(
                (numeric - analytic[c]).abs() <= 1e-6 + 1e-4 * numeric.abs(),
                "r {r}: axis {c}: analytic {} numeric {numeric}",
                analytic[c]
            );
        }
    }
}

fn check_columns(est: &AttitudeEstimator, b: &Buffered, tolerance: f64) {
    let (_, j) = est.accel_and_jacobian(b).unwrap();
    let h = 1e-6;
    for col in 0..I_V {
        let mut plus = est.clone();
        let mut minus = est.clone();
        let mut dx = VecN::zeros();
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

/// Where the tail of the moving heading error comes from: per manoeuvre phase, and split into the served
/// road tilt's error, the body (compliance) tilt's error and the rest (field noise), each mapped to heading
/// by the sensitivity of the two-vector solution. Not an assertion: run with
/// `ATT_TAIL_SEEDS=1-12 cargo test --release -p compassd-model --lib attitude::tests::tail -- --ignored --nocapture`.
#[test]
#[ignore]
fn tail_analysis() {
    let seeds = std::env::var("ATT_TAIL_SEEDS").unwrap_or_else(|_| "1-12".into());
    let (a, b) = seeds.split_once('-').unwrap_or((&seeds, &seeds));
    let (a, b): (u64, u64) = (a.parse().unwrap(), b.parse().unwrap());
    const PHASES: [&str; 6] = ["slow<3", "onset", "corner", "accel", "cruise", "all"];
    // Per phase: n, sum e², tail n, tail sums of (road², body², rest²), and road² with the filter's own d
    // (no output smoothing) and with the filter's d of the same time (no lag: non-causal).
    let mut tot = [[0f64; 9]; 6];
    for seed in a..=b {
        let d = drive(DriveSpec::car(seed));
        let fixes = gnss(&d, 5.0, 0.05, -0.08, seed);
        let mut est = AttitudeEstimator::new(settings()).unwrap();
        let mut next_fix = 0;
        let n = d.samples.len();
        let dt = d.samples[1].t_s - d.samples[0].t_s;
        let lag_n = (settings().lag_s / dt).round() as usize;
        let mut rows = Vec::with_capacity(n);
        let mut filt_d = Vec::with_capacity(n);
        let mut fstats = Vec::with_capacity(n);
        let mut sens_v = Vec::with_capacity(n);
        for (i, s) in d.samples.iter().enumerate() {
            while next_fix < fixes.len() && fixes[next_fix].t_s + 0.2 <= s.t_s {
                est.push_fix(fixes[next_fix]);
                next_fix += 1;
            }
            let out = est.push_sample(*s).unwrap();
            filt_d.push(est.d);
            let mut fstat = [0f64; 8];
            if i >= lag_n {
                let k = i - lag_n;
                let sb = d.samples[k];
                let b = Buffered {
                    t_s: sb.t_s,
                    f: sb.accel_mps2,
                    m: sb.field,
                };
                if let Some((s0, _)) = est.accel_and_jacobian(&b) {
                    let (kp, km) = (k.saturating_sub(1), (k + 1).min(n - 1));
                    let a_true = (d.vel[km] - d.vel[kp]) / ((km - kp) as f64 * dt);
                    let yaw = d.truth[k].0.to_radians();
                    let ae = s0.a_ne - a_true.xy();
                    fstat = [
                        s0.pitch_rad().to_degrees() - d.truth[k].1,
                        s0.roll_rad().to_degrees() - d.truth[k].2,
                        heading_difference_deg(wrap_360(s0.heading_rad.to_degrees()), d.truth[k].0),
                        ae.x * yaw.cos() + ae.y * yaw.sin(),
                        -ae.x * yaw.sin() + ae.y * yaw.cos(),
                        est.psi.to_degrees(),
                        est.tau,
                        est.k[(1, 1)].to_degrees(),
                    ];
                }
            }
            fstats.push(fstat);
            let err = heading_difference_deg(out.heading_deg, d.truth[i].0);
            let (yaw, pitch, roll) = d.truth[i];
            let c = body_from_ned(yaw, pitch, roll);
            let d_true = c * Vector3::z();
            let (rp, rb) = d.road[i];
            let d_road = body_from_ned(yaw, rp.to_degrees(), rb.to_degrees()) * Vector3::z();
            let out_d = est.out_d.unwrap();
            let e = basis(&out_d);
            let body_est = est.out_k * est.out_lp;
            let proj = |v: Vector3<f64>| Vector2::new(v.dot(&e.0), v.dot(&e.1));
            let road_err = -proj(d_road - out_d);
            let body_err = body_est - proj(d_true - d_road);
            let down = tilted(&out_d, &e, &body_est);
            let h0 = solve(&down, &s.accel_mps2, &s.field, 0.0)
                .unwrap()
                .heading_rad;
            let mut jh = Vector2::zeros();
            for k in 0..2 {
                let mut dp = body_est;
                dp[k] += 1e-5;
                let hp = solve(&tilted(&out_d, &e, &dp), &s.accel_mps2, &s.field, 0.0)
                    .unwrap()
                    .heading_rad;
                jh[k] = angle_diff(hp, h0) / 1e-5;
            }
            let floor = heading_difference_deg(
                wrap_360(
                    solve(&d_true, &s.accel_mps2, &s.field, 0.0)
                        .unwrap()
                        .heading_rad
                        .to_degrees(),
                ),
                yaw,
            );
            // How well the velocity sees the heading's tilt direction at this sample: |∂a/∂δ · J/|J||, m/s² per rad.
            let sens = {
                let b = Buffered {
                    t_s: s.t_s,
                    f: s.accel_mps2,
                    m: s.field,
                };
                let (_, jj) = est.accel_and_jacobian(&b).unwrap();
                let u = jh / jh.norm();
                (Vector2::new(jj[(0, 0)], jj[(1, 0)]) * u.x
                    + Vector2::new(jj[(0, 1)], jj[(1, 1)]) * u.y)
                    .norm()
            };
            sens_v.push((sens, out.heading_sigma_deg));
            // Road error with the filter's current d.
            let fd_err = -proj(d_road - est.d);
            rows.push((
                err,
                jh.dot(&road_err).to_degrees(),
                jh.dot(&body_err).to_degrees(),
                floor,
                jh,
                fd_err,
                e,
                d_road,
            ));
        }
        let mut per = [[0f64; 9]; 6];
        let mut still = Vec::new();
        let mut moving = Vec::new();
        let mut within = 0usize;
        for i in 0..n {
            if d.samples[i].t_s >= 5.0 {
                if d.moving[i] {
                    moving.push(rows[i].0);
                    within += usize::from(rows[i].0.abs() <= 2.0 * sens_v[i].1);
                } else {
                    still.push(rows[i].0);
                }
            }
        }
        for i in 0..n {
            if d.samples[i].t_s < 5.0 || !d.moving[i] {
                continue;
            }
            let (err, road, body, floor, jh, fd_err, e, d_road) = rows[i];
            let nolag = filt_d[(i + lag_n).min(n - 1)];
            let proj = |v: Vector3<f64>| Vector2::new(v.dot(&e.0), v.dot(&e.1));
            let nolag_road = jh.dot(&-proj(d_road - nolag)).to_degrees();
            let now_road = jh.dot(&fd_err).to_degrees();
            let (ip, im) = (i.saturating_sub(10), (i + 10).min(n - 1));
            let acc = |k: usize| {
                let (kp, km) = (k.saturating_sub(1), (k + 1).min(n - 1));
                (d.vel[km] - d.vel[kp]) / ((km - kp) as f64 * dt)
            };
            let a_i = acc(i);
            let jerk = (acc(im) - acc(ip)).xy().norm() / ((im - ip) as f64 * dt);
            let speed = d.vel[i].xy().norm();
            let yaw_rate = heading_difference_deg(d.truth[im].0, d.truth[ip].0).to_radians()
                / ((im - ip) as f64 * dt);
            let a_lat = speed * yaw_rate;
            let a_long = (a_i.xy().norm_squared() - a_lat * a_lat).max(0.0).sqrt();
            let ph = if speed < 3.0 {
                0
            } else if jerk > 1.5 {
                1
            } else if a_lat.abs() > 1.0 {
                2
            } else if a_long > 1.0 {
                3
            } else {
                4
            };
            if let Ok(dir) = std::env::var("ATT_TAIL_DUMP") {
                use std::io::Write;
                let path = format!("{dir}/tail_{seed}.csv");
                let mut f = std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(path)
                    .unwrap();
                let sig = sens_v[i].1;
                let sens = sens_v[i].0;
                writeln!(f, "{:.2},{err:.3},{road:.3},{body:.3},{now_road:.3},{nolag_road:.3},{speed:.2},{a_lat:.3},{a_long:.3},{jerk:.3},{ph},{:.3},{:.3},{sig:.3},{sens:.3}", d.samples[i].t_s, jh.x, jh.y).unwrap();
                if i + lag_n < n {
                    let fs = fstats[i + lag_n];
                    let path = format!("{dir}/filt_{seed}.csv");
                    let mut f = std::fs::OpenOptions::new()
                        .create(true)
                        .append(true)
                        .open(path)
                        .unwrap();
                    writeln!(
                        f,
                        "{:.2},{:.3},{:.3},{:.3},{:.4},{:.4},{:.3},{:.4},{:.4}",
                        d.samples[i].t_s, fs[0], fs[1], fs[2], fs[3], fs[4], fs[5], fs[6], fs[7]
                    )
                    .unwrap();
                }
            }
            for p in [ph, 5] {
                let r = &mut per[p];
                r[0] += 1.0;
                r[1] += err * err;
                if err.abs() > 2.0 {
                    r[2] += 1.0;
                    r[3] += road * road;
                    r[4] += body * body;
                    r[5] += (err - road - body).powi(2);
                    r[6] += now_road * now_road;
                    r[7] += nolag_road * nolag_road;
                    r[8] += floor * floor;
                }
            }
        }
        let all = per[5];
        println!(
            "seed {seed}: moving n {} RMS {:.3}° p95 {:.2}° max {:.2}°, > 2°: {:.1} %, within 2σ {:.1} %, still RMS {:.3}°",
            all[0],
            (all[1] / all[0]).sqrt(),
            p95(&moving),
            moving.iter().fold(0f64, |a, b| a.max(b.abs())),
            100.0 * all[2] / all[0],
            100.0 * within as f64 / moving.len() as f64,
            rms(&still)
        );
        for p in 0..6 {
            for k in 0..9 {
                tot[p][k] += per[p][k];
            }
        }
    }
    let all_n = tot[5][0];
    let all_tail = tot[5][2];
    println!("phase: share of moving, RMS, % > 2°, share of the > 2° samples; in the tail RMS of road / body / rest / floor contributions, road with the filter's own d, road without lag");
    for p in 0..6 {
        let r = tot[p];
        let t = r[2].max(1.0);
        println!(
            "{:>7}: {:5.1} % of moving, RMS {:.2}°, {:5.1} % > 2°, {:5.1} % of tail | road {:.2}° body {:.2}° rest {:.2}° floor {:.2}° | road(filter d) {:.2}° road(no lag) {:.2}°",
            PHASES[p],
            100.0 * r[0] / all_n,
            (r[1] / r[0].max(1.0)).sqrt(),
            100.0 * r[2] / r[0].max(1.0),
            100.0 * r[2] / all_tail.max(1.0),
            (r[3] / t).sqrt(),
            (r[4] / t).sqrt(),
            (r[5] / t).sqrt(),
            (r[8] / t).sqrt(),
            (r[6] / t).sqrt(),
            (r[7] / t).sqrt(),
        );
    }
}

#[test]
fn the_curvature_moves_the_down_along_the_way_and_its_covariance_is_f_p_ft() {
    let mut est = aided_car_after_90_s();
    // Aided, moving at 20 m/s, the climb just used with no excess: on the floor.
    est.v = Some(Vector2::new(12.0, 16.0));
    est.moving = true;
    est.climb_t = est.filter_t;
    est.climb_excess = 0.0;
    assert!(est.on_floor());
    assert!((est.speed() - 20.0).abs() < 1e-12);
    // A full, well-conditioned covariance.
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let a = Mat::from_fn(|_, _| rng.random_range(-0.01..0.01));
    est.p = a * a.transpose() + Mat::identity() * 1e-6;
    let b = Buffered {
        t_s: 0.0,
        f: Vector3::new(1.5, -2.0, -9.6),
        m: Vector3::new(18.0, -7.0, 44.0),
    };
    let (_, j) = est.accel_and_jacobian(&b).unwrap();
    let dt = 0.01;
    let ds = 20.0 * dt;
    let mut f = Mat::identity();
    for r in 0..2 {
        for c in 0..N {
            f[(I_V + r, c)] += dt * j[(r, c)];
        }
        f[(I_D1 + r, I_W + r)] = ds;
        f[(I_W + r, I_W + r)] = (-ds / CURVATURE_LENGTH_M).exp();
    }
    let expected = f * est.p * f.transpose();
    let u = Vector2::new(0.6, -0.8);
    let mut prop = est.clone();
    prop.propagate(&j, dt, &u);
    let q = prop.p - expected;
    for r in 0..N {
        for c in 0..N {
            // Only the diagonal's process noise remains, and the curvature's along the travel.
            if r != c && !(r >= I_W && c >= I_W) {
                assert!(q[(r, c)].abs() < 1e-15, "({r}, {c}): {}", q[(r, c)]);
            }
        }
    }
    let qw = 2.0 * CURVATURE_SIGMA_DEG_PER_M.to_radians().powi(2) / CURVATURE_LENGTH_M * ds;
    let qu = q.fixed_view::<2, 2>(I_W, I_W);
    assert!((qu - u * u.transpose() * qw).norm() < 1e-15, "{qu}");
    // The nominal down moves by the curvature over the distance: 0.1°/m over 0.2 m.
    est.w = Vector2::new(0.1f64.to_radians(), 0.0);
    let d0 = est.d;
    let e = basis(&d0);
    let t = est.filter_t.unwrap();
    est.filter_step(&Buffered {
        t_s: t + dt,
        f: -d0 * G,
        m: Vector3::new(18.0, -7.0, 44.0),
    });
    let moved = (est.d - d0).dot(&e.0);
    assert!(
        (moved - 0.02f64.to_radians()).abs() < 1e-3 * 0.02f64.to_radians(),
        "moved {moved}"
    );
    // Where the climb says the vehicle does not move along its floor, the curvature is forgotten.
    est.climb_excess = 4f64.to_radians().powi(2);
    est.filter_step(&Buffered {
        t_s: t + 2.0 * dt,
        f: -d0 * G,
        m: Vector3::new(18.0, -7.0, 44.0),
    });
    assert_eq!(est.w, Vector2::zeros());
    assert_eq!(est.speed(), 0.0);
    assert_eq!(est.p[(I_D1, I_W)], 0.0);
}

/// A kind of travel of the truth model (`crate::truth::drive`, `crate::truth::seaway`): not this file's drives.
#[derive(Debug, Clone, Copy, PartialEq)]
enum TruthKind {
    Road,
    Yard,
    /// Issue 28's tight cycle (`DriveParams::tight_cycle`).
    Cycle,
    Seaway,
}

/// Where the truth model puts the module and the GNSS antenna on a drive, and whether the estimator is told
/// where the antenna is (`AttitudeSettings::antenna_m`).
#[derive(Debug, Clone, Copy, PartialEq)]
struct TruthArms {
    /// The module from the turning reference (the rear axle), body axes, m.
    module_m: [f64; 3],
    /// The antenna from the module, body axes, m.
    antenna_m: [f64; 3],
    /// The antenna's offset declared to the estimator.
    declared: bool,
}

impl TruthArms {
    /// Module, antenna and turning reference at one point.
    const NONE: Self = Self {
        module_m: [0.0; 3],
        antenna_m: [0.0; 3],
        declared: true,
    };

    /// `DriveParams::with_car_lever_arms`: the module 1.5 m ahead of the rear axle, the antenna 1.2 m behind
    /// it and 1 m above.
    fn car(declared: bool) -> Self {
        let p = crate::truth::drive::DriveParams::default().with_car_lever_arms();
        Self {
            module_m: p.module_m,
            antenna_m: p.antenna_m,
            declared,
        }
    }

    /// From `ATT_TRUTH_ARMS` (`car`, or `mx,my,mz,ax,ay,az` in metres; none when unset) and
    /// `ATT_TRUTH_DECLARE` (`0`: the antenna's offset not told to the estimator).
    fn from_env(default: Self) -> Self {
        let declared = std::env::var("ATT_TRUTH_DECLARE").map_or(true, |v| v != "0");
        match std::env::var("ATT_TRUTH_ARMS").as_deref() {
            Ok("car") => Self::car(declared),
            Ok(list) => {
                let v: Vec<f64> = list.split(',').map(|x| x.parse().unwrap()).collect();
                Self {
                    module_m: [v[0], v[1], v[2]],
                    antenna_m: [v[3], v[4], v[5]],
                    declared,
                }
            }
            Err(_) => Self {
                declared,
                ..default
            },
        }
    }
}

/// `ATT_TRUTH_START_S` (seconds, 0 unless given): when the truth harness's estimator starts (a daemon
/// restarted mid-drive).
fn truth_start_s() -> f64 {
    std::env::var("ATT_TRUTH_START_S")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0.0)
}

/// How the truth model's receiver reports: fix rate, the delay before a fix reaches the estimator, the
/// stamp's offset (`GnssSettings::offset_s`) and the velocity noise.
#[derive(Debug, Clone, Copy)]
struct TruthGnss {
    rate_hz: f64,
    latency_s: f64,
    offset_s: f64,
    noise_mps: f64,
}

impl TruthGnss {
    fn hz(rate_hz: f64) -> Self {
        Self {
            rate_hz,
            latency_s: 0.2,
            offset_s: 0.08,
            noise_mps: 0.05,
        }
    }
}

/// The errors of one truth-model run, degrees.
#[derive(Debug, Default)]
struct TruthScore {
    moving: Vec<f64>,
    moving_sigma: Vec<f64>,
    /// Still samples from 0.5 s after the stop on.
    still: Vec<f64>,
    still_sigma: Vec<f64>,
    /// The true calibration's plain tilt compensation on the same still samples.
    plain_still: Vec<f64>,
    plain_moving: Vec<f64>,
    /// The largest heading step beyond the true one, degrees.
    max_step: f64,
    /// Moving samples served by the seaway model.
    seaway: usize,
    /// Moving errors and 1σ while the vehicle's kind is undecided and the road model serves (see
    /// [`AttitudeEstimator::kind_undecided`]), with the sample's time.
    undecided: Vec<(f64, f64, f64)>,
    /// The same for every moving sample while the kind is undecided, whichever model serves (the plain
    /// tilt compensation or the marine model while a swing is seen, see [`AttitudeEstimator::undecided_swing`]).
    undecided_any: Vec<(f64, f64, f64)>,
    /// Moving samples whose served down mixed in the plain tilt compensation (see
    /// [`AttitudeEstimator::undecided_mix`]: only under `ATT_TOGGLES` 1073741824).
    mixed: usize,
    /// Moving errors and 1σ by the quality that served them.
    by_quality: std::collections::BTreeMap<&'static str, (Vec<f64>, Vec<f64>)>,
    /// The antenna's offset as the estimator has it ([`AttitudeEstimator::antenna_m`]) at 30, 60, 120 s and
    /// at the end: (time, estimate, 1σ), m.
    antenna: Vec<(f64, Vector3<f64>, Vector3<f64>)>,
    /// The time offset τ and ψ₀ at the end, with their 1σ (s, °).
    tau_psi: ((f64, f64), (f64, f64)),
    /// Moving: the served roll less the truth's, degrees.
    moving_roll: Vec<f64>,
    /// The filter's compliance `K` at the end (rad per m/s², tangent basis).
    compliance: Matrix2<f64>,
    /// Moving samples for the error budget (`ATT_DEBUG_BUDGET` only, see [`print_budget`]).
    budget: Vec<BudgetSample>,
}

/// One moving sample of a truth-model run, for the error budget by segment.
#[derive(Debug, Clone, Copy)]
struct BudgetSample {
    /// The heading error, and its share with the true down (the field's), degrees.
    err_deg: f64,
    field_err_deg: f64,
    /// The served roll and pitch less the truth's, degrees.
    roll_err_deg: f64,
    pitch_err_deg: f64,
    /// The truth's acceleration along and across the body (m/s²) and its speed (m/s).
    along_mps2: f64,
    lateral_mps2: f64,
    speed_mps: f64,
}

/// The moving error budget by segment (corners by lateral acceleration, straights by acceleration along,
/// speeds) and how much of the mean square each holds; the tilt's share is the error less the field's (the
/// error with the true down). `ATT_DEBUG_BUDGET` in [`truth_model`].
fn print_budget(b: &[BudgetSample]) {
    let rms_of = |f: &dyn Fn(&BudgetSample) -> f64, sel: &[&BudgetSample]| {
        (sel.iter().map(|x| f(x).powi(2)).sum::<f64>() / sel.len().max(1) as f64).sqrt()
    };
    let total: f64 = b.iter().map(|x| x.err_deg.powi(2)).sum::<f64>().max(1e-12);
    let line = |name: String, pick: &dyn Fn(&BudgetSample) -> bool| {
        let sel: Vec<&BudgetSample> = b.iter().filter(|x| pick(x)).collect();
        println!(
            "  budget {name}: {} samples, RMS {:.3}° (tilt's {:.3}°, field's {:.3}°; roll {:.3}°, pitch {:.3}°), {:.1} % of the mean square",
            sel.len(),
            rms_of(&|x| x.err_deg, &sel),
            rms_of(&|x| x.err_deg - x.field_err_deg, &sel),
            rms_of(&|x| x.field_err_deg, &sel),
            rms_of(&|x| x.roll_err_deg, &sel),
            rms_of(&|x| x.pitch_err_deg, &sel),
            100.0 * sel.iter().map(|x| x.err_deg.powi(2)).sum::<f64>() / total
        );
    };
    line("all".into(), &|_| true);
    for (lo, hi) in [(0.3, 1.0), (1.0, 2.0), (2.0, f64::INFINITY)] {
        line(format!("corners, lateral {lo}-{hi} m/s²"), &|x| {
            (lo..hi).contains(&x.lateral_mps2.abs())
        });
    }
    for (lo, hi) in [(0.0, 0.3), (0.3, f64::INFINITY)] {
        line(
            format!("straights (lateral < 0.3 m/s²), along {lo}-{hi} m/s²"),
            &|x| x.lateral_mps2.abs() < 0.3 && (lo..hi).contains(&x.along_mps2.abs()),
        );
    }
    for (lo, hi) in [(0.0, 8.0), (8.0, 16.0), (16.0, f64::INFINITY)] {
        line(format!("speed {lo}-{hi} m/s"), &|x| {
            (lo..hi).contains(&x.speed_mps)
        });
    }
    let mut worst: Vec<&BudgetSample> = b.iter().collect();
    worst.sort_by(|x, y| y.err_deg.abs().total_cmp(&x.err_deg.abs()));
    let top = &worst[..worst.len() / 20];
    let mean = |f: &dyn Fn(&BudgetSample) -> f64| {
        top.iter().map(|x| f(x)).sum::<f64>() / top.len().max(1) as f64
    };
    println!(
        "  budget worst 5 %: mean |lateral| {:.2} m/s², |along| {:.2} m/s², speed {:.1} m/s; tilt's {:.3}°, field's {:.3}° RMS",
        mean(&|x| x.lateral_mps2.abs()),
        mean(&|x| x.along_mps2.abs()),
        mean(&|x| x.speed_mps),
        rms_of(&|x| x.err_deg - x.field_err_deg, top),
        rms_of(&|x| x.field_err_deg, top)
    );
}

/// Count, RMS error, RMS 1σ and share within 2σ of (time, error, 1σ) samples (°, °, fraction).
fn undecided_stats(u: &[(f64, f64, f64)]) -> (usize, f64, f64, f64) {
    let e: Vec<f64> = u.iter().map(|u| u.1).collect();
    let sg: Vec<f64> = u.iter().map(|u| u.2).collect();
    let within = u.iter().filter(|u| u.1.abs() <= 2.0 * u.2).count();
    (
        e.len(),
        rms(&e),
        rms(&sg),
        within as f64 / e.len().max(1) as f64,
    )
}

impl TruthScore {
    fn within_2sigma(&self) -> f64 {
        let n = self
            .moving
            .iter()
            .zip(&self.moving_sigma)
            .filter(|(e, s)| e.abs() <= 2.0 * **s)
            .count();
        n as f64 / self.moving.len().max(1) as f64
    }

    /// The undecided samples' count, RMS error, RMS 1σ and share within 2σ (°, °, fraction).
    fn undecided_line(&self) -> (usize, f64, f64, f64) {
        undecided_stats(&self.undecided)
    }

    /// [`Self::undecided_line`] for every undecided sample, whichever model served it.
    fn undecided_any_line(&self) -> (usize, f64, f64, f64) {
        undecided_stats(&self.undecided_any)
    }

    /// How conservative the 1σ is at rest: the RMS of the 1σ over the RMS error.
    fn still_sigma_ratio(&self) -> f64 {
        rms(&self.still_sigma) / rms(&self.still).max(1e-9)
    }

    fn line(&self) -> String {
        format!(
            "moving RMS {:.3}° p95 {:.2}° max {:.2}°, within 2σ {:.1} %; still from 0.5 s {:.3}° (true calibration plain {:.3}°, ×{:.2}), σ/err at rest {:.2}; plain moving {:.3}°; largest step {:.2}°; seaway model {:.1} % of moving",
            rms(&self.moving),
            p95(&self.moving),
            self.moving.iter().fold(0f64, |a, b| a.max(b.abs())),
            100.0 * self.within_2sigma(),
            rms(&self.still),
            rms(&self.plain_still),
            rms(&self.still) / rms(&self.plain_still).max(1e-9),
            self.still_sigma_ratio(),
            rms(&self.plain_moving),
            self.max_step,
            100.0 * self.seaway as f64 / self.moving.len().max(1) as f64,
        )
    }
}

/// One run of the estimator over the truth model's `kind` drawn from `seed`, with the module's true
/// calibration (so what is left is the estimator's own error and the sensors' noise).
fn truth_run(kind: TruthKind, seed: u64, gnss: Option<TruthGnss>) -> TruthScore {
    truth_run_with(kind, seed, gnss, TruthArms::NONE)
}

/// [`truth_run`] with the module and the antenna at `arms` (drives only; the seaway has its own).
fn truth_run_with(
    kind: TruthKind,
    seed: u64,
    gnss: Option<TruthGnss>,
    arms: TruthArms,
) -> TruthScore {
    truth_run_from(kind, seed, gnss, arms, 0.0)
}

/// [`truth_run_with`] with the estimator started at `start_s` (a daemon restarted mid-drive): the samples and
/// fixes before it are not given, and the score starts 5 s after it.
fn truth_run_from(
    kind: TruthKind,
    seed: u64,
    gnss: Option<TruthGnss>,
    arms: TruthArms,
    start_s: f64,
) -> TruthScore {
    truth_run_vibrating(kind, seed, gnss, arms, start_s, None)
}

/// [`truth_run_from`] with the drive's road vibration at `vibration_mps2` (m/s² RMS per axis at 25 m/s) when
/// given.
fn truth_run_vibrating(
    kind: TruthKind,
    seed: u64,
    gnss: Option<TruthGnss>,
    arms: TruthArms,
    start_s: f64,
    vibration_mps2: Option<f64>,
) -> TruthScore {
    use crate::truth::drive::{
        gnss_fixes, Drive, DriveParams, GnssSettings, Trajectory, VehicleStream,
    };
    use crate::truth::seaway::{Seaway, SeawayParams};
    use crate::truth::{MotionSettings, TruthModule};
    let module = TruthModule::random(seed);
    let env = module.environment;
    let motion = MotionSettings::default();
    let corrector = crate::evaluate::oracle_corrector_at(&module, motion.temperature_c).unwrap();
    // `ATT_TRUTH_IDLE`: the engine's vibration at a stop, m/s² RMS per axis (the truth model's 0.02 unless
    // given).
    let idle = |p: DriveParams| DriveParams {
        idle_vibration_mps2: std::env::var("ATT_TRUTH_IDLE")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(p.idle_vibration_mps2),
        // `ATT_TRUTH_COMPLIANCE`: the body's pitch and roll per acceleration, °/(m/s²) (the drive's unless given).
        compliance_deg_per_mps2: std::env::var("ATT_TRUTH_COMPLIANCE")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(p.compliance_deg_per_mps2),
        // `ATT_TRUTH_CROSS`, `ATT_TRUTH_SLOPE`: the road's largest cross slope (camber) and slope, degrees (the
        // drive's unless given; 0 takes that part of the road's tilt away, to see what it costs).
        max_cross_slope_deg: std::env::var("ATT_TRUTH_CROSS")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(p.max_cross_slope_deg),
        max_slope_deg: std::env::var("ATT_TRUTH_SLOPE")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(p.max_slope_deg),
        module_m: arms.module_m,
        antenna_m: arms.antenna_m,
        vibration_mps2: vibration_mps2.unwrap_or(p.vibration_mps2),
        ..p
    };
    let oracle_k = match kind {
        TruthKind::Road | TruthKind::Yard | TruthKind::Cycle
            if std::env::var("ATT_ORACLE_K").is_ok() =>
        {
            let p = match kind {
                TruthKind::Yard => DriveParams::yard(),
                TruthKind::Cycle => DriveParams::tight_cycle(),
                _ => DriveParams::default(),
            };
            Some(idle(p).compliance_deg_per_mps2.to_radians())
        }
        _ => None,
    };
    // `ATT_TRUTH_SEAWAY_AT_MODULE=1`: the seaway's module at the antenna (a mast-head unit with the receiver
    // inside), declared there (`Some(0)`) unless `ATT_TRUTH_DECLARE=0`.
    let seaway_params = SeawayParams {
        lever_arm_m: if std::env::var("ATT_TRUTH_SEAWAY_AT_MODULE").is_ok_and(|v| v == "1") {
            [0.0; 3]
        } else {
            SeawayParams::default().lever_arm_m
        },
        ..SeawayParams::default()
    };
    let trajectory = match kind {
        TruthKind::Road => Trajectory::Drive(Drive::new(idle(DriveParams::default()), seed, 0.0)),
        TruthKind::Yard => Trajectory::Drive(Drive::new(idle(DriveParams::yard()), seed, 0.0)),
        TruthKind::Cycle => {
            Trajectory::Drive(Drive::new(idle(DriveParams::tight_cycle()), seed, 0.0))
        }
        TruthKind::Seaway => Trajectory::Seaway(Seaway::new(seaway_params, seed, 0.0)),
    };
    let fixes = gnss.map_or_else(Vec::new, |g| {
        gnss_fixes(
            &trajectory,
            &GnssSettings {
                rate_hz: g.rate_hz,
                offset_s: g.offset_s,
                noise_mps: g.noise_mps,
            },
            env.declination_deg,
            seed,
        )
    });
    let latency = gnss.map_or(0.0, |g| g.latency_s);
    // The seaway's receiver reports the centre of rotation's velocity; the module is at `lever_arm_m` from
    // it (body axes, which are the samples' here: the truth module has no mount rotation). On land the
    // antenna is where the arms put it, when declared.
    let antenna_m = match kind {
        TruthKind::Seaway if arms.declared => Some(-Vector3::from(seaway_params.lever_arm_m)),
        // An arm of zero declared was not told from "not declared" (estimated) when these figures were
        // measured, and the service's default is "not declared": both are estimated here.
        TruthKind::Road | TruthKind::Yard | TruthKind::Cycle
            if arms.declared && arms.antenna_m != [0.0; 3] =>
        {
            Some(Vector3::from(arms.antenna_m))
        }
        _ => None,
    };
    let settings = AttitudeSettings {
        dip_deg: Some(env.dip_deg),
        // `ATT_TRUTH_NO_FIELD`: without the calibration's field (the 1σ then ignores a disturbed field).
        field_ut: std::env::var("ATT_TRUTH_NO_FIELD")
            .is_err()
            .then_some(env.field_ut),
        declination_deg: Some(env.declination_deg),
        antenna_m,
        // `ATT_TRUTH_VEHICLE`: `boat` (declared: the seaway model always) or `land` (the road model always);
        // `Auto` unless given.
        vehicle: match std::env::var("ATT_TRUTH_VEHICLE").as_deref() {
            Ok("boat") => VehicleModel::Boat,
            Ok("land") => VehicleModel::Land,
            _ => VehicleModel::Auto,
        },
        ..AttitudeSettings::road_vehicle(env.gravity_mps2)
    };
    let mut est = AttitudeEstimator::new(settings).unwrap();
    let mut score = TruthScore::default();
    let mut next_fix = 0;
    // `ATT_DEBUG_MARINE`: the marine model's antenna acceleration and lever-arm term against the truth's.
    let mut probe = std::env::var("ATT_DEBUG_MARINE")
        .is_ok()
        .then_some((0.0, 0.0, 0.0, 0.0));
    let mut still_since: Option<f64> = None;
    let mut stop_seen = false;
    let mut truth_hist = std::collections::VecDeque::new();
    let mut last_block = None;
    let mut prev: Option<(f64, f64)> = None;
    let mut antenna_at = vec![30.0, 60.0, 120.0];
    let mut t_end = 0.0;
    for vs in VehicleStream::new(module.clone(), trajectory, motion, seed) {
        let t = vs.sample.raw.t_s;
        if t < start_s {
            while next_fix < fixes.len() && fixes[next_fix].t_s + latency <= t {
                next_fix += 1;
            }
            continue;
        }
        t_end = t;
        if antenna_at.first().is_some_and(|&ta| t >= ta) {
            antenna_at.remove(0);
            let (r, sr) = est.antenna_m();
            score.antenna.push((t, r, sr));
        }
        while next_fix < fixes.len() && fixes[next_fix].t_s + latency <= t {
            est.push_fix(fixes[next_fix]);
            next_fix += 1;
        }
        let a = corrector.accel(&vs.sample.raw.accel);
        let m = corrector.mag(&vs.sample.raw.mag.field_reading());
        // `ATT_ORACLE_K`: the road filter's compliance held at the truth's (the drive's pitch and roll per
        // m/s², `−k·I` in the tangent basis: where the filter's `K` ends on a road without slope or camber),
        // with no uncertainty: what the learnt `K`'s error costs.
        if let Some(k) = oracle_k {
            est.k = Matrix2::identity() * -k;
            for i in 0..N {
                for c in I_K..I_K + 4 {
                    est.p[(i, c)] = 0.0;
                    est.p[(c, i)] = 0.0;
                }
            }
        }
        // `ATT_ORACLE_ANTENNA`, `ATT_ORACLE_LEVER`: the marine model given the truth's antenna acceleration
        // or lever-arm acceleration (what each part of its error costs).
        est.marine.model.oracle = (
            std::env::var("ATT_ORACLE_ANTENNA")
                .is_ok()
                .then_some(vs.state.accel_ned_mps2),
            std::env::var("ATT_ORACLE_LEVER")
                .is_ok()
                .then_some(vs.state.module_accel_ned_mps2 - vs.state.accel_ned_mps2),
        );
        let out = est
            .push_sample(AttitudeSample {
                t_s: t,
                accel_mps2: a,
                field: m,
            })
            .unwrap();
        let truth = vs.sample.heading_deg;
        let err = heading_difference_deg(out.heading_deg, truth);
        // `ATT_DEBUG_BLOCKS`: each still block the filter takes, with the truth's acceleration at its time.
        if std::env::var("ATT_DEBUG_BLOCKS").is_ok() {
            truth_hist.push_back((
                t,
                vs.state.accel_ned_mps2.norm(),
                vs.state.velocity_ned_mps.norm(),
            ));
            while truth_hist.len() > 200 {
                truth_hist.pop_front();
            }
            if est.still_block_t != last_block {
                last_block = est.still_block_t;
                if let Some(tb) = last_block {
                    if let Some(h) = truth_hist.iter().find(|h| h.0 >= tb - 1e-9) {
                        println!(
                            "block at {tb:.2} s: truth accel {:.3} m/s² speed {:.3} m/s",
                            h.1, h.2
                        );
                    }
                }
            }
        }
        // `ATT_DEBUG_STOPS`: each start and end of a stop the output sees, with the truth's motion then.
        if std::env::var("ATT_DEBUG_STOPS").is_ok() && est.stop_since.is_some() != stop_seen {
            stop_seen = est.stop_since.is_some();
            println!(
                "stop {} at {t:.2} s: truth moving {} speed {:.2} m/s accel {:.2} m/s² err {err:.2}°",
                if stop_seen { "seen" } else { "lost" },
                vs.state.moving,
                vs.state.velocity_ned_mps.norm(),
                vs.state.accel_ned_mps2.norm()
            );
        }
        if out.quality == AttitudeQuality::SeawayGnss && probe.is_some() {
            let (a_ant, lever) = est.marine.model.probe;
            let st = &vs.state;
            let r = st.body_from_ned;
            let e_ant = a_ant - st.accel_ned_mps2;
            let e_lever = lever - r * (st.module_accel_ned_mps2 - st.accel_ned_mps2);
            if let Some(p) = probe.as_mut() {
                p.0 += e_ant.x * e_ant.x + e_ant.y * e_ant.y;
                p.1 += e_lever.x * e_lever.x + e_lever.y * e_lever.y;
                p.2 += (r * (st.module_accel_ned_mps2 - st.accel_ned_mps2))
                    .xy()
                    .norm_squared();
                p.3 += 1.0;
            }
        }
        if let Some((h, tr)) = prev.filter(|_| t >= start_s + 5.0) {
            let step = (heading_difference_deg(out.heading_deg, h)
                - heading_difference_deg(truth, tr))
            .abs();
            if step > 2.0 && std::env::var("ATT_DEBUG_STEP").is_ok() {
                println!("step {step:.2}° at {t:.2} s: err {err:.2}° {out:?}");
            }
            score.max_step = score.max_step.max(step);
        }
        prev = Some((out.heading_deg, truth));
        let plain = crate::heading::attitude(&a, &m).unwrap();
        let plain_err = heading_difference_deg(plain.heading_deg, truth);
        if vs.state.moving {
            still_since = None;
        } else if still_since.is_none() {
            still_since = Some(t);
        }
        if t < start_s + 5.0 {
            continue;
        }
        match still_since {
            None => {
                // Per moving sample: the error, the 1σ, the body's longitudinal and lateral acceleration, the
                // speed, the error with the true down (the field's share) and the quality.
                if std::env::var("ATT_DEBUG_MOVING").is_ok() {
                    let acc = vs.state.body_from_ned * vs.state.accel_ned_mps2;
                    let true_down = vs.sample.body_from_ned * Vector3::z();
                    let h = solve(&true_down, &a, &m, 0.0).unwrap();
                    let e_true = heading_difference_deg(h.heading_rad.to_degrees(), truth);
                    println!(
                        "moving {t:.2} {err:.3} {:.3} {:.3} {:.3} {:.2} {e_true:.3} {} {plain_err:.3}",
                        out.heading_sigma_deg,
                        acc.x,
                        acc.y,
                        vs.state.velocity_ned_mps.norm(),
                        out.quality.as_str()
                    );
                }
                let sea = matches!(
                    out.quality,
                    AttitudeQuality::Seaway | AttitudeQuality::SeawayGnss
                );
                score.seaway += usize::from(sea);
                score.mixed += usize::from(est.hull_w > 0.0);
                if est.kind_undecided() {
                    score.undecided_any.push((t, err, out.heading_sigma_deg));
                    if !sea {
                        score.undecided.push((t, err, out.heading_sigma_deg));
                    }
                }
                // Per undecided moving sample: the error, the 1σ, the plain's error, and what the estimator has
                // that could say a hull (the swell's statistics, the road model's matched NIS, the served down's
                // dip against the calibration's: a tilt error along the field's meridian shows there).
                if std::env::var("ATT_DEBUG_UNDECIDED").is_ok() && est.kind_undecided() {
                    println!(
                        "undecided {t:.2} err {err:.2} σ {:.2} plain {plain_err:.2} {} swinging {} misfit {:.2} parts {:?} age {:.1} elevation RMS {:.2}° rate {:.2}°/s; across the field's plane, the down's rate {:.2}°/s the field's {:.2}°/s; swing {:.2}°; matched misfit {:.2}; served dip − the calibration's {:.2}°",
                        out.heading_sigma_deg,
                        out.quality.as_str(),
                        est.swell.swinging(),
                        est.misfit_mean,
                        est.swell.swing_parts(),
                        est.swell.age_s(),
                        est.swell.em2.sqrt().to_degrees(),
                        est.swell.em_rate2.sqrt().to_degrees(),
                        est.swell.ee_rate2.sqrt().to_degrees(),
                        est.swell.me_rate2.sqrt().to_degrees(),
                        est.swell.swing2.sqrt().to_degrees(),
                        est.misfit_matched_mean,
                        est.out_served
                            .zip(est.s.dip_deg)
                            .map_or(f64::NAN, |(d, dip)| {
                                d.dot(&m.normalize()).clamp(-1.0, 1.0).asin().to_degrees() - dip
                            })
                    );
                }
                let q = score.by_quality.entry(out.quality.as_str()).or_default();
                q.0.push(err);
                q.1.push(out.heading_sigma_deg);
                score.moving.push(err);
                score.moving_roll.push(out.roll_deg - vs.sample.roll_deg);
                if std::env::var("ATT_DEBUG_BUDGET").is_ok() {
                    let acc = vs.state.body_from_ned * vs.state.accel_ned_mps2;
                    let true_down = vs.sample.body_from_ned * Vector3::z();
                    let field_err_deg = solve(&true_down, &a, &m, 0.0).map_or(f64::NAN, |h| {
                        heading_difference_deg(h.heading_rad.to_degrees(), truth)
                    });
                    score.budget.push(BudgetSample {
                        err_deg: err,
                        field_err_deg,
                        roll_err_deg: out.roll_deg - vs.sample.roll_deg,
                        pitch_err_deg: out.pitch_deg - vs.sample.pitch_deg,
                        along_mps2: acc.x,
                        lateral_mps2: acc.y,
                        speed_mps: vs.state.velocity_ned_mps.norm(),
                    });
                }
                score.moving_sigma.push(out.heading_sigma_deg);
                score.plain_moving.push(plain_err);
            }
            Some(t0) if t - t0 >= 0.5 => {
                if out.heading_sigma_deg > 1.0 && std::env::var("ATT_DEBUG_STILL").is_ok() {
                    let st = est.recent.stats().unwrap();
                    println!(
                        "still {:.2} s after the stop at {t:.2}: err {err:.2}° σ {:.2}° {:?}; window |f|-g {:.4} sd {:.4} tilt {:.3}°/s field {:.3}°/s",
                        t - t0,
                        out.heading_sigma_deg,
                        out.quality,
                        st.f.norm() - est.s.gravity_mps2,
                        st.sd,
                        st.tilt_rate.to_degrees(),
                        st.field_rate.to_degrees()
                    );
                }
                // Per still sample: time since the stop, the error, the error with the true down (the field's
                // share), the 1σ, whether the output's window sees the stop and the filter has taken it.
                if std::env::var("ATT_DEBUG_REST").is_ok() {
                    let true_down = vs.sample.body_from_ned * Vector3::z();
                    let h = solve(&true_down, &a, &m, 0.0).unwrap();
                    let e_true = heading_difference_deg(h.heading_rad.to_degrees(), truth);
                    println!(
                        "rest {:.2} {err:.3} {e_true:.3} {:.3} {} {}",
                        t - t0,
                        out.heading_sigma_deg,
                        est.stop_at_output(t).0.is_some(),
                        est.still_block_t.is_some_and(|tb| tb >= t0)
                    );
                }
                score.still.push(err);
                score.still_sigma.push(out.heading_sigma_deg);
                score.plain_still.push(plain_err);
            }
            Some(_) => {}
        }
    }
    let (r, sr) = est.antenna_m();
    score.antenna.push((t_end, r, sr));
    if std::env::var("ATT_DEBUG_COUNTS").is_ok() {
        println!("fix counts seed {seed}: {:?}", est.fix_counts());
    }
    score.compliance = est.compliance();
    let psi = est.heading_offset_deg();
    score.tau_psi = (est.time_offset_s(), (psi.0 - env.declination_deg, psi.1));
    if let Some(p) = probe {
        println!(
            "marine seed {seed}: ψ₀ {:?} declination {:.2}°, τ {:?}, ω {:.3}; antenna acceleration error {:.3} m/s² RMS (horizontal), lever term error {:.3} m/s² RMS (body xy; the term itself {:.3})",
            est.heading_offset_deg(),
            env.declination_deg,
            est.time_offset_s(),
            est.marine.model().wave().omega_rad_s(),
            (p.0 / p.3).sqrt(),
            (p.1 / p.3).sqrt(),
            (p.2 / p.3).sqrt()
        );
    }
    score
}

/// The truth model's drives through the estimator, per seed and pooled. Not an assertion: run with
/// `ATT_TRUTH=yard ATT_TRUTH_SEEDS=1-10 ATT_TRUTH_GNSS=5 cargo test --release -p compassd-model --lib
/// attitude::tests::truth_model -- --ignored --nocapture` (`ATT_TRUTH` road, yard, cycle (issue 28's tight
/// cycle), seaway, or yard_offset, cycle_offset, road_offset (with the car's lever arms); `ATT_TRUTH_GNSS`
/// none, or `rate[,latency_s[,offset_s[,noise_mps]]]`; `ATT_TRUTH_ARMS`, `ATT_TRUTH_DECLARE`: see
/// [`TruthArms::from_env`]; `ATT_TRUTH_START_S`: the estimator started that far into the drive;
/// `ATT_TRUTH_CROSS`, `ATT_TRUTH_SLOPE`: the road's camber and slope; `ATT_ORACLE_K`: the compliance held at
/// the truth's; `ATT_DEBUG_BUDGET`: the moving error by segment and each seed's compliance).
#[test]
#[ignore]
fn truth_model() {
    // `yard_offset`, `cycle_offset`: the yard or the cycle with the car's lever arms (`TruthArms::car`).
    let (kind, arms) = match std::env::var("ATT_TRUTH").as_deref() {
        Ok("yard") => (TruthKind::Yard, TruthArms::NONE),
        Ok("yard_offset") => (TruthKind::Yard, TruthArms::car(true)),
        Ok("cycle") => (TruthKind::Cycle, TruthArms::NONE),
        Ok("cycle_offset") => (TruthKind::Cycle, TruthArms::car(true)),
        Ok("road_offset") => (TruthKind::Road, TruthArms::car(true)),
        Ok("seaway") => (TruthKind::Seaway, TruthArms::NONE),
        _ => (TruthKind::Road, TruthArms::NONE),
    };
    let arms = TruthArms::from_env(arms);
    let seeds = std::env::var("ATT_TRUTH_SEEDS").unwrap_or_else(|_| "1-10".into());
    let (a, b) = seeds.split_once('-').unwrap_or((&seeds, &seeds));
    let (a, b): (u64, u64) = (a.parse().unwrap(), b.parse().unwrap());
    let gnss_spec = std::env::var("ATT_TRUTH_GNSS").unwrap_or_else(|_| "5".into());
    let gnss = (gnss_spec != "none").then(|| {
        let v: Vec<f64> = gnss_spec.split(',').map(|x| x.parse().unwrap()).collect();
        let mut g = TruthGnss::hz(v[0]);
        if let Some(x) = v.get(1) {
            g.latency_s = *x;
        }
        if let Some(x) = v.get(2) {
            g.offset_s = *x;
        }
        if let Some(x) = v.get(3) {
            g.noise_mps = *x;
        }
        g
    });
    let start_s = truth_start_s();
    let mut all = TruthScore::default();
    let mut p95s = Vec::new();
    let mut worst_within = 1.0f64;
    for seed in a..=b {
        let s = truth_run_from(kind, seed, gnss, arms, start_s);
        println!("{kind:?} seed {seed}: {}", s.line());
        let antenna: Vec<String> = s
            .antenna
            .iter()
            .map(|(t, r, sr)| {
                format!(
                    "{t:.0} s [{:.2}, {:.2}, {:.2}] ± [{:.2}, {:.2}, {:.2}]",
                    r.x, r.y, r.z, sr.x, sr.y, sr.z
                )
            })
            .collect();
        let (n, e, sg, w) = s.undecided_line();
        if n > 0 {
            println!(
                "  undecided, road model: {n} moving samples ({:.1}-{:.1} s), RMS {e:.2}°, RMS 1σ {sg:.2}°, within 2σ {:.1} %",
                s.undecided.first().map_or(0.0, |u| u.0),
                s.undecided.last().map_or(0.0, |u| u.0),
                100.0 * w
            );
        }
        let ((tau, stau), (psi, spsi)) = s.tau_psi;
        println!(
            "  antenna (m): {}; τ {tau:.3} ± {stau:.3} s, ψ₀ − declination {psi:.2} ± {spsi:.2}°",
            antenna.join("; ")
        );
        if std::env::var("ATT_DEBUG_BUDGET").is_ok() {
            let k = s.compliance;
            println!(
                "  compliance K (rad/(m/s²)): [[{:.4}, {:.4}], [{:.4}, {:.4}]]",
                k[(0, 0)],
                k[(0, 1)],
                k[(1, 0)],
                k[(1, 1)]
            );
        }
        p95s.push(p95(&s.moving));
        all.budget.extend(s.budget.iter().copied());
        worst_within = worst_within.min(s.within_2sigma());
        all.max_step = all.max_step.max(s.max_step);
        all.undecided.extend(s.undecided);
        all.undecided_any.extend(s.undecided_any);
        all.seaway += s.seaway;
        all.mixed += s.mixed;
        all.moving.extend(s.moving);
        all.moving_sigma.extend(s.moving_sigma);
        all.still.extend(s.still);
        all.still_sigma.extend(s.still_sigma);
        all.plain_still.extend(s.plain_still);
        all.plain_moving.extend(s.plain_moving);
        for (k, (e, sg)) in s.by_quality {
            let q = all.by_quality.entry(k).or_default();
            q.0.extend(e);
            q.1.extend(sg);
        }
    }
    for (k, (e, sg)) in &all.by_quality {
        let within = e
            .iter()
            .zip(sg)
            .filter(|(e, s)| e.abs() <= 2.0 * **s)
            .count();
        println!(
            "  {k}: {} moving samples, RMS {:.2}°, RMS 1σ {:.2}°, within 2σ {:.1} %",
            e.len(),
            rms(e),
            rms(sg),
            100.0 * within as f64 / e.len().max(1) as f64
        );
    }
    if std::env::var("ATT_DEBUG_BUDGET").is_ok() {
        print_budget(&all.budget);
    }
    let (n, e, sg, w) = all.undecided_line();
    println!(
        "  undecided, road model (pooled): {n} moving samples, RMS {e:.2}°, RMS 1σ {sg:.2}°, within 2σ {:.1} %",
        100.0 * w
    );
    // Only the former service without GNSS mixes (`ATT_TOGGLES` 1073741824).
    if all.mixed > 0 {
        println!(
            "  undecided, the plain tilt compensation mixed in: {} moving samples ({:.2} % of moving)",
            all.mixed,
            100.0 * all.mixed as f64 / all.moving.len().max(1) as f64
        );
    }
    let (n, e, sg, w) = all.undecided_any_line();
    println!(
        "  undecided, any model (pooled): {n} moving samples, RMS {e:.2}°, RMS 1σ {sg:.2}°, within 2σ {:.1} %",
        100.0 * w
    );
    println!(
        "{kind:?} seeds {seeds}, GNSS {gnss_spec}, {arms:?}: pooled {}; mean p95 {:.2}°, worst seed within 2σ {:.1} %",
        all.line(),
        p95s.iter().sum::<f64>() / p95s.len().max(1) as f64,
        100.0 * worst_within
    );
}

#[test]
fn a_stop_is_standing_still_from_half_a_second_on_with_and_without_gnss() {
    // The truth model's yard (seed 3, a tuning seed): stops of 2-5 s between tight manoeuvres. From 0.5 s
    // after each stop the heading is the accelerometer's at rest, averaged (measured 0.175 / 0.181° with /
    // without GNSS against the true calibration's plain 0.397°), and the 1σ says so: σ/err at rest measured
    // 1.38 / 1.92 (before: 2.62 / 5.63, then 1.78 / 2.11 while the window's hidden acceleration did not fade;
    // without GNSS what is left above 1.4 is the first 0.5-0.9 s of a stop, before the window sees it, which
    // keep the manoeuvre's 1σ).
    for gnss in [Some(TruthGnss::hz(5.0)), None] {
        let s = truth_run(TruthKind::Yard, 3, gnss);
        println!(
            "yard seed 3, GNSS {:?}: {}",
            gnss.map(|g| g.rate_hz),
            s.line()
        );
        assert!(s.still.len() > 2000, "{} still samples", s.still.len());
        assert!(
            rms(&s.still) <= 1.2 * rms(&s.plain_still),
            "still {:.3}° against plain {:.3}°",
            rms(&s.still),
            rms(&s.plain_still)
        );
        let ratio = s.still_sigma_ratio();
        assert!((1.0..=2.0).contains(&ratio), "σ/err at rest {ratio:.2}");
        assert!(s.max_step < 2.0, "a jump of {:.2}°", s.max_step);
    }
}

#[test]
fn a_seaway_is_detected_and_served_by_the_marine_filter_and_a_yard_is_not_a_seaway() {
    // The truth model's boat (seed 2, a tuning seed), GNSS 5 Hz at the centre of rotation, the module 2.7 m
    // from it: the road model's velocity innovations give it away; the marine filter then serves (before:
    // the plain tilt compensation, 4.99°; measured 1.45°).
    let s = truth_run(TruthKind::Seaway, 2, Some(TruthGnss::hz(5.0)));
    println!("seaway seed 2: {}", s.line());
    assert_seaway_share(&s, 0.9);
    let marine = s.by_quality.get("seaway_gnss").map_or(0, |q| q.0.len());
    assert!(
        marine as f64 > 0.9 * s.moving.len() as f64,
        "the marine filter on {marine} of {} moving",
        s.moving.len()
    );
    assert!(
        rms(&s.moving) <= 0.5 * rms(&s.plain_moving),
        "{:.2}° against plain {:.2}°",
        rms(&s.moving),
        rms(&s.plain_moving)
    );
    assert!(s.within_2sigma() >= 0.9, "{:.3}", s.within_2sigma());
    // Stop-and-go with tight turns strains the road model too, but a hull at sea does not stop.
    let y = truth_run(TruthKind::Yard, 4, Some(TruthGnss::hz(5.0)));
    assert_eq!(y.seaway, 0);
    assert!(rms(&y.moving) <= 1.0, "yard {:.2}°", rms(&y.moving));
}

#[test]
fn a_fix_without_a_track_measures_the_speed_not_a_zero_velocity() {
    // Rolling at 0.4 m/s north (below the track's 0.5 m/s), the filter's velocity right: a slow fix of
    // 0.4 m/s without a track leaves the velocity as it is (before, it was pulled towards zero).
    let mut est = aided_car_after_90_s();
    est.v = Some(Vector2::new(0.4, 0.0));
    let s0 = Solved {
        a_ne: Vector2::zeros(),
        heading_rad: 0.0,
        down: Vector3::z(),
    };
    let now = est.filter_t.unwrap();
    let fix = GnssFix {
        t_s: now - est.tau,
        speed_mps: 0.4,
        track_deg: None,
        climb_mps: None,
    };
    est.apply_fix(&fix, now, &s0, None);
    let v = est.v.unwrap();
    assert!((v - Vector2::new(0.4, 0.0)).norm() < 1e-3, "{v}");
    // A slower fix pulls the speed, along the velocity's own direction.
    est.apply_fix(
        &GnssFix {
            t_s: now - est.tau + 1e-3,
            speed_mps: 0.2,
            ..fix
        },
        now,
        &s0,
        None,
    );
    let v2 = est.v.unwrap();
    assert!(v2.x < 0.4 - 0.05 && v2.y.abs() < 0.02, "{v2}");
}

#[test]
fn without_gnss_a_seaway_is_told_by_its_swing_and_a_road_is_not() {
    // The truth model's boat (seed 2, a tuning seed) without GNSS: the field turns with the accelerometer,
    // so the swing is the hull's roll and the plain tilt compensation serves (before: the road model carried
    // its tilt through the waves, 11.2° RMS against the plain's 5.0°; measured 5.4°).
    let s = truth_run(TruthKind::Seaway, 2, None);
    println!("seaway seed 2, no GNSS: {}", s.line());
    assert_seaway_share(&s, 0.9);
    assert!(
        rms(&s.moving) <= 1.15 * rms(&s.plain_moving),
        "{:.2}° against plain {:.2}°",
        rms(&s.moving),
        rms(&s.plain_moving)
    );
    assert!(s.max_step < 10.0, "a jump of {:.2}°", s.max_step);
    // A road's accelerations turn the accelerometer alone: never a seaway; and the 1σ holds what the
    // accelerometer cannot tell from a slope (before: 77.3 % within 2σ; measured 95 %).
    let r = truth_run(TruthKind::Road, 2, None);
    println!("road seed 2, no GNSS: {}", r.line());
    assert_eq!(r.seaway, 0);
    assert!(r.within_2sigma() >= 0.9, "{:.3}", r.within_2sigma());
}

#[test]
fn without_gnss_a_hull_is_told_within_seconds_by_its_fields_elevation_rate() {
    // The truth model's boat, seed 6 (a tuning seed), without GNSS: the module up the mast swings mostly with
    // the hull's acceleration, so the swing's correlation with the field took 60 s to say seaway (80.8 % of
    // moving served by the seaway model, 7.40° RMS against the plain's 6.03°). The field's elevation from the
    // plane normal to the mean down turns at 3-12°/s RMS, which no land vehicle's floor does: now the seaway
    // model serves from the first seconds (10 s since the rates need 8 s, so that a car whose estimator
    // starts while it turns is not a hull: 99.x % of moving before, 98.1 % after).
    let s = truth_run(TruthKind::Seaway, 6, None);
    println!("seaway seed 6, no GNSS: {}", s.line());
    assert_seaway_share(&s, 0.97);
    // 6.03° plain, 6.10° since the 10 s wait (the road model's first 5 s scored).
    assert_against_plain(&s, 1.02);
    // A yard's first seconds turn the field's elevation fastest of the land drives (2.8°/s RMS, seed 1, between
    // stops): never a seaway.
    let y = truth_run(TruthKind::Yard, 1, None);
    println!("yard seed 1, no GNSS: {}", y.line());
    assert_eq!(y.seaway, 0);
}

/// A module heading east at a 65° dip that stands 5 s, cruises 20 s on a level road (its vibration 0.15 m/s²
/// per axis), accelerates forward at `accel_mps2` (a 3 s ramp, steady for `steady_s`, a 3 s ramp down) and
/// cruises 5 s more, without GNSS: the largest heading error from the acceleration on and the compliance at the
/// end. The field stays put in body axes throughout (no rotation at all): every turn of the accelerometer
/// is acceleration.
fn steady_acceleration_without_gnss(accel_mps2: f64, steady_s: f64) -> (f64, Matrix2<f64>) {
    let g = 9.81;
    let r = body_from_ned(90.0, 0.0, 0.0);
    let m = r * field_ned(50.0, 65.0);
    let mut settings = AttitudeSettings::road_vehicle(g);
    settings.dip_deg = Some(65.0);
    let mut est = AttitudeEstimator::new(settings).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let (idle, rolling) = (
        Normal::new(0.0, 0.02).unwrap(),
        Normal::new(0.0, 0.15).unwrap(),
    );
    let ramp = 3.0;
    let (t_roll, t_go) = (5.0, 25.0);
    let t_end = t_go + 2.0 * ramp + steady_s + 5.0;
    let mut worst = 0f64;
    let mut t = 0.0;
    while t < t_end {
        let s = t - t_go;
        let a = accel_mps2
            * (s / ramp)
                .clamp(0.0, 1.0)
                .min(((2.0 * ramp + steady_s - s) / ramp).clamp(0.0, 1.0));
        // Forward is east: the specific force is the acceleration less gravity, in body axes.
        let f_ned = Vector3::new(0.0, a, -g);
        let noise = if t < t_roll { &idle } else { &rolling };
        let jitter = Vector3::from_fn(|_, _| noise.sample(&mut rng));
        let out = est
            .push_sample(AttitudeSample {
                t_s: t,
                accel_mps2: r * f_ned + jitter,
                field: m,
            })
            .unwrap();
        if s >= 0.0 {
            worst = worst.max(heading_difference_deg(out.heading_deg, 90.0).abs());
        }
        t += 0.01;
    }
    (worst, est.compliance())
}

#[test]
fn without_gnss_a_steady_acceleration_is_not_taken_for_a_slope() {
    // 1.2 m/s² for 8 s after 3 s ramps: `| |f| − g |` is 0.07 m/s² and the accelerometer turns below 3°/s, so
    // the blocks look quiet. Before, they pulled the tilt towards the accelerometer's 7° and taught the
    // compliance to tilt the served down with the specific force (measured 14.5° of heading at this dip, the
    // plain compensation's error); the accelerometer leaving the tilt while the field stays put now holds the
    // tilt until it agrees again (measured 0.49°; without the hold 14.7°, with the compliance learnt 0.72°).
    let (worst, k) = steady_acceleration_without_gnss(1.2, 8.0);
    println!(
        "steady 1.2 m/s² for 8 s without GNSS: worst heading error {worst:.2}°, compliance {k}"
    );
    assert!(worst < 1.0, "worst heading error {worst:.2}°");
    assert_eq!(
        k,
        Matrix2::zeros(),
        "the compliance is not learnt without GNSS"
    );
}

#[test]
fn without_gnss_the_truth_models_road_and_yard_stay_within_the_target() {
    // Road seed 2 and yard seed 2 (tuning seeds) without GNSS: before 4.79° and 1.82° moving RMS (the
    // compliance learnt from the quiet blocks, steady accelerations taken for slopes); measured 2.51° (98.9 %
    // within 2σ) and 1.00°.
    let r = truth_run(TruthKind::Road, 2, None);
    println!("road seed 2, no GNSS: {}", r.line());
    assert!(rms(&r.moving) <= 3.0, "road {:.2}°", rms(&r.moving));
    assert!(r.within_2sigma() >= 0.9, "{:.3}", r.within_2sigma());
    let y = truth_run(TruthKind::Yard, 2, None);
    println!("yard seed 2, no GNSS: {}", y.line());
    assert!(rms(&y.moving) <= 1.2, "yard {:.2}°", rms(&y.moving));
    assert!(y.within_2sigma() >= 0.9, "{:.3}", y.within_2sigma());
}

#[test]
fn a_hull_that_looks_still_for_a_moment_stays_in_its_seaway() {
    // At the turn of a wave a hull's accelerometer and field can hold still for a block or two; before, one
    // still block ended the seaway and kept it from being detected again for 30 s (the road model then carried
    // its tilt through the waves: on the truth model's seaways 21-30 without GNSS, 5.54° against the plain's
    // 3.26°; measured after 4.20°). Only still blocks that run for a second are a stop.
    let g = 9.81;
    let mut est = AttitudeEstimator::new(AttitudeSettings::road_vehicle(g)).unwrap();
    est.seaway = true;
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let noise = Normal::new(0.0, 0.005).unwrap();
    let m = field_ned(50.0, 65.0);
    let mut push = |est: &mut AttitudeEstimator, t: f64| {
        let jitter = Vector3::from_fn(|_, _| noise.sample(&mut rng));
        est.push_sample(AttitudeSample {
            t_s: t,
            accel_mps2: Vector3::new(0.0, 0.0, -g) + jitter,
            field: m,
        })
        .unwrap();
    };
    let mut t = 0.0;
    // 1.2 s of samples: the lagged filter has taken 0.7 s of still blocks.
    while t < 1.2 {
        push(&mut est, t);
        t += 0.01;
    }
    assert!(est.still_block_t.is_some(), "no still block taken");
    assert!(est.seaway(), "0.7 s of still blocks ended the seaway");
    // A second of them is a stop.
    while t < 2.0 {
        push(&mut est, t);
        t += 0.01;
    }
    assert!(!est.seaway(), "a stop of a second did not end the seaway");
}

#[test]
fn the_lever_arms_velocity_is_the_rigid_bodys() {
    // The truth model's yard and road with the car's arms: at the body's true down, heading rate and tilt
    // rate, `lever_velocity` is the antenna's velocity less the module's (the same drive with the antenna at
    // the module), to the rates' finite differences.
    use crate::truth::drive::{Drive, DriveParams};
    for (params, seed) in [(DriveParams::yard(), 3), (DriveParams::default(), 2)] {
        let arms = params.with_car_lever_arms();
        let (car, at_module) = (
            Drive::new(arms, seed, 0.0),
            Drive::new(
                DriveParams {
                    antenna_m: [0.0; 3],
                    ..arms
                },
                seed,
                0.0,
            ),
        );
        let r = Vector3::from(arms.antenna_m);
        let m_ned = field_ned(50.0, 60.0);
        let (mut worst, mut largest) = (0.0_f64, 0.0_f64);
        let h = 1e-3;
        let mut t = 5.0;
        while t < car.duration_s() - 5.0 {
            let at = |t: f64| car.state_at(t).body_from_ned;
            let (b0, b1, b2) = (at(t - h), at(t), at(t + h));
            let down = |b: &nalgebra::Matrix3<f64>| b * Vector3::z();
            let d = down(&b1);
            let d_dot = (down(&b2) - down(&b0)) / (2.0 * h);
            let e = basis(&d);
            let heading = |b: &nalgebra::Matrix3<f64>| crate::frame::euler_deg(b).0.to_radians();
            let inp = LeverInput {
                heading_rate: angle_diff(heading(&b2), heading(&b0)) / (2.0 * h),
                lp_rate: Vector2::zeros(),
                road_rate: Vector2::new(d_dot.dot(&e.0), d_dot.dot(&e.1)),
                m: b1 * m_ned,
            };
            let got =
                lever_velocity(&d, &Matrix2::zeros(), &Vector2::zeros(), 0.0, &r, &inp).unwrap();
            let want = car.state_at(t).velocity_ned_mps - at_module.state_at(t).velocity_ned_mps;
            worst = worst.max((got - want).norm());
            largest = largest.max(want.norm());
            t += 0.37;
        }
        println!("lever: worst {worst:.4} m/s of up to {largest:.3} m/s");
        assert!(largest > 0.3, "{largest}");
        assert!(worst < 0.01 * largest.max(1.0), "{worst} m/s off");
    }
}

#[test]
fn a_roof_antenna_behind_the_module_is_declared_and_its_lever_arm_measured() {
    // The truth model's yard (seed 4, a tuning seed) with the car's arms: the module 1.5 m ahead of the rear
    // axle, the antenna 1.2 m behind it and 1 m above. The fixes are the antenna's velocity, up to 1.3 m/s
    // from the module's in a tight turn. Declared (`antenna_m`), the fix is predicted as the module's
    // velocity plus ω × r: measured 0.47° RMS moving (p95 0.98°). Not declared, the offset is estimated
    // online (prior 0 ± 2 m per axis): 0.50° (p95 1.07°, 99.4 % within 2σ), the offset at the end
    // [-1.17, 0.01, -0.71] ± [0.03, 0.02, 0.30] m; without the estimate (the estimator before it) 1.80°
    // (p95 3.84°, 80 % within 2σ).
    let declared = truth_run_with(
        TruthKind::Yard,
        4,
        Some(TruthGnss::hz(5.0)),
        TruthArms::car(true),
    );
    println!("declared: {}", declared.line());
    assert!(
        rms(&declared.moving) <= 0.6,
        "{:.3}°",
        rms(&declared.moving)
    );
    assert!(
        p95(&declared.moving) <= 1.3,
        "p95 {:.2}°",
        p95(&declared.moving)
    );
    assert!(declared.within_2sigma() >= 0.95);
    let undeclared = truth_run_with(
        TruthKind::Yard,
        4,
        Some(TruthGnss::hz(5.0)),
        TruthArms::car(false),
    );
    println!("not declared: {}", undeclared.line());
    assert!(
        rms(&undeclared.moving) <= 0.6,
        "{:.3}°",
        rms(&undeclared.moving)
    );
    assert!(undeclared.within_2sigma() >= 0.95);
    // The offset recovered: x and y (turns observe them) within 0.15 m, z (only the body's roll and pitch
    // rates observe it) within 3σ; every axis's 1σ shrunk from the prior's 2 m.
    let &(_, r, sr) = undeclared.antenna.last().unwrap();
    let truth = Vector3::from(TruthArms::car(false).antenna_m);
    println!("offset {r} ± {sr} m, truth {truth}");
    assert!((r.xy() - truth.xy()).norm() <= 0.15, "{r}");
    assert!((r.z - truth.z).abs() <= 3.0 * sr.z, "{r} ± {sr}");
    assert!(sr.x < 0.1 && sr.y < 0.1 && sr.z < 1.0, "{sr}");
}

#[test]
fn an_antenna_offset_that_a_straight_drive_cannot_tell_stays_at_its_prior() {
    // A level straight drive (speed 8-14 m/s, no turn, no roll or pitch): ω = 0, so no fix says where the
    // antenna is. The offset must stay near 0 within its 1σ, not be fitted to the noise. The heading rate the
    // lever is made of is a central difference of noisy headings (±0.2 s, about 2°/s of noise here), which the
    // filter takes for turns: measured, x and y shrink to 0.37-0.39 m 1σ over 120 s (the estimate 0.11-0.16 m,
    // within 0.5σ), z (only roll and pitch rates observe it) stays at 1.84 m.
    let rate = 100.0;
    let heading = 40f64.to_radians();
    let m_ned = field_ned(50.0, DIP_DEG);
    let (sh, ch) = heading.sin_cos();
    // body_from_ned for a level body at `heading`.
    let rot = nalgebra::Matrix3::new(ch, sh, 0.0, -sh, ch, 0.0, 0.0, 0.0, 1.0);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let noise = Normal::new(0.0, 0.05).unwrap();
    let vnoise = Normal::new(0.0, 0.05).unwrap();
    let mut est = AttitudeEstimator::new(settings()).unwrap();
    assert!(est.r_estimated);
    let (mut t, mut next_fix, mut errs) = (0.0_f64, 0.5, Vec::new());
    while t < 120.0 {
        let speed = 11.0 + 3.0 * (0.2 * t).sin();
        let accel = 0.6 * (0.2 * t).cos();
        if t >= next_fix {
            est.push_fix(GnssFix {
                t_s: t,
                speed_mps: speed + vnoise.sample(&mut rng),
                track_deg: Some(heading.to_degrees() + vnoise.sample(&mut rng)),
                climb_mps: Some(vnoise.sample(&mut rng)),
            });
            next_fix += 0.2;
        }
        let f = Vector3::new(accel, 0.0, -G).map(|x| x + noise.sample(&mut rng));
        let out = est
            .push_sample(AttitudeSample {
                t_s: t,
                accel_mps2: f,
                field: rot * m_ned,
            })
            .unwrap();
        if t > 20.0 {
            errs.push(heading_difference_deg(
                out.heading_deg,
                heading.to_degrees(),
            ));
        }
        t += 1.0 / rate;
    }
    let (r, sr) = est.antenna_m();
    println!("offset {r} ± {sr} m, heading RMS {:.3}°", rms(&errs));
    for i in 0..3 {
        assert!(r[i].abs() <= 1.5 * sr[i], "axis {i}: {r} ± {sr}");
    }
    assert!(sr.x > 0.2 && sr.y > 0.2 && sr.z > 1.5, "{sr}");
    assert!(rms(&errs) < 0.5, "{:.3}°", rms(&errs));
}

/// The truth model's seaway (seed `seed`) for `seconds`: the corrected samples and its GNSS fixes at 5 Hz, with
/// the settings of a declared boat (the module 2.7 m from the antenna).
fn seaway_inputs(seed: u64, seconds: f64) -> (Vec<AttitudeSample>, Vec<GnssFix>, AttitudeSettings) {
    use crate::truth::drive::{gnss_fixes, GnssSettings, Trajectory, VehicleStream};
    use crate::truth::seaway::{Seaway, SeawayParams};
    use crate::truth::{MotionSettings, TruthModule};
    let module = TruthModule::random(seed);
    let env = module.environment;
    let motion = MotionSettings::default();
    let corrector = crate::evaluate::oracle_corrector_at(&module, motion.temperature_c).unwrap();
    let trajectory = Trajectory::Seaway(Seaway::new(SeawayParams::default(), seed, 0.0));
    let g = TruthGnss::hz(5.0);
    let fixes = gnss_fixes(
        &trajectory,
        &GnssSettings {
            rate_hz: g.rate_hz,
            offset_s: g.offset_s,
            noise_mps: g.noise_mps,
        },
        env.declination_deg,
        seed,
    );
    let samples: Vec<AttitudeSample> = VehicleStream::new(module.clone(), trajectory, motion, seed)
        .take_while(|vs| vs.sample.raw.t_s < seconds)
        .map(|vs| AttitudeSample {
            t_s: vs.sample.raw.t_s,
            accel_mps2: corrector.accel(&vs.sample.raw.accel),
            field: corrector.mag(&vs.sample.raw.mag.field_reading()),
        })
        .collect();
    let fixes = fixes.into_iter().filter(|f| f.t_s < seconds).collect();
    let settings = AttitudeSettings {
        dip_deg: Some(env.dip_deg),
        declination_deg: Some(env.declination_deg),
        antenna_m: Some(-Vector3::from(SeawayParams::default().lever_arm_m)),
        vehicle: VehicleModel::Boat,
        ..AttitudeSettings::road_vehicle(env.gravity_mps2)
    };
    (samples, fixes, settings)
}

/// Runs the estimator on `samples`, each fix handed over before the first sample at or after its arrival
/// time (`arrival[i]` for `fixes[i]`, in the order of arrival); the headings.
fn run_with_arrivals(
    samples: &[AttitudeSample],
    fixes: &[GnssFix],
    arrival: &[f64],
    settings: AttitudeSettings,
) -> (Vec<f64>, AttitudeEstimator) {
    let mut order: Vec<usize> = (0..fixes.len()).collect();
    order.sort_by(|&a, &b| arrival[a].total_cmp(&arrival[b]));
    let mut est = AttitudeEstimator::new(settings).unwrap();
    let mut next = 0;
    let mut out = Vec::with_capacity(samples.len());
    for s in samples {
        while next < order.len() && arrival[order[next]] <= s.t_s {
            est.push_fix(fixes[order[next]]);
            next += 1;
        }
        out.push(est.push_sample(*s).unwrap().heading_deg);
    }
    (out, est)
}

#[test]
fn the_marine_filter_takes_a_late_fix_at_its_stamp_whatever_its_arrival() {
    // Issue 28 item 5: the service's fixes reach it late by the receiver's latency and the host's load, a
    // replay hands them over at their stamps. The same samples and fixes, the fixes at their stamps against
    // 0.2-1.0 s late in a random order of arrival: wherever every fix due (stamp + MARINE_HOLD_S) has arrived,
    // the same heading to 1e-9°; a fix later than the window is refused and counted. Seed 9: not one of the
    // tuning seeds.
    let (samples, fixes, settings) = seaway_inputs(9, 40.0);
    let on_time: Vec<f64> = fixes.iter().map(|f| f.t_s).collect();
    let (reference, est) = run_with_arrivals(&samples, &fixes, &on_time, settings);
    assert_eq!(est.fix_counts().marine_retrodicted, 0);
    let mut rng = ChaCha8Rng::seed_from_u64(28);
    let late: Vec<f64> = fixes
        .iter()
        .map(|f| f.t_s + rng.random_range(0.2..1.0))
        .collect();
    let (delayed, est) = run_with_arrivals(&samples, &fixes, &late, settings);
    let counts = est.fix_counts();
    assert!(
        counts.marine_retrodicted > fixes.len() as u64 / 2,
        "{counts:?} of {} fixes",
        fixes.len()
    );
    assert_eq!(counts.marine_late, 0, "{counts:?}");
    let hold = MARINE_HOLD_S;
    let (mut compared, mut apart) = (0, 0usize);
    let mut worst = 0.0f64;
    for (i, s) in samples.iter().enumerate() {
        // The blend into the marine filter (SEAWAY_BLEND_S from its first fix) starts at that fix's arrival.
        let outstanding = fixes
            .iter()
            .zip(&late)
            .any(|(f, a)| f.t_s + hold <= s.t_s && *a > s.t_s);
        if s.t_s < 5.0 {
            continue;
        }
        let d = heading_difference_deg(delayed[i], reference[i]).abs();
        if outstanding {
            apart += usize::from(d > 1e-9);
            continue;
        }
        compared += 1;
        worst = worst.max(d);
    }
    println!(
        "{compared} samples with every fix due arrived: worst {worst:.2e}°; {apart} samples apart while a fix was \
         outstanding; {counts:?}"
    );
    assert!(compared > 50, "{compared} samples compared");
    assert!(worst <= 1e-9, "{worst:e}°");
    // The test can fail: while a fix is outstanding the heading is another.
    assert!(apart > 100, "{apart}");
    // Later than the window (MARINE_FIX_TIMEOUT_S and a restore point): refused, counted.
    let mut too_late = on_time.clone();
    too_late[100] += MARINE_FIX_TIMEOUT_S + 1.0;
    let (_, est) = run_with_arrivals(&samples, &fixes, &too_late, settings);
    assert_eq!(est.fix_counts().marine_late, 1, "{:?}", est.fix_counts());
}

#[test]
fn a_declared_boat_runs_the_seaway_model_alone() {
    // A declared boat is served by the seaway model on every sample; the road filter (and its stop windows,
    // course and time-fit checks) read nothing it serves, so they do not run: its τ and ψ₀ stay at their
    // priors (the road filter's would wander: the seaway's fixes are stamped 0.08 s late), the fixes used are
    // the marine model's, and a fix too late for the marine model's window is dropped as too late. Seed 9: not
    // a tuning seed.
    let (samples, fixes, settings) = seaway_inputs(9, 40.0);
    let on_time: Vec<f64> = fixes.iter().map(|f| f.t_s).collect();
    let (_, est) = run_with_arrivals(&samples, &fixes, &on_time, settings);
    let (tau, tau_sigma) = est.time_offset_s();
    assert!(
        tau == 0.0 && (tau_sigma - 0.15).abs() < 1e-12,
        "τ {tau} ± {tau_sigma} s"
    );
    let (psi, psi_sigma) = est.heading_offset_deg();
    let declination = settings.declination_deg.unwrap();
    assert!(
        (psi - declination).abs() < 1e-9 && (psi_sigma - PSI_PRIOR_KNOWN_DEG).abs() < 1e-9,
        "ψ₀ {psi} ± {psi_sigma}° for a declination of {declination}°"
    );
    let counts = est.fix_counts();
    let end_s = samples.last().unwrap().t_s;
    let due = fixes
        .iter()
        .filter(|f| f.t_s + MARINE_HOLD_S <= end_s)
        .count();
    assert_eq!(
        counts.used + counts.marine_gated,
        due as u64,
        "{counts:?} of {due} fixes due"
    );
    assert!(counts.used > 150, "{counts:?}");
    assert_eq!(counts.dropped, 0, "{counts:?}");
    // Every sample the seaway model's, the GNSS's once the fixes are taken.
    let mut est = AttitudeEstimator::new(settings).unwrap();
    let (mut next, mut aided) = (0, 0);
    for s in &samples {
        while next < fixes.len() && fixes[next].t_s <= s.t_s {
            assert_eq!(est.push_fix(fixes[next]), FixDisposition::Queued);
            next += 1;
        }
        let e = est.push_sample(*s).unwrap();
        assert!(
            matches!(
                e.quality,
                AttitudeQuality::Seaway | AttitudeQuality::SeawayGnss
            ),
            "{:?} at {} s",
            e.quality,
            s.t_s
        );
        assert_eq!(e.gnss_aided, e.quality == AttitudeQuality::SeawayGnss);
        aided += usize::from(e.gnss_aided);
    }
    assert!(
        aided > samples.len() * 9 / 10,
        "{aided} of {}",
        samples.len()
    );
    // A repeat, and a fix older than the marine model's window.
    assert_eq!(est.push_fix(fixes[next - 1]), FixDisposition::OutOfOrder);
    let stale = GnssFix {
        t_s: samples.last().unwrap().t_s - MARINE_FIX_TIMEOUT_S - 0.5,
        ..fixes[next - 1]
    };
    assert_eq!(est.push_fix(stale), FixDisposition::TooLate);
    assert_eq!(est.fix_counts().dropped, 2);
}

#[test]
fn a_reload_of_the_antenna_moves_the_filters_lever_declared_or_estimated_afresh() {
    // `set_antenna_m` (a SIGHUP of `installation.antenna_m`): a declared arm is the filter's lever from then
    // on with no 1σ; at the module (zero) too; not declared: estimated again from its prior.
    let mut est = aided_car_after_90_s();
    for declared in [Vector3::new(-1.2, 0.0, -1.0), Vector3::zeros()] {
        est.set_antenna_m(Some(declared)).unwrap();
        let (r, sr) = est.antenna_m();
        assert_eq!(r, declared);
        assert_eq!(sr, Vector3::zeros());
        assert!(!est.r_estimated);
        assert!(!est.antenna_estimated());
    }
    est.set_antenna_m(None).unwrap();
    let (r, sr) = est.antenna_m();
    assert_eq!(r, Vector3::zeros());
    assert!(est.r_estimated);
    assert!(
        (sr - Vector3::repeat(ANTENNA_PRIOR_SIGMA_M)).norm() < 1e-12,
        "{sr}"
    );
    assert!(est
        .set_antenna_m(Some(Vector3::new(f64::NAN, 0.0, 0.0)))
        .is_err());
    assert!(
        est.r_estimated,
        "a refused arm leaves the estimate as it was"
    );
}

/// A module without GNSS, level on average, heading magnetic north at a 65° dip, 100 Hz for `secs`: each
/// sample's body from NED and NED acceleration from `motion(t)` (yaw, pitch, roll in degrees; acceleration in
/// m/s²), with 0.02 m/s² and 0.05 µT of noise. Returns the first sample time at which the estimator serves
/// the seaway model, if any.
fn seaway_detected_at(
    secs: f64,
    motion: impl Fn(f64) -> ((f64, f64, f64), Vector3<f64>),
) -> Option<f64> {
    let g = 9.81;
    let settings = AttitudeSettings {
        dip_deg: Some(65.0),
        ..AttitudeSettings::road_vehicle(g)
    };
    let mut est = AttitudeEstimator::new(settings).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let f_noise = Normal::new(0.0, 0.02).unwrap();
    let m_noise = Normal::new(0.0, 0.05).unwrap();
    let m_n = field_ned(50.0, 65.0);
    let mut t = 0.0;
    while t < secs {
        let ((yaw, pitch, roll), a_n) = motion(t);
        let r = body_from_ned(yaw, pitch, roll);
        let f = r * (a_n - Vector3::new(0.0, 0.0, g))
            + Vector3::from_fn(|_, _| f_noise.sample(&mut rng));
        let m = r * m_n + Vector3::from_fn(|_, _| m_noise.sample(&mut rng));
        let out = est
            .push_sample(AttitudeSample {
                t_s: t,
                accel_mps2: f,
                field: m,
            })
            .unwrap();
        if out.quality == AttitudeQuality::Seaway {
            return Some(t);
        }
        t += 0.01;
    }
    None
}

#[test]
fn without_gnss_a_hull_rolling_about_magnetic_north_is_told_within_seconds() {
    // A hull heading along the field's meridian rolls about magnetic north: the field's elevation from the
    // plane normal to the mean down stays put and the down swings across the field's vertical plane, not along
    // it, so neither the swing's correlation nor the elevation's rate sees it (before: the road model carried
    // its tilt for 60 s of the truth model's seaway seed 22, 8.41° RMS against the plain's 1.72°). The field
    // turns across that plane with the down, by sin(dip) as far: a roll, which an acceleration (the down alone)
    // and a yaw (the field alone) are not.
    let omega = 2.0 * std::f64::consts::PI * 0.2;
    let roll = |t: f64| {
        (
            (0.0, 1.0 * (0.7 * omega * t).sin(), 10.0 * (omega * t).sin()),
            Vector3::zeros(),
        )
    };
    // From 10 s on: the rates need 8 s (a car started while moving turned for a second like a roll).
    let at = seaway_detected_at(20.0, roll);
    assert!(
        at.is_some_and(|t| t < 11.0),
        "a roll of 10° about magnetic north: seaway at {at:?} s"
    );
    // A vehicle weaving at 10 m/s along the meridian (yaw ±30° at 0.2 Hz, its lateral acceleration, the body
    // leaning 0.3°/(m/s²) out of the turn): the down swings across the field's plane (the acceleration) and the
    // field turns across it (the yaw), but a quarter period apart: not a seaway.
    let weave = |t: f64| {
        let (amp, v) = (30f64.to_radians(), 10.0);
        let yaw = amp * (omega * t).sin();
        let yaw_rate = amp * omega * (omega * t).cos();
        let a_lat = v * yaw_rate;
        let a_n = Vector3::new(-yaw.sin(), yaw.cos(), 0.0) * a_lat;
        ((yaw.to_degrees(), 0.0, -0.3 * a_lat), a_n)
    };
    let at = seaway_detected_at(60.0, weave);
    assert!(at.is_none(), "a weaving vehicle: seaway at {at:?} s");
}

#[test]
fn without_gnss_the_truth_models_hull_along_the_meridian_is_served_as_plain() {
    // Truth-model seaway seed 22 (a diagnosis seed, not held out): its hull heads along magnetic north, so its
    // roll is seen only across the field's vertical plane. Before: 81.1 % of moving served by the seaway model,
    // 8.41° RMS against the plain's 1.72°; measured after: 100 %, 1.75°; since the rates need 8 s (a land
    // vehicle started while moving): 98.1 %.
    let s = truth_run(TruthKind::Seaway, 22, None);
    println!("seaway seed 22, no GNSS: {}", s.line());
    assert_seaway_share(&s, 0.97);
    // 1.75° before the 10 s wait, 2.85° after (the road model's tilt in the seconds before it: the cost of
    // never taking a land vehicle started while moving for a hull).
    assert_against_plain(&s, 1.7);
}

#[test]
fn the_dips_cone_moves_the_down_only_where_the_heading_does_not_depend_on_it() {
    // Why the dip is not used as a tilt measurement: `d̂ · m̂ = sin(dip)` constrains the down within the
    // field's vertical plane (towards magnetic north), and there a tilt error leaves the heading to first
    // order; across that plane (towards magnetic east), where a tilt error turns the heading by tan(dip) as
    // far, the cone is flat. Measured on the truth model's seaways without GNSS, the plain down projected on
    // the cone (`ATT_TOGGLES=128`, oracle calibration): 5.271° → 5.246° (seeds 1-6), 4.201° → 4.196° (21-30).
    let dip = 65f64.to_radians();
    let m = field_ned(50.0, 65.0);
    let level = Vector3::new(0.0, 0.0, 1.0);
    let eps = 2f64.to_radians();
    let heading = |d: &Vector3<f64>| solve(d, &Vector3::zeros(), &m, 0.0).unwrap().heading_rad;
    let towards_north = Vector3::new(eps.sin(), 0.0, eps.cos());
    let towards_east = Vector3::new(0.0, eps.sin(), eps.cos());
    // Towards north: the cone sees it (it brings it back) and the heading barely moves.
    let back = on_dip_cone(&towards_north, &m, dip).unwrap();
    assert!((back - level).norm() < 1e-9, "{back:?}");
    assert!(heading(&towards_north).abs() < 1e-9);
    // Towards east: the heading turns by about tan(dip)·ε; the cone sees only ε²-small changes.
    let h = heading(&towards_east).abs();
    assert!(
        (h - eps * dip.tan()).abs() < 0.05 * eps * dip.tan(),
        "{:.3}°",
        h.to_degrees()
    );
    let moved = on_dip_cone(&towards_east, &m, dip).unwrap();
    let angle = moved.dot(&towards_east).clamp(-1.0, 1.0).acos();
    assert!(angle < eps * eps * dip.tan(), "{:.4}°", angle.to_degrees());
}

#[test]
fn with_gnss_a_hull_is_told_by_its_swing_too() {
    // Truth-model seaway seed 23 (a diagnosis seed, not held out), GNSS 5 Hz: the velocity fixes' innovations
    // never said a seaway (before: the road model on all of it, 1.71° RMS against the plain's 1.79°, 81 %
    // within 2σ); the swing, the samples' own, says it as it does without GNSS: the marine filter serves
    // (measured 99.5 % of moving, 0.95°; since the swell's tests wait 10 s and the swing's 22 s, so that a land
    // vehicle started while moving is not a hull: 94.0 %).
    let s = truth_run(TruthKind::Seaway, 23, Some(TruthGnss::hz(5.0)));
    println!("seaway seed 23, GNSS 5 Hz: {}", s.line());
    assert_seaway_share(&s, 0.92);
    assert_against_plain(&s, 0.7);
    assert!(s.within_2sigma() >= 0.95, "{:.3}", s.within_2sigma());
}

#[test]
fn with_gnss_at_1_hz_an_undecided_hulls_swing_is_served_by_the_seaway_model() {
    // Truth-model seaway seed 1 (a tuning seed), GNSS 1 Hz arriving 0.3 s late. The swell's latched tests wait
    // 10 s (a land vehicle started while moving is never a hull) and at 1 Hz the fixes' innovations take as
    // long; until then the road model served the waves: 232 samples from 5.0 to 7.3 s at 20.5° RMS, 30.9° at
    // most, 2.672° pooled (`ATT_TOGGLES=2097152`). A swing that turns back is served by the seaway model while
    // the kind is undecided, with GNSS as without: measured 0.933°, at most 3.64°, the seaway model on every
    // moving sample.
    let gnss = TruthGnss {
        latency_s: 0.3,
        ..TruthGnss::hz(1.0)
    };
    let s = truth_run(TruthKind::Seaway, 1, Some(gnss));
    println!("seaway seed 1, GNSS 1 Hz 0.3 s: {}", s.line());
    assert_seaway_share(&s, 0.999);
    let max = s.moving.iter().fold(0f64, |a, b| a.max(b.abs()));
    assert!(max <= 8.0, "at most {max:.2}°");
    assert!(rms(&s.moving) <= 1.3, "{:.3}°", rms(&s.moving));
}

#[test]
fn a_disturbance_bounds_the_heading_error_it_can_cause() {
    let dip = 60f64.to_radians();
    let (f_sigma, dip_sigma) = (0.5, 0.5f64.to_radians());
    // Within the gate: nothing.
    assert_eq!(
        disturbance_heading_sigma_rad(51.0, dip, 50.0, dip, f_sigma, dip_sigma),
        0.0
    );
    assert_eq!(
        disturbance_heading_sigma_rad(50.0, dip + 1f64.to_radians(), 50.0, dip, f_sigma, dip_sigma),
        0.0
    );
    // |m| 2.5 µT high at 60° dip: |b| ≥ 2.5 µT, H = 25 µT: 0.1 rad.
    let s = disturbance_heading_sigma_rad(52.5, dip, 50.0, dip, f_sigma, dip_sigma);
    assert!((s - 0.1).abs() < 1e-12, "{s}");
    // The dip 9° off and |m| 2.3 µT off (the reviewer's case): |b| ≥ √(2.3² + (50·0.157)²) = 8.18 µT.
    let d = 9f64.to_radians();
    let s = disturbance_heading_sigma_rad(52.3, dip + d, 50.0, dip, f_sigma, dip_sigma);
    let want = 2.3f64.hypot(50.0 * d) / 25.0;
    assert!((s - want).abs() < 1e-12, "{s} {want}");
    // A disturbance as large as the horizontal field: capped at the 1σ of a heading known not at all.
    let s = disturbance_heading_sigma_rad(100.0, dip, 50.0, dip, f_sigma, dip_sigma);
    assert!((s - std::f64::consts::PI / 3f64.sqrt()).abs() < 1e-12);
    // At the pole nothing is known of the heading once disturbed.
    let s = disturbance_heading_sigma_rad(52.5, 1.5, 50.0, std::f64::consts::FRAC_PI_2, 0.5, 0.01);
    assert!((s - std::f64::consts::PI / 3f64.sqrt()).abs() < 1e-12);
}

/// The synthetic drive of `seed` with a magnet of `b_ut` (body axes) added to the field from `from_s` for
/// `for_s`, aided by GNSS: the moving samples' heading errors and 1σ within the magnet's window.
fn magnet_run(seed: u64, b_ut: Vector3<f64>, from_s: f64, for_s: f64) -> Vec<(f64, f64)> {
    let mut d = drive(DriveSpec::car(seed));
    for s in d.samples.iter_mut() {
        if s.t_s >= from_s && s.t_s < from_s + for_s {
            s.field += b_ut;
        }
    }
    let fixes = gnss(&d, 5.0, 0.05, 0.0, seed);
    let mut est = AttitudeEstimator::new(settings()).unwrap();
    let mut next_fix = 0;
    let mut out = vec![];
    for (i, s) in d.samples.iter().enumerate() {
        while next_fix < fixes.len() && fixes[next_fix].t_s + 0.2 <= s.t_s {
            est.push_fix(fixes[next_fix]);
            next_fix += 1;
        }
        let e = est.push_sample(*s).unwrap();
        if s.t_s >= from_s && s.t_s < from_s + for_s && d.moving[i] {
            out.push((
                heading_difference_deg(e.heading_deg, d.truth[i].0),
                e.heading_sigma_deg,
            ));
        }
    }
    out
}

#[test]
fn a_magnet_while_driving_widens_the_heading_sigma_to_what_it_can_do() {
    // 12 µT in the cab for 10 s (mostly across and below the module): the heading is degrees off. Before,
    // the 1σ said 0.2-0.3° and none of these samples were within 2σ.
    for seed in [1, 2] {
        let rows = magnet_run(seed, Vector3::new(3.0, 10.0, 6.0), 100.0, 10.0);
        assert!(
            rows.len() > 300,
            "seed {seed}: {} moving samples",
            rows.len()
        );
        let err = rms(&rows.iter().map(|r| r.0).collect::<Vec<_>>());
        let within =
            rows.iter().filter(|r| r.0.abs() <= 2.0 * r.1).count() as f64 / rows.len() as f64;
        println!(
            "seed {seed}: RMS {err:.2}°, within 2σ {:.1} %",
            100.0 * within
        );
        assert!(
            err > 3.0,
            "seed {seed}: the magnet moved the heading by {err:.2}° only"
        );
        assert!(
            within > 0.8,
            "seed {seed}: {:.1} % within 2σ",
            100.0 * within
        );
    }
}

#[test]
fn a_land_vehicle_whose_estimator_starts_while_it_moves_is_never_a_seaway() {
    // An estimator restarted mid-drive has seen no stop (a stop keeps a seaway off for 30 s), and its swell's
    // means start from a moving accelerometer. Before: the first climb's innovation alone said seaway (road seed
    // 3, GNSS 5 Hz, started at 30 s: the seaway model on 40.1 % of moving), one turn's second of rates did
    // without GNSS (road seed 2 from 30 s: 36.7 %; cycle seed 1 from 30 s: 0.6 %).
    for (kind, seed, gnss, start_s) in [
        (TruthKind::Road, 3, Some(TruthGnss::hz(5.0)), 30.0),
        (TruthKind::Road, 2, None, 30.0),
        (TruthKind::Cycle, 1, None, 30.0),
    ] {
        let s = truth_run_from(kind, seed, gnss, TruthArms::NONE, start_s);
        println!("{kind:?} seed {seed} from {start_s} s: {}", s.line());
        assert!(s.moving.len() > 1000, "{} moving samples", s.moving.len());
        assert_eq!(s.seaway, 0, "{kind:?} seed {seed}: the seaway model served");
    }
    // A hull is still told when its estimator starts mid-seaway (measured 97.9 % of moving, about 10 s late).
    let b = truth_run_from(TruthKind::Seaway, 2, None, TruthArms::NONE, 30.0);
    println!("seaway seed 2 from 30 s, no GNSS: {}", b.line());
    let share = b.seaway as f64 / b.moving.len() as f64;
    assert!(
        share > 0.9,
        "seaway model on {:.1} % of moving",
        100.0 * share
    );
}

/// Fast turns between short stops (as the CLI's `synth --script vehicle`, but generated here): stops of
/// 2-4 s on slopes of up to ±5° each, and between them 3 s in which the vehicle accelerates to 1.5-2.5 m/s
/// and brakes again while turning by 90-120° (a yaw rate peaking at 60-80°/s, up to 3.5 m/s² of lateral
/// acceleration), the slope changing to the next stop's. 50 Hz, vibration 0.1 m/s² moving, 0.02 m/s² at rest.
fn turns_and_stops(seed: u64, stops: usize) -> Drive {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7a11);
    let dt = 0.02;
    let slope = 5f64.to_radians();
    // (start, length, yaw change, peak speed, pitch and bank at the end) per move; stops between.
    let mut t = 0.0;
    let mut moves = Vec::new();
    let mut tilt = (
        rng.random_range(-slope..slope),
        rng.random_range(-slope..slope),
    );
    let tilt0 = tilt;
    for _ in 0..stops {
        t += rng.random_range(2.0..4.0);
        let turn = rng.random_range(90f64..120.0).to_radians();
        let turn = if rng.random::<bool>() { turn } else { -turn };
        tilt = (
            rng.random_range(-slope..slope),
            rng.random_range(-slope..slope),
        );
        moves.push((t, 3.0, turn, rng.random_range(1.5..2.5), tilt));
        t += 3.0;
    }
    let end = t + rng.random_range(2.0..4.0);
    let n = (end / dt) as usize;
    let yaw0: f64 = rng.random_range(0.0..std::f64::consts::TAU);
    // Kinematics per sample: yaw, speed, pitch, bank.
    let state = |t: f64| -> (f64, f64, f64, f64, bool) {
        let (mut yaw, mut tilt_from) = (yaw0, tilt0);
        for &(t0, len, turn, v, to) in &moves {
            if t < t0 {
                return (yaw, 0.0, tilt_from.0, tilt_from.1, false);
            }
            if t < t0 + len {
                let u = (t - t0) / len;
                let tau = std::f64::consts::TAU;
                let s = u * u * (3.0 - 2.0 * u);
                return (
                    yaw + turn * (u - (tau * u).sin() / tau),
                    v * (std::f64::consts::PI * u).sin(),
                    tilt_from.0 + (to.0 - tilt_from.0) * s,
                    tilt_from.1 + (to.1 - tilt_from.1) * s,
                    true,
                );
            }
            yaw += turn;
            tilt_from = to;
        }
        (yaw, 0.0, tilt_from.0, tilt_from.1, false)
    };
    let noise = Normal::new(0.0, 1.0).unwrap();
    let m_ned = field_ned(FIELD_UT, DIP_DEG);
    let vel = |t: f64| {
        let (yaw, v, pitch, _, _) = state(t);
        Vector3::new(
            v * pitch.cos() * yaw.cos(),
            v * pitch.cos() * yaw.sin(),
            -v * pitch.sin(),
        )
    };
    let mut d = Drive {
        samples: Vec::with_capacity(n),
        truth: Vec::with_capacity(n),
        moving: Vec::with_capacity(n),
        vel: Vec::with_capacity(n),
        road: Vec::with_capacity(n),
    };
    let mut body = Vector2::zeros();
    for i in 0..n {
        let t = i as f64 * dt;
        let (yaw, v, road_pitch, road_bank, moving) = state(t);
        let h = 1e-3;
        let a_n = (vel(t + h) - vel(t - h)) / (2.0 * h);
        let (yaw_a, v_a, ..) = state(t + h);
        let (yaw_b, v_b, ..) = state(t - h);
        let a_long = (v_a - v_b) / (2.0 * h);
        let a_lat = v * angle_diff(yaw_a, yaw_b) / (2.0 * h);
        let k = 0.5f64.to_radians();
        body += (Vector2::new(k * a_long, -k * a_lat) - body) * (dt / (0.25 + dt));
        let (pitch, roll) = (road_pitch + body.x, road_bank + body.y);
        let yaw_deg = wrap_360(yaw.to_degrees());
        let c = body_from_ned(yaw_deg, pitch.to_degrees(), roll.to_degrees());
        let vib = if moving { 0.1 } else { 0.02 };
        let f = c * (a_n - Vector3::new(0.0, 0.0, G))
            + Vector3::from_fn(|_, _| vib * noise.sample(&mut rng));
        let m = c * m_ned + Vector3::from_fn(|_, _| 0.05 * noise.sample(&mut rng));
        d.samples.push(AttitudeSample {
            t_s: t,
            accel_mps2: f,
            field: m,
        });
        d.truth
            .push((yaw_deg, pitch.to_degrees(), roll.to_degrees()));
        d.moving.push(moving);
        d.vel.push(vel(t));
        d.road.push((road_pitch, road_bank));
    }
    d
}

/// Per stop: the estimator's and the plain tilt compensation's heading errors from `from_s` after the stop
/// on, and on every still sample the time since the stop (s), the estimator's error and its 1σ (degrees).
type StillSamples = Vec<(f64, f64, f64)>;
fn stop_errors(d: &Drive, fixes: &[GnssFix], from_s: f64) -> (Vec<f64>, Vec<f64>, StillSamples) {
    let mut est = AttitudeEstimator::new(settings()).unwrap();
    let mut next_fix = 0;
    let (mut err, mut plain, mut all) = (vec![], vec![], vec![]);
    let mut since: Option<f64> = None;
    for (i, s) in d.samples.iter().enumerate() {
        while next_fix < fixes.len() && fixes[next_fix].t_s + 0.2 <= s.t_s {
            est.push_fix(fixes[next_fix]);
            next_fix += 1;
        }
        let out = est.push_sample(*s).unwrap();
        since = match (d.moving[i], since) {
            (true, _) => None,
            (false, None) => Some(s.t_s),
            (false, x) => x,
        };
        // The first stop is the start (the filter's initialisation), not a stop after a turn.
        let Some(t0) = since.filter(|&t0| t0 > 1.0) else {
            continue;
        };
        let e = heading_difference_deg(out.heading_deg, d.truth[i].0);
        all.push((s.t_s - t0, e, out.heading_sigma_deg));
        if s.t_s - t0 >= from_s {
            let p = crate::heading::attitude(&s.accel_mps2, &s.field).unwrap();
            err.push(e);
            plain.push(heading_difference_deg(p.heading_deg, d.truth[i].0));
            if std::env::var("ATT_DEBUG_STOP").is_ok()
                && (s.t_s - t0 < from_s + 0.03 || e.abs() > 1.0)
            {
                println!(
                    "stop at {t0:.2} s, {:.2}: {e:+.2}° (σ {:.2}°, {:?})",
                    s.t_s, out.heading_sigma_deg, out.quality
                );
            }
        }
    }
    (err, plain, all)
}

#[test]
fn after_a_fast_turn_a_stop_is_standing_still_from_half_a_second_on() {
    // Seeds 1-2 looked at while fixing; the test's own drive, not the truth model's.
    for seed in 1..=2 {
        let d = turns_and_stops(seed, 20);
        for rate in [None, Some(5.0)] {
            let fixes = rate.map_or_else(Vec::new, |r| gnss(&d, r, 0.05, -0.08, seed));
            let (err, plain, all) = stop_errors(&d, &fixes, 0.5);
            let within =
                all.iter().filter(|(_, e, s)| e.abs() <= 2.0 * s).count() as f64 / all.len() as f64;
            println!(
                "seed {seed}, GNSS {rate:?}: still from 0.5 s {:.3}° (plain {:.3}°), max {:.2}°; all still samples within 2σ {:.1} %",
                rms(&err),
                rms(&plain),
                err.iter().fold(0f64, |a, b| a.max(b.abs())),
                100.0 * within
            );
            assert!(err.len() > 1000, "{} still samples", err.len());
            assert!(
                rms(&err) <= 1.2 * rms(&plain),
                "still {:.3}° against plain {:.3}°",
                rms(&err),
                rms(&plain)
            );
            assert!(within >= 0.9, "within 2σ at stops {:.3}", within);
        }
    }
}

/// The share of moving samples the seaway model served is above `min`.
fn assert_seaway_share(s: &TruthScore, min: f64) {
    let share = s.seaway as f64 / s.moving.len() as f64;
    assert!(
        share > min,
        "seaway model on {:.1} % of moving",
        100.0 * share
    );
}

/// The moving RMS is at most `ratio` times the plain tilt compensation's.
fn assert_against_plain(s: &TruthScore, ratio: f64) {
    assert!(
        rms(&s.moving) <= ratio * rms(&s.plain_moving),
        "{:.3}° against plain {:.3}°",
        rms(&s.moving),
        rms(&s.plain_moving)
    );
}

#[test]
fn without_gnss_an_undeclared_hull_is_served_as_plain_before_it_is_told() {
    // Truth-model seaways 3 and 4 (tuning seeds), no GNSS, not declared: the swell's latched tests need 10 s
    // (a land vehicle started while moving must never be a hull), and until then the road model carried its
    // tilt through the waves. Before: seed 3 4.870° RMS against the plain's 2.941° (47.2° at most, from 5 to
    // 12 s), seed 4 3.328° against 2.744° (24.1°). A swing that turns back is served by the plain tilt
    // compensation while the kind is undecided: measured 2.941° and 2.744°, at most 8.9°.
    for seed in [3, 4] {
        let s = truth_run(TruthKind::Seaway, seed, None);
        println!("seaway seed {seed}, no GNSS: {}", s.line());
        assert_against_plain(&s, 1.01);
        let max = s.moving.iter().fold(0f64, |a, b| a.max(b.abs()));
        let plain_max = s.plain_moving.iter().fold(0f64, |a, b| a.max(b.abs()));
        assert!(
            max <= plain_max + 0.5,
            "seed {seed}: at most {max:.2}° against the plain's {plain_max:.2}°"
        );
    }
}

#[test]
fn the_marine_filter_refuses_and_counts_wild_fixes() {
    // A declared boat in the truth model's seaway (seed 9, not a tuning seed), GNSS 5 Hz, and between the real
    // fixes wild ones: 5 m/s off (a receiver's jump) and stale repeats (the velocity of 1 s before, stamped
    // anew). Refused by the χ² gate and counted, the heading stays the one without them; before the gate
    // (`ATT_TOGGLES=8192`) they went into the wave band's acceleration.
    let (samples, fixes, settings) = seaway_inputs(9, 60.0);
    let on_time: Vec<f64> = fixes.iter().map(|f| f.t_s).collect();
    let (reference, est) = run_with_arrivals(&samples, &fixes, &on_time, settings);
    let clean = est.fix_counts();
    let mut wild = fixes.clone();
    let mut injected = 0;
    for k in (20..fixes.len() - 1).step_by(15) {
        let f = fixes[k];
        let mut w = f;
        w.t_s = 0.5 * (f.t_s + fixes[k + 1].t_s);
        if (k / 15) % 2 == 0 {
            w.speed_mps = f.speed_mps + 5.0;
        } else {
            let stale = fixes[k - 5];
            w.speed_mps = stale.speed_mps;
            w.track_deg = stale.track_deg;
            w.climb_mps = stale.climb_mps;
        }
        wild.push(w);
        injected += 1;
    }
    wild.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
    let arrivals: Vec<f64> = wild.iter().map(|f| f.t_s).collect();
    let (with_wild, est) = run_with_arrivals(&samples, &wild, &arrivals, settings);
    let counts = est.fix_counts();
    let worst = samples
        .iter()
        .zip(reference.iter().zip(&with_wild))
        .filter(|(s, _)| s.t_s >= 10.0)
        .map(|(_, (a, b))| heading_difference_deg(*a, *b).abs())
        .fold(0f64, f64::max);
    println!("{injected} wild fixes: worst {worst:.3}° from the heading without them; {counts:?} (clean {clean:?})");
    assert!(
        worst <= 0.1,
        "{worst:.3}° from the heading without the wild fixes"
    );
    assert_eq!(
        counts.marine_gated - clean.marine_gated,
        injected,
        "{counts:?} against {clean:?}"
    );
}

#[test]
fn after_a_fast_turn_the_first_half_second_of_a_stop_has_an_honest_sigma() {
    // The stop's first 0.5 s, before and while the output sees it: the turn's carried tilt error (up to
    // ~12° of heading without GNSS) must be inside 2σ, not under the moving 1σ. Seeds 1-2, as the test
    // above (looked at while fixing).
    for seed in 1..=2 {
        let d = turns_and_stops(seed, 20);
        for rate in [None, Some(5.0)] {
            let fixes = rate.map_or_else(Vec::new, |r| gnss(&d, r, 0.05, -0.08, seed));
            let (_, _, all) = stop_errors(&d, &fixes, 0.5);
            let first: Vec<_> = all.iter().filter(|(t, _, _)| *t < 0.5).collect();
            for k in 0..5 {
                let bin: Vec<_> = first
                    .iter()
                    .filter(|(t, _, _)| (*t / 0.1) as usize == k)
                    .collect();
                let e: Vec<f64> = bin.iter().map(|x| x.1).collect();
                let sg: Vec<f64> = bin.iter().map(|x| x.2).collect();
                let within = bin.iter().filter(|x| x.1.abs() <= 2.0 * x.2).count();
                println!(
                    "seed {seed}, GNSS {rate:?}, {:.1}-{:.1} s into a stop: RMS {:.2}°, max {:.2}°, RMS 1σ {:.2}°, within 2σ {}/{}",
                    0.1 * k as f64,
                    0.1 * (k + 1) as f64,
                    rms(&e),
                    e.iter().fold(0f64, |a, b| a.max(b.abs())),
                    rms(&sg),
                    within,
                    bin.len()
                );
            }
            let share = |from: f64| {
                let x: Vec<_> = first.iter().filter(|x| x.0 >= from).collect();
                x.iter().filter(|x| x.1.abs() <= 2.0 * x.2).count() as f64 / x.len() as f64
            };
            assert!(first.len() > 400, "{} samples", first.len());
            // Over the whole first 0.5 s, and from 0.1 s on (the newest 0.1 s then holds no braking: the
            // old code, seed 1 without GNSS: 0.1-0.2 s 71/95 within 2σ, from 0.1 s 93.8 %, the whole 89.4 %).
            assert!(
                share(0.0) >= 0.9 && share(0.1) >= 0.97,
                "seed {seed}, GNSS {rate:?}: the first 0.5 s within 2σ {:.1} %, from 0.1 s {:.1} %",
                100.0 * share(0.0),
                100.0 * share(0.1)
            );
            // Honest, not wide: the 1σ there at most 3× the error's RMS.
            let e: Vec<f64> = first.iter().map(|x| x.1).collect();
            let sg: Vec<f64> = first.iter().map(|x| x.2).collect();
            assert!(
                rms(&sg) <= 3.0 * rms(&e).max(0.2),
                "seed {seed}, GNSS {rate:?}: RMS 1σ {:.2}° against RMS error {:.2}°",
                rms(&sg),
                rms(&e)
            );
        }
    }
}

#[test]
fn gnss_aided_a_stop_gives_still_blocks_only_once_the_long_window_sees_it() {
    // The 0.2 s window sees a quiet stop within a quarter of a second, while its first samples can still
    // hold a braking's last creep; the lagged filter takes still blocks only from the 0.4 s window's stop
    // (its tilt and field rates steady). Fast turns between stops, GNSS 5 Hz, seeds 1-2 (looked at while
    // fixing): the earliest block into a stop, measured 0.54-0.56 s (0.28 s on seed 1 while the short
    // window's stop gave them).
    for seed in 1..=2 {
        let d = turns_and_stops(seed, 20);
        let fixes = gnss(&d, 5.0, 0.05, -0.08, seed);
        let mut est = AttitudeEstimator::new(settings()).unwrap();
        let mut next_fix = 0;
        let mut since: Option<f64> = None;
        let mut stops = vec![];
        let mut last_block = None;
        let mut earliest = f64::INFINITY;
        for (i, s) in d.samples.iter().enumerate() {
            while next_fix < fixes.len() && fixes[next_fix].t_s + 0.2 <= s.t_s {
                est.push_fix(fixes[next_fix]);
                next_fix += 1;
            }
            est.push_sample(*s).unwrap();
            since = match (d.moving[i], since) {
                (true, _) => None,
                (false, None) => {
                    stops.push(s.t_s);
                    Some(s.t_s)
                }
                (false, x) => x,
            };
            if est.still_block_t != last_block {
                last_block = est.still_block_t;
                // The block's stop: the last that began at or before it (the first is the start).
                let tb = last_block.unwrap_or(f64::NAN);
                if let Some(&t0) = stops
                    .iter()
                    .rev()
                    .find(|&&t0| t0 <= tb)
                    .filter(|&&t0| t0 > 1.0)
                {
                    earliest = earliest.min(tb - t0);
                }
            }
        }
        println!("seed {seed}: the earliest still block {earliest:.2} s into a stop");
        assert!(stops.len() > 10, "{} stops", stops.len());
        assert!(
            earliest >= 0.4,
            "seed {seed}: a still block {earliest:.2} s into a stop"
        );
    }
}

/// The module turned 90° about the vertical and not declared (the samples turned, the truth the vehicle's):
/// with GNSS the course on straights disagrees with the served heading by 90°, beyond what A can be. Before:
/// served 90° off with 0 % of moving samples within 2σ and nothing said; now `course_mismatch` and a 1σ that
/// covers it. The same drive not turned never says it. Seeds 1-2 (the car drives of the tests above).
#[test]
fn a_course_that_disagrees_with_the_heading_is_said_and_the_sigma_covers_it() {
    for seed in 1..=2u64 {
        let d = drive(DriveSpec::car(seed));
        let fixes = gnss(&d, 5.0, 0.05, -0.08, seed);
        let turned = Drive {
            truth: d.truth.clone(),
            ..mounted(&d, 90.0, 0.0, 0.0)
        };
        for (drive, turned) in [(&d, false), (&turned, true)] {
            let mut est = AttitudeEstimator::new(settings()).unwrap();
            let mut next_fix = 0;
            let (mut said, mut moving, mut within, mut late_within, mut late) = (0, 0, 0, 0, 0);
            for (i, s) in drive.samples.iter().enumerate() {
                while next_fix < fixes.len() && fixes[next_fix].t_s + 0.2 <= s.t_s {
                    est.push_fix(fixes[next_fix]);
                    next_fix += 1;
                }
                let out = est.push_sample(*s).unwrap();
                if out.quality == AttitudeQuality::CourseMismatch {
                    said += 1;
                }
                if drive.moving[i] && s.t_s >= 5.0 {
                    let err = heading_difference_deg(out.heading_deg, drive.truth[i].0);
                    moving += 1;
                    let ok = err.abs() <= 2.0 * out.heading_sigma_deg;
                    within += usize::from(ok);
                    if s.t_s >= 120.0 {
                        late += 1;
                        late_within += usize::from(ok);
                    }
                }
            }
            let share = within as f64 / moving.max(1) as f64;
            let late_share = late_within as f64 / late.max(1) as f64;
            println!(
                "seed {seed}, turned {turned}: {said} samples course_mismatch; moving within 2σ {:.1} % (from 120 s {:.1} %)",
                100.0 * share,
                100.0 * late_share
            );
            if turned {
                assert!(said > 0, "seed {seed}: never said");
                assert!(late_share >= 0.9, "seed {seed}: {late_share}");
            } else {
                assert_eq!(said, 0, "seed {seed}: said on a drive that fits");
                assert!(share >= 0.9, "seed {seed}: {share}");
            }
        }
    }
}

/// A GNSS clock step of +5 s from the 600th fix (each later fix stamped 5 s late: the velocity of `t − 5 s`) in
/// the car drives of seeds 1-3: the fixes are refused as not fitting the motion (counted, quality
/// `gnss_time_misfit`), never a seaway, and the heading is the no-GNSS one with its 1σ. The same drives
/// without the step never say it. Before: the fixes fed the filter, the χ² gate reset it again and again, and
/// the road model's innovations took the drive for a seaway; then, until the misfit was said (30-76 s after
/// the step), seed 2 was served as a seaway for 37 s (3680 samples, 83.2 % within 2σ; seed 3: 420 samples):
/// the innovations now need the waves' swing to say a seaway (`ATT_TOGGLES=524288`: without).
#[test]
fn a_gnss_clock_step_is_refused_and_the_estimator_runs_without_gnss() {
    for seed in 1..=3u64 {
        let d = drive(DriveSpec::car(seed));
        let fixes = gnss(&d, 5.0, 0.05, -0.08, seed);
        let stepped: Vec<GnssFix> = fixes
            .iter()
            .enumerate()
            .map(|(i, f)| GnssFix {
                t_s: if i >= 600 { f.t_s + 5.0 } else { f.t_s },
                ..*f
            })
            .collect();
        for (fixes, step) in [(&fixes, false), (&stepped, true)] {
            let mut est = AttitudeEstimator::new(settings()).unwrap();
            let mut next_fix = 0;
            let (mut said, mut seaway, mut moving, mut within) = (0, 0, 0, 0);
            let mut first_said = None;
            for (i, s) in d.samples.iter().enumerate() {
                while next_fix < fixes.len() && fixes[next_fix].t_s + 0.2 <= s.t_s {
                    est.push_fix(fixes[next_fix]);
                    next_fix += 1;
                }
                let out = est.push_sample(*s).unwrap();
                if out.quality == AttitudeQuality::GnssTimeMisfit {
                    said += 1;
                    first_said.get_or_insert(s.t_s);
                }
                if matches!(
                    out.quality,
                    AttitudeQuality::Seaway | AttitudeQuality::SeawayGnss
                ) {
                    seaway += 1;
                }
                if d.moving[i] && s.t_s >= 5.0 {
                    let err = heading_difference_deg(out.heading_deg, d.truth[i].0);
                    moving += 1;
                    within += usize::from(err.abs() <= 2.0 * out.heading_sigma_deg);
                }
            }
            let share = within as f64 / moving.max(1) as f64;
            println!(
                "seed {seed}, step {step}: {said} samples gnss_time_misfit (from {first_said:?} s), {seaway} seaway, \
                 moving within 2σ {:.1} %, {:?}",
                100.0 * share,
                est.fix_counts()
            );
            assert_eq!(
                seaway, 0,
                "seed {seed}, step {step}: samples served as a seaway"
            );
            assert!(share >= 0.9, "seed {seed}, step {step}: {share}");
            if step {
                assert!(said > 0 && est.fix_counts().time_misfit > 0, "seed {seed}");
            } else {
                assert_eq!(est.fix_counts().time_misfit, 0, "seed {seed}");
            }
        }
    }
}

/// One run of a car drive with the given fixes (each handed over 0.2 s after its stamp), for the clock tests.
struct ClockRun {
    /// Sample time of the first and the last sample said `gnss_time_misfit`, s.
    said_s: Option<(f64, f64)>,
    /// Samples said `gnss_time_misfit`.
    said: usize,
    /// Fixes refused as not fitting the motion.
    refused: u64,
    /// Stamps of the fixes queued, s.
    queued_s: Vec<f64>,
    /// Moving samples (from 5 s) within 2σ, share.
    within: f64,
    /// Moving samples' heading error RMS, degrees.
    rms_deg: f64,
}

fn clock_run(d: &Drive, fixes: &[GnssFix]) -> ClockRun {
    let mut est = AttitudeEstimator::new(settings()).unwrap();
    let mut next_fix = 0;
    let (mut said, mut moving, mut within, mut sq) = (0, 0, 0, 0.0);
    let mut said_s: Option<(f64, f64)> = None;
    let mut queued_s = Vec::new();
    for (i, s) in d.samples.iter().enumerate() {
        while next_fix < fixes.len() && fixes[next_fix].t_s + 0.2 <= s.t_s {
            if est.push_fix(fixes[next_fix]) == FixDisposition::Queued {
                queued_s.push(fixes[next_fix].t_s);
            }
            next_fix += 1;
        }
        let out = est.push_sample(*s).unwrap();
        if out.quality == AttitudeQuality::GnssTimeMisfit {
            said += 1;
            said_s = Some((said_s.map_or(s.t_s, |(a, _)| a), s.t_s));
        }
        if d.moving[i] && s.t_s >= 5.0 {
            let err = heading_difference_deg(out.heading_deg, d.truth[i].0);
            moving += 1;
            sq += err * err;
            within += usize::from(err.abs() <= 2.0 * out.heading_sigma_deg);
        }
    }
    ClockRun {
        said_s,
        said,
        refused: est.fix_counts().time_misfit,
        queued_s,
        within: within as f64 / moving.max(1) as f64,
        rms_deg: (sq / f64::from(moving.max(1))).sqrt(),
    }
}

/// A clock step of +5 s from the 600th fix (121 s) that ends at the 900th (181 s; the stamps back on time, the
/// first 5 s of them older than the newest stepped stamp: out of order), in the car drives of seeds 1-3: it is
/// said, no longer than 22 s after its end, and the fixes are used again after it. The bound from the short
/// window: the 5 s of stamps refused as out of order, the short window's 10 s past them, two more of its
/// verdicts (2 s apart) agreeing, an evaluation's 2 s and the fix's bin and delivery, 1 s. Measured 15, 19 and
/// 21 s (196.0, 200.0, 202.0 s). Before (the long window of 40 s alone): until 198.0 and 208.0 s on seeds 1-2
/// (seed 2: 27 s, 155 fixes used from 206 s): the long window had to hold more of the new lag than of the old.
#[test]
fn a_clock_step_is_said_only_while_it_lasts() {
    let end_s = 181.0;
    let mut late = Vec::new();
    for seed in 1..=3u64 {
        let d = drive(DriveSpec::car(seed));
        let fixes: Vec<GnssFix> = gnss(&d, 5.0, 0.05, -0.08, seed)
            .iter()
            .enumerate()
            .map(|(i, f)| GnssFix {
                t_s: if (600..900).contains(&i) {
                    f.t_s + 5.0
                } else {
                    f.t_s
                },
                ..*f
            })
            .collect();
        let run = clock_run(&d, &fixes);
        let used_after = run.queued_s.iter().filter(|t| **t > end_s + 25.0).count();
        println!(
            "seed {seed}: said {:?} s ({} samples), {} fixes refused, {used_after} used from {:.0} s, moving \
             {:.3}° RMS, within 2σ {:.1} %",
            run.said_s,
            run.said,
            run.refused,
            end_s + 25.0,
            run.rms_deg,
            100.0 * run.within
        );
        let (_, last) = run.said_s.expect("the step is said");
        if last - end_s > 22.0 {
            late.push((seed, last));
        }
        // From 206 s to the drive's last fix at 239 s: 165 fixes.
        assert!(used_after >= 160, "seed {seed}: {used_after} fixes used");
        assert!(run.within >= 0.9, "seed {seed}: {}", run.within);
    }
    assert!(late.is_empty(), "said until (seed, s): {late:?}");
}

/// A receiver whose latency drifts slowly, from 0 to 1 s over the 240 s car drives of seeds 1-3 (a fix stamped
/// `t` carrying the velocity of `t − L(t)`): both windows follow it, neither sees a step, and no fix is
/// refused.
#[test]
fn a_slowly_drifting_latency_is_not_a_clock_step() {
    for seed in 1..=3u64 {
        let d = drive(DriveSpec::car(seed));
        let fixes: Vec<GnssFix> = gnss(&d, 5.0, 0.05, 0.0, seed)
            .iter()
            .map(|f| GnssFix {
                t_s: f.t_s + f.t_s / 240.0,
                ..*f
            })
            .collect();
        let run = clock_run(&d, &fixes);
        println!(
            "seed {seed}: said {:?} s, {} fixes refused, moving {:.3}° RMS, within 2σ {:.1} %",
            run.said_s,
            run.refused,
            run.rms_deg,
            100.0 * run.within
        );
        assert_eq!(run.refused, 0, "seed {seed}: fixes refused");
        assert_eq!(run.said, 0, "seed {seed}: said");
    }
}

/// A 30 s GNSS outage that starts 1 s into a stop (a garage, a tunnel at a light), the car driving off inside
/// it, in the car drives of seeds 1-3: the returning fixes fit the motion and are used. Before: as the outage
/// took the fixes from the lags `τ` can take (±1 s) their correlation was not evaluated, and a lag of −3 s,
/// whose pairs still reached the older fixes, was the best and beat nothing: the time was said not to fit,
/// and the returning fixes were refused until the best lag was found again (the CLI's road drive: 161 fixes,
/// 32 s after they returned, moving RMS 1.706° against 0.768° without the outage).
#[test]
fn an_outage_that_starts_at_a_stop_leaves_the_returning_fixes_used() {
    for seed in 1..=3u64 {
        let d = drive(DriveSpec::car(seed));
        // The first stop of at least 8 s from 45 s on (the correlation's window holds driving before it).
        let stop_s = (1..d.samples.len())
            .find(|&i| {
                d.samples[i].t_s >= 45.0 && d.moving[i - 1] && !d.moving[i] && {
                    let end = (i + 800).min(d.moving.len());
                    d.moving[i..end].iter().all(|m| !m)
                }
            })
            .map(|i| d.samples[i].t_s)
            .expect("a stop");
        let (from_s, to_s) = (stop_s + 1.0, stop_s + 31.0);
        let drives_off_inside = d
            .samples
            .iter()
            .zip(&d.moving)
            .any(|(s, m)| *m && s.t_s > from_s && s.t_s < to_s);
        assert!(
            drives_off_inside,
            "seed {seed}: the car stays stopped in the outage"
        );
        let fixes: Vec<GnssFix> = gnss(&d, 5.0, 0.05, -0.08, seed)
            .into_iter()
            .filter(|f| f.t_s < from_s || f.t_s >= to_s)
            .collect();
        let mut est = AttitudeEstimator::new(settings()).unwrap();
        let mut next_fix = 0;
        let (mut said, mut moving, mut within) = (0, 0, 0);
        for (i, s) in d.samples.iter().enumerate() {
            while next_fix < fixes.len() && fixes[next_fix].t_s + 0.2 <= s.t_s {
                est.push_fix(fixes[next_fix]);
                next_fix += 1;
            }
            let out = est.push_sample(*s).unwrap();
            said += usize::from(out.quality == AttitudeQuality::GnssTimeMisfit);
            if d.moving[i] && s.t_s >= 5.0 {
                let err = heading_difference_deg(out.heading_deg, d.truth[i].0);
                moving += 1;
                within += usize::from(err.abs() <= 2.0 * out.heading_sigma_deg);
            }
        }
        let share = within as f64 / moving.max(1) as f64;
        println!(
            "seed {seed}, outage {from_s:.1}-{to_s:.1} s: {said} samples gnss_time_misfit, moving within 2σ {:.1} %, {:?}",
            100.0 * share,
            est.fix_counts()
        );
        assert_eq!(
            est.fix_counts().time_misfit,
            0,
            "seed {seed}: fixes refused"
        );
        assert_eq!(said, 0, "seed {seed}: samples said gnss_time_misfit");
        assert!(share >= 0.9, "seed {seed}: {share}");
    }
}

#[test]
fn a_land_drive_with_a_poor_receiver_and_strong_vibration_is_never_a_seaway() {
    // A 1 Hz receiver 0.3 s off its stamps with 0.3 m/s of noise, and 1.2 m/s² of road vibration: the road
    // model's innovations stay high (it does not fit), but nothing swings back as a hull does. Before the
    // entry needed the waves' evidence the NIS alone said seaway (the CLI's seed-41 drive: 18101 rows
    // `seaway_gnss`, 6.94° moving RMS, max 54.8°; `ATT_TOGGLES=524288` restores that entry here).
    let poor = TruthGnss {
        rate_hz: 1.0,
        latency_s: 0.2,
        offset_s: 0.3,
        noise_mps: 0.3,
    };
    for seed in [41, 42] {
        let s = truth_run_vibrating(
            TruthKind::Road,
            seed,
            Some(poor),
            TruthArms::NONE,
            0.0,
            Some(1.2),
        );
        println!("road seed {seed}, poor receiver, 1.2 m/s²: {}", s.line());
        assert!(s.moving.len() > 1000, "{} moving samples", s.moving.len());
        assert_eq!(s.seaway, 0, "seed {seed}: the seaway model served");
    }
    // A hull with the same receiver is still told by its swing.
    let b = truth_run(TruthKind::Seaway, 41, Some(poor));
    println!("seaway seed 41, poor receiver: {}", b.line());
    let share = b.seaway as f64 / b.moving.len() as f64;
    assert!(
        share > 0.9,
        "seaway model on {:.1} % of moving",
        100.0 * share
    );
}

#[test]
fn with_gnss_an_undecided_hulls_road_model_widens_its_sigma_by_its_innovations() {
    // Truth-model seaways 21-30 (tuning seeds), GNSS 5 Hz, not declared: until the swing is seen (the swell's
    // tests wait 10 s) the kind is undecided and the road model serves, which does not follow the waves' roll;
    // its velocity innovations say so (their NIS runs at 5-15 against the 2 it predicts) but its 1σ did not:
    // 75.0 % of those samples within 2σ pooled. The moving tilt's covariance scaled by the NIS over its degrees
    // of freedom: 83.9 % (`ATT_TOGGLES=1048576`: as before). Seeds 25, 28 and 30 were 7° off within 5 s while
    // the NIS mean was still near 6 (74, 69, 38 %): there the down swings as a hull's and the NIS is above 4,
    // and mixing the plain tilt compensation in gave 89.9 %, RMS 3.42 → 2.76°. Seed 23's calm sea (the NIS
    // below 2, no swing) is most of the rest. The seaway path now serves an undecided swing whose road model
    // does not fit (NIS mean above 2, `undecided_swing_aided`; the whole seaways' moving RMS 1.606 → 1.567°,
    // GNSS 1 Hz held out 2.022 → 1.719°), which left that mix nothing to change (removed); these samples are
    // the marine filter's first seconds where the NIS is between 2 and 4: 88.3 %, RMS 3.78°
    // (`ATT_TOGGLES=2097152`: the road model serves them). That left 89.0 % (the road model's samples 84.6 %,
    // RMS 1σ 2.20° against 2.39° of error): its tilt error against the fixes, the levelled force's misfit
    // against their change of velocity (`force_misfit_cov`), now widens its 1σ where it exceeds the model's:
    // 96.8 % (the road model's 98.8 %, RMS 1σ 4.36°; `ATT_TOGGLES=134217728`: as before).
    let (mut n, mut within) = (0, 0);
    let mut e2 = 0.0;
    for seed in 21..=30 {
        let s = truth_run(TruthKind::Seaway, seed, Some(TruthGnss::hz(5.0)));
        let (k, e, sg, w) = s.undecided_any_line();
        println!("seaway seed {seed}, GNSS 5 Hz, undecided: {k} samples, RMS {e:.2}°, RMS 1σ {sg:.2}°, within 2σ {:.1} %", 100.0 * w);
        n += k;
        within += (w * k as f64).round() as usize;
        e2 += e * e * k as f64;
    }
    assert!(n > 1000, "{n} undecided samples");
    let share = within as f64 / n as f64;
    let rms_deg = (e2 / n as f64).sqrt();
    assert!(share >= 0.93, "undecided within 2σ {:.1} %", 100.0 * share);
    assert!(rms_deg <= 4.0, "undecided RMS {rms_deg:.2}°");
}

#[test]
fn without_gnss_an_undecided_hull_that_rotates_is_served_as_plain_before_its_swing_turns_back() {
    // Truth-model seaways 21, 22 and 29 (tuning seeds), no GNSS: the road model without a velocity carried its
    // tilt through the first seconds of waves, 20-38° off at 5 s, until the swing first turned back and the
    // plain served; mixing the plain in at half weight where the rate tests said a rotation before that left
    // 2.077° RMS pooled, the largest error 21.6° (plain 1.943°). The rate tests alone now serve the plain:
    // measured = plain, the largest error 10.3° (the plain's). Seed 24's hull looked still for 0.04 s at
    // 0.81 s, which decided its kind (land) and let the road model serve 5-10.9 s at 5.8° RMS (plain 1.5°);
    // a stop decides it only once it has lasted as long as the still blocks' must (`ATT_TOGGLES=1073741824`:
    // both as before).
    let (mut e2, mut p2, mut n) = (0.0, 0.0, 0usize);
    let (mut max_deg, mut plain_max_deg) = (0f64, 0f64);
    for seed in [21, 22, 29] {
        let s = truth_run(TruthKind::Seaway, seed, None);
        e2 += s.moving.iter().map(|e| e * e).sum::<f64>();
        p2 += s.plain_moving.iter().map(|e| e * e).sum::<f64>();
        n += s.moving.len();
        max_deg = max_deg.max(s.moving.iter().fold(0f64, |a, e| a.max(e.abs())));
        plain_max_deg = plain_max_deg.max(s.plain_moving.iter().fold(0f64, |a, e| a.max(e.abs())));
    }
    let (rms_deg, plain_deg) = ((e2 / n as f64).sqrt(), (p2 / n as f64).sqrt());
    println!(
        "{rms_deg:.3}° RMS (plain {plain_deg:.3}°), max {max_deg:.2}° (plain {plain_max_deg:.2}°)"
    );
    assert!(
        rms_deg <= 1.005 * plain_deg,
        "{rms_deg:.3}° against plain {plain_deg:.3}°"
    );
    assert!(
        max_deg <= plain_max_deg + 0.5,
        "at most {max_deg:.2}° against the plain's {plain_max_deg:.2}°"
    );
    let s = truth_run(TruthKind::Seaway, 24, None);
    println!("seaway seed 24, no GNSS: {}", s.line());
    assert!(
        !s.undecided_any.is_empty() && s.undecided_any.first().is_some_and(|u| u.0 < 5.1),
        "seed 24 undecided from the score's start: {:?}",
        s.undecided_any.first()
    );
}

#[test]
fn a_land_drive_with_a_poor_receiver_started_moving_mixes_no_vibration_into_its_heading() {
    // The truth model's road seed 22 (a tuning seed) started at 30 s, a poor receiver (1 Hz, 0.2 s late, 0.3 s
    // off, 0.3 m/s): in the swell's first seconds a turn swings as a hull's does and the NIS is high, so the
    // plain tilt compensation is mixed in for a while. Each sample's own accelerometer made the heading jump by
    // 5.4° from one sample to the next (1.1° without the mix); low-passed over 0.05 s, 1.1°. Its moving RMS
    // stays as without the mix (2.65°); 2.95° with the compliance's centripetal input (`ATT_TOGGLES=33554432`:
    // 2.65°), which lowers the poor receiver's roads pooled (21-30 from 30 s 3.056 → 2.770°, 1-6 3.024 → 2.798°).
    let gnss = TruthGnss {
        rate_hz: 1.0,
        latency_s: 0.2,
        offset_s: 0.3,
        noise_mps: 0.3,
    };
    let s = truth_run_from(TruthKind::Road, 22, Some(gnss), TruthArms::NONE, 30.0);
    assert_eq!(s.seaway, 0);
    assert!(s.max_step <= 2.0, "largest step {:.2}°", s.max_step);
    assert!(rms(&s.moving) <= 3.0, "{:.3}°", rms(&s.moving));
}

#[test]
fn a_roads_antenna_height_is_left_at_its_prior_where_no_fix_sees_it() {
    // The truth model's road (tuning seeds 1-2, GNSS 5 Hz, the antenna at the module: truth r = 0). Its
    // pitch and roll rates (0.3°/s RMS) move a fix by millimetres per metre of `r_z`, so the fixes cannot
    // tell it; before, the other states' corrections carried it to +1.5 ± 0.8 and +2.0 ± 0.9 m (beyond 1σ,
    // confidently wrong). Now it stays within its 1σ of the truth; x and y, which the turns see, are still
    // estimated (1σ ≤ 0.2 m, within 3σ of the truth; they were within 0.3 m until the compliance's input
    // became the centripetal acceleration: seed 1's r_x now ends −0.38 ± 0.16 m, was −0.17 ± 0.15 m).
    for seed in [1, 2] {
        let s = truth_run(TruthKind::Road, seed, Some(TruthGnss::hz(5.0)));
        let (_, r, sr) = *s.antenna.last().unwrap();
        assert!(
            r.z.abs() <= sr.z,
            "seed {seed}: r_z {:.2} ± {:.2} m",
            r.z,
            sr.z
        );
        for i in 0..2 {
            assert!(
                r[i].abs() <= 3.0 * sr[i] && sr[i] <= 0.2,
                "seed {seed}: {r} ± {sr}"
            );
        }
        assert!(rms(&s.moving) <= 0.8, "seed {seed}: {:.3}°", rms(&s.moving));
    }
}

#[test]
fn an_antenna_declared_at_the_module_is_held_there_through_a_drive() {
    // `installation.antenna_at_module`: 90 s of a car with GNSS 5 Hz leave the lever at zero with no 1σ and
    // never called an estimate; the same drive not declared moves the estimate off its prior.
    let d = drive(DriveSpec::car(2));
    let fixes = gnss(&d, 5.0, 0.05, -0.08, 2);
    let run = |antenna_m: Option<Vector3<f64>>| {
        let mut est = AttitudeEstimator::new(AttitudeSettings {
            antenna_m,
            ..settings()
        })
        .unwrap();
        let mut fi = 0;
        for s in d.samples.iter().take(9000) {
            while fi < fixes.len() && fixes[fi].t_s <= s.t_s {
                est.push_fix(fixes[fi]);
                fi += 1;
            }
            est.push_sample(*s).unwrap();
        }
        est
    };
    let at_module = run(Some(Vector3::zeros()));
    assert!(
        at_module.fix_counts().used > 100,
        "{:?}",
        at_module.fix_counts()
    );
    assert_eq!(at_module.antenna_m(), (Vector3::zeros(), Vector3::zeros()));
    assert!(!at_module.antenna_estimated());
    let not_declared = run(None);
    assert!(not_declared.antenna_estimated());
    let (_, sigma) = not_declared.antenna_m();
    assert!(sigma.x < ANTENNA_PRIOR_SIGMA_M * 0.9, "{sigma}");
}

#[test]
fn only_an_antenna_the_model_estimates_is_called_an_estimate() {
    // A declared boat's marine model takes the antenna at the module: its `antenna_m()` is the prior (0 ± 2 m),
    // which `apply` and the service printed as "estimated, not declared".
    let land = AttitudeEstimator::new(AttitudeSettings::road_vehicle(G)).unwrap();
    assert!(land.antenna_estimated());
    let boat = AttitudeEstimator::new(AttitudeSettings {
        vehicle: VehicleModel::Boat,
        ..AttitudeSettings::road_vehicle(G)
    })
    .unwrap();
    assert!(!boat.antenna_estimated());
    // Nor an undeclared hull once its seaway is latched: its road model's lever is not what serves.
    let mut hull = AttitudeEstimator::new(AttitudeSettings::road_vehicle(G)).unwrap();
    hull.seaway = true;
    assert!(!hull.antenna_estimated());
    let declared = AttitudeEstimator::new(AttitudeSettings {
        antenna_m: Some(Vector3::new(-1.0, 0.0, -1.5)),
        ..AttitudeSettings::road_vehicle(G)
    })
    .unwrap();
    assert!(!declared.antenna_estimated());
    // Declared at the module: held there (1σ 0), not estimated; a zero arm was "not declared" before.
    let at_module = AttitudeEstimator::new(AttitudeSettings {
        antenna_m: Some(Vector3::zeros()),
        ..AttitudeSettings::road_vehicle(G)
    })
    .unwrap();
    assert!(!at_module.antenna_estimated());
    assert_eq!(at_module.antenna_m(), (Vector3::zeros(), Vector3::zeros()));
    let not_declared = AttitudeEstimator::new(AttitudeSettings::road_vehicle(G)).unwrap();
    assert!(not_declared.antenna_estimated());
    assert!(not_declared.antenna_m().1.min() > 0.0);
}

/// On the truth model's roads with GNSS the compliance `K` is learnt against the vehicle's acceleration (the
/// centripetal across the way), so a fast corner's roll is served: every moving sample's roll within 2.5° of
/// the truth's and its heading within 5°. Before (the tangent specific force as the input, which holds
/// gravity's share of the road down's own error): seed 24's `K₂₂` went to −0.061 rad/(m/s²) on its straights
/// (−1/g would be the plain tilt compensation; the truth's lean is −0.0087) and its corner at 151-155 s was
/// served 6° of roll off, 10.8° of heading; seed 26 2.7° and 5.2°, seed 30 5.5° and 10.1°.
#[test]
fn with_gnss_a_fast_corners_roll_is_served() {
    let k_true = crate::truth::drive::DriveParams::default()
        .compliance_deg_per_mps2
        .to_radians();
    for seed in [21, 24, 26, 30] {
        let s = truth_run(TruthKind::Road, seed, Some(TruthGnss::hz(5.0)));
        let k = s.compliance;
        let worst = |x: &[f64]| x.iter().fold(0.0f64, |m, e| m.max(e.abs()));
        let (roll, heading) = (worst(&s.moving_roll), worst(&s.moving));
        println!(
            "seed {seed}: K {:.4} {:.4} {:.4} {:.4} rad/(m/s²) (the truth's lean −{k_true:.4}); roll off by {:.3}° RMS, at most {roll:.2}°; heading {:.3}° RMS, at most {heading:.2}°",
            k[(0, 0)],
            k[(0, 1)],
            k[(1, 0)],
            k[(1, 1)],
            rms(&s.moving_roll),
            rms(&s.moving),
        );
        assert!(roll < 2.5, "seed {seed}: roll off by {roll:.2}°");
        assert!(heading < 5.0, "seed {seed}: heading off by {heading:.2}°");
    }
}

#[test]
fn with_a_poor_receiver_a_land_drive_is_no_worse_than_without_gnss_and_its_sigma_covers() {
    // The truth model's roads 3, 25 and 28 (tuning seeds) started at 30 s, a poor receiver (1 Hz, 0.2 s late,
    // 0.3 s off its stamps, 0.3 m/s of noise against the 0.08 m/s declared). Its fixes taken as exact, a
    // quarter of them fell outside the χ² gate, the time offset and the antenna's offset ended confidently
    // wrong, and the heading was worse with GNSS than without: 3.24 / 2.91 / 3.30° against 2.12 / 1.69 /
    // 1.84°, within 2σ 91.0 / 87.6 / 92.8 % (`ATT_TOGGLES=2147483648`). The fixes taken with the noise
    // their innovations show: 1.77 / 1.55 / 1.57°, 97.8 / 99.0 / 99.5 %; with the climb's noise from the same
    // once the kind is decided (the receiver's noise is not the vehicle leaving its floor: the climb was
    // refused) 1.82 / 1.58 / 1.48°, 98.1 / 99.0 / 99.9 %.
    let gnss = TruthGnss {
        rate_hz: 1.0,
        latency_s: 0.2,
        offset_s: 0.3,
        noise_mps: 0.3,
    };
    for seed in [3, 25, 28] {
        let aided = truth_run_from(TruthKind::Road, seed, Some(gnss), TruthArms::NONE, 30.0);
        let unaided = truth_run_from(TruthKind::Road, seed, None, TruthArms::NONE, 30.0);
        println!(
            "road seed {seed} from 30 s, poor receiver: {}; without GNSS {:.3}°",
            aided.line(),
            rms(&unaided.moving)
        );
        assert_eq!(aided.seaway, 0, "seed {seed}");
        assert!(
            rms(&aided.moving) <= rms(&unaided.moving),
            "seed {seed}: {:.3}° with GNSS against {:.3}° without",
            rms(&aided.moving),
            rms(&unaided.moving)
        );
        assert!(
            aided.within_2sigma() >= 0.9,
            "seed {seed}: within 2σ {:.1} %",
            100.0 * aided.within_2sigma()
        );
        let ratio = aided.still_sigma_ratio();
        assert!(ratio <= 2.0, "seed {seed}: σ/err at rest {ratio:.2}");
    }
}

/// A hull in a weak swell (seeded, independent of the truth model): rolling `roll_deg` and pitching half that
/// at a period of `period_s` (each the sum of two components of random phase, ±10 % in period), yawing 1°,
/// heaving 0.3 m/s² and surging 0.1 m/s² with the waves, vibration 0.05 m/s² and 0.05 µT per axis, heading
/// `heading_deg` at a 65° dip, 100 Hz. Without GNSS, not declared: per moving sample from 5 s to `until_s`, the
/// estimator's and the plain tilt compensation's heading errors, and how many samples the undecided swing
/// served as plain.
fn weak_swell_without_gnss(
    seed: u64,
    heading_deg: f64,
    roll_deg: f64,
    period_s: f64,
    until_s: f64,
) -> (Vec<f64>, Vec<f64>, usize) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let tau = std::f64::consts::TAU;
    let mut wave = |amplitude: f64, period: f64| {
        let parts: Vec<(f64, f64, f64)> = [0.7, 0.3]
            .iter()
            .map(|share| {
                (
                    amplitude * share,
                    tau / (period * rng.random_range(0.9..1.1)),
                    rng.random_range(0.0..tau),
                )
            })
            .collect();
        move |t: f64| {
            parts
                .iter()
                .map(|(a, w, p)| a * (w * t + p).sin())
                .sum::<f64>()
        }
    };
    let roll = wave(roll_deg, period_s);
    let pitch = wave(roll_deg / 2.0, 0.8 * period_s);
    let yaw = wave(1.0, period_s);
    let heave = wave(0.3, period_s);
    let surge = wave(0.1, period_s);
    let noise = Normal::new(0.0, 1.0).unwrap();
    let m_ned = field_ned(FIELD_UT, DIP_DEG);
    let mut est = AttitudeEstimator::new(settings()).unwrap();
    let (mut errs, mut plain_errs, mut served) = (Vec::new(), Vec::new(), 0usize);
    let mut t = 0.0;
    while t < until_s {
        let h = heading_deg + yaw(t);
        let c = body_from_ned(h, pitch(t), roll(t));
        let course = heading_deg.to_radians();
        let a_n = Vector3::new(course.cos() * surge(t), course.sin() * surge(t), heave(t));
        let f = c * (a_n - Vector3::new(0.0, 0.0, G))
            + Vector3::from_fn(|_, _| 0.05 * noise.sample(&mut rng));
        let m = c * m_ned + Vector3::from_fn(|_, _| 0.05 * noise.sample(&mut rng));
        let out = est
            .push_sample(AttitudeSample {
                t_s: t,
                accel_mps2: f,
                field: m,
            })
            .unwrap();
        if t >= 5.0 {
            errs.push(heading_difference_deg(out.heading_deg, h));
            let plain = crate::heading::attitude(&f, &m).unwrap();
            plain_errs.push(heading_difference_deg(plain.heading_deg, h));
            served += usize::from(est.undecided_swing());
        }
        t += 0.01;
    }
    (errs, plain_errs, served)
}

#[test]
fn without_gnss_a_weak_swell_under_the_rate_tests_is_served_as_plain() {
    // A hull rolling 4° at 8 s (its field's elevation turning at 1.3-2.3°/s RMS, under the swell's 3°/s rate
    // tests): before, the road model served it until the swing's correlation latched at 22 s, carrying a tilt
    // the waves kept moving (truth-model seaway seed 23 without GNSS: 4.38° RMS over 5-22.7 s against the
    // plain's 1.8°). What the field leaves of the down's swing (along the field, or across its plane: a hull
    // heading along the meridian) says the rotation whatever its size, and the plain serves. Seeds 1-3 at
    // three headings, 5-20 s (before the 22 s latch): measured 2.044° RMS, served as plain from 5.7 s (95.2 %;
    // before it the road model's, the rigid swing's statistics needing 5 s), plain 0.863°; before 5.885°, 0 %
    // (`ATT_TOGGLES=268435456`); without the cross pair heading 20° was served 0-55 % (3.83°).
    let (mut e2, mut p2, mut n, mut served) = (0.0, 0.0, 0usize, 0usize);
    for seed in 1..=3u64 {
        for heading_deg in [20.0, 130.0, 250.0] {
            let (errs, plain, k) = weak_swell_without_gnss(seed, heading_deg, 4.0, 8.0, 20.0);
            println!(
                "seed {seed} heading {heading_deg}°: {:.3}° (plain {:.3}°), served {:.1} %",
                rms(&errs),
                rms(&plain),
                100.0 * k as f64 / errs.len() as f64
            );
            e2 += errs.iter().map(|e| e * e).sum::<f64>();
            p2 += plain.iter().map(|e| e * e).sum::<f64>();
            n += errs.len();
            served += k;
        }
    }
    let (rms_deg, plain_deg) = ((e2 / n as f64).sqrt(), (p2 / n as f64).sqrt());
    let share = served as f64 / n as f64;
    println!(
        "weak swell 5-20 s: {rms_deg:.3}° RMS (plain {plain_deg:.3}°), served as plain {:.1} %",
        100.0 * share
    );
    assert!(share >= 0.9, "served as plain on {:.1} %", 100.0 * share);
    assert!(
        rms_deg <= 3.0 * plain_deg,
        "{rms_deg:.3}° against plain {plain_deg:.3}°"
    );
}

#[test]
fn without_gnss_a_car_started_while_moving_is_not_served_as_a_swell() {
    // The seeded synthetic car (accelerations, braking, corners, slopes, the body's pitch and roll with the
    // acceleration), the estimator started while it moves, no GNSS: its accelerometer turns with its speed
    // changes and corners, which the field does not follow, so its swing is never rigid and the undecided
    // swing does not serve it as plain for that (the plain tilt compensation is 5-17° off on such drives).
    // (The rate tests do, for 11 samples of seed 2 started at 45 s.)
    for seed in 1..=4u64 {
        let d = drive(DriveSpec::car(seed));
        for start_s in [20.0, 45.0, 70.0] {
            let mut est = AttitudeEstimator::new(settings()).unwrap();
            let mut served = 0usize;
            let mut seen = 0usize;
            for (s, &moving) in d.samples.iter().zip(&d.moving) {
                if s.t_s < start_s {
                    continue;
                }
                est.push_sample(*s).unwrap();
                if est.kind_undecided() && moving {
                    seen += 1;
                    served += usize::from(est.swell.rigid_swing());
                }
            }
            println!(
                "car seed {seed} from {start_s} s: {served} of {seen} undecided moving samples rigid"
            );
            assert_eq!(served, 0, "seed {seed} from {start_s} s");
        }
    }
}

/// Another drive's GNSS file on the same clock was taken, and the heading it aided was far worse than none
/// (qa5: moving 6.6° against 2.4° unaided): its fixes say moving where this drive stops. Most of the fixes
/// that come while the accelerometer says the module stands still say it moved: foreign; this drive's own
/// fixes (any rate) are not.
#[test]
fn another_drives_fixes_say_moving_at_this_drives_stops() {
    for seed in [1, 2] {
        let d = drive(DriveSpec::car(seed));
        let other = drive(DriveSpec::car(seed + 100));
        for rate_hz in [5.0, 1.0] {
            let own = run(&d, &gnss(&d, rate_hz, 0.05, 0.0, seed), settings()).1;
            let c = own.fix_counts();
            println!(
                "seed {seed}, {rate_hz} Hz own: {} of {} at rest moving",
                c.moving_at_rest, c.at_rest
            );
            assert!(c.at_rest >= FixCounts::MIN_AT_REST, "seed {seed}: {c:?}");
            assert!(!c.foreign(), "seed {seed}, {rate_hz} Hz own fixes: {c:?}");
            // The other drive's fixes, on this drive's clock, all said moving (a drive that never stops).
            let cruising: Vec<GnssFix> = gnss(&other, rate_hz, 0.05, 0.0, seed)
                .into_iter()
                .map(|f| GnssFix {
                    speed_mps: f.speed_mps.max(8.0),
                    track_deg: f.track_deg.or(Some(0.0)),
                    ..f
                })
                .collect();
            let c = run(&d, &cruising, settings()).1.fix_counts();
            println!(
                "seed {seed}, {rate_hz} Hz foreign: {} of {} at rest moving",
                c.moving_at_rest, c.at_rest
            );
            assert!(
                c.foreign(),
                "seed {seed}, {rate_hz} Hz another drive's fixes: {c:?}"
            );
        }
    }
}

/// A straight drive without GNSS: standing, accelerating, cruising, then a long braking into a stop while
/// the road's slope changes under it (the body pitches: the field's elevation moves). The brake is applied
/// at once and the deceleration tails off to the stop, so that its end is gentle.
fn braking_into_a_stop(seed: u64) -> Drive {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xb4a7e);
    let dt = 0.02;
    let v0: f64 = rng.random_range(10.0..15.0);
    let (stand, accel_s, cruise_s) = (6.0, 10.0, rng.random_range(15.0..25.0));
    let brake_s: f64 = rng.random_range(14.0..22.0);
    let t_brake = stand + accel_s + cruise_s;
    let end = t_brake + brake_s + 6.0;
    let yaw = rng.random_range(0.0..std::f64::consts::TAU);
    let slope = 4f64.to_radians();
    let (p0, p1) = (
        rng.random_range(-slope..slope),
        rng.random_range(-slope..slope),
    );
    let (b0, b1) = (
        rng.random_range(-slope..slope) * 0.5,
        rng.random_range(-slope..slope) * 0.5,
    );
    let smooth = |u: f64| {
        let u = u.clamp(0.0, 1.0);
        u * u * (3.0 - 2.0 * u)
    };
    // Speed, and the road's pitch and bank (moving from (p0, b0) to (p1, b1) over the braking).
    let state = |t: f64| -> (f64, f64, f64) {
        let v = if t < stand {
            0.0
        } else if t < stand + accel_s {
            v0 * smooth((t - stand) / accel_s)
        } else if t < t_brake {
            v0
        } else {
            // (1 − u)^1.5: the brake is applied at once (a deceleration of 1.5·v0/T), which then tails off
            // as the square root of what is left, to none at the stop.
            let u = ((t - t_brake) / brake_s).clamp(0.0, 1.0);
            v0 * (1.0 - u).powf(1.5)
        };
        let s = smooth((t - t_brake) / brake_s);
        (v, p0 + (p1 - p0) * s, b0 + (b1 - b0) * s)
    };
    let noise = Normal::new(0.0, 1.0).unwrap();
    let m_ned = field_ned(FIELD_UT, DIP_DEG);
    let vel = |t: f64| {
        let (v, pitch, _) = state(t);
        Vector3::new(
            v * pitch.cos() * yaw.cos(),
            v * pitch.cos() * yaw.sin(),
            -v * pitch.sin(),
        )
    };
    let n = (end / dt) as usize;
    let mut d = Drive {
        samples: Vec::with_capacity(n),
        truth: Vec::with_capacity(n),
        moving: Vec::with_capacity(n),
        vel: Vec::with_capacity(n),
        road: Vec::with_capacity(n),
    };
    let mut body = 0.0;
    for i in 0..n {
        let t = i as f64 * dt;
        let (v, road_pitch, road_bank) = state(t);
        let h = 1e-3;
        let a_n = (vel(t + h) - vel(t - h)) / (2.0 * h);
        let a_long = (state(t + h).0 - state(t - h).0) / (2.0 * h);
        body += (0.5f64.to_radians() * a_long - body) * (dt / (0.25 + dt));
        let pitch = road_pitch + body;
        let yaw_deg = wrap_360(yaw.to_degrees());
        let c = body_from_ned(yaw_deg, pitch.to_degrees(), road_bank.to_degrees());
        let moving = v > 0.01;
        let vib = if moving { 0.1 } else { 0.02 };
        let f = c * (a_n - Vector3::new(0.0, 0.0, G))
            + Vector3::from_fn(|_, _| vib * noise.sample(&mut rng));
        let m = c * m_ned + Vector3::from_fn(|_, _| 0.05 * noise.sample(&mut rng));
        d.samples.push(AttitudeSample {
            t_s: t,
            accel_mps2: f,
            field: m,
        });
        d.truth
            .push((yaw_deg, pitch.to_degrees(), road_bank.to_degrees()));
        d.moving.push(moving);
        d.vel.push(vel(t));
        d.road.push((road_pitch, road_bank));
    }
    d
}

#[test]
fn without_gnss_the_end_of_a_long_braking_is_not_taken_for_a_tilt() {
    // Seeds 1-8 (the test's own drives). The braking's last 4 s (its deceleration fading) and the stop's
    // first second. Measured: before the hold's tail, max 6.87°, 64.2 % within 2σ; with it 6.66°, 74.4 %
    // (what is left: seed 1, whose braking's onset is not held, the quiet blocks taking it from its start).
    let mut worst: f64 = 0.0;
    let (mut inside, mut count) = (0usize, 0usize);
    for seed in 1..=8 {
        let d = braking_into_a_stop(seed);
        let mut est = AttitudeEstimator::new(settings()).unwrap();
        let stop_t = d
            .moving
            .iter()
            .rposition(|&m| m)
            .map_or(0.0, |i| d.samples[i].t_s);
        let mut e_max: f64 = 0.0;
        for (i, s) in d.samples.iter().enumerate() {
            let out = est.push_sample(*s).unwrap();
            if s.t_s < stop_t - 4.0 || s.t_s > stop_t + 1.0 {
                continue;
            }
            let e = heading_difference_deg(out.heading_deg, d.truth[i].0);
            if std::env::var("ATT_DEBUG_BRAKE").is_ok() && (i % 10 == 0) {
                println!(
                    "seed {seed} {:.2} ({:+.2} s): {e:+.2}° σ {:.2}° {:?} pitch {:.2}/{:.2}",
                    s.t_s,
                    s.t_s - stop_t,
                    out.heading_sigma_deg,
                    out.quality,
                    out.pitch_deg,
                    d.truth[i].1
                );
            }
            e_max = e_max.max(e.abs());
            count += 1;
            if e.abs() <= 2.0 * out.heading_sigma_deg.max(0.5) {
                inside += 1;
            }
        }
        println!("seed {seed}: the braking's end, max {e_max:.2}°");
        worst = worst.max(e_max);
    }
    let share = inside as f64 / count as f64;
    println!("worst {worst:.2}°, within 2σ {:.1} %", 100.0 * share);
    assert!(worst < 8.0, "the braking's end {worst:.2}° off");
    assert!(share >= 0.7, "within 2σ {:.1} %", 100.0 * share);
}

/// A car whose own iron was never swung (hard iron 10.6 µT in body axes, as scenarios/vehicle.toml's, on a
/// 48.5 µT field at 62° of dip) driven without GNSS to 40 stops of 2-4 s at random headings on slopes up to
/// ±5°, a 3 s turn with braking and cornering (2.5 m/s²) between them: never a seaway (qa6: `compassd run` on
/// that scenario said `seaway` on 23 % of its lines). The iron moves the apparent dip with the heading (the
/// filter's still blocks, which need it within 1°, never came, so no stop was seen) and each yaw moves the
/// field's elevation in body axes as a hull's roll does; the output's stops now count.
#[test]
fn an_unswung_car_stopping_at_random_headings_without_gnss_is_not_a_hull() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let rate_hz = 50.0;
    let dt = 1.0 / rate_hz;
    let hard_iron_ut = Vector3::new(8.0, -6.0, 3.5);
    let m_ned = field_ned(48.5, 62.0);
    let vib = Normal::new(0.0, 0.08).unwrap();
    let mag_noise = Normal::new(0.0, 0.05).unwrap();
    let station = |rng: &mut ChaCha8Rng| {
        (
            rng.random_range(0.0..360.0),
            rng.random_range(-5.0..5.0),
            rng.random_range(-4.0..4.0),
            rng.random_range(2.0..4.0),
        )
    };
    let mut settings = settings();
    settings.dip_deg = Some(62.0);
    settings.field_ut = Some(48.5);
    let mut est = AttitudeEstimator::new(settings).unwrap();
    let mut t = 0.0;
    let mut from: (f64, f64, f64, f64) = station(&mut rng);
    let (mut seaway, mut n) = (0usize, 0usize);
    let mut push =
        |t: f64, ypr: (f64, f64, f64), a_body: Vector3<f64>, moving: bool, rng: &mut ChaCha8Rng| {
            let c = body_from_ned(ypr.0, ypr.1, ypr.2);
            let noise = if moving { 1.0 } else { 0.1 };
            let f = c * Vector3::new(0.0, 0.0, -G)
                + a_body
                + Vector3::from_fn(|_, _| vib.sample(rng) * noise);
            let m = c * m_ned + hard_iron_ut + Vector3::from_fn(|_, _| mag_noise.sample(rng));
            let out = est
                .push_sample(AttitudeSample {
                    t_s: t,
                    accel_mps2: f,
                    field: m,
                })
                .unwrap();
            n += 1;
            if matches!(
                out.quality,
                AttitudeQuality::Seaway | AttitudeQuality::SeawayGnss
            ) {
                seaway += 1;
            }
        };
    for _ in 0..40 {
        let (yaw0, pitch0, roll0, still_s) = from;
        let end = t + still_s;
        while t < end {
            push(t, (yaw0, pitch0, roll0), Vector3::zeros(), false, &mut rng);
            t += dt;
        }
        let to = station(&mut rng);
        let turn = (to.0 - yaw0 + 540.0) % 360.0 - 180.0;
        let brake_or_corner = rng.random_range(0.0..std::f64::consts::TAU);
        let move_s = 3.0;
        let start = t;
        while t < start + move_s {
            let u = (t - start) / move_s;
            let s = u * u * (3.0 - 2.0 * u);
            let ypr = (
                yaw0 + turn * s,
                pitch0 + (to.1 - pitch0) * s,
                roll0 + (to.2 - roll0) * s,
            );
            let a = 2.5 * (std::f64::consts::PI * u).sin();
            let a_body = Vector3::new(a * brake_or_corner.cos(), a * brake_or_corner.sin(), 0.0);
            push(t, ypr, a_body, true, &mut rng);
            t += dt;
        }
        from = to;
    }
    assert_eq!(seaway, 0, "{seaway} of {n} samples seaway");
}
