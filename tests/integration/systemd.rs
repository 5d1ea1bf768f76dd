//! The shipped unit (`dist/compassd.service`) as systemd reads it, when `systemd-analyze` is installed:
//! `verify` passes with ExecStart pointed at the binary under test, and the offline security exposure is at
//! most 2.0. Also what the unit promises the daemon: a configuration error (78) is not restarted.

use std::path::{Path, PathBuf};
use std::process::Command;

use crate::process::compassd_bin;

fn systemd_analyze() -> Option<PathBuf> {
    ["/usr/bin/systemd-analyze", "/bin/systemd-analyze"]
        .iter()
        .map(PathBuf::from)
        .find(|p| p.exists())
}

/// The unit with ExecStart at the binary under test, in `dir`.
fn unit_for_test(dir: &Path) -> PathBuf {
    let text = include_str!("../../dist/compassd.service");
    let bin = compassd_bin();
    let text = text.replace(
        "ExecStart=/usr/local/bin/compassd",
        &format!("ExecStart={}", bin.display()),
    );
    assert!(text.contains(&format!("ExecStart={} run", bin.display())));
    let path = dir.join("compassd.service");
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn the_unit_does_not_restart_on_a_configuration_error() {
    let unit = include_str!("../../dist/compassd.service");
    assert!(unit.lines().any(|l| l == "RestartPreventExitStatus=78"));
    assert_eq!(compassd::exit::CONFIG, 78);
}

#[test]
fn systemd_analyze_verifies_the_unit_and_rates_its_exposure_at_most_2() {
    let Some(analyze) = systemd_analyze() else {
        println!("systemd-analyze is not installed: unit checks skipped");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let unit = unit_for_test(dir.path());
    let verify = Command::new(&analyze)
        .arg("verify")
        .arg(&unit)
        .output()
        .unwrap();
    assert!(
        verify.status.success() && verify.stderr.is_empty(),
        "systemd-analyze verify: {}{}",
        String::from_utf8_lossy(&verify.stdout),
        String::from_utf8_lossy(&verify.stderr)
    );
    let security = Command::new(&analyze)
        .args(["security", "--offline=true", "--no-pager"])
        .arg(&unit)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&security.stdout);
    let exposure: f64 = text
        .lines()
        .find_map(|l| {
            l.split("Overall exposure level for compassd.service:")
                .nth(1)
        })
        .and_then(|rest| rest.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no exposure level in:\n{text}"));
    println!("systemd-analyze security --offline=true: exposure {exposure}");
    assert!(exposure <= 2.0, "exposure {exposure} > 2.0:\n{text}");
}
