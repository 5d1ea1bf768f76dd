//! Feeds arbitrary bytes to the GNSS recording reader (`compassd apply --gnss`, `swing --gnss`).
//!
//! Beyond "no panic": what it accepts is what the estimator may be given (at least one fix, finite
//! numbers, a plausible fix, times strictly increasing), and every error about a row names a line that
//! exists in the input.
#![no_main]

use compassd_core::gnss_csv::{read_gnss, GnssCsvError};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|input: &[u8]| {
    let lines = input.iter().filter(|b| **b == b'\n').count() as u64 + 1;
    match read_gnss(input) {
        Ok(fixes) => {
            assert!(!fixes.is_empty(), "accepted a recording without fixes");
            for f in &fixes {
                assert!(f.t_s.is_finite() && f.speed_mps.is_finite(), "{f:?}");
                assert!(f.track_deg.is_none_or(f64::is_finite), "{f:?}");
                assert!(f.climb_mps.is_none_or(f64::is_finite), "{f:?}");
                assert!(f.implausible().is_none(), "accepted an implausible fix {f:?}");
            }
            for w in fixes.windows(2) {
                assert!(w[1].t_s > w[0].t_s, "times not increasing: {w:?}");
            }
        }
        Err(
            GnssCsvError::FieldCount { line, .. }
            | GnssCsvError::NotANumber { line, .. }
            | GnssCsvError::Implausible { line, .. }
            | GnssCsvError::TimeOrder { line, .. }
            | GnssCsvError::Truncated { line, .. },
        ) => assert!((2..=lines).contains(&line), "line {line} of {lines}"),
        Err(GnssCsvError::Header { .. } | GnssCsvError::Empty | GnssCsvError::Io { .. }) => {}
    }
});
