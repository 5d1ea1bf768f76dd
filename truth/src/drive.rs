//! Vehicles that travel: a road drive with real manoeuvres ([`DriveParams`]) and a boat in a seaway
//! ([`SeawayParams`]), as trajectories in the local level frame (magnetic NED, metres from the start), the
//! module's readings along them through the truth model's one sensor model, and the GNSS velocity fixes a
//! receiver on the vehicle reports ([`gnss_fixes`]).
//!
//! The accelerometer reads the specific force `f_b = R_bn·(a_n − g_n)` with `g_n = (0, 0, +g)`, so level and
//! still it reads `(0, 0, −g)`; road vibration (or hull vibration) is added to it, broadband, per axis. The
//! field is the Earth's field rotated into the body plus the module's and the installation's errors (the
//! [`TruthModule`]).
//!
//! The trajectory's frame is the magnetic NED of the truth model (the heading is magnetic); a GNSS track is
//! true, so [`gnss_fixes`] adds the declination.

use std::f64::consts::TAU;

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use super::vehicle::{Channel, Pulse};
pub use super::vehicle::{VehicleState, MOVING_ACCEL_MPS2, MOVING_SPEED_MPS};
use super::{sense, MotionSettings, TruthModule, TruthSample};
use compassd_model::frame::{body_from_ned, euler_deg, field_ned};
use compassd_model::gnss::{GnssFix, TRACK_MIN_SPEED_MPS};
use compassd_model::heading::wrap_360;

/// Step of the precomputed trajectory grid (distance, position, suspension), s. Speed, heading and the
/// accelerations are closed-form at any time; only their integrals are on the grid, interpolated linearly.
const GRID_S: f64 = 0.01;
/// The length of one manoeuvre of [`DriveStyle::Cycle`], from stop to stop, s.
const CYCLE_MANOEUVRE_S: f64 = 6.0;

/// The road drive's parameters. Every speed, acceleration and time range is drawn uniformly per manoeuvre
/// from the seed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DriveParams {
    /// Length of the drive, s: manoeuvres are added until this time, then the vehicle stops (the drive ends
    /// at the end of that last stop, so it is up to about a minute longer).
    pub duration_s: f64,
    /// Cruising speeds, m/s.
    pub min_speed_mps: f64,
    /// Highest cruising speed, m/s.
    pub max_speed_mps: f64,
    /// Forward acceleration and braking peaks, m/s² (lowest).
    pub min_accel_mps2: f64,
    /// Highest forward acceleration or braking peak, m/s².
    pub max_accel_mps2: f64,
    /// Cornering: peak lateral acceleration, m/s² (lowest).
    pub min_lateral_mps2: f64,
    /// Highest lateral acceleration, m/s².
    pub max_lateral_mps2: f64,
    /// Highest yaw rate, °/s (a slow corner is limited by this rather than by the lateral acceleration).
    pub max_yaw_rate_deg_s: f64,
    /// Stops: speed 0 for this long, s (shortest).
    pub min_stop_s: f64,
    /// Longest stop, s.
    pub max_stop_s: f64,
    /// Largest road slope along the road, degrees (a smooth function of distance, wavelengths 80-400 m).
    pub max_slope_deg: f64,
    /// Largest cross slope (camber) of the road, degrees.
    pub max_cross_slope_deg: f64,
    /// Body pitch per forward acceleration (nose up when accelerating) and roll per lateral acceleration
    /// (outwards in a corner), °/(m/s²).
    pub compliance_deg_per_mps2: f64,
    /// Time constant of the suspension's first-order lag, s.
    pub suspension_lag_s: f64,
    /// Road vibration on the accelerometer at 25 m/s, m/s² RMS per axis; it scales with √(speed/25 m/s).
    pub vibration_mps2: f64,
    /// Engine vibration standing still, m/s² RMS per axis (added to the road's).
    pub idle_vibration_mps2: f64,
    /// What kind of driving: a road's cruising and corners, or a yard's short tight manoeuvres.
    pub style: DriveStyle,
    /// Where the module is from the vehicle's turning reference (the rear axle's centre, whose velocity is
    /// along the body's x axis on the floor), body axes (x forward, y starboard, z down), m. Ahead of the
    /// rear axle the module slides sideways in a turn and reads `ω̇ × r + ω × (ω × r)` on top.
    pub module_m: [f64; 3],
    /// Where the GNSS antenna is from the module, body axes, m: the fixes are the antenna's velocity.
    pub antenna_m: [f64; 3],
}

/// The kind of driving a [`Drive`] draws.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DriveStyle {
    /// Cruising at `min_speed_mps`-`max_speed_mps` with bends, junctions and speed changes between stops.
    #[default]
    Road,
    /// A yard, a car park, a forklift's or delivery robot's cycle: stops of `min_stop_s`-`max_stop_s`, then a
    /// few seconds that accelerate to `min_speed_mps`-`max_speed_mps` and brake again while turning up to
    /// 180°; reversing, and three-point turns (forward, back, forward, each turning the same way).
    Yard,
    /// Issue 28's tight cycle: stop `min_stop_s`-`max_stop_s`, then 6 s that accelerate to
    /// `min_speed_mps`-`max_speed_mps` and brake to a stop while turning up to 180° (forward only).
    Cycle,
}

impl Default for DriveParams {
    fn default() -> Self {
        Self {
            duration_s: 240.0,
            min_speed_mps: 5.0,
            max_speed_mps: 25.0,
            min_accel_mps2: 1.5,
            max_accel_mps2: 3.0,
            min_lateral_mps2: 1.5,
            max_lateral_mps2: 4.0,
            max_yaw_rate_deg_s: 25.0,
            min_stop_s: 10.0,
            max_stop_s: 30.0,
            max_slope_deg: 3.0,
            max_cross_slope_deg: 1.0,
            compliance_deg_per_mps2: 0.5,
            suspension_lag_s: 0.3,
            vibration_mps2: 0.45,
            idle_vibration_mps2: 0.02,
            style: DriveStyle::Road,
            module_m: [0.0; 3],
            antenna_m: [0.0; 3],
        }
    }
}

impl DriveParams {
    /// A yard cycle's defaults: 1-6 m/s, 1.5-3 m/s² forward and sideways, stops of 2-5 s, yaw rates up to
    /// 60°/s, a nearly flat yard (slope 1°, cross slope 0.5°), the road's suspension and vibration.
    pub fn yard() -> Self {
        Self {
            duration_s: 240.0,
            min_speed_mps: 1.0,
            max_speed_mps: 6.0,
            min_lateral_mps2: 1.5,
            max_lateral_mps2: 3.0,
            max_yaw_rate_deg_s: 60.0,
            min_stop_s: 2.0,
            max_stop_s: 5.0,
            max_slope_deg: 1.0,
            max_cross_slope_deg: 0.5,
            style: DriveStyle::Yard,
            ..Self::default()
        }
    }
}

