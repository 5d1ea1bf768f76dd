//! A user's first hour, as the `compassd` binary meets it: the files and flags that were taken silently or
//! given the wrong exit class (helper "qa", 2026-12-24). Each case is the command line, its exit code and what
//! the message must name; the offline commands write nothing when they refuse.

use std::ffi::OsString;
use std::path::{Path, PathBuf};

fn exit_of(args: &[OsString]) -> (Option<i32>, String) {
    let out = std::process::Command::new(crate::process::compassd_bin())
        .args(args)
        .env_remove("JOURNAL_STREAM")
        .stdin(std::process::Stdio::null())
        .output()
        .unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn bad_files_and_flags_get_their_class_and_name_what_to_fix() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let raw = examples().join("handheld.csv");
    let cal = handheld_calibration(d);
    let o = |s: &str| OsString::from(s);
    let p = |p: &Path| p.as_os_str().to_owned();
    let write = |name: &str, text: &str| {
        let path = d.join(name);
        std::fs::write(&path, text).unwrap();
        path
    };
    let header = "t,speed_mps,track_deg,climb_mps\n";
    // handheld.csv spans 0-177 s; these fixes are 1000 s later (another drive's, or another clock's).
    let far = write(
        "far-gnss.csv",
        &format!("{header}1000.0,5.0,90.0,0.0\n1000.2,5.0,90.0,0.0\n"),
    );
    let nan = write(
        "nan-gnss.csv",
        &format!("{header}1.0,5.0,90.0,0.0\n1.2,NaN,90.0,0.0\n"),
    );
    let good = write(
        "gnss.csv",
        &format!("{header}1.0,5.0,90.0,0.0\n1.2,5.0,90.0,0.0\n"),
    );
    let module = write("module.toml", "hard_iron_ut = [1.0, 2.0, 3.0]\n");
    let header_only = write(
        "header-only.csv",
        "t,ax,ay,az,mx_set,my_set,mz_set,mx_reset,my_reset,mz_reset,temperature_c\n",
    );
    let bad_mount = write("mount.toml", "[installation]\nmount = \"Yaw91\"\n");
    let out = d.join("out.csv");
    let no_dir = d.join("no-dir");
    let apply = |extra: &[OsString]| {
        let mut v = vec![
            o("apply"),
            o("--calibration"),
            p(&cal),
            o("--input"),
            p(&raw),
            o("--output"),
            p(&out),
        ];
        v.extend_from_slice(extra);
        v
    };
    let cases: Vec<(Vec<OsString>, i32, Vec<&str>)> = vec![
        // Was 66 (a missing input): the output cannot be created.
        (
            vec![
                o("apply"),
                o("--calibration"),
                p(&cal),
                o("--input"),
                p(&raw),
                o("--output"),
                p(&no_dir.join("out.csv")),
            ],
            73,
            vec!["no-dir", "cannot create the file"],
        ),
        (
            vec![o("synth"), o("--output"), p(&no_dir.join("raw.csv"))],
            73,
            vec!["no-dir"],
        ),
        (
            vec![
                o("report"),
                o("--calibration"),
                p(&cal),
                o("--input"),
                p(&raw),
                o("--output"),
                p(&no_dir.join("report.html")),
            ],
            73,
            vec!["no-dir", "cannot write the report"],
        ),
        // Was 70 (a software error): a file that is no calibration is bad input.
        (
            vec![
                o("apply"),
                o("--calibration"),
                p(&raw),
                o("--input"),
                p(&raw),
                o("--output"),
                p(&out),
            ],
            65,
            vec!["handheld.csv", "not a valid calibration file"],
        ),
        (
            vec![
                o("apply"),
                o("--calibration"),
                p(&module),
                o("--input"),
                p(&raw),
                o("--output"),
                p(&out),
            ],
            65,
            vec!["module.toml"],
        ),
        // Was "0 rows written", exit 0, and a file with a header alone.
        (
            vec![
                o("apply"),
                o("--calibration"),
                p(&cal),
                o("--input"),
                p(&header_only),
                o("--output"),
                p(&out),
            ],
            65,
            vec![
                "header-only.csv: the recording has no rows",
                "nothing was written",
            ],
        ),
        // Said `line 3, column ...` without the file.
        (
            apply(&[o("--gnss"), p(&nan)]),
            65,
            vec!["nan-gnss.csv: line 3", "speed_mps"],
        ),
        // Was taken, exit 0, every row unaided.
        (
            apply(&[o("--gnss"), p(&far)]),
            65,
            vec![
                "far-gnss.csv",
                "(1000.0-1000.2 s) do not overlap",
                "nothing was written",
            ],
        ),
        // Were taken, exit 0.
        (
            apply(&[o("--declination-deg"), o("400")]),
            64,
            vec!["--declination-deg 400", "between -180 and 180"],
        ),
        (
            apply(&[o("--attitude"), o("plain"), o("--gnss"), p(&good)]),
            64,
            vec!["--attitude plain uses no GNSS", "--gnss would be ignored"],
        ),
        // Said ok, and the service ran it as no mount.
        (
            vec![o("config"), o("check"), p(&bad_mount)],
            78,
            vec!["mount.toml: installation.mount", "Yaw91"],
        ),
    ];
    for (args, code, parts) in &cases {
        let _ = std::fs::remove_file(&out);
        let (got, err) = exit_of(args);
        assert_eq!(got, Some(*code), "{args:?}: {err}");
        for part in parts {
            assert!(err.contains(part), "{args:?} does not say `{part}`: {err}");
        }
        assert!(!out.exists(), "{args:?} wrote {}", out.display());
    }
}

