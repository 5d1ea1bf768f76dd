//! Scoring a calibration against the truth model: the trials of the property tests, the uncertainty batch of
//! the accuracy program and the benchmarks share these, so that every figure is measured the same way.
//!
//! - [`disturbed_trial`]: a random module held by hand in `n` poses, of which `k` have a magnet nearby — of a
//!   log-uniform size and a random direction, or one that turns the field without changing its magnitude —
//!   with the true change of `|m|` and of the dip each disturbance causes.
//! - [`grid_heading_error_deg`]: the calibration's own heading error, noise-free, RMS over the attitudes the
//!   predicted heading error is computed at (12 headings × level and ±30° of roll and pitch).
//! - [`turntable_station_errors_deg`]: the paper's turntable (8 headings × roll 0/10/20/30°, 3 s per station)
//!   on noisy samples, each station averaged: what the "held-out heading error" means.

use nalgebra::{Matrix3, Rotation3, Unit, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{
    body_from_ned, field_ned, MotionScript, MotionSettings, SampleStream, Station, TruthModule,
    TruthSample,
};
use compassd_model::calibrate::Corrector;
use compassd_model::heading::heading_difference_deg;
use compassd_model::pose::{DetectorSettings, Pose, PoseDetector, Sample};
pub use compassd_model::score::rms;

/// The detector's view of a truth sample.
pub fn to_sample(s: &TruthSample) -> Sample {
    Sample {
        t_s: s.raw.t_s,
        accel: s.raw.accel,
        mag: s.raw.mag.field_reading(),
        bridge_offset: Some(s.raw.mag.bridge_offset()),
        temperature_c: Some(s.raw.temperature_c),
    }
}

/// The true corrector of a module (what a perfect calibration would give).
pub fn oracle_corrector(module: &TruthModule) -> Option<Corrector> {
    let (mag, rot) = module.effective_mag()?;
    let accel = module.effective_accel();
    Some(Corrector {
        accel_matrix: accel.correction()?,
        accel_bias: accel.bias,
        mag_matrix: rot.transpose() * mag.correction()?,
        mag_bias: mag.bias,
    })
}

/// The true corrector of a module at a temperature (what a perfect temperature-compensated calibration gives).
pub fn oracle_corrector_at(module: &TruthModule, temperature_c: f64) -> Option<Corrector> {
    oracle_corrector(&module.at_temperature(temperature_c))
}

/// One disturbed pose and what its disturbance does to the two quantities calibration can see.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InjectedDisturbance {
    /// Index of the pose (among the detector's poses).
    pub pose: usize,
    /// The added field, µT in body axes.
    pub disturbance_ut: Vector3<f64>,
    /// `|m + d| − |m|`, µT (before soft iron, as the calibration's reference `Q₂` is).
    pub field_change_ut: f64,
    /// Dip with the disturbance minus the dip without, degrees.
    pub dip_change_deg: f64,
    /// Whether the disturbance was made to turn the field only (`|m|` unchanged).
    pub direction_only: bool,
}

/// A calibration trial with its truth.
#[derive(Debug, Clone)]
pub struct Trial {
    /// The simulated module.
    pub module: TruthModule,
    /// The poses the detector found.
    pub poses: Vec<Pose>,
    /// The disturbed ones among them.
    pub disturbed: Vec<InjectedDisturbance>,
}

/// Settings of [`disturbed_trial`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrialSettings {
    /// Hand-held poses.
    pub poses: usize,
    /// Poses with a disturbance.
    pub disturbed: usize,
    /// Smallest and largest disturbance, µT (log-uniform between).
    pub range_ut: (f64, f64),
    /// Share of disturbances that turn the field without changing `|m|`.
    pub direction_only_share: f64,
    /// Local field, µT.
    pub field_ut: f64,
}

impl Default for TrialSettings {
    fn default() -> Self {
        Self {
            poses: 24,
            disturbed: 0,
            range_ut: (0.3, 60.0),
            direction_only_share: 0.3,
            field_ut: 50.0,
        }
    }
}

/// The robust calibration's property trial (issue 9): `n` poses drawn from `poses`, `k ≤ 0.3·n` of them
/// disturbed, except one run in four (`seed % 4 == 0`) which is clean.
pub fn property_trial(seed: u64, poses: std::ops::RangeInclusive<usize>) -> Trial {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = rng.random_range(poses);
    let k = if seed % 4 == 0 {
        0
    } else {
        rng.random_range(1..=(3 * n / 10))
    };
    disturbed_trial(
        seed,
        &TrialSettings {
            poses: n,
            disturbed: k,
            ..TrialSettings::default()
        },
    )
}

