//! A GNSS velocity fix as the attitude estimator and the installation layer use it: speed over ground, course
//! over ground (track) and vertical speed, at the fix's validity time on the samples' clock.
//!
//! gpsd's TPV carries the same quantities (`speed`, `track`, `climb`, `time`). Track is undefined when the
//! receiver is slow or stopped; a fix without track still says the speed.

use nalgebra::Vector3;

/// Below this speed a fix's track is not used even when the receiver gives one (a standing receiver's track
/// is noise).
pub const TRACK_MIN_SPEED_MPS: f64 = 0.5;

/// The fastest speed a fix may report (a road vehicle or a boat; a larger value is a receiver fault).
pub const MAX_SPEED_MPS: f64 = 150.0;

/// The largest vertical speed a fix may report.
pub const MAX_CLIMB_MPS: f64 = 50.0;

/// One GNSS velocity fix.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GnssFix {
    /// Validity time of the fix on the samples' clock, seconds.
    pub t_s: f64,
    /// Speed over ground, m/s (≥ 0).
    pub speed_mps: f64,
    /// Course over ground, degrees clockwise from true north in [0, 360); `None` when the receiver gives none.
    pub track_deg: Option<f64>,
    /// Vertical speed, m/s, up positive; `None` when the receiver gives none.
    pub climb_mps: Option<f64>,
}

impl GnssFix {
    /// The horizontal velocity in the local level frame (north, east), m/s, when it is known: from speed and
    /// track, or zero when the speed is below [`TRACK_MIN_SPEED_MPS`] (a stop). `None` when the vehicle moves
    /// and the track is missing.
    pub fn velocity_ne_mps(&self) -> Option<(f64, f64)> {
        if !self.speed_mps.is_finite() {
            return None;
        }
        match self.track_deg {
            Some(track) if self.speed_mps >= TRACK_MIN_SPEED_MPS && track.is_finite() => {
                let r = track.to_radians();
                Some((self.speed_mps * r.cos(), self.speed_mps * r.sin()))
            }
            _ if self.speed_mps < TRACK_MIN_SPEED_MPS => Some((0.0, 0.0)),
            _ => None,
        }
    }

    /// The velocity in NED, m/s (down = −climb; 0 when the climb is unknown).
    pub fn velocity_ned_mps(&self) -> Option<Vector3<f64>> {
        let (n, e) = self.velocity_ne_mps()?;
        Some(Vector3::new(n, e, -self.climb_mps.unwrap_or(0.0)))
    }

    /// Why this fix is not a plausible measurement, if it is not: a non-finite or negative time or speed, a
    /// speed above [`MAX_SPEED_MPS`], a track outside [0, 360] or a climb above [`MAX_CLIMB_MPS`].
    pub fn implausible(&self) -> Option<&'static str> {
        if !self.t_s.is_finite() {
            return Some("the time is not a finite number");
        }
        if !self.speed_mps.is_finite() || self.speed_mps < 0.0 {
            return Some("the speed is not a finite number ≥ 0 m/s");
        }
        if self.speed_mps > MAX_SPEED_MPS {
            return Some("the speed is above 150 m/s");
        }
        if let Some(t) = self.track_deg {
            if !(t.is_finite() && (0.0..=360.0).contains(&t)) {
                return Some("the track is not within 0-360°");
            }
        }
        if let Some(c) = self.climb_mps {
            if !(c.is_finite() && c.abs() <= MAX_CLIMB_MPS) {
                return Some("the climb is not within ±50 m/s");
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn velocity_from_speed_and_track() {
        let f = GnssFix {
            t_s: 1.0,
            speed_mps: 10.0,
            track_deg: Some(90.0),
            climb_mps: Some(1.0),
        };
        let v = f.velocity_ned_mps();
        assert!(v.is_some_and(|v| v.x.abs() < 1e-12 && (v.y - 10.0).abs() < 1e-12 && v.z == -1.0));
        let stopped = GnssFix {
            speed_mps: 0.1,
            track_deg: None,
            ..f
        };
        assert_eq!(stopped.velocity_ne_mps(), Some((0.0, 0.0)));
        let no_track = GnssFix {
            track_deg: None,
            ..f
        };
        assert_eq!(no_track.velocity_ne_mps(), None);
    }

    #[test]
    fn implausible_fixes_are_named() {
        let ok = GnssFix {
            t_s: 0.0,
            speed_mps: 3.0,
            track_deg: Some(10.0),
            climb_mps: None,
        };
        assert_eq!(ok.implausible(), None);
        assert!(GnssFix {
            speed_mps: 300.0,
            ..ok
        }
        .implausible()
        .is_some());
        assert!(GnssFix {
            speed_mps: f64::NAN,
            ..ok
        }
        .implausible()
        .is_some());
        assert!(GnssFix {
            track_deg: Some(400.0),
            ..ok
        }
        .implausible()
        .is_some());
    }
}
