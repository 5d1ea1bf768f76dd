//! Alignment to the GNSS course (issue 29 item 3): a module turned a few degrees in its bracket (a yaw of
//! 2-6°, up to 1.5° of pitch and roll) in a car with its own iron, calibrated on the bench, then driven on a
//! road with a GNSS receiver. What a swing with `--gnss` sees (the raw samples and the fixes, on one clock),
//! and the vehicle's level stations every 15° to score its result on.
//!
//! The module's axes are not the vehicle's: the vehicle's iron (`A·m + h` in the vehicle's axes, as
//! `shared/docs/vehicle-notes.md` has it) reaches the sensor as `Rᵀ(A·R·m' + h)` in the module's axes `m' = Rᵀ·m`,
//! with `R` the mount (vehicle from module). The truth heading is the vehicle's: what the service must serve.

use std::ops::Range;

use nalgebra::{Matrix3, Rotation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::drive::{gnss_fixes, Drive, DriveParams, GnssSettings, Trajectory};
use super::evaluate::{install_in_vehicle, to_sample, vehicle_installation};
use super::iron::bench_calibration;
use super::{body_from_ned, field_ned, sense, MotionSettings, TruthModule, TruthSample};
use compassd_model::calibrate::{Calibration, Corrector};
use compassd_model::gnss::GnssFix;
use compassd_model::heading::heading_difference_deg;
use compassd_model::pose::Sample;

/// What is drawn: the bracket's turn, the drive and the receiver.
#[derive(Debug, Clone, PartialEq)]
pub struct TurnedBracket {
    /// Size of the yaw in the bracket, degrees (a random sign).
    pub yaw_deg: Range<f64>,
    /// Largest pitch and roll in the bracket, degrees (each uniform within ±).
    pub tilt_deg: f64,
    /// Largest declination, degrees (uniform within ±; the GNSS course is true).
    pub declination_deg: f64,
    /// The road drive.
    pub drive: DriveParams,
    /// The receiver.
    pub gnss: GnssSettings,
    /// Sample rate, Hz.
    pub rate_hz: f64,
}

impl TurnedBracket {
    /// Issue 29's case: yaw 2-6°, tilt up to 1.5°, declination up to ±10°, a 900 s road drive (the truth
    /// model's defaults: 5-25 m/s, bends, junctions, stops of 10-30 s, slopes ±3°), GNSS at 5 Hz with 0.05 m/s of
    /// noise and a 0.08 s latency, samples at 50 Hz (as `compassd synth --script drive`).
    pub fn issue_29() -> Self {
        Self {
            yaw_deg: 2.0..6.0,
            tilt_deg: 1.5,
            declination_deg: 10.0,
            drive: DriveParams {
                duration_s: 900.0,
                ..DriveParams::default()
            },
            gnss: GnssSettings::default(),
            rate_hz: 50.0,
        }
    }
}

/// One vehicle with a turned module, its bench calibration and its drive.
#[derive(Debug, Clone)]
pub struct AlignmentCase {
    /// The module as installed, in its own axes, the vehicle's iron folded in (as the sensor sees it).
    pub installed: TruthModule,
    /// The mount: vehicle axes from module axes.
    pub vehicle_from_module: Matrix3<f64>,
    /// The mount's yaw, pitch and roll, degrees (`R = Rz(yaw)·Ry(pitch)·Rx(roll)`).
    pub mount_ypr_deg: [f64; 3],
    /// The true heading offset A that corrects the turned module's heading at level, degrees (`−yaw`).
    pub true_offset_deg: f64,
    /// The module's bench calibration (40 hand-held poses through the module pipeline).
    pub bench: Calibration,
    /// Its RMS field residual, % (the module layer's own field error).
    pub bench_rms_pct: f64,
    /// The vehicle's iron in the module's axes: soft iron `Rᵀ·A·R`.
    pub soft_iron_module: Matrix3<f64>,
    /// Hard iron `Rᵀ·h`, µT.
    pub hard_iron_module_ut: Vector3<f64>,
    /// The drive's samples (what `compassd record` writes).
    pub samples: Vec<Sample>,
    /// The module's true magnetic heading at each sample (its own x axis), degrees.
    pub module_heading_deg: Vec<f64>,
    /// The receiver's fixes on the samples' clock.
    pub fixes: Vec<GnssFix>,
}

/// The case of `seed` for `draw`; `None` when the bench calibration fails.
pub fn alignment_case(seed: u64, draw: &TurnedBracket) -> Option<AlignmentCase> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xa119_0c0a);
    let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
    let yaw = sign * rng.random_range(draw.yaw_deg.clone());
    let t = draw.tilt_deg;
    let pitch = if t > 0.0 {
        rng.random_range(-t..=t)
    } else {
        0.0
    };
    let roll = if t > 0.0 {
        rng.random_range(-t..=t)
    } else {
        0.0
    };
    let d = draw.declination_deg;
    let declination = if d > 0.0 {
        rng.random_range(-d..=d)
    } else {
        0.0
    };
    let r = *Rotation3::from_euler_angles(roll.to_radians(), pitch.to_radians(), yaw.to_radians())
        .matrix();
    let mut module = TruthModule::random(seed);
    module.environment.declination_deg = declination;
    let (bench, bench_rms_pct) = bench_calibration(&module, seed)?;
    // The vehicle's iron in the vehicle's axes, then as the turned module sees it.
    let (_, a, h) = vehicle_installation(seed, &module);
    let soft_iron_module = r.transpose() * a * r;
    let hard_iron_module_ut = r.transpose() * h;
    let installed = install_in_vehicle(&module, soft_iron_module, hard_iron_module_ut);
    let initial_heading = rng.random_range(0.0..360.0);
    let trajectory = Trajectory::Drive(Drive::new(draw.drive, seed, initial_heading));
    let fixes = gnss_fixes(&trajectory, &draw.gnss, declination, seed);
    let (samples, module_heading_deg) =
        drive_samples(&installed, &r, &trajectory, draw.rate_hz, seed);
    Some(AlignmentCase {
        installed,
        vehicle_from_module: r,
        mount_ypr_deg: [yaw, pitch, roll],
        true_offset_deg: -yaw,
        bench,
        bench_rms_pct,
        soft_iron_module,
        hard_iron_module_ut,
        samples,
        module_heading_deg,
        fixes,
    })
}

