//! The residual heading offset (deviation coefficient A, the lubber line) from the GNSS course while the vehicle
//! drives straight: a constant yaw of the module in the vehicle that no field measurement can see.
//!
//! ## What is assumed
//! - While a road vehicle drives straight, its course over ground is its heading: no side-slip or crab. This
//!   holds for cars and trucks on a road; it does **not** hold on water (leeway and current), where course is
//!   not heading and this estimate must not be used.
//! - The compass heading is turned into a true heading with the declination at the location (the World Magnetic
//!   Model's, or the one given): an error in the declination goes straight into A.
//! - "Straight" is judged from both rates: the GNSS course's (between the neighbouring fixes) and the compass
//!   heading's (over the same span) must both stay below [`HeadingOffsetSettings::max_rate_dps`], above
//!   [`HeadingOffsetSettings::min_speed_mps`] (the course's noise falls with speed).
//!
//! `A = course − (compass + declination)` (`δ = magnetic − compass` of the deviation card), averaged over the
//! straight fixes. Fixes of one straight stretch share its errors (the road's camber, the residual deviation at
//! that heading), so the 1σ is taken from the scatter of the stretches' means, not of the fixes.

use thiserror::Error;

use crate::gnss::GnssFix;
use crate::heading::heading_difference_deg;

/// When a fix counts as driving straight.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeadingOffsetSettings {
    /// Slowest speed, m/s.
    pub min_speed_mps: f64,
    /// Largest rate of the course and of the compass heading, degrees per second.
    pub max_rate_dps: f64,
    /// Largest gap between neighbouring fixes for a rate, seconds.
    pub max_gap_s: f64,
    /// Fewest straight stretches (at different times; each gives one independent mean).
    pub min_stretches: usize,
    /// Fewest straight fixes in all.
    pub min_fixes: usize,
}

impl Default for HeadingOffsetSettings {
    fn default() -> Self {
        Self {
            min_speed_mps: 5.0,
            max_rate_dps: 1.0,
            max_gap_s: 2.5,
            min_stretches: 3,
            min_fixes: 20,
        }
    }
}

/// The estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeadingOffset {
    /// A, degrees, in (−180, 180]: added to the compass heading.
    pub offset_deg: f64,
    /// Its 1σ, degrees.
    pub sigma_deg: f64,
    /// Straight fixes used.
    pub fixes: usize,
    /// Straight stretches.
    pub stretches: usize,
}

/// Why there is no estimate.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum HeadingOffsetError {
    /// Not enough straight driving.
    #[error(
        "the drive has {fixes} GNSS fixes and {stretches} stretches of straight driving above {min_speed_mps} m/s \
         (course and compass heading turning less than {max_rate_dps}°/s); at least {need_fixes} fixes in \
         {need_stretches} stretches are needed: drive straight for longer, on several roads"
    )]
    TooLittleStraight {
        /// Straight fixes found.
        fixes: usize,
        /// Stretches found.
        stretches: usize,
        /// Needed fixes.
        need_fixes: usize,
        /// Needed stretches.
        need_stretches: usize,
        /// The speed threshold, m/s.
        min_speed_mps: f64,
        /// The rate threshold, °/s.
        max_rate_dps: f64,
    },
    /// The declination is not a number.
    #[error("the declination {0} is not a finite number of degrees: give --declination-deg or a location")]
    Declination(f64),
}

/// Half the span over which the course's and the compass heading's rates are taken, seconds.
const RATE_HALF_SPAN_S: f64 = 1.0;

/// Straight fixes within this much course of the stretch's last one, and within a gap, continue it, degrees.
const STRETCH_COURSE_DEG: f64 = 3.0;

/// The compass heading at `t_s`, interpolated between the time-ordered `(t_s, heading_deg)` around it (`None`
/// in a gap of a second or more).
fn heading_at(headings: &[(f64, f64)], t_s: f64) -> Option<f64> {
    let i = headings.partition_point(|h| h.0 < t_s);
    let after = headings.get(i)?;
    let before = headings.get(i.checked_sub(1)?)?;
    let span = after.0 - before.0;
    if !(span > 0.0 && span < 1.0) {
        return None;
    }
    let w = (t_s - before.0) / span;
    Some(before.1 + w * heading_difference_deg(after.1, before.1))
}

