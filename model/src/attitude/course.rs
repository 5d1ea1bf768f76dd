//! The GNSS course against the served heading, on the road model: a land vehicle driving straight and forward
//! goes where it points, so a persistent disagreement of tens of degrees between the course and the heading
//! (plus the declination) is a module mounted otherwise than declared (a `Yaw90` module declared `None`) or a
//! field the calibration does not describe. The estimator's `ψ₀` (small-angle, prior of a few degrees) and the
//! heading offset A's learning (±20°) cannot take it; this check says it (quality `course_mismatch`) and widens
//! the heading's 1σ to cover it. The heading is not corrected: the check cannot tell a mount from a field.
//!
//! Only on the road model: a boat's course is not its heading (leeway, current), and the seaway model never
//! calls it. Reversing at speed for long reads as a 180° disagreement: straights above [`MIN_SPEED_MPS`] are
//! taken as forward.

use std::collections::VecDeque;

use crate::gnss::GnssFix;

/// Straight fixes are at least this fast, m/s (the course's noise at 0.05 m/s is then ≤ 0.6°).
const MIN_SPEED_MPS: f64 = 5.0;
/// Straight: the course's rate between fixes below this, °/s.
const MAX_RATE_DEG_S: f64 = 1.0;
/// Straightness is judged between fixes at least this far apart, s: between successive 5 Hz fixes 1°/s is
/// 0.2°, under the course's noise at 5 m/s (0.6°), so most fixes of a straight at that speed failed it and
/// the check waited for 15 m/s (measured: 31 s of straights 90° off served with a 1σ of 1-3° first).
const BASELINE_S: f64 = 1.0;
/// And the served heading's below this, °/s (looser: a heading served far off is tilted by the accelerating
/// and braking, whose heading moves with it).
const MAX_HEADING_RATE_DEG_S: f64 = 3.0;
/// The disagreement is a mean over about this much straight driving (an exponential window), s.
const WINDOW_S: f64 = 60.0;
/// Least straight driving in the window before the check says anything, s.
const MIN_STRAIGHT_S: f64 = 10.0;
/// The mean's resultant length below which the disagreement is not persistent (its directions scatter).
const MIN_RESULTANT: f64 = 0.8;
/// Said beyond this (beyond the ±20° that A's learning accepts), degrees; cleared below [`CLEAR_DEG`].
const FLAG_DEG: f64 = 30.0;
/// Without the declination (up to ±20° or so almost everywhere), said beyond this, degrees.
const FLAG_UNKNOWN_DECLINATION_DEG: f64 = 50.0;
/// Cleared below this, degrees.
const CLEAR_DEG: f64 = 20.0;
/// Fixes held until the served samples reach their time.
const MAX_PENDING: usize = 64;

/// See the module documentation.
#[derive(Debug, Clone)]
pub(super) struct CourseCheck {
    pending: VecDeque<GnssFix>,
    /// The previous fix taken: its time, track and the heading served then, rad.
    last: Option<(f64, f64, f64)>,
    /// Exponentially weighted sums of the disagreement's unit vector and of the straight time, s.
    sum_cos: f64,
    sum_sin: f64,
    weight_s: f64,
    flag_rad: f64,
    /// The disagreement said, rad (course − heading − declination).
    said: Option<f64>,
}

impl CourseCheck {
    pub(super) fn new(declination_known: bool) -> Self {
        Self {
            pending: VecDeque::new(),
            last: None,
            sum_cos: 0.0,
            sum_sin: 0.0,
            weight_s: 0.0,
            flag_rad: if declination_known {
                FLAG_DEG
            } else {
                FLAG_UNKNOWN_DECLINATION_DEG
            }
            .to_radians(),
            said: None,
        }
    }

    /// A fix the estimator queued.
    pub(super) fn fix(&mut self, fix: GnssFix) {
        if self.pending.back().is_some_and(|f| f.t_s >= fix.t_s) {
            return;
        }
        self.pending.push_back(fix);
        if self.pending.len() > MAX_PENDING {
            self.pending.pop_front();
        }
    }

    /// The heading served at `t_s` (true: magnetic plus the declination, rad): the fixes up to then are held
    /// against it. Returns the disagreement said, if any (rad).
    pub(super) fn sample(&mut self, t_s: f64, true_heading_rad: f64) -> Option<f64> {
        while let Some(fix) = self.pending.front().copied() {
            if fix.t_s > t_s {
                break;
            }
            self.pending.pop_front();
            self.take(fix, true_heading_rad);
        }
        self.said
    }

    /// Leaves the road model (a seaway): nothing held carries over.
    pub(super) fn reset(&mut self) {
        let flag = self.flag_rad;
        *self = Self {
            flag_rad: flag,
            ..Self::new(true)
        };
    }