/// The command's exit code, standard output and standard error.
pub(crate) fn run_of(args: &[OsString]) -> (Option<i32>, String, String) {
    let out = std::process::Command::new(crate::process::compassd_bin())
        .args(args)
        .env_remove("JOURNAL_STREAM")
        .stdin(std::process::Stdio::null())
        .output()
        .unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// `compassd ARGS`, which must exit 0: its standard output and standard error.
fn run_ok(args: &[OsString]) -> (String, String) {
    let (code, out, err) = run_of(args);
    assert_eq!(code, Some(0), "{args:?}: {err}");
    (out, err)
}

fn os(s: &str) -> OsString {
    OsString::from(s)
}

fn path(p: &Path) -> OsString {
    p.as_os_str().to_owned()
}

/// The shipped examples.
fn examples() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples")
}

/// `compassd calibrate --input RECORDING --field-ut 50 --output CAL`: the calibration.
fn calibrated(recording: &Path, cal: &Path) -> PathBuf {
    run_ok(&[
        os("calibrate"),
        os("--input"),
        path(recording),
        os("--field-ut"),
        os("50"),
        os("--output"),
        path(cal),
    ]);
    cal.to_path_buf()
}

/// The shipped hand-held recording calibrated against 50 µT, as `dir/cal.toml`.
fn handheld_calibration(dir: &Path) -> PathBuf {
    calibrated(&examples().join("handheld.csv"), &dir.join("cal.toml"))
}

/// A module of `seed` on the bench (`synth --module-out`) and its calibration against 50 µT, in `dir`:
/// (the module's errors, the calibration).
fn bench_calibration(dir: &Path, seed: &str) -> (PathBuf, PathBuf) {
    let (module, bench) = (dir.join("m.toml"), dir.join("b.csv"));
    run_ok(&[
        os("synth"),
        os("--seed"),
        os(seed),
        os("--output"),
        path(&bench),
        os("--module-out"),
        path(&module),
    ]);
    (module, calibrated(&bench, &dir.join("c.toml")))
}

/// `synth --script SCRIPT --seed SEED --module MODULE --output OUT` with `extra` flags: OUT.
fn synthesised(script: &str, seed: &str, module: &Path, out: &Path, extra: &[OsString]) -> PathBuf {
    let mut args = vec![
        os("synth"),
        os("--script"),
        os(script),
        os("--seed"),
        os(seed),
        os("--module"),
        path(module),
        os("--output"),
        path(out),
    ];
    args.extend_from_slice(extra);
    run_ok(&args);
    out.to_path_buf()
}

/// `compassd apply --calibration CAL --input RAW --output OUT` with `extra` flags: its standard error.
fn applied(cal: &Path, raw: &Path, out: &Path, extra: &[OsString]) -> String {
    let mut args = vec![
        os("apply"),
        os("--calibration"),
        path(cal),
        os("--input"),
        path(raw),
        os("--output"),
        path(out),
    ];
    args.extend_from_slice(extra);
    run_ok(&args).1
}

