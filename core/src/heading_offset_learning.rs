//! The service's learning of the residual heading offset A (the lubber line) from gpsd's course while a land
//! vehicle drives straight, as ArduPilot aligns yaw from GPS velocity: sans-IO, device seconds in.
//!
//! The estimate is [`compassd_model::heading_offset::estimate_heading_offset`]'s (course against compass on
//! straight stretches, the 1σ from the scatter of the stretches' means) over the fixes and headings of the last
//! [`HeadingOffsetLearning::window_s`]. The headings are the ones served, with the A in force, so the estimate
//! is the change of A. A change is proposed only when it passes every gate:
//! - at least [`HeadingOffsetLearning::min_stretches`] straight stretches and their 1σ at most
//!   [`HeadingOffsetLearning::max_sigma_deg`];
//! - the change at least [`HeadingOffsetLearning::min_change_deg`] and three times its 1σ (smaller is noise);
//! - the new A within ±[`HeadingOffsetLearning::max_offset_deg`] (more is a wrong mount, not a bracket);
//! - at most one write per [`HeadingOffsetLearning::min_interval_s`].
//!
//! On water the course is not the heading (leeway, current): the service never runs this on a boat
//! (`installation.vehicle = "boat"`).

use std::collections::VecDeque;

use compassd_model::gnss::GnssFix;
use compassd_model::heading::heading_difference_deg;
use compassd_model::heading_offset::{
    estimate_heading_offset, HeadingOffset, HeadingOffsetError, HeadingOffsetSettings,
};

/// When the service proposes a new A.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeadingOffsetLearning {
    /// What counts as driving straight, and the fewest fixes.
    pub straight: HeadingOffsetSettings,
    /// Fewest straight stretches for a proposal.
    pub min_stretches: usize,
    /// Largest 1σ of a proposal, degrees.
    pub max_sigma_deg: f64,
    /// Smallest change worth writing, degrees (and never below three times its 1σ).
    pub min_change_deg: f64,
    /// Largest |A|, degrees: beyond it the module is mounted otherwise than declared.
    pub max_offset_deg: f64,
    /// The span of driving the estimate looks at, seconds.
    pub window_s: f64,
    /// The least time between two proposals that were written, seconds (`health.min_interval_s`).
    pub min_interval_s: f64,
    /// Fixes between two evaluations.
    pub evaluate_every: usize,
}

impl Default for HeadingOffsetLearning {
    fn default() -> Self {
        Self {
            straight: HeadingOffsetSettings {
                min_fixes: 50,
                ..HeadingOffsetSettings::default()
            },
            min_stretches: 8,
            max_sigma_deg: 0.3,
            min_change_deg: 0.3,
            max_offset_deg: 20.0,
            window_s: 1800.0,
            min_interval_s: 3600.0,
            evaluate_every: 25,
        }
    }
}

/// A new A that passed the gates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeadingOffsetProposal {
    /// The new A, degrees, in (−180, 180].
    pub offset_deg: f64,
    /// Its 1σ, degrees.
    pub sigma_deg: f64,
    /// The change from the A in force, degrees.
    pub change_deg: f64,
    /// The estimate of the change it comes from.
    pub estimate: HeadingOffset,
}

/// Why the latest evaluation proposed nothing (for the status board and the log).
#[derive(Debug, Clone, PartialEq)]
pub enum Waiting {
    /// Not enough straight driving yet.
    Straight(HeadingOffsetError),
    /// An estimate, not yet good enough: its 1σ or its stretches.
    Uncertain(HeadingOffset),
    /// The A in force agrees with the course (the change is below the gate).
    Agrees(HeadingOffset),
    /// The change would take |A| beyond the limit: the declared mount is wrong.
    TooLarge {
        /// The A the course implies, degrees.
        offset_deg: f64,
    },
    /// A change is due but the last write is too recent.
    RateLimited(HeadingOffset),
}

/// The learner: push fixes and headings, ask [`HeadingOffsetLearner::plan`] after a fix.
#[derive(Debug, Clone)]
pub struct HeadingOffsetLearner {
    settings: HeadingOffsetLearning,
    offset_deg: f64,
    fixes: VecDeque<GnssFix>,
    headings: VecDeque<(f64, f64)>,
    since_evaluation: usize,
    last_write_s: Option<f64>,
    /// The headings of the open [`HEADING_SPACING_S`].
    bin: Option<HeadingBin>,
    /// The latest evaluation's verdict.
    pub waiting: Option<Waiting>,
}

/// Headings are kept as means over this span, seconds (the estimate interpolates them).
const HEADING_SPACING_S: f64 = 0.1;

/// The served headings of one [`HEADING_SPACING_S`], averaged about the first (no wrap at north).
#[derive(Debug, Clone, Copy)]
struct HeadingBin {
    t0_s: f64,
    t_sum_s: f64,
    first_deg: f64,
    sum_deg: f64,
    n: usize,
}

impl HeadingOffsetLearner {
    /// A learner for a calibration whose A is `offset_deg` (0 when unknown).
    pub fn new(settings: HeadingOffsetLearning, offset_deg: f64) -> Self {
        Self {
            settings,
            offset_deg,
            fixes: VecDeque::new(),
            headings: VecDeque::new(),
            since_evaluation: 0,
            last_write_s: None,
            bin: None,
            waiting: None,
        }
    }