/// A random module (from `seed`) held by hand, with `settings.disturbed` poses disturbed at random.
pub fn disturbed_trial(seed: u64, settings: &TrialSettings) -> Trial {
    let mut module = TruthModule::random(seed);
    module.environment.field_ut = settings.field_ut;
    let env = module.environment;
    let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ 0xd15);
    let mut stations = MotionScript::HandHeld {
        poses: settings.poses,
    }
    .stations(&mut rng);
    let mut chosen: Vec<usize> = Vec::new();
    while chosen.len() < settings.disturbed.min(stations.len()) {
        let i = rng.random_range(0..stations.len());
        if !chosen.contains(&i) {
            chosen.push(i);
        }
    }
    let mut injected = Vec::new();
    for &i in &chosen {
        let s = &mut stations[i];
        let [y, p, r] = s.yaw_pitch_roll_deg;
        let c = body_from_ned(y, p, r);
        let field = c * field_ned(env.field_ut, env.dip_deg);
        let (lo, hi) = settings.range_ut;
        let size = (lo.ln() + rng.random::<f64>() * (hi / lo).ln()).exp();
        let direction_only = rng.random_bool(settings.direction_only_share);
        let d = if direction_only {
            // Turn the field by the angle whose chord is `size`, about a random axis across it.
            let angle = 2.0 * (size / (2.0 * env.field_ut)).min(1.0).asin();
            let axis = field
                .cross(&Vector3::from_fn(|_, _| rng.random_range(-1.0..1.0)))
                .try_normalize(1e-9)
                .unwrap_or_else(Vector3::x);
            Rotation3::from_axis_angle(&Unit::new_unchecked(axis), angle) * field - field
        } else {
            Vector3::from_fn(|_, _| rng.random_range(-1.0..1.0))
                .try_normalize(1e-9)
                .unwrap_or_else(Vector3::x)
                * size
        };
        s.disturbance_ut = d.into();
        let down = c * Vector3::z();
        let dip = |m: &Vector3<f64>| {
            (down.dot(m) / m.norm())
                .clamp(-1.0, 1.0)
                .asin()
                .to_degrees()
        };
        injected.push((
            i,
            d,
            (field + d).norm() - field.norm(),
            dip(&(field + d)) - dip(&field),
            direction_only,
        ));
    }
    let still: Vec<(f64, f64)> = station_windows(&stations, &MotionSettings::default());
    let stream = SampleStream::from_stations_seeded(
        module.clone(),
        stations,
        MotionSettings::default(),
        seed ^ 0x5a5a,
    );
    let mut detector = PoseDetector::new(DetectorSettings::default());
    for s in stream {
        detector.push(to_sample(&s));
    }
    detector.finish();
    let poses = detector.poses().to_vec();
    let disturbed = injected
        .into_iter()
        .filter_map(|(station, d, dm, ddip, direction_only)| {
            let (t0, t1) = still[station];
            let pose = poses
                .iter()
                .position(|p| p.t_start_s >= t0 - 0.01 && p.t_start_s <= t1)?;
            Some(InjectedDisturbance {
                pose,
                disturbance_ut: d,
                field_change_ut: dm,
                dip_change_deg: ddip,
                direction_only,
            })
        })
        .collect();
    Trial {
        module,
        poses,
        disturbed,
    }
}

/// The still interval `[start, end)` of each station, seconds.
fn station_windows(stations: &[Station], settings: &MotionSettings) -> Vec<(f64, f64)> {
    let mut t = 0.0;
    stations
        .iter()
        .map(|s| {
            let w = (t, t + s.still_s);
            t += s.still_s + settings.move_s;
            w
        })
        .collect()
}

/// The calibration's own heading error, degrees RMS, on noise-free readings of `module` at 12 headings × level
/// and ±30° of roll and pitch (the attitudes of the predicted heading error). `None` if a heading is undefined.
pub fn grid_heading_error_deg(module: &TruthModule, corrector: &Corrector) -> Option<f64> {
    let env = module.environment;
    let field = field_ned(env.field_ut, env.dip_deg);
    let mut sum = 0.0;
    let mut n = 0usize;
    for (pitch, roll) in [
        (0.0, 0.0),
        (0.0, 30.0),
        (0.0, -30.0),
        (30.0, 0.0),
        (-30.0, 0.0),
    ] {
        for k in 0..12 {
            let yaw = f64::from(k) * 30.0;
            let c = body_from_ned(yaw, pitch, roll);
            let ya = module
                .accel
                .reading(&(c * Vector3::new(0.0, 0.0, -env.gravity_mps2)));
            let ym = module.mag_reading(&(c * field), &Vector3::zeros());
            let h = corrector.attitude(&ya, &ym)?.heading_deg;
            sum += heading_difference_deg(h, yaw).powi(2);
            n += 1;
        }
    }
    Some((sum / n as f64).sqrt())
}

