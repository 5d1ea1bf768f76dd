//! A user's first hour, as the `compassd` binary meets it: the files and flags that were taken silently or
//! given the wrong exit class (helper "qa", 2026-12-24). Each case is the command line, its exit code and what
//! the message must name; the offline commands write nothing when they refuse.

use std::ffi::OsString;
use std::path::Path;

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
    let raw = Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/handheld.csv");
    let cal = d.join("cal.toml");
    let o = |s: &str| OsString::from(s);
    let p = |p: &Path| p.as_os_str().to_owned();
    let (code, err) = exit_of(&[
        o("calibrate"),
        o("--input"),
        p(&raw),
        o("--field-ut"),
        o("50"),
        o("--output"),
        p(&cal),
    ]);
    assert_eq!(code, Some(0), "{err}");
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
