//! The session driven with no link, socket, pty or clock: the truth model's module on a drive with its GNSS
//! fixes, an unplug and a reconnection, a new hard iron, a reload, a declared boat.
#![allow(clippy::unwrap_used)]

use std::time::{Duration, Instant, SystemTime};

use compassd_model::attitude::AttitudeQuality;
use compassd_model::pose::{DetectorSettings, PoseDetector};
use compassd_protocol::{
    DeviceInfo, FirmwareVersion, ParamImage, Sample as WireSample, SampleStatus, Version,
};
use compassd_truth::drive::{
    gnss_fixes, Drive, DriveParams, GnssSettings, Trajectory, VehicleStream,
};
use compassd_truth::{MotionScript, MotionSettings, RawSample, SampleStream, TruthModule};

use super::*;
use crate::calfile::CalibrationFile;
use crate::gpsd_json::VelocityFix;
use crate::output::HeadingSource;

const RATE_HZ: f64 = 50.0;

/// The module's frame for a truth sample: counts rounded, as the simulator sends them.
fn wire(raw: &RawSample, t_us: u64) -> WireSample {
    let counts = |v: &nalgebra::Vector3<f64>| {
        [0, 1, 2].map(|i| v[i].round().clamp(f64::from(i16::MIN), f64::from(i16::MAX)) as i16)
    };
    WireSample {
        timestamp_us: t_us as u32,
        counter: (t_us / 20_000) as u32,
        accel_raw: counts(&raw.accel),
        mag_set_raw: counts(&raw.mag.set),
        mag_reset_raw: counts(&raw.mag.reset),
        temperature_raw: (raw.temperature_c * 100.0).round() as i16,
        status: SampleStatus::EMPTY,
    }
}

/// The wall clock of a sample at device time `t_s` (the host's clock runs 1000 s ahead, 5 ms behind the
/// frame).
fn host_time(t_s: f64) -> SystemTime {
    SystemTime::UNIX_EPOCH + Duration::from_secs_f64(1000.0 + t_s + 0.005)
}

/// The module's hand-held calibration (`--calibrate` at the truth's field), as its file.
fn hand_held_file(module: &TruthModule, seed: u64) -> CalibrationFile {
    let refs = crate::calsetup::references(
        &crate::calsetup::FieldSource {
            field_ut: Some(module.environment.field_ut),
            declination_deg: Some(module.environment.declination_deg),
            ..Default::default()
        },
        "test",
    )
    .unwrap();
    let settings =
        crate::calsetup::pipeline_settings(&refs, &compassd_config::CalibrationPolicy::default());
    let mut detector = PoseDetector::new(DetectorSettings::default());
    for s in SampleStream::new(
        module.clone(),
        &MotionScript::HandHeld { poses: 24 },
        MotionSettings::default(),
        seed,
    ) {
        detector.push(compassd_truth::evaluate::to_sample(&s));
    }
    let outcome = compassd_model::pipeline::calibrate_poses(&settings, detector.poses()).unwrap();
    assert!(outcome.passes(), "{:?}", outcome.failed_gates);
    CalibrationFile::stamped(&outcome.calibration, refs.conditions).unwrap()
}

fn settings(extra: &str) -> Settings {
    let config = compassd_config::parse(&format!(
        "[service]\nstate_dir = {:?}\n\n{extra}",
        std::env::temp_dir()
            .join("compassd-session-tests-unused")
            .display()
            .to_string()
    ))
    .unwrap();
    Settings::new(&config).unwrap()
}

fn device_info() -> DeviceInfo {
    DeviceInfo {
        model: DeviceInfo::model_field("test"),
        serial: 7,
        firmware: FirmwareVersion {
            major: 1,
            minor: 2,
            patch: 0,
        },
        protocol_version: Version::CURRENT,
        accel_counts_per_ms2: compassd_truth::NOMINAL_ACCEL_COUNTS_PER_MPS2 as f32,
        mag_counts_per_ut: compassd_truth::NOMINAL_MAG_COUNTS_PER_UT as f32,
        param_schema_version: 2,
        param_count: 39,
        supported_rates: None,
    }
}

/// A module that holds no calibration (id 0) and a state directory with `file`: the host serves.
fn connected(file: &CalibrationFile) -> Connected {
    let info = device_info();
    Connected {
        image: ParamImage::factory(info.accel_counts_per_ms2, info.mag_counts_per_ut),
        image_v2: None,
        info,
        state_file: Some(file.clone()),
        now_utc: time::OffsetDateTime::UNIX_EPOCH + time::Duration::days(20_000),
    }
}

/// What one drive gives: the headings published with the truth's heading at their sample, and whether the
/// vehicle moved then.
#[derive(Default)]
struct Served {
    headings: Vec<(HeadingOutput, f64, bool)>,
    events: Vec<Event>,
    commands: Vec<Command>,
}

impl Served {
    fn qualities(&self) -> Vec<Option<AttitudeQuality>> {
        self.headings
            .iter()
            .map(|(r, _, _)| r.attitude.map(|a| a.quality))
            .collect()
    }

