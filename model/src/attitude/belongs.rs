//! Does a GNSS recording belong to this motion? An attitude-free test between the fixes and the accelerometer.
//!
//! The accelerometer measures the specific force `f = a − g` (nav frame: `a` the vehicle's acceleration, `g`
//! the gravity vector, down). Its norm does not depend on the attitude: `|f|² − g² = |a|² − 2 a·g`, which is
//! `|a_h|² + a_d² − 2 g a_d` with `a_d` the downward acceleration. The fixes give `a` as differences of
//! velocity; over the same interval the accelerometer's mean gives `|f̄|² − g²` (the body turns little within
//! a window: its norm is the nav-frame mean's). Over a drive the two series correlate when the fixes were made
//! with this motion and do not when they were another's. Regressing the accelerometer's on the fixes' gives a
//! slope near 1 (less by the fixes' noise and latency) for the right file and near 0 for a wrong one.
//!
//! Two statistics: the horizontal `|a_h|²` (all fixes) and, where the fixes have a climb, the whole
//! `|a|² − 2 g a_d` (the heave of a boat is most of what its accelerometer's norm sees; on a road the climb's
//! noise, multiplied by `2 g`, can hide the horizontal part, hence both). The accelerometer's bias and scale
//! only shift and scale its series: the correlation does not see them.
use std::collections::VecDeque;

use nalgebra::Vector3;

use crate::gnss::GnssFix;

/// Shortest windows between two fixes, s, each its own series: 1 s keeps the waves (periods 4-10 s) and a
/// braking (seconds) whole; 2 s halves the fixes' noise (a receiver's 0.3 m/s at 1 Hz, divided by the window and
/// times `2 g` for the climb, hides a boat's heave at 1 s: measured correlations 0.19-0.76 on the truth model's
/// seaway, 21-30, 1 Hz).
const WINDOWS_S: [f64; 2] = [1.0, 2.0];
/// Longest window, in shortest windows: a longer gap between fixes (an outage) starts again from the fix
/// after it.
const MAX_WINDOW_RATIO: f64 = 3.0;
/// Samples kept for the windows, s (a fix may arrive this much after its stamp).
const RING_S: f64 = 10.0;
/// Least samples in a window (its mean must average the vibration).
const MIN_WINDOW_SAMPLES: u64 = 3;
/// A window the fixes say was accelerated: `|a_h|²` or `|a|² − 2 g a_d` beyond this, m²/s⁴ (`|a_h|` of
/// 2 m/s², or 0.2 m/s² vertically), well above what the fixes' noise makes at 5 Hz and 0.05 m/s.
const EXCITED_M2PS4: f64 = 4.0;
/// Least windows for a statistic to say anything.
pub const MIN_WINDOWS: u64 = 60;
/// Least excited windows for a low correlation to mean another motion (not a cruise with nothing to tell).
pub const MIN_EXCITED: u64 = 20;
/// A correlation at least this says the fixes were made with this motion.
pub const BELONGS_CORRELATION: f64 = 0.3;
/// A correlation below this, with [`MIN_EXCITED`] excited windows, says they were not.
pub const FOREIGN_CORRELATION: f64 = 0.15;

/// What the test says.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum MotionVerdict {
    /// Too few windows, or the fixes show too little acceleration to tell (a cruise at constant speed).
    #[default]
    Undecided,
    /// The fixes' accelerations follow the accelerometer's.
    Belongs,
    /// They correlate less than this drive's own should, but not so little as to say another motion.
    Weak,
    /// They do not follow it though the fixes say the vehicle accelerated: another drive's fixes.
    Foreign,
}

/// The figures of one statistic.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct MotionStat {
    /// The shortest window, s.
    pub window_s: f64,
    /// Windows compared.
    pub windows: u64,
    /// Of those, windows the fixes say were accelerated (beyond [`EXCITED_M2PS4`]).
    pub excited: u64,
    /// Windows the accelerometer says were (its `|f̄|² − g²` that far from its mean over the windows before).
    pub excited_accel: u64,
    /// Correlation of the accelerometer's `|f̄|² − g²` with the fixes' (0 when either does not vary).
    pub correlation: f64,
    /// Slope of the accelerometer's on the fixes' (≈ 1 for the right file, ≈ 0 for a wrong one).
    pub slope: f64,
}