/// `score` on another recording's truth, on a file with a damaged cell, and on a truth that covers only part
/// of the output (a clock step in the raw recording): helper "qa", second round. The first two were exit 70 (a
/// software error) and the cell's message named neither its column nor what it held; the third printed a score
/// of the part that matched and said nothing of the rest.
#[test]
fn score_refuses_what_it_cannot_pair_and_says_what_it_left_out() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let write = |name: &str, text: &str| {
        let path = d.join(name);
        std::fs::write(&path, text).unwrap();
        path
    };
    let header = "t,heading_deg,heading_sigma_deg\n";
    let out = write(
        "out.csv",
        &format!("{header}0.00,10.0,1.0\n0.02,10.2,1.0\n0.04,10.1,1.0\n3600.06,10.3,1.0\n3600.08,10.0,1.0\n"),
    );
    let damaged = write(
        "damaged.csv",
        &format!("{header}0.00,10.0,1.0\n0.02,1\u{14}0.2,1.0\n"),
    );
    let truth = write(
        "truth.csv",
        "t,heading_deg,roll_deg,pitch_deg,still,disturbed,moving\n0.00,10,0,0,1,0,0\n0.02,10,0,0,1,0,0\n0.04,10,0,0,1,0,0\n",
    );
    let far = write(
        "far-truth.csv",
        "t,heading_deg,roll_deg,pitch_deg,still,disturbed,moving\n100.00,10,0,0,1,0,0\n100.02,10,0,0,1,0,0\n",
    );
    let o = |s: &str| OsString::from(s);
    let p = |p: &Path| p.as_os_str().to_owned();
    let score = |h: &Path, t: &Path| vec![o("score"), o("--heading"), p(h), o("--truth"), p(t)];

    let (code, _, err) = run_of(&score(&out, &far));
    assert_eq!(code, Some(65), "{err}");
    assert!(err.contains("not from the same recording"), "{err}");

    let (code, _, err) = run_of(&score(&damaged, &truth));
    assert_eq!(code, Some(65), "{err}");
    assert!(
        err.contains("damaged.csv: line 3, column `heading_deg`: `1\\u{14}0.2` is not a number"),
        "{err}"
    );

    let (code, stdout, err) = run_of(&score(&out, &truth));
    assert_eq!(code, Some(0), "{err}");
    assert!(stdout.contains("on 3 still samples"), "{stdout}");
    assert!(
        stdout.contains("not scored: 2 of 5 rows of")
            && stdout.contains("the truth spans 0.000 … 0.040 s"),
        "{stdout}"
    );
    // All paired: nothing is said.
    let (code, stdout, err) = run_of(&score(
        &write("part.csv", &format!("{header}0.00,10.0,1.0\n")),
        &truth,
    ));
    assert_eq!(code, Some(0), "{err}");
    assert!(!stdout.contains("not scored"), "{stdout}");
}

/// A raw recording whose cell holds a byte a noisy link damaged into a control character: the message showed
/// `-137` (the character printed as nothing) and said it was not a number; it now shows the byte, and what to do.
#[test]
fn a_damaged_byte_in_a_recording_is_shown_escaped_with_what_to_do() {
    let dir = tempfile::tempdir().unwrap();
    let raw = dir.path().join("raw.csv");
    let gnss = dir.path().join("gnss.csv");
    std::fs::write(
        &raw,
        "t,ax,ay,az,mx_set,my_set,mz_set,mx_reset,my_reset,mz_reset,temperature_c\n\
         0.00,100,200,-16000,500,-13\u{14}7,300,-500,137,-300,25.0\n",
    )
    .unwrap();
    std::fs::write(
        &gnss,
        "t,speed_mps,track_deg,climb_mps\n0.0,5.\u{7}0,90.0,0.0\n",
    )
    .unwrap();
    // A line repeated (a noisy capture, an editor): said to be out of order, and now what to do about it.
    let repeated = dir.path().join("repeated-gnss.csv");
    std::fs::write(
        &repeated,
        "t,speed_mps,track_deg,climb_mps\n1.0,5.0,90.0,0.0\n1.2,5.0,90.0,0.0\n1.2,5.0,90.0,0.0\n",
    )
    .unwrap();
    let handheld = Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/handheld.csv");
    let cal = dir.path().join("handheld.toml");
    let o = |s: &str| OsString::from(s);
    let p = |p: &Path| p.as_os_str().to_owned();
    let (code, err) = exit_of(&[
        o("calibrate"),
        o("--input"),
        p(&handheld),
        o("--field-ut"),
        o("50"),
        o("--output"),
        p(&cal),
    ]);
    assert_eq!(code, Some(0), "{err}");
    let (code, err) = exit_of(&[
        o("calibrate"),
        o("--input"),
        p(&raw),
        o("--field-ut"),
        o("50"),
        o("--output"),
        p(&dir.path().join("cal.toml")),
    ]);
    assert_eq!(code, Some(65), "{err}");
    assert!(
        err.contains("line 2, column `my_set`: `-13\\u{14}7` is not a finite number; correct or remove the line"),
        "{err}"
    );
    let (code, err) = exit_of(&[
        o("apply"),
        o("--calibration"),
        p(&cal),
        o("--input"),
        p(&handheld),
        o("--output"),
        p(&dir.path().join("out.csv")),
        o("--gnss"),
        p(&gnss),
    ]);
    assert_eq!(code, Some(65), "{err}");
    assert!(
        err.contains("line 2, column `speed_mps`: `5.\\u{7}0` is not a finite number; correct or remove the line"),
        "{err}"
    );
    let (code, err) = exit_of(&[
        o("apply"),
        o("--calibration"),
        p(&cal),
        o("--input"),
        p(&handheld),
        o("--output"),
        p(&dir.path().join("out.csv")),
        o("--gnss"),
        p(&repeated),
    ]);
    assert_eq!(code, Some(65), "{err}");
    assert!(
        err.contains("repeated-gnss.csv: line 4: t = 1.2 s does not come after")
            && err.contains("(sort the file by t, or remove the line)"),
        "{err}"
    );
}

