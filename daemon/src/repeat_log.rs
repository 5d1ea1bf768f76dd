//! Warnings that repeat (a UDP send that keeps failing, a device that stays away): logged the first time, then
//! summarised with a count at most once per `service.log_repeat_s`, so the journal keeps the news rather than
//! hundreds of copies of it.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// `service.log_repeat_s`, set once at start (the outputs and the device loop share it).
static REPEAT_EVERY_S: AtomicU64 = AtomicU64::new(60);

/// Sets the summary interval (`service.log_repeat_s`).
pub(crate) fn set_interval(every: Duration) {
    REPEAT_EVERY_S.store(every.as_secs().max(1), Ordering::Relaxed);
}

/// The summary interval in force.
pub(crate) fn interval() -> Duration {
    Duration::from_secs(REPEAT_EVERY_S.load(Ordering::Relaxed))
}

/// What to do with one occurrence of a repeated warning.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Occurrence {
    /// The first one: log it in full.
    First,
    /// A summary is due: log it with the number of occurrences not logged since the last line.
    Summary {
        /// Occurrences since the last line, this one included.
        repeated: u64,
    },
    /// Counted, not logged.
    Quiet,
}

/// One repeated warning's state.
#[derive(Debug, Clone)]
pub(crate) struct RateLimitedLog {
    every: Duration,
    last_logged: Option<Instant>,
    unlogged: u64,
}

impl RateLimitedLog {
    /// With the interval in force ([`interval`]).
    pub(crate) fn new() -> Self {
        Self::every(interval())
    }

    /// With an explicit interval.
    pub(crate) fn every(every: Duration) -> Self {
        Self {
            every,
            last_logged: None,
            unlogged: 0,
        }
    }

    /// One more occurrence at `now`.
    pub(crate) fn hit(&mut self, now: Instant) -> Occurrence {
        match self.last_logged {
            None => {
                self.last_logged = Some(now);
                Occurrence::First
            }
            Some(t) if now.saturating_duration_since(t) >= self.every => {
                self.last_logged = Some(now);
                let repeated = self.unlogged + 1;
                self.unlogged = 0;
                Occurrence::Summary { repeated }
            }
            Some(_) => {
                self.unlogged += 1;
                Occurrence::Quiet
            }
        }
    }

    /// This log's summary interval.
    pub(crate) fn interval(&self) -> Duration {
        self.every
    }

    /// Whether the warning is active (an occurrence since the last [`reset`](Self::reset)).
    pub(crate) fn active(&self) -> bool {
        self.last_logged.is_some()
    }

    /// The condition ended: returns the occurrences not logged yet, and starts over.
    pub(crate) fn reset(&mut self) -> u64 {
        let n = self.unlogged;
        self.last_logged = None;
        self.unlogged = 0;
        n
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_is_logged_then_one_summary_per_interval_with_the_count() {
        let t0 = Instant::now();
        let s = Duration::from_secs(1);
        let mut log = RateLimitedLog::every(Duration::from_secs(60));
        assert!(!log.active());
        assert_eq!(log.hit(t0), Occurrence::First);
        // 800 failures in 8 s (what the UDP output logged before): all quiet.
        for i in 1..800u32 {
            assert_eq!(log.hit(t0 + s * i / 100), Occurrence::Quiet);
        }
        assert_eq!(log.hit(t0 + s * 60), Occurrence::Summary { repeated: 800 });
        assert_eq!(log.hit(t0 + s * 61), Occurrence::Quiet);
        assert_eq!(log.reset(), 1);
        assert!(!log.active());
        assert_eq!(log.hit(t0 + s * 62), Occurrence::First);
    }
}
