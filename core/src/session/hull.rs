//! Whether the estimator serves the vehicle as a hull in a seaway (`attitude_quality` `seaway` or
//! `seaway_gnss`), said once when it starts and once when it ends, with the reason (the outputs say it per
//! sample; before, no log line said that an undeclared vehicle was taken for a hull).

use compassd_model::attitude::AttitudeQuality;

/// What is said of the vehicle served as a hull.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum HullNews {
    /// Served as a hull from device time `t_s`; `gnss`: by the marine filter with GNSS (`seaway_gnss`).
    Started { t_s: f64, gnss: bool },
    /// No longer from device time `t_s`, after `lasted_s`; `stopped`: the vehicle stood still.
    Ended {
        t_s: f64,
        lasted_s: f64,
        stopped: bool,
    },
}

/// Follows the quality the outputs say (held, see [`super::quality_hold`]).
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct HullWatch {
    /// Served as a hull since this device time.
    since_s: Option<f64>,
}

impl HullWatch {
    /// The quality `q` said at device time `t_s`: what to say, if it changed.
    pub(super) fn push(&mut self, t_s: f64, q: AttitudeQuality) -> Option<HullNews> {
        use AttitudeQuality as Q;
        let hull = matches!(q, Q::Seaway | Q::SeawayGnss);
        match (hull, self.since_s) {
            (true, None) => {
                self.since_s = Some(t_s);
                Some(HullNews::Started {
                    t_s,
                    gnss: q == Q::SeawayGnss,
                })
            }
            // `initialising` is the estimator starting afresh, which says nothing of the vehicle yet.
            (false, Some(since)) if q != Q::Initialising => {
                self.since_s = None;
                Some(HullNews::Ended {
                    t_s,
                    lasted_s: (t_s - since).max(0.0),
                    stopped: q == Q::Still,
                })
            }
            _ => None,
        }
    }

    /// Logs `news` (`declared_boat`: `installation.vehicle = "boat"`, the estimator's seaway model from the
    /// start).
    pub(super) fn log(news: HullNews, declared_boat: bool) {
        match news {
            HullNews::Started { t_s, gnss } => {
                let reason = if declared_boat {
                    "installation.vehicle = \"boat\": the seaway model serves"
                } else {
                    "undeclared vehicle: its swing looks like a hull's in waves (the field turning with the \
                     accelerometer about a horizontal axis); a land vehicle that is not should set \
                     installation.vehicle = \"land\""
                };
                tracing::info!(
                    t_s,
                    gnss_aided = gnss,
                    "the vehicle is served as a hull in a seaway (attitude_quality {}): {reason}",
                    if gnss { "seaway_gnss" } else { "seaway" }
                );
            }
            HullNews::Ended {
                t_s,
                lasted_s,
                stopped,
            } => {
                let reason = if stopped {
                    "it stood still (a hull at sea does not)"
                } else {
                    "its swing no longer looks like a hull's"
                };
                tracing::info!(
                    t_s,
                    lasted_s,
                    "the vehicle is no longer served as a hull in a seaway: {reason}"
                );
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use AttitudeQuality as Q;

    /// Said once when a seaway starts and once when it ends, not per sample; `initialising` ends nothing.
    #[test]
    fn a_hull_is_said_once_when_it_starts_and_once_when_it_ends() {
        let mut w = HullWatch::default();
        let mut said = Vec::new();
        let qs = [
            (0.0, Q::Initialising),
            (1.0, Q::Carried),
            (2.0, Q::Seaway),
            (3.0, Q::Seaway),
            (4.0, Q::Initialising),
            (5.0, Q::Seaway),
            (6.0, Q::Still),
            (7.0, Q::Still),
            (8.0, Q::SeawayGnss),
            (9.0, Q::GnssAided),
        ];
        for (t, q) in qs {
            said.extend(w.push(t, q));
        }
        assert_eq!(
            said,
            vec![
                HullNews::Started {
                    t_s: 2.0,
                    gnss: false
                },
                HullNews::Ended {
                    t_s: 6.0,
                    lasted_s: 4.0,
                    stopped: true
                },
                HullNews::Started {
                    t_s: 8.0,
                    gnss: true
                },
                HullNews::Ended {
                    t_s: 9.0,
                    lasted_s: 1.0,
                    stopped: false
                },
            ]
        );
    }
}
