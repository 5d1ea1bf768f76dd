//! Bad input everywhere: random and structured-but-broken CSV, config text and protocol bytes never panic,
//! and every error says where; plus the committed regression corpus in `tests/corpus/`.
//!
//! Each corpus file `NAME.EXT` has a sibling `NAME.EXT.expect`:
//! * CSV: `ok N` (N rows read) or a substring the error must contain;
//! * config: `ok` or a substring the error must contain (errors must also have a line:column);
//! * protocol (`.hex`: hex bytes, whitespace and `#` comments ignored): `frames=N errors=M`.
//!
//! A second line `bug: WHY` marks a known bug (see `known_bug`). `CORPUS_SHOW=1` prints every outcome.

use std::path::{Path, PathBuf};

use compassd_core::csvio::{
    CsvError, RawReader, FIELD_HEADER, SET_RESET_HEADER, TEMPERATURE_COLUMN,
};
use compassd_protocol::{frame_crc, Decoder, Frame, FRAME_OVERHEAD, MAX_FRAME_LEN, SYNC};
use proptest::prelude::*;

// ---------------------------------------------------------------- CSV

/// Reads every row; the rows read and the first error.
fn read_csv(bytes: &[u8]) -> (Vec<compassd_core::csvio::RawRow>, Option<CsvError>) {
    let reader = match RawReader::new(bytes) {
        Ok(r) => r,
        Err(e) => return (Vec::new(), Some(e)),
    };
    let mut rows = Vec::new();
    let mut error = None;
    for item in reader {
        assert!(error.is_none(), "the reader went on after an error");
        match item {
            Ok(row) => rows.push(row),
            Err(e) => error = Some(e),
        }
    }
    (rows, error)
}

/// Whether `text` names a line: `line N` somewhere in it.
fn names_a_line(text: &str) -> bool {
    text.match_indices("line ").any(|(i, m)| {
        text[i + m.len()..]
            .chars()
            .next()
            .is_some_and(|c| c.is_ascii_digit())
    })
}

type CsvOutcome = (Vec<compassd_core::csvio::RawRow>, Option<CsvError>);

/// The invariants of any read: accepted rows are finite, after the header and in time and line order; an error
/// names a line. `Err` says which one does not hold.
fn check_csv(bytes: &[u8]) -> Result<CsvOutcome, String> {
    let (rows, error) = read_csv(bytes);
    for pair in rows.windows(2) {
        if pair[1].t_s <= pair[0].t_s || pair[1].line <= pair[0].line {
            return Err(format!("rows out of order: {pair:?}"));
        }
    }
    for row in &rows {
        if row.line < 2 {
            return Err(format!("a row on the header's line: {row:?}"));
        }
        let finite = row.t_s.is_finite()
            && row.accel.iter().all(|v| v.is_finite())
            && row.field_reading().iter().all(|v| v.is_finite());
        if !finite {
            return Err(format!("a row with a value that is not finite: {row:?}"));
        }
    }
    if let Some(e) = &error {
        let text = e.to_string();
        if !names_a_line(&text) {
            return Err(format!("the error names no line: {text}"));
        }
    }
    Ok((rows, error))
}

/// Field tokens, most of them wrong in some way (no commas, quotes or line breaks: see `expected_error`).
fn token() -> impl Strategy<Value = String> {
    prop_oneof![
        4 => (-1.0e6f64..1.0e6).prop_map(|v| v.to_string()),
        2 => (0u32..1000).prop_map(|v| v.to_string()),
        1 => Just(String::new()),
        1 => Just("NaN".to_owned()),
        1 => Just("nan".to_owned()),
        1 => Just("inf".to_owned()),
        1 => Just("-infinity".to_owned()),
        1 => Just("1e400".to_owned()),
        1 => Just("-1e-400".to_owned()),
        1 => Just("1e308".to_owned()),
        1 => Just("0x10".to_owned()),
        1 => Just("1_000".to_owned()),
        1 => Just(" 12.5 ".to_owned()),
        1 => Just("\t-3".to_owned()),
        1 => Just("+.5".to_owned()),
        1 => Just("1.2.3".to_owned()),
        1 => Just("１２".to_owned()),
        1 => Just("µT".to_owned()),
        1 => Just("💥".to_owned()),
        1 => Just("99999999999999999999999999999999999999".to_owned()),
        1 => "[a-z]{1,6}",
    ]
}

