//! An honest 1σ for a plain (one-sample, tilt-compensated) heading: what the calibration predicts, plus what
//! the sample's own noise and an unseen acceleration can do to it.
//!
//! A plain heading takes down from the specific force `f`. Its error has three parts, independent, summed in
//! quadrature:
//! - the calibration's predicted heading error (Sun & Fang 2009, eq. 11's residual error carried to heading);
//! - the magnetometer's noise across the horizontal field: `σ_m / B_h` rad, with `B_h = |m| cos(dip)`;
//! - a tilt error `δ` (rad) of the down vector, which turns the field's vertical part into the horizontal and
//!   moves the heading by up to `δ · tan(dip)`. `δ` comes from the accelerometer's noise and from any
//!   acceleration the sample cannot tell from gravity: `| |f| − g | / g` (the part along `f`'s magnitude; as
//!   an RMS over the window too, since a sway's orbit or a brake turns its acceleration from along `f` to
//!   across it and an acceleration's direction is not known, its size is taken as the tilt) and the spread of
//!   `f` per axis over a short window before the row (the accelerometer's noise, a vibration or a sway that
//!   changes `f`'s direction without changing its size; a rotation shows there too, so the σ is
//!   conservative for a second after the module turns).
//!
//! The noises are measured from the window itself (the spread of `|m|` is the magnetometer's noise along the
//! field, the same per axis for an isotropic noise; the spread of `f` holds the accelerometer's noise), so
//! nothing here assumes a sensor's data sheet.

use nalgebra::Vector3;

/// The accelerometer's scale error a calibration may leave in `|f|` at rest, as a fraction of g: below it a
/// window's `|f|² − g²` is not read as a held acceleration.
const SCALE_ALLOWANCE: f64 = 0.005;

/// The samples before a row that its spread and its acceleration's RMS are taken over.
#[derive(Debug, Clone)]
pub struct PlainSigma {
    window_s: f64,
    spread_window_s: f64,
    gravity: f64,
    samples: std::collections::VecDeque<(f64, Vector3<f64>, f64)>,
}

/// The parts of a plain heading's 1σ, degrees.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlainSigmaParts {
    /// The calibration's predicted heading error, degrees.
    pub calibration_deg: f64,
    /// The magnetometer's noise over the horizontal field, degrees.
    pub field_noise_deg: f64,
    /// The tilt error's effect on heading (accelerometer noise and unseen acceleration), degrees.
    pub tilt_deg: f64,
    /// All three in quadrature, degrees.
    pub heading_sigma_deg: f64,
}

/// A plain heading's 1σ, degrees, from its parts (all in radians except `calibration_deg`).
///
/// `field_noise` and `horizontal_field` in one unit; `tilt_rad` the 1σ tilt error of the down vector.
pub fn plain_heading_sigma_deg(
    calibration_deg: f64,
    field_noise: f64,
    horizontal_field: f64,
    tilt_rad: f64,
    dip_deg: f64,
) -> PlainSigmaParts {
    let field_noise_deg = (field_noise / horizontal_field).to_degrees();
    let tilt_deg = (tilt_rad * dip_deg.to_radians().tan().abs()).to_degrees();
    PlainSigmaParts {
        calibration_deg,
        field_noise_deg,
        tilt_deg,
        heading_sigma_deg: (calibration_deg.powi(2) + field_noise_deg.powi(2) + tilt_deg.powi(2))
            .sqrt(),
    }
}

impl PlainSigma {
    /// The spread of `f` and `|m|` over `spread_window_s` seconds before (and including) each row, the RMS of
    /// `|f| − g` over `window_s` (≥ `spread_window_s`); `gravity` in the accelerometer's unit (the
    /// calibration's reference `Q`).
    pub fn new(spread_window_s: f64, window_s: f64, gravity: f64) -> Self {
        Self {
            window_s: window_s.max(spread_window_s),
            spread_window_s,
            gravity,
            samples: std::collections::VecDeque::new(),
        }
    }