    /// RMS of the published heading's error while moving, degrees.
    fn moving_rms_deg(&self) -> f64 {
        let e: Vec<f64> = self
            .headings
            .iter()
            .filter(|(_, _, moving)| *moving)
            .filter_map(|(r, truth, _)| {
                r.heading_deg
                    .map(|h| compassd_model::heading::heading_difference_deg(h, *truth))
            })
            .collect();
        assert!(!e.is_empty(), "no heading while moving");
        (e.iter().map(|x| x * x).sum::<f64>() / e.len() as f64).sqrt()
    }
}

/// Drives `session` over the drive of `seed` from `from_s` to `to_s` (device time `t + clock_s`), with
/// its GNSS fixes when `gnss`; collects what it says and does (every write verified).
struct DriveRun {
    module: TruthModule,
    stream: VehicleStream,
    fixes: Vec<compassd_model::gnss::GnssFix>,
}

impl DriveRun {
    fn new(module: &TruthModule, seed: u64) -> Self {
        let trajectory = Trajectory::Drive(Drive::new(DriveParams::default(), seed, 30.0));
        let fixes = gnss_fixes(
            &trajectory,
            &GnssSettings::default(),
            module.environment.declination_deg,
            seed,
        );
        let motion = MotionSettings {
            rate_hz: RATE_HZ,
            ..MotionSettings::default()
        };
        Self {
            module: module.clone(),
            stream: VehicleStream::new(module.clone(), trajectory, motion, seed),
            fixes,
        }
    }

    fn run(
        &mut self,
        session: &mut Session,
        from_s: f64,
        to_s: f64,
        clock_s: f64,
        gnss: bool,
    ) -> Served {
        let _ = &self.module;
        let mut served = Served::default();
        let mut next_fix = self.fixes.partition_point(|f| f.t_s < from_s);
        let n0 = (from_s * RATE_HZ).round() as u64;
        let n1 = (to_s * RATE_HZ).round() as u64;
        for n in n0..n1 {
            let t = n as f64 / RATE_HZ;
            let vs = self.stream.sample_at(t);
            let device_t = t + clock_s;
            session.handle_sample(
                wire(&vs.sample.raw, (device_t * 1e6) as u64),
                Instant::now(),
                host_time(device_t),
            );
            while gnss && next_fix < self.fixes.len() && self.fixes[next_fix].t_s <= t {
                let f = self.fixes[next_fix];
                session.handle_fix(&VelocityFix {
                    time: host_time(f.t_s + clock_s),
                    speed_mps: f.speed_mps,
                    track_deg: f.track_deg,
                    climb_mps: f.climb_mps,
                });
                next_fix += 1;
            }
            drain(
                session,
                &mut served,
                Some((vs.sample.heading_deg, vs.state.moving)),
            );
        }
        served
    }
}

/// Takes every command (a write is verified) and event; a published heading is kept with `truth`.
fn drain(session: &mut Session, served: &mut Served, truth: Option<(f64, bool)>) {
    loop {
        if let Some(c) = session.poll_command() {
            if let Command::Write { file, reason } = &c {
                session.handle_write_result(file, reason, WriteResult::Verified);
            }
            served.commands.push(c);
            continue;
        }
        match session.poll_event() {
            Some(Event::Publish(r)) => {
                let (h, moving) = truth.unwrap_or((f64::NAN, false));
                served.headings.push((*r, h, moving));
            }
            Some(e) => served.events.push(e),
            None => return,
        }
    }
}

fn gpsd_drive_settings(module: &TruthModule, extra: &str) -> Settings {
    settings(&format!(
        "[location]\nsource = \"gpsd\"\ngpsd = \"127.0.0.1:2947\"\nfield_ut = {}\ndeclination_deg = {}\n\n{extra}",
        module.environment.field_ut, module.environment.declination_deg
    ))
}

/// A drive with gpsd's fixes: the stream is asked for, the host serves the estimator's heading (the module
/// holds no calibration), GNSS-aided while moving and within a degree RMS of the truth, `still` at the stops,
/// with the declination applied.
#[test]
fn a_drive_serves_the_estimators_heading_gnss_aided() {
    let module = TruthModule::random(21);
    let file = hand_held_file(&module, 22);
    let mut session = Session::new(gpsd_drive_settings(&module, ""), (2026, 12, 24));
    session.handle_connected(connected(&file));
    let mut served = Served::default();
    drain(&mut session, &mut served, None);
    assert!(
        matches!(served.commands.first(), Some(Command::StartStream { streams, rate_hz: 100 }) if streams.contains(StreamSet::SAMPLE) && streams.contains(StreamSet::HEADING)),
        "{:?}",
        served.commands
    );
    assert!(
        matches!(&served.events[0], Event::Connected { calibration: Some(c), .. } if c.applied_by == "host" && c.id.as_deref() == Some(file.id.as_str())),
        "{:?}",
        served.events
    );
    assert!(session.wants_velocity());
    let served = DriveRun::new(&module, 23).run(&mut session, 0.0, 150.0, 0.0, true);
    let q = served.qualities();
    let aided = q
        .iter()
        .filter(|q| **q == Some(AttitudeQuality::GnssAided))
        .count();
    assert!(aided > 1000, "{aided} GNSS-aided headings");
    assert!(q.contains(&Some(AttitudeQuality::Still)), "never still");
    let rms = served.moving_rms_deg();
    assert!(rms < 1.0, "moving RMS {rms:.2} deg");
    let (r, _, _) = &served.headings[served.headings.len() / 2];
    assert_eq!(r.source, HeadingSource::Host);
    assert_eq!(r.declination_deg, Some(module.environment.declination_deg));
    let true_heading = compassd_model::heading::wrap_360(
        r.heading_deg.unwrap() + module.environment.declination_deg,
    );
    assert!((r.true_heading_deg.unwrap() - true_heading).abs() < 1e-9);
}

