//! A boat in a seaway: course changes and speed changes at 2-8 m/s, rolling and pitching at wave periods of
//! 4-10 s, heaving and surging on the waves' orbits, and the module on a lever arm above the centre of
//! rotation (a mast or a wheelhouse), so the accelerometer sees the orbital acceleration and the tangential and
//! centripetal terms of the rolling.
//!
//! The reference point (the centre of rotation, where the GNSS antenna is taken to be) follows the course and
//! the orbits; its velocity is what a receiver reports. The module's acceleration adds the lever arm's
//! `d²(R_nb·r_b)/dt²`, differentiated numerically from the closed-form attitude.

use std::f64::consts::TAU;

use nalgebra::{Matrix3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::vehicle::{Channel, Pulse, VehicleState, MOVING_ACCEL_MPS2, MOVING_SPEED_MPS};
use compassd_model::frame::body_from_ned;

/// Step of the course grid (position of the cruise), s.
const GRID_S: f64 = 0.05;

/// The seaway's parameters; the per-seed draws are uniform within them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SeawayParams {
    /// Length, s.
    pub duration_s: f64,
    /// Lowest speed through the water, m/s.
    pub min_speed_mps: f64,
    /// Highest speed, m/s.
    pub max_speed_mps: f64,
    /// Highest rate of a course change, °/s.
    pub max_turn_rate_deg_s: f64,
    /// Roll amplitude: drawn within 5° and this, degrees.
    pub max_roll_deg: f64,
    /// Pitch amplitude: drawn within 3° and this, degrees.
    pub max_pitch_deg: f64,
    /// Shortest dominant wave (encounter) period, s.
    pub min_period_s: f64,
    /// Longest dominant wave period, s.
    pub max_period_s: f64,
    /// Radius of the waves' orbits at the surface (half the wave height), m.
    pub orbit_m: f64,
    /// Where the module is from the centre of rotation, body axes (x forward, y starboard, z down), m.
    pub lever_arm_m: [f64; 3],
    /// Hull and engine vibration on the accelerometer, m/s² RMS per axis.
    pub vibration_mps2: f64,
}

impl Default for SeawayParams {
    fn default() -> Self {
        Self {
            duration_s: 300.0,
            min_speed_mps: 2.0,
            max_speed_mps: 8.0,
            max_turn_rate_deg_s: 6.0,
            max_roll_deg: 15.0,
            max_pitch_deg: 8.0,
            min_period_s: 4.0,
            max_period_s: 10.0,
            orbit_m: 0.6,
            lever_arm_m: [1.0, 0.0, -2.5],
            vibration_mps2: 0.08,
        }
    }
}

impl SeawayParams {
    /// What is wrong with these parameters, if anything.
    pub fn invalid(&self) -> Option<&'static str> {
        let all = [
            self.duration_s,
            self.min_speed_mps,
            self.max_speed_mps,
            self.max_turn_rate_deg_s,
            self.max_roll_deg,
            self.max_pitch_deg,
            self.min_period_s,
            self.max_period_s,
            self.orbit_m,
            self.vibration_mps2,
        ];
        if all.iter().any(|v| !v.is_finite() || *v < 0.0)
            || self
                .lever_arm_m
                .iter()
                .any(|v| !v.is_finite() || v.abs() > 50.0)
        {
            return Some(
                "every seaway parameter must be a finite number ≥ 0 (the lever arm within ±50 m)",
            );
        }
        if !(self.duration_s > 0.0 && self.duration_s <= 36_000.0) {
            return Some("the duration must be within 0-36000 s");
        }
        if !(self.min_speed_mps >= 0.5 && self.min_speed_mps <= self.max_speed_mps)
            || self.max_speed_mps > 30.0
        {
            return Some("the speeds must be 0.5 ≤ min ≤ max ≤ 30 m/s");
        }
        if !(self.max_turn_rate_deg_s >= 0.5 && self.max_turn_rate_deg_s <= 30.0) {
            return Some("the turn rate must be within 0.5-30 °/s");
        }
        if self.max_roll_deg > 40.0 || self.max_pitch_deg > 20.0 {
            return Some("the roll must be ≤ 40° and the pitch ≤ 20°");
        }
        if !(self.min_period_s >= 1.0 && self.min_period_s <= self.max_period_s)
            || self.max_period_s > 30.0
        {
            return Some("the wave periods must be 1 ≤ min ≤ max ≤ 30 s");
        }
        if self.orbit_m > 5.0 || self.vibration_mps2 > 5.0 {
            return Some("the orbit must be ≤ 5 m and the vibration ≤ 5 m/s²");
        }
        None
    }
}