    /// One row's corrected specific force and field (body axes), its plain dip, and the calibration's
    /// predicted heading error: the row's 1σ parts. A row out of time order restarts the window.
    pub fn push(
        &mut self,
        t_s: f64,
        accel: &Vector3<f64>,
        field: &Vector3<f64>,
        dip_deg: f64,
        calibration_deg: f64,
    ) -> PlainSigmaParts {
        if self.samples.back().is_some_and(|&(t, _, _)| !(t_s >= t)) {
            self.samples.clear();
        }
        self.samples.push_back((t_s, *accel, field.norm()));
        while self
            .samples
            .front()
            .is_some_and(|&(t, _, _)| t < t_s - self.window_s)
        {
            self.samples.pop_front();
        }
        let recent: Vec<_> = self
            .samples
            .iter()
            .filter(|&&(t, _, _)| t >= t_s - self.spread_window_s)
            .collect();
        let n = recent.len() as f64;
        // Sample spread (n − 1); with one sample there is none to see, only the magnitude's offset.
        let (accel_spread, field_noise) = if recent.len() >= 2 {
            let mean_f = recent.iter().map(|s| s.1).sum::<Vector3<f64>>() / n;
            let mean_m = recent.iter().map(|s| s.2).sum::<f64>() / n;
            let var_f = recent
                .iter()
                .map(|s| (s.1 - mean_f).norm_squared())
                .sum::<f64>()
                / (n - 1.0);
            let var_m = recent.iter().map(|s| (s.2 - mean_m).powi(2)).sum::<f64>() / (n - 1.0);
            // Per axis: only a tilt about the horizontal field's direction moves the heading.
            ((var_f / 3.0).sqrt(), var_m.sqrt())
        } else {
            (0.0, 0.0)
        };
        let g = self.gravity;
        let mean_square_offset = self
            .samples
            .iter()
            .map(|s| (s.1.norm() - g).powi(2))
            .sum::<f64>()
            / self.samples.len() as f64;
        let magnitude_offset = (accel.norm() - g).abs().max(mean_square_offset.sqrt());
        // A horizontal acceleration `a` held through the window (a bend, a long brake) shows in `|f| − g` only
        // as a²/2g, but in `|f|² − g²` as a² itself: read back as a tilt of a/g, above what the noise and the
        // calibration's scale error make of `|f|² − g²` (measured on the example drive's plain rows: 68.4 % of
        // the moving ones within 2σ without it).
        let mean_excess = self
            .samples
            .iter()
            .map(|s| s.1.norm_squared() - g * g)
            .sum::<f64>()
            / self.samples.len() as f64;
        // Noise adds its variance to the mean (3σ² over three axes); its scatter around it (2g·σ/√n) is not
        // taken off: a held acceleration that small cannot be told from the noise, and it may be there.
        let floor = 3.0 * accel_spread.powi(2) + 2.0 * g * SCALE_ALLOWANCE * g;
        let held = (mean_excess - floor).max(0.0).sqrt();
        let tilt_rad = (accel_spread.powi(2) + magnitude_offset.powi(2) + held.powi(2)).sqrt() / g;
        let horizontal = field.norm() * dip_deg.to_radians().cos();
        plain_heading_sigma_deg(calibration_deg, field_noise, horizontal, tilt_rad, dip_deg)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_distr::{Distribution, Normal};

    #[test]
    fn the_parts_are_the_known_answers() {
        // Noise 0.05 over a 25 horizontal field: 0.002 rad = 0.1146°. Tilt 0.01 rad at 45° dip: 0.5730°.
        let p = plain_heading_sigma_deg(0.2, 0.05, 25.0, 0.01, 45.0);
        assert!((p.field_noise_deg - 0.002f64.to_degrees()).abs() < 1e-12);
        assert!((p.tilt_deg - 0.01f64.to_degrees()).abs() < 1e-12);
        let total = (0.04 + p.field_noise_deg.powi(2) + p.tilt_deg.powi(2)).sqrt();
        assert!((p.heading_sigma_deg - total).abs() < 1e-12);
        // Level field: no tilt effect.
        assert_eq!(
            plain_heading_sigma_deg(0.2, 0.0, 25.0, 0.01, 0.0).heading_sigma_deg,
            0.2
        );
    }

    #[test]
    fn a_still_sample_claims_its_noise_and_a_held_acceleration_its_tilt() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let (sa, sm) = (0.02, 0.1);
        let na = Normal::new(0.0, sa).unwrap();
        let nm = Normal::new(0.0, sm).unwrap();
        let dip = 60f64.to_radians();
        let m0 = Vector3::new(50.0 * dip.cos(), 0.0, 50.0 * dip.sin());
        let g = 9.80665;
        let mut s = PlainSigma::new(0.5, 1.0, g);
        let mut last = None;
        for i in 0..200 {
            let f = Vector3::new(
                na.sample(&mut rng),
                na.sample(&mut rng),
                -g + na.sample(&mut rng),
            );
            let m = m0
                + Vector3::new(
                    nm.sample(&mut rng),
                    nm.sample(&mut rng),
                    nm.sample(&mut rng),
                );
            last = Some(s.push(i as f64 * 0.01, &f, &m, 60.0, 0.1));
        }
        let p = last.unwrap();
        // Field noise: σ_m / B_h = 0.1 / 25 rad.
        let want_m = (sm / 25.0f64).to_degrees();
        assert!((p.field_noise_deg / want_m - 1.0).abs() < 0.25, "{p:?}");
        // Tilt: two axes' noise over g, times tan 60°, plus a magnitude offset of order σ_a.
        let want_t = (sa / g * 60f64.to_radians().tan()).to_degrees();
        assert!(
            p.tilt_deg > 0.7 * want_t && p.tilt_deg < 2.5 * want_t,
            "{p:?} {want_t}"
        );
        // A 2 m/s² forward acceleration begun 0.1 s before the row (a true tilt error of atan(2/g) = 0.2 rad):
        // |f| − g is only 0.2 m/s², the window's spread shows the rest.
        let mut s = PlainSigma::new(0.5, 1.0, g);
        let mut p = None;
        for i in 0..100 {
            let ax = if i >= 90 { 2.0 } else { 0.0 };
            let f = Vector3::new(ax + rng.random_range(-1e-6..1e-6), 0.0, -g);
            p = Some(s.push(i as f64 * 0.01, &f, &m0, 60.0, 0.1));
        }
        let p = p.unwrap();
        let tilt_rad = (p.tilt_deg / 60f64.to_radians().tan()).to_radians();
        assert!(tilt_rad > 0.05 && tilt_rad < 0.3, "{p:?}");
    }