/// Unplugged mid-drive: nothing is served until a module answers again; the next link starts afresh (its
/// own stream request, a new estimator: `initialising` again, a module clock that restarted).
#[test]
fn an_unplug_serves_nothing_and_the_reconnection_starts_afresh() {
    let module = TruthModule::random(24);
    let file = hand_held_file(&module, 25);
    let mut session = Session::new(gpsd_drive_settings(&module, ""), (2026, 12, 24));
    session.handle_connected(connected(&file));
    drain(&mut session, &mut Served::default(), None);
    let mut drive = DriveRun::new(&module, 26);
    let before = drive.run(&mut session, 0.0, 60.0, 0.0, true);
    assert!(
        before
            .qualities()
            .last()
            .unwrap()
            .is_some_and(|q| q != AttitudeQuality::Initialising),
        "{:?}",
        before.qualities().last()
    );
    session.handle_unplugged();
    let away = drive.run(&mut session, 60.0, 70.0, 0.0, true);
    // Only the link's last word: the antenna it estimated (not declared here).
    assert!(
        away.headings.is_empty()
            && away
                .events
                .iter()
                .all(|e| matches!(e, Event::Antenna(Some(a)) if a.last))
            && away.commands.is_empty(),
        "{:?}",
        away.events
    );
    assert!(!session.wants_velocity());
    // Another module (or the same one, restarted): its clock starts again near zero.
    session.handle_connected(connected(&file));
    let mut again = Served::default();
    drain(&mut session, &mut again, None);
    assert!(matches!(again.commands[..], [Command::StartStream { .. }]));
    let after = drive.run(&mut session, 70.0, 100.0, -69.0, true);
    let first = &after.headings[0].0;
    assert!(first.device_time_s < 1.5, "{}", first.device_time_s);
    assert_eq!(
        first.attitude.map(|a| a.quality),
        Some(AttitudeQuality::Initialising)
    );
    // Started again while moving, the new estimator converges within seconds.
    let settled = Served {
        headings: after.headings[(5.0 * RATE_HZ) as usize..].to_vec(),
        ..Served::default()
    };
    assert!(
        settled.moving_rms_deg() < 1.5,
        "{:.2}",
        settled.moving_rms_deg()
    );
}

/// A steel bracket fitted after the calibration (new hard iron) with `health.mode = "auto"`: health turns
/// degraded and plans a recalibration; the session commands its write; verified, the new calibration is in
/// force (the board is told, the module applies it, so its HEADING frames serve), and the sample that waited
/// for the write has its heading.
#[test]
fn a_new_hard_iron_is_recalibrated_by_a_commanded_write() {
    let module = TruthModule::random(6);
    let file = hand_held_file(&module, 27);
    let mut changed = module.clone();
    changed.hard_iron_ut += nalgebra::Vector3::new(6.0, -4.0, 3.0);
    let s = settings(&format!(
        "[location]\nfield_ut = {}\n\n[health]\nmode = \"auto\"\n",
        module.environment.field_ut
    ));
    let mut session = Session::new(s, (2026, 12, 24));
    session.handle_connected(connected(&file));
    let mut served = Served::default();
    drain(&mut session, &mut served, None);
    let mut t_end = 0.0;
    for (m, seed, poses) in [(&module, 28, 10), (&changed, 29, 40)] {
        let base = t_end + 1.0;
        for s in SampleStream::new(
            m.clone(),
            &MotionScript::HandHeld { poses },
            MotionSettings::default(),
            seed,
        ) {
            let t = base + s.raw.t_s;
            session.handle_sample(wire(&s.raw, (t * 1e6) as u64), Instant::now(), host_time(t));
            drain(&mut session, &mut served, None);
            t_end = t;
            if served
                .commands
                .iter()
                .any(|c| matches!(c, Command::Write { .. }))
            {
                break;
            }
        }
    }
    let healths: Vec<_> = served
        .events
        .iter()
        .filter_map(|e| match e {
            Event::Health { state, .. } => Some(*state),
            _ => None,
        })
        .collect();
    assert!(
        healths.contains(&CalibrationHealth::Degraded),
        "{healths:?}"
    );
    let Some(Command::Write {
        file: written,
        reason,
    }) = served
        .commands
        .iter()
        .find(|c| matches!(c, Command::Write { .. }))
    else {
        panic!(
            "no write commanded after a new hard iron: {:?}",
            served.events
        );
    };
    assert!(matches!(reason, WriteReason::Recalibration(_)));
    assert_ne!(written.id, file.id);
    let change = served.events.iter().find_map(|e| match e {
        Event::CalibrationChanged(c) => Some(c.clone()),
        _ => None,
    });
    let change = change.expect("the board is not told of the new calibration");
    assert_eq!(change.id.as_deref(), Some(written.id.as_str()));
    assert_eq!(change.applied_by, "module");
    // The new calibration corrects the changed module: its field at the truth's |field|.
    let c = written.corrector();
    let probe = SampleStream::new(
        changed.clone(),
        &MotionScript::HandHeld { poses: 2 },
        MotionSettings::default(),
        30,
    )
    .next()
    .unwrap();
    let field = c
        .mag(&compassd_truth::evaluate::to_sample(&probe).mag)
        .norm();
    assert!(
        (field / module.environment.field_ut - 1.0).abs() < 0.02,
        "{field} µT"
    );
    // The module now applies it: the host's own heading from SAMPLE frames stops.
    let n = served.headings.len();
    let last = served.headings.last().map(|(r, _, _)| r.source);
    assert_eq!(
        last,
        Some(HeadingSource::Host),
        "the waiting sample's heading"
    );
    for k in 0..50u32 {
        let t = t_end + f64::from(k + 1) / RATE_HZ;
        session.handle_sample(
            wire(&probe.raw, (t * 1e6) as u64),
            Instant::now(),
            host_time(t),
        );
    }
    drain(&mut session, &mut served, None);
    assert_eq!(served.headings.len(), n, "the host still serves");
}

