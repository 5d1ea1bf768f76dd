//! Issue 14 §4: a schema-1 module whose calibration has a temperature model. The module cannot apply the
//! model, so the service computes heading on the host from SAMPLE frames at the module's temperature, says so
//! (`"source":"host"`, `temperature_extrapolated`), and beats the module's own uncompensated HEADING at a
//! temperature far from the calibration's. Over a pty on the simulator, checked against its truth.

use std::path::Path;

use compassd::StateDir;
use compassd_config::{CalibrationPolicy, Config};
use compassd_core::calsetup::{pipeline_settings, references, FieldSource};
use compassd_core::CalibrationFile;
use compassd_model::pipeline::calibrate_poses;
use compassd_model::pose::{DetectorSettings, PoseDetector};
use compassd_sim::{ModuleSpec, Scenario};
use compassd_truth::{MotionScript, MotionSettings, SampleStream, TemperatureScript};

use crate::common::{start_scenario, Sim};

/// The temperature the module is served at, °C: 20 °C above the calibration's range.
pub(crate) const SERVED_AT_C: f64 = 60.0;

/// The module of `seed` (datasheet-like temperature coefficients), schema 1, held at `temperature_c`.
pub(crate) fn scenario(seed: u64, temperature_c: f64) -> Scenario {
    let mut s = Scenario {
        module: ModuleSpec::Random {
            random_seed: seed,
            environment: None,
        },
        ..Scenario::default()
    };
    s.device.param_schema = 1;
    s.motion_settings.temperature_c = temperature_c;
    s
}

/// A calibration of the module of `scenario` from hand-held poses while a heater takes it from 0 to 40 °C
/// (the truth model's samples, as the simulator streams them), through the pipeline `--calibrate` uses.
pub(crate) fn calibrate_over_0_to_40_c(scenario: &Scenario, q: f64) -> CalibrationFile {
    let motion = MotionSettings {
        temperature_script: Some(TemperatureScript::Heater {
            start_c: 0.0,
            end_c: 40.0,
            rate_c_per_s: 0.25,
        }),
        ..MotionSettings::default()
    };
    calibrate_hand_held(scenario, q, motion, "test: hand-held poses over 0-40 °C")
}

/// A calibration of the module of `scenario` from 48 hand-held poses under `motion`.
pub(crate) fn calibrate_hand_held(
    scenario: &Scenario,
    q: f64,
    motion: MotionSettings,
    source: &str,
) -> CalibrationFile {
    let refs = references(
        &FieldSource {
            field_ut: Some(q),
            ..FieldSource::default()
        },
        source,
    )
    .unwrap();
    let settings = pipeline_settings(&refs, &CalibrationPolicy::default());
    let mut detector = PoseDetector::new(DetectorSettings::default());
    for s in SampleStream::new(
        scenario.truth_module(),
        &MotionScript::HandHeld { poses: 48 },
        motion,
        5,
    ) {
        detector.push(compassd_truth::evaluate::to_sample(&s));
    }
    let outcome = calibrate_poses(&settings, detector.poses()).unwrap();
    assert!(outcome.passes(), "{:?}", outcome.failed_gates);
    CalibrationFile::stamped(&outcome.calibration, refs.conditions).unwrap()
}

/// One JSON line of the service.
#[derive(Debug, Clone)]
struct Line {
    t: f64,
    heading_deg: Option<f64>,
    source: String,
    temperature_c: Option<f64>,
    extrapolated: Option<bool>,
    health: String,
}

/// The service on `sim` with the state directory `state_dir`, for `span_s` of device time of JSON lines.
async fn serve_for(sim: &Sim, state_dir: &Path, q: f64, span_s: f64) -> Vec<Line> {
    let mut config = Config::default();
    config.service.state_dir = state_dir.to_owned();
    config.location.field_ut = Some(q);
    serve(
        sim,
        config,
        |lines| matches!((lines.first(), lines.last()), (Some(a), Some(b)) if b.t - a.t >= span_s),
    )
    .await
}

