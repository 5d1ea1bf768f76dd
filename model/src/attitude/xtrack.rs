//! The served down's tilt error measured against the fixes: the accelerometer's specific force levelled on the
//! served down, integrated between two fixes, against the fixes' change of velocity. On land the horizontal
//! specific force is the acceleration (`v·ψ̇` across the track, `dv/dt` along it) and the two agree within the
//! fixes' and the accelerometer's noise; where the served down is off by `ε` the levelled force carries `g·ε`
//! more (a hull's roll that the road model does not follow). Over a baseline `T` the misfit `R` (m/s) has
//! `E[R Rᵀ] = T² g² E[ε εᵀ] + 2 σᵥ² I + q² T I` (σᵥ the fixes' velocity noise, q the accelerometer's noise
//! density): fixes at two baselines (each to the next, and about [`LONG_S`] apart) over the newest
//! [`WINDOW_S`] tell the tilt's part from the fixes' noise without knowing σᵥ (a receiver noisier than declared
//! must not read as a tilt; at sea the road model's innovations, and with them its matched noise, carry the
//! hull's misfit). Only where the fixes come at least [`MIN_RATIO`] times within [`LONG_S`]: at 1 Hz a wave's
//! roll changes within the longer baseline a slower rate would need.
//!
//! What it measures is the misfit of the served down, whatever its cause: an antenna far from the module on a
//! rotating hull adds its lever's acceleration, a wrong `τ` the acceleration over it.

use std::collections::VecDeque;

use nalgebra::{Matrix2, Vector2};

/// The newest fixes measured over, s.
const WINDOW_S: f64 = 5.0;
/// The longer baseline, s.
const LONG_S: f64 = 1.0;
/// Least ratio of the longer baseline to the fixes' spacing.
const MIN_RATIO: f64 = 3.0;
/// Least pairs at each baseline for a measurement.
const MIN_PAIRS: usize = 8;
/// A gap in the samples longer than this restarts the integral, s.
const MAX_GAP_S: f64 = 0.25;
/// A measurement is served for this long after its newest fix, s.
const FRESH_S: f64 = 2.0;

/// See the module documentation.
#[derive(Debug, Clone, Default)]
pub(super) struct ForceFit {
    /// Sample time and the levelled horizontal specific force's integral (m/s, from any origin).
    integral: VecDeque<(f64, Vector2<f64>)>,
    /// The last sample's time and force.
    last: Option<(f64, Vector2<f64>)>,
    /// Fixes: time on the samples' clock and NE velocity, m/s.
    fixes: VecDeque<(f64, Vector2<f64>)>,
    /// The newest measurement: its newest fix's time and the tilt's covariance in the NE frame, (m/s²)².
    measured: Option<(f64, Matrix2<f64>)>,
}

impl ForceFit {
    /// A sample's specific force in the level NE frame (m/s²) at `t_s`.
    pub(super) fn sample(&mut self, t_s: f64, f_ne: Vector2<f64>) {
        match self.last {
            Some((t0, f0)) if t_s > t0 && t_s - t0 <= MAX_GAP_S => {
                let u0 = self.integral.back().map_or_else(Vector2::zeros, |b| b.1);
                self.integral
                    .push_back((t_s, u0 + (f0 + f_ne) * (0.5 * (t_s - t0))));
            }
            Some((t0, _)) if t_s <= t0 => return,
            _ => {
                self.integral.clear();
                self.integral.push_back((t_s, Vector2::zeros()));
            }
        }
        self.last = Some((t_s, f_ne));
        while self
            .integral
            .front()
            .is_some_and(|(t, _)| t_s - t > WINDOW_S + 2.0 * LONG_S + 1.0)
        {
            self.integral.pop_front();
        }
    }

