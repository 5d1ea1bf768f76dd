//! A short soak (tests/src/soak): must-be-zero checks on the faulty simulator, bounded to about a minute.
//!
//! Run as the `soak` program in a process of its own: its resident-memory check reads its own process's VmRSS,
//! which in this binary would count whatever the tests running beside it hold (+24 MB with six at a time).

use std::process::Command;

/// The figure printed after `label` at the start of a line of the soak's report.
fn figure(report: &str, label: &str) -> u64 {
    report
        .lines()
        .find_map(|l| l.trim_start().strip_prefix(label))
        .and_then(|rest| rest.split_whitespace().next()?.parse().ok())
        .unwrap_or_else(|| panic!("no `{label}` figure in the report:\n{report}"))
}

#[test]
fn short_soak_accepts_no_corrupted_frame_and_never_holds_a_bad_calibration() {
    let scenario = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/soak.toml");
    let out = Command::new(env!("CARGO_BIN_EXE_soak"))
        .args(["--minutes", "0.75", "--speed", "20", "--scenario"])
        .arg(&scenario)
        .output()
        .unwrap();
    let report = String::from_utf8_lossy(&out.stdout);
    println!("{report}");
    eprintln!("{}", String::from_utf8_lossy(&out.stderr));
    // 0: every must-be-zero check held (corrupted frames accepted, the module holding a partial or unverified
    // image, a calibration from disturbed poses or from poses not in raw.csv, invalid NMEA, memory growth).
    assert_eq!(out.status.code(), Some(0), "{report}");
    assert_eq!(
        figure(&report, "corrupted frames accepted as valid"),
        0,
        "{report}"
    );
    assert!(
        figure(&report, "frames accepted (valid CRC)") > 1000,
        "{report}"
    );
    assert!(report.contains("- attempt 1:"), "{report}");
    assert!(figure(&report, "NMEA sentences received") > 0, "{report}");
    assert!(report.contains("result: PASS"), "{report}");
}