/// Heading errors, degrees, of each corrector on the paper's turntable (8 headings × roll 0°, 10°, 20°, 30°,
/// 3 s per station at 100 Hz), each station's samples averaged first; one vector per corrector, in order.
pub fn turntable_station_errors_deg(
    module: &TruthModule,
    correctors: &[&Corrector],
    seed: u64,
) -> Vec<Vec<f64>> {
    turntable_station_errors_at_deg(
        module,
        correctors,
        seed,
        MotionSettings::default().temperature_c,
    )
}

/// [`turntable_station_errors_deg`] with the module held at `temperature_c` throughout.
pub fn turntable_station_errors_at_deg(
    module: &TruthModule,
    correctors: &[&Corrector],
    seed: u64,
    temperature_c: f64,
) -> Vec<Vec<f64>> {
    let stations: Vec<Station> = [0.0, 10.0, 20.0, 30.0]
        .iter()
        .flat_map(|&r| (0..8).map(move |k| Station::new(f64::from(k) * 45.0, 0.0, r, 3.0)))
        .collect();
    let settings = MotionSettings {
        temperature_c,
        ..MotionSettings::default()
    };
    let windows = station_windows(&stations, &settings);
    let mut sums = vec![(Vector3::zeros(), Vector3::zeros(), 0usize, 0.0); stations.len()];
    for s in SampleStream::from_stations_seeded(module.clone(), stations, settings, seed) {
        if !s.still {
            continue;
        }
        let Some(k) = windows
            .iter()
            .position(|(a, b)| s.raw.t_s >= *a && s.raw.t_s < *b)
        else {
            continue;
        };
        let e = &mut sums[k];
        e.0 += s.raw.accel;
        e.1 += s.raw.mag.field_reading();
        e.2 += 1;
        e.3 = s.heading_deg;
    }
    correctors
        .iter()
        .map(|c| {
            sums.iter()
                .filter(|e| e.2 > 0)
                .filter_map(|(a, m, n, truth)| {
                    let h = c.attitude(&(a / *n as f64), &(m / *n as f64))?.heading_deg;
                    Some(heading_difference_deg(h, *truth))
                })
                .collect()
        })
        .collect()
}

/// The station RMS heading error, degrees, of each corrector on the paper's turntable with the module held at
/// `temperature_c` ([`turntable_station_errors_at_deg`]), in order.
pub fn turntable_rms_at_deg(
    module: &TruthModule,
    correctors: &[&Corrector],
    seed: u64,
    temperature_c: f64,
) -> Vec<f64> {
    turntable_station_errors_at_deg(module, correctors, seed, temperature_c)
        .iter()
        .map(|e| rms(e))
        .collect()
}

/// A simulated vehicle: a module calibrated on the bench, then bolted into a vehicle whose iron adds soft iron
/// `A` and hard iron `h` (body axes), driven to stops at random headings on roads sloping up to `slope_deg`,
/// braking and cornering in between.
#[derive(Debug, Clone)]
pub struct VehicleTrial {
    /// The module as installed: its own errors with the vehicle's iron folded in.
    pub installed: TruthModule,
    /// The module alone (what the bench calibration saw).
    pub bench: TruthModule,
    /// The vehicle's soft iron `A`.
    pub soft_iron: Matrix3<f64>,
    /// The vehicle's hard iron `h`, µT.
    pub hard_iron_ut: Vector3<f64>,
    /// The stops the detector found.
    pub poses: Vec<Pose>,
}

/// A random vehicle installation drawn from `seed` (hard iron 2-20 µT in a random direction, symmetric soft
/// iron up to ±3 %), folded into `bench`: `(installed module, A, h)`. With the module's own iron `S`, `h₀`:
/// `h_sensor = S·(A·m + h) + h₀`, so the installed module has soft iron `S·A` and hard iron `S·h + h₀`.
pub fn vehicle_installation(
    seed: u64,
    bench: &TruthModule,
) -> (TruthModule, Matrix3<f64>, Vector3<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7e41c1e);
    let dir = Vector3::<f64>::from_fn(|_, _| rng.random_range(-1.0..1.0))
        .try_normalize(1e-9)
        .unwrap_or_else(Vector3::x);
    let hard_iron_ut = dir * rng.random_range(2.0..20.0);
    let sym = Matrix3::from_fn(|_, _| rng.random_range(-0.03..0.03));
    let soft_iron = Matrix3::identity() + (sym + sym.transpose()) * 0.5;
    (
        install_in_vehicle(bench, soft_iron, hard_iron_ut),
        soft_iron,
        hard_iron_ut,
    )
}

