//! Feeds arbitrary UTF-8 text to the config parser.
//!
//! Beyond "no panic": every error of a text that is not empty names the
//! origin, and an error with a location points inside the text.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|text: &str| {
    if let Err(e) = compassd_config::parse(text) {
        let shown = e.to_string();
        assert!(shown.starts_with(compassd_config::DEFAULT_ORIGIN), "{shown}");
        if let Some(loc) = e.location {
            assert!(loc.line >= 1 && loc.column >= 1, "{shown}");
            assert!(loc.line <= text.lines().count().max(1) + 1, "{shown}");
        }
    }
});
