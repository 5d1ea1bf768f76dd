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
/// applied) on the same clock, with the declination (degrees east) at the location. Every straight fix weighs
/// the same.
pub fn estimate_heading_offset(
    fixes: &[GnssFix],
    headings: &[(f64, f64)],
    declination_deg: f64,
    settings: &HeadingOffsetSettings,
) -> Result<HeadingOffset, HeadingOffsetError> {
    let headings: Vec<(f64, f64, f64)> = headings.iter().map(|&(t, h)| (t, h, f64::NAN)).collect();
    estimate(fixes, &headings, declination_deg, settings, None)
}

/// [`estimate_heading_offset`] with each compass heading's own 1σ (`(t_s, heading_deg, sigma_deg)`, the
/// attitude estimator's) and the receiver's velocity 1σ (m/s, per axis): each straight fix is weighted by the
/// inverse of its residual's variance, `σ_heading² + (σ_v / speed)²` (the course's noise falls with speed; a
/// heading the estimator is unsure of, after a slope change or a manoeuvre, counts less). The 1σ stays the
/// scatter of the stretches' weighted means (a sandwich estimate: honest whatever the weights' own error).
pub fn estimate_heading_offset_weighted(
    fixes: &[GnssFix],
    headings: &[(f64, f64, f64)],
    declination_deg: f64,
    settings: &HeadingOffsetSettings,
    velocity_sigma_mps: f64,
) -> Result<HeadingOffset, HeadingOffsetError> {
    estimate(
        fixes,
        headings,
        declination_deg,
        settings,
        Some(velocity_sigma_mps),
    )
}

fn estimate(
    fixes: &[GnssFix],
    headings: &[(f64, f64, f64)],
    declination_deg: f64,
    settings: &HeadingOffsetSettings,
    velocity_sigma_mps: Option<f64>,
) -> Result<HeadingOffset, HeadingOffsetError> {
    if !declination_deg.is_finite() {
        return Err(HeadingOffsetError::Declination(declination_deg));
    }
    let (headings, sigmas) = by_time(headings);
    // The weight of a straight fix: 1 without σs, else the inverse variance of its residual.
    let weight = |f: &GnssFix| -> f64 {
        let Some(sv) = velocity_sigma_mps else {
            return 1.0;
        };
        let i = sigmas.partition_point(|h| h.0 < f.t_s);
        let sh = [i.checked_sub(1), Some(i)]
            .into_iter()
            .flatten()
            .filter_map(|k| sigmas.get(k))
            .map(|h| h.1)
            .filter(|s| s.is_finite())
            .fold(0.0, f64::max);
        let sc = (sv / f.speed_mps.max(1e-3)).to_degrees();
        let var = sh * sh + sc * sc;
        if var > 0.0 {
            1.0 / var
        } else {
            1.0
        }
    };
    let stretches = straight_stretches(fixes, &headings, declination_deg, settings, &weight);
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
    Ok(combine_stretches(&stretches))
}

/// The finite headings `(t_s, heading_deg)` and their 1σs `(t_s, sigma_deg)`, each sorted by time.
#[allow(clippy::type_complexity)]
fn by_time(headings: &[(f64, f64, f64)]) -> (Vec<(f64, f64)>, Vec<(f64, f64)>) {
    let mut sigmas: Vec<(f64, f64)> = Vec::new();
    let mut kept: Vec<(f64, f64)> = headings
        .iter()
        .copied()
        .filter(|h| h.0.is_finite() && h.1.is_finite())
        .map(|(t, h, s)| {
            sigmas.push((t, s));
            (t, h)
        })
        .collect();
    kept.sort_by(|a, b| a.0.total_cmp(&b.0));
    sigmas.sort_by(|a, b| a.0.total_cmp(&b.0));
    (kept, sigmas)
}