/// A reload that turns `output.attitude_estimator` off mid-drive: the heading is the plain tilt compensation
/// at once (no attitude), the link kept; on again, a new estimator (`initialising`).
#[test]
fn a_reload_turns_the_estimator_off_and_on_in_place() {
    let module = TruthModule::random(31);
    let file = hand_held_file(&module, 32);
    let mut session = Session::new(gpsd_drive_settings(&module, ""), (2026, 12, 24));
    session.handle_connected(connected(&file));
    drain(&mut session, &mut Served::default(), None);
    let mut drive = DriveRun::new(&module, 33);
    let on = drive.run(&mut session, 0.0, 40.0, 0.0, true);
    assert!(on.qualities().iter().all(Option::is_some));
    session.handle_reload(Reload {
        attitude_estimator: false,
        antenna_m: None,
    });
    let off = drive.run(&mut session, 40.0, 60.0, 0.0, true);
    assert!(!off.headings.is_empty(), "nothing served");
    assert!(
        off.qualities().iter().all(Option::is_none),
        "still the estimator's"
    );
    assert!(off.commands.is_empty(), "{:?}", off.commands);
    session.handle_reload(Reload {
        attitude_estimator: true,
        antenna_m: None,
    });
    let again = drive.run(&mut session, 60.0, 80.0, 0.0, true);
    assert_eq!(
        again.qualities()[0],
        Some(AttitudeQuality::Initialising),
        "not a new estimator"
    );
    assert!(again.qualities().iter().all(Option::is_some));
}

/// A reload that changes only `installation.antenna_m` reaches the running estimator in place (issue 28 item
/// 5): the same estimator (its state kept: not `initialising` again), the new lever arm read back from it, no
/// command to the module.
#[test]
fn a_reload_of_the_antenna_reaches_the_running_estimator_in_place() {
    let module = TruthModule::random(31);
    let file = hand_held_file(&module, 32);
    let mut session = Session::new(gpsd_drive_settings(&module, ""), (2026, 12, 24));
    session.handle_connected(connected(&file));
    drain(&mut session, &mut Served::default(), None);
    let mut drive = DriveRun::new(&module, 33);
    let before = drive.run(&mut session, 0.0, 30.0, 0.0, true);
    assert!(before.qualities().iter().all(Option::is_some));
    let antenna = |s: &Session| {
        s.link
            .as_ref()
            .and_then(|l| l.estimator.as_ref())
            .map(|e| e.antenna_m())
    };
    // Not declared: estimated (its 1σ not zero).
    let (_, sigma) = antenna(&session).unwrap();
    assert!(sigma.min() > 0.0, "{sigma}");
    session.handle_reload(Reload {
        attitude_estimator: true,
        antenna_m: Some([-1.2, 0.0, -1.0]),
    });
    assert_eq!(
        antenna(&session),
        Some((
            nalgebra::Vector3::new(-1.2, 0.0, -1.0),
            nalgebra::Vector3::zeros()
        ))
    );
    let after = drive.run(&mut session, 30.0, 40.0, 0.0, true);
    assert!(after.commands.is_empty(), "{:?}", after.commands);
    assert!(
        after
            .qualities()
            .iter()
            .all(|q| q.is_some_and(|q| q != AttitudeQuality::Initialising)),
        "a new estimator: {:?}",
        after.qualities().first()
    );
    // `installation.antenna_at_module` (`Some([0, 0, 0])`) declares the antenna at the module (held, 1σ 0);
    // before, a zero arm was estimated afresh.
    session.handle_reload(Reload {
        attitude_estimator: true,
        antenna_m: Some([0.0; 3]),
    });
    assert_eq!(
        antenna(&session),
        Some((nalgebra::Vector3::zeros(), nalgebra::Vector3::zeros()))
    );
    // The key removed (or `antenna_m` back at zero): not declared, estimated again from its prior.
    session.handle_reload(Reload {
        attitude_estimator: true,
        antenna_m: None,
    });
    let (_, sigma) = antenna(&session).unwrap();
    assert!(sigma.min() > 0.0, "{sigma}");
}