fn header() -> impl Strategy<Value = Vec<String>> {
    (any::<bool>(), any::<bool>()).prop_map(|(set_reset, temperature)| {
        let mut h: Vec<String> = if set_reset {
            SET_RESET_HEADER.iter().map(|s| (*s).to_owned()).collect()
        } else {
            FIELD_HEADER.iter().map(|s| (*s).to_owned()).collect()
        };
        if temperature {
            h.push(TEMPERATURE_COLUMN.to_owned());
        }
        h
    })
}

/// A recording with rows of the right or a wrong length, of good and bad tokens, with times that mostly
/// increase.
fn broken_csv() -> impl Strategy<Value = (Vec<String>, Vec<Vec<String>>, bool)> {
    header().prop_flat_map(|h| {
        let n = h.len();
        let row = prop_oneof![
            6 => proptest::collection::vec(
                prop_oneof![8 => (-10.0f64..1000.0).prop_map(|v| v.to_string()), 2 => token()],
                n..=n
            ),
            1 => proptest::collection::vec(token(), 2..14),
        ];
        (
            Just(h),
            proptest::collection::vec(row, 0..12),
            any::<bool>(),
        )
    })
}

/// What the reader must report for these rows (header on line 1, row i on line i + 2).
fn expected_error(header: &[String], rows: &[Vec<String>]) -> Option<(u64, String)> {
    let mut previous: Option<f64> = None;
    // The reader's range checks (issue 21): counts of the module's 16 bits or any ADC's 24, |t| ≤ 1e10 s,
    // −100…200 °C.
    let limit = if header.iter().any(|c| c == "mx_set") {
        compassd_core::csvio::MODULE_COUNT_LIMIT
    } else {
        compassd_core::csvio::WIDE_COUNT_LIMIT
    };
    for (i, row) in rows.iter().enumerate() {
        let line = i as u64 + 2;
        if row.len() != header.len() {
            return Some((line, format!("line {line}: {} fields", row.len())));
        }
        let mut t = 0.0;
        for (j, field) in row.iter().enumerate() {
            // An empty temperature is a sample the module flagged TEMPERATURE_INVALID: no temperature.
            if header[j] == "temperature_c" && field.trim().is_empty() {
                continue;
            }
            match field.trim().parse::<f64>() {
                Ok(v) if v.is_finite() => {
                    let name = header[j].as_str();
                    let in_range = match name {
                        "t" => v.abs() <= compassd_core::csvio::MAX_TIME_S,
                        "temperature_c" => (compassd_core::csvio::MIN_TEMPERATURE_C
                            ..=compassd_core::csvio::MAX_TEMPERATURE_C)
                            .contains(&v),
                        _ => v.abs() <= limit,
                    };
                    if !in_range {
                        return Some((line, format!("line {line}, column `{name}`")));
                    }
                    if j == 0 {
                        t = v;
                    }
                }
                _ => {
                    return Some((line, format!("line {line}, column `{}`", header[j])));
                }
            }
        }
        if previous.is_some_and(|p| t <= p) {
            return Some((line, format!("line {line}: t = ")));
        }
        previous = Some(t);
    }
    None
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn random_bytes_never_panic_the_csv_reader(bytes in proptest::collection::vec(any::<u8>(), 0..600)) {
        prop_assert!(check_csv(&bytes).is_ok(), "{:?}", check_csv(&bytes).err());
    }

    #[test]
    fn random_bytes_after_a_good_header_never_panic_the_csv_reader(
        h in header(),
        bytes in proptest::collection::vec(any::<u8>(), 0..600),
    ) {
        let mut text = h.join(",").into_bytes();
        text.push(b'\n');
        text.extend_from_slice(&bytes);
        prop_assert!(check_csv(&text).is_ok(), "{:?}", check_csv(&text).err());
    }

    #[test]
    fn broken_csv_errors_name_the_line_and_column((h, rows, _crlf) in broken_csv()) {
        // Always `\n`: with `\r\n` the reader's line numbers are one short (see `crlf_line_numbers`).
        let eol = "\n";
        let mut text = h.join(",") + eol;
        for row in &rows {
            text += &row.join(",");
            text += eol;
        }
        let checked = check_csv(text.as_bytes());
        prop_assert!(checked.is_ok(), "{:?} in\n{}", checked.as_ref().err(), text);
        let (read, error) = checked.unwrap_or_default();
        match expected_error(&h, &rows) {
            None => {
                prop_assert!(error.is_none(), "unexpected error {:?} in\n{}", error, text);
                prop_assert_eq!(read.len(), rows.len());
            }
            Some((line, want)) => {
                let got = error.map(|e| e.to_string()).unwrap_or_default();
                prop_assert!(got.starts_with(&want), "want `{}…`, got `{}` in\n{}", want, got, text);
                prop_assert_eq!(read.len() as u64, line - 2);
            }
        }
    }
}

