//! Feeds arbitrary bytes to the raw-recording CSV reader and consumes every row.
//!
//! Beyond "no panic": the reader stops after its first error, every error
//! that concerns a row names its line, and the line numbers of the rows it
//! accepts increase.
#![no_main]

use compassd_core::csvio::{CsvError, RawReader};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|input: &[u8]| {
    let Ok(reader) = RawReader::new(input) else {
        return;
    };
    let mut last_line = 1;
    let mut failed = false;
    for item in reader {
        assert!(!failed, "the reader went on after an error");
        match item {
            Ok(row) => {
                assert!(row.line > last_line, "line numbers must increase");
                assert!(row.t_s.is_finite());
                last_line = row.line;
            }
            Err(e) => {
                failed = true;
                let text = e.to_string();
                if !matches!(e, CsvError::Io(_)) {
                    assert!(text.starts_with("line "), "no line in `{text}`");
                }
            }
        }
    }
});
