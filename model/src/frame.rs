//! Frames and attitudes: the pure geometry shared by the calibration, the heading and the truth model.
//!
//! Always built (no random numbers here), so the calibration does not need the `truth` feature.

use nalgebra::{Matrix3, Rotation3, Vector3};

/// The rotation that takes a vector from the (magnetic) NED frame to body axes, for ZYX Euler angles in degrees.
pub fn body_from_ned(yaw_deg: f64, pitch_deg: f64, roll_deg: f64) -> Matrix3<f64> {
    let c_nb = Rotation3::from_euler_angles(
        roll_deg.to_radians(),
        pitch_deg.to_radians(),
        yaw_deg.to_radians(),
    );
    c_nb.matrix().transpose()
}

/// ZYX Euler angles `(yaw, pitch, roll)` in degrees of a body-from-NED rotation; yaw in [0, 360).
pub fn euler_deg(body_from_ned: &Matrix3<f64>) -> (f64, f64, f64) {
    let c_nb = body_from_ned.transpose();
    let yaw = c_nb[(1, 0)].atan2(c_nb[(0, 0)]).to_degrees();
    let pitch = (-c_nb[(2, 0)]).clamp(-1.0, 1.0).asin().to_degrees();
    let roll = c_nb[(2, 1)].atan2(c_nb[(2, 2)]).to_degrees();
    (crate::heading::wrap_360(yaw), pitch, roll)
}

/// The Earth's field in magnetic NED for an intensity and a dip (positive down), in the intensity's unit.
pub fn field_ned(intensity: f64, dip_deg: f64) -> Vector3<f64> {
    let (s, c) = dip_deg.to_radians().sin_cos();
    Vector3::new(intensity * c, 0.0, intensity * s)
}