/// With `\r\n` line ends the csv crate's record position counts the `\n` of the previous line only after the
/// record's start, so every row (and error) is reported one line early: row 2 is "line 1".
#[test]
fn crlf_line_numbers() {
    let text = FIELD_HEADER.join(",") + "\r\n0,1,2,3,4,5,6\r\n0.1,1,2,3,4,5,x\r\n";
    let (rows, error) = read_csv(text.as_bytes());
    assert_eq!(rows.first().map(|r| r.line), Some(2));
    let error = error.map(|e| e.to_string()).unwrap_or_default();
    assert!(error.starts_with("line 3, column `mz`"), "{error}");
}

#[test]
fn a_one_megabyte_line_is_an_error_naming_its_line() {
    let mut text = FIELD_HEADER.join(",") + "\n0,1,2,3,4,5,6\n";
    // One field of a million digits: parses as inf, so it is not a finite number.
    text += "0.1,";
    text += &"9".repeat(1 << 20);
    text += ",2,3,4,5,6\n";
    let (rows, error) = check_csv(text.as_bytes()).unwrap();
    assert_eq!(rows.len(), 1);
    let error = error.map(|e| e.to_string()).unwrap_or_default();
    assert!(
        error.starts_with("line 3, column `ax`"),
        "{}",
        &error[..200.min(error.len())]
    );
    // A million fields on one line.
    let mut text = FIELD_HEADER.join(",") + "\n";
    text += &"1,".repeat(1 << 19);
    text += "1\n";
    let (_, error) = check_csv(text.as_bytes()).unwrap();
    let error = error.map(|e| e.to_string()).unwrap_or_default();
    assert!(
        error.starts_with("line 2: 524289 fields, the header has 7"),
        "{error}"
    );
}

// ---------------------------------------------------------------- config

const TABLES: &[&str] = &[
    "device",
    "location",
    "calibration",
    "health",
    "output",
    "service",
    "devices",
    "output.extra",
    "device.baud",
    "[device]",
    "a.b.c.d.e.f",
];
const KEYS: &[&str] = &[
    "baud",
    "sample_rate_hz",
    "request_timeout_ms",
    "reconnect_initial_ms",
    "reconnect_max_ms",
    "port",
    "hid",
    "altitude_m",
    "latitude_deg",
    "longitude_deg",
    "field_ut",
    "min_poses",
    "timeout_s",
    "dry_run",
    "mode",
    "nmea_tcp",
    "nmea_udp",
    "json_tcp",
    "json_unix",
    "talker",
    "max_clients",
    "client_buffer_bytes",
    "state_dir",
    "log_format",
    "bogus",
    "\"quoted key\"",
    "a.b",
];
const VALUES: &[&str] = &[
    "115200",
    "0",
    "-1",
    "1",
    "4000001",
    "99999999999999999999",
    "9223372036854775807",
    "-9223372036854775808",
    "1e400",
    "nan",
    "inf",
    "-inf",
    "0.5",
    "1_000",
    "0x10",
    "true",
    "\"fast\"",
    "\"\"",
    "\"127.0.0.1:10110\"",
    "\"0.0.0.0:1\"",
    "\"/dev/ttyUSB0\"",
    "\"1234:abcd\"",
    "\"zz:zz\"",
    "[1, 2]",
    "[]",
    "{ a = 1 }",
    "{}",
    "1979-05-27T07:32:00Z",
    "'literal'",
    "\"unterminated",
    "[[[[[[[[[[[[[[[[1]]]]]]]]]]]]]]]]",
    "\"\\u00e9\"",
    "\"\\q\"",
    "'''multi\nline'''",
    "",
];

