//! Accuracy program: the paper's turntable experiment on the truth model.
//!
//! For each of several random modules: calibrate from simulated hand-held poses (found by the pose
//! detector), then score the heading on the paper's turntable — 8 headings level, then rolled 10°, 20°, 30° —
//! for every method: uncalibrated (nominal datasheet scale), per-axis min/max (the traditional method the
//! paper compares against), sphere fit, symmetric ellipsoid fit, compassd, and the oracle (the true parameters
//! applied to the same noisy data). Heading error is scored two ways: per sample (what a user of the compass
//! output sees, sensor noise included) and per station average (the calibration's own error).
//!
//! Then the robust-calibration batch: random modules and pose sets, a share of them with up to 30 % of their poses
//! disturbed (0.3-60 µT, log-uniform, random directions, a third turning the field only). It counts the
//! disturbed poses above the stated detectable size that were used, the runs that lost a clean pose, the heading
//! against the true parameters (within 1.5× + 0.01°), and how often the real heading error exceeds 3× the
//! predicted 1σ.
//!
//! Last, the temperature batch: modules with the datasheet-like temperature coefficients of
//! `TruthModule::random` (AMR sensitivity −0.30 ± 0.03 %/°C per axis, accelerometer bias up to ±0.5 mg/°C per
//! axis), calibrated from hand-held poses while the module warms from 0 °C to 40 °C, and scored on the paper's
//! turntable at −20 °C, 25 °C and 60 °C against the true parameters at that temperature; also without the
//! temperature model and with the prior only (poses at one temperature), and the prior-only calibration with its
//! coefficients re-estimated afterwards from 12 hand-held poses on each of 7 days at −10 … 50 °C (what the
//! service does over days). The vehicle batch likewise re-estimates them from level stops on days at 0 … 50 °C.
//!
//! `cargo run --release -p compassd-model --example accuracy [-- --modules N --poses P --batch RUNS
//! --temperature-modules M --vehicles V]`; `-- --temperature-only` runs the temperature batch alone,
//! `-- --vehicle-only` the vehicle batch alone.