/// The service on `sim` with `config` (device and outputs filled in), reading JSON lines until `done`.
async fn serve(sim: &Sim, config: Config, done: impl Fn(&[Line]) -> bool) -> Vec<Line> {
    let parse = |v: &serde_json::Value| Line {
        t: v["t"].as_f64().unwrap_or(f64::NAN),
        heading_deg: v["heading_deg"].as_f64(),
        source: v["source"].as_str().unwrap_or("").to_owned(),
        temperature_c: v["temperature_c"].as_f64(),
        extrapolated: v["temperature_extrapolated"].as_bool(),
        health: v["health"].as_str().unwrap_or("").to_owned(),
    };
    crate::common::serve_json(sim, config, parse, done).await
}

/// RMS heading error (°) of the served lines against the still truth rows (pitch within 60°), and how many.
fn heading_rms(sim: &Sim, lines: &[Line]) -> (f64, usize) {
    crate::common::still_heading_rms(sim, lines.iter().map(|l| (l.t, l.heading_deg)))
}

/// A schema-1 module with a calibration made over 0-40 °C (its temperature model in the state directory's
/// file), served at 60 °C: heading comes from the host, flagged extrapolated, and is closer to the truth than
/// the module's own HEADING with the same calibration (the file without its model: the module serves).
#[test]
fn a_schema_1_module_gets_host_side_temperature_compensated_heading() {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let dir = tempfile::tempdir().unwrap();
        let seed = 23;
        let sim = start_scenario(dir.path(), scenario(seed, SERVED_AT_C), seed, 10.0).await;
        let q = sim.scenario.truth_module().environment.field_ut;
        let file = calibrate_over_0_to_40_c(&sim.scenario, q);
        let model = file.temperature_model().expect("a temperature model");
        assert!(
            model.range_c.0 < 5.0 && model.range_c.1 > 35.0,
            "{:?}",
            model.range_c
        );
        assert!(file.host_must_compensate(1));
        // Written as `--calibrate` writes it: a schema-1 module takes the calibration at its reference.
        crate::common::write_calibration(&sim, &file).await;

        let with_model = dir.path().join("state-with-model");
        StateDir::open(&with_model).unwrap().save(&file).unwrap();
        let host = serve_for(&sim, &with_model, q, 60.0).await;
        assert!(host.iter().all(|l| l.source == "host"), "{:?}", &host[..3]);
        assert!(host
            .iter()
            .all(|l| l.extrapolated == Some(true)
                && l.temperature_c.is_some_and(|t| (t - SERVED_AT_C).abs() < 1.0)));

        // The same calibration without its model: the module serves its own, uncompensated HEADING.
        let mut plain = file.clone();
        plain.temperature = None;
        let without_model = dir.path().join("state-without-model");
        StateDir::open(&without_model)
            .unwrap()
            .save(&plain)
            .unwrap();
        let module = serve_for(&sim, &without_model, q, 60.0).await;
        assert!(module.iter().all(|l| l.source == "module"));
        assert!(module.iter().all(|l| l.extrapolated.is_none()));

        let (host_rms, n_host) = heading_rms(&sim, &host);
        let (module_rms, n_module) = heading_rms(&sim, &module);
        assert!(n_host > 200 && n_module > 20, "{n_host} {n_module}");
        // Measured: 0.30° against 4.56° (at 20 °C, inside the range: 0.28° against 0.61°; a schema-2 module
        // that applies the model itself: 0.30° at 60 °C). The module's error is the temperature's, so the
        // host's solution without the model would not pass a factor of 4.
        assert!(
            4.0 * host_rms < module_rms,
            "at {SERVED_AT_C} °C: host-side heading RMS {host_rms:.3}° ({n_host} lines), the module's \
             own {module_rms:.3}° ({n_module} lines)"
        );
        eprintln!(
            "at {SERVED_AT_C} °C: host-side heading RMS {host_rms:.3}° ({n_host} lines), the module's own \
             {module_rms:.3}° ({n_module} lines)"
        );
        sim.stop().await;
    });
}