fn toml_line() -> impl Strategy<Value = String> {
    prop_oneof![
        2 => proptest::sample::select(TABLES).prop_map(|t| format!("[{t}]")),
        1 => proptest::sample::select(TABLES).prop_map(|t| format!("[[{t}]]")),
        6 => (proptest::sample::select(KEYS), proptest::sample::select(VALUES))
            .prop_map(|(k, v)| format!("{k} = {v}")),
        1 => (proptest::sample::select(KEYS), proptest::sample::select(VALUES))
            .prop_map(|(k, v)| format!("  {k}={v}   # comment")),
        1 => Just("# a comment".to_owned()),
        1 => Just(String::new()),
        1 => "[ -~]{0,20}",
        1 => "\\PC{0,10}",
    ]
}

/// Parses and checks: no panic, and every error has the origin, a line:column inside the text, a message.
fn check_config(text: &str) -> Result<(), compassd_config::ConfigError> {
    let result = compassd_config::parse(text).map(|_| ());
    if let Err(e) = &result {
        let shown = e.to_string();
        assert!(!e.problem.to_string().is_empty(), "empty message: {shown}");
        let loc = e
            .location
            .unwrap_or_else(|| panic!("no line:column in `{shown}` for\n{text}"));
        assert!(loc.line >= 1 && loc.column >= 1, "{shown}");
        assert!(
            loc.line <= text.split('\n').count(),
            "{shown} beyond the text"
        );
        assert!(
            shown.starts_with(&format!("{}:{loc}: ", compassd_config::DEFAULT_ORIGIN)),
            "{shown}"
        );
    }
    result
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn random_text_never_panics_the_config_parser(text in "\\PC{0,200}") {
        check_config(&text).ok();
    }

    #[test]
    fn toml_ish_text_errors_have_a_line_and_column(
        lines in proptest::collection::vec(toml_line(), 0..16),
        crlf in any::<bool>(),
    ) {
        let text = lines.join(if crlf { "\r\n" } else { "\n" });
        check_config(&text).ok();
    }
}

// ---------------------------------------------------------------- protocol

/// Decodes `input` fed in `chunk`-sized pieces. Checks that every frame accepted lies in the input at the place
/// the decoder's byte accounting puts it, has a correct CRC there, and re-encodes to the same bytes (a frame of
/// a newer minor version may carry payload bytes this crate does not know: then to the same header and a
/// prefix of the payload). Returns the frames and the number of error items.
fn check_decode(input: &[u8], chunk: usize) -> (Vec<Frame>, usize) {
    let mut decoder = Decoder::new();
    let mut frames = Vec::new();
    let mut errors = 0;
    let mut in_frames = 0usize;
    for mut piece in input.chunks(chunk.max(1)) {
        while !piece.is_empty() {
            let taken = decoder.push(piece);
            piece = &piece[taken..];
            while let Some(item) = decoder.next_frame() {
                let Ok(frame) = item else {
                    errors += 1;
                    continue;
                };
                let at = decoder.stats().bytes_skipped() as usize + in_frames;
                let original = &input[at..];
                assert_eq!(
                    original[..2],
                    SYNC,
                    "frame at {at} does not start with the sync"
                );
                let len = usize::from(u16::from_le_bytes([original[7], original[8]]));
                let total = FRAME_OVERHEAD + len;
                let original = &original[..total];
                let crc = u16::from_le_bytes([original[total - 2], original[total - 1]]);
                assert_eq!(
                    frame_crc(&original[2..total - 2]),
                    crc,
                    "accepted a bad CRC at {at}"
                );
                let again = frame.to_bytes().expect("an accepted frame re-encodes");
                if again.len() == total {
                    assert_eq!(again, original, "frame at {at} re-encodes differently");
                } else {
                    assert!(again.len() < total, "re-encoding grew the frame at {at}");
                    assert_eq!(again[..7], original[..7], "header at {at}");
                    assert_eq!(
                        again[9..again.len() - 2],
                        original[9..9 + again.len() - FRAME_OVERHEAD]
                    );
                }
                in_frames += total;
                frames.push(frame);
            }
            assert!(decoder.buffered_len() <= 2 * MAX_FRAME_LEN);
        }
    }
    let skipped = decoder.stats().bytes_skipped() as usize;
    assert_eq!(
        skipped + in_frames + decoder.buffered_len(),
        input.len(),
        "bytes lost"
    );
    (frames, errors)
}