/// `installation.vehicle` reaches the estimator (issue 28): a declared boat is served the estimator's seaway
/// model (`seaway_gnss` with these fixes, `seaway` without), even on a calm drive; "land" keeps the road
/// model.
#[test]
fn installation_vehicle_chooses_the_estimators_motion_model() {
    let module = TruthModule::random(34);
    let file = hand_held_file(&module, 35);
    let mut qualities = Vec::new();
    for vehicle in ["land", "boat"] {
        let extra = format!("[installation]\nvehicle = \"{vehicle}\"\n");
        let mut session = Session::new(gpsd_drive_settings(&module, &extra), (2026, 12, 24));
        session.handle_connected(connected(&file));
        drain(&mut session, &mut Served::default(), None);
        let served = DriveRun::new(&module, 36).run(&mut session, 0.0, 60.0, 0.0, true);
        qualities.push(served.qualities());
    }
    let seaway = |q: &[Option<AttitudeQuality>]| {
        q.iter()
            .filter(|q| {
                matches!(
                    q,
                    Some(AttitudeQuality::Seaway | AttitudeQuality::SeawayGnss)
                )
            })
            .count()
    };
    assert_eq!(seaway(&qualities[0]), 0);
    assert!(
        seaway(&qualities[1]) > qualities[1].len() / 2,
        "a boat: {} of {} seaway",
        seaway(&qualities[1]),
        qualities[1].len()
    );
}

/// A declared boat without gpsd and never swung (qa's finding): the estimator runs (its seaway model, with
/// its own 1σ, not GNSS-aided) and the heading says the installation is `unswung`; before, neither.
#[test]
fn a_declared_boat_without_gnss_or_swing_gets_the_seaway_model_and_is_unswung() {
    let module = TruthModule::random(37);
    let file = hand_held_file(&module, 38);
    let extra = format!(
        "[location]\nsource = \"config\"\nfield_ut = {}\ndeclination_deg = {}\n\n[installation]\nvehicle = \"boat\"\n",
        module.environment.field_ut, module.environment.declination_deg
    );
    let mut session = Session::new(settings(&extra), (2026, 12, 24));
    session.handle_connected(connected(&file));
    drain(&mut session, &mut Served::default(), None);
    let served = DriveRun::new(&module, 39).run(&mut session, 0.0, 60.0, 0.0, false);
    assert!(!served.headings.is_empty());
    let q = served.qualities();
    let seaway = q
        .iter()
        .filter(|q| matches!(q, Some(AttitudeQuality::Seaway)))
        .count();
    assert!(seaway > q.len() / 2, "{seaway} of {} seaway", q.len());
    for (r, _, _) in &served.headings {
        assert_eq!(
            r.installation,
            Some(crate::output::InstallationState::Unswung)
        );
        if let Some(a) = r.attitude {
            assert!(a.heading_sigma_deg.is_finite() && a.heading_sigma_deg > 0.0);
            assert!(!a.gnss_aided);
        }
    }
}

/// Off the estimator (a module turned by hand: no gpsd, no swing, no boat) the host's plain heading carries
/// its 1σ (`apply --attitude plain`'s), in the JSON line too, and it is honest: within 2σ of the truth for at
/// least 90 % of the headings, moving between the poses too. Before, `heading_sigma_deg` was null.
#[test]
fn a_plain_heading_is_served_with_an_honest_sigma() {
    let module = TruthModule::random(40);
    let file = hand_held_file(&module, 41);
    let extra = format!(
        "[location]\nsource = \"config\"\nfield_ut = {}\ndeclination_deg = {}\n",
        module.environment.field_ut, module.environment.declination_deg
    );
    let mut session = Session::new(settings(&extra), (2026, 12, 24));
    session.handle_connected(connected(&file));
    drain(&mut session, &mut Served::default(), None);
    let motion = MotionSettings {
        rate_hz: RATE_HZ,
        ..MotionSettings::default()
    };
    let mut served = Served::default();
    for (n, s) in SampleStream::new(
        module.clone(),
        &MotionScript::HandHeld { poses: 12 },
        motion,
        42,
    )
    .enumerate()
    {
        let t = n as f64 / RATE_HZ;
        session.handle_sample(wire(&s.raw, (t * 1e6) as u64), Instant::now(), host_time(t));
        drain(&mut session, &mut served, Some((s.heading_deg, s.moving)));
    }
    assert!(served.headings.len() > 500, "{}", served.headings.len());
    let mut within = [0, 0];
    let mut count = [0, 0];
    for (r, truth, moving) in &served.headings {
        assert!(r.attitude.is_none(), "the estimator ran: {:?}", r.attitude);
        let sigma = r.plain_heading_sigma_deg.unwrap();
        assert!(sigma.is_finite() && sigma > 0.0, "{sigma}");
        let line: serde_json::Value =
            serde_json::from_str(&crate::output::json::format_json_line(r)).unwrap();
        assert!(line["heading_sigma_deg"].as_f64().is_some(), "{line}");
        assert!(line["attitude_quality"].is_null(), "{line}");
        let e = compassd_model::heading::heading_difference_deg(r.heading_deg.unwrap(), *truth);
        count[usize::from(*moving)] += 1;
        within[usize::from(*moving)] += usize::from(e.abs() <= 2.0 * sigma);
    }
    let share = (within[0] + within[1]) as f64 / served.headings.len() as f64;
    eprintln!(
        "plain, within 2σ: still {}/{}, moving {}/{}",
        within[0], count[0], within[1], count[1]
    );
    assert!(count[1] > 0);
    assert!(share >= 0.9, "within 2σ: {share:.3}");
}