/// The simulator, as a process, with the module unplugged from `at_s` (simulation time) for a long while.
fn unplugging_simulator(dir: &Path, at_s: f64) -> (std::process::Child, std::path::PathBuf) {
    unplugging_simulator_for(dir, at_s, 600.0)
}

/// [`unplugging_simulator`] whose module is away for `away_s` (simulation time).
fn unplugging_simulator_for(
    dir: &Path,
    at_s: f64,
    away_s: f64,
) -> (std::process::Child, std::path::PathBuf) {
    let scenario = dir.join("unplug.toml");
    std::fs::write(
        &scenario,
        format!("[faults]\n[[faults.unplug]]\nat_s = {at_s}\nduration_s = {away_s}\n"),
    )
    .unwrap();
    let link = dir.join("compass0");
    let child = std::process::Command::new(crate::process::compassd_bin())
        .arg("simulate")
        .arg("--scenario")
        .arg(&scenario)
        .args(["--speed", "10", "--seed", "3", "--link"])
        .arg(&link)
        .arg("--flash")
        .arg(dir.join("flash.bin"))
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let start = std::time::Instant::now();
    while !link.exists() {
        assert!(
            start.elapsed() < std::time::Duration::from_secs(20),
            "no simulator link"
        );
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    (child, link)
}

/// An unplug during `record` was exit 70 (a software error) and during `--calibrate` said only "the link is
/// closed": both are the module unavailable (69), and say what was kept and what to do.
#[test]
fn an_unplug_while_recording_or_calibrating_is_69_and_says_what_was_kept() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let o = |s: &str| OsString::from(s);
    let p = |p: &Path| p.as_os_str().to_owned();
    // 20 s of simulation time: 2 s at 10×, well into the recording and before the calibration's end.
    let (mut sim, link) = unplugging_simulator(d, 20.0);
    let raw = d.join("rec.csv");
    let (code, err) = exit_of(&[
        o("record"),
        o("--port"),
        p(&link),
        o("--output"),
        p(&raw),
        o("--seconds"),
        o("300"),
    ]);
    let _ = sim.kill();
    let _ = sim.wait();
    assert_eq!(code, Some(69), "{err}");
    assert!(
        err.contains("the module went away after")
            && err.contains("rec.csv): plug it back in and record again")
            && err.contains("the link to the module is closed"),
        "{err}"
    );
    assert!(std::fs::read_to_string(&raw).unwrap().lines().count() > 100);

    let sub = d.join("cal");
    std::fs::create_dir(&sub).unwrap();
    let (mut sim, link) = unplugging_simulator(&sub, 20.0);
    let out = sub.join("out");
    let (code, err) = exit_of(&[
        o("--calibrate"),
        o("--port"),
        p(&link),
        o("--field-ut"),
        o("50"),
        o("--output-dir"),
        p(&out),
        o("--state-dir"),
        p(&sub.join("state")),
    ]);
    let _ = sim.kill();
    let _ = sim.wait();
    assert_eq!(code, Some(69), "{err}");
    // A module that stays away is waited for, for a stated time, then given up (helper "cli").
    assert!(
        err.contains("waiting up to 30 s for it")
            && err.contains("did not come back within 30 s; nothing was written to it, the recording so far is in")
            && err.contains("raw.csv: plug it back in and run `compassd --calibrate` again"),
        "{err}"
    );
    assert!(
        std::fs::read_to_string(out.join("raw.csv"))
            .unwrap()
            .lines()
            .count()
            > 100
    );
}