impl DriveParams {
    /// Issue 28's slow tight manoeuvres: stop 3 s, then 6 s that accelerate to 3-6 m/s and brake again while
    /// turning up to 180°, 1.5-3 m/s² (the yard's limits otherwise: yaw rate 60°/s, lateral 1.5-3 m/s²).
    pub fn tight_cycle() -> Self {
        Self {
            min_speed_mps: 3.0,
            max_speed_mps: 6.0,
            min_stop_s: 3.0,
            max_stop_s: 3.0,
            style: DriveStyle::Cycle,
            ..Self::yard()
        }
    }

    /// The yard's (or any drive's) lever arms as in a car: the module 1.5 m ahead of the rear axle at its
    /// height, the GNSS antenna 1.2 m behind the module and 1 m above it (on the roof).
    pub fn with_car_lever_arms(self) -> Self {
        Self {
            module_m: [1.5, 0.0, 0.0],
            antenna_m: [-1.2, 0.0, -1.0],
            ..self
        }
    }
}

impl DriveParams {
    /// What is wrong with these parameters, if anything (each range ordered, positive where it must be).
    pub fn invalid(&self) -> Option<&'static str> {
        let finite = [
            self.duration_s,
            self.min_speed_mps,
            self.max_speed_mps,
            self.min_accel_mps2,
            self.max_accel_mps2,
            self.min_lateral_mps2,
            self.max_lateral_mps2,
            self.max_yaw_rate_deg_s,
            self.min_stop_s,
            self.max_stop_s,
            self.max_slope_deg,
            self.max_cross_slope_deg,
            self.compliance_deg_per_mps2,
            self.suspension_lag_s,
            self.vibration_mps2,
            self.idle_vibration_mps2,
        ];
        if finite.iter().any(|v| !v.is_finite() || *v < 0.0) {
            return Some("every drive parameter must be a finite number ≥ 0");
        }
        if !(self.duration_s > 0.0 && self.duration_s <= 36_000.0) {
            return Some("the duration must be within 0-36000 s");
        }
        if !(self.min_speed_mps >= 1.0 && self.min_speed_mps <= self.max_speed_mps)
            || self.max_speed_mps > 60.0
        {
            return Some("the speeds must be 1 ≤ min ≤ max ≤ 60 m/s");
        }
        if !(self.min_accel_mps2 >= 0.1 && self.min_accel_mps2 <= self.max_accel_mps2)
            || self.max_accel_mps2 > 10.0
        {
            return Some("the accelerations must be 0.1 ≤ min ≤ max ≤ 10 m/s²");
        }
        if !(self.min_lateral_mps2 >= 0.1 && self.min_lateral_mps2 <= self.max_lateral_mps2)
            || self.max_lateral_mps2 > 10.0
        {
            return Some("the lateral accelerations must be 0.1 ≤ min ≤ max ≤ 10 m/s²");
        }
        if !(self.max_yaw_rate_deg_s >= 1.0 && self.max_yaw_rate_deg_s <= 90.0) {
            return Some("the yaw rate limit must be within 1-90 °/s");
        }
        if self.min_stop_s > self.max_stop_s {
            return Some("the shortest stop must not be longer than the longest");
        }
        if self.max_slope_deg > 20.0 || self.max_cross_slope_deg > 10.0 {
            return Some("the slope must be ≤ 20° and the cross slope ≤ 10°");
        }
        if self.compliance_deg_per_mps2 > 5.0 || self.suspension_lag_s > 5.0 {
            return Some("the compliance must be ≤ 5 °/(m/s²) and the lag ≤ 5 s");
        }
        if self.vibration_mps2 > 5.0 || self.idle_vibration_mps2 > 5.0 {
            return Some("the vibration must be ≤ 5 m/s² RMS");
        }
        if !self
            .module_m
            .iter()
            .chain(&self.antenna_m)
            .all(|x| x.is_finite() && x.abs() <= 50.0)
        {
            return Some("the module's and the antenna's offsets must be finite and within ±50 m");
        }
        None
    }
}

/// A smooth random function of distance: three sines of wavelengths 80-400 m, scaled to peak at most at
/// `amplitude` (their amplitudes sum to it).
#[derive(Debug, Clone, Copy, PartialEq)]
struct RoadProfile {
    /// (amplitude rad, wavenumber rad/m, phase rad)
    terms: [(f64, f64, f64); 3],
}

impl RoadProfile {
    fn random(rng: &mut ChaCha8Rng, amplitude_deg: f64) -> Self {
        let w: [f64; 3] = std::array::from_fn(|_| rng.random_range(0.2..1.0));
        let sum: f64 = w.iter().sum();
        let terms = std::array::from_fn(|i| {
            (
                amplitude_deg.to_radians() * w[i] / sum,
                TAU / rng.random_range(80.0..400.0),
                rng.random_range(0.0..TAU),
            )
        });
        Self { terms }
    }

    fn value_rad(&self, s_m: f64) -> f64 {
        self.terms
            .iter()
            .map(|(a, k, p)| a * (k * s_m + p).sin())
            .sum()
    }

    fn slope_rad_per_m(&self, s_m: f64) -> f64 {
        self.terms
            .iter()
            .map(|(a, k, p)| a * k * (k * s_m + p).cos())
            .sum()
    }

    fn curvature_rad_per_m2(&self, s_m: f64) -> f64 {
        self.terms
            .iter()
            .map(|(a, k, p)| -a * k * k * (k * s_m + p).sin())
            .sum()
    }
}

/// A road drive: speed and heading from pulses of forward acceleration and yaw rate, slopes from distance.
#[derive(Debug, Clone, PartialEq)]
pub struct Drive {
    params: DriveParams,
    accel: Channel,
    yaw_rate: Channel,
    slope: RoadProfile,
    cross: RoadProfile,
    duration_s: f64,
    /// Per grid point: distance m, position NED m, suspension pitch and roll rad.
    grid: Vec<[f64; 6]>,
}

/// Builds the manoeuvres of a drive.
struct RouteBuilder<'a> {
    rng: &'a mut ChaCha8Rng,
    p: DriveParams,
    t: f64,
    v: f64,
    accel: Channel,
    yaw_rate: Channel,
}