/// What the test found: the statistic it decided on and its verdict.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct MotionMatch {
    /// The verdict.
    pub verdict: MotionVerdict,
    /// The statistic with the fixes' climb (`|a|² − 2 g a_d`); false: horizontal `|a_h|²` only.
    pub vertical: bool,
    /// Its figures.
    pub stat: MotionStat,
}

#[derive(Debug, Clone, Copy, Default)]
struct Moments {
    n: u64,
    excited: u64,
    excited_accel: u64,
    sx: f64,
    sy: f64,
    sxx: f64,
    syy: f64,
    sxy: f64,
}

impl Moments {
    fn add(&mut self, x: f64, y: f64) {
        // The accelerometer's zero is its mean (its bias and scale shift it): judged once a few windows have
        // made one.
        if self.n >= 10 && (x - self.sx / self.n as f64).abs() >= EXCITED_M2PS4 {
            self.excited_accel += 1;
        }
        self.n += 1;
        if y.abs() >= EXCITED_M2PS4 {
            self.excited += 1;
        }
        self.sx += x;
        self.sy += y;
        self.sxx += x * x;
        self.syy += y * y;
        self.sxy += x * y;
    }

    fn stat(&self, window_s: f64) -> MotionStat {
        let n = self.n as f64;
        let (mut correlation, mut slope) = (0.0, 0.0);
        if self.n >= 2 {
            let vx = self.sxx - self.sx * self.sx / n;
            let vy = self.syy - self.sy * self.sy / n;
            let c = self.sxy - self.sx * self.sy / n;
            if vx > 0.0 && vy > 0.0 {
                correlation = c / (vx * vy).sqrt();
                slope = c / vy;
            }
        }
        MotionStat {
            window_s,
            windows: self.n,
            excited: self.excited,
            excited_accel: self.excited_accel,
            correlation,
            slope,
        }
    }
}

/// The fixes' velocity at a window's end.
#[derive(Debug, Clone, Copy)]
struct FixEnd {
    t_s: f64,
    v_ned_mps: Vector3<f64>,
    climb: bool,
}

/// One window length's series.
#[derive(Debug, Clone, Copy, Default)]
struct Series {
    window_s: f64,
    start: Option<FixEnd>,
    horizontal: Moments,
    full: Moments,
}

/// The accumulating test: samples and fixes in, [`MotionMatch`] out.
#[derive(Debug, Clone)]
pub struct MotionTest {
    gravity_mps2: f64,
    /// The samples' times and the running sum of their specific force and their count up to each.
    ring: VecDeque<(f64, Vector3<f64>, u64)>,
    sum_f: Vector3<f64>,
    count: u64,
    /// Fixes not yet reached by the samples, in time order.
    pending: VecDeque<FixEnd>,
    last_t_s: Option<f64>,
    series: [Series; WINDOWS_S.len()],
}

impl MotionTest {
    /// An empty test at this gravity, m/s².
    pub fn new(gravity_mps2: f64) -> Self {
        Self {
            gravity_mps2,
            ring: VecDeque::new(),
            sum_f: Vector3::zeros(),
            count: 0,
            pending: VecDeque::new(),
            last_t_s: None,
            series: WINDOWS_S.map(|window_s| Series {
                window_s,
                ..Series::default()
            }),
        }
    }

    /// One accelerometer sample (specific force, m/s², any frame fixed to the module), in time order.
    pub fn sample(&mut self, t_s: f64, f_mps2: &Vector3<f64>) {
        if !t_s.is_finite() || !f_mps2.iter().all(|x| x.is_finite()) {
            return;
        }
        self.sum_f += f_mps2;
        self.count += 1;
        self.ring.push_back((t_s, self.sum_f, self.count));
        while self.ring.front().is_some_and(|(t, _, _)| *t < t_s - RING_S) {
            self.ring.pop_front();
        }
        while let Some(fix) = self.pending.front().copied() {
            if fix.t_s > t_s {
                break;
            }
            self.pending.pop_front();
            self.take(fix);
        }
    }

