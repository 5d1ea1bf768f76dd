//! Output rates: a heading stream at the sensor's rate thinned to `output.nmea_rate_hz` (or
//! `output.json_rate_hz`) by device time, so the rate holds whatever the host's scheduling does.

/// Lets one heading through per period of device time, on a fixed grid (no drift from the sample rate's
/// jitter); starts over when device time jumps back (a new module, a restarted clock) or far ahead (a gap).
#[derive(Debug, Clone)]
pub(crate) struct Decimator {
    period_s: f64,
    next_s: Option<f64>,
}

impl Decimator {
    /// At most `rate_hz` headings a second; `None` lets every heading through.
    pub(crate) fn new(rate_hz: Option<f64>) -> Self {
        Self {
            period_s: rate_hz
                .filter(|r| r.is_finite() && *r > 0.0)
                .map_or(0.0, |r| 1.0 / r),
            next_s: None,
        }
    }

    /// Whether the heading at device time `t_s` goes out.
    pub(crate) fn admit(&mut self, t_s: f64) -> bool {
        if self.period_s == 0.0 || !t_s.is_finite() {
            return true;
        }
        // Half a sample of slack at 1000 Hz: a heading stamped a hair before its slot still takes it.
        let slack = 5e-4_f64.min(self.period_s / 2.0);
        match self.next_s {
            Some(next) if t_s + slack < next && next - t_s <= 2.0 * self.period_s => false,
            Some(next) if t_s + slack >= next && t_s - next < self.period_s => {
                self.next_s = Some(next + self.period_s);
                true
            }
            _ => {
                self.next_s = Some(t_s + self.period_s);
                true
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn passed(d: &mut Decimator, times: impl Iterator<Item = f64>) -> Vec<f64> {
        times.filter(|t| d.admit(*t)).collect()
    }

    #[test]
    fn a_100_hz_stream_becomes_10_hz_on_a_fixed_grid() {
        let mut d = Decimator::new(Some(10.0));
        // 100 Hz with ±0.2 ms of jitter, 10 s.
        let times = (0..1000).map(|i| i as f64 * 0.01 + if i % 2 == 0 { 2e-4 } else { -2e-4 });
        let out = passed(&mut d, times);
        assert_eq!(out.len(), 100);
        for (k, t) in out.iter().enumerate() {
            assert!((t - k as f64 * 0.1).abs() < 1e-3, "{k}: {t}");
        }
    }

    #[test]
    fn full_rate_and_clock_restarts() {
        let mut all = Decimator::new(None);
        assert_eq!(passed(&mut all, (0..50).map(|i| i as f64 * 0.01)).len(), 50);
        let mut d = Decimator::new(Some(10.0));
        assert!(d.admit(100.0));
        assert!(!d.admit(100.05));
        // A new module whose clock starts at zero: served at once, then on the new grid.
        assert!(d.admit(0.0));
        assert!(!d.admit(0.05));
        assert!(d.admit(0.1));
        // A gap of a minute: the next heading goes out and the grid restarts there.
        assert!(d.admit(60.0));
        assert!(!d.admit(60.01));
        assert!(d.admit(60.1));
        assert!(d.admit(f64::NAN), "an unknown time is never held back");
    }
}
