//! Issue 15: calibration health and automatic recalibration end to end, over a pty on the simulator, checked
//! against the simulator's truth. The service runs in-process on one thread so that its log lines are
//! captured and counted.

use std::path::Path;
use std::sync::{Arc, Mutex};

use compassd_config::{Config, HealthMode};
use compassd_model::heading::heading_difference_deg;
use compassd_sim::{MagnetFault, ModuleSpec, Scenario};
use tokio_util::sync::CancellationToken;

use crate::common::{start_scenario, Sim};

/// Log lines written through a thread's subscriber.
#[derive(Clone, Default)]
struct Captured(Arc<Mutex<Vec<u8>>>);

impl std::io::Write for Captured {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(buf);
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Captured {
    fn text(&self) -> String {
        String::from_utf8_lossy(&self.0.lock().unwrap()).into_owned()
    }
    fn lines_with(&self, needle: &str) -> Vec<String> {
        self.text()
            .lines()
            .filter(|l| l.contains(needle))
            .map(str::to_owned)
            .collect()
    }
}

/// Runs `body` on a one-thread runtime whose every task logs (INFO and up) into the returned capture.
fn with_logs<F: std::future::Future<Output = ()>>(body: impl FnOnce(Captured) -> F) -> Captured {
    let logs = Captured::default();
    let writer = logs.clone();
    let subscriber = tracing_subscriber::fmt()
        .with_writer(move || writer.clone())
        .with_ansi(false)
        .with_max_level(tracing::Level::INFO)
        .finish();
    let _guard = tracing::subscriber::set_default(subscriber);
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    // A failing test shows what the service logged.
    struct ShowOnPanic(Captured);
    impl Drop for ShowOnPanic {
        fn drop(&mut self) {
            if std::thread::panicking() {
                eprintln!("service log:\n{}", self.0.text());
            }
        }
    }
    let show = ShowOnPanic(logs.clone());
    rt.block_on(body(logs.clone()));
    std::mem::forget(show);
    logs
}

/// A magnet of (6, −4, 3) µT near the module from `at_s` on, for `duration_s` (a new hard iron when that is
/// longer than the run).
fn magnet_near(at_s: f64, duration_s: f64) -> MagnetFault {
    MagnetFault {
        field_ut: [6.0, -4.0, 3.0],
        at_s: Some(at_s),
        duration_s: Some(duration_s),
        every_s: None,
        poses: Vec::new(),
    }
}

/// The hand-held module of `seed` (its flash in `dir`), with `magnets`.
fn scenario(seed: u64, magnets: Vec<MagnetFault>) -> Scenario {
    let mut s = Scenario {
        module: ModuleSpec::Random {
            random_seed: seed,
            environment: None,
        },
        ..Scenario::default()
    };
    s.faults.magnet = magnets;
    s
}

/// Calibrates the simulated module of `seed` (flash in `dir`) with `--calibrate`'s pipeline and records the
/// calibration in the state directory, as `compassd --calibrate` does. Returns the field Q, µT.
async fn calibrate(dir: &Path, seed: u64, state_dir: &Path) -> f64 {
    let sim = start_scenario(dir, scenario(seed, Vec::new()), seed, 10.0).await;
    let q = sim.scenario.truth_module().environment.field_ut;
    let (mut link, mut events) = crate::common::connect(&sim);
    let mut opts = crate::common::live_options(dir, q);
    opts.output_dir = dir.join("cal");
    let out = compassd::calibrate_live(&mut link, &mut events, &opts, &CancellationToken::new())
        .await
        .unwrap();
    assert!(out.write.is_some());
    compassd::StateDir::open(state_dir)
        .unwrap()
        .save(&out.file)
        .unwrap();
    link.close().await;
    stop(sim).await;
    q
}

async fn stop(sim: Sim) {
    sim.shutdown.cancel();
    let _ = sim.handle.join().await;
}

/// One JSON line of the service.
#[derive(Debug, Clone)]
struct Line {
    t: f64,
    heading_deg: Option<f64>,
    calibration_id: String,
    health: String,
    health_reason: String,
}

/// A service on `sim` with `config` (outputs filled in); reads JSON lines until device time `until_s`.
async fn serve_until(sim: &Sim, config: Config, until_s: f64) -> Vec<Line> {
    serve(sim, config, |lines| {
        lines.last().is_some_and(|l| l.t >= until_s)
    })
    .await
}

/// A service on `sim` for `span_s` of device time from its first JSON line.
async fn serve_for(sim: &Sim, config: Config, span_s: f64) -> Vec<Line> {
    serve(
        sim,
        config,
        |lines| matches!((lines.first(), lines.last()), (Some(a), Some(b)) if b.t - a.t >= span_s),
    )
    .await
}

/// A service on `sim` with `config` (outputs filled in); reads JSON lines until `done`.
async fn serve(sim: &Sim, config: Config, done: impl Fn(&[Line]) -> bool) -> Vec<Line> {
    let parse = |v: &serde_json::Value| Line {
        t: v["t"].as_f64().unwrap_or(f64::NAN),
        heading_deg: v["heading_deg"].as_f64(),
        calibration_id: v["calibration_id"].as_str().unwrap_or("").to_owned(),
        health: v["health"].as_str().unwrap_or("").to_owned(),
        health_reason: v["health_reason"].as_str().unwrap_or("").to_owned(),
    };
    crate::common::serve_json(sim, config, parse, done).await
}

/// RMS heading error (°) of the served lines in `[from_s, to_s)` against the still truth rows.
fn heading_rms(sim: &Sim, lines: &[Line], from_s: f64, to_s: f64) -> (f64, usize) {
    crate::common::still_heading_rms(
        sim,
        lines
            .iter()
            .filter(|l| l.t >= from_s && l.t < to_s)
            .map(|l| (l.t, l.heading_deg)),
    )
}

fn auto_config(dir: &Path, q: f64) -> Config {
    let mut config = Config::default();
    config.service.state_dir = dir.join("state");
    config.location.field_ut = Some(q);
    config.health.mode = HealthMode::Auto;
    // Short enough that a second write would be allowed: exactly one write must come from the judgement.
    config.health.min_interval_s = 30.0;
    config
}

/// The device time of a log line's `first_pose_t_s=...` field.
fn field_of(line: &str, key: &str) -> f64 {
    let at = line.find(&format!("{key}=")).unwrap() + key.len() + 1;
    line[at..]
        .split(|c: char| c.is_whitespace())
        .next()
        .unwrap()
        .parse()
        .unwrap()
}

/// A persistent hard-iron change (a magnet in body axes that appears at 60 s and stays: 6, −4, 3 µT on the
/// module's field): `auto` writes exactly one calibration, only from poses after the change, and the heading
/// error after it is within 2× the figure before the change. No "not yet" flood.
#[test]
fn a_persistent_hard_iron_change_gives_exactly_one_write_from_post_change_poses() {
    let change_s = 60.0;
    let logs = with_logs(|_| async move {
        let dir = tempfile::tempdir().unwrap();
        let seed = 41;
        let q = calibrate(dir.path(), seed, &dir.path().join("state")).await;
        let magnet = magnet_near(change_s, 1e6);
        let sim = start_scenario(dir.path(), scenario(seed, vec![magnet]), seed, 10.0).await;
        let lines = serve_until(&sim, auto_config(dir.path(), q), 330.0).await;
        let first_id = lines[0].calibration_id.clone();
        let write_at = lines
            .iter()
            .find(|l| l.calibration_id != first_id)
            .map(|l| l.t)
            .expect("no automatic recalibration was written");
        let (before, n_before) = heading_rms(&sim, &lines, 15.0, change_s);
        let (after, n_after) = heading_rms(&sim, &lines, write_at + 2.0, f64::INFINITY);
        println!(
            "heading error vs truth: before the change {before:.3}° RMS ({n_before} lines), after the \
             automatic recalibration at {write_at:.1} s {after:.3}° RMS ({n_after} lines)"
        );
        assert!(n_before > 50 && n_after > 50, "{n_before} {n_after}");
        assert!(
            after <= 2.0 * before.max(0.05),
            "after {after:.3}° vs before {before:.3}°"
        );
        let ids: std::collections::BTreeSet<_> =
            lines.iter().map(|l| l.calibration_id.clone()).collect();
        assert_eq!(ids.len(), 2, "{ids:?}");
        assert_eq!(lines.last().unwrap().health, "ok");
        assert!(lines.iter().any(|l| l.health == "degraded"));
        stop(sim).await;
    });
    let written = logs.lines_with("automatic recalibration written");
    assert_eq!(written.len(), 1, "{}", logs.text());
    // No flapping: one episode, degraded once.
    assert_eq!(
        logs.lines_with("calibration degraded").len(),
        1,
        "{}",
        logs.text()
    );
    let first_pose = field_of(&written[0], "first_pose_t_s");
    assert!(
        first_pose > change_s,
        "a pose from before the change at {change_s} s: {}",
        written[0]
    );
    let not_yet = logs.lines_with("not yet possible");
    // 330 s of device time: at most one line per minute.
    assert!(not_yet.len() <= 6, "{}", not_yet.join("\n"));
    for l in logs.lines_with("compassd::health") {
        println!("{l}");
    }
}

/// A magnet for 20 s (shorter than health.persist_s): health goes degraded and back to ok, nothing written.
#[test]
fn a_magnet_for_20_s_leads_to_no_write_and_health_back_to_ok() {
    let logs = with_logs(|_| async move {
        let dir = tempfile::tempdir().unwrap();
        let seed = 42;
        let q = calibrate(dir.path(), seed, &dir.path().join("state")).await;
        let magnet = magnet_near(50.0, 20.0);
        let sim = start_scenario(dir.path(), scenario(seed, vec![magnet]), seed, 10.0).await;
        let lines = serve_until(&sim, auto_config(dir.path(), q), 200.0).await;
        let ids: std::collections::BTreeSet<_> =
            lines.iter().map(|l| l.calibration_id.clone()).collect();
        assert_eq!(ids.len(), 1, "{ids:?}");
        assert!(
            lines.iter().any(|l| l.health == "degraded"),
            "the magnet was not seen"
        );
        assert_eq!(lines.last().unwrap().health, "ok");
        stop(sim).await;
    });
    assert!(
        logs.lines_with("automatic recalibration written")
            .is_empty(),
        "{}",
        logs.text()
    );
    assert_eq!(
        logs.lines_with("health ok again").len(),
        1,
        "{}",
        logs.text()
    );
}

/// The README's flow: `compassd --calibrate --output-dir DIR` (with the service's configuration), then `run`:
/// health is active. With another state directory (the calibration not recorded there) the service says why
/// health cannot be judged, once, and in every JSON line.
#[test]
fn the_readme_flow_has_health_active_and_says_why_when_it_cannot() {
    let logs = with_logs(|_| async move {
        let dir = tempfile::tempdir().unwrap();
        let seed = 43;
        let sim = start_scenario(dir.path(), scenario(seed, Vec::new()), seed, 10.0).await;
        let q = sim.scenario.truth_module().environment.field_ut;
        let state = dir.path().join("state");
        let conf = dir.path().join("compassd.toml");
        std::fs::write(
            &conf,
            format!(
                "[service]\nstate_dir = \"{}\"\n[location]\nfield_ut = {q}\n",
                state.display()
            ),
        )
        .unwrap();
        let out = dir.path().join("out");
        let args: Vec<String> = vec![
            "compassd".into(),
            "--calibrate".into(),
            "--port".into(),
            sim.handle.device_path().display().to_string(),
            "--field-ut".into(),
            q.to_string(),
            "--output-dir".into(),
            out.display().to_string(),
            "--config".into(),
            conf.display().to_string(),
        ];
        tokio::task::spawn_blocking(move || {
            compassd::run_cli(<compassd::Cli as clap::Parser>::parse_from(args))
        })
        .await
        .unwrap()
        .unwrap();
        assert!(state.join("calibration.toml").exists());
        let config = compassd_config::load(&conf).unwrap();
        let recorded = compassd::StateDir::open(&state)
            .unwrap()
            .current()
            .unwrap()
            .id;
        let lines = serve_for(&sim, config.clone(), 40.0).await;
        assert!(lines.iter().all(|l| l.calibration_id == recorded));
        let last = lines.last().unwrap();
        assert_eq!(last.health, "ok", "{last:?}");

        // The calibration not recorded where the service looks: health unknown, and why, in every line.
        // No place configured either (no field, no position): nothing to judge against. With a place, health
        // is judged from it (`control::health_is_judged_from_the_configured_place_without_the_record`).
        let mut elsewhere = config;
        elsewhere.service.state_dir = dir.path().join("elsewhere");
        elsewhere.location.field_ut = None;
        elsewhere.location.latitude_deg = None;
        elsewhere.location.longitude_deg = None;
        let lines = serve_for(&sim, elsewhere, 20.0).await;
        for l in &lines {
            assert_eq!(l.health, "unknown", "{l:?}");
            assert!(l.health_reason.contains("compassd --calibrate"), "{l:?}");
        }
        stop(sim).await;
    });
    assert_eq!(
        logs.lines_with("cannot be judged").len(),
        1,
        "{}",
        logs.text()
    );
}

/// Issue 10 §4: on a yaw-only vehicle (car circles with stops, level), a persistent hard-iron change is
/// corrected by re-estimating only the installation layer from the stops after the change: one verified
/// write, the heading error after within 2× the figure before the change.
#[test]
fn a_vehicle_re_estimates_only_the_installation_after_a_hard_iron_change() {
    let change_s = 60.0;
    let logs = with_logs(|_| async move {
        let dir = tempfile::tempdir().unwrap();
        let seed = 44;
        let q = calibrate(dir.path(), seed, &dir.path().join("state")).await;
        let magnet = magnet_near(change_s, 1e6);
        let mut car = scenario(seed, vec![magnet]);
        car.motion = compassd_truth::MotionScript::CarCircles { stops: 40 };
        let sim = start_scenario(dir.path(), car, seed, 10.0).await;
        let lines = serve_until(&sim, auto_config(dir.path(), q), 330.0).await;
        let first_id = lines[0].calibration_id.clone();
        let write_at = lines
            .iter()
            .find(|l| l.calibration_id != first_id)
            .map(|l| l.t)
            .expect("no automatic re-estimation was written");
        let (before, n_before) = heading_rms(&sim, &lines, 15.0, change_s);
        let (after, n_after) = heading_rms(&sim, &lines, write_at + 2.0, f64::INFINITY);
        println!(
            "vehicle heading error vs truth: before the change {before:.3}° RMS ({n_before} lines), after the \
             automatic re-estimation at {write_at:.1} s {after:.3}° RMS ({n_after} lines)"
        );
        assert!(n_before > 50 && n_after > 50, "{n_before} {n_after}");
        assert!(
            after <= 2.0 * before.max(0.05),
            "after {after:.3}° vs before {before:.3}°"
        );
        assert_eq!(lines.last().unwrap().health, "ok");
        stop(sim).await;
    });
    for l in logs.lines_with("compassd::health") {
        println!("{l}");
    }
    let written = logs.lines_with("automatic recalibration written");
    assert_eq!(written.len(), 1, "{}", logs.text());
    assert!(
        written[0].contains("installation layer only"),
        "{}",
        written[0]
    );
    let first_pose = field_of(&written[0], "first_pose_t_s");
    assert!(first_pose > change_s, "{}", written[0]);
    println!("{}", written[0]);
}

/// `suggest` on a vehicle after a persistent hard-iron change: one warning for the episode with the measured
/// residual and dip, `recalibration_suggested` in the JSON lines, one line with the deviation the calibration
/// in force now leaves (checked against the truth's heading error), and nothing written.
#[test]
fn suggest_warns_once_with_the_measured_deviation_and_writes_nothing() {
    let change_s = 60.0;
    let measured = Arc::new(Mutex::new(0.0));
    let got = measured.clone();
    let logs = with_logs(|_| async move {
        let dir = tempfile::tempdir().unwrap();
        let seed = 45;
        let q = calibrate(dir.path(), seed, &dir.path().join("state")).await;
        let magnet = magnet_near(change_s, 1e6);
        let mut car = scenario(seed, vec![magnet]);
        car.motion = compassd_truth::MotionScript::CarCircles { stops: 40 };
        let sim = start_scenario(dir.path(), car, seed, 10.0).await;
        let mut config = auto_config(dir.path(), q);
        config.health.mode = HealthMode::Suggest;
        let lines = serve_until(&sim, config, 200.0).await;
        let ids: std::collections::BTreeSet<_> =
            lines.iter().map(|l| l.calibration_id.clone()).collect();
        assert_eq!(ids.len(), 1, "{ids:?}");
        assert_eq!(lines.last().unwrap().health, "recalibration_suggested");
        let suggested = lines
            .iter()
            .find(|l| l.health == "recalibration_suggested")
            .unwrap();
        assert!(
            suggested.health_reason.contains("field residual"),
            "{suggested:?}"
        );
        // The served heading's error against the truth after the change, at the stops.
        let truth = crate::common::read_truth_by_time(&sim.truth);
        let worst = lines
            .iter()
            .filter(|l| l.t > change_s + 10.0)
            .filter_map(|l| {
                let row = crate::common::nearest(&truth, l.t)?;
                let h = l.heading_deg?;
                row.still
                    .then(|| heading_difference_deg(h, row.heading_deg).abs())
            })
            .fold(0.0, f64::max);
        *got.lock().unwrap() = worst;
        stop(sim).await;
    });
    assert!(
        logs.lines_with("automatic recalibration written")
            .is_empty(),
        "{}",
        logs.text()
    );
    assert_eq!(
        logs.lines_with("recalibration suggested").len(),
        1,
        "{}",
        logs.text()
    );
    let deviation = logs.lines_with("deviation has changed");
    assert_eq!(deviation.len(), 1, "{}", logs.text());
    let said = field_of(&deviation[0], "max_deviation_deg");
    let worst = *measured.lock().unwrap();
    println!(
        "suggest: the service measured up to {said:.2}° of deviation; the served heading was up to {worst:.2}° off \
         the truth"
    );
    assert!(
        said > 0.7 * worst && said < 1.3 * worst,
        "said {said:.2}°, truth {worst:.2}°"
    );
}

/// Issue 32 item 5: `compassd --calibrate --state-dir DIR` (no configuration file) records the calibration in
/// DIR for the service, as `service.state_dir` would, not in /var/lib/compassd.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn calibrate_records_in_the_state_dir_given_on_the_command_line() {
    let dir = tempfile::tempdir().unwrap();
    let seed = 44;
    let sim = start_scenario(dir.path(), scenario(seed, Vec::new()), seed, 10.0).await;
    let q = sim.scenario.truth_module().environment.field_ut;
    let state = dir.path().join("given-state");
    let args: Vec<String> = vec![
        "compassd".into(),
        "--calibrate".into(),
        "--port".into(),
        sim.handle.device_path().display().to_string(),
        "--field-ut".into(),
        q.to_string(),
        "--output-dir".into(),
        dir.path().join("out").display().to_string(),
        "--state-dir".into(),
        state.display().to_string(),
    ];
    tokio::task::spawn_blocking(move || {
        compassd::run_cli(<compassd::Cli as clap::Parser>::parse_from(args))
    })
    .await
    .unwrap()
    .unwrap();
    let recorded = compassd::StateDir::open(&state).unwrap().current();
    let written = std::fs::read_to_string(dir.path().join("out").join("calibration.toml")).unwrap();
    let written = compassd_core::calfile::CalibrationFile::from_toml(&written).unwrap();
    assert_eq!(recorded.map(|f| f.id), Some(written.id));
    stop(sim).await;
}