    /// One fix, in any order (one older than the newest taken, or repeating it, is left out).
    pub fn fix(&mut self, fix: &GnssFix) {
        if fix.implausible().is_some() {
            return;
        }
        let Some(v) = fix.velocity_ned_mps() else {
            return;
        };
        let end = FixEnd {
            t_s: fix.t_s,
            v_ned_mps: v,
            climb: fix.climb_mps.is_some(),
        };
        let pos = self.pending.partition_point(|f| f.t_s < end.t_s);
        if self.pending.get(pos).is_some_and(|f| f.t_s == end.t_s) {
            return;
        }
        self.pending.insert(pos, end);
        if let Some(&(newest, _, _)) = self.ring.back() {
            while let Some(f) = self.pending.front().copied() {
                if f.t_s > newest {
                    break;
                }
                self.pending.pop_front();
                self.take(f);
            }
        }
        // A file far ahead of the samples: keep what a window can need, not the whole file.
        while self.pending.len() > 256 {
            self.pending.pop_back();
        }
    }

    /// The running sum and count of the samples up to `t_s`; `None` before the ring.
    fn sum_at(&self, t_s: f64) -> Option<(Vector3<f64>, u64)> {
        let pos = self.ring.partition_point(|(t, _, _)| *t <= t_s);
        if pos == 0 {
            return None;
        }
        self.ring.get(pos - 1).map(|(_, s, n)| (*s, *n))
    }

    fn take(&mut self, fix: FixEnd) {
        if self.last_t_s.is_some_and(|t| fix.t_s <= t) {
            return;
        }
        self.last_t_s = Some(fix.t_s);
        for i in 0..self.series.len() {
            self.take_into(i, fix);
        }
    }

    fn take_into(&mut self, i: usize, fix: FixEnd) {
        let series = self.series[i];
        let Some(start) = series.start else {
            self.series[i].start = Some(fix);
            return;
        };
        let dt = fix.t_s - start.t_s;
        if dt > series.window_s * MAX_WINDOW_RATIO {
            self.series[i].start = Some(fix);
            return;
        }
        if dt < series.window_s {
            return;
        }
        self.series[i].start = Some(fix);
        let (Some((s0, n0)), Some((s1, n1))) = (self.sum_at(start.t_s), self.sum_at(fix.t_s))
        else {
            return;
        };
        if n1 < n0 + MIN_WINDOW_SAMPLES {
            return;
        }
        let f_mean = (s1 - s0) / (n1 - n0) as f64;
        let g = self.gravity_mps2;
        let x = f_mean.norm_squared() - g * g;
        let a = (fix.v_ned_mps - start.v_ned_mps) / dt;
        let a_h2 = a.x * a.x + a.y * a.y;
        let series = &mut self.series[i];
        series.horizontal.add(x, a_h2);
        if start.climb && fix.climb {
            series.full.add(x, a_h2 + a.z * a.z - 2.0 * g * a.z);
        }
    }

