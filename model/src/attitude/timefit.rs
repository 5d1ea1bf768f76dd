//! A GNSS whose time does not fit the motion: the receiver's clock stepped (a fix stamped `t` carrying the
//! velocity of `t − 5 s`), a recording shifted, a host clock that jumped. The estimator's `τ` takes a latency of
//! up to [`super::AttitudeSettings::max_time_offset_s`]; a step of seconds is not a latency: its fixes' innovations
//! stay far outside their covariance, the χ² gate resets the velocity on them again and again, and the road
//! model's innovations read the misfit as a hull in a seaway.
//!
//! The test: the horizontal acceleration the fixes give (their NE velocity's change over 1 s) against the
//! accelerometer's specific force in the level NE frame (levelled on the served down, turned by the field and
//! `ψ₀`: the module's mount does not enter; less its 10 s running mean: slopes, camber and the bias), both over
//! 0.5 s bins of the last 40 s, correlated (as vectors) at lags of ±10 s. When the
//! best lag is beyond 1.5 s, its correlation at least 0.5 and clearly (0.2) above the best within ±1 s, the
//! GNSS's time does not fit the motion: its fixes are refused (counted) until the best lag is back within
//! ±1 s. No verdict while the lags within ±1 s have too few pairs (an outage). A heading far off (a wrong mount) leaves the correlation low at every lag: no verdict.

use std::collections::VecDeque;

use nalgebra::Vector2;

/// Bin length, s.
const BIN_S: f64 = 0.5;
/// The window, bins (40 s).
const WINDOW_BINS: usize = 80;
/// Largest lag tried, bins (10 s).
const MAX_LAG_BINS: i64 = 20;
/// Lags within this are the latency `τ` can take, bins (1 s).
const FIT_LAG_BINS: i64 = 2;
/// A misfit is a best lag beyond this, s.
const MISFIT_LAG_S: f64 = 1.5;
/// Least correlation at the best lag for any verdict.
const MIN_RHO: f64 = 0.5;
/// By how much the best lag's correlation must beat the fitting lags'.
const MIN_MARGIN: f64 = 0.2;
/// Least bins with both series for a verdict.
const MIN_PAIRS: usize = 60;
/// Evaluated every this much sample time, s.
const EVAL_EVERY_S: f64 = 2.0;
/// Half-width of the specific force's running mean, bins (10 s).
const BASELINE_BINS: usize = 20;
/// The short window, bins (10 s): the newest bins only, so that a step (or its end) shows within seconds
/// rather than when the long window has filled with the new lag.
const SHORT_BINS: usize = 20;
/// Least bins with both series in the short window (8 s).
const SHORT_MIN_PAIRS: usize = 16;
/// Least correlation at a short window's best lag, and by how much it must beat the other verdict's lags: above
/// the long window's (0.5, 0.2), as 16 pairs often hold a single braking or bend, which can match another at
/// a far lag.
const SHORT_MIN_RHO: f64 = 0.7;
const SHORT_MIN_MARGIN: f64 = 0.3;
/// Consecutive short windows that must agree on a lag before it overrules the long window (over 14 s of data
/// at one evaluation per 2 s).
const SHORT_AGREE: usize = 3;

/// See the module documentation.
#[derive(Debug, Clone, Default)]
pub(super) struct TimeFit {
    /// Sample bins: start time, sum of the horizontal specific force, count.
    bins: VecDeque<(f64, Vector2<f64>, u32)>,
    /// Fixes: stamp and NE velocity.
    fixes: VecDeque<(f64, Vector2<f64>)>,
    last_eval_s: Option<f64>,
    /// The lag found while the time does not fit, s.
    misfit_lag_s: Option<f64>,
    /// The newest short windows' fitting lags (bins) while a misfit is said, oldest first.
    short: VecDeque<Option<i64>>,
}

impl TimeFit {
    /// A sample's specific force in the level NE frame (m/s²) at `t_s`.
    pub(super) fn sample(&mut self, t_s: f64, f_xy: Vector2<f64>) {
        match self.bins.back_mut() {
            Some((start, sum, n)) if t_s >= *start && t_s < *start + BIN_S => {
                *sum += f_xy;
                *n += 1;
            }
            _ => {
                self.bins.push_back((t_s, f_xy, 1));
                if self.bins.len() > WINDOW_BINS {
                    self.bins.pop_front();
                }
            }
        }
        if self.last_eval_s.is_none_or(|e| t_s - e >= EVAL_EVERY_S) {
            self.last_eval_s = Some(t_s);
            self.evaluate();
        }
    }