/// The residuals (course − compass true heading) of the straight fixes with their weights, grouped in
/// stretches: one road (within a gap and a few degrees of course) is one stretch, whose errors its fixes share.
fn straight_stretches(
    fixes: &[GnssFix],
    headings: &[(f64, f64)],
    declination_deg: f64,
    settings: &HeadingOffsetSettings,
    weight: &dyn Fn(&GnssFix) -> f64,
) -> Vec<Vec<(f64, f64)>> {
    let mut stretches: Vec<Vec<(f64, f64)>> = Vec::new();
    // The last straight fix of the open stretch: its time and course.
    let mut last: Option<(f64, f64)> = None;
    for i in 1..fixes.len().saturating_sub(1) {
        let f = &fixes[i];
        let Some((track, r)) = straight_residual(fixes, i, headings, declination_deg, settings)
        else {
            continue;
        };
        // A fix that missed the test does not split a stretch.
        let same = last.is_some_and(|(t, c)| {
            f.t_s - t <= settings.max_gap_s
                && heading_difference_deg(track, c).abs() <= STRETCH_COURSE_DEG
        });
        if !same {
            stretches.push(Vec::new());
        }
        if let Some(s) = stretches.last_mut() {
            s.push((r, weight(f)));
        }
        last = Some((f.t_s, track));
    }
    stretches
}

/// Fix `i`'s course and residual when the vehicle drives straight there (moving, neither course nor compass
/// turning faster than `max_rate_dps`), else `None`.
fn straight_residual(
    fixes: &[GnssFix],
    i: usize,
    headings: &[(f64, f64)],
    declination_deg: f64,
    settings: &HeadingOffsetSettings,
) -> Option<(f64, f64)> {
    let moving = |f: &GnssFix| {
        f.speed_mps >= settings.min_speed_mps && f.track_deg.is_some_and(f64::is_finite)
    };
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
    if !(moving(a) && moving(f) && moving(b)) {
        return None;
    }
    let span = b.t_s - a.t_s;
    if !(span > 0.0 && span <= 2.0 * settings.max_gap_s) {
        return None;
    }
    let course_rate = heading_difference_deg(b.track_deg?, a.track_deg?) / span;
    let compass_rate =
        heading_difference_deg(heading_at(headings, b.t_s)?, heading_at(headings, a.t_s)?) / span;
    if !(course_rate.abs() <= settings.max_rate_dps && compass_rate.abs() <= settings.max_rate_dps)
    {
        return None;
    }
    let compass_true = heading_at(headings, f.t_s)? + declination_deg;
    Some((
        f.track_deg?,
        heading_difference_deg(f.track_deg?, compass_true),
    ))
}

/// The offset from the stretches (at least two, none empty): the weighted mean of their residuals, its 1σ
/// from their scatter.
fn combine_stretches(stretches: &[Vec<(f64, f64)>]) -> HeadingOffset {
    let n: usize = stretches.iter().map(Vec::len).sum();
    // Residuals are small angles about a common value: average them about the first one (no wrap issue).
    let pivot = stretches[0][0].0;
    let rel = |r: f64| heading_difference_deg(r, pivot);
    // Each stretch's weighted mean and its total weight (its fixes without σs). The weights are each fix's
    // inverse variance as if independent; the fixes of one stretch share some of their errors (the residual
    // deviation at its heading, the road's slope under it), which the weights do not know but the 1σ below,
    // from the scatter of the stretches, does.
    let means: Vec<(f64, f64)> = stretches
        .iter()
        .map(|s| {
            let w: f64 = s.iter().map(|x| x.1).sum();
            (s.iter().map(|&(r, wi)| wi * rel(r)).sum::<f64>() / w, w)
        })
        .collect();
    let total: f64 = means.iter().map(|m| m.1).sum();
    let mean = means.iter().map(|(m, w)| m * w).sum::<f64>() / total;
    // Scatter of the stretches' means about the mean (the fixes of one stretch share its errors): the
    // variance of a weighted mean of k independent values, Σ wₛ²(mₛ − m)² / (Σ wₛ)². Each residual is taken
    // against the mean of the others, (mₛ − m)/(1 − hₛ) with hₛ = wₛ/Σw its share of the weight (the jackknife):
    // a stretch that holds nearly all the weight (the others' headings 90° unsure, as with a module turned in
    // its mount) is nearly the mean itself, and its own residual said ±0.00°. The factor (k − 1)/k makes equal
    // shares the unbiased k/(k − 1) of independent values.
    let k = means.len() as f64;
    let var = means
        .iter()
        .map(|(m, w)| {
            let share = (w / total).min(1.0 - 1e-9);
            (w * (m - mean) / (1.0 - share)).powi(2)
        })
        .sum::<f64>()
        / (total * total)
        * (k - 1.0)
        / k;
    HeadingOffset {
        offset_deg: heading_difference_deg(crate::heading::wrap_360(pivot + mean), 0.0),
        sigma_deg: var.sqrt(),
        fixes: n,
        stretches: stretches.len(),
    }
}