fn some_frame() -> impl Strategy<Value = Vec<u8>> {
    use compassd_protocol::{Ack, Message, ParamBank, ParamCommit, ParamGet, ParamId};
    prop_oneof![
        any::<u32>().prop_map(|c| Message::ParamCommit(ParamCommit { image_crc: c })),
        (any::<u8>(), any::<u16>()).prop_map(|(t, s)| Message::Ack(Ack {
            msg_type: t,
            seq: s
        })),
        any::<u16>().prop_map(|id| Message::ParamGet(ParamGet {
            id: ParamId(id),
            bank: ParamBank::Staged
        })),
        Just(Message::DeviceInfoRequest),
        (any::<u8>(), proptest::collection::vec(any::<u8>(), 0..40)).prop_map(|(t, payload)| {
            Message::Unknown {
                msg_type: t | 0xE0,
                payload,
            }
        }),
    ]
    .prop_flat_map(|m| (Just(m), any::<u16>()))
    .prop_map(|(m, seq)| compassd_protocol::encode(&m, seq).unwrap_or_default())
}

/// Valid frames, garbage, false syncs and damaged frames, concatenated.
fn nasty_stream() -> impl Strategy<Value = Vec<u8>> {
    let piece = prop_oneof![
        4 => some_frame(),
        2 => proptest::collection::vec(any::<u8>(), 0..20),
        1 => Just(SYNC.to_vec()),
        1 => (any::<u8>(), any::<u16>()).prop_map(|(v, len)| {
            let mut b = SYNC.to_vec();
            b.extend_from_slice(&[v, 0x01, 0, 0, 0]);
            b.extend_from_slice(&len.to_le_bytes());
            b
        }),
        2 => (some_frame(), any::<usize>(), any::<u8>()).prop_map(|(mut f, i, x)| {
            let i = i % f.len();
            f[i] ^= x | 1;
            f
        }),
        1 => (some_frame(), any::<usize>()).prop_map(|(f, cut)| f[..cut % f.len()].to_vec()),
    ];
    proptest::collection::vec(piece, 0..20).prop_map(|v| v.concat())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn random_bytes_never_yield_a_frame_with_a_wrong_crc(
        bytes in proptest::collection::vec(any::<u8>(), 0..2048),
        chunk in 1usize..300,
    ) {
        let (frames, _) = check_decode(&bytes, chunk);
        let (whole, _) = check_decode(&bytes, bytes.len());
        prop_assert_eq!(frames, whole);
    }

    #[test]
    fn nasty_streams_never_yield_a_frame_with_a_wrong_crc(bytes in nasty_stream(), chunk in 1usize..64) {
        let (frames, _) = check_decode(&bytes, chunk);
        let (whole, _) = check_decode(&bytes, bytes.len());
        prop_assert_eq!(frames, whole);
    }
}

// ---------------------------------------------------------------- corpus

fn corpus(kind: &str) -> Vec<(PathBuf, String)> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("corpus")
        .join(kind);
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x != "expect"))
        .collect();
    files.sort();
    assert!(!files.is_empty(), "no corpus in {}", dir.display());
    files
        .into_iter()
        .map(|p| {
            let expect = PathBuf::from(format!("{}.expect", p.display()));
            let note = std::fs::read_to_string(&expect).unwrap_or_else(|e| {
                panic!("{}: {e}: every corpus file needs one", expect.display())
            });
            (p, note.trim().to_owned())
        })
        .collect()
}