/// `apply --output FILE` created FILE before it read the input: a mistyped `--input` (missing, a truth file
/// instead of a recording) exited 66/65 and left FILE truncated to nothing, an earlier output of that name
/// lost (helper "qa2", 2026-12-25). The rows now go to `FILE.part`, renamed at the end.
#[test]
fn a_refused_apply_input_leaves_an_earlier_output_as_it_was() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let examples = examples();
    let cal = handheld_calibration(d);
    let o = |s: &str| OsString::from(s);
    let p = |p: &Path| p.as_os_str().to_owned();
    let out = d.join("heading.csv");
    let earlier = "an earlier output the user keeps\n";
    let truth = examples.join("turntable-truth.csv");
    for (input, want) in [(d.join("missing.csv"), 66), (truth, 65)] {
        std::fs::write(&out, earlier).unwrap();
        let (code, err) = exit_of(&[
            o("apply"),
            o("--calibration"),
            p(&cal),
            o("--input"),
            p(&input),
            o("--output"),
            p(&out),
        ]);
        assert_eq!(code, Some(want), "{err}");
        assert_eq!(std::fs::read_to_string(&out).unwrap(), earlier, "{err}");
        assert!(!d.join("heading.csv.part").exists());
    }
    let (code, err) = exit_of(&[
        o("apply"),
        o("--calibration"),
        p(&cal),
        o("--input"),
        p(&examples.join("turntable.csv")),
        o("--output"),
        p(&out),
    ]);
    assert_eq!(code, Some(0), "{err}");
    let text = std::fs::read_to_string(&out).unwrap();
    assert!(
        text.starts_with("t,") && text.lines().count() > 100,
        "{err}"
    );
    assert!(!d.join("heading.csv.part").exists());
}

#[test]
fn apply_says_when_the_field_is_not_the_calibrations() {
    // A bench calibration applied to the same module in a boat (the seaway's vehicle iron, never swung): its
    // plain headings were 18° off with a 1σ of 2.6° and nothing said (qa2, seed 75; 35 % within 2σ). The field's
    // magnitude shows it, and now widens the 1σ (100 %); the bench's own recording does not warn.
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (module, cal) = bench_calibration(d, "75");
    let sea = synthesised(
        "seaway",
        "75",
        &module,
        &d.join("s.csv"),
        &[os("--duration-s"), os("30")],
    );
    let err = applied(&cal, &sea, &d.join("h.csv"), &[]);
    assert!(
        err.contains("the calibration's 50.0 µT")
            && err.contains("iron the calibration does not correct"),
        "{err}"
    );
    // Every heading's 1σ says it once 10 s of rows show the field off, as the service's would on the same
    // samples (seed 75: 24°; its error 18° RMS).
    let text = std::fs::read_to_string(d.join("h.csv")).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| header.iter().position(|c| *c == name).unwrap();
    let (t_col, sigma_col) = (col("t"), col("heading_sigma_deg"));
    let rows: Vec<(f64, f64)> = lines
        .filter_map(|l| {
            let v: Vec<&str> = l.split(',').collect();
            Some((v.get(t_col)?.parse().ok()?, v.get(sigma_col)?.parse().ok()?))
        })
        .collect();
    let t0 = rows.first().map_or(0.0, |r| r.0);
    let sigmas: Vec<f64> = rows
        .iter()
        .filter(|(t, _)| t - t0 >= compassd_core::health::UNSWUNG_WINDOW_S)
        .map(|r| r.1)
        .collect();
    assert!(
        sigmas.len() > 1000 && sigmas.iter().all(|&s| s >= 10.0),
        "{:?}",
        &sigmas[..5.min(sigmas.len())]
    );
    let err = applied(&cal, &d.join("b.csv"), &d.join("b-h.csv"), &[]);
    assert!(!err.contains("warning"), "{err}");
}

/// A 2 s unplug during `--calibrate` (the `faults` scenario's) gave up at once, "plug it back in", though the
/// module came back: it is waited for (30 s, said), the stream resumes with the poses kept, and the
/// calibration ends as without the unplug (helper "cli", 2026-12-25).
#[test]
fn a_short_unplug_while_calibrating_is_waited_for_and_resumed() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let o = |s: &str| OsString::from(s);
    let p = |p: &Path| p.as_os_str().to_owned();
    let (mut sim, link) = unplugging_simulator_for(d, 20.0, 2.0);
    let out = d.join("out");
    let (code, err) = exit_of(&[
        o("--calibrate"),
        o("--port"),
        p(&link),
        o("--field-ut"),
        o("50"),
        o("--dry-run"),
        o("--output-dir"),
        p(&out),
        o("--state-dir"),
        p(&d.join("state")),
    ]);
    let _ = sim.kill();
    let _ = sim.wait();
    assert_eq!(code, Some(0), "{err}");
    assert!(
        err.contains("plug it back in; waiting up to 30 s for it (the poses so far are kept)")
            && err.contains("the module is back: resuming at"),
        "{err}"
    );
    // One recording, its time going on across the unplug.
    let text = std::fs::read_to_string(out.join("raw.csv")).unwrap();
    let times: Vec<f64> = text
        .lines()
        .skip(1)
        .filter_map(|l| l.split(',').next()?.parse().ok())
        .collect();
    assert!(times.windows(2).all(|w| w[1] > w[0]));
    assert!(
        times.windows(2).any(|w| w[1] - w[0] > 1.0),
        "no gap in the recording"
    );
}

