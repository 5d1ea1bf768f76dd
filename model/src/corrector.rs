//! The matrix-and-bias form of a calibration ([`Corrector`]), the one every consumer applies.

use nalgebra::{Matrix3, Vector3};

use crate::heading::{attitude, Attitude};

/// The matrix-and-bias form of a calibration: `a = C_a·(y_a − b_a)` in m/s², `m = C_m·(y_m − b_m)` in body axes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Corrector {
    /// `C_a`, m/s² per count.
    pub accel_matrix: Matrix3<f64>,
    /// `b_a`, counts.
    pub accel_bias: Vector3<f64>,
    /// `C_m` (alignment included), field unit per count.
    pub mag_matrix: Matrix3<f64>,
    /// `b_m`, counts.
    pub mag_bias: Vector3<f64>,
}

impl Corrector {
    /// Corrected specific force, m/s², body axes.
    pub fn accel(&self, y: &Vector3<f64>) -> Vector3<f64> {
        self.accel_matrix * (y - self.accel_bias)
    }

    /// Corrected field, body axes.
    pub fn mag(&self, y: &Vector3<f64>) -> Vector3<f64> {
        self.mag_matrix * (y - self.mag_bias)
    }

    /// Heading, roll, pitch, dip and field from raw readings.
    pub fn attitude(&self, accel: &Vector3<f64>, mag: &Vector3<f64>) -> Option<Attitude> {
        attitude(&self.accel(accel), &self.mag(mag))
    }
}