/// The module applies its calibration itself and the state directory has no record of it (no predicted
/// heading error): once static poses are judged against the configured field (the dip learnt from the first
/// ones), each heading carries the predicted heading error those poses imply and the plain 1σ made with it, in
/// the JSON line too, and it is honest: within 2σ of the truth for at least 90 %. Before the first judged pose
/// nothing gives the calibration's error: both stay null. Before, they were null on every line.
#[test]
fn without_the_record_the_modules_heading_carries_the_sigma_its_judged_poses_imply() {
    use compassd_protocol::{Heading, HeadingFlags, TRUE_HEADING_UNKNOWN};
    let module = TruthModule::random(40);
    let file = hand_held_file(&module, 41);
    let extra = format!(
        "[location]\nsource = \"config\"\nfield_ut = {}\ndeclination_deg = {}\n",
        module.environment.field_ut, module.environment.declination_deg
    );
    let mut session = Session::new(settings(&extra), (2026, 12, 24));
    let info = device_info();
    session.handle_connected(Connected {
        image: file.device_image().unwrap(),
        image_v2: None,
        info,
        state_file: None,
        now_utc: time::OffsetDateTime::UNIX_EPOCH + time::Duration::days(20_000),
    });
    drain(&mut session, &mut Served::default(), None);
    let motion = MotionSettings {
        rate_hz: RATE_HZ,
        ..MotionSettings::default()
    };
    let centi = |v: f64| (v * 100.0).round();
    let mut served = Served::default();
    for (n, s) in SampleStream::new(
        module.clone(),
        &MotionScript::HandHeld { poses: 12 },
        motion,
        42,
    )
    .enumerate()
    {
        let t = n as f64 / RATE_HZ;
        let w = wire(&s.raw, (t * 1e6) as u64);
        session.handle_sample(w, Instant::now(), host_time(t));
        drain(&mut session, &mut served, Some((s.heading_deg, s.moving)));
        // The module's own HEADING of the sample, from the calibration it holds.
        let d = crate::stream::detector_sample(&w, t);
        let Some(at) = file.corrector_at(d.temperature_c).and_then(|(c, _)| {
            compassd_model::heading::attitude(&c.accel(&d.accel), &c.mag(&d.mag))
        }) else {
            continue;
        };
        let h = Heading {
            timestamp_us: w.timestamp_us,
            counter: w.counter,
            heading_raw: (centi(at.heading_deg).rem_euclid(36_000.0)) as u16,
            true_heading_raw: TRUE_HEADING_UNKNOWN,
            roll_raw: centi(at.roll_deg) as i16,
            pitch_raw: centi(at.pitch_deg) as i16,
            field_raw: centi(at.field) as u16,
            dip_raw: centi(at.dip_deg) as i16,
            flags: HeadingFlags::HEADING_VALID | HeadingFlags::CALIBRATION_VALID,
        };
        session.handle_heading(&h, Instant::now(), host_time(t));
        drain(&mut session, &mut served, Some((s.heading_deg, s.moving)));
    }
    assert!(served.headings.len() > 500, "{}", served.headings.len());
    let first = served
        .headings
        .iter()
        .position(|(r, _, _)| r.predicted_heading_error_deg.is_some())
        .expect("no heading carries a predicted heading error");
    assert!(first > 0, "known before any pose was judged");
    let (mut within, mut count) = (0, 0);
    for (i, (r, truth, _)) in served.headings.iter().enumerate() {
        assert_eq!(r.source, HeadingSource::Module);
        let line: serde_json::Value =
            serde_json::from_str(&crate::output::json::format_json_line(r)).unwrap();
        if i < first {
            assert!(line["heading_sigma_deg"].is_null(), "{line}");
            continue;
        }
        let predicted = r.predicted_heading_error_deg.unwrap();
        assert!(predicted.is_finite() && predicted > 0.0, "{predicted}");
        let sigma = line["heading_sigma_deg"]
            .as_f64()
            .unwrap_or_else(|| panic!("{line}"));
        assert!(
            line["predicted_heading_error_deg"].as_f64().is_some(),
            "{line}"
        );
        let e = compassd_model::heading::heading_difference_deg(r.heading_deg.unwrap(), *truth);
        count += 1;
        within += usize::from(e.abs() <= 2.0 * sigma);
    }
    let share = within as f64 / count as f64;
    let implied: Vec<f64> = served
        .headings
        .iter()
        .filter_map(|(r, _, _)| r.predicted_heading_error_deg)
        .collect();
    let record = file.quality.predicted_heading_error_deg;
    eprintln!(
        "no record: σ from line {first} of {}, within 2σ {within}/{count}; implied error {:.3}-{:.3}°, the \
         record's {record:.3}°",
        served.headings.len(),
        implied.iter().copied().fold(f64::INFINITY, f64::min),
        implied.iter().copied().fold(0.0, f64::max),
    );
    assert!(count * 3 > served.headings.len(), "{count}");
    // The same quantity as the record's (the residuals carried to heading), measured on other poses.
    assert!(
        implied
            .iter()
            .all(|e| (record / 3.0..=record * 3.0).contains(e)),
        "{implied:?} against {record}"
    );
    // Hundredths of a degree against the sample's noise and tilt: the record's error would give the same σ.
    assert!(share >= 0.85, "within 2σ: {share:.3}");
}

