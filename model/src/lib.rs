//! # compassd-model
//!
//! The maths of compassd, pure and deterministic: the AMR compass error model and scalar calibration of
//! Sun & Fang, "Error modeling and calibration method of AMR compass", J. BUAA 35(1), 2009 (equation numbers
//! in the docs are the paper's), pose detection on a sample stream, alignment of the magnetometer to the
//! accelerometer, quality figures and tilt-compensated heading.
//!
//! Conventions (binding, from the project's notes): body axes x forward, y right, z down; the accelerometer
//! reports specific force (level and still it reads `(0, 0, −g)`); heading is the angle of the body x axis
//! clockwise from magnetic north in [0°, 360°).

// `!(x > y)` is deliberate throughout: a NaN must fail every range check.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod align;
pub mod attitude;
pub mod calibrate;
pub mod corrector;
pub mod frame;
pub mod geo;
pub mod gnss;
pub mod heading;
pub mod heading_offset;
pub mod install;
pub mod install_pipeline;
pub mod mount;
pub mod pipeline;
pub mod plain_sigma;
pub mod pose;
pub mod robust;
pub mod scalar;
pub mod score;
pub mod setreset;
pub mod temperature;
pub mod temperature_error;
pub mod temperature_model;
pub mod temperature_refine;
pub mod triad;

// The unit tests make their data with the truth model, which is its own crate (`compassd-truth`, above this
// one). A dev-dependency on it would link a second compassd-model whose types are not the ones under test, so
// the unit tests compile its source as a module of theirs; `compassd_model` names this crate inside it.
#[cfg(test)]
extern crate self as compassd_model;
#[cfg(test)]
#[allow(dead_code, unreachable_pub, unused_imports)]
#[path = "../../truth/src/lib.rs"]
mod truth;
#[cfg(test)]
use truth::evaluate;

// The entry points, one per layer: the module layer's pipeline, the installation layer's, the correction at
// a temperature, the heading offset, the attitude in motion.
pub use attitude::{AttitudeEstimate, AttitudeEstimator, AttitudeQuality, AttitudeSettings};
pub use corrector::Corrector;
pub use gnss::GnssFix;
pub use heading_offset::{estimate_heading_offset, HeadingOffset};
pub use install_pipeline::{calibrate_installation, InstallationOutcome, InstallationSettings};
pub use mount::Mount;
pub use pipeline::{calibrate_poses, Calibrator, Outcome, PipelineSettings};
pub use temperature_model::{corrector_at_temperature, TemperatureModel};

#[cfg(test)]
pub(crate) mod testing {
    //! Helpers shared by the unit tests.
    #![allow(clippy::unwrap_used)]
    use levenberg_marquardt::LeastSquaresProblem;
    use nalgebra::{DMatrix, Dim, Dyn, Owned, Vector};

    /// Central differences with a relative step; the residuals must exist near the current parameters.
    pub(crate) fn central_difference_jacobian<N, P>(problem: &mut P, rel_step: f64) -> DMatrix<f64>
    where
        N: Dim,
        P: LeastSquaresProblem<f64, Dyn, N, ParameterStorage = Owned<f64, N>>,
        nalgebra::DefaultAllocator: nalgebra::allocator::Allocator<N>,
        Vector<f64, N, Owned<f64, N>>: Clone,
    {
        let x0 = problem.params();
        let m = problem.residuals().unwrap().len();
        let n = x0.len();
        let mut j = DMatrix::zeros(m, n);
        for k in 0..n {
            let h = rel_step * (1.0 + x0[k].abs());
            let mut xp = x0.clone();
            xp[k] += h;
            problem.set_params(&xp);
            let rp = problem.residuals().unwrap();
            let mut xm = x0.clone();
            xm[k] -= h;
            problem.set_params(&xm);
            let rm = problem.residuals().unwrap();
            for i in 0..m {
                j[(i, k)] = (rp[i] - rm[i]) / (2.0 * h);
            }
        }
        problem.set_params(&x0);
        j
    }
}