    /// What the windows so far say. Any statistic correlating says the fixes belong (the horizontal one can
    /// be hidden by a noisy climb, the full one is the boat's; the longer window is the noisy receiver's);
    /// another motion needs every statistic that has the windows and the fixes' excitation to say so to
    /// correlate below [`FOREIGN_CORRELATION`]. Accelerations the accelerometer alone shows, uncorrelated, are
    /// [`MotionVerdict::Weak`]: a rough road's bumps also move its norm (2 g times the vertical), which the
    /// fixes do not see.
    pub fn result(&self) -> MotionMatch {
        let stats: Vec<(bool, MotionStat)> = self
            .series
            .iter()
            .flat_map(|s| {
                [
                    (false, s.horizontal.stat(s.window_s)),
                    (true, s.full.stat(s.window_s)),
                ]
            })
            .collect();
        let enough = |s: &MotionStat| s.windows >= MIN_WINDOWS;
        let speaks = |s: &MotionStat| enough(s) && s.excited >= MIN_EXCITED;
        let shaken = |s: &MotionStat| enough(s) && s.excited_accel >= MIN_EXCITED;
        let best = stats
            .iter()
            .filter(|(_, s)| enough(s))
            .max_by(|a, b| a.1.correlation.total_cmp(&b.1.correlation))
            .copied();
        let Some((vertical, stat)) = best else {
            return MotionMatch {
                verdict: MotionVerdict::Undecided,
                vertical: false,
                stat: self.series[0].horizontal.stat(self.series[0].window_s),
            };
        };
        let verdict = if stat.correlation >= BELONGS_CORRELATION {
            MotionVerdict::Belongs
        } else if !stats.iter().any(|(_, s)| speaks(s) || shaken(s)) {
            MotionVerdict::Undecided
        } else if !stats.iter().any(|(_, s)| speaks(s)) {
            MotionVerdict::Weak
        } else if stats
            .iter()
            .filter(|(_, s)| speaks(s))
            .all(|(_, s)| s.correlation < FOREIGN_CORRELATION)
        {
            MotionVerdict::Foreign
        } else {
            MotionVerdict::Weak
        };
        // The figures said are the deciding statistic's: for a refusal, the most excited one that speaks.
        let (vertical, stat) = if verdict == MotionVerdict::Foreign {
            stats
                .iter()
                .filter(|(_, s)| speaks(s))
                .max_by_key(|(_, s)| s.excited)
                .copied()
                .unwrap_or((vertical, stat))
        } else {
            (vertical, stat)
        };
        MotionMatch {
            verdict,
            vertical,
            stat,
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};

    const G: f64 = 9.81;

    /// Timed vectors: samples' specific force or the nav velocity.
    type Series3 = Vec<(f64, Vector3<f64>)>;

    /// A seeded synthetic drive: brakings and accelerations of random sizes, turns, vertical bumps; the module
    /// tilted and yawing with the vehicle; samples at 50 Hz with vibration, returned with the nav velocity.
    fn drive(seed: u64, duration_s: f64, excited: bool) -> (Series3, Series3) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let unit = Normal::new(0.0_f64, 1.0).unwrap();
        let dt = 0.02;
        let n = (duration_s / dt) as usize;
        let (mut speed, mut yaw) = (10.0_f64, 0.0_f64);
        let (mut a_long, mut yaw_rate, mut next_s) = (0.0_f64, 0.0_f64, 0.0_f64);
        // Bumps and swells: each drive's own frequency and phase.
        let (w, phase) = (
            1.5 + unit.sample(&mut rng).abs(),
            3.0 * unit.sample(&mut rng),
        );
        let mut samples = Vec::with_capacity(n);
        let mut vel = Vec::with_capacity(n);
        for i in 0..n {
            let t = i as f64 * dt;
            if t >= next_s {
                // A new manoeuvre every 3-8 s.
                next_s = t + 3.0 + 5.0 * unit.sample(&mut rng).abs().min(1.0);
                if excited {
                    a_long = 1.5 * unit.sample(&mut rng);
                    yaw_rate = 0.15 * unit.sample(&mut rng);
                } else {
                    (a_long, yaw_rate) = (0.0, 0.0);
                }
            }
            if speed < 2.0 {
                a_long = a_long.abs();
            }
            if speed > 25.0 {
                a_long = -a_long.abs();
            }
            speed += a_long * dt;
            yaw += yaw_rate * dt;
            let heave = if excited { 0.3 } else { 0.0 };
            let a_d = heave * (w * t + phase).sin();
            let a = Vector3::new(
                a_long * yaw.cos() - speed * yaw_rate * yaw.sin(),
                a_long * yaw.sin() + speed * yaw_rate * yaw.cos(),
                a_d,
            );
            let v = Vector3::new(
                speed * yaw.cos(),
                speed * yaw.sin(),
                -0.3 / w * (w * t + phase).cos(),
            );
            let f_nav = a - Vector3::new(0.0, 0.0, G);
            // Body: yawed with the vehicle, tilted 5° and 3° by the mount.
            let r = nalgebra::Rotation3::from_euler_angles(0.05, 0.09, yaw);
            let f = r.inverse() * f_nav + Vector3::from_fn(|_, _| 0.45 * unit.sample(&mut rng));
            samples.push((t, f));
            vel.push((t, v));
        }
        (samples, vel)
    }

