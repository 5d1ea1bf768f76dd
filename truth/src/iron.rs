//! Big iron (issue 29): trucks, tractors, steel boats — a vehicle whose hard iron is tens of µT, up to more than
//! the horizontal field, and whose soft iron is up to ±10 % — and the swing of such a vehicle run as
//! `compassd swing` runs it, scored against the true installation on the same bench calibration.

use nalgebra::{Matrix3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::evaluate::{
    install_in_vehicle, level_heading_errors_deg, rms, to_sample, vehicle_drive,
};
use super::{MotionScript, MotionSettings, SampleStream, TruthModule};
use compassd_model::calibrate::{Calibration, CalibrationSettings, FieldReference};
use compassd_model::install::{drive_poses, LocalFieldRef};
use compassd_model::install_pipeline::{calibrate_installation, InstallationSettings};
use compassd_model::pipeline::{Calibrator, PipelineSettings};
use compassd_model::pose::{DetectorSettings, PoseDetector};

/// What is drawn and driven.
#[derive(Debug, Clone, PartialEq)]
pub struct BigIron {
    /// Hard iron magnitude, µT (a random direction).
    pub hard_iron_ut: std::ops::Range<f64>,
    /// Largest entry of the symmetric soft iron's departure from the identity.
    pub soft_iron: f64,
    /// Stops of the swing (round the circle, stratified).
    pub stops: usize,
    /// Largest road slope at a stop, degrees (pitch and roll each).
    pub slope_deg: f64,
}

impl BigIron {
    /// The truck: 20-60 µT, ±10 %, 20 stops on slopes up to ±3°.
    pub fn truck() -> Self {
        Self {
            hard_iron_ut: 20.0..60.0,
            soft_iron: 0.10,
            stops: 20,
            slope_deg: 3.0,
        }
    }
}

/// One swing of a big-iron vehicle.
#[derive(Debug, Clone, PartialEq)]
pub struct BigIronSwing {
    /// The vehicle's hard iron, µT.
    pub hard_iron_ut: Vector3<f64>,
    /// The vehicle's soft iron.
    pub soft_iron: Matrix3<f64>,
    /// Whether the installation pipeline accepted it (every gate passed).
    pub accepted: bool,
    /// Why not: the gates failed, or the fit's error.
    pub refused: String,
    /// The largest 1σ of the predicted residual deviation, degrees.
    pub predicted_deg: f64,
    /// Level heading RMS every 15°, degrees, with the estimate.
    pub rms_deg: f64,
    /// The same with the true installation on the same bench calibration (the oracle), degrees.
    pub oracle_rms_deg: f64,
    /// The largest error every 15°, degrees, with the estimate.
    pub max_deg: f64,
}

/// The vehicle iron of `seed` for `draw`: `(A, h)`, `A` symmetric.
pub fn big_iron(seed: u64, draw: &BigIron) -> (Matrix3<f64>, Vector3<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x1a0e);
    let dir = Vector3::<f64>::from_fn(|_, _| rng.random_range(-1.0..1.0))
        .try_normalize(1e-9)
        .unwrap_or_else(Vector3::x);
    let h = dir * rng.random_range(draw.hard_iron_ut.clone());
    let s = draw.soft_iron;
    let sym = Matrix3::<f64>::from_fn(|_, _| rng.random_range(-s..=s));
    (Matrix3::identity() + (sym + sym.transpose()) * 0.5, h)
}

/// The module pipeline's settings for `module`'s bench calibration (its environment's gravity and field).
fn bench_pipeline(module: &TruthModule) -> PipelineSettings {
    let env = module.environment;
    PipelineSettings::new(CalibrationSettings {
        gravity_mps2: env.gravity_mps2,
        field: FieldReference::Absolute {
            field_ut: env.field_ut,
        },
        ..CalibrationSettings::default()
    })
}