impl RouteBuilder<'_> {
    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        if hi > lo {
            self.rng.random_range(lo..hi)
        } else {
            lo
        }
    }

    fn speed_to(&mut self, v1: f64) {
        if (v1 - self.v).abs() < 1e-9 {
            return;
        }
        let a = self.range(self.p.min_accel_mps2, self.p.max_accel_mps2);
        self.speed_to_at(v1, a);
    }

    /// To speed `v1` with a pulse of peak acceleration `a` (> 0).
    fn speed_to_at(&mut self, v1: f64, a: f64) {
        let dv = v1 - self.v;
        if dv.abs() < 1e-9 {
            return;
        }
        let duration_s = 2.0 * dv.abs() / a;
        self.accel.push(Pulse {
            start_s: self.t,
            duration_s,
            peak: a * dv.signum(),
        });
        self.t += duration_s;
        self.v = v1;
    }

    fn turn_deg(&mut self, angle_deg: f64) {
        let a_lat = self.range(self.p.min_lateral_mps2, self.p.max_lateral_mps2);
        let rate = (a_lat / self.v.max(0.5)).min(self.p.max_yaw_rate_deg_s.to_radians());
        let duration_s = 2.0 * angle_deg.to_radians().abs() / rate;
        self.yaw_rate.push(Pulse {
            start_s: self.t,
            duration_s,
            peak: rate * angle_deg.signum(),
        });
        self.t += duration_s;
    }

    fn wait(&mut self, lo: f64, hi: f64) {
        self.t += self.range(lo, hi);
    }

    /// From a stop: accelerate to `v1` (negative: reversing), hold it `hold_s`, brake to a stop, and turn by
    /// up to `angle_deg` from a third into the acceleration until near the end of the braking (braking while
    /// still turning, as in a yard). The turn is limited so that at the peak speed the lateral acceleration
    /// stays within the drawn one and the yaw rate within `max_yaw_rate_deg_s`.
    fn dash(&mut self, v1: f64, hold_s: f64, angle_deg: f64) {
        let a_up = self.range(self.p.min_accel_mps2, self.p.max_accel_mps2);
        let a_down = self.range(self.p.min_accel_mps2, self.p.max_accel_mps2);
        self.dash_at(v1, hold_s, angle_deg, a_up, a_down);
    }

    /// [`Self::dash`] with the peak acceleration `a_up` and braking `a_down` given (> 0).
    fn dash_at(&mut self, v1: f64, hold_s: f64, angle_deg: f64, a_up: f64, a_down: f64) {
        let t0 = self.t;
        self.speed_to_at(v1, a_up);
        let t_up = self.t - t0;
        self.t += hold_s;
        let t_brake = self.t;
        self.speed_to_at(0.0, a_down);
        let t_down = self.t - t_brake;
        let (start_s, end_s) = (t0 + 0.35 * t_up, self.t - 0.2 * t_down);
        let duration_s = end_s - start_s;
        if !(duration_s > 0.0) || angle_deg == 0.0 {
            return;
        }
        let a_lat = self.range(self.p.min_lateral_mps2, self.p.max_lateral_mps2);
        let rate_max = (a_lat / v1.abs().max(0.5)).min(self.p.max_yaw_rate_deg_s.to_radians());
        let angle = angle_deg
            .abs()
            .to_radians()
            .min(0.5 * rate_max * duration_s);
        self.yaw_rate.push(Pulse {
            start_s,
            duration_s,
            peak: 2.0 * angle / duration_s * angle_deg.signum(),
        });
    }

    /// A yard's cycle until `duration_s`: from a stop, a dash forward turning up to 180°, a reversing turn, or a
    /// three-point turn (forward, back, forward, each turning the same way), then a stop.
    fn yard(&mut self, duration_s: f64) {
        let (stop_lo, stop_hi) = (self.p.min_stop_s, self.p.max_stop_s);
        self.wait(stop_lo, stop_hi);
        while self.t < duration_s {
            let kind = self.rng.random_range(0..10);
            let sign = self.sign();
            match kind {
                0..=5 => {
                    let v = self.cruise_speed();
                    let hold = self.range(0.0, 1.5);
                    let angle = self.range(30.0, 180.0);
                    self.dash(v, hold, sign * angle);
                }
                6 | 7 => {
                    let v = self.range(self.p.min_speed_mps, self.p.max_speed_mps.min(3.0));
                    let hold = self.range(0.0, 1.0);
                    let angle = self.range(0.0, 90.0);
                    self.dash(-v, hold, sign * angle);
                }
                _ => {
                    for leg in 0..3 {
                        let hi = self.p.max_speed_mps.min(2.5);
                        let v = self.range(self.p.min_speed_mps.min(hi), hi);
                        let angle = self.range(45.0, 70.0);
                        let v = if leg == 1 { -v } else { v };
                        self.dash(v, 0.0, sign * angle);
                        if leg < 2 {
                            self.wait(0.5, 1.5);
                        }
                    }
                }
            }
            self.wait(stop_lo, stop_hi);
        }
    }

    /// Issue 28's tight cycle until `duration_s`: a stop, then [`CYCLE_MANOEUVRE_S`] that accelerate to a
    /// drawn speed and brake to a stop while turning by 30-180° (as far as the lateral acceleration and the
    /// yaw rate allow), then a stop. The accelerations are drawn in range and raised where needed for both to
    /// fit into the manoeuvre (above 4.5 m/s at 3 m/s²: up to 4 m/s² at 6 m/s); what is left is held.
    fn cycle(&mut self, duration_s: f64) {
        let (stop_lo, stop_hi) = (self.p.min_stop_s, self.p.max_stop_s);
        self.wait(stop_lo, stop_hi);
        while self.t < duration_s {
            let v = self.cruise_speed();
            let fit = 4.0 * v / CYCLE_MANOEUVRE_S;
            let a_up = self
                .range(self.p.min_accel_mps2, self.p.max_accel_mps2)
                .max(fit);
            let a_down = self
                .range(self.p.min_accel_mps2, self.p.max_accel_mps2)
                .max(fit);
            let hold = (CYCLE_MANOEUVRE_S - 2.0 * v / a_up - 2.0 * v / a_down).max(0.0);
            let sign = self.sign();
            let angle = self.range(30.0, 180.0);
            self.dash_at(v, hold, sign * angle, a_up, a_down);
            self.wait(stop_lo, stop_hi);
        }
    }

    fn cruise_speed(&mut self) -> f64 {
        self.range(self.p.min_speed_mps, self.p.max_speed_mps)
    }

    fn sign(&mut self) -> f64 {
        if self.rng.random_bool(0.5) {
            1.0
        } else {
            -1.0
        }
    }
}