    /// A plausible fix with a velocity (stamp, NE velocity m/s).
    pub(super) fn fix(&mut self, t_s: f64, v_ne: Vector2<f64>) {
        if self.fixes.back().is_some_and(|(t, _)| *t >= t_s) {
            return;
        }
        self.fixes.push_back((t_s, v_ne));
        while self
            .fixes
            .front()
            .is_some_and(|(t, _)| t_s - *t > BIN_S * WINDOW_BINS as f64 + 12.0)
        {
            self.fixes.pop_front();
        }
    }

    /// The lag the GNSS's time is off by, s, while it does not fit the motion.
    pub(super) fn misfit_lag_s(&self) -> Option<f64> {
        self.misfit_lag_s
    }

    fn evaluate(&mut self) {
        self.evaluate_short();
        let Some(rho) = self.correlations(false, MIN_PAIRS) else {
            return;
        };
        let (best_lag, best) =
            rho.iter().copied().fold(
                (0i64, f64::NEG_INFINITY),
                |a, b| if b.1 > a.1 { b } else { a },
            );
        let fit = rho
            .iter()
            .filter(|(l, _)| l.abs() <= FIT_LAG_BINS)
            .map(|(_, r)| *r)
            .fold(f64::NEG_INFINITY, f64::max);
        // An outage (from a stop, say) leaves the lags `τ` takes too few pairs while a far lag's still reach
        // the older fixes: that lag then beats nothing, which is no evidence of a clock. No verdict.
        if fit == f64::NEG_INFINITY {
            return;
        }
        let lag_s = best_lag as f64 * BIN_S;
        if best >= MIN_RHO && lag_s.abs() > MISFIT_LAG_S && best - fit >= MIN_MARGIN {
            self.misfit_lag_s = Some(lag_s);
        } else if best >= MIN_RHO && best_lag.abs() <= FIT_LAG_BINS {
            self.misfit_lag_s = None;
        }
    }

    /// The short window, while a misfit is said: when its last [`SHORT_AGREE`] verdicts agree on a lag `τ`
    /// takes (within a bin), the time fits again (the clock stepped back, the recording's shift ended) and
    /// the fixes before the window are forgotten: they carry the other clock, and the long window must not
    /// find their lag again. A lag that jumps between windows, or a weak or unclear one, changes nothing (the
    /// long window's verdict stands). Only the end of a misfit: a step's start is found as soon by the long
    /// window on the car drives (once a short window has filled, the long one's new lag beats the old), and
    /// a short window's 16 pairs are where a far lag matches by chance (a braking against another 10 s
    /// before), which must not refuse good fixes.
    fn evaluate_short(&mut self) {
        let Some(misfit_lag_s) = self.misfit_lag_s else {
            self.short.clear();
            return;
        };
        let verdict = self.short_fit(misfit_lag_s);
        self.short.push_back(verdict);
        while self.short.len() > SHORT_AGREE {
            self.short.pop_front();
        }
        let Some(Some(first)) = self.short.front().copied() else {
            return;
        };
        let agree = self.short.len() == SHORT_AGREE
            && self
                .short
                .iter()
                .all(|v| v.is_some_and(|l| (l - first).abs() <= 1));
        if !agree {
            return;
        }
        self.misfit_lag_s = None;
        self.short.clear();
        if let Some(&(start_s, _, _)) = self
            .bins
            .len()
            .checked_sub(SHORT_BINS)
            .and_then(|k| self.bins.get(k))
        {
            self.fixes.retain(|(t, _)| *t >= start_s);
        }
    }

    /// The fitting lag (bins) of the newest fixes, when the short window shows one: the best within ±1 s at
    /// least [`SHORT_MIN_RHO`], as good as the best at any lag (within 0.05: a bend's acceleration can match a
    /// later one's as well), and [`SHORT_MIN_MARGIN`] above the misfit's lag (and its neighbours) over the
    /// same fixes.
    fn short_fit(&self, misfit_lag_s: f64) -> Option<i64> {
        let rho = self.correlations(true, SHORT_MIN_PAIRS)?;
        let best_within = |range: &dyn Fn(i64) -> bool| {
            rho.iter().filter(|(l, _)| range(*l)).copied().fold(
                (0i64, f64::NEG_INFINITY),
                |a, b| if b.1 > a.1 { b } else { a },
            )
        };
        let (_, best) = best_within(&|_| true);
        let (fit_lag, fit) = best_within(&|l| l.abs() <= FIT_LAG_BINS);
        let m = (misfit_lag_s / BIN_S).round() as i64;
        let (_, there) = best_within(&|l| (l - m).abs() <= 1);
        // No pairs at the lags `τ` takes (an outage) is no evidence; none at the misfit's lag neither.
        let clear = fit >= SHORT_MIN_RHO
            && fit >= best - 0.05
            && there > f64::NEG_INFINITY
            && fit - there >= SHORT_MIN_MARGIN;
        clear.then_some(fit_lag)
    }