/// docs/protocol.md 5.6: a schema-1 module whose calibration's temperature model has no solution at the
/// module's temperature (a magnetometer sensitivity `1 + k_s·ΔT` at or below 0.5) gets no heading from the
/// service there, not the calibration at its reference temperature; once the module has cooled to where the
/// model solves, the host serves again.
#[test]
fn no_heading_is_served_where_the_temperature_model_has_no_solution() {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let dir = tempfile::tempdir().unwrap();
        let seed = 23;
        let mut scenario = scenario(seed, 20.0);
        let q = scenario.truth_module().environment.field_ut;
        let mut file = calibrate_over_0_to_40_c(&scenario, q);
        let section = file.temperature.as_mut().expect("a temperature model");
        let t0 = section.reference_c;
        // The magnetometer loses half its sensitivity 40 °C above the reference: 1 − 0.0125·ΔT.
        section.mag.scale_ppm_per_c = [-12_500.0; 3];
        let no_solution_from_c = t0 + 40.0;
        // The module cools from 20 °C above that to 10 °C below it at 0.2 °C/s: its first 100 s have none.
        scenario.motion_settings.temperature = Some(TemperatureScript::Heater {
            start_c: no_solution_from_c + 20.0,
            end_c: no_solution_from_c - 10.0,
            rate_c_per_s: 0.2,
        });
        let sim = start_scenario(dir.path(), scenario, seed, 10.0).await;
        assert!(file.host_must_compensate(1));
        crate::common::write_calibration(&sim, &file).await;
        let state = dir.path().join("state");
        StateDir::open(&state).unwrap().save(&file).unwrap();
        let mut config = Config::default();
        config.service.state_dir = state;
        config.location.field_ut = Some(q);
        let lines = serve(&sim, config, |lines| lines.len() >= 50).await;
        let temperatures: Vec<f64> = lines.iter().filter_map(|l| l.temperature_c).collect();
        assert!(lines.iter().all(|l| l.source == "host"), "{:?}", &lines[..3]);
        assert_eq!(temperatures.len(), lines.len(), "{:?}", &lines[..3]);
        // No line where the model has no solution ...
        let hottest = temperatures.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        assert!(
            hottest < no_solution_from_c,
            "a heading at {hottest:.2} °C, where the model has no solution (from {no_solution_from_c:.2} °C)"
        );
        // ... and the first as soon as it has one: the service was serving while the module was hotter.
        assert!(
            temperatures[0] > no_solution_from_c - 1.0,
            "the first heading at {:.2} °C, {:.2} °C below where the model solves again",
            temperatures[0],
            no_solution_from_c - temperatures[0]
        );
        assert!(lines.iter().all(|l| l.heading_deg.is_some()));
        sim.stop().await;
    });
}

/// The same calibration in a schema-2 module: the module holds the temperature slots (read back), applies
/// them itself, and the service forwards its HEADING (`"source":"module"`), flagged extrapolated at 60 °C.
#[test]
fn a_schema_2_module_that_holds_the_model_serves_its_own_heading() {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let dir = tempfile::tempdir().unwrap();
        let seed = 23;
        let mut s = scenario(seed, SERVED_AT_C);
        s.device.param_schema = 2;
        let sim = start_scenario(dir.path(), s, seed, 10.0).await;
        let q = sim.scenario.truth_module().environment.field_ut;
        let file = calibrate_over_0_to_40_c(&sim.scenario, q);
        assert!(!file.host_must_compensate(2));
        crate::common::write_calibration(&sim, &file).await;
        let state = dir.path().join("state");
        StateDir::open(&state).unwrap().save(&file).unwrap();
        let lines = serve_for(&sim, &state, q, 60.0).await;
        assert!(lines.iter().all(|l| l.source == "module"));
        assert!(lines.iter().skip(1).all(|l| l.extrapolated == Some(true)));
        let (rms, n) = heading_rms(&sim, &lines);
        eprintln!(
            "schema 2 at {SERVED_AT_C} °C: the module's own heading RMS {rms:.3}° ({n} lines)"
        );
        assert!(n > 20 && rms < 1.0, "{rms:.3}° over {n} lines");
        sim.stop().await;
    });
}