    fn take(&mut self, fix: GnssFix, heading_rad: f64) {
        let track = match fix.track_deg {
            Some(t) if fix.speed_mps >= MIN_SPEED_MPS && t.is_finite() => t.to_radians(),
            _ => {
                self.last = None;
                return;
            }
        };
        let Some((t0, track0, heading0)) = self.last else {
            self.last = Some((fix.t_s, track, heading_rad));
            return;
        };
        let dt = fix.t_s - t0;
        if dt < BASELINE_S && dt > 0.0 {
            return;
        }
        self.last = Some((fix.t_s, track, heading_rad));
        if !(dt > 0.0 && dt <= 2.0 * BASELINE_S) {
            return;
        }
        if wrap(track - track0).abs() > MAX_RATE_DEG_S.to_radians() * dt
            || wrap(heading_rad - heading0).abs() > MAX_HEADING_RATE_DEG_S.to_radians() * dt
        {
            return;
        }
        let d = wrap(track - heading_rad);
        let keep = (-dt / WINDOW_S).exp();
        self.sum_cos = self.sum_cos * keep + d.cos() * dt;
        self.sum_sin = self.sum_sin * keep + d.sin() * dt;
        self.weight_s = self.weight_s * keep + dt;
        if self.weight_s < MIN_STRAIGHT_S {
            return;
        }
        let resultant = self.sum_cos.hypot(self.sum_sin) / self.weight_s;
        let mean = self.sum_sin.atan2(self.sum_cos);
        if resultant >= MIN_RESULTANT && mean.abs() > self.flag_rad {
            self.said = Some(mean);
        } else if mean.abs() < CLEAR_DEG.to_radians() {
            self.said = None;
        } else if self.said.is_some() {
            self.said = Some(mean);
        }
    }
}

/// The served 1σ (rad) and quality with the disagreement said (rad): the 1σ covers it (`√(σ² + d²)`: the
/// error is the disagreement, within 1σ), and the quality says it, at stops too: a stop does not turn the
/// module back in its mount, and a `still` row 90° off read as a good one.
pub(super) fn cover(
    sigma_rad: f64,
    quality: super::AttitudeQuality,
    said_rad: Option<f64>,
) -> (f64, super::AttitudeQuality) {
    use super::AttitudeQuality as Q;
    let Some(d) = said_rad else {
        return (sigma_rad, quality);
    };
    let quality = match quality {
        Q::GnssAided | Q::Unaided | Q::Carried | Q::Still => Q::CourseMismatch,
        q => q,
    };
    (sigma_rad.hypot(d), quality)
}

fn wrap(a: f64) -> f64 {
    (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn fix(t_s: f64, track_deg: f64, speed_mps: f64) -> GnssFix {
        GnssFix {
            t_s,
            speed_mps,
            track_deg: Some(track_deg),
            climb_mps: None,
        }
    }

    /// Straight driving at 10 m/s with the heading `off_deg` from the course: said only beyond 30°, after at
    /// least 10 s of straights; a bend between is skipped; slow fixes say nothing.
    #[test]
    fn a_persistent_disagreement_on_straights_is_said() {
        for (off, said) in [
            (0.0, false),
            (15.0, false),
            (25.0, false),
            (90.0, true),
            (-40.0, true),
        ] {
            let mut c = CourseCheck::new(true);
            for k in 0..300 {
                let t = f64::from(k) * 0.2;
                c.fix(fix(t, 30.0, 10.0));
                let got = c.sample(t + 0.01, (30.0f64 - off).to_radians());
                if t < 9.0 {
                    assert!(got.is_none(), "{off} at {t}");
                }
            }
            let got = c.sample(61.0, (30.0f64 - off).to_radians());
            assert_eq!(got.is_some(), said, "{off}: {got:?}");
            if let Some(d) = got {
                assert!((d.to_degrees() - off).abs() < 1e-6, "{d}");
            }
        }
        let mut slow = CourseCheck::new(true);
        for k in 0..300 {
            let t = f64::from(k) * 0.2;
            slow.fix(fix(t, 30.0, 3.0));
            assert!(slow.sample(t, (-60.0f64).to_radians()).is_none());
        }
    }

    /// A straight at 5.5 m/s, the course's noise 0.6° (a quasi-random ±0.6° per fix), the module 90° off:
    /// said within 15 s. Between successive 5 Hz fixes the noise alone exceeded the 0.2° that 1°/s allows,
    /// and the check waited for 15 m/s while 31 s of headings 90° off were served with a 1σ of 1-3°.
    #[test]
    fn a_slow_straight_says_it_despite_the_course_noise() {
        let mut c = CourseCheck::new(true);
        let mut first = None;
        for k in 0..300 {
            let t = f64::from(k) * 0.2;
            let noise = 0.6 * (f64::from(k) * 2.4).sin();
            c.fix(fix(t, 30.0 + noise, 5.5));
            if c.sample(t + 0.01, (-60.0f64).to_radians()).is_some() && first.is_none() {
                first = Some(t);
            }
        }
        let first = first.unwrap();
        assert!(first < 15.0, "said from {first} s");
    }

    /// Said, a stop's row carries it too: the 1σ covers the disagreement and the quality says it (a stop
    /// does not turn the module in its mount); initialising and the seaway's stay as they are.
    #[test]
    fn a_stop_carries_the_mismatch() {
        use crate::attitude::AttitudeQuality as Q;
        let d = 90.0f64.to_radians();
        for q in [Q::Still, Q::GnssAided, Q::Unaided, Q::Carried] {
            let (sigma, quality) = cover(0.01, q, Some(d));
            assert_eq!(quality, Q::CourseMismatch, "{q:?}");
            assert!(sigma >= d, "{q:?}: {sigma}");
        }
        assert_eq!(cover(0.01, Q::Initialising, Some(d)).1, Q::Initialising);
        assert_eq!(cover(0.01, Q::Still, None), (0.01, Q::Still));
    }

    /// In a bend (course and heading turning 10°/s, the heading lagging by 40°) nothing is taken.
    #[test]
    fn bends_are_not_straights() {
        let mut c = CourseCheck::new(true);
        for k in 0..300 {
            let t = f64::from(k) * 0.2;
            c.fix(fix(t, (10.0 * t) % 360.0, 10.0));
            assert!(c.sample(t, (10.0 * t - 40.0).to_radians()).is_none());
        }
    }
}