/// `amplitude·sin(ω t + φ)` summed over components.
#[derive(Debug, Clone, PartialEq)]
struct Waves {
    /// (amplitude, ω rad/s, φ rad)
    terms: Vec<(f64, f64, f64)>,
}

impl Waves {
    /// Three components around the dominant period, amplitudes summing to `amplitude`.
    fn random(rng: &mut ChaCha8Rng, amplitude: f64, period_s: f64) -> Self {
        let w: [f64; 3] = [1.0, rng.random_range(0.2..0.5), rng.random_range(0.1..0.3)];
        let sum: f64 = w.iter().sum();
        let terms = (0..3)
            .map(|i| {
                let period = period_s * rng.random_range(0.85..1.15);
                (
                    amplitude * w[i] / sum,
                    TAU / period,
                    rng.random_range(0.0..TAU),
                )
            })
            .collect();
        Self { terms }
    }

    fn value(&self, t: f64) -> f64 {
        self.terms
            .iter()
            .map(|(a, w, p)| a * (w * t + p).sin())
            .sum()
    }

    fn rate(&self, t: f64) -> f64 {
        self.terms
            .iter()
            .map(|(a, w, p)| a * w * (w * t + p).cos())
            .sum()
    }

    fn accel(&self, t: f64) -> f64 {
        self.terms
            .iter()
            .map(|(a, w, p)| -a * w * w * (w * t + p).sin())
            .sum()
    }
}

/// A boat's motion drawn from a seed.
#[derive(Debug, Clone, PartialEq)]
pub struct Seaway {
    params: SeawayParams,
    speed: Channel,
    course: Channel,
    roll: Waves,
    pitch: Waves,
    yaw: Waves,
    /// Orbit: surge along the wave direction and heave (the same phases, a quarter period apart).
    orbit: Waves,
    wave_dir_rad: f64,
    duration_s: f64,
    /// Cruise position (north, east) on the grid, m.
    grid: Vec<[f64; 2]>,
}

