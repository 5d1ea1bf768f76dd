//! Tilt-compensated heading from corrected vectors, in the project's body frame (x forward, y right, z down).
//!
//! The accelerometer reports specific force, so level and still it reads `(0, 0, −g)`; the down vector is
//! `d = −a/|a|`. With `m` the field in body axes: `east = d × m`, `north = east × d`, and the heading (angle of
//! the body x axis clockwise from magnetic north) is `atan2(east_x, north_x)`.

use nalgebra::Vector3;

/// Attitude and heading computed from one corrected accelerometer / magnetometer pair.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Attitude {
    /// Magnetic heading, degrees in [0, 360).
    pub heading_deg: f64,
    /// Roll (right side down positive), degrees.
    pub roll_deg: f64,
    /// Pitch (nose up positive), degrees.
    pub pitch_deg: f64,
    /// Dip: angle of the field below the horizontal, degrees.
    pub dip_deg: f64,
    /// Field magnitude in the units of `m` (µT for an absolute calibration).
    pub field: f64,
}

impl Attitude {
    /// True heading for a declination (east positive), degrees in [0, 360).
    pub fn true_heading_deg(&self, declination_deg: f64) -> f64 {
        wrap_360(self.heading_deg + declination_deg)
    }
}

/// Attitude from specific force `accel` (any unit) and field `mag` (any unit), both in body axes.
///
/// `None` when either vector is zero or not finite, or the field is parallel to gravity (at a magnetic pole
/// heading is undefined).
pub fn attitude(accel: &Vector3<f64>, mag: &Vector3<f64>) -> Option<Attitude> {
    let a_norm = accel.norm();
    let m_norm = mag.norm();
    if !(a_norm.is_finite() && m_norm.is_finite()) || a_norm == 0.0 || m_norm == 0.0 {
        return None;
    }
    let down = -accel / a_norm;
    let east = down.cross(mag);
    if east.norm() <= 1e-9 * m_norm {
        return None;
    }
    let north = east.cross(&down);
    let heading_deg = wrap_360(east.x.atan2(north.x).to_degrees());
    let roll_deg = down.y.atan2(down.z).to_degrees();
    let pitch_deg = (-down.x).atan2(down.y.hypot(down.z)).to_degrees();
    let dip_deg = (down.dot(mag) / m_norm)
        .clamp(-1.0, 1.0)
        .asin()
        .to_degrees();
    Some(Attitude {
        heading_deg,
        roll_deg,
        pitch_deg,
        dip_deg,
        field: m_norm,
    })
}

/// Wraps an angle to [0, 360) degrees.
pub fn wrap_360(deg: f64) -> f64 {
    let w = deg.rem_euclid(360.0);
    if w >= 360.0 {
        0.0
    } else {
        w
    }
}

/// Signed smallest difference `a − b` of two headings, degrees in (−180, 180].
pub fn heading_difference_deg(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(360.0);
    if d > 180.0 {
        d - 360.0
    } else {
        d
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::truth::{body_from_ned, field_ned};

    #[test]
    fn level_north_is_zero_and_east_is_ninety() {
        let a = Vector3::new(0.0, 0.0, -9.8);
        let m_north = Vector3::new(20.0, 0.0, 40.0);
        let at = attitude(&a, &m_north);
        assert!(at.is_some_and(|at| at.heading_deg.abs() < 1e-9 && at.roll_deg.abs() < 1e-9));
        // Body facing east: the field comes from the body's left (−y).
        let m_east = Vector3::new(0.0, -20.0, 40.0);
        let at = attitude(&a, &m_east);
        assert!(at.is_some_and(|at| (at.heading_deg - 90.0).abs() < 1e-9));
    }

    #[test]
    fn recovers_heading_roll_pitch_and_dip_of_any_attitude() {
        let f = field_ned(48.0, 62.0);
        for &(yaw, pitch, roll) in &[
            (10.0, 0.0, 0.0),
            (200.0, 25.0, -30.0),
            (359.0, -40.0, 60.0),
            (135.0, 80.0, 10.0),
        ] {
            let c = body_from_ned(yaw, pitch, roll);
            let a = c * Vector3::new(0.0, 0.0, -9.80665);
            let m = c * f;
            let at = attitude(&a, &m);
            assert!(
                at.is_some_and(
                    |at| heading_difference_deg(at.heading_deg, yaw).abs() < 1e-9
                        && (at.pitch_deg - pitch).abs() < 1e-9
                        && (at.roll_deg - roll).abs() < 1e-9
                        && (at.dip_deg - 62.0).abs() < 1e-9
                        && (at.field - 48.0).abs() < 1e-9
                ),
                "{yaw} {pitch} {roll}: {at:?}"
            );
        }
    }

    #[test]
    fn degenerate_inputs_give_none() {
        let a = Vector3::new(0.0, 0.0, -9.8);
        assert!(attitude(&a, &Vector3::zeros()).is_none());
        assert!(attitude(&Vector3::zeros(), &a).is_none());
        assert!(attitude(&a, &Vector3::new(f64::NAN, 0.0, 0.0)).is_none());
        assert!(attitude(&a, &Vector3::new(0.0, 0.0, 30.0)).is_none());
    }

    #[test]
    fn wrapping() {
        assert_eq!(wrap_360(-0.0), 0.0);
        assert_eq!(wrap_360(-1e-18), 0.0);
        assert!((wrap_360(-10.0) - 350.0).abs() < 1e-12);
        assert!((heading_difference_deg(1.0, 359.0) - 2.0).abs() < 1e-12);
        assert!((heading_difference_deg(359.0, 1.0) + 2.0).abs() < 1e-12);
    }
}