/// `bench` bolted into a vehicle whose iron is `A` (`soft_iron`) and `h` (`hard_iron_ut`): with the module's own
/// iron `S`, `h₀`, `h_sensor = S·(A·m + h) + h₀`, so the installed module has soft iron `S·A` and hard iron
/// `S·h + h₀`.
pub fn install_in_vehicle(
    bench: &TruthModule,
    soft_iron: Matrix3<f64>,
    hard_iron_ut: Vector3<f64>,
) -> TruthModule {
    let mut installed = bench.clone();
    installed.soft_iron = bench.soft_iron * soft_iron;
    installed.hard_iron_ut = bench.soft_iron * hard_iron_ut + bench.hard_iron_ut;
    installed
}

/// A drive of `stops` stops at random headings (stratified, so a few dozen go round) on roads sloping up to
/// `slope_deg`, 2-4 s each, with braking and cornering (3 s moves, 2.5 m/s² peaks) in between.
pub fn vehicle_drive(seed: u64, stops: usize, slope_deg: f64) -> (Vec<Station>, MotionSettings) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xd21e_5eed);
    let mut order: Vec<usize> = (0..stops).collect();
    for i in (1..stops).rev() {
        order.swap(i, rng.random_range(0..=i));
    }
    let stations = order
        .into_iter()
        .map(|k| {
            Station::new(
                (k as f64 + rng.random::<f64>()) * 360.0 / stops.max(1) as f64,
                rng.random_range(-slope_deg..=slope_deg),
                rng.random_range(-slope_deg..=slope_deg),
                rng.random_range(2.0..4.0),
            )
        })
        .collect();
    let settings = MotionSettings {
        move_s: 3.0,
        move_accel_mps2: 2.5,
        ..MotionSettings::default()
    };
    (stations, settings)
}

/// A random vehicle installation and a drive of `stops` stops (see [`vehicle_installation`] and
/// [`vehicle_drive`]), through the pose detector.
pub fn vehicle_trial(seed: u64, stops: usize, slope_deg: f64) -> VehicleTrial {
    let bench = TruthModule::random(seed);
    let (installed, soft_iron, hard_iron_ut) = vehicle_installation(seed, &bench);
    let (stations, settings) = vehicle_drive(seed, stops, slope_deg);
    let mut detector = PoseDetector::new(DetectorSettings {
        min_separation_deg: 2.0,
        ..DetectorSettings::default()
    });
    for s in
        SampleStream::from_stations_seeded(installed.clone(), stations, settings, seed ^ 0xd21e)
    {
        detector.push(to_sample(&s));
    }
    detector.finish();
    VehicleTrial {
        poses: detector.poses().to_vec(),
        installed,
        bench,
        soft_iron,
        hard_iron_ut,
    }
}

/// Level heading error, degrees, at `headings` of the installed module read through `correct` (a function of
/// the raw accelerometer and magnetometer readings giving the heading), noise-free.
pub fn level_heading_errors_deg(
    module: &TruthModule,
    headings_deg: &[f64],
    heading_of: impl Fn(&Vector3<f64>, &Vector3<f64>) -> Option<f64>,
) -> Vec<f64> {
    let env = module.environment;
    let field = field_ned(env.field_ut, env.dip_deg);
    headings_deg
        .iter()
        .filter_map(|&yaw| {
            let c = body_from_ned(yaw, 0.0, 0.0);
            let ya = module
                .accel
                .reading(&(c * Vector3::new(0.0, 0.0, -env.gravity_mps2)));
            let ym = module.mag_reading(&(c * field), &Vector3::zeros());
            heading_of(&ya, &ym).map(|h| heading_difference_deg(h, yaw))
        })
        .collect()
}

/// Identity corrector at the nominal scales (an uncalibrated module), for comparisons.
pub fn nominal_corrector() -> Corrector {
    Corrector {
        accel_matrix: Matrix3::identity() / super::NOMINAL_ACCEL_COUNTS_PER_MPS2,
        accel_bias: Vector3::zeros(),
        mag_matrix: Matrix3::identity() / super::NOMINAL_MAG_COUNTS_PER_UT,
        mag_bias: Vector3::zeros(),
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn the_oracle_has_no_heading_error_and_disturbances_are_what_was_asked() {
        let trial = disturbed_trial(
            3,
            &TrialSettings {
                disturbed: 6,
                direction_only_share: 0.5,
                ..TrialSettings::default()
            },
        );
        let oracle = oracle_corrector(&trial.module).unwrap();
        assert!(grid_heading_error_deg(&trial.module, &oracle).unwrap() < 1e-9);
        assert!(grid_heading_error_deg(&trial.module, &nominal_corrector()).unwrap() > 1.0);
        assert_eq!(trial.disturbed.len(), 6);
        for d in &trial.disturbed {
            if d.direction_only {
                assert!(d.field_change_ut.abs() < 1e-9, "{d:?}");
            }
            assert!((0.3..=60.0).contains(&d.disturbance_ut.norm()) || d.direction_only);
        }
    }
}
