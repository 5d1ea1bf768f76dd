//! The `--calibrate` progress line as a user sees it: on a terminal of 80 and 120 columns (a real pty, made by
//! util-linux `script`, which every Debian has) every update fits the width and starts
//! with the figures (heading error, poses, faces);
//! off a terminal, one log line per accepted pose.

use std::process::Command;

use crate::process::compassd_bin;

/// The progress updates `compassd --calibrate --simulator` draws on a pty of `columns`, escapes removed.
fn progress_on_a_terminal(columns: u16) -> Vec<String> {
    let dir = tempfile::tempdir().unwrap();
    let config = crate::process::write_config(dir.path(), "");
    let command = format!(
        "stty cols {columns} rows 24; exec {} --calibrate --simulator --sim-speed 40 --field-ut 50 \
         --output-dir {} --config {}",
        compassd_bin().display(),
        dir.path().join("out").display(),
        config.display()
    );
    let out = Command::new("script")
        .args(["-qfec", &command, "/dev/null"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{out:?}");
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    text.split(['\r', '\n'])
        .map(|s| s.replace("\x1b[K", ""))
        .filter(|s| s.contains("| poses "))
        .collect()
}

#[test]
fn on_a_terminal_the_progress_line_fits_its_width_and_leads_with_the_figures() {
    for columns in [80u16, 120] {
        let lines = progress_on_a_terminal(columns);
        assert!(lines.len() >= 5, "{columns} columns: {lines:?}");
        for l in &lines {
            // One column is left free so that the cursor never wraps.
            assert!(
                l.chars().count() < usize::from(columns),
                "{columns} columns: {} characters: {l}",
                l.chars().count()
            );
            // The figures first, so that 80 columns cut the instruction's end, not the numbers.
            assert!(
                l.starts_with("heading error"),
                "the figures come first: {l}"
            );
        }
        // The last update says it is done (after the figures; at 80 columns the instruction's end may be cut).
        assert!(
            lines.last().is_some_and(|l| l.contains("| done")),
            "{lines:?}"
        );
    }
}

#[test]
fn off_a_terminal_each_accepted_pose_is_one_log_line() {
    let dir = tempfile::tempdir().unwrap();
    let config = crate::process::write_config(dir.path(), "");
    let out = Command::new(compassd_bin())
        .args([
            "--calibrate",
            "--simulator",
            "--sim-speed",
            "40",
            "--field-ut",
            "50",
        ])
        .arg("--output-dir")
        .arg(dir.path().join("out"))
        .arg("--config")
        .arg(&config)
        .output()
        .unwrap();
    assert!(out.status.success(), "{out:?}");
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(!log.contains('\r'), "no carriage returns off a terminal");
    let progress: Vec<&str> = log
        .lines()
        .filter(|l| l.contains("calibration progress"))
        .collect();
    // The default stop needs 12 poses used: at least that many lines, each with its pose count.
    assert!(progress.len() >= 12, "{progress:?}");
    for (k, l) in progress.iter().enumerate() {
        assert!(l.contains(&format!("poses={}", k + 1)), "{l}");
        assert!(l.contains("next="), "{l}");
    }
}