/// Issue 14 §5 through the service: a healthy schema-1 module (AMR sensitivity −0.30 ± 0.03 %/°C) calibrated
/// over 0-40 °C, heated from 0 °C to 60 °C while hand-held: health becomes "ok" and never "degraded" or
/// "recalibration_suggested". The same module and calibration judged without the temperature (the file
/// without its model, and a prior of 0 ± 0.0001 %/°C: the judgement before issue 14) goes degraded.
#[test]
fn health_stays_ok_over_a_60_c_warm_up() {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let run = |compensated: bool| async move {
            let dir = tempfile::tempdir().unwrap();
            let seed = 11;
            let mut s = scenario(seed, 0.0);
            s.motion = MotionScript::HandHeld { poses: 400 };
            s.motion_settings.temperature = Some(TemperatureScript::Heater {
                start_c: 0.0,
                end_c: 60.0,
                rate_c_per_s: 0.2,
            });
            let sim = start_scenario(dir.path(), s, seed, 10.0).await;
            let q = sim.scenario.truth_module().environment.field_ut;
            let mut file = calibrate_over_0_to_40_c(&sim.scenario, q);
            crate::common::write_calibration(&sim, &file).await;
            let mut config = Config::default();
            config.service.state_dir = dir.path().join("state");
            config.location.field_ut = Some(q);
            if !compensated {
                file.temperature = None;
                config.calibration.prior_mag_scale_tempco_pct_per_c = 0.0;
                config.calibration.prior_mag_scale_tempco_sigma_pct_per_c = 0.0001;
            }
            StateDir::open(&config.service.state_dir)
                .unwrap()
                .save(&file)
                .unwrap();
            // The heater reaches 60 °C after 300 s of device time.
            let lines = serve(&sim, config, |l| l.last().is_some_and(|l| l.t >= 320.0)).await;
            sim.stop().await;
            lines
        };
        let lines = run(true).await;
        let hot = lines
            .iter()
            .filter_map(|l| l.temperature_c)
            .fold(f64::NEG_INFINITY, f64::max);
        assert!(hot > 59.0, "reached {hot:.1} °C");
        let states: std::collections::BTreeSet<&str> =
            lines.iter().map(|l| l.health.as_str()).collect();
        assert!(states.contains("ok"), "{states:?}");
        assert!(
            !states.contains("degraded") && !states.contains("recalibration_suggested"),
            "{states:?}"
        );
        let lines = run(false).await;
        let states: std::collections::BTreeSet<&str> =
            lines.iter().map(|l| l.health.as_str()).collect();
        assert!(
            states.contains("degraded") || states.contains("recalibration_suggested"),
            "judged without the temperature: {states:?}"
        );
    });
}

