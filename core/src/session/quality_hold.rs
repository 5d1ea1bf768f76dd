//! `attitude_quality` as the outputs say it: the estimator's state per sample, held so that it does not flap.
//!
//! Standing with the engine running, the estimator's per-sample state goes `still` ↔ `gnss_aided` several
//! times a second (its `dynamic` test trips on a vibration): 99 switches in a 20 s stop. What is said is
//! held instead: a state holds at least [`HOLD_S`] of device time, and is then left only for a state the
//! estimator was in for at least [`SHARE`] of the last [`HOLD_S`]. A change of the heading's validity (its
//! 1σ crossing THS's limit, [`crate::output::nmea::THS_VALID_SIGMA_DEG`]) is said at once, and so is a
//! change between GNSS-aided and not (`gnss_aided` ↔ `unaided` or `carried`): the GNSS going away (or coming
//! back) is not a flap, and held it said `gnss_aided` beside `"gnss_aided":false` for up to 1.7 s after the
//! estimator lost the GNSS (the yard end to end, GNSS stopped mid-drive).
//!
//! Only the word changes: the heading, its 1σ and who serves it stay the estimator's, per sample.

use std::collections::VecDeque;

use compassd_model::attitude::AttitudeQuality;

/// Least time a said state holds, and the window a new one is judged over, seconds of device time.
pub(crate) const HOLD_S: f64 = 1.0;
/// The share of the window a new state needs (hysteresis: a state at half the time never takes over).
pub(crate) const SHARE: f64 = 2.0 / 3.0;

/// The held state (see the module's text).
#[derive(Debug, Default)]
pub(crate) struct QualityHold {
    /// The state said, and since when.
    said: Option<(AttitudeQuality, f64)>,
    /// Whether the heading was valid at the last sample.
    valid: Option<bool>,
    /// The estimator's states of the last [`HOLD_S`], with their times.
    recent: VecDeque<(f64, AttitudeQuality)>,
}

impl QualityHold {
    /// The state to say for the estimator's state `raw` at device time `t_s`, its heading valid or not.
    pub(crate) fn push(&mut self, t_s: f64, raw: AttitudeQuality, valid: bool) -> AttitudeQuality {
        // A clock that went back (another module, a restart) starts over.
        if self.recent.back().is_some_and(|(t, _)| t_s < *t) || !t_s.is_finite() {
            *self = Self::default();
        }
        self.recent.push_back((t_s, raw));
        while self.recent.front().is_some_and(|(t, _)| *t < t_s - HOLD_S) {
            self.recent.pop_front();
        }
        let validity_changed = self.valid.is_some_and(|v| v != valid);
        self.valid = Some(valid);
        let unaided =
            |q: AttitudeQuality| matches!(q, AttitudeQuality::Unaided | AttitudeQuality::Carried);
        let aiding_changed = self.said.is_some_and(|(q, _)| {
            (q == AttitudeQuality::GnssAided && unaided(raw))
                || (unaided(q) && raw == AttitudeQuality::GnssAided)
        });
        let said = match self.said {
            None => (raw, t_s),
            Some(_) if validity_changed || aiding_changed => (raw, t_s),
            Some((q, since)) if q != raw && t_s - since >= HOLD_S => match self.dominant() {
                Some(d) if d != q => (d, t_s),
                _ => (q, since),
            },
            Some(s) => s,
        };
        self.said = Some(said);
        said.0
    }

