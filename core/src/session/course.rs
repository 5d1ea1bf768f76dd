//! The estimator's GNSS-course check ([`AttitudeQuality::CourseMismatch`]) as the service says it: once when
//! it starts and once when it has cleared, not per sample (the outputs' `attitude_quality` says it per
//! sample). `apply` counts the same rows in a warning.
//!
//! The estimator latches the check (said beyond 30°, cleared below 20° over a minute of straights) and then
//! marks every sample it serves on the road model (`gnss_aided`, `unaided`, `carried`, and `still`: a stop
//! does not turn the module in its mount). So a moving sample without it is the check cleared, or a seaway,
//! whose model never makes it; a `still` one (a stop before it was said) says nothing of it. Cleared is said
//! only after [`CLEAR_S`] of moving samples without it, so a flip back at the threshold is not logged twice.

use compassd_model::attitude::AttitudeQuality;

/// Device time of moving samples without `course_mismatch` before it is said cleared, s.
pub const CLEAR_S: f64 = 10.0;

/// What is said of the GNSS course against the heading.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CourseMismatch {
    /// Moving samples are `course_mismatch` from device time `since_s`.
    Started {
        /// The first one's device time, s.
        since_s: f64,
    },
    /// Moving samples without it for [`CLEAR_S`] from device time `t_s`, after it had lasted `lasted_s`.
    Cleared {
        /// The first moving sample without it, device time, s.
        t_s: f64,
        /// From its start to `t_s`, s.
        lasted_s: f64,
    },
    /// No estimator serves any more (the link ended, a reload turned it off): nothing is known of it.
    Stopped,
}

/// Follows the estimator's per-sample quality (see the module's text).
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct CourseWatch {
    /// Said started, from this device time.
    since_s: Option<f64>,
    /// While said: moving samples without it from this device time.
    clear_from_s: Option<f64>,
}

impl CourseWatch {
    /// The estimator's quality `q` at device time `t_s`: what to say, if anything changed.
    pub(super) fn push(&mut self, t_s: f64, q: AttitudeQuality) -> Option<CourseMismatch> {
        use AttitudeQuality as Q;
        match (q, self.since_s) {
            (Q::CourseMismatch, None) => {
                *self = Self {
                    since_s: Some(t_s),
                    clear_from_s: None,
                };
                Some(CourseMismatch::Started { since_s: t_s })
            }
            (Q::CourseMismatch, Some(_)) => {
                self.clear_from_s = None;
                None
            }
            (Q::GnssAided | Q::Unaided | Q::Carried | Q::Seaway | Q::SeawayGnss, Some(since)) => {
                let from = *self.clear_from_s.get_or_insert(t_s);
                // A clock that went back (the module restarted) is not a long clear: it starts over from it.
                if t_s < from {
                    self.clear_from_s = Some(t_s);
                    return None;
                }
                (t_s - from >= CLEAR_S).then(|| {
                    *self = Self::default();
                    CourseMismatch::Cleared {
                        t_s: from,
                        lasted_s: from - since,
                    }
                })
            }
            _ => None,
        }
    }

    /// The estimator stopped: `Stopped` when a mismatch was said.
    pub(super) fn stop(&mut self) -> Option<CourseMismatch> {
        let said = self.since_s.is_some();
        *self = Self::default();
        said.then_some(CourseMismatch::Stopped)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use AttitudeQuality as Q;

    /// At 10 Hz: a drive's moving samples, its stops, the check latched for a while: said once when it starts
    /// and once when it clears, the stops in between saying nothing and ending nothing.
    #[test]
    fn a_mismatch_is_said_once_when_it_starts_and_once_when_it_clears() {
        let mut w = CourseWatch::default();
        let mut said = Vec::new();
        // Samples counted, so that their times are exact tenths.
        let mut k = 0u32;
        let mut run = |w: &mut CourseWatch, q: Q, seconds: u32, said: &mut Vec<CourseMismatch>| {
            for _ in 0..seconds * 10 {
                said.extend(w.push(f64::from(k) / 10.0, q));
                k += 1;
            }
        };
        run(&mut w, Q::GnssAided, 30, &mut said);
        assert!(said.is_empty());
        run(&mut w, Q::CourseMismatch, 60, &mut said);
        run(&mut w, Q::Still, 20, &mut said);
        run(&mut w, Q::CourseMismatch, 30, &mut said);
        // Fewer than CLEAR_S seconds without it, then it again: not cleared.
        run(&mut w, Q::GnssAided, 5, &mut said);
        run(&mut w, Q::CourseMismatch, 5, &mut said);
        assert_eq!(said, vec![CourseMismatch::Started { since_s: 30.0 }]);
        run(&mut w, Q::Unaided, 30, &mut said);
        assert_eq!(said.len(), 2, "{said:?}");
        match said[1] {
            CourseMismatch::Cleared { t_s, lasted_s } => {
                assert!((t_s - 150.0).abs() < 0.05, "{t_s}");
                assert!((lasted_s - 120.0).abs() < 0.05, "{lasted_s}");
            }
            other => panic!("{other:?}"),
        }
        // Said again when it comes back, and the estimator's end says it is not known any more.
        run(&mut w, Q::CourseMismatch, 1, &mut said);
        assert!(
            matches!(said[2], CourseMismatch::Started { .. }),
            "{said:?}"
        );
        assert_eq!(w.stop(), Some(CourseMismatch::Stopped));
        assert_eq!(w.stop(), None);
    }
}