use compassd_model::calibrate::{calibrate, CalibrationSettings, FieldReference};
use compassd_model::heading::{attitude, heading_difference_deg};
use compassd_model::pose::{DetectorSettings, Pose, PoseDetector, Sample};
use compassd_model::scalar::baseline::{self, Affine};
use compassd_truth::{
    MotionScript, MotionSettings, SampleStream, Station, TruthModule,
    NOMINAL_ACCEL_COUNTS_PER_MPS2, NOMINAL_MAG_COUNTS_PER_UT,
};
use nalgebra::{Matrix3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A way of turning raw readings into body-frame vectors.
#[derive(Clone, Copy)]
struct Method {
    accel: Affine,
    mag: Affine,
}

impl Method {
    fn heading(&self, accel: &Vector3<f64>, mag: &Vector3<f64>) -> Option<f64> {
        attitude(&self.accel.apply(accel), &self.mag.apply(mag)).map(|a| a.heading_deg)
    }
}

const METHODS: [&str; 6] = [
    "uncalibrated",
    "min/max",
    "sphere",
    "ellipsoid (sym.)",
    "compassd",
    "oracle",
];

#[derive(Default, Clone)]
struct Errors {
    // Per roll group (0, 10, 20, 30): per-sample errors and per-station errors.
    per_sample: [Vec<f64>; 4],
    per_station: [Vec<f64>; 4],
}

fn rms(v: &[f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
}

fn max_abs(v: &[f64]) -> f64 {
    v.iter().fold(0.0, |m, x| m.max(x.abs()))
}

fn poses_of(stream: SampleStream) -> Vec<Pose> {
    let mut d = PoseDetector::new(DetectorSettings::default());
    for s in stream {
        d.push(Sample {
            t_s: s.raw.t_s,
            accel: s.raw.accel,
            mag: s.raw.mag.field_reading(),
            bridge_offset: Some(s.raw.mag.bridge_offset()),
            temperature_c: Some(s.raw.temperature_c),
        });
    }
    d.finish();
    d.poses().to_vec()
}

fn affine_of(m: Matrix3<f64>, b: Vector3<f64>) -> Affine {
    Affine {
        matrix: m,
        center: b,
    }
}

#[derive(Clone, Copy, PartialEq)]
enum Case {
    Aligned,
    Misaligned,
    Disturbed,
}

fn module_for(case: Case, seed: u64) -> TruthModule {
    let mut m = TruthModule::random(seed);
    if case == Case::Aligned {
        m.mag.misalignment_rad = Vector3::zeros();
        m.soft_iron = Matrix3::identity();
    }
    m
}

fn run_case(
    case: Case,
    modules: u64,
    poses: usize,
    rejected_total: &mut usize,
    disturbed_total: &mut usize,
) -> Vec<Errors> {
    let mut errors = vec![Errors::default(); METHODS.len()];
    for seed in 1..=modules {
        let module = module_for(case, seed);
        let env = module.environment;
        let mut rng = ChaCha8Rng::seed_from_u64(1000 + seed);
        let mut stations = MotionScript::HandHeld { poses }.stations(&mut rng);
        let mut disturbed = Vec::new();
        if case == Case::Disturbed {
            // A magnet or a phone near one pose in ten: 2-6 µT in a random direction.
            for (i, s) in stations.iter_mut().enumerate() {
                if rng.random_bool(0.1) {
                    let d = Vector3::<f64>::from_fn(|_, _| rng.random_range(-1.0..1.0)).normalize()
                        * rng.random_range(2.0..6.0);
                    s.disturbance_ut = d.into();
                    disturbed.push(i);
                }
            }
        }
        *disturbed_total += disturbed.len();
        let cal_poses = poses_of(SampleStream::from_stations_seeded(
            module.clone(),
            stations,
            MotionSettings::default(),
            2000 + seed,
        ));
        let settings = CalibrationSettings {
            gravity_mps2: env.gravity_mps2,
            field: FieldReference::Absolute {
                field_ut: env.field_ut,
            },
            ..CalibrationSettings::default()
        };
        let accel_readings: Vec<Vector3<f64>> = cal_poses.iter().map(|p| p.accel).collect();
        let mag_readings: Vec<Vector3<f64>> = cal_poses.iter().map(|p| p.mag).collect();
        let (g, f) = (env.gravity_mps2, env.field_ut);
        let nominal = Method {
            accel: affine_of(
                Matrix3::identity() / NOMINAL_ACCEL_COUNTS_PER_MPS2,
                Vector3::zeros(),
            ),
            mag: affine_of(
                Matrix3::identity() / NOMINAL_MAG_COUNTS_PER_UT,
                Vector3::zeros(),
            ),
        };
        let pick = |a: Result<Affine, _>, m: Result<Affine, _>| -> Option<Method> {
            Some(Method {
                accel: a.ok()?,
                mag: m.ok()?,
            })
        };
        let min_max = pick(
            baseline::min_max(&accel_readings, g),
            baseline::min_max(&mag_readings, f),
        );
        let sphere = pick(
            baseline::sphere(&accel_readings, g),
            baseline::sphere(&mag_readings, f),
        );
        let ellipsoid = pick(
            baseline::symmetric_ellipsoid(&accel_readings, g),
            baseline::symmetric_ellipsoid(&mag_readings, f),
        );
        let compassd = calibrate(&cal_poses, &settings).ok().and_then(|c| {
            *rejected_total += c.rejected.len();
            let k = c.corrector()?;
            Some(Method {
                accel: affine_of(k.accel_matrix, k.accel_bias),
                mag: affine_of(k.mag_matrix, k.mag_bias),
            })
        });
        let oracle = module.effective_mag().and_then(|(mag, rot)| {
            let accel = module.effective_accel();
            Some(Method {
                accel: affine_of(accel.correction()?, accel.bias),
                mag: affine_of(rot.transpose() * mag.correction()?, mag.bias),
            })
        });
        let methods = [Some(nominal), min_max, sphere, ellipsoid, compassd, oracle];

        // The turntable, with the same module, then scored.
        let rolls = [0.0, 10.0, 20.0, 30.0];
        let turntable: Vec<Station> = rolls
            .iter()
            .flat_map(|&r| (0..8).map(move |k| Station::new(f64::from(k) * 45.0, 0.0, r, 3.0)))
            .collect();
        let mut stream = SampleStream::from_stations_seeded(
            module.clone(),
            turntable.clone(),
            MotionSettings::default(),
            3000 + seed,
        );
        let mut station = 0usize;
        let mut was_still = true;
        let mut sums: Vec<(Vector3<f64>, Vector3<f64>, usize, f64)> =
            vec![(Vector3::zeros(), Vector3::zeros(), 0, 0.0); turntable.len()];
        while let Some(s) = stream.next_sample() {
            if was_still && !s.still {
                station += 1;
            }
            was_still = s.still;
            if !s.still || station >= turntable.len() {
                continue;
            }
            let group = station / 8;
            let mag = s.raw.mag.field_reading();
            for (mi, m) in methods.iter().enumerate() {
                if let Some(h) = m.and_then(|m| m.heading(&s.raw.accel, &mag)) {
                    errors[mi].per_sample[group].push(heading_difference_deg(h, s.heading_deg));
                }
            }
            let e = &mut sums[station];
            e.0 += s.raw.accel;
            e.1 += mag;
            e.2 += 1;
            e.3 = s.heading_deg;
        }
        for (k, (a, m, n, truth)) in sums.iter().enumerate() {
            if *n == 0 {
                continue;
            }
            let (a, m) = (a / *n as f64, m / *n as f64);
            for (mi, method) in methods.iter().enumerate() {
                if let Some(h) = method.and_then(|x| x.heading(&a, &m)) {
                    errors[mi].per_station[k / 8].push(heading_difference_deg(h, *truth));
                }
            }
        }
    }
    errors
}

fn print_table(title: &str, errors: &[Errors]) {
    println!("\n{title}");
    println!(
        "  {:<17} | {:>21} | {:>21} | {:>11} | {:>11}",
        "method", "level RMS / max (°)", "all rolls RMS / max", "30° max", "station RMS"
    );
    for (name, e) in METHODS.iter().zip(errors) {
        let all: Vec<f64> = e.per_sample.iter().flatten().copied().collect();
        let stations: Vec<f64> = e.per_station.iter().flatten().copied().collect();
        println!(
            "  {:<17} | {:>9.3} / {:>9.3} | {:>9.3} / {:>9.3} | {:>11.3} | {:>11.4}",
            name,
            rms(&e.per_sample[0]),
            max_abs(&e.per_sample[0]),
            rms(&all),
            max_abs(&all),
            max_abs(&e.per_sample[3]),
            rms(&stations)
        );
    }
    let c = &errors[4];
    let o = &errors[5];
    let all = |e: &Errors| rms(&e.per_sample.iter().flatten().copied().collect::<Vec<_>>());
    let st = |e: &Errors| rms(&e.per_station.iter().flatten().copied().collect::<Vec<_>>());
    println!(
        "  compassd / oracle: {:.3} per sample, {:.2} per station average",
        all(c) / all(o),
        st(c) / st(o)
    );
}

fn arg(name: &str, default: u64) -> u64 {
    let args: Vec<String> = std::env::args().collect();
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn main() {
    if std::env::args().any(|a| a == "--temperature-only") {
        temperature_batch(
            arg("--temperature-modules", 20),
            arg("--poses", 60) as usize,
        );
        return;
    }
    if std::env::args().any(|a| a == "--vehicle-only") {
        vehicle_batch(arg("--vehicles", 20));
        return;
    }
    let modules = arg("--modules", 10);
    let poses = arg("--poses", 60) as usize;
    println!(
        "compassd accuracy: {modules} random modules, each calibrated from {poses} hand-held poses (2-4 s still, 100 Hz), \
         scored on the paper's turntable (8 headings × roll 0°, 10°, 20°, 30°, 3 s each).\n\
         Module errors: scale ±5 %, axes ±1°, hard iron ±30 µT, accelerometer bias ±50 mg; noise 2.4 mg and 0.07 µT per \
         sample (set/reset pair); field 50 µT, dip 60°. Per-sample errors include the sensor noise of one sample; \
         'station RMS' averages each 3 s station first (the calibration's own error)."
    );
    let (mut rejected, mut disturbed) = (0, 0);
    let aligned = run_case(Case::Aligned, modules, poses, &mut rejected, &mut disturbed);
    print_table(
        "Case 1: magnetometer aligned with the accelerometer, no soft iron",
        &aligned,
    );
    let mis = run_case(
        Case::Misaligned,
        modules,
        poses,
        &mut rejected,
        &mut disturbed,
    );
    print_table(
        "Case 2: magnetometer misaligned up to 1.5° to the accelerometer, soft iron up to 3 %",
        &mis,
    );
    let (mut rejected, mut disturbed) = (0, 0);
    let dist = run_case(
        Case::Disturbed,
        modules,
        poses,
        &mut rejected,
        &mut disturbed,
    );
    print_table(
        "Case 3: as case 2, with a magnet (2-6 µT) near one pose in ten",
        &dist,
    );
    println!("  disturbed poses injected: {disturbed}; poses compassd rejected: {rejected}");
    println!("\nPaper (Sun & Fang 2009, real module): uncalibrated 6°, calibrated 0.8° level, 1.3° max at 30° roll.");
    let runs = arg("--batch", 1000);
    robust_batch(runs, 30, 60);
    robust_batch(runs, 20, 40);
    vehicle_batch(arg("--vehicles", 20));
    temperature_batch(arg("--temperature-modules", 20), poses);
}

/// The temperature batch (see the module docs).
fn temperature_batch(modules: u64, poses: usize) {
    use compassd_model::calibrate::calibrate_with_consistency;
    use compassd_model::temperature::{calibrate_with_temperature, TemperatureSettings};
    use compassd_truth::evaluate::{oracle_corrector_at, turntable_station_errors_at_deg};
    use compassd_truth::TemperatureScript;
    const TEMPS: [f64; 3] = [-20.0, 25.0, 60.0];
    use compassd_model::scalar::FitError;
    use compassd_model::temperature_refine::{
        refine_temperature, PlaceReference, RefineError, RefineSettings,
    };
    const NAMES: [&str; 5] = [
        "temperature model, poses over 0-40 °C",
        "no temperature model, poses at 25 °C",
        "prior only (−0.3 %/°C AMR), poses at 25 °C",
        "no temperature model, poses over 0-40 °C",
        "prior at 25 °C, re-estimated over 7 days",
    ];
    // [method][temperature]: per-module station RMS, and the ratio to the true parameters'.
    let mut rms_of: Vec<[Vec<f64>; 3]> = vec![Default::default(); NAMES.len()];
    let mut ratio_of: Vec<[Vec<f64>; 3]> = vec![Default::default(); NAMES.len()];
    let mut oracle_rms: [Vec<f64>; 3] = Default::default();
    let mut refused = vec![0usize; NAMES.len()];
    let (mut fitted, mut total) = (0usize, 0usize);
    for seed in 1..=modules {
        let module = TruthModule::random(seed);
        let env = module.environment;
        let settings = CalibrationSettings {
            gravity_mps2: env.gravity_mps2,
            field: FieldReference::Absolute {
                field_ut: env.field_ut,
            },
            ..CalibrationSettings::default()
        };
        let script = MotionScript::HandHeld { poses };
        // The same hand-held motion twice: once warming from 0 °C to 40 °C over the whole run, once at 25 °C.
        let probe = SampleStream::new(
            module.clone(),
            &script,
            MotionSettings::default(),
            500 + seed,
        );
        let warming = MotionSettings {
            temperature_script: Some(TemperatureScript::Heater {
                start_c: 0.0,
                end_c: 40.0,
                rate_c_per_s: 40.0 / probe.duration_s().max(1.0),
            }),
            ..MotionSettings::default()
        };
        let warm = poses_of(SampleStream::new(
            module.clone(),
            &script,
            warming,
            500 + seed,
        ));
        let at25 = poses_of(SampleStream::new(
            module.clone(),
            &script,
            MotionSettings::default(),
            500 + seed,
        ));
        let off = TemperatureSettings {
            enabled: false,
            ..TemperatureSettings::default()
        };
        let mut runs = vec![
            calibrate_with_temperature(&warm, &settings, &TemperatureSettings::default()),
            calibrate_with_temperature(&at25, &settings, &off),
            calibrate_with_temperature(&at25, &settings, &TemperatureSettings::default()),
            calibrate_with_consistency(&warm, &settings),
        ];
        // What the service learns later: the prior-only calibration at 25 °C, then 12 hand-held poses on each
        // of 7 days at −10 … 50 °C, the temperature coefficients re-estimated with the rest held.
        let days: Vec<Pose> = (0..7u64)
            .flat_map(|k| {
                let day = MotionSettings {
                    temperature_c: -10.0 + 10.0 * k as f64,
                    ..MotionSettings::default()
                };
                poses_of(SampleStream::new(
                    module.clone(),
                    &MotionScript::HandHeld { poses: 12 },
                    day,
                    700 + 10 * seed + k,
                ))
            })
            .collect();
        let place = PlaceReference {
            gravity_mps2: env.gravity_mps2,
            field: env.field_ut,
            dip_deg: env.dip_deg,
        };
        let refined = match &runs[2] {
            Ok((c, inconsistent)) => match (c.corrector(), c.temperature.as_ref()) {
                (Some(base), Some(m)) => {
                    refine_temperature(&base, m, &days, place, &RefineSettings::default())
                        .map(|r| {
                            let mut c = c.clone();
                            c.temperature = Some(r.model);
                            (c, inconsistent.clone())
                        })
                        .map_err(|e| compassd_model::calibrate::CalibrationError::Fit {
                            triad: compassd_model::calibrate::Triad::Magnetometer,
                            source: match e {
                                RefineError::Fit { source } => source,
                                RefineError::TooFewPoses { have, need } => {
                                    FitError::TooFew { have, need }
                                }
                                RefineError::NoTemperature { index } => {
                                    FitError::NotFinite { index }
                                }
                                RefineError::NotDetermined { .. } => FitError::Degenerate,
                            },
                        })
                }
                _ => Err(compassd_model::calibrate::CalibrationError::NotFinite { index: 0 }),
            },
            Err(e) => Err(e.clone()),
        };
        runs.push(refined);
        if let Ok((c, _)) = &runs[0] {
            if let Some(t) = &c.temperature {
                for co in t
                    .accel
                    .coefficients()
                    .iter()
                    .chain(t.mag.coefficients().iter())
                {
                    total += 1;
                    fitted += usize::from(
                        co.source == compassd_model::temperature::CoefficientSource::Fitted,
                    );
                }
            }
        }
        for (ti, &temp) in TEMPS.iter().enumerate() {
            let Some(oracle) = oracle_corrector_at(&module, temp) else {
                continue;
            };
            let mut correctors = vec![oracle];
            let mut which = Vec::new();
            for (k, r) in runs.iter().enumerate() {
                let corrector = r
                    .as_ref()
                    .ok()
                    .and_then(|(c, _)| c.corrector_at(Some(temp)))
                    .map(|(c, _)| c);
                match corrector {
                    Some(c) => {
                        correctors.push(c);
                        which.push(k);
                    }
                    None if ti == 0 => refused[k] += 1,
                    None => {}
                }
            }
            let refs: Vec<&compassd_model::calibrate::Corrector> = correctors.iter().collect();
            let errs = turntable_station_errors_at_deg(&module, &refs, 77 + seed, temp);
            let o = rms(&errs[0]);
            oracle_rms[ti].push(o);
            for (slot, &k) in which.iter().enumerate() {
                let e = rms(&errs[slot + 1]);
                rms_of[k][ti].push(e);
                ratio_of[k][ti].push(e / o);
            }
        }
    }
    let median = |v: &[f64]| {
        let mut v = v.to_vec();
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
    };
    let worst = |v: &[f64]| v.iter().fold(f64::NAN, |m: f64, x| m.max(*x));
    println!(
        "\nTemperature: {modules} random modules (AMR sensitivity −0.30 ± 0.03 %/°C per axis, accelerometer bias \
         tempco up to ±0.5 mg/°C and scale up to ±0.02 %/°C per axis), {poses} hand-held poses, scored on the \
         paper's turntable (station RMS heading error, degrees; the true parameters at each temperature on the same \
         noisy data as the reference). Coefficients fitted with the temperature model: {fitted} of {total}."
    );
    println!(
        "{:<44} {:>26} {:>26} {:>26}",
        "method",
        "−20 °C RMS med/max (×true)",
        "25 °C RMS med/max (×true)",
        "60 °C RMS med/max (×true)"
    );
    let cell = |r: &[f64], q: &[f64]| {
        if r.is_empty() {
            return "refused".to_owned();
        }
        format!(
            "{:.3}/{:.3}° ({:.2}/{:.2})",
            median(r),
            worst(r),
            median(q),
            worst(q)
        )
    };
    println!(
        "{:<44} {:>26} {:>26} {:>26}",
        "true parameters at the temperature",
        format!(
            "{:.3}/{:.3}°",
            median(&oracle_rms[0]),
            worst(&oracle_rms[0])
        ),
        format!(
            "{:.3}/{:.3}°",
            median(&oracle_rms[1]),
            worst(&oracle_rms[1])
        ),
        format!(
            "{:.3}/{:.3}°",
            median(&oracle_rms[2]),
            worst(&oracle_rms[2])
        )
    );
    for (k, name) in NAMES.iter().enumerate() {
        println!(
            "{:<44} {:>26} {:>26} {:>26}{}",
            name,
            cell(&rms_of[k][0], &ratio_of[k][0]),
            cell(&rms_of[k][1], &ratio_of[k][1]),
            cell(&rms_of[k][2], &ratio_of[k][2]),
            if refused[k] > 0 {
                format!("  (refused {} of {modules})", refused[k])
            } else {
                String::new()
            }
        );
    }
    for (k, what) in [(0, "temperature model"), (4, "re-estimated over days")] {
        let within: Vec<String> = TEMPS
            .iter()
            .enumerate()
            .map(|(ti, t)| {
                let n = ratio_of[k][ti].iter().filter(|r| **r <= 2.0).count();
                format!("{t:.0} °C {n} of {}", ratio_of[k][ti].len())
            })
            .collect();
        println!(
            "  {what} within 2× the true parameters' station RMS: {}",
            within.join(", ")
        );
    }
}

/// The installation layer on simulated vehicles: bench calibration of the module, then a drive of 40 stops on
/// slopes up to ±5°, `fit_installation`, and the level heading error every 15° before and after.
fn vehicle_batch(vehicles: u64) {
    use compassd_model::install::{deviation_card, fit_installation, vehicle_poses, LocalFieldRef};
    use compassd_truth::evaluate::{level_heading_errors_deg, rms, vehicle_trial};
    let headings: Vec<f64> = (0..24).map(|k| f64::from(k) * 15.0).collect();
    use compassd_model::temperature::{TemperatureModel, TemperatureSettings};
    use compassd_model::temperature_refine::{refine_temperature, PlaceReference, RefineSettings};
    let (mut before, mut after, mut held_a3, mut refused) = (Vec::new(), Vec::new(), 0, 0);
    let mut b_coef = Vec::new();
    // Over days at 0 … 50 °C: level heading at 0 °C and 50 °C, prior only and re-estimated; refusals.
    let (mut days_prior, mut days_refined, mut days_refused) =
        ([Vec::new(), Vec::new()], [Vec::new(), Vec::new()], 0usize);
    for seed in 1..=vehicles {
        let trial = vehicle_trial(seed, 40, 5.0);
        let mut rng = ChaCha8Rng::seed_from_u64(seed + 900);
        let stations = MotionScript::HandHeld { poses: 30 }.stations(&mut rng);
        let bench_poses = poses_of(SampleStream::from_stations_seeded(
            trial.bench.clone(),
            stations,
            MotionSettings::default(),
            seed,
        ));
        let env = trial.installed.environment;
        let settings = CalibrationSettings {
            gravity_mps2: env.gravity_mps2,
            field: FieldReference::Absolute {
                field_ut: env.field_ut,
            },
            ..CalibrationSettings::default()
        };
        let Some((bench, bench_cal)) = calibrate(&bench_poses, &settings)
            .ok()
            .and_then(|c| Some((c.corrector()?, c)))
        else {
            refused += 1;
            continue;
        };
        let reference = LocalFieldRef {
            field_ut: env.field_ut,
            dip_deg: env.dip_deg,
        };
        let Ok(inst) = fit_installation(&vehicle_poses(&bench, &trial.poses), reference) else {
            refused += 1;
            continue;
        };
        held_a3 += usize::from(inst.held.len() > 1);
        let card = deviation_card(&inst);
        b_coef.push(
            card.coefficients_before[1]
                .abs()
                .max(card.coefficients_before[2].abs()),
        );
        before.extend(level_heading_errors_deg(
            &trial.installed,
            &headings,
            |a, m| bench.attitude(a, m).map(|x| x.heading_deg),
        ));
        after.extend(level_heading_errors_deg(
            &trial.installed,
            &headings,
            |a, m| {
                let field = inst.correct(&bench.mag(m))?;
                compassd_model::heading::attitude(&bench.accel(a), &field).map(|x| x.heading_deg)
            },
        ));
        // The module and installation layers as one corrector (m = A⁻¹(C_m(y − b_m) − h)), with the prior
        // about 25 °C; then 16 stops a day on days at 0 … 50 °C, slopes up to ±5°.
        let Some(a_inv) = inst.soft_iron.try_inverse() else {
            days_refused += 1;
            continue;
        };
        let Some(c_inv) = bench.mag_matrix.try_inverse() else {
            days_refused += 1;
            continue;
        };
        let installed = compassd_model::calibrate::Corrector {
            mag_matrix: a_inv * bench.mag_matrix,
            mag_bias: bench.mag_bias + c_inv * inst.hard_iron_ut,
            ..bench
        };
        let prior = TemperatureModel::from_prior(
            25.0,
            &TemperatureSettings::default(),
            &bench_cal.accel.params.scale,
            &bench_cal.mag.params.scale,
            1.0,
        );
        let days: Vec<Pose> = (0..6u64)
            .flat_map(|k| {
                let (stations, mut motion) =
                    compassd_truth::evaluate::vehicle_drive(seed * 31 + k, 16, 5.0);
                motion.temperature_c = 10.0 * k as f64;
                poses_of(SampleStream::from_stations_seeded(
                    trial.installed.clone(),
                    stations,
                    motion,
                    seed * 17 + k,
                ))
            })
            .collect();
        let place = PlaceReference {
            gravity_mps2: env.gravity_mps2,
            field: env.field_ut,
            dip_deg: env.dip_deg,
        };
        let Ok(r) =
            refine_temperature(&installed, &prior, &days, place, &RefineSettings::default())
        else {
            days_refused += 1;
            continue;
        };
        for (i, t) in [0.0, 50.0].into_iter().enumerate() {
            let at = trial.installed.at_temperature(t);
            for (model, out) in [
                (&prior, &mut days_prior[i]),
                (&r.model, &mut days_refined[i]),
            ] {
                let Some(c) =
                    compassd_model::corrector_at_temperature(&installed, Some(model), Some(t))
                        .map(|at| at.corrector)
                else {
                    continue;
                };
                out.extend(level_heading_errors_deg(&at, &headings, |a, m| {
                    c.attitude(a, m).map(|x| x.heading_deg)
                }));
            }
        }
    }
    b_coef.sort_by(f64::total_cmp);
    println!(
        "\nVehicle swing: {vehicles} simulated vehicles (hard iron 2-20 µT, symmetric soft iron ±3 %), 40 stops \
         on slopes up to ±5°, level heading every 15°"
    );
    println!("  refused: {refused}; vertical soft iron held (not observable from these slopes): {held_a3}");
    println!(
        "  level heading error, RMS over all headings and vehicles: before (module layer alone) {:.3}°, after {:.4}°",
        rms(&before),
        rms(&after)
    );
    println!(
        "  largest of |B|, |C| before, median over vehicles: {:.2}°",
        b_coef.get(b_coef.len() / 2).copied().unwrap_or(f64::NAN)
    );
    println!(
        "  then days at 0, 10, … 50 °C (16 stops a day, slopes up to ±5°), the temperature coefficients \
         re-estimated with the rest held: level heading error RMS at 0 °C / 50 °C, prior only (−0.3 %/°C AMR) \
         {:.3}° / {:.3}°, re-estimated {:.3}° / {:.3}°; not re-estimated: {days_refused}",
        rms(&days_prior[0]),
        rms(&days_prior[1]),
        rms(&days_refined[0]),
        rms(&days_refined[1])
    );
}

/// The robust-calibration batch over `runs` random modules with `lo..=hi` poses.
fn robust_batch(runs: u64, lo: usize, hi: usize) {
    use compassd_truth::evaluate::{
        grid_heading_error_deg, oracle_corrector, property_trial, rms, turntable_station_errors_deg,
    };
    let (mut refused, mut missed, mut lost_clean, mut heading_ok, mut clean_only_ok) =
        (0, 0, 0, 0, 0);
    let (mut calibrated, mut disturbed_total, mut rejected_total) = (0usize, 0usize, 0usize);
    let mut ratios = Vec::new();
    let mut detectable = (Vec::new(), Vec::new());
    for seed in 1..=runs {
        let trial = property_trial(seed, lo..=hi);
        let settings = CalibrationSettings {
            gravity_mps2: trial.module.environment.gravity_mps2,
            field: FieldReference::Absolute {
                field_ut: trial.module.environment.field_ut,
            },
            ..CalibrationSettings::default()
        };
        let Ok(cal) = calibrate(&trial.poses, &settings) else {
            refused += 1;
            continue;
        };
        calibrated += 1;
        disturbed_total += trial.disturbed.len();
        rejected_total += cal.rejected.len();
        let rejected: Vec<usize> = cal.rejected.iter().map(|r| r.pose_index).collect();
        let dist: Vec<usize> = trial.disturbed.iter().map(|d| d.pose).collect();
        missed += trial
            .disturbed
            .iter()
            .filter(|d| {
                (d.field_change_ut.abs() > cal.detectable.field
                    || d.dip_change_deg.abs() > cal.detectable.dip_deg)
                    && !rejected.contains(&d.pose)
            })
            .count();
        lost_clean += usize::from(rejected.iter().any(|i| !dist.contains(i)));
        detectable.0.push(cal.detectable.field);
        detectable.1.push(cal.detectable.dip_deg);
        let (Some(ours), Some(truth)) = (cal.corrector(), oracle_corrector(&trial.module)) else {
            continue;
        };
        let clean: Vec<Pose> = trial
            .poses
            .iter()
            .enumerate()
            .filter(|(i, _)| !dist.contains(i))
            .map(|(_, p)| *p)
            .collect();
        let clean_cal = calibrate(&clean, &settings)
            .ok()
            .and_then(|c| c.corrector());
        let mut correctors = vec![&ours, &truth];
        if let Some(c) = clean_cal.as_ref() {
            correctors.push(c);
        }
        let e = turntable_station_errors_deg(&trial.module, &correctors, seed + 1000);
        let limit = 1.5 * rms(&e[1]) + 0.01;
        heading_ok += usize::from(rms(&e[0]) <= limit);
        clean_only_ok += usize::from(e.get(2).is_some_and(|c| rms(c) <= limit));
        if let Some(g) = grid_heading_error_deg(&trial.module, &ours) {
            ratios.push(g / cal.predicted_heading_error_deg);
        }
    }
    ratios.sort_by(f64::total_cmp);
    let pct = |k: usize, of: usize| 100.0 * k as f64 / of.max(1) as f64;
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
    };
    println!(
        "\nRobust batch: {runs} random modules, {lo}-{hi} hand-held poses, 3 runs in 4 with 1 to 30 % of the poses \
         disturbed (0.3-60 µT log-uniform, random directions, a third turning the field only)"
    );
    println!("  refused by the χ² gate or as too disturbed: {refused}");
    println!(
        "  disturbed poses: {disturbed_total} injected, {rejected_total} rejected; above the stated detectable size \
         and used: {missed}"
    );
    println!(
        "  detectable size, median over runs: {:.3} µT of |m|, {:.3}° of dip",
        median(&mut detectable.0),
        median(&mut detectable.1)
    );
    println!(
        "  runs that lost a clean pose: {lost_clean} of {calibrated} ({:.1} %)",
        pct(lost_clean, calibrated)
    );
    println!(
        "  turntable heading (station averages) within 1.5× the true parameters' + 0.01°: {:.1} % of runs \
         (a fit on exactly the clean poses: {:.1} %)",
        pct(heading_ok, calibrated),
        pct(clean_only_ok, calibrated)
    );
    let over = ratios.iter().filter(|r| **r > 3.0).count();
    println!(
        "  real heading error over predicted 1σ: median {:.2}, 99th percentile {:.2}; above 3×: {over} of {} ({:.1} %)",
        ratios.get(ratios.len() / 2).copied().unwrap_or(f64::NAN),
        ratios.get(ratios.len() * 99 / 100).copied().unwrap_or(f64::NAN),
        ratios.len(),
        pct(over, ratios.len())
    );
}