impl Drive {
    /// A drive drawn from `seed` (different routes per seed), starting stopped at `initial_heading_deg`.
    pub fn new(params: DriveParams, seed: u64, initial_heading_deg: f64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xd21e_0f0a_d5ee_d001);
        let slope = RoadProfile::random(&mut rng, params.max_slope_deg);
        let cross = RoadProfile::random(&mut rng, params.max_cross_slope_deg);
        let mut b = RouteBuilder {
            rng: &mut rng,
            p: params,
            t: 0.0,
            v: 0.0,
            accel: Channel::default(),
            yaw_rate: Channel::starting_at(initial_heading_deg.to_radians()),
        };
        let (stop_lo, stop_hi) = (params.min_stop_s, params.max_stop_s);
        if params.style == DriveStyle::Yard {
            b.yard(params.duration_s);
        } else if params.style == DriveStyle::Cycle {
            b.cycle(params.duration_s);
        } else {
            b.wait(stop_lo, stop_hi);
        }
        while params.style == DriveStyle::Road && b.t < params.duration_s {
            let v = b.cruise_speed();
            b.speed_to(v);
            let legs = b.rng.random_range(1..=3);
            for _ in 0..legs {
                b.wait(3.0, 12.0);
                match b.rng.random_range(0..3) {
                    // A bend at speed.
                    0 => {
                        let angle = b.sign() * b.range(15.0, 90.0);
                        b.turn_deg(angle);
                    }
                    // A junction: brake, turn, accelerate away.
                    1 => {
                        let slow =
                            b.range(params.min_speed_mps.min(5.0), params.min_speed_mps.max(8.0));
                        b.speed_to(slow);
                        let angle = b.sign() * b.range(60.0, 120.0);
                        b.turn_deg(angle);
                        let v = b.cruise_speed();
                        b.speed_to(v);
                    }
                    // A new speed limit.
                    _ => {
                        let v = b.cruise_speed();
                        b.speed_to(v);
                    }
                }
            }
            b.wait(3.0, 10.0);
            b.speed_to(0.0);
            b.wait(stop_lo, stop_hi);
        }
        let (duration_s, accel, yaw_rate) = (b.t, b.accel, b.yaw_rate);
        let mut drive = Self {
            params,
            accel,
            yaw_rate,
            slope,
            cross,
            duration_s,
            grid: Vec::new(),
        };
        drive.integrate();
        drive
    }

    /// Distance, position and the suspension's lagged pitch and roll on the grid (midpoint rule; the lag's
    /// exact discretisation for an input held at its midpoint value).
    fn integrate(&mut self) {
        let n = (self.duration_s / GRID_S).ceil() as usize + 2;
        let mut grid = Vec::with_capacity(n);
        let mut x = [0.0; 6];
        grid.push(x);
        let decay = if self.params.suspension_lag_s > 0.0 {
            (-GRID_S / self.params.suspension_lag_s).exp()
        } else {
            0.0
        };
        let k = self.params.compliance_deg_per_mps2.to_radians();
        for i in 1..n {
            let tm = (i as f64 - 0.5) * GRID_S;
            let v = self.speed_mps(tm);
            let s_mid = x[0] + 0.5 * v * GRID_S;
            let u = direction(self.yaw_rate.integral(tm), self.slope.value_rad(s_mid));
            x[0] += v * GRID_S;
            for j in 0..3 {
                x[1 + j] += v * GRID_S * u[j];
            }
            let pitch_target = k * self.accel.value(tm);
            let roll_target = -k * v * self.yaw_rate.value(tm);
            x[4] = pitch_target + (x[4] - pitch_target) * decay;
            x[5] = roll_target + (x[5] - roll_target) * decay;
            grid.push(x);
        }
        self.grid = grid;
    }

    /// Signed speed along the body's x axis, m/s (negative: reversing, in a yard only; on a road the
    /// rounding of the pulses' sum is kept off the negative side).
    fn speed_mps(&self, t: f64) -> f64 {
        let v = self.accel.integral(t);
        match self.params.style {
            DriveStyle::Road => v.max(0.0),
            DriveStyle::Yard | DriveStyle::Cycle => v,
        }
    }

    /// How long the drive lasts, s (it ends stopped).
    pub fn duration_s(&self) -> f64 {
        self.duration_s
    }

    /// The parameters it was drawn with.
    pub fn params(&self) -> &DriveParams {
        &self.params
    }

    fn grid_at(&self, t: f64) -> [f64; 6] {
        let x = (t / GRID_S).max(0.0);
        let i = (x.floor() as usize).min(self.grid.len().saturating_sub(2));
        let f = (x - i as f64).clamp(0.0, 1.0);
        match (self.grid.get(i), self.grid.get(i + 1)) {
            (Some(a), Some(b)) => std::array::from_fn(|j| a[j] + (b[j] - a[j]) * f),
            (Some(a), None) => *a,
            _ => [0.0; 6],
        }
    }

    /// The vehicle's state at `t` (clamped to the drive).
    pub fn state_at(&self, t: f64) -> VehicleState {
        let t = t.clamp(0.0, self.duration_s);
        let g = self.grid_at(t);
        let s = g[0];
        let v = self.speed_mps(t);
        let a_x = self.accel.value(t);
        let psi = self.yaw_rate.integral(t);
        let r = self.yaw_rate.value(t);
        let theta = self.slope.value_rad(s);
        let theta_rate = self.slope.slope_rad_per_m(s) * v;
        let u = direction(psi, theta);
        let (sp, cp) = psi.sin_cos();
        let (st, ct) = theta.sin_cos();
        let du_dpsi = Vector3::new(-ct * sp, ct * cp, 0.0);
        let du_dtheta = Vector3::new(-st * cp, -st * sp, -ct);
        let velocity = u * v;
        let accel = u * a_x + v * (du_dpsi * r + du_dtheta * theta_rate);
        let pitch = theta + g[4];
        let roll = self.cross.value_rad(s) + g[5];
        let body = body_from_ned(psi.to_degrees(), pitch.to_degrees(), roll.to_degrees());
        let vibration = self.params.idle_vibration_mps2
            + self.params.vibration_mps2 * (v.abs() / 25.0).clamp(0.0, 4.0).sqrt();
        let position = Vector3::new(g[1], g[2], g[3]);
        let moving = v.abs() > MOVING_SPEED_MPS || accel.norm() > MOVING_ACCEL_MPS2;
        let module = Vector3::from(self.params.module_m);
        let antenna = module + Vector3::from(self.params.antenna_m);
        let (antenna_p, antenna_v, antenna_a, module_a) =
            if antenna == Vector3::zeros() && module == Vector3::zeros() {
                (position, velocity, accel, accel)
            } else {
                let arm = self.lever_arm(t, &g, [psi, pitch, roll]);
                let (rp, rv, ra) = arm(&antenna);
                let (_, _, ma) = arm(&module);
                (position + rp, velocity + rv, accel + ra, accel + ma)
            };
        VehicleState {
            t_s: t,
            position_ned_m: antenna_p,
            velocity_ned_mps: antenna_v,
            accel_ned_mps2: antenna_a,
            module_accel_ned_mps2: module_a,
            body_from_ned: body,
            moving,
            vibration_mps2: vibration,
        }
    }

    /// A point fixed in the body at `r` (body axes) from the turning reference, as a function of `r`: its
    /// offset `R_nb·r` in NED and that offset's first and second time derivatives (the rigid body's `ω × r`
    /// and `ω̇ × r + ω × (ω × r)`). The Euler angles' rates and accelerations are in closed form (the
    /// heading's from the yaw-rate pulses, the road's from its profile along the way, the suspension's from
    /// its first-order lag's equation); `R_nb` along that second-order path is differentiated by central
    /// differences over ±1 ms. `g` is the grid at `t`, `euler` (heading, pitch, roll) rad.
    fn lever_arm(
        &self,
        t: f64,
        g: &[f64; 6],
        euler: [f64; 3],
    ) -> impl Fn(&Vector3<f64>) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
        let s = g[0];
        let v = self.speed_mps(t);
        let a_x = self.accel.value(t);
        let jerk = self.accel.rate(t);
        let (r, r_dot) = (self.yaw_rate.value(t), self.yaw_rate.rate(t));
        let k = self.params.compliance_deg_per_mps2.to_radians();
        let tau = self.params.suspension_lag_s;
        // The suspension's lag, ẋ = (target − x)/τ: its rate and acceleration from the target's.
        let lag = |x: f64, target: f64, target_rate: f64| {
            if tau > 0.0 {
                let rate = (target - x) / tau;
                (rate, (target_rate - rate) / tau)
            } else {
                (target_rate, 0.0)
            }
        };
        let (sus_pitch_rate, sus_pitch_acc) = lag(g[4], k * a_x, k * jerk);
        let (sus_roll_rate, sus_roll_acc) = lag(g[5], -k * v * r, -k * (a_x * r + v * r_dot));
        let road = |p: &RoadProfile| {
            let (d1, d2) = (p.slope_rad_per_m(s), p.curvature_rad_per_m2(s));
            (d1 * v, d2 * v * v + d1 * a_x)
        };
        let (slope_rate, slope_acc) = road(&self.slope);
        let (cross_rate, cross_acc) = road(&self.cross);
        let rate = [r, slope_rate + sus_pitch_rate, cross_rate + sus_roll_rate];
        let acc = [r_dot, slope_acc + sus_pitch_acc, cross_acc + sus_roll_acc];
        const H_S: f64 = 1e-3;
        let ned_from_body = |h: f64| {
            let e: [f64; 3] =
                std::array::from_fn(|i| euler[i] + rate[i] * h + 0.5 * acc[i] * h * h);
            body_from_ned(e[0].to_degrees(), e[1].to_degrees(), e[2].to_degrees()).transpose()
        };
        let (before, now, after) = (ned_from_body(-H_S), ned_from_body(0.0), ned_from_body(H_S));
        move |arm: &Vector3<f64>| {
            let (b, n, a) = (before * arm, now * arm, after * arm);
            (n, (a - b) / (2.0 * H_S), (a - 2.0 * n + b) / (H_S * H_S))
        }
    }

    /// Rate of change of the forward acceleration at `t`, m/s³ (for tests: jerk stays bounded).
    pub fn jerk_mps3(&self, t: f64) -> f64 {
        self.accel.rate(t)
    }
}