    #[test]
    fn a_held_acceleration_claims_its_tilt() {
        // A bend's 3 m/s² held for 2 s (longer than the window): no spread left to see it, and |f| − g is only
        // 0.44 m/s²; |f|² − g² is a² = 9 (m/s²)². The true tilt error is atan(3/g) = 0.297 rad (before: 0.045).
        let g = 9.80665;
        let m0 = Vector3::new(25.0, 0.0, 43.3);
        let mut s = PlainSigma::new(0.5, 1.0, g);
        let mut p = None;
        for i in 0..200 {
            let ay = if i >= 100 { 3.0 } else { 0.0 };
            p = Some(s.push(i as f64 * 0.01, &Vector3::new(0.0, ay, -g), &m0, 60.0, 0.1));
        }
        let p = p.unwrap();
        let tilt_rad = (p.tilt_deg / 60f64.to_radians().tan()).to_radians();
        let truth = (3.0 / g).atan();
        assert!(
            tilt_rad > 0.9 * truth && tilt_rad < 1.5 * truth,
            "{tilt_rad} against {truth}"
        );
    }

    #[test]
    fn a_row_out_of_order_restarts_the_window() {
        let g = 9.80665;
        let m = Vector3::new(25.0, 0.0, 43.3);
        let mut s = PlainSigma::new(0.5, 1.0, g);
        s.push(1.0, &Vector3::new(3.0, 0.0, -g), &m, 60.0, 0.1);
        let p = s.push(0.5, &Vector3::new(0.0, 0.0, -g), &m, 60.0, 0.1);
        assert_eq!(p.heading_sigma_deg, 0.1);
    }
}