/// A module that reboots by itself during `--calibrate` (the `faults` scenario's, at 60 s) restarted the device
/// clock mid-recording: raw.csv went from 59.99 s back to 0 s, the HTML report could not be written and
/// `compassd calibrate --input` refused the file (reviewer qa5, 2026-12-25). The recording's time goes on
/// across the reboot (said), the report is written, and the recording calibrates offline.
#[test]
fn a_reboot_while_calibrating_keeps_the_recordings_time_going_on() {
    // A module that streams at power-up, and one that does not (its STATUS says it restarted).
    for autostart in [true, false] {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        let o = |s: &str| OsString::from(s);
        let p = |p: &Path| p.as_os_str().to_owned();
        let scenario = d.join("reboot.toml");
        std::fs::write(
            &scenario,
            format!(
                "[device]\nautostart = {autostart}\n[faults]\n[[faults.reboot]]\nat_s = 20.0\noff_s = 0.2\n"
            ),
        )
        .unwrap();
        let out = d.join("out");
        let (code, err) = exit_of(&[
            o("--calibrate"),
            o("--simulator"),
            o("--sim-scenario"),
            p(&scenario),
            o("--sim-speed"),
            o("20"),
            o("--field-ut"),
            o("50"),
            o("--dry-run"),
            o("--output-dir"),
            p(&out),
            o("--state-dir"),
            p(&d.join("state")),
        ]);
        assert_eq!(code, Some(0), "autostart {autostart}: {err}");
        assert!(
            err.contains("the module restarted (its clock went back to")
                && err.contains("the recording's time goes on from"),
            "autostart {autostart}: {err}"
        );
        assert!(!err.contains("could not be written"), "{err}");
        assert!(out.join("report.html").exists());
        let text = std::fs::read_to_string(out.join("raw.csv")).unwrap();
        let times: Vec<f64> = text
            .lines()
            .skip(1)
            .filter_map(|l| l.split(',').next()?.parse().ok())
            .collect();
        assert!(times.windows(2).all(|w| w[1] > w[0]));
        assert!(
            times.last().is_some_and(|&t| t > 21.0),
            "{:?}",
            times.last()
        );
        let (code, err) = exit_of(&[
            o("calibrate"),
            o("--input"),
            p(&out.join("raw.csv")),
            o("--field-ut"),
            o("50"),
            o("--output"),
            p(&d.join("offline.toml")),
        ]);
        assert_eq!(code, Some(0), "autostart {autostart}: {err}");
    }
}