/// Unit vector of travel for heading `psi` and climb angle `theta` (radians), NED.
fn direction(psi: f64, theta: f64) -> Vector3<f64> {
    let (sp, cp) = psi.sin_cos();
    let (st, ct) = theta.sin_cos();
    Vector3::new(ct * cp, ct * sp, -st)
}

/// A vehicle's motion: a road drive or a boat in a seaway.
#[derive(Debug, Clone, PartialEq)]
pub enum Trajectory {
    /// A road vehicle.
    Drive(Drive),
    /// A boat.
    Seaway(super::seaway::Seaway),
}

impl Trajectory {
    /// The state at `t`, clamped to the trajectory's span.
    pub fn state_at(&self, t: f64) -> VehicleState {
        match self {
            Self::Drive(d) => d.state_at(t),
            Self::Seaway(s) => s.state_at(t),
        }
    }

    /// How long it lasts, s.
    pub fn duration_s(&self) -> f64 {
        match self {
            Self::Drive(d) => d.duration_s(),
            Self::Seaway(s) => s.duration_s(),
        }
    }
}

/// One sample of a travelling vehicle: what the module reports and the truth behind it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleSample {
    /// The module's sample and its true attitude (`still` = not moving, `disturbed` = false).
    pub sample: TruthSample,
    /// The vehicle's state at the sample.
    pub state: VehicleState,
}

/// The samples of a module riding a [`Trajectory`] at `settings.rate_hz` (its temperature settings apply; its
/// move settings do not).
#[derive(Debug, Clone)]
pub struct VehicleStream {
    module: TruthModule,
    trajectory: Trajectory,
    settings: MotionSettings,
    rng: ChaCha8Rng,
    vibration_rng: ChaCha8Rng,
    index: u64,
}

impl VehicleStream {
    /// The stream; `seed` draws the sensor noise and the vibration (the trajectory has its own seed).
    pub fn new(
        module: TruthModule,
        trajectory: Trajectory,
        settings: MotionSettings,
        seed: u64,
    ) -> Self {
        Self {
            module,
            trajectory,
            settings,
            rng: ChaCha8Rng::seed_from_u64(seed),
            vibration_rng: ChaCha8Rng::seed_from_u64(seed ^ 0x0b1b_ba7e_0b1b_ba7e),
            index: 0,
        }
    }

    /// The trajectory.
    pub fn trajectory(&self) -> &Trajectory {
        &self.trajectory
    }

    /// The module.
    pub fn module(&self) -> &TruthModule {
        &self.module
    }

    /// The sample at stream time `t` (no check that times increase: the simulator chains and retimes).
    pub fn sample_at(&mut self, t: f64) -> VehicleSample {
        let state = self.trajectory.state_at(t);
        let env = self.module.environment;
        let gravity = Vector3::new(0.0, 0.0, env.gravity_mps2);
        let body = state.body_from_ned;
        let vibration = Normal::new(0.0, state.vibration_mps2.max(0.0))
            .map(|n| Vector3::from_fn(|_, _| n.sample(&mut self.vibration_rng)))
            .unwrap_or_else(|_| Vector3::zeros());
        let specific_force = body * (state.module_accel_ned_mps2 - gravity) + vibration;
        let field_body = body * field_ned(env.field_ut, env.dip_deg);
        let raw = sense(
            &self.module,
            &self.settings,
            &mut self.rng,
            t,
            &specific_force,
            &field_body,
            &Vector3::zeros(),
        );
        let (heading_deg, pitch_deg, roll_deg) = euler_deg(&body);
        VehicleSample {
            sample: TruthSample {
                raw,
                body_from_ned: body,
                heading_deg,
                roll_deg,
                pitch_deg,
                still: !state.moving,
                disturbed: false,
                moving: state.moving,
                velocity_ned_mps: state.velocity_ned_mps,
            },
            state,
        }
    }
}