    fn run(
        samples: &[(f64, Vector3<f64>)],
        vel: &[(f64, Vector3<f64>)],
        rate_hz: f64,
        noise_mps: f64,
        climb: bool,
        seed: u64,
    ) -> MotionMatch {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5eed);
        let noise = Normal::new(0.0, noise_mps).unwrap();
        let step = ((1.0 / rate_hz) / 0.02).round() as usize;
        let mut test = MotionTest::new(G);
        for (i, (t, f)) in samples.iter().enumerate() {
            test.sample(*t, f);
            if i % step == 0 && i < vel.len() {
                let v = vel[i].1 + Vector3::from_fn(|_, _| noise.sample(&mut rng));
                let speed = v.x.hypot(v.y);
                test.fix(&GnssFix {
                    t_s: vel[i].0,
                    speed_mps: speed,
                    track_deg: Some(v.y.atan2(v.x).to_degrees().rem_euclid(360.0)),
                    climb_mps: climb.then_some(-v.z),
                });
            }
        }
        test.result()
    }

    /// Known answer: this drive's fixes belong (correlation high, slope near 1), another seed's drive's are
    /// foreign (correlation near 0), with and without a climb, at 5 Hz and at a noisy 1 Hz; a drive at
    /// constant speed straight ahead with its own file cannot tell (undecided, never foreign), and the
    /// accelerated drive with the cruise's file is weak (said, not refused).
    #[test]
    fn own_fixes_belong_and_another_drives_do_not() {
        for seed in 1..=4 {
            let (samples, vel) = drive(seed, 300.0, true);
            let (_, other) = drive(seed + 100, 300.0, true);
            for (rate, noise, climb) in [(5.0, 0.05, true), (5.0, 0.05, false), (1.0, 0.3, true)] {
                let own = run(&samples, &vel, rate, noise, climb, seed);
                assert_eq!(
                    own.verdict,
                    MotionVerdict::Belongs,
                    "seed {seed} {rate} Hz: {own:?}"
                );
                if noise < 0.1 {
                    assert!(own.stat.slope > 0.6 && own.stat.slope < 1.3, "{own:?}");
                }
                let foreign = run(&samples, &other, rate, noise, climb, seed);
                assert_eq!(
                    foreign.verdict,
                    MotionVerdict::Foreign,
                    "seed {seed} {rate} Hz: {foreign:?}"
                );
                assert!(
                    foreign.stat.correlation < FOREIGN_CORRELATION,
                    "{foreign:?}"
                );
            }
            // A cruise: nothing to tell from; its own flat file is never called foreign.
            let (flat, flat_vel) = drive(seed, 300.0, false);
            let r = run(&flat, &flat_vel, 5.0, 0.05, false, seed);
            assert_ne!(r.verdict, MotionVerdict::Foreign, "{r:?}");
            assert_eq!(r.verdict, MotionVerdict::Undecided, "{r:?}");
            // The cruise's file on the excited drive: accelerations the fixes do not show, said (weak).
            let r = run(&samples, &flat_vel, 5.0, 0.05, false, seed);
            assert_eq!(r.verdict, MotionVerdict::Weak, "{r:?}");
            assert!(r.stat.excited_accel >= MIN_EXCITED, "{r:?}");
        }
    }

    /// Fixes that arrive after later samples (a receiver's latency) are taken at their stamps; too few
    /// windows say nothing.
    #[test]
    fn late_fixes_and_short_drives() {
        let (samples, vel) = drive(7, 300.0, true);
        let mut test = MotionTest::new(G);
        let step = 10;
        for (i, (t, f)) in samples.iter().enumerate() {
            test.sample(*t, f);
            // Each fix handed 0.5 s (25 samples) after its stamp.
            if i >= 25 && (i - 25) % step == 0 {
                let v = vel[i - 25].1;
                test.fix(&GnssFix {
                    t_s: vel[i - 25].0,
                    speed_mps: v.x.hypot(v.y),
                    track_deg: Some(v.y.atan2(v.x).to_degrees().rem_euclid(360.0)),
                    climb_mps: Some(-v.z),
                });
            }
        }
        let r = test.result();
        assert_eq!(r.verdict, MotionVerdict::Belongs, "{r:?}");
        assert!(r.stat.windows > 120, "{r:?}");
        let short = run(&samples[..2000], &vel[..2000], 5.0, 0.05, true, 7);
        assert_eq!(short.verdict, MotionVerdict::Undecided, "{short:?}");
    }
}