/// An `.expect` note may have a second line `bug: WHY`: the first line is then what *should* happen, and the
/// file is a known bug: a mismatch is printed, not failed, and a match fails so that the note gets removed.
fn known_bug(note: &str) -> (&str, Option<&str>) {
    let mut lines = note.lines();
    let expect = lines.next().unwrap_or("").trim();
    let bug = lines
        .find_map(|l| l.trim().strip_prefix("bug:"))
        .map(str::trim);
    (expect, bug)
}

fn judge(
    failures: &mut Vec<String>,
    path: &Path,
    expect: &str,
    bug: Option<&str>,
    outcome: &str,
    pass: bool,
) {
    if std::env::var_os("CORPUS_SHOW").is_some() {
        eprintln!("{}: {outcome}", path.display());
    }
    match (pass, bug) {
        (true, None) => {}
        (false, None) => failures.push(format!(
            "{}: expected `{expect}`, got `{outcome}`",
            path.display()
        )),
        (false, Some(why)) => {
            eprintln!(
                "known bug, {}: {why}: expected `{expect}`, got `{outcome}`",
                path.display()
            );
        }
        (true, Some(_)) => {
            failures.push(format!("{}: fixed, remove its `bug:` note", path.display()))
        }
    }
}

#[test]
fn csv_corpus() {
    let mut failures = Vec::new();
    for (path, expect) in corpus("csv") {
        let bytes = std::fs::read(&path).unwrap();
        let (expect, bug) = known_bug(&expect);
        let (outcome, pass) = match check_csv(&bytes) {
            Err(broken) => (broken, false),
            Ok((rows, None)) => {
                let outcome = format!("ok {}", rows.len());
                (outcome.clone(), outcome == expect)
            }
            Ok((_, Some(e))) => {
                let outcome = e.to_string();
                let pass = !expect.starts_with("ok ") && outcome.contains(expect);
                (outcome, pass)
            }
        };
        judge(&mut failures, &path, expect, bug, &outcome, pass);
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn config_corpus() {
    let mut failures = Vec::new();
    for (path, expect) in corpus("config") {
        let text = std::fs::read_to_string(&path).unwrap();
        let (expect, bug) = known_bug(&expect);
        let outcome = match check_config(&text) {
            Ok(()) => "ok".to_owned(),
            Err(e) => e.to_string(),
        };
        let pass = if expect == "ok" {
            outcome == "ok"
        } else {
            outcome != "ok" && outcome.contains(expect)
        };
        judge(&mut failures, &path, expect, bug, &outcome, pass);
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// Hex digits, with whitespace and `#` comments to the end of a line ignored.
fn parse_hex(text: &str) -> Vec<u8> {
    let digits: Vec<u8> = text
        .lines()
        .map(|l| l.split('#').next().unwrap_or(""))
        .flat_map(|l| l.bytes().filter(|b| !b.is_ascii_whitespace()))
        .collect();
    assert!(digits.len() % 2 == 0, "odd number of hex digits");
    digits
        .chunks(2)
        .map(|p| u8::from_str_radix(std::str::from_utf8(p).unwrap(), 16).unwrap())
        .collect()
}

#[test]
fn protocol_corpus() {
    let mut failures = Vec::new();
    for (path, expect) in corpus("protocol") {
        let text = std::fs::read_to_string(&path).unwrap();
        let bytes = parse_hex(&text);
        let (frames, errors) = check_decode(&bytes, bytes.len());
        for chunk in [1, 7, 64] {
            let (again, _) = check_decode(&bytes, chunk);
            assert_eq!(
                again,
                frames,
                "{}: chunking {chunk} changed the frames",
                path.display()
            );
        }
        let outcome = format!("frames={} errors={errors}", frames.len());
        let (expect, bug) = known_bug(&expect);
        judge(
            &mut failures,
            &path,
            expect,
            bug,
            &outcome,
            outcome == expect,
        );
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