/// The module's samples along the trajectory and its true heading at each, the module turned by `vehicle_from_module` (the specific force
/// and the field rotated into its axes; the road's vibration per module axis).
fn drive_samples(
    module: &TruthModule,
    vehicle_from_module: &Matrix3<f64>,
    trajectory: &Trajectory,
    rate_hz: f64,
    seed: u64,
) -> (Vec<Sample>, Vec<f64>) {
    let settings = MotionSettings {
        rate_hz,
        ..MotionSettings::default()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5a3e);
    let mut vibration_rng = ChaCha8Rng::seed_from_u64(seed ^ 0x0b1b_ba7e);
    let env = module.environment;
    let gravity = Vector3::new(0.0, 0.0, env.gravity_mps2);
    let field = field_ned(env.field_ut, env.dip_deg);
    let end = trajectory.duration_s();
    (0..)
        .map(|k| f64::from(k) / rate_hz)
        .take_while(|t| *t <= end)
        .map(|t| {
            let state = trajectory.state_at(t);
            let body = vehicle_from_module.transpose() * state.body_from_ned;
            let vibration = Normal::new(0.0, state.vibration_mps2.max(0.0))
                .map(|n| Vector3::from_fn(|_, _| n.sample(&mut vibration_rng)))
                .unwrap_or_else(|_| Vector3::zeros());
            let specific_force = body * (state.module_accel_ned_mps2 - gravity) + vibration;
            let raw = sense(
                module,
                &settings,
                &mut rng,
                t,
                &specific_force,
                &(body * field),
                &Vector3::zeros(),
            );
            let (heading_deg, _, _) = super::euler_deg(&body);
            let sample = to_sample(&TruthSample {
                raw,
                body_from_ned: body,
                heading_deg,
                roll_deg: 0.0,
                pitch_deg: 0.0,
                still: !state.moving,
                disturbed: false,
                moving: state.moving,
                velocity_ned_mps: state.velocity_ned_mps,
            });
            (sample, heading_deg)
        })
        .unzip()
}

impl AlignmentCase {
    /// The error of `heading_of` (raw accelerometer and magnetometer readings to a magnetic heading, degrees)
    /// with the vehicle level at `headings_deg` (vehicle headings), noise-free: heading read − vehicle heading.
    pub fn level_errors_deg(
        &self,
        headings_deg: &[f64],
        heading_of: impl Fn(&Vector3<f64>, &Vector3<f64>) -> Option<f64>,
    ) -> Vec<f64> {
        let env = self.installed.environment;
        let field = field_ned(env.field_ut, env.dip_deg);
        headings_deg
            .iter()
            .filter_map(|&yaw| {
                let c = self.vehicle_from_module.transpose() * body_from_ned(yaw, 0.0, 0.0);
                let ya = self
                    .installed
                    .accel
                    .reading(&(c * Vector3::new(0.0, 0.0, -env.gravity_mps2)));
                let ym = self.installed.mag_reading(&(c * field), &Vector3::zeros());
                heading_of(&ya, &ym).map(|h| heading_difference_deg(h, yaw))
            })
            .collect()
    }

    /// The oracle on the same stations: the bench calibration `bench` with the true installation (the vehicle's
    /// iron and the exact mount).
    pub fn oracle_errors_deg(&self, bench: &Corrector, headings_deg: &[f64]) -> Vec<f64> {
        let Some(a_inv) = self.soft_iron_module.try_inverse() else {
            return Vec::new();
        };
        let r = self.vehicle_from_module;
        self.level_errors_deg(headings_deg, |acc, m| {
            let field = r * a_inv * (bench.mag(m) - self.hard_iron_module_ut);
            compassd_model::heading::attitude(&(r * bench.accel(acc)), &field)
                .map(|x| x.heading_deg)
        })
    }

    /// The declination at the drive, degrees east.
    pub fn declination_deg(&self) -> f64 {
        self.installed.environment.declination_deg
    }
}