/// Issue 14 §3 through the service, over two runs of it (a vehicle PC switched off in between): a schema-2
/// module calibrated at 25 °C (the prior only), then hand-held while it warms from 0 °C to 50 °C, with
/// `health.mode = "auto"`. The poses kept in the first run survive in the state directory; the service
/// re-estimates the temperature coefficients, writes them with a verified write (the module's committed
/// temperature slots read back as the new file's, the calibration id unchanged) and health never degrades. The
/// model written beats the prior on the paper's turntable at 50 °C and −10 °C against the simulator's truth.
#[test]
fn the_service_re_estimates_the_temperature_model_over_days() {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let dir = tempfile::tempdir().unwrap();
        let seed = 21;
        let mut s = scenario(seed, 0.0);
        s.device.param_schema = 2;
        s.motion = MotionScript::HandHeld { poses: 400 };
        s.motion_settings.temperature = Some(TemperatureScript::Heater {
            start_c: 0.0,
            end_c: 50.0,
            rate_c_per_s: 0.15,
        });
        let sim = start_scenario(dir.path(), s, seed, 10.0).await;
        let module = sim.scenario.truth_module();
        let q = module.environment.field_ut;
        let at_25 = MotionSettings {
            temperature_c: 25.0,
            ..MotionSettings::default()
        };
        let file = calibrate_hand_held(&sim.scenario, q, at_25, "test: hand-held poses at 25 °C");
        let start = file.temperature_model().unwrap();
        assert!(!start.any_fitted(), "one temperature: the prior only");
        crate::common::write_calibration(&sim, &file).await;
        let state_dir = dir.path().join("state");
        let mut config = Config::default();
        config.service.state_dir = state_dir.clone();
        config.location.field_ut = Some(q);
        config.health.mode = compassd_config::HealthMode::Auto;
        config.health.min_interval_s = 60.0;
        StateDir::open(&state_dir).unwrap().save(&file).unwrap();
        // Day 1: 0 → 18 °C (120 s of device time), then the service stops.
        let day1 = serve(&sim, config.clone(), |l| l.last().is_some_and(|l| l.t >= 120.0)).await;
        let kept =
            std::fs::read_to_string(state_dir.join(format!("temperature_poses-{}.csv", file.id)))
                .unwrap();
        assert!(
            kept.starts_with(&format!("# calibration {}\n", file.id)),
            "{}",
            kept.lines().next().unwrap_or("")
        );
        let kept_day1 = kept.lines().count() - 2;
        assert!(kept_day1 >= 10, "{kept_day1} poses kept on day 1");
        // Day 2: the service starts again, on to 50 °C (device time 340 s).
        let day2 = serve(&sim, config, |l| l.last().is_some_and(|l| l.t >= 340.0)).await;
        let states: std::collections::BTreeSet<&str> = day1
            .iter()
            .chain(&day2)
            .map(|l| l.health.as_str())
            .collect();
        assert!(
            !states.contains("degraded") && !states.contains("recalibration_suggested"),
            "{states:?}"
        );
        let end = StateDir::open(&state_dir).unwrap().current().unwrap();
        assert_eq!(end.id, file.id, "the 24 parameters are unchanged");
        assert_eq!(
            end.conditions.source,
            "compassd run (automatic: temperature model re-estimated over days)"
        );
        let model = end.temperature_model().unwrap();
        assert!(model.any_fitted(), "no coefficient re-estimated");
        // The module holds the new model: its committed temperature slots are the new file's, bit for bit.
        let (mut link, _events) = crate::common::connect(&sim);
        link.device_info_compatible().await.unwrap();
        let want = end.device_image_v2().unwrap();
        for id in (compassd_protocol::PARAM_COUNT as u16..compassd_protocol::PARAM_COUNT_V2 as u16)
            .map(compassd_protocol::ParamId)
        {
            let bits = link
                .param_get(id, compassd_protocol::ParamBank::Committed)
                .await
                .unwrap();
            assert_eq!(Some(bits), want.get_bits(id), "slot {}", id.0);
        }
        link.close().await;
        sim.stop().await;
        let base = end.corrector();
        for t in [-10.0, 50.0] {
            let truth = compassd_truth::evaluate::oracle_corrector_at(&module, t).unwrap();
            let before = compassd_model::corrector_at_temperature(&base, Some(&start), Some(t))
                .unwrap()
                .corrector;
            let after = compassd_model::corrector_at_temperature(&base, Some(&model), Some(t))
                .unwrap()
                .corrector;
            let e = compassd_truth::evaluate::turntable_rms_at_deg(
                &module,
                &[&truth, &before, &after],
                5,
                t,
            );
            let (et, eb, ea) = (e[0], e[1], e[2]);
            eprintln!(
                "{t} °C: true parameters {et:.3}°, prior only {eb:.3}°, re-estimated by the service {ea:.3}° \
                 ({kept_day1} poses kept on day 1, model range {:.1} to {:.1} °C)",
                model.range_c.0,
                model.range_c.1
            );
            assert!(ea < 0.5 * eb, "{t} °C: {ea:.3}° vs prior {eb:.3}°");
        }
    });
}