    /// The correlation of the two series at each lag (bins; the fixes' series shifted later by the lag), lags
    /// with fewer than `min_pairs` pairs left out. Over all bins, or with `short` over the newest
    /// [`SHORT_BINS`] whose partner a fix can already have given: at a positive lag the fixes that pair
    /// with the newest bins have not arrived yet, so its window ends that many bins earlier.
    fn correlations(&self, short: bool, min_pairs: usize) -> Option<Vec<(i64, f64)>> {
        let n = self.bins.len();
        if n < MIN_PAIRS {
            return None;
        }
        let t0 = self.bins.front()?.0;
        let index = |t: f64| ((t - t0) / BIN_S).floor();
        // The specific force's magnitude less its running mean (as a vector).
        let means: Vec<Vector2<f64>> = self
            .bins
            .iter()
            .map(|(_, s, c)| s / f64::from((*c).max(1)))
            .collect();
        let force: Vec<Vector2<f64>> = (0..n)
            .map(|k| {
                let lo = k.saturating_sub(BASELINE_BINS);
                let hi = (k + BASELINE_BINS + 1).min(n);
                let base = means[lo..hi].iter().sum::<Vector2<f64>>() / (hi - lo) as f64;
                means[k] - base
            })
            .collect();
        // The fixes' velocity per bin (on the bins' grid, extended by the largest lag), then its change over
        // 1 s.
        let span = n + 2 * MAX_LAG_BINS as usize + 2;
        let mut v = vec![(Vector2::zeros(), 0u32); span];
        for (t, vel) in &self.fixes {
            let k = index(*t) + MAX_LAG_BINS as f64;
            if k >= 0.0 && (k as usize) < span {
                let cell = &mut v[k as usize];
                cell.0 += vel;
                cell.1 += 1;
            }
        }
        let vel = |k: usize| v.get(k).filter(|c| c.1 > 0).map(|c| c.0 / f64::from(c.1));
        let accel: Vec<Option<Vector2<f64>>> = (0..span)
            .map(|k| {
                let (a, b) = (vel(k.checked_sub(1)?)?, vel(k + 1)?);
                Some((b - a) / (2.0 * BIN_S))
            })
            .collect();
        let mut out = Vec::new();
        for lag in -MAX_LAG_BINS..=MAX_LAG_BINS {
            let (from, to) = if short {
                let to = n.saturating_sub(usize::try_from(lag.max(0)).unwrap_or(0));
                (to.saturating_sub(SHORT_BINS), to)
            } else {
                (0, n)
            };
            let pairs: Vec<(Vector2<f64>, Vector2<f64>)> = (from..to)
                .filter_map(|k| {
                    let j = k as i64 + MAX_LAG_BINS + lag;
                    let g = (*accel.get(usize::try_from(j).ok()?)?)?;
                    Some((force[k], g))
                })
                .collect();
            if pairs.len() < min_pairs {
                continue;
            }
            out.push((lag, pearson(&pairs)));
        }
        (!out.is_empty()).then_some(out)
    }
}

/// The quality with a misfit said: the moving states become `gnss_time_misfit`.
pub(super) fn said(
    quality: super::AttitudeQuality,
    misfit_lag_s: Option<f64>,
) -> super::AttitudeQuality {
    use super::AttitudeQuality as Q;
    match (quality, misfit_lag_s) {
        (Q::GnssAided | Q::Unaided | Q::Carried, Some(_)) => Q::GnssTimeMisfit,
        (q, _) => q,
    }
}

/// The correlation of two vector series (their means removed): `Σ x·y / √(Σ|x|² Σ|y|²)`.
fn pearson(pairs: &[(Vector2<f64>, Vector2<f64>)]) -> f64 {
    let n = pairs.len() as f64;
    let (mx, my) = pairs.iter().fold(
        (Vector2::zeros(), Vector2::zeros()),
        |(a, b): (Vector2<f64>, Vector2<f64>), (x, y)| (a + x / n, b + y / n),
    );
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (x, y) in pairs {
        sxy += (x - mx).dot(&(y - my));
        sxx += (x - mx).norm_squared();
        syy += (y - my).norm_squared();
    }
    if sxx > 0.0 && syy > 0.0 {
        sxy / (sxx * syy).sqrt()
    } else {
        0.0
    }
}
