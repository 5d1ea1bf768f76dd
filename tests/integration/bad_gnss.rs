//! Issue 28 item 6: bad GNSS input stays refused. A GNSS recording with one bad row (out of order, a repeated
//! time, NaN, an implausible speed, track or climb) given to the `compassd` binary's `apply --gnss`: it exits
//! 65 naming that row's line, and writes nothing; the same file without the bad row is applied.

use std::path::Path;
use std::process::Command;

use crate::process::compassd_bin;

fn compassd(args: &[&str]) -> std::process::Output {
    Command::new(compassd_bin()).args(args).output().unwrap()
}

#[test]
fn apply_refuses_a_bad_gnss_row_naming_its_line_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let p = |name: &str| dir.path().join(name).display().to_string();
    let ok = |out: std::process::Output, what: &str| {
        assert!(
            out.status.success(),
            "{what}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    };
    ok(
        compassd(&[
            "synth",
            "--script",
            "drive",
            "--seed",
            "5",
            "--duration-s",
            "60",
            "--output",
            &p("drive.csv"),
            "--gnss",
            &p("gnss.csv"),
            "--module-out",
            &p("installed.toml"),
        ]),
        "synth drive",
    );
    ok(
        compassd(&[
            "synth",
            "--script",
            "hand-held",
            "--module",
            &p("installed.toml"),
            "--seed",
            "3",
            "--output",
            &p("hand.csv"),
        ]),
        "synth hand-held",
    );
    ok(
        compassd(&[
            "calibrate",
            "--input",
            &p("hand.csv"),
            "--field-ut",
            "50",
            "--output",
            &p("module.toml"),
        ]),
        "calibrate",
    );
    let good = std::fs::read_to_string(p("gnss.csv")).unwrap();
    let rows: Vec<&str> = good.lines().collect();
    assert!(rows.len() > 100, "{} GNSS rows", rows.len());
    ok(
        compassd(&[
            "apply",
            "--calibration",
            &p("module.toml"),
            "--input",
            &p("drive.csv"),
            "--gnss",
            &p("gnss.csv"),
            "--output",
            &p("good.csv"),
        ]),
        "apply on the good file",
    );
    assert!(Path::new(&p("good.csv")).exists());

    // Row 50 (line 51 of the file: the header is line 1) replaced by a bad one.
    let k = 50;
    let t_of = |i: usize| rows[i].split(',').next().unwrap().to_owned();
    let (t_before, t_here) = (t_of(k - 1), t_of(k));
    let cases: [(&str, String, &str); 7] = [
        (
            "out of order",
            format!("{},3.0,10.0,0.0", t_of(k - 5)),
            "does not come after",
        ),
        (
            "a repeated time",
            format!("{t_before},3.0,10.0,0.0"),
            "does not come after",
        ),
        ("NaN speed", format!("{t_here},NaN,10.0,0.0"), "speed_mps"),
        ("NaN time", "NaN,3.0,10.0,0.0".to_owned(), "`t`"),
        (
            "implausible speed",
            format!("{t_here},300.0,10.0,0.0"),
            "150 m/s",
        ),
        (
            "a track outside 0-360°",
            format!("{t_here},3.0,400.0,0.0"),
            "track",
        ),
        (
            "an implausible climb",
            format!("{t_here},3.0,10.0,99.0"),
            "climb",
        ),
    ];
    for (what, row, says) in cases {
        let mut text: Vec<String> = rows.iter().map(|r| (*r).to_owned()).collect();
        text[k] = row;
        let bad = p("bad.csv");
        std::fs::write(&bad, text.join("\n") + "\n").unwrap();
        let out_path = p("out.csv");
        let _ = std::fs::remove_file(&out_path);
        let out = compassd(&[
            "apply",
            "--calibration",
            &p("module.toml"),
            "--input",
            &p("drive.csv"),
            "--gnss",
            &bad,
            "--output",
            &out_path,
        ]);
        let stderr = String::from_utf8_lossy(&out.stderr);
        eprintln!("{what}: exit {:?}: {}", out.status.code(), stderr.trim());
        assert_eq!(out.status.code(), Some(65), "{what}: {stderr}");
        assert!(
            stderr.contains(&format!("line {}", k + 1)) && stderr.contains(says),
            "{what}: the message names neither line {} nor `{says}`: {stderr}",
            k + 1
        );
        assert!(
            !Path::new(&out_path).exists(),
            "{what}: an output was written"
        );
    }
}