impl Iterator for VehicleStream {
    type Item = VehicleSample;
    fn next(&mut self) -> Option<VehicleSample> {
        let t = self.index as f64 / self.settings.rate_hz;
        if t > self.trajectory.duration_s() {
            return None;
        }
        self.index += 1;
        Some(self.sample_at(t))
    }
}

/// How a GNSS receiver on the vehicle reports.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GnssSettings {
    /// Fixes per second, Hz (receivers give 1, 5 or 10).
    pub rate_hz: f64,
    /// Time offset, s: a fix stamped `t` carries the velocity of true time `t − offset_s` (a receiver's
    /// latency when positive).
    pub offset_s: f64,
    /// Velocity noise, m/s (1σ per NED axis, independent per fix).
    pub noise_mps: f64,
}

impl Default for GnssSettings {
    fn default() -> Self {
        Self {
            rate_hz: 5.0,
            offset_s: 0.08,
            noise_mps: 0.05,
        }
    }
}

impl GnssSettings {
    /// What is wrong with the settings, if anything.
    pub fn invalid(&self) -> Option<&'static str> {
        if !(self.rate_hz.is_finite() && (0.1..=50.0).contains(&self.rate_hz)) {
            return Some("the GNSS rate must be within 0.1-50 Hz");
        }
        if !(self.offset_s.is_finite() && self.offset_s.abs() <= 2.0) {
            return Some("the GNSS time offset must be within ±2 s");
        }
        if !(self.noise_mps.is_finite() && (0.0..=5.0).contains(&self.noise_mps)) {
            return Some("the GNSS velocity noise must be within 0-5 m/s");
        }
        None
    }
}

/// The fix a receiver reports at stamp `stamp_s` for the vehicle's true `state` (taken at
/// `stamp_s − offset`): velocity plus `noise` (NED, m/s), speed and track over ground (track true: magnetic +
/// `declination_deg`; `None` below [`TRACK_MIN_SPEED_MPS`] of measured speed), climb = −down velocity.
pub fn fix_from_state(
    state: &VehicleState,
    stamp_s: f64,
    noise_ned_mps: &Vector3<f64>,
    declination_deg: f64,
) -> GnssFix {
    let v = state.velocity_ned_mps + noise_ned_mps;
    let speed_mps = v.x.hypot(v.y);
    let track_deg = (speed_mps >= TRACK_MIN_SPEED_MPS)
        .then(|| wrap_360(v.y.atan2(v.x).to_degrees() + declination_deg));
    GnssFix {
        t_s: stamp_s,
        speed_mps,
        track_deg,
        climb_mps: Some(-v.z),
    }
}

/// Draws one fix's velocity noise, NED m/s.
pub fn gnss_noise(rng: &mut ChaCha8Rng, noise_mps: f64) -> Vector3<f64> {
    Normal::new(0.0, noise_mps.max(0.0))
        .map(|n| Vector3::from_fn(|_, _| n.sample(rng)))
        .unwrap_or_else(|_| Vector3::zeros())
}