    /// A fix's NE velocity (m/s) at `t_s` on the samples' clock (its stamp plus `τ`); `accel_var` is the
    /// accelerometer's noise density squared, (m/s²)²/Hz.
    pub(super) fn fix(&mut self, t_s: f64, v_ne: Vector2<f64>, accel_var: f64) {
        if self.fixes.back().is_some_and(|(t, _)| *t >= t_s) {
            return;
        }
        self.fixes.push_back((t_s, v_ne));
        while self
            .fixes
            .front()
            .is_some_and(|(t, _)| t_s - t > WINDOW_S + LONG_S)
        {
            self.fixes.pop_front();
        }
        if let Some(c) = self.measure(accel_var) {
            self.measured = Some((t_s, c));
        }
    }

    /// The served down's tilt error, its covariance in the NE frame (rad², at gravity `g_mps2`), from a
    /// measurement whose newest fix is at most [`FRESH_S`] before `now_s`.
    pub(super) fn tilt_cov_ne(&self, now_s: f64, g_mps2: f64) -> Option<Matrix2<f64>> {
        let (t, c) = self.measured?;
        (now_s - t <= FRESH_S && now_s >= t - FRESH_S).then(|| c / (g_mps2 * g_mps2))
    }

    /// The integral at `t_s`, linear between samples; none outside them.
    fn integral_at(&self, t_s: f64) -> Option<Vector2<f64>> {
        let k = self.integral.partition_point(|(t, _)| *t < t_s);
        let (t1, u1) = *self.integral.get(k)?;
        if t1 == t_s {
            return Some(u1);
        }
        let (t0, u0) = *self.integral.get(k.checked_sub(1)?)?;
        Some(u0 + (u1 - u0) * ((t_s - t0) / (t1 - t0)))
    }

    /// The tilt's part of the misfit, (m/s²)² (positive semi-definite), over the newest [`WINDOW_S`].
    fn measure(&self, accel_var: f64) -> Option<Matrix2<f64>> {
        let newest = self.fixes.back()?.0;
        let n = self.fixes.len();
        let misfit = |i: usize, j: usize| -> Option<(Matrix2<f64>, f64)> {
            let (ti, vi) = self.fixes[i];
            let (tj, vj) = self.fixes[j];
            let r = (self.integral_at(tj)? - self.integral_at(ti)?) - (vj - vi);
            let t = tj - ti;
            // The accelerometer's own noise integrated over the baseline.
            Some((
                r * r.transpose() - Matrix2::identity() * (accel_var * t),
                t * t,
            ))
        };
        let (mut short, mut long) = ((Matrix2::zeros(), 0.0, 0usize), (Matrix2::zeros(), 0.0, 0));
        let mut spacing = 0.0;
        let mut i_long = 0;
        for j in 1..n {
            if newest - self.fixes[j - 1].0 > WINDOW_S {
                continue;
            }
            if let Some((m, t2)) = misfit(j - 1, j) {
                short.0 += m;
                short.1 += t2;
                short.2 += 1;
                spacing += t2.sqrt();
            }
            // The latest fix at least LONG_S before this one.
            while i_long + 1 < j && self.fixes[j].0 - self.fixes[i_long + 1].0 >= LONG_S {
                i_long += 1;
            }
            let tl = self.fixes[j].0 - self.fixes[i_long].0;
            if tl >= LONG_S && newest - self.fixes[i_long].0 <= WINDOW_S + LONG_S {
                if let Some((m, t2)) = misfit(i_long, j) {
                    long.0 += m;
                    long.1 += t2;
                    long.2 += 1;
                }
            }
        }
        if short.2 < MIN_PAIRS || long.2 < MIN_PAIRS {
            return None;
        }
        let (ns, nl) = (short.2 as f64, long.2 as f64);
        if LONG_S < MIN_RATIO * spacing / ns {
            return None;
        }
        let (t2s, t2l) = (short.1 / ns, long.1 / nl);
        let c = (long.0 / nl - short.0 / ns) / (t2l - t2s);
        Some(psd(&c))
    }
}