    /// The A in force, degrees.
    pub fn offset_deg(&self) -> f64 {
        self.offset_deg
    }

    /// A served heading (magnetic, with the A in force), device seconds. Kept as the mean of each
    /// [`HEADING_SPACING_S`] (the estimate interpolates between them; one sample's noise would read as turning).
    pub fn push_heading(&mut self, t_s: f64, heading_deg: f64) {
        if !(t_s.is_finite() && heading_deg.is_finite()) {
            return;
        }
        match &mut self.bin {
            Some(b) if t_s < b.t0_s + HEADING_SPACING_S && t_s >= b.t0_s => {
                b.sum_deg += heading_difference_deg(heading_deg, b.first_deg);
                b.t_sum_s += t_s;
                b.n += 1;
                return;
            }
            _ => {}
        }
        if let Some(b) = self.bin.take() {
            let n = b.n as f64;
            self.headings.push_back((
                b.t_sum_s / n,
                compassd_model::heading::wrap_360(b.first_deg + b.sum_deg / n),
            ));
        }
        self.bin = Some(HeadingBin {
            t0_s: t_s,
            t_sum_s: t_s,
            first_deg: heading_deg,
            sum_deg: 0.0,
            n: 1,
        });
        let oldest = t_s - self.settings.window_s;
        while self.headings.front().is_some_and(|(t, _)| *t < oldest) {
            self.headings.pop_front();
        }
    }

    /// A GNSS fix on the device clock.
    pub fn push_fix(&mut self, fix: GnssFix) {
        if self.fixes.back().is_some_and(|f| fix.t_s <= f.t_s) {
            return;
        }
        self.fixes.push_back(fix);
        self.since_evaluation += 1;
        let oldest = fix.t_s - self.settings.window_s;
        while self.fixes.front().is_some_and(|f| f.t_s < oldest) {
            self.fixes.pop_front();
        }
    }

    /// Every [`HeadingOffsetLearning::evaluate_every`] fixes: a new A when the course shows one that passes
    /// the gates at `now_s` (device seconds), with `declination_deg` where the vehicle is.
    #[must_use = "a proposal not written is a heading offset lost"]
    // `!(x <= limit)`: a NaN fails the gate.
    #[allow(clippy::neg_cmp_op_on_partial_ord)]
    pub fn plan(&mut self, now_s: f64, declination_deg: f64) -> Option<HeadingOffsetProposal> {
        if self.since_evaluation < self.settings.evaluate_every {
            return None;
        }
        self.since_evaluation = 0;
        let s = &self.settings;
        let fixes: Vec<GnssFix> = self.fixes.iter().copied().collect();
        let headings: Vec<(f64, f64)> = self.headings.iter().copied().collect();
        let est = match estimate_heading_offset(&fixes, &headings, declination_deg, &s.straight) {
            Ok(e) => e,
            Err(e) => {
                self.waiting = Some(Waiting::Straight(e));
                return None;
            }
        };
        // The 1σ comes from the scatter of a few stretches' means: widened by the Student t's spread for
        // their number (k − 1 degrees of freedom), so a handful of agreeing stretches is not taken for more
        // than it shows.
        let k = est.stretches as f64;
        let est = HeadingOffset {
            sigma_deg: est.sigma_deg
                * if k > 3.0 {
                    ((k - 1.0) / (k - 3.0)).sqrt()
                } else {
                    f64::INFINITY
                },
            ..est
        };
        let offset_deg = heading_difference_deg(self.offset_deg + est.offset_deg, 0.0);
        self.waiting = Some(
            if est.stretches < s.min_stretches || !(est.sigma_deg <= s.max_sigma_deg) {
                Waiting::Uncertain(est)
            } else if !(est.offset_deg.abs() >= s.min_change_deg.max(3.0 * est.sigma_deg)) {
                Waiting::Agrees(est)
            } else if !(offset_deg.abs() <= s.max_offset_deg) {
                Waiting::TooLarge { offset_deg }
            } else if self
                .last_write_s
                .is_some_and(|t| now_s - t < s.min_interval_s)
            {
                Waiting::RateLimited(est)
            } else {
                self.waiting = None;
                return Some(HeadingOffsetProposal {
                    offset_deg,
                    sigma_deg: est.sigma_deg,
                    change_deg: est.offset_deg,
                    estimate: est,
                });
            },
        );
        None
    }

    /// The proposal was written and verified at `now_s`: its A is in force, and the headings seen so far
    /// (with the old A) are forgotten.
    pub fn written(&mut self, now_s: f64, offset_deg: f64) {
        self.offset_deg = offset_deg;
        self.last_write_s = Some(now_s);
        self.fixes.clear();
        self.headings.clear();
        self.bin = None;
        self.since_evaluation = 0;
    }

    /// A write that failed at `now_s`: counts against the rate limit too.
    pub fn write_failed(&mut self, now_s: f64) {
        self.last_write_s = Some(now_s);
    }
}

#[cfg(test)]
mod tests;