/// The third first-hour user's findings (helper "cli", 2026-12-25): `swing` on a hand-held recording
/// proposed a mount; `score --heading` given a raw recording said only "no heading_deg column"; `score`
/// against another recording's truth on the same time base scored it (exit 0); `apply` said nothing of a
/// GNSS gap. Each now says what it is, with the class of bad data (65) where it refuses.
#[test]
fn a_hand_held_swing_a_raw_heading_another_truth_and_a_gnss_gap_are_said() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let examples = examples();
    let o = |s: &str| OsString::from(s);
    let p = |p: &Path| p.as_os_str().to_owned();
    let handheld = examples.join("handheld.csv");
    let cal = handheld_calibration(d);
    // 1. A hand-held recording is no drive.
    let (code, err) = exit_of(&[
        o("swing"),
        o("--input"),
        p(&handheld),
        o("--calibration"),
        p(&cal),
        o("--field-ut"),
        o("50"),
        o("--dip-deg"),
        o("60"),
        o("--output"),
        p(&d.join("swung.toml")),
    ]);
    assert_eq!(code, Some(65), "{err}");
    assert!(
        err.contains("not a vehicle's drive") && err.contains("`compassd calibrate --input`"),
        "{err}"
    );
    // It proposed `--mount roll=-37.9,pitch=5,yaw=-1.7` (exit 64).
    assert!(!err.contains("--mount") && !err.contains("roll="), "{err}");
    assert!(!d.join("swung.toml").exists());
    // 2. Two hand-held recordings of one module on the same time base, each with its truth.
    for seed in [1, 2] {
        let (code, err) = exit_of(&[
            o("synth"),
            o("--seed"),
            o(&seed.to_string()),
            o("--module"),
            p(&examples.join("handheld-module.toml")),
            o("--output"),
            p(&d.join(format!("raw{seed}.csv"))),
            o("--truth"),
            p(&d.join(format!("truth{seed}.csv"))),
        ]);
        assert_eq!(code, Some(0), "{err}");
    }
    let heading = d.join("heading1.csv");
    let (code, err) = exit_of(&[
        o("apply"),
        o("--calibration"),
        p(&cal),
        o("--input"),
        p(&d.join("raw1.csv")),
        o("--output"),
        p(&heading),
    ]);
    assert_eq!(code, Some(0), "{err}");
    let score = |h: &Path, truth: &str| {
        run_of(&[
            o("score"),
            o("--heading"),
            p(h),
            o("--truth"),
            p(&d.join(truth)),
        ])
    };
    let (code, out, err) = score(&heading, "truth1.csv");
    assert_eq!(code, Some(0), "{err}");
    assert!(out.contains("heading error on"), "{out}");
    let (code, out, err) = score(&heading, "truth2.csv");
    assert_eq!(code, Some(65), "{out}{err}");
    assert!(
        err.contains("truth2.csv: not this recording's truth") && out.is_empty(),
        "{out}{err}"
    );
    // 3. A raw recording where apply's output belongs.
    let (code, _, err) = score(&d.join("raw1.csv"), "truth1.csv");
    assert_eq!(code, Some(65), "{err}");
    assert!(
        err.contains("raw1.csv: a raw recording")
            && err.contains("wants `compassd apply`'s output")
            && err.contains("--input ")
            && err.contains("then `compassd score --heading applied.csv --truth "),
        "{err}"
    );
    // 4. The example drive's GNSS with 120 s taken out.
    let gnss = std::fs::read_to_string(examples.join("drive-gnss.csv")).unwrap();
    let cut: String = gnss
        .lines()
        .enumerate()
        .filter(|(i, l)| {
            *i == 0
                || l.split(',')
                    .next()
                    .and_then(|t| t.parse::<f64>().ok())
                    .is_some_and(|t| !(60.0..180.0).contains(&t))
        })
        .map(|(_, l)| format!("{l}\n"))
        .collect();
    let gap = d.join("gap-gnss.csv");
    std::fs::write(&gap, cut).unwrap();
    let (code, err) = exit_of(&[
        o("apply"),
        o("--calibration"),
        p(&cal),
        o("--input"),
        p(&examples.join("drive.csv")),
        o("--gnss"),
        p(&gap),
        o("--output"),
        p(&d.join("gap-heading.csv")),
    ]);
    assert_eq!(code, Some(0), "{err}");
    let notes: Vec<&str> = err.lines().filter(|l| l.contains("no GNSS fix")).collect();
    assert_eq!(notes.len(), 1, "{err}");
    assert!(
        notes[0].contains(
            "from t = 59.8 s for 120.2 s (to 180.0 s): the rows in it are served without GNSS"
        ),
        "{err}"
    );
}