/// The GNSS fixes over a trajectory: stamps `k / rate_hz` from 0 to its end on the samples' clock, each the
/// velocity at `stamp − offset_s` (clamped to the trajectory) with noise drawn from `seed`.
pub fn gnss_fixes(
    trajectory: &Trajectory,
    settings: &GnssSettings,
    declination_deg: f64,
    seed: u64,
) -> Vec<GnssFix> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6e55_f1c5_6e55_f1c5);
    let end = trajectory.duration_s();
    (0..)
        .map(|k| f64::from(k) / settings.rate_hz)
        .take_while(|t| *t <= end)
        .map(|stamp| {
            let state = trajectory.state_at(stamp - settings.offset_s);
            let noise = gnss_noise(&mut rng, settings.noise_mps);
            fix_from_state(&state, stamp, &noise, declination_deg)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use compassd_model::geo::STANDARD_GRAVITY_MPS2;

    fn drive(seed: u64) -> Drive {
        Drive::new(DriveParams::default(), seed, 0.0)
    }

    #[test]
    fn pulses_integrate_in_closed_form() {
        let mut c = Channel::default();
        c.push(Pulse {
            start_s: 1.0,
            duration_s: 2.0,
            peak: 3.0,
        });
        c.push(Pulse {
            start_s: 5.0,
            duration_s: 4.0,
            peak: -1.5,
        });
        // Numerical integral against the closed form.
        let mut sum = 0.0;
        let h = 1e-4;
        for i in 0..100_000 {
            let t = (f64::from(i) + 0.5) * h;
            sum += c.value(t) * h;
        }
        assert!((sum - c.integral(10.0)).abs() < 1e-6, "{sum}");
        assert!((c.integral(10.0) - (3.0 - 3.0)).abs() < 1e-12);
        assert!((c.integral(3.5) - 3.0).abs() < 1e-12);
    }

    #[test]
    fn drives_differ_by_seed_and_keep_their_limits() {
        let (a, b) = (drive(1), drive(2));
        assert_ne!(a.duration_s(), b.duration_s());
        for d in [&a, &b] {
            assert!(d.duration_s() >= 240.0 && d.duration_s() < 400.0);
            let (mut vmax, mut amax, mut latmax, mut ratemax, mut slopemax) =
                (0.0_f64, 0.0_f64, 0.0_f64, 0.0_f64, 0.0_f64);
            let (mut stops, mut was_moving, mut still_s) = (0, false, 0.0);
            let mut headings = Vec::new();
            let n = (d.duration_s() / 0.05) as usize;
            for i in 0..n {
                let t = i as f64 * 0.05;
                let s = d.state_at(t);
                let v = d.speed_mps(t);
                vmax = vmax.max(v);
                amax = amax.max(d.accel.value(t).abs());
                latmax = latmax.max((v * d.yaw_rate.value(t)).abs());
                ratemax = ratemax.max(d.yaw_rate.value(t).abs().to_degrees());
                let (h, p, _) = euler_deg(&s.body_from_ned);
                slopemax = slopemax.max(p.abs());
                if s.moving {
                    if !was_moving && still_s >= 10.0 {
                        stops += 1;
                    }
                    still_s = 0.0;
                } else {
                    if still_s == 0.0 {
                        headings.push(h);
                    }
                    still_s += 0.05;
                }
                was_moving = s.moving;
            }
            assert!(vmax > 10.0 && vmax <= 25.0 + 1e-9, "{vmax}");
            assert!((1.5..=3.0 + 1e-9).contains(&amax), "{amax}");
            assert!(latmax > 1.0 && latmax <= 4.0 + 1e-9, "{latmax}");
            assert!(ratemax <= 25.0 + 1e-9, "{ratemax}");
            // Road slope ≤ 3° plus the suspension's pitch (≤ 0.5°/(m/s²) × 3 m/s²).
            assert!(slopemax <= 3.0 + 1.5 + 1e-6, "{slopemax}");
            assert!(stops >= 3, "{stops} stops");
            // Stops at different headings.
            let spread = headings
                .iter()
                .map(|h| compassd_model::heading::heading_difference_deg(*h, headings[0]).abs())
                .fold(0.0, f64::max);
            assert!(spread > 20.0, "{headings:?}");
        }
    }

    #[test]
    fn a_yard_cycle_stops_often_reverses_and_turns_tightly_within_its_limits() {
        for seed in [1, 2] {
            let d = Drive::new(DriveParams::yard(), seed, 0.0);
            let p = DriveParams::yard();
            let (mut vmax, mut vmin, mut latmax, mut ratemax) =
                (0.0_f64, 0.0_f64, 0.0_f64, 0.0_f64);
            let (mut stops, mut still_s, mut turned_in_one) = (0, 0.0, 0.0_f64);
            let mut heading_at_stop = 0.0;
            let n = (d.duration_s() / 0.02) as usize;
            for i in 0..n {
                let t = i as f64 * 0.02;
                let s = d.state_at(t);
                let v = d.speed_mps(t);
                vmax = vmax.max(v);
                vmin = vmin.min(v);
                latmax = latmax.max((v * d.yaw_rate.value(t)).abs());
                ratemax = ratemax.max(d.yaw_rate.value(t).abs().to_degrees());
                let psi = d.yaw_rate.integral(t).to_degrees();
                if s.moving {
                    turned_in_one = turned_in_one.max((psi - heading_at_stop).abs());
                    still_s = 0.0;
                } else {
                    if still_s == 0.0 {
                        stops += 1;
                        heading_at_stop = psi;
                    }
                    still_s += 0.02;
                }
            }
            assert!(vmax > 3.0 && vmax <= p.max_speed_mps + 1e-9, "{vmax}");
            assert!((-3.0 - 1e-9..-0.9).contains(&vmin), "reversing {vmin}");
            assert!(
                latmax > 1.0 && latmax <= p.max_lateral_mps2 + 1e-9,
                "{latmax}"
            );
            assert!(ratemax <= p.max_yaw_rate_deg_s + 1e-9, "{ratemax}");
            // Stops every 5-15 s, and a manoeuvre that turns by more than 90°.
            assert!(stops as f64 > d.duration_s() / 15.0, "{stops} stops");
            assert!(turned_in_one > 90.0, "{turned_in_one}");
        }
        let d = Drive::new(DriveParams::yard(), 3, 0.0);
        let (h, mut worst) = (1e-3, 0.0_f64);
        let mut t = 1.0;
        while t < d.duration_s() - 1.0 {
            let (a, b, c) = (d.state_at(t - h), d.state_at(t), d.state_at(t + h));
            let num_a = (c.velocity_ned_mps - a.velocity_ned_mps) / (2.0 * h);
            worst = worst.max((num_a - b.accel_ned_mps2).norm());
            t += 0.13;
        }
        assert!(worst < 2e-3, "acceleration off by {worst} m/s²");
    }

    #[test]
    fn a_module_ahead_of_the_rear_axle_slides_sideways_and_the_antenna_moves_as_the_rigid_body() {
        // The module 1.5 m ahead of the rear axle, the antenna at the module: the state is the module's.
        let at_module = DriveParams {
            module_m: [1.5, 0.0, 0.0],
            ..DriveParams::yard()
        };
        let d = Drive::new(at_module, 3, 0.0);
        let plain = Drive::new(DriveParams::yard(), 3, 0.0);
        let (h, mut worst_a, mut worst_v, mut worst_slip, mut slip_max) =
            (1e-3, 0.0_f64, 0.0_f64, 0.0_f64, 0.0_f64);
        let mut t = 1.0;
        while t < d.duration_s() - 1.0 {
            let (a, b, c) = (d.state_at(t - h), d.state_at(t), d.state_at(t + h));
            let num_a = (c.velocity_ned_mps - a.velocity_ned_mps) / (2.0 * h);
            worst_a = worst_a.max((num_a - b.accel_ned_mps2).norm());
            assert_eq!(b.accel_ned_mps2, b.module_accel_ned_mps2);
            let (p0, p1) = (d.state_at(t - 0.02), d.state_at(t + 0.02));
            let num_v = (p1.position_ned_m - p0.position_ned_m) / 0.04;
            worst_v = worst_v.max((num_v - b.velocity_ned_mps).norm());
            // The rear axle moves along the body's x axis: 1.5 m ahead, the module's sideways velocity is
            // the yaw rate times 1.5 m (the sideslip atan(L/R)); the same attitude as without the arm.
            assert_eq!(b.body_from_ned, plain.state_at(t).body_from_ned);
            let v_body = b.body_from_ned * b.velocity_ned_mps;
            let r = d.yaw_rate.value(t);
            worst_slip = worst_slip.max((v_body.y - 1.5 * r).abs());
            slip_max = slip_max.max(v_body.y.abs());
            t += 0.013;
        }
        // Away from the axle the suspension's rate (from the 10 ms grid's linear interpolation) enters at
        // about 1 % of its acceleration.
        assert!(worst_a < 1e-2, "acceleration off by {worst_a} m/s²");
        assert!(worst_v < 2e-2, "velocity off by {worst_v} m/s");
        // Pitch and roll rates add a little (the module is at the axle's height).
        assert!(
            worst_slip < 0.02,
            "sideways velocity off by {worst_slip} m/s"
        );
        assert!(slip_max > 0.5, "{slip_max} m/s sideways at most");
        // An antenna 1.2 m behind and 1 m above the module: the fixes' velocity differs from the module's by
        // ω × r, and the module's acceleration stays the one above.
        let car = Drive::new(DriveParams::yard().with_car_lever_arms(), 3, 0.0);
        let mut worst_a = 0.0_f64;
        let mut t = 1.0;
        while t < car.duration_s() - 1.0 {
            let (a, b, c) = (car.state_at(t - h), car.state_at(t), car.state_at(t + h));
            let num_a = (c.velocity_ned_mps - a.velocity_ned_mps) / (2.0 * h);
            worst_a = worst_a.max((num_a - b.accel_ned_mps2).norm());
            let m = d.state_at(t);
            assert!((b.module_accel_ned_mps2 - m.module_accel_ned_mps2).norm() < 1e-9);
            let r_ned = b.body_from_ned.transpose() * Vector3::new(-1.2, 0.0, -1.0);
            let yaw = Vector3::new(0.0, 0.0, car.yaw_rate.value(t));
            let lever = b.velocity_ned_mps - m.velocity_ned_mps;
            let off = (lever - yaw.cross(&r_ned)).norm();
            // The suspension's pitch and roll rates (up to 3°/s) add up to 0.1 m/s.
            assert!(off < 0.12, "{lever} at {t} s: {off} m/s from the yaw alone");
            t += 0.013;
        }
        assert!(worst_a < 1e-2, "acceleration off by {worst_a} m/s²");
        assert!(DriveParams {
            antenna_m: [0.0, f64::NAN, 0.0],
            ..DriveParams::yard()
        }
        .invalid()
        .is_some());
        assert!(DriveParams {
            module_m: [51.0, 0.0, 0.0],
            ..DriveParams::yard()
        }
        .invalid()
        .is_some());
        assert_eq!(DriveParams::yard().with_car_lever_arms().invalid(), None);
    }

    #[test]
    fn the_tight_cycle_stops_three_seconds_and_turns_within_six() {
        let p = DriveParams::tight_cycle();
        assert_eq!(p.invalid(), None);
        let d = Drive::new(p, 1, 0.0);
        // Moving spans between stops: 6 s each (the Hann pulses' ends are below the moving threshold).
        let (mut spans, mut start, mut vmax, mut turned, mut psi0) =
            (Vec::new(), None, 0.0_f64, 0.0_f64, 0.0);
        let mut t = 0.0;
        while t < d.duration_s() {
            let s = d.state_at(t);
            match (s.moving, start) {
                (true, None) => {
                    start = Some(t);
                    psi0 = d.yaw_rate.integral(t);
                }
                (false, Some(t0)) => {
                    spans.push(t - t0);
                    start = None;
                }
                _ => {}
            }
            if s.moving {
                vmax = vmax.max(d.speed_mps(t));
                turned = turned.max((d.yaw_rate.integral(t) - psi0).abs().to_degrees());
            }
            t += 0.01;
        }
        assert!(spans.len() as f64 > d.duration_s() / 10.0, "{spans:?}");
        assert!(spans.iter().all(|s| (5.0..=6.01).contains(s)), "{spans:?}");
        assert!(vmax > 4.0 && vmax <= 6.0 + 1e-9, "{vmax}");
        assert!(turned > 90.0 && turned <= 180.0 + 1e-6, "{turned}");
    }

    #[test]
    fn acceleration_is_the_derivative_of_velocity_and_position_of_velocity() {
        let d = drive(3);
        let h = 1e-3;
        let mut worst_a = 0.0_f64;
        let mut worst_v = 0.0_f64;
        let mut t = 5.0;
        while t < d.duration_s() - 5.0 {
            let (a, b, c) = (d.state_at(t - h), d.state_at(t), d.state_at(t + h));
            let num_a = (c.velocity_ned_mps - a.velocity_ned_mps) / (2.0 * h);
            worst_a = worst_a.max((num_a - b.accel_ned_mps2).norm());
            let (p0, p1) = (d.state_at(t - 0.05), d.state_at(t + 0.05));
            let num_v = (p1.position_ned_m - p0.position_ned_m) / 0.1;
            worst_v = worst_v.max((num_v - b.velocity_ned_mps).norm());
            t += 0.37;
        }
        assert!(worst_a < 2e-3, "acceleration off by {worst_a} m/s²");
        assert!(worst_v < 2e-2, "velocity off by {worst_v} m/s");
    }

    #[test]
    fn still_and_level_the_specific_force_is_minus_g() {
        let mut m = TruthModule::ideal();
        m.accel_noise_counts = 0.0;
        m.mag_noise_counts = 0.0;
        let params = DriveParams {
            max_slope_deg: 0.0,
            max_cross_slope_deg: 0.0,
            idle_vibration_mps2: 0.0,
            ..DriveParams::default()
        };
        let d = Drive::new(params, 4, 30.0);
        let mut stream = VehicleStream::new(
            m.clone(),
            Trajectory::Drive(d),
            MotionSettings::default(),
            1,
        );
        let s = stream.sample_at(1.0);
        assert!(!s.state.moving && s.sample.still);
        let f = s.sample.raw.accel / super::super::NOMINAL_ACCEL_COUNTS_PER_MPS2;
        assert!(
            (f - Vector3::new(0.0, 0.0, -STANDARD_GRAVITY_MPS2)).norm() < 1e-3,
            "{f}"
        );
        assert!((s.sample.heading_deg - 30.0).abs() < 1e-9);
    }

    #[test]
    fn accelerating_the_accelerometer_reads_forward_force_and_the_nose_rises() {
        let params = DriveParams {
            max_slope_deg: 0.0,
            max_cross_slope_deg: 0.0,
            ..DriveParams::default()
        };
        let d = Drive::new(params, 5, 0.0);
        let p = d.accel.pulses[0];
        let t = p.start_s + 0.5 * p.duration_s;
        let s = d.state_at(t);
        let f =
            s.body_from_ned * (s.accel_ned_mps2 - Vector3::new(0.0, 0.0, STANDARD_GRAVITY_MPS2));
        assert!(p.peak > 0.0);
        // Forward force ≈ a·cos(pitch) + g·sin(pitch) with the nose up.
        assert!(f.x > p.peak * 0.95, "{f} for {}", p.peak);
        let (_, pitch, _) = euler_deg(&s.body_from_ned);
        assert!(pitch > 0.2 && pitch < 0.5 * p.peak + 1e-6, "{pitch}");
    }

    #[test]
    fn gnss_fixes_carry_the_delayed_velocity() {
        let traj = Trajectory::Drive(drive(6));
        let settings = GnssSettings {
            noise_mps: 0.0,
            ..GnssSettings::default()
        };
        let fixes = gnss_fixes(&traj, &settings, 2.0, 1);
        assert!((fixes.len() as f64 - traj.duration_s() * 5.0).abs() <= 1.0);
        for f in fixes.iter().filter(|f| f.t_s > 1.0).step_by(7) {
            let s = traj.state_at(f.t_s - 0.08);
            let v = s.velocity_ned_mps;
            assert!((f.speed_mps - v.x.hypot(v.y)).abs() < 1e-9);
            match f.track_deg {
                Some(track) => {
                    let want = wrap_360(v.y.atan2(v.x).to_degrees() + 2.0);
                    assert!(
                        compassd_model::heading::heading_difference_deg(track, want).abs() < 1e-9
                    );
                }
                None => assert!(f.speed_mps < TRACK_MIN_SPEED_MPS),
            }
        }
        let noisy = gnss_fixes(&traj, &GnssSettings::default(), 0.0, 1);
        let stopped: Vec<f64> = noisy
            .iter()
            .filter(|f| !traj.state_at(f.t_s - 0.08).moving)
            .map(|f| f.speed_mps)
            .collect();
        // The horizontal speed of pure noise has a Rayleigh mean of σ·√(π/2) ≈ 0.063 m/s.
        let mean = stopped.iter().sum::<f64>() / stopped.len() as f64;
        assert!((mean - 0.0627).abs() < 0.01, "{mean}");
        assert!(noisy
            .iter()
            .filter(|f| f.speed_mps < 0.5)
            .all(|f| f.track_deg.is_none()));
    }
}
