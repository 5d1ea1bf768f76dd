//! Scoring a heading against a truth: `compassd score`'s statistics (RMS, p95, max, the share within 2σ),
//! moving and still samples apart. No truth model here: the truth rows come from a file (the simulator's or a
//! reference instrument's).

use crate::heading::heading_difference_deg;

/// RMS of a list; NaN when empty.
pub fn rms(v: &[f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
}

/// One heading output to score (`compassd apply`'s `t,heading_deg,heading_sigma_deg`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeadingOutput {
    /// Sample time, s.
    pub t_s: f64,
    /// Heading, degrees (NaN: none given at this sample; not scored).
    pub heading_deg: f64,
    /// Its 1σ, degrees.
    pub heading_sigma_deg: f64,
}

/// One truth row to score against.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeadingTruth {
    /// Sample time, s.
    pub t_s: f64,
    /// True heading, degrees.
    pub heading_deg: f64,
    /// The vehicle moves.
    pub moving: bool,
}

/// Heading error statistics of a set of samples, degrees.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ErrorStats {
    /// Samples scored.
    pub samples: usize,
    /// RMS error, degrees.
    pub rms_deg: f64,
    /// 95th percentile of |error| (nearest rank), degrees.
    pub p95_deg: f64,
    /// Largest |error|, degrees.
    pub max_deg: f64,
}

impl ErrorStats {
    /// The statistics of `errors_deg` (`None` when empty).
    pub fn of(errors_deg: &[f64]) -> Option<Self> {
        if errors_deg.is_empty() {
            return None;
        }
        let mut abs: Vec<f64> = errors_deg.iter().map(|e| e.abs()).collect();
        abs.sort_by(f64::total_cmp);
        let rank = ((0.95 * abs.len() as f64).ceil() as usize).clamp(1, abs.len());
        Some(Self {
            samples: abs.len(),
            rms_deg: rms(errors_deg),
            p95_deg: abs[rank - 1],
            max_deg: abs[abs.len() - 1],
        })
    }
}

/// How a heading with a 1σ did on a drive.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MovingScore {
    /// On the moving samples (`None`: none scored).
    pub moving: Option<ErrorStats>,
    /// On the still samples.
    pub still: Option<ErrorStats>,
    /// Fraction of the moving samples whose |error| ≤ 2σ (`None`: no moving sample).
    pub moving_within_2sigma: Option<f64>,
}

/// Why a score could not be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ScoreError {
    /// No output sample has a truth row at its time (within 1 ms) and a heading.
    #[error("no heading output matches a truth row within 1 ms: the files are not from the same recording")]
    NothingMatched,
}

/// Scores `outputs` against `truth` (both in time order): each output is paired with the truth row at its
/// time (within 1 ms); outputs without a heading (NaN) or without a truth row are left out. Errors are
/// output − truth, wrapped to ±180°.
pub fn score_moving(
    outputs: &[HeadingOutput],
    truth: &[HeadingTruth],
) -> Result<MovingScore, ScoreError> {
    let (mut moving, mut still, mut within) = (Vec::new(), Vec::new(), 0usize);
    let mut j = 0;
    for o in outputs.iter().filter(|o| o.heading_deg.is_finite()) {
        while j < truth.len() && truth[j].t_s < o.t_s - 1e-3 {
            j += 1;
        }
        let Some(t) = truth.get(j).filter(|t| (t.t_s - o.t_s).abs() <= 1e-3) else {
            continue;
        };
        let e = heading_difference_deg(o.heading_deg, t.heading_deg);
        if t.moving {
            moving.push(e);
            // A NaN σ never covers the error.
            if e.abs() <= 2.0 * o.heading_sigma_deg {
                within += 1;
            }
        } else {
            still.push(e);
        }
    }
    if moving.is_empty() && still.is_empty() {
        return Err(ScoreError::NothingMatched);
    }
    Ok(MovingScore {
        moving_within_2sigma: (!moving.is_empty()).then(|| within as f64 / moving.len() as f64),
        moving: ErrorStats::of(&moving),
        still: ErrorStats::of(&still),
    })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn moving_and_still_are_scored_apart_and_the_sigma_is_checked() {
        let truth: Vec<HeadingTruth> = (0..200)
            .map(|i| HeadingTruth {
                t_s: f64::from(i) * 0.02,
                heading_deg: 359.0,
                moving: i >= 100,
            })
            .collect();
        // Still: +0.5° everywhere. Moving: errors 0.1, 0.2, ..., 10.0° (so RMS, p95 and max are known), σ 2.5°:
        // |e| ≤ 5° on 50 of the 100.
        let outputs: Vec<HeadingOutput> = truth
            .iter()
            .enumerate()
            .map(|(i, t)| HeadingOutput {
                t_s: t.t_s + 1e-4,
                heading_deg: if t.moving {
                    (t.heading_deg + (i - 99) as f64 * 0.1) % 360.0
                } else {
                    t.heading_deg + 0.5
                },
                heading_sigma_deg: 2.5,
            })
            .collect();
        let s = score_moving(&outputs, &truth).unwrap_or_else(|e| panic!("{e}"));
        let m = s.moving.unwrap_or_else(|| panic!("no moving"));
        let st = s.still.unwrap_or_else(|| panic!("no still"));
        assert_eq!((m.samples, st.samples), (100, 100));
        let want_rms =
            ((1..=100).map(|k| (f64::from(k) * 0.1).powi(2)).sum::<f64>() / 100.0).sqrt();
        assert!((m.rms_deg - want_rms).abs() < 1e-9, "{}", m.rms_deg);
        assert!((m.p95_deg - 9.5).abs() < 1e-9 && (m.max_deg - 10.0).abs() < 1e-9);
        assert!((st.rms_deg - 0.5).abs() < 1e-9);
        assert_eq!(s.moving_within_2sigma, Some(0.5));
        // Other times: nothing to score.
        let late: Vec<HeadingOutput> = outputs
            .iter()
            .map(|o| HeadingOutput {
                t_s: o.t_s + 0.01,
                ..*o
            })
            .collect();
        assert_eq!(score_moving(&late, &truth), Err(ScoreError::NothingMatched));
    }
}
