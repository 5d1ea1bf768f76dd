//! Set/reset pairs of an AMR bridge (paper eq. 6 as restated in the project's notes).
//!
//! A set pulse and a reset pulse flip the permalloy magnetisation, which flips the sign of the bridge's field
//! response but not its offset: `y_set = +K·h + o + v₁`, `y_reset = −K·h + o + v₂`. The half-difference is an
//! offset-free field reading (noise / √2); the half-sum is the bridge offset, which drifts with temperature and
//! is a health signal rather than an error to calibrate.

use nalgebra::Vector3;

/// One magnetometer sample taken as a set/reset pair, raw counts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SetResetPair {
    /// Reading right after a set pulse.
    pub set: Vector3<f64>,
    /// Reading right after a reset pulse.
    pub reset: Vector3<f64>,
}

impl SetResetPair {
    /// The offset-free field reading `(y_set − y_reset) / 2`, counts.
    pub fn field_reading(&self) -> Vector3<f64> {
        (self.set - self.reset) * 0.5
    }

    /// The bridge offset `(y_set + y_reset) / 2`, counts.
    pub fn bridge_offset(&self) -> Vector3<f64> {
        (self.set + self.reset) * 0.5
    }

    /// Builds the pair a bridge with response `field_counts` (`K·h`) and offset `offset_counts` would give,
    /// without noise: the inverse of the two functions above.
    pub fn from_field_and_offset(
        field_counts: &Vector3<f64>,
        offset_counts: &Vector3<f64>,
    ) -> Self {
        Self {
            set: offset_counts + field_counts,
            reset: offset_counts - field_counts,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pair_separates_field_from_offset() {
        let h = Vector3::new(120.0, -40.0, 300.0);
        let o = Vector3::new(-900.0, 15.0, 2.5);
        let p = SetResetPair::from_field_and_offset(&h, &o);
        assert_eq!(p.field_reading(), h);
        assert_eq!(p.bridge_offset(), o);
    }

    #[test]
    fn offset_change_does_not_move_the_field_reading() {
        let h = Vector3::new(120.0, -40.0, 300.0);
        let a = SetResetPair::from_field_and_offset(&h, &Vector3::new(10.0, 20.0, 30.0));
        let b = SetResetPair::from_field_and_offset(&h, &Vector3::new(-500.0, 800.0, 3.0));
        assert_eq!(a.field_reading(), b.field_reading());
    }
}