/// Estimates A from GNSS velocity fixes and compass headings (magnetic, degrees, with every other correction
/// applied) on the same clock, with the declination (degrees east) at the location.
pub fn estimate_heading_offset(
    fixes: &[GnssFix],
    headings: &[(f64, f64)],
    declination_deg: f64,
    settings: &HeadingOffsetSettings,
) -> Result<HeadingOffset, HeadingOffsetError> {
    if !declination_deg.is_finite() {
        return Err(HeadingOffsetError::Declination(declination_deg));
    }
    let mut headings: Vec<(f64, f64)> = headings
        .iter()
        .copied()
        .filter(|h| h.0.is_finite() && h.1.is_finite())
        .collect();
    headings.sort_by(|a, b| a.0.total_cmp(&b.0));
    let moving = |f: &GnssFix| {
        f.speed_mps >= settings.min_speed_mps && f.track_deg.is_some_and(f64::is_finite)
    };
    // Residuals of the straight fixes, with the index of the stretch each belongs to.
    let mut stretches: Vec<Vec<f64>> = Vec::new();
    // The last straight fix of the open stretch: its time and course.
    let mut last: Option<(f64, f64)> = None;
    for i in 1..fixes.len().saturating_sub(1) {
        let f = &fixes[i];
        // The rates over at least ±RATE_HALF_SPAN_S (the neighbours at 1 Hz; more fixes at 5 or 10 Hz, whose
        // course noise over 0.2 s would otherwise read as turning).
        let lo = fixes[..i]
            .partition_point(|x| x.t_s < f.t_s - RATE_HALF_SPAN_S)
            .min(i - 1);
        let hi = (i + 1 + fixes[i + 1..].partition_point(|x| x.t_s <= f.t_s + RATE_HALF_SPAN_S))
            .saturating_sub(1)
            .max(i + 1);
        let (a, b) = (&fixes[lo], &fixes[hi]);
        let straight = (|| {
            if !(moving(a) && moving(f) && moving(b)) {
                return None;
            }
            let span = b.t_s - a.t_s;
            if !(span > 0.0 && span <= 2.0 * settings.max_gap_s) {
                return None;
            }
            let course_rate = heading_difference_deg(b.track_deg?, a.track_deg?) / span;
            let compass_rate = heading_difference_deg(
                heading_at(&headings, b.t_s)?,
                heading_at(&headings, a.t_s)?,
            ) / span;
            if !(course_rate.abs() <= settings.max_rate_dps
                && compass_rate.abs() <= settings.max_rate_dps)
            {
                return None;
            }
            let compass_true = heading_at(&headings, f.t_s)? + declination_deg;
            Some((
                f.track_deg?,
                heading_difference_deg(f.track_deg?, compass_true),
            ))
        })();
        if let Some((track, r)) = straight {
            // A fix that missed the test does not split a stretch: the same road (within a gap and a few
            // degrees of course) is one stretch, whose errors its fixes share.
            let same = last.is_some_and(|(t, c)| {
                f.t_s - t <= settings.max_gap_s
                    && heading_difference_deg(track, c).abs() <= STRETCH_COURSE_DEG
            });
            if !same {
                stretches.push(Vec::new());
            }
            if let Some(s) = stretches.last_mut() {
                s.push(r);
            }
            last = Some((f.t_s, track));
        }
    }
    let n: usize = stretches.iter().map(Vec::len).sum();
    if n < settings.min_fixes || stretches.len() < settings.min_stretches.max(2) {
        return Err(HeadingOffsetError::TooLittleStraight {
            fixes: n,
            stretches: stretches.len(),
            need_fixes: settings.min_fixes,
            need_stretches: settings.min_stretches.max(2),
            min_speed_mps: settings.min_speed_mps,
            max_rate_dps: settings.max_rate_dps,
        });
    }
    // Residuals are small angles about a common value: average them about the first one (no wrap issue).
    let pivot = stretches[0][0];
    let rel = |r: f64| heading_difference_deg(r, pivot);
    let means: Vec<(f64, usize)> = stretches
        .iter()
        .map(|s| {
            (
                s.iter().map(|&r| rel(r)).sum::<f64>() / s.len() as f64,
                s.len(),
            )
        })
        .collect();
    let mean = means.iter().map(|(m, k)| m * *k as f64).sum::<f64>() / n as f64;
    // Scatter of the stretches' means about the mean, weighted by their fixes; the effective number of
    // independent values is the number of stretches.
    let k = means.len() as f64;
    let var_between = means
        .iter()
        .map(|(m, c)| *c as f64 * (m - mean).powi(2))
        .sum::<f64>()
        / n as f64
        * k
        / (k - 1.0);
    let sigma = (var_between / k).sqrt();
    Ok(HeadingOffset {
        offset_deg: heading_difference_deg(crate::heading::wrap_360(pivot + mean), 0.0),
        sigma_deg: sigma,
        fixes: n,
        stretches: stretches.len(),
    })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_distr::{Distribution, Normal};

    /// A seeded drive: straight legs at random courses joined by turns at 10°/s and stops; GNSS at 1 Hz with
    /// course noise 0.3°·(10 m/s / speed), the compass at 10 Hz reading `true heading − declination − A` plus
    /// 0.3° noise and a ±0.5° residual deviation varying with heading (B sin ψ).
    fn drive(seed: u64, a_deg: f64, decl_deg: f64) -> (Vec<GnssFix>, Vec<(f64, f64)>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let noise = Normal::new(0.0, 1.0).unwrap();
        let mut t = 0.0;
        let mut psi: f64 = rng.random_range(0.0..360.0);
        let mut truth: Vec<(f64, f64, f64)> = Vec::new(); // (t, heading, speed)
        for _leg in 0..8 {
            let speed = rng.random_range(6.0..20.0);
            let len_s = rng.random_range(15.0..40.0);
            let end = t + len_s;
            while t < end {
                truth.push((t, psi, speed));
                t += 0.1;
            }
            // Turn to a new course.
            let turn: f64 = rng.random_range(-170.0..170.0);
            let steps = (turn.abs() / 1.0).ceil() as usize;
            for _ in 0..steps {
                psi = crate::heading::wrap_360(psi + turn.signum() * 1.0);
                truth.push((t, psi, 8.0));
                t += 0.1;
            }
            // A stop: speed 0, no track.
            for _ in 0..50 {
                truth.push((t, psi, 0.0));
                t += 0.1;
            }
        }
        let mut fixes = Vec::new();
        let mut headings = Vec::new();
        for (i, &(t, h, v)) in truth.iter().enumerate() {
            let compass =
                h - decl_deg - a_deg + 0.5 * h.to_radians().sin() + 0.3 * noise.sample(&mut rng);
            headings.push((t, crate::heading::wrap_360(compass)));
            if i % 10 == 0 {
                let sigma = 0.3 * 10.0 / v.max(1.0);
                fixes.push(GnssFix {
                    t_s: t,
                    speed_mps: v,
                    track_deg: (v > 0.5)
                        .then(|| crate::heading::wrap_360(h + sigma * noise.sample(&mut rng))),
                    climb_mps: None,
                });
            }
        }
        (fixes, headings)
    }

    #[test]
    fn a_few_degrees_of_yaw_are_found_within_their_sigma() {
        let mut z = Vec::new();
        for seed in 0..10 {
            let a = -6.0 + 1.3 * seed as f64;
            let (fixes, headings) = drive(seed, a, 4.5);
            let est =
                estimate_heading_offset(&fixes, &headings, 4.5, &HeadingOffsetSettings::default())
                    .unwrap();
            let err = est.offset_deg - a;
            eprintln!(
                "seed {seed}: A {a:+.2}°, estimated {:+.3}° ± {:.3}° ({} fixes, {} stretches)",
                est.offset_deg, est.sigma_deg, est.fixes, est.stretches
            );
            assert!(err.abs() < 0.5, "seed {seed}: {est:?} vs {a}");
            assert!(est.sigma_deg > 0.0 && est.sigma_deg < 0.5, "{est:?}");
            z.push(err / est.sigma_deg);
        }
        // The 1σ is honest: the normalised errors' RMS is about 1 (generous bounds for 10 draws).
        let rms = (z.iter().map(|v| v * v).sum::<f64>() / z.len() as f64).sqrt();
        assert!(rms > 0.3 && rms < 2.5, "normalised RMS {rms}: {z:?}");
    }

    #[test]
    fn turns_and_stops_are_left_out() {
        // Only turning: never straight.
        let mut fixes = Vec::new();
        let mut headings = Vec::new();
        for i in 0..600 {
            let t = f64::from(i) * 0.1;
            let h = crate::heading::wrap_360(t * 10.0);
            headings.push((t, h));
            if i % 10 == 0 {
                fixes.push(GnssFix {
                    t_s: t,
                    speed_mps: 10.0,
                    track_deg: Some(h),
                    climb_mps: None,
                });
            }
        }
        let err =
            estimate_heading_offset(&fixes, &headings, 0.0, &HeadingOffsetSettings::default())
                .unwrap_err();
        assert!(
            matches!(err, HeadingOffsetError::TooLittleStraight { fixes: 0, .. }),
            "{err}"
        );
        assert!(err.to_string().contains("drive straight"));
    }

    #[test]
    fn the_sign_is_the_deviation_cards() {
        // A module turned 3° clockwise reads 3° too much: A = −3°.
        let (fixes, headings) = drive(42, -3.0, 0.0);
        let est =
            estimate_heading_offset(&fixes, &headings, 0.0, &HeadingOffsetSettings::default())
                .unwrap();
        assert!((est.offset_deg + 3.0).abs() < 0.5, "{est:?}");
    }
}