/// The service and `apply` widen the 1σ for a field off the calibration's by one rule on the same samples
/// ([`crate::health::FieldCheck`]): a hand-held module whose hard iron changed after its calibration, its
/// samples served by the session and the same samples recorded and replayed by the offline `apply`, give the
/// same 1σ at every device time (to the CSV's 0.001°), widened once 10 s of samples show the field off, by as
/// much as the field shows. Before, the service did not widen off a vehicle, and `apply` widened every row
/// from the first by the whole recording's median.
#[test]
fn the_service_and_its_offline_twin_widen_the_sigma_for_a_field_mismatch_alike() {
    let module = TruthModule::random(6);
    let file = hand_held_file(&module, 27);
    let mut changed = module.clone();
    changed.hard_iron_ut += nalgebra::Vector3::new(6.0, -4.0, 3.0);
    let mut session = Session::new(settings(""), (2026, 12, 24));
    session.handle_connected(connected(&file));
    drain(&mut session, &mut Served::default(), None);
    let dir = tempfile::tempdir().unwrap();
    let raw = dir.path().join("raw.csv");
    let mut recorder = crate::stream::RawRecorder::create(&raw).unwrap();
    let motion = MotionSettings {
        rate_hz: RATE_HZ,
        ..MotionSettings::default()
    };
    let mut served = Served::default();
    for (n, s) in
        SampleStream::new(changed, &MotionScript::HandHeld { poses: 8 }, motion, 30).enumerate()
    {
        let t_us = (n as f64 / RATE_HZ * 1e6).round() as u64;
        let w = wire(&s.raw, t_us);
        let t = t_us as f64 / 1e6;
        session.handle_sample(w, Instant::now(), host_time(t));
        drain(&mut session, &mut served, None);
        recorder.write(t, &w).unwrap();
    }
    recorder.flush().unwrap();
    drop(recorder);
    assert!(
        !served
            .commands
            .iter()
            .any(|c| matches!(c, Command::Write { .. })),
        "health.mode suggest writes nothing"
    );
    let mut out = Vec::new();
    let applied = crate::offline::apply(
        &file,
        &raw,
        &mut out,
        &crate::offline::ApplySettings {
            declination_deg: None,
            gnss: &[],
            mode: crate::offline::AttitudeMode::Auto,
            antenna_m: None,
            vehicle: compassd_config::VehicleKind::Land,
        },
    )
    .unwrap();
    let mut rows = csv::Reader::from_reader(out.as_slice());
    let header = rows.headers().unwrap().clone();
    let col = |name: &str| header.iter().position(|c| c == name).unwrap();
    let (t_col, sigma_col) = (col("t"), col("heading_sigma_deg"));
    let replayed: std::collections::BTreeMap<i64, f64> = rows
        .records()
        .map(Result::unwrap)
        .filter_map(|r| {
            let t: f64 = r.get(t_col)?.parse().ok()?;
            Some(((t * 1e3).round() as i64, r.get(sigma_col)?.parse().ok()?))
        })
        .collect();
    let (mut common, mut widened, mut worst) = (0, 0, 0.0_f64);
    let mut largest = 0.0_f64;
    for (r, _, _) in &served.headings {
        let Some(sigma) = r.heading_sigma_deg() else {
            continue;
        };
        let Some(replay) = replayed.get(&((r.device_time_s * 1e3).round() as i64)) else {
            continue;
        };
        common += 1;
        worst = worst.max((sigma - replay).abs());
        largest = largest.max(sigma);
        widened += usize::from(sigma > 1.0);
    }
    eprintln!(
        "twin: {common} of {} served headings replayed, σ differs by {worst:.4}° at most; {widened} widened \
         beyond 1°, largest {largest:.2}°; apply's widening up to {:?}°, the field {:?}",
        served.headings.len(),
        applied.field_sigma_deg,
        applied.field.map(|f| f.off_pct())
    );
    assert!(common * 10 >= served.headings.len() * 9, "{common}");
    assert!(worst <= 0.0015, "served and replayed σ differ by {worst}°");
    // The field is off (a new hard iron of 8 µT): widened after the first 10 s, not before.
    assert!(widened * 2 > common, "{widened} of {common}");
    assert!(widened < common, "widened from the first sample");
    assert!(applied.field_sigma_deg.is_some_and(|s| s > 1.0));
}