/// The receiver's velocity noise, m/s (1σ per horizontal axis), from its fixes while moving at `min_speed_mps`
/// or more: the second difference of the north and east velocity over three evenly spaced fixes has variance
/// `6σ²` for noise independent from fix to fix; taken robustly (the median absolute value is 0.6745σ of a
/// normal), so that the vehicle's own changes of acceleration (a jerk over two fix intervals) count little.
/// `None` with fewer than 20 such triples.
pub fn receiver_velocity_noise_mps(fixes: &[GnssFix], min_speed_mps: f64) -> Option<f64> {
    let mut d2: Vec<f64> = Vec::new();
    for w in fixes.windows(3) {
        let (a, b, c) = (&w[0], &w[1], &w[2]);
        let (dt1, dt2) = (b.t_s - a.t_s, c.t_s - b.t_s);
        // Evenly spaced within 10 %, at most 1 s apart (a gap is not one interval).
        if !(dt1 > 0.0 && dt1 <= 1.0 && (dt2 - dt1).abs() <= 0.1 * dt1) {
            continue;
        }
        if [a, b, c].iter().any(|f| !(f.speed_mps >= min_speed_mps)) {
            continue;
        }
        let (Some(va), Some(vb), Some(vc)) = (
            a.velocity_ne_mps(),
            b.velocity_ne_mps(),
            c.velocity_ne_mps(),
        ) else {
            continue;
        };
        d2.push((va.0 - 2.0 * vb.0 + vc.0).abs());
        d2.push((va.1 - 2.0 * vb.1 + vc.1).abs());
    }
    if d2.len() < 40 {
        return None;
    }
    d2.sort_by(f64::total_cmp);
    let median = d2[d2.len() / 2];
    Some(median / 0.6745 / 6f64.sqrt())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_distr::{Distribution, Normal};

    /// One stretch holding nearly all the weight (the other stretches' headings 90° unsure, as `swing --gnss`
    /// saw with a module turned 90° in its mount): the stretch is the mean, and its own residual said A ± 0.00°
    /// (0.0005°) although the others put it 0.5° away. Against the others' mean its 1σ is about that; equal
    /// weights keep the plain scatter of the means.
    #[test]
    fn a_stretch_holding_the_weight_does_not_make_the_sigma_zero() {
        let stretch = |r: f64, w: f64| vec![(r, w); 80];
        let mut stretches = vec![stretch(-90.1, 0.25)];
        for k in 0..9 {
            stretches.push(stretch(-90.6 + 0.4 * (k as f64 * 1.3).sin(), 1.0 / 8100.0));
        }
        let est = combine_stretches(&stretches);
        assert!((est.offset_deg + 90.1).abs() < 0.01, "{est:?}");
        assert!(est.sigma_deg > 0.3 && est.sigma_deg < 1.0, "{est:?}");
        let equal: Vec<Vec<(f64, f64)>> = (0..10).map(|k| stretch(k as f64 * 0.1, 1.0)).collect();
        let est = combine_stretches(&equal);
        // The means 0, 0.1, …, 0.9: their standard deviation 0.3028 over √10.
        assert!(
            (est.sigma_deg - 0.302_765 / 10f64.sqrt()).abs() < 1e-5,
            "{est:?}"
        );
    }

    /// A seeded drive: straight legs at random courses joined by turns at 10°/s and stops; GNSS at 1 Hz with
    /// course noise 0.3°·(10 m/s / speed), the compass at 10 Hz reading `true heading − declination − A` plus
    /// 0.3° noise and a ±0.5° residual deviation varying with heading (B sin ψ).
    fn drive(seed: u64, a_deg: f64, decl_deg: f64) -> (Vec<GnssFix>, Vec<(f64, f64)>) {
        drive_with(seed, a_deg, decl_deg, 0.5)
    }

    /// [`drive`] with a residual deviation of `b_deg`·sin ψ.
    fn drive_with(
        seed: u64,
        a_deg: f64,
        decl_deg: f64,
        b_deg: f64,
    ) -> (Vec<GnssFix>, Vec<(f64, f64)>) {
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
                h - decl_deg - a_deg + b_deg * h.to_radians().sin() + 0.3 * noise.sample(&mut rng);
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

    /// The same drives with a receiver whose course is noisy at low speed (1.5° at 10 m/s) and a small residual
    /// deviation (±0.05°, as after a swing): weighting each fix by its residual's variance (the course's σ falls
    /// with speed) finds A closer than equal weights, and its 1σ stays honest. (Where a residual deviation of
    /// ±0.5° dominates, as in [`drive`], the weights favour the fast stretches and gain nothing: 0.19° against
    /// 0.15° RMS on these seeds; the 1σ from the stretches' scatter says so.)
    #[test]
    fn weighting_by_the_courses_noise_finds_a_closer() {
        let (mut plain, mut weighted, mut z) = (Vec::new(), Vec::new(), Vec::new());
        for seed in 20..60 {
            let a = -5.0 + 0.25 * (seed - 20) as f64;
            let (mut fixes, headings) = drive_with(seed, a, 2.0, 0.05);
            // Five times the course noise of `drive` (0.3° at 10 m/s), drawn anew.
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed + 1000);
            let noise = Normal::new(0.0, 1.0).unwrap();
            for f in &mut fixes {
                let extra = 1.2 * 10.0 / f.speed_mps.max(1.0) * noise.sample(&mut rng);
                f.track_deg = f.track_deg.map(|t| crate::heading::wrap_360(t + extra));
            }
            let s = HeadingOffsetSettings::default();
            let p = estimate_heading_offset(&fixes, &headings, 2.0, &s).unwrap();
            // The course's σ: 1.5° at 10 m/s is 0.26 m/s of velocity noise; the compass 0.3°.
            let with_sigma: Vec<(f64, f64, f64)> =
                headings.iter().map(|&(t, h)| (t, h, 0.3)).collect();
            let w = estimate_heading_offset_weighted(&fixes, &with_sigma, 2.0, &s, 0.26).unwrap();
            plain.push(p.offset_deg - a);
            weighted.push(w.offset_deg - a);
            z.push((w.offset_deg - a) / w.sigma_deg);
        }
        let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
        eprintln!(
            "A error RMS: equal weights {:.3}°, weighted {:.3}°; normalised {:.2}",
            rms(&plain),
            rms(&weighted),
            rms(&z)
        );
        assert!(rms(&weighted) < 0.9 * rms(&plain), "{plain:?} {weighted:?}");
        assert!(rms(&z) > 0.4 && rms(&z) < 2.5, "{z:?}");
    }

    /// The receiver's noise is found from its fixes: 0.05 and 0.2 m/s per axis at 5 Hz on a drive of straights
    /// and turns (within 15 %).
    #[test]
    fn the_receivers_velocity_noise_is_found_from_its_fixes() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let noise = Normal::new(0.0, 1.0).unwrap();
        for sigma in [0.05, 0.2] {
            let fixes: Vec<GnssFix> = (0..3000)
                .map(|k| {
                    let t = f64::from(k) * 0.2;
                    // 15 m/s, turning at 3°/s for 10 s in every 40 s.
                    let psi = 3f64.to_radians() * (t % 40.0).min(10.0) + (t / 40.0).floor();
                    let (n, e) = (
                        15.0 * psi.cos() + sigma * noise.sample(&mut rng),
                        15.0 * psi.sin() + sigma * noise.sample(&mut rng),
                    );
                    GnssFix {
                        t_s: t,
                        speed_mps: n.hypot(e),
                        track_deg: Some(crate::heading::wrap_360(e.atan2(n).to_degrees())),
                        climb_mps: None,
                    }
                })
                .collect();
            let found = receiver_velocity_noise_mps(&fixes, 5.0).unwrap();
            assert!((found / sigma - 1.0).abs() < 0.15, "{found} for {sigma}");
        }
        assert_eq!(receiver_velocity_noise_mps(&[], 5.0), None);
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