#[test]
fn apply_says_when_the_gnss_course_disagrees_with_the_heading() {
    // A module turned 90° in its mount, swung on stops as `None` (the stops cannot tell a yaw): `apply --gnss`
    // served it 90° off, the rows said `course_mismatch` in their quality column and stderr said nothing
    // (helper qa3, seed 81: 9641 of 15353 rows). The same drive's GNSS with its course turned 90° is that case;
    // the course as recorded does not warn.
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let seed = "89";
    let (module, cal) = bench_calibration(d, seed);
    let (gnss, turned) = (d.join("g.csv"), d.join("g90.csv"));
    let poses = [os("--poses"), os("40")];
    let swing = synthesised("vehicle", seed, &module, &d.join("s.csv"), &poses);
    let mut extra = poses.to_vec();
    extra.extend([os("--duration-s"), os("150"), os("--gnss"), path(&gnss)]);
    let drive = synthesised("drive", seed, &module, &d.join("d.csv"), &extra);
    let installed = d.join("i.toml");
    run_ok(&[
        os("swing"),
        os("--input"),
        path(&swing),
        os("--calibration"),
        path(&cal),
        os("--field-ut"),
        os("50"),
        os("--dip-deg"),
        os("60"),
        os("--output"),
        path(&installed),
    ]);
    let text = std::fs::read_to_string(&gnss).unwrap();
    let mut rows = text.lines();
    let mut out = format!("{}\n", rows.next().unwrap());
    for row in rows {
        let mut cells: Vec<String> = row.split(',').map(str::to_owned).collect();
        if let Ok(track) = cells[2].parse::<f64>() {
            cells[2] = format!("{:.2}", (track + 90.0).rem_euclid(360.0));
        }
        out.push_str(&cells.join(","));
        out.push('\n');
    }
    std::fs::write(&turned, out).unwrap();
    let apply =
        |g: &Path, h: &str| applied(&installed, &drive, &d.join(h), &[os("--gnss"), path(g)]);
    let err = apply(&turned, "h90.csv");
    let said = err
        .lines()
        .find(|l| l.contains("rows are course_mismatch"))
        .unwrap_or_else(|| panic!("{err}"));
    let rows_said: u64 = said
        .trim_start_matches("warning: ")
        .split(' ')
        .next()
        .unwrap()
        .parse()
        .unwrap();
    let written = std::fs::read_to_string(d.join("h90.csv")).unwrap();
    assert_eq!(
        rows_said,
        written.matches(",course_mismatch,").count() as u64,
        "{said}"
    );
    assert!(rows_said > 1000 && said.contains("--mount"), "{said}");
    let err = apply(&gnss, "h.csv");
    assert!(!err.contains("course_mismatch"), "{err}");
}

/// `score` on a drive printed the still samples twice (`RMS, max, mean`, then `RMS, p95, max` from the moving
/// score): once now, with all four, beside the moving line.
#[test]
fn score_prints_the_still_samples_once() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let examples = examples();
    let cal = handheld_calibration(d);
    let heading = d.join("h.csv");
    applied(
        &cal,
        &examples.join("drive.csv"),
        &heading,
        &[os("--gnss"), path(&examples.join("drive-gnss.csv"))],
    );
    let (out, _) = run_ok(&[
        os("score"),
        os("--heading"),
        path(&heading),
        os("--truth"),
        path(&examples.join("drive-truth.csv")),
    ]);
    let still: Vec<&str> = out
        .lines()
        .filter(|l| l.starts_with("heading error on") && l.contains(" still samples"))
        .collect();
    assert_eq!(still.len(), 1, "{out}");
    assert!(
        still[0].contains("RMS ")
            && still[0].contains("p95 ")
            && still[0].contains("max ")
            && still[0].contains("mean "),
        "{out}"
    );
    assert_eq!(
        out.lines()
            .filter(|l| l.starts_with("heading error on") && l.contains(" moving samples"))
            .count(),
        1,
        "{out}"
    );
}

/// A declared boat could not be reproduced offline: `apply` had no `--vehicle`, though the service's
/// `installation.vehicle = "boat"` serves the marine model from the first sample (helper "tilt", 2026-12-25).
/// A synth seaway, neither swung nor GNSS-aided: declared a boat, every row's quality is the marine model's;
/// as land (the default), the first rows are not.
#[test]
fn apply_vehicle_boat_serves_the_marine_model_from_the_first_sample() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (module, cal) = bench_calibration(d, "76");
    let sea = synthesised(
        "seaway",
        "76",
        &module,
        &d.join("s.csv"),
        &[os("--duration-s"), os("30")],
    );
    let qualities = |vehicle: Option<&str>| -> Vec<String> {
        let out = d.join(format!("h-{}.csv", vehicle.unwrap_or("default")));
        let extra: Vec<OsString> = vehicle
            .map(|v| vec![os("--vehicle"), os(v)])
            .unwrap_or_default();
        applied(&cal, &sea, &out, &extra);
        let text = std::fs::read_to_string(&out).unwrap();
        let mut lines = text.lines();
        let col = lines
            .next()
            .unwrap()
            .split(',')
            .position(|c| c == "attitude_quality")
            .unwrap();
        lines
            .filter_map(|l| l.split(',').nth(col).map(String::from))
            .collect()
    };
    let boat = qualities(Some("boat"));
    assert!(boat.len() > 1000, "{} rows", boat.len());
    assert!(
        boat.iter().all(|q| q == "seaway"),
        "{:?}",
        boat.iter().find(|q| *q != "seaway")
    );
    for land in [qualities(None), qualities(Some("land"))] {
        assert_eq!(land.len(), boat.len());
        assert_ne!(land[0], "seaway", "land is not a declared boat");
    }
}