/// The symmetric part of `m` with its negative eigenvalues set to zero.
pub(super) fn psd(m: &Matrix2<f64>) -> Matrix2<f64> {
    let s = (m + m.transpose()) * 0.5;
    let e = s.symmetric_eigen();
    let d = Matrix2::from_diagonal(&e.eigenvalues.map(|x| x.max(0.0)));
    e.eigenvectors * d * e.eigenvectors.transpose()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, StandardNormal};

    /// A vehicle turning and braking at 100 Hz, fixes at `rate_hz` with white noise `noise_mps` per component;
    /// the levelled force off by `tilt_rad` (about north, rolling at `roll_period_s`; steady when 0).
    fn run(rate_hz: f64, noise_mps: f64, tilt_rad: f64, roll_period_s: f64, seed: u64) -> Vec<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut gauss = move || -> f64 { StandardNormal.sample(&mut rng) };
        let g = 9.81;
        let accel = |t: f64| Vector2::new(1.5 * (0.4 * t).sin(), 2.0 * (0.23 * t).cos());
        let vel = |t: f64| {
            Vector2::new(
                10.0 - 1.5 / 0.4 * (0.4 * t).cos(),
                2.0 / 0.23 * (0.23 * t).sin(),
            )
        };
        let q = 0.1f64;
        let mut ff = ForceFit::default();
        let mut out = Vec::new();
        let dt = 0.01;
        let mut next_fix = 0.0;
        for k in 0..6000 {
            let t = k as f64 * dt;
            let eps = if roll_period_s > 0.0 {
                tilt_rad * (std::f64::consts::TAU * t / roll_period_s).sin()
            } else {
                tilt_rad
            };
            let f = accel(t)
                + Vector2::new(0.0, g * eps)
                + Vector2::new(gauss(), gauss()) * (q / dt.sqrt());
            ff.sample(t, f);
            if t >= next_fix {
                next_fix += 1.0 / rate_hz;
                let v = vel(t) + Vector2::new(gauss(), gauss()) * noise_mps;
                ff.fix(t, v, q * q);
            }
            if k % 50 == 0 && t > 10.0 {
                out.push(ff.tilt_cov_ne(t, g).map_or(f64::NAN, |c| c.trace().sqrt()));
            }
        }
        out
    }

    fn rms(x: &[f64]) -> f64 {
        (x.iter().map(|v| v * v).sum::<f64>() / x.len() as f64).sqrt()
    }

    #[test]
    fn a_tilt_error_of_the_levelled_force_is_measured_and_the_fixes_noise_is_not() {
        // A steady 3° error with fixes at 5 Hz, 0.05 m/s: measured 3° within 0.6°.
        let m = run(5.0, 0.05, 3f64.to_radians(), 0.0, 1);
        assert!(m.iter().all(|x| x.is_finite()), "no measurement");
        let got = rms(&m).to_degrees();
        assert!((got - 3.0).abs() < 0.6, "steady 3°: {got:.2}°");
        // A roll of 4° amplitude (2.83° RMS) over 7 s waves.
        let got = rms(&run(5.0, 0.05, 4f64.to_radians(), 7.0, 2)).to_degrees();
        assert!((got - 2.83).abs() < 0.8, "rolling 2.83° RMS: {got:.2}°");
        // No tilt error, a receiver six times noisier than 0.05 m/s: its noise is not taken for a tilt (the
        // noise alone over a 1 s baseline reads as 3.5° of tilt; what is left is the estimate's own spread).
        let got = rms(&run(5.0, 0.3, 0.0, 0.0, 3)).to_degrees();
        assert!(got < 2.0, "noise only: {got:.2}°");
        let got = rms(&run(5.0, 0.05, 0.0, 0.0, 4)).to_degrees();
        assert!(got < 0.6, "good receiver, no tilt: {got:.2}°");
        // At 1 Hz the two baselines cannot be told within a wave: no measurement.
        assert!(run(1.0, 0.05, 3f64.to_radians(), 0.0, 5)
            .iter()
            .all(|x| x.is_nan()));
    }
}