impl Seaway {
    /// A seaway drawn from `seed`, starting on `initial_course_deg`.
    pub fn new(params: SeawayParams, seed: u64, initial_course_deg: f64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5ea0_5ea0_b0a7_0001);
        let range = |rng: &mut ChaCha8Rng, lo: f64, hi: f64| {
            if hi > lo {
                rng.random_range(lo..hi)
            } else {
                lo
            }
        };
        let period = range(&mut rng, params.min_period_s, params.max_period_s);
        let roll_deg = range(&mut rng, params.max_roll_deg.min(5.0), params.max_roll_deg);
        let pitch_deg = range(
            &mut rng,
            params.max_pitch_deg.min(3.0),
            params.max_pitch_deg,
        );
        let roll = Waves::random(&mut rng, roll_deg.to_radians(), period);
        let pitch = Waves::random(&mut rng, pitch_deg.to_radians(), period * 0.8);
        let yaw = Waves::random(&mut rng, 2.0_f64.to_radians(), period);
        let orbit = Waves::random(&mut rng, params.orbit_m, period);
        let wave_dir_rad = rng.random_range(0.0..TAU);
        // Under way from the start: a speed step at t = 0 would be a jump, so the speed starts at its first
        // value and changes smoothly afterwards.
        let mut v = range(&mut rng, params.min_speed_mps, params.max_speed_mps);
        let mut speed = Channel::starting_at(v);
        let mut course = Channel::starting_at(initial_course_deg.to_radians());
        let mut t = range(&mut rng, 10.0, 30.0);
        while t < params.duration_s {
            if rng.random_bool(0.5) {
                let v1 = range(&mut rng, params.min_speed_mps, params.max_speed_mps);
                let a = range(&mut rng, 0.15, 0.5);
                let d = 2.0 * (v1 - v).abs() / a;
                if d > 0.0 {
                    speed.push(Pulse {
                        start_s: t,
                        duration_s: d,
                        peak: a * (v1 - v).signum(),
                    });
                    t += d;
                    v = v1;
                }
            } else {
                let angle = range(&mut rng, 20.0, 100.0).to_radians()
                    * if rng.random_bool(0.5) { 1.0 } else { -1.0 };
                let rate = range(&mut rng, 1.0, params.max_turn_rate_deg_s.max(1.0)).to_radians();
                let d = 2.0 * angle.abs() / rate;
                course.push(Pulse {
                    start_s: t,
                    duration_s: d,
                    peak: rate * angle.signum(),
                });
                t += d;
            }
            t += range(&mut rng, 15.0, 50.0);
        }
        let mut s = Self {
            params,
            speed,
            course,
            roll,
            pitch,
            yaw,
            orbit,
            wave_dir_rad,
            duration_s: params.duration_s,
            grid: Vec::new(),
        };
        let n = (s.duration_s / GRID_S).ceil() as usize + 2;
        let mut p = [0.0; 2];
        s.grid.push(p);
        for i in 1..n {
            let tm = (i as f64 - 0.5) * GRID_S;
            let (v, c) = (s.speed.integral(tm), s.course.integral(tm));
            p[0] += v * GRID_S * c.cos();
            p[1] += v * GRID_S * c.sin();
            s.grid.push(p);
        }
        s
    }

    /// How long it lasts, s.
    pub fn duration_s(&self) -> f64 {
        self.duration_s
    }

    /// The parameters it was drawn with.
    pub fn params(&self) -> &SeawayParams {
        &self.params
    }

    fn body_from_ned_at(&self, t: f64) -> Matrix3<f64> {
        let heading = self.course.integral(t) + self.yaw.value(t);
        body_from_ned(
            heading.to_degrees(),
            self.pitch.value(t).to_degrees(),
            self.roll.value(t).to_degrees(),
        )
    }

    /// The boat's state at `t` (clamped to its span).
    pub fn state_at(&self, t: f64) -> VehicleState {
        let t = t.clamp(0.0, self.duration_s);
        let x = (t / GRID_S).max(0.0);
        let i = (x.floor() as usize).min(self.grid.len().saturating_sub(2));
        let f = (x - i as f64).clamp(0.0, 1.0);
        let cruise = match (self.grid.get(i), self.grid.get(i + 1)) {
            (Some(a), Some(b)) => [a[0] + (b[0] - a[0]) * f, a[1] + (b[1] - a[1]) * f],
            _ => [0.0; 2],
        };
        let (v, c, a_x, c_rate) = (
            self.speed.integral(t),
            self.course.integral(t),
            self.speed.value(t),
            self.course.value(t),
        );
        let (sc, cc) = c.sin_cos();
        let u = Vector3::new(cc, sc, 0.0);
        let u_perp = Vector3::new(-sc, cc, 0.0);
        // The orbit: surge along the wave direction as the cosine, heave (down) as the sine of the same phase.
        let (sw, cw) = self.wave_dir_rad.sin_cos();
        let along = Vector3::new(cw, sw, 0.0);
        let orbit_pos = |k: fn(&Waves, f64) -> f64, kq: fn(&Waves, f64) -> f64| {
            along * kq(&self.orbit, t) + Vector3::z() * k(&self.orbit, t)
        };
        // Quadrature of Σ a sin(ωt+φ) is Σ a cos(ωt+φ): the surge leads the heave by a quarter period.
        let surge = |w: &Waves, t: f64| -> f64 {
            w.terms
                .iter()
                .map(|(a, om, p)| a * (om * t + p).cos())
                .sum()
        };
        let surge_rate = |w: &Waves, t: f64| -> f64 {
            w.terms
                .iter()
                .map(|(a, om, p)| -a * om * (om * t + p).sin())
                .sum()
        };
        let surge_accel = |w: &Waves, t: f64| -> f64 {
            w.terms
                .iter()
                .map(|(a, om, p)| -a * om * om * (om * t + p).cos())
                .sum()
        };
        let position = Vector3::new(cruise[0], cruise[1], 0.0) + orbit_pos(Waves::value, surge);
        let velocity = u * v + orbit_pos(Waves::rate, surge_rate);
        let accel = u * a_x + u_perp * (v * c_rate) + orbit_pos(Waves::accel, surge_accel);
        // The lever arm's acceleration, d²(R_nb·r)/dt², by a central difference of the closed-form attitude.
        let r = Vector3::from(self.params.lever_arm_m);
        let h = 1e-3;
        let arm = |t: f64| self.body_from_ned_at(t).transpose() * r;
        let lever = (arm(t + h) - 2.0 * arm(t) + arm(t - h)) / (h * h);
        VehicleState {
            t_s: t,
            position_ned_m: position,
            velocity_ned_mps: velocity,
            accel_ned_mps2: accel,
            module_accel_ned_mps2: accel + lever,
            body_from_ned: self.body_from_ned_at(t),
            moving: velocity.norm() > MOVING_SPEED_MPS || accel.norm() > MOVING_ACCEL_MPS2,
            vibration_mps2: self.params.vibration_mps2,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use compassd_model::frame::euler_deg;

    #[test]
    fn rolls_and_pitches_at_wave_periods_within_the_limits() {
        for seed in 0..4 {
            let s = Seaway::new(SeawayParams::default(), seed, 0.0);
            let (mut roll, mut pitch, mut speed_lo, mut speed_hi) =
                (0.0_f64, 0.0_f64, 99.0_f64, 0.0_f64);
            let mut crossings = 0;
            let mut last_roll = 0.0;
            let mut t = 0.0;
            while t < s.duration_s() {
                let st = s.state_at(t);
                let (_, p, r) = euler_deg(&st.body_from_ned);
                roll = roll.max(r.abs());
                pitch = pitch.max(p.abs());
                if r * last_roll < 0.0 {
                    crossings += 1;
                }
                last_roll = r;
                let v = st.velocity_ned_mps;
                let ground = (v.x.hypot(v.y) - 0.0).abs();
                speed_lo = speed_lo.min(ground);
                speed_hi = speed_hi.max(ground);
                assert!(st.moving);
                t += 0.05;
            }
            assert!((4.0..=15.0).contains(&roll), "seed {seed}: roll {roll}");
            assert!((2.5..=8.0).contains(&pitch), "seed {seed}: pitch {pitch}");
            // Two zero crossings per period of 4-10 s (±15 % on the components).
            let period = 2.0 * s.duration_s() / f64::from(crossings);
            assert!(
                (3.0..=12.0).contains(&period),
                "seed {seed}: period {period}"
            );
            assert!(
                speed_lo > 0.5 && speed_hi < 8.0 + 2.0,
                "{speed_lo} {speed_hi}"
            );
        }
    }

    #[test]
    fn the_acceleration_is_the_velocity_derivative_and_the_mast_feels_more() {
        let s = Seaway::new(SeawayParams::default(), 3, 45.0);
        let h = 1e-3;
        let (mut worst, mut lever_rms, mut n) = (0.0_f64, 0.0, 0.0);
        let mut t = 1.0;
        while t < s.duration_s() - 1.0 {
            let (a, b, c) = (s.state_at(t - h), s.state_at(t), s.state_at(t + h));
            let num = (c.velocity_ned_mps - a.velocity_ned_mps) / (2.0 * h);
            worst = worst.max((num - b.accel_ned_mps2).norm());
            lever_rms += (b.module_accel_ned_mps2 - b.accel_ned_mps2).norm_squared();
            n += 1.0;
            t += 0.31;
        }
        assert!(worst < 1e-3, "{worst}");
        // 2.7 m from the centre rolling ±5-15° at 4-10 s: tenths of a m/s².
        let lever_rms = (lever_rms / n).sqrt();
        assert!((0.05..3.0).contains(&lever_rms), "{lever_rms}");
    }
}