    /// The state the estimator was in for at least [`SHARE`] of the window, if one was.
    fn dominant(&self) -> Option<AttitudeQuality> {
        let n = self.recent.len();
        // At most two states can each hold more than half the window: count the latest sample's and, failing,
        // the others'.
        let share = |q: AttitudeQuality| {
            self.recent.iter().filter(|(_, r)| *r == q).count() as f64 / n.max(1) as f64
        };
        self.recent
            .iter()
            .rev()
            .map(|(_, q)| *q)
            .find(|q| share(*q) >= SHARE)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use AttitudeQuality as Q;

    /// Switches said over `states` at 50 Hz, all valid.
    fn said(states: impl Iterator<Item = Q>) -> Vec<(f64, Q)> {
        let mut h = QualityHold::default();
        let mut out: Vec<(f64, Q)> = Vec::new();
        for (i, raw) in states.enumerate() {
            let t = i as f64 * 0.02;
            let q = h.push(t, raw, true);
            if out.last().is_none_or(|(_, last)| *last != q) {
                out.push((t, q));
            }
        }
        out
    }

    /// Driving, then a 20 s stop whose per-sample state flaps still ↔ gnss_aided five times a second (a tenth
    /// of the time gnss_aided), then driving again: two switches, each within a second of the change.
    #[test]
    fn a_flapping_stop_is_said_once() {
        let states = (0..1500).map(|i| {
            let t = f64::from(i) * 0.02;
            // Driving, or one sample in ten of the stop.
            if !(5.0..25.0).contains(&t) || i % 10 == 0 {
                Q::GnssAided
            } else {
                Q::Still
            }
        });
        let out = said(states);
        assert_eq!(out.len(), 3, "{out:?}");
        assert_eq!(
            (out[0].1, out[1].1, out[2].1),
            (Q::GnssAided, Q::Still, Q::GnssAided)
        );
        assert!(out[1].0 > 5.0 && out[1].0 < 6.0, "{out:?}");
        assert!(out[2].0 > 25.0 && out[2].0 < 26.0, "{out:?}");
        // Without the hold, every flap is said.
        let raw_switches = (1..1500)
            .filter(|i| (5.0..25.0).contains(&(f64::from(*i) * 0.02)) && i % 10 <= 1)
            .count();
        assert!(raw_switches > 150, "{raw_switches}");
    }

    /// Half the time in each state: neither takes over from the state said (hysteresis), however long.
    #[test]
    fn an_even_split_keeps_the_state_said() {
        let states = (0..3000).map(|i| {
            if i < 100 || (i / 5) % 2 == 0 {
                Q::Still
            } else {
                Q::GnssAided
            }
        });
        assert_eq!(said(states).len(), 1);
    }

    /// A state holds a second even when the estimator left it at once; a validity change is said at once.
    #[test]
    fn a_state_holds_a_second_unless_the_validity_changes() {
        let mut h = QualityHold::default();
        assert_eq!(h.push(0.0, Q::Initialising, true), Q::Initialising);
        assert_eq!(
            h.push(1.0, Q::Carried, true),
            Q::Initialising,
            "one sample is no majority"
        );
        for i in 1..=40 {
            h.push(1.0 + f64::from(i) * 0.02, Q::Carried, true);
        }
        assert_eq!(h.push(1.82, Q::Carried, true), Q::Carried);
        // Just switched: a new state waits its second.
        assert_eq!(h.push(1.84, Q::Unaided, true), Q::Carried);
        // The heading turns invalid: said at once, whatever the hold.
        assert_eq!(h.push(1.86, Q::Unaided, false), Q::Unaided);
        assert_eq!(h.push(1.88, Q::Carried, false), Q::Unaided);
        // A clock that went back starts over.
        assert_eq!(h.push(0.5, Q::Still, true), Q::Still);
    }

    /// The GNSS going away or coming back is said at once, whatever the hold; a stop's flaps are still held.
    #[test]
    fn losing_or_regaining_the_gnss_is_said_at_once() {
        let mut h = QualityHold::default();
        for i in 0..100 {
            h.push(f64::from(i) * 0.02, Q::GnssAided, true);
        }
        // Just after a stop's first flap: held as before.
        assert_eq!(h.push(2.0, Q::Still, true), Q::GnssAided);
        assert_eq!(h.push(2.02, Q::Carried, true), Q::Carried);
        assert_eq!(
            h.push(2.04, Q::Unaided, true),
            Q::Carried,
            "unaided ↔ carried is held"
        );
        assert_eq!(h.push(2.06, Q::GnssAided, true), Q::GnssAided);
        assert_eq!(h.push(2.08, Q::Unaided, true), Q::Unaided);
    }
}