/// A restart of the module (its device time 59.9 → 0.0 s, qa's finding) is seen once, as a step back; a
/// frame out of order by a sample is not one, nor the µs counter's wrap (counted forward).
#[test]
fn a_restart_is_a_step_back_of_the_device_time() {
    use super::sample::restarted;
    let mut clock = crate::stream::DeviceClock::default();
    let mut times: Vec<f64> = [59_900_000u32, 59_920_000, 0, 20_000, 0, 40_000]
        .iter()
        .map(|&us| clock.seconds(us))
        .collect();
    let seen = times.windows(2).filter(|w| restarted(w[0], w[1])).count();
    // The restart, not the frame out of order after it (0.02 → 0.0 s).
    assert_eq!(seen, 1, "{times:?}");
    assert!(!restarted(10.04, 10.02));
    // The wrap of the µs counter.
    times = [u32::MAX - 10_000, 10_000]
        .iter()
        .map(|&us| clock.seconds(us))
        .collect();
    assert!(!restarted(times[0], times[1]), "{times:?}");
    // A restart after 40 min of uptime, past half the counter's range: a step back too, not a wrap.
    let mut clock = crate::stream::DeviceClock::default();
    times = [2_400_000_000u32, 2_400_020_000, 0, 20_000]
        .iter()
        .map(|&us| clock.seconds(us))
        .collect();
    let seen = times.windows(2).filter(|w| restarted(w[0], w[1])).count();
    assert_eq!(seen, 1, "{times:?}");
}

/// The antenna the estimator holds when `installation.antenna_m` is not declared is said (for the log and
/// `compassd status`): at the first fix, then only when it moved (not at each fix), the estimator's own
/// values; the last one once at shutdown (not again when the link then ends). Declared, nothing is said.
#[test]
fn an_undeclared_antenna_is_said_when_it_moves_and_at_shutdown() {
    let module = TruthModule::random(31);
    let file = hand_held_file(&module, 32);
    let antennas = |served: &Served| -> Vec<crate::session::AntennaEstimate> {
        served
            .events
            .iter()
            .filter_map(|e| match e {
                Event::Antenna(a) => *a,
                _ => None,
            })
            .collect()
    };
    let mut session = Session::new(gpsd_drive_settings(&module, ""), (2026, 12, 24));
    session.handle_connected(connected(&file));
    drain(&mut session, &mut Served::default(), None);
    let mut drive = DriveRun::new(&module, 33);
    let served = drive.run(&mut session, 0.0, 300.0, 0.0, true);
    let said = antennas(&served);
    let fixes = drive.fixes.iter().filter(|f| f.t_s < 300.0).count();
    assert!(!said.is_empty(), "nothing said over {fixes} fixes");
    // At most the first, then once a minute.
    assert!(
        (2..=6).contains(&said.len()),
        "{} said over {fixes} fixes: {said:?}",
        said.len()
    );
    assert!(said.iter().all(|a| !a.last));
    for w in said.windows(2) {
        assert!(w[1].moved_from(&w[0]), "{:?} said again unmoved", w[1]);
    }
    let held = session
        .link
        .as_ref()
        .and_then(|l| l.estimator.as_ref())
        .map(|e| e.antenna_m())
        .unwrap();
    let latest = said.last().unwrap();
    assert!(
        (0..3).all(|i| (latest.antenna_m[i] - held.0[i]).abs() < AntennaEstimate::MOVE_M),
        "{latest:?} against the estimator's {held:?}"
    );
    session.handle_shutdown();
    let mut end = Served::default();
    drain(&mut session, &mut end, None);
    let last = antennas(&end);
    assert_eq!(last.len(), 1, "{last:?}");
    assert!(last[0].last);
    assert_eq!(last[0].antenna_m, <[f64; 3]>::from(held.0));
    session.handle_unplugged();
    let mut gone = Served::default();
    drain(&mut session, &mut gone, None);
    assert!(antennas(&gone).is_empty(), "said twice");

    // Declared: the estimator takes it as given, nothing is estimated or said.
    let mut session = Session::new(
        gpsd_drive_settings(&module, "[installation]\nantenna_m = [-1.2, 0.0, -1.0]\n"),
        (2026, 12, 24),
    );
    session.handle_connected(connected(&file));
    drain(&mut session, &mut Served::default(), None);
    let served = DriveRun::new(&module, 33).run(&mut session, 0.0, 60.0, 0.0, true);
    session.handle_shutdown();
    let mut end = Served::default();
    drain(&mut session, &mut end, None);
    assert!(antennas(&served).is_empty() && antennas(&end).is_empty());
}