/// `module` calibrated on the bench: 40 hand-held poses (drawn from `seed`) through the module pipeline, stopped
/// when it has what it needs; the calibration and its RMS field residual, %. `None` when it fails.
pub fn bench_calibration(module: &TruthModule, seed: u64) -> Option<(Calibration, f64)> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed + 900);
    let stations = MotionScript::HandHeld { poses: 40 }.stations(&mut rng);
    let mut cal = Calibrator::new(bench_pipeline(module));
    for s in SampleStream::from_stations_seeded(
        module.clone(),
        stations,
        MotionSettings::default(),
        seed,
    ) {
        if cal.push(to_sample(&s)).is_some_and(|p| p.missing.is_none()) {
            break;
        }
    }
    let c = cal.finish().ok()?.calibration;
    let rms_pct = c.mag.quality.rms_residual_pct;
    Some((c, rms_pct))
}

/// The module of `seed` calibrated on the bench (40 hand-held poses through the module pipeline), bolted into
/// the vehicle of [`big_iron`], swung as `compassd swing` does (the stops, readings while driving where they do
/// not go round, `calibrate_installation` with the bench calibration's field error), and scored at level every
/// 15°. `None` when the bench calibration itself fails.
pub fn big_iron_swing(seed: u64, draw: &BigIron) -> Option<BigIronSwing> {
    let headings: Vec<f64> = (0..24).map(|k| f64::from(k) * 15.0).collect();
    let module = TruthModule::random(seed);
    let (a, h) = big_iron(seed, draw);
    let installed = install_in_vehicle(&module, a, h);
    let env = installed.environment;
    let pipeline = bench_pipeline(&module);
    let (bench, bench_rms_pct) = {
        let (c, rms_pct) = bench_calibration(&module, seed)?;
        (c.corrector()?, rms_pct)
    };
    let (stations, motion) = vehicle_drive(seed, draw.stops, draw.slope_deg);
    let mut detector = PoseDetector::new(DetectorSettings {
        min_separation_deg: 2.0,
        ..DetectorSettings::default()
    });
    let mut samples = Vec::new();
    for s in SampleStream::from_stations_seeded(installed.clone(), stations, motion, seed) {
        let sample = to_sample(&s);
        samples.push((sample.t_s, sample.mag));
        detector.push(sample);
    }
    detector.finish();
    let reference = LocalFieldRef {
        field_ut: env.field_ut,
        dip_deg: env.dip_deg,
    };
    let a_inv = a.try_inverse()?;
    let oracle = level_heading_errors_deg(&installed, &headings, |acc, m| {
        let field = a_inv * (bench.mag(m) - h);
        compassd_model::heading::attitude(&bench.accel(acc), &field).map(|x| x.heading_deg)
    });
    let (poses, _) = drive_poses(&bench, detector.poses(), &samples, reference);
    let settings = InstallationSettings::from_pipeline(&pipeline)
        .with_module_field_sigma_ut(bench_rms_pct / 100.0 * env.field_ut);
    let mut out = BigIronSwing {
        hard_iron_ut: h,
        soft_iron: a,
        accepted: false,
        refused: String::new(),
        predicted_deg: f64::NAN,
        rms_deg: f64::NAN,
        oracle_rms_deg: rms(&oracle),
        max_deg: f64::NAN,
    };
    let o = match calibrate_installation(&settings, &poses, reference) {
        Ok(o) => o,
        Err(e) => {
            out.refused = e.to_string();
            return Some(out);
        }
    };
    let inst = &o.installation;
    let ours = level_heading_errors_deg(&installed, &headings, |acc, m| {
        let field = inst.correct(&bench.mag(m))?;
        compassd_model::heading::attitude(&bench.accel(acc), &field).map(|x| x.heading_deg)
    });
    out.accepted = o.passes();
    out.refused = o
        .failed_gates
        .iter()
        .map(ToString::to_string)
        .collect::<Vec<_>>()
        .join("; ");
    out.predicted_deg = o.predicted_deg;
    out.rms_deg = rms(&ours);
    out.max_deg = ours.iter().fold(0.0, |m: f64, e| m.max(e.abs()));
    Some(out)
}
