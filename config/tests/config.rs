#![allow(clippy::unwrap_used)]

use std::net::SocketAddr;
use std::path::PathBuf;

use compassd_config::{
    default_toml, load, parse, parse_with_origin, reload, Config, ConfigError, ErrorKind,
    HealthMode, HidId, Location, LogFormat, Number, Problem, ReloadError, Rule, Transport,
};
use proptest::prelude::*;

fn err(text: &str) -> ConfigError {
    parse(text).unwrap_err()
}

fn at(line: usize, column: usize) -> Option<Location> {
    Some(Location { line, column })
}

/// Assert key, kind and line:column of the error for `text`.
#[track_caller]
fn assert_err(text: &str, key: &str, kind: ErrorKind, line: usize, column: usize) -> ConfigError {
    let e = err(text);
    assert_eq!(e.key.as_deref(), Some(key), "{e}");
    assert_eq!(e.kind, kind, "{e}");
    assert_eq!(e.location, at(line, column), "{e}");
    e
}

// ---------------------------------------------------------------- defaults

#[test]
fn empty_file_is_default() {
    assert_eq!(parse("").unwrap(), Config::default());
    assert_eq!(parse("# nothing\n\n").unwrap(), Config::default());
    assert_eq!(parse("[device]\n[output]\n").unwrap(), Config::default());
}

#[test]
fn default_values() {
    let c = Config::default();
    assert_eq!(c.device.port, None);
    assert_eq!(c.device.baud, 115_200);
    assert_eq!(c.device.hid, None);
    assert_eq!(c.device.sample_rate_hz, 100);
    assert_eq!(c.device.reconnect_initial_ms, 250);
    assert_eq!(c.device.reconnect_max_ms, 5000);
    assert_eq!(c.device.request_timeout_ms, 500);
    assert_eq!(
        c.device.transport(),
        Transport::Serial {
            path: PathBuf::from("/dev/compass0"),
            baud: 115_200
        }
    );
    assert_eq!(c.location.position(), None);
    assert_eq!(c.location.altitude_m, 0.0);
    assert_eq!(c.location.field_ut, None);
    assert_eq!(c.location.declination_deg, None);
    assert_eq!(c.calibration.target_heading_error_deg, 0.2);
    assert_eq!(c.calibration.max_residual_pct, 2.0);
    assert_eq!(c.calibration.max_heading_error_deg, 1.0);
    assert_eq!(c.calibration.min_poses, 12);
    assert_eq!(c.calibration.timeout_s, 600);
    assert!(!c.calibration.dry_run);
    assert_eq!(c.health.mode, HealthMode::Suggest);
    assert_eq!(c.health.field_residual_warn_pct, 3.0);
    assert_eq!(c.health.dip_warn_deg, 2.0);
    assert_eq!(c.health.bridge_offset_drift_warn_counts, 200);
    assert_eq!(c.output.nmea_tcp, Some("127.0.0.1:10110".parse().unwrap()));
    assert_eq!(c.output.nmea_udp, None);
    assert_eq!(c.output.json_tcp, None);
    assert_eq!(c.output.json_unix, None);
    assert_eq!(c.output.talker, "HC");
    assert_eq!(c.output.max_clients, 16);
    assert_eq!(c.output.client_buffer_bytes, 65_536);
    assert_eq!(c.service.state_dir, PathBuf::from("/var/lib/compassd"));
    assert_eq!(c.service.log_format, LogFormat::Text);
    assert!(c.validate().is_ok());
}

#[test]
fn defaults_are_loopback_only() {
    let c = Config::default();
    assert!(c.output.nmea_tcp.unwrap().ip().is_loopback());
    assert!(c.output.non_loopback_listeners().is_empty());
    let c = parse("[output]\nnmea_tcp = \"0.0.0.0:10110\"\njson_tcp = \"[::1]:10111\"\n").unwrap();
    assert_eq!(
        c.output.non_loopback_listeners(),
        vec![(
            "output.nmea_tcp",
            "0.0.0.0:10110".parse::<SocketAddr>().unwrap()
        )]
    );
}

#[test]
fn default_toml_parses_to_default() {
    assert_eq!(parse(default_toml()).unwrap(), Config::default());
}

#[test]
fn dist_example_matches_default_toml() {
    assert_eq!(include_str!("../../dist/compassd.toml"), default_toml());
}

#[test]
fn default_toml_mentions_every_key() {
    // Every key of the serialized default config appears (possibly commented) in the example.
    let example = default_toml();
    for key in [
        "port",
        "baud",
        "hid",
        "sample_rate_hz",
        "reconnect_initial_ms",
        "reconnect_max_ms",
        "request_timeout_ms",
        "latitude_deg",
        "longitude_deg",
        "altitude_m",
        "field_ut",
        "declination_deg",
        "target_heading_error_deg",
        "max_residual_pct",
        "max_heading_error_deg",
        "min_poses",
        "timeout_s",
        "dry_run",
        "operating_range_c",
        "mode",
        "field_residual_warn_pct",
        "dip_warn_deg",
        "bridge_offset_drift_warn_counts",
        "nmea_tcp",
        "nmea_udp",
        "json_tcp",
        "json_unix",
        "talker",
        "max_clients",
        "client_buffer_bytes",
        "state_dir",
        "log_format",
        "nmea_rate_hz",
        "json_rate_hz",
        "log_repeat_s",
        "control_socket",
        "mqtt",
        "interval_s",
        "ca_file",
        "antenna_m",
    ] {
        assert!(
            example.contains(&format!("\n{key} = ")) || example.contains(&format!("\n# {key} = ")),
            "{key}"
        );
    }
}

#[test]
fn commented_keys_in_example_parse_when_uncommented() {
    // Uncommenting the examples (except the port/hid alternative) still yields a valid config.
    let text = default_toml()
        .replace("# latitude_deg =", "latitude_deg =")
        .replace("# longitude_deg =", "longitude_deg =")
        .replace("# field_ut =", "field_ut =")
        .replace("# declination_deg =", "declination_deg =")
        .replace("# hid =", "hid =")
        .replace("# json_rate_hz =", "json_rate_hz =")
        .replace("# ca_file =", "ca_file =");
    let c = parse(&text).unwrap();
    assert_eq!(c.location.position(), Some((52.37, 4.90, 0.0)));
    assert_eq!(
        c.device.transport(),
        Transport::Hid(HidId {
            vendor_id: 0x1209,
            product_id: 0xC0DE
        })
    );
}

// ---------------------------------------------------------------- round trips

#[test]
fn serialize_round_trip() {
    let c = Config::default();
    assert_eq!(parse(&c.to_toml()).unwrap(), c);

    let mut c = parse(
        "[device]\nhid = \"1209:c0de\"\n[location]\nlatitude_deg = -33.9\nlongitude_deg = 18.4\n\
         field_ut = 25.5\n[output]\nnmea_tcp = \"\"\nnmea_udp = \"192.168.1.255:10110\"\n\
         json_unix = \"/run/compassd/compassd.sock\"\n[health]\nmode = \"auto\"\n\
         [service]\nlog_format = \"json\"\n",
    )
    .unwrap();
    assert_eq!(parse(&c.to_toml()).unwrap(), c);
    assert_eq!(c.output.nmea_tcp, None);
    assert_eq!(c.device.hid.unwrap().to_string(), "1209:C0DE");
    c.device.hid = None;
    c.device.port = Some("/dev/ttyUSB0".into());
    assert_eq!(parse(&c.to_toml()).unwrap(), c);
}

#[test]
fn values_parse() {
    let c = parse(
        "device.baud = 9600\ndevice.port = \"/dev/ttyACM0\"\n\
         [calibration]\ndry_run = true\nmin_poses = 20\n\
         [location]\nlatitude_deg = 45\nlongitude_deg = -122.5\naltitude_m = 120\n",
    )
    .unwrap();
    assert_eq!(
        c.device.transport(),
        Transport::Serial {
            path: "/dev/ttyACM0".into(),
            baud: 9600
        }
    );
    assert!(c.calibration.dry_run);
    assert_eq!(c.calibration.min_poses, 20);
    assert_eq!(c.location.position(), Some((45.0, -122.5, 120.0)));
    // Inline tables work too.
    let c = parse("health = { mode = \"off\" }\n").unwrap();
    assert_eq!(c.health.mode, HealthMode::Off);
}

// ---------------------------------------------------------------- error format

#[test]
fn error_format_matches_the_documented_example() {
    let text = "# compassd\n\n[device]\nport = \"/dev/compass0\"\n\n# speed\nbaud = \"fast\"\n";
    let e = assert_err(text, "device.baud", ErrorKind::WrongType, 7, 8);
    assert_eq!(
        e.to_string(),
        "config.toml:7:8: device.baud: expected an integer between 1200 and 4000000, found \"fast\""
    );
    let e = parse_with_origin(text, "/etc/compassd/compassd.toml").unwrap_err();
    assert!(e
        .to_string()
        .starts_with("/etc/compassd/compassd.toml:7:8: device.baud: "));
}

#[test]
fn columns_count_characters_not_bytes() {
    // "é" is two bytes; the column of the value must still be 15.
    let e = assert_err(
        "[output]\n# é\ntalker = \"é\"  \n",
        "output.talker",
        ErrorKind::Invalid,
        3,
        10,
    );
    assert_eq!(
        e.problem.to_string(),
        "expected a two-letter uppercase NMEA talker ID such as \"HC\", found \"é\""
    );
    let e = assert_err(
        "[device] # µT\nbaud = \"µ\"\n",
        "device.baud",
        ErrorKind::WrongType,
        2,
        8,
    );
    assert!(e.problem.to_string().ends_with("found \"µ\""));
}

#[test]
fn io_error() {
    let e = load(std::path::Path::new("/nonexistent/compassd.toml")).unwrap_err();
    assert_eq!(e.kind, ErrorKind::Io);
    assert_eq!(e.location, None);
    assert!(
        e.to_string()
            .starts_with("/nonexistent/compassd.toml: cannot read config file: "),
        "{e}"
    );
}

#[test]
fn load_reads_a_file() {
    let dir = std::env::temp_dir().join(format!("compassd-config-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("c.toml");
    std::fs::write(&path, "[device]\nbaud = 5\n").unwrap();
    let e = load(&path).unwrap_err();
    assert_eq!(
        e.to_string(),
        format!(
            "{}:2:8: device.baud: expected an integer between 1200 and 4000000, found 5",
            path.display()
        )
    );
    std::fs::write(&path, default_toml()).unwrap();
    assert_eq!(load(&path).unwrap(), Config::default());
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The service's reload: the file again with the command line's options over it, checked; each failure typed.
#[test]
fn reload_reads_the_file_applies_the_overrides_and_checks_them() {
    let dir = std::env::temp_dir().join(format!("compassd-reload-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("c.toml");
    assert_eq!(reload(None, None), Err(ReloadError::NoFile));
    std::fs::write(&path, "[device]\nbaud = 5\n").unwrap();
    match reload(Some(&path), None) {
        Err(ReloadError::Invalid(e)) => assert_eq!(e.key.as_deref(), Some("device.baud"), "{e}"),
        other => panic!("{other:?}"),
    }
    std::fs::write(&path, "[device]\nbaud = 9600\n").unwrap();
    let faster = |c: &mut Config| c.device.baud = 230_400;
    assert_eq!(
        reload(Some(&path), Some(&faster)).unwrap().device.baud,
        230_400
    );
    assert_eq!(reload(Some(&path), None).unwrap().device.baud, 9600);
    // An override the checks refuse is refused as the file's own value would be.
    let slow = |c: &mut Config| c.device.baud = 5;
    match reload(Some(&path), Some(&slow)) {
        Err(ReloadError::Invalid(e)) => assert_eq!(e.key.as_deref(), Some("device.baud"), "{e}"),
        other => panic!("{other:?}"),
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn syntax_error_has_location() {
    let e = err("[device]\nbaud = 115200\nport = /dev/x\n");
    assert_eq!(e.kind, ErrorKind::Syntax);
    assert_eq!(e.location, at(3, 8), "{e}");
    assert!(e.to_string().starts_with("config.toml:3:8: "), "{e}");

    let e = err("[device]\nbaud = 1\nbaud = 2\n");
    assert_eq!(e.kind, ErrorKind::Syntax, "{e}");
    assert_eq!(e.location.unwrap().line, 3, "{e}");
}

// ---------------------------------------------------------------- unknown keys

#[test]
fn unknown_key_lists_valid_keys() {
    let e = assert_err(
        "[device]\nbaud = 9600\nbaudrate = 9600\n",
        "device.baudrate",
        ErrorKind::UnknownKey,
        3,
        1,
    );
    assert_eq!(
        e.to_string(),
        "config.toml:3:1: device.baudrate: unknown key `baudrate`, expected one of `port`, `baud`, \
         `hid`, `sample_rate_hz`, `reconnect_initial_ms`, `reconnect_max_ms`, `request_timeout_ms`"
    );
}

#[test]
fn unknown_table_lists_valid_tables() {
    let e = assert_err(
        "[device]\n\n  [outputs]\nx = 1\n",
        "outputs",
        ErrorKind::UnknownKey,
        3,
        4,
    );
    assert_eq!(
        e.problem.to_string(),
        "unknown table `outputs`, expected one of `device`, `location`, `calibration`, `health`, \
         `output`, `service`, `telemetry`, `installation`"
    );
}

#[test]
fn unknown_keys_in_every_form() {
    assert_err(
        "service.colour = 1\n",
        "service.colour",
        ErrorKind::UnknownKey,
        1,
        9,
    );
    assert_err(
        "health = { mode = \"off\", x = 1 }\n",
        "health.x",
        ErrorKind::UnknownKey,
        1,
        26,
    );
    assert_err("top = 1\n", "top", ErrorKind::UnknownKey, 1, 1);
    assert_err(
        "[device]\n\"odd key\" = 1\n",
        "device.\"odd key\"",
        ErrorKind::UnknownKey,
        2,
        1,
    );
    // The first one in document order is reported.
    assert_err(
        "[service]\nzzz = 1\n[device]\naaa = 1\n",
        "service.zzz",
        ErrorKind::UnknownKey,
        2,
        1,
    );
}

// ---------------------------------------------------------------- wrong types

#[test]
fn wrong_types() {
    let e = assert_err(
        "[calibration]\ndry_run = \"yes\"\n",
        "calibration.dry_run",
        ErrorKind::WrongType,
        2,
        11,
    );
    assert_eq!(
        e.problem.to_string(),
        "expected true or false, found \"yes\""
    );
    let e = assert_err(
        "[device]\nbaud = 115200.0\n",
        "device.baud",
        ErrorKind::WrongType,
        2,
        8,
    );
    assert_eq!(
        e.problem.to_string(),
        "expected an integer between 1200 and 4000000, found 115200.0"
    );
    let e = assert_err(
        "[device]\nbaud = -1\n",
        "device.baud",
        ErrorKind::WrongType,
        2,
        8,
    );
    assert_eq!(
        e.problem.to_string(),
        "expected an integer between 1200 and 4000000, found -1"
    );
    let e = assert_err(
        "[device]\nbaud = 99999999999\n",
        "device.baud",
        ErrorKind::WrongType,
        2,
        8,
    );
    assert_eq!(
        e.problem.to_string(),
        "expected an integer between 1200 and 4000000, found 99999999999"
    );
    let e = assert_err(
        "[health]\nmode = \"always\"\n",
        "health.mode",
        ErrorKind::WrongType,
        2,
        8,
    );
    assert_eq!(
        e.problem.to_string(),
        "expected one of \"off\", \"suggest\", \"auto\", found \"always\""
    );
    assert_err(
        "[service]\nlog_format = \"xml\"\n",
        "service.log_format",
        ErrorKind::WrongType,
        2,
        14,
    );
    assert_err(
        "[location]\nlatitude_deg = \"52N\"\n",
        "location.latitude_deg",
        ErrorKind::WrongType,
        2,
        16,
    );
    let e = assert_err("device = 5\n", "device", ErrorKind::WrongType, 1, 10);
    assert_eq!(e.problem.to_string(), "expected a table, found 5");
    assert_err(
        "[output]\ntalker = 42\n",
        "output.talker",
        ErrorKind::WrongType,
        2,
        10,
    );
    assert_err(
        "[service]\nstate_dir = [\"/a\"]\n",
        "service.state_dir",
        ErrorKind::WrongType,
        2,
        13,
    );
}

#[test]
fn bad_hid_id() {
    for bad in [
        "\"1209\"",
        "\"1209:C0DEX\"",
        "\"12g9:C0DE\"",
        "\"1209-C0DE\"",
        "\"\"",
    ] {
        let text = format!("[device]\nhid = {bad}\n");
        let e = assert_err(&text, "device.hid", ErrorKind::WrongType, 2, 7);
        assert!(
            e.problem
                .to_string()
                .starts_with("expected a USB \"VID:PID\" string"),
            "{e}"
        );
    }
}

#[test]
fn bad_socket_addresses() {
    for key in ["nmea_tcp", "nmea_udp", "json_tcp"] {
        for bad in ["localhost:10110", "127.0.0.1", "1.2.3.4:99999", "::1:10110"] {
            let text = format!("[output]\n{key} = \"{bad}\"\n");
            let e = assert_err(
                &text,
                &format!("output.{key}"),
                ErrorKind::WrongType,
                2,
                key.len() + 4,
            );
            assert!(
                e.problem.to_string().starts_with("expected an \"IP:port\""),
                "{e}"
            );
            assert!(
                e.problem.to_string().ends_with(&format!("found \"{bad}\"")),
                "{e}"
            );
        }
    }
}

// ---------------------------------------------------------------- validation

#[test]
fn port_and_hid_are_exclusive() {
    let e = assert_err(
        "[device]\nport = \"/dev/compass0\"\nhid = \"1209:C0DE\"\n",
        "device.hid",
        ErrorKind::Invalid,
        3,
        7,
    );
    assert_eq!(
        e.problem.to_string(),
        "`device.port` and `device.hid` are mutually exclusive; set only one"
    );
}

#[test]
fn relative_paths_rejected() {
    let e = assert_err(
        "[device]\nport = \"ttyUSB0\"\n",
        "device.port",
        ErrorKind::Invalid,
        2,
        8,
    );
    assert_eq!(
        e.problem.to_string(),
        "expected an absolute device path such as \"/dev/compass0\", found \"ttyUSB0\""
    );
    assert_err(
        "[service]\nstate_dir = \"state\"\n",
        "service.state_dir",
        ErrorKind::Invalid,
        2,
        13,
    );
    assert_err(
        "[output]\njson_unix = \"compassd.sock\"\n",
        "output.json_unix",
        ErrorKind::Invalid,
        2,
        13,
    );
    let long = format!("/{}", "x".repeat(107));
    assert_err(
        &format!("[output]\njson_unix = \"{long}\"\n"),
        "output.json_unix",
        ErrorKind::Invalid,
        2,
        13,
    );
    assert!(parse(&format!("[output]\njson_unix = \"{}\"\n", &long[..107])).is_ok());
}

#[test]
fn range_errors() {
    let e = assert_err(
        "[device]\nbaud = 300\n",
        "device.baud",
        ErrorKind::Invalid,
        2,
        8,
    );
    assert_eq!(
        e.to_string(),
        "config.toml:2:8: device.baud: expected an integer between 1200 and 4000000, found 300"
    );
    let e = assert_err(
        "[location]\nlongitude_deg = 0\nlatitude_deg = 91.5\n",
        "location.latitude_deg",
        ErrorKind::Invalid,
        3,
        16,
    );
    assert_eq!(
        e.problem.to_string(),
        "expected a number between -90 and 90, found 91.5"
    );
    assert_err(
        "[location]\nlatitude_deg = 0\nlongitude_deg = -180.5\n",
        "location.longitude_deg",
        ErrorKind::Invalid,
        3,
        17,
    );
    assert_err(
        "[location]\nlatitude_deg = nan\nlongitude_deg = 0\n",
        "location.latitude_deg",
        ErrorKind::Invalid,
        2,
        16,
    );
    assert_err(
        "[location]\nfield_ut = 0\n",
        "location.field_ut",
        ErrorKind::Invalid,
        2,
        12,
    );
    assert_err(
        "[device]\nsample_rate_hz = 0\n",
        "device.sample_rate_hz",
        ErrorKind::Invalid,
        2,
        18,
    );
    assert_err(
        "[output]\nmax_clients = 0\n",
        "output.max_clients",
        ErrorKind::Invalid,
        2,
        15,
    );
    assert_err(
        "[calibration]\nmin_poses = 3\n",
        "calibration.min_poses",
        ErrorKind::Invalid,
        2,
        13,
    );
    assert_err(
        "[health]\ndip_warn_deg = -1\n",
        "health.dip_warn_deg",
        ErrorKind::Invalid,
        2,
        16,
    );
}

#[test]
fn operating_range_is_two_ordered_temperatures() {
    let c = parse("[calibration]\noperating_range_c = [-40, 85.5]\n").unwrap();
    assert_eq!(c.calibration.operating_range_c, [-40.0, 85.5]);
    assert_eq!(
        Config::default().calibration.operating_range_c,
        [-30.0, 70.0]
    );
    for bad in [
        "[70.0, -30.0]",
        "[10.0, 10.0]",
        "[-150.0, 70.0]",
        "[-30.0, 250.0]",
        "[nan, 70.0]",
    ] {
        let e = assert_err(
            &format!("[calibration]\noperating_range_c = {bad}\n"),
            "calibration.operating_range_c",
            ErrorKind::Invalid,
            2,
            21,
        );
        assert!(
            e.problem
                .to_string()
                .starts_with("expected two temperatures in °C, the lower first"),
            "{e}"
        );
    }
    for bad in ["[-30.0]", "\"cold\"", "[-30.0, 70.0, 90.0]"] {
        assert_err(
            &format!("[calibration]\noperating_range_c = {bad}\n"),
            "calibration.operating_range_c",
            ErrorKind::WrongType,
            2,
            21,
        );
    }
}

#[test]
fn the_antenna_is_three_finite_distances_within_50_m() {
    let c = parse("[installation]\nantenna_m = [-1.2, 0, -1.0]\n").unwrap();
    assert_eq!(c.installation.antenna_m, [-1.2, 0.0, -1.0]);
    assert_eq!(Config::default().installation.antenna_m, [0.0; 3]);
    let s = compassd_config::Settings::new(&c).unwrap();
    assert_eq!(s.installation.antenna_m, Some([-1.2, 0.0, -1.0]));
    for bad in [
        "[51.0, 0.0, 0.0]",
        "[0.0, -50.5, 0.0]",
        "[0.0, 0.0, nan]",
        "[inf, 0, 0]",
    ] {
        let e = assert_err(
            &format!("[installation]\nantenna_m = {bad}\n"),
            "installation.antenna_m",
            ErrorKind::Invalid,
            2,
            13,
        );
        assert!(
            e.problem
                .to_string()
                .starts_with("expected three distances in metres [forward, starboard, down]"),
            "{e}"
        );
    }
    for bad in ["[1.0, 2.0]", "\"roof\"", "[1.0, 2.0, 3.0, 4.0]"] {
        assert_err(
            &format!("[installation]\nantenna_m = {bad}\n"),
            "installation.antenna_m",
            ErrorKind::WrongType,
            2,
            13,
        );
    }
}

#[test]
fn latitude_and_longitude_come_together() {
    let e = assert_err(
        "[location]\nlatitude_deg = 10\n",
        "location.latitude_deg",
        ErrorKind::Invalid,
        2,
        16,
    );
    assert_eq!(
        e.problem.to_string(),
        "`location.longitude_deg` must be set together with `location.latitude_deg`"
    );
    assert_err(
        "[location]\naltitude_m = 3\nlongitude_deg = 10\n",
        "location.longitude_deg",
        ErrorKind::Invalid,
        3,
        17,
    );
    // Explicit field/declination need no position.
    assert!(parse("[location]\nfield_ut = 50\ndeclination_deg = -3\n").is_ok());
}

#[test]
fn cross_field_rules_locate_the_written_key() {
    let e = assert_err(
        "[device]\nreconnect_max_ms = 100\n",
        "device.reconnect_max_ms",
        ErrorKind::Invalid,
        2,
        20,
    );
    assert_eq!(
        e.problem.to_string(),
        "expected a value not less than device.reconnect_initial_ms (250), found 100"
    );
    // Only the other key is written: point at it.
    assert_err(
        "[device]\nreconnect_initial_ms = 9000\n",
        "device.reconnect_max_ms",
        ErrorKind::Invalid,
        2,
        24,
    );
    let e = assert_err(
        "[calibration]\nmax_heading_error_deg = 0.1\n",
        "calibration.target_heading_error_deg",
        ErrorKind::Invalid,
        2,
        25,
    );
    assert_eq!(
        e.problem.to_string(),
        "expected a value not greater than calibration.max_heading_error_deg (0.1), found 0.2"
    );
}

#[test]
fn output_rules() {
    let e = assert_err(
        "[output]\nnmea_tcp = \"0.0.0.0:10110\"\njson_tcp = \"127.0.0.1:10110\"\n",
        "output.json_tcp",
        ErrorKind::Invalid,
        3,
        12,
    );
    assert_eq!(e.problem.to_string(), "\"127.0.0.1:10110\" conflicts with output.nmea_tcp (\"0.0.0.0:10110\"); use a different port");
    assert!(parse("[output]\njson_tcp = \"127.0.0.1:10111\"\n").is_ok());
    assert!(parse("[output]\nnmea_tcp = \"127.0.0.1:0\"\njson_tcp = \"127.0.0.1:0\"\n").is_ok());
    assert_err(
        "[output]\nnmea_udp = \"192.168.1.255:0\"\n",
        "output.nmea_udp",
        ErrorKind::Invalid,
        2,
        12,
    );
    assert_err(
        "[output]\nnmea_udp = \"0.0.0.0:10110\"\n",
        "output.nmea_udp",
        ErrorKind::Invalid,
        2,
        12,
    );
    for bad in ["hc", "H", "HCX", "H1"] {
        assert_err(
            &format!("[output]\ntalker = \"{bad}\"\n"),
            "output.talker",
            ErrorKind::Invalid,
            2,
            10,
        );
    }
    assert_eq!(
        parse("[output]\ntalker = \"II\"\n").unwrap().output.talker,
        "II"
    );
}

#[test]
fn first_error_in_document_order() {
    let text = "[output]\nmax_clients = 0\n[device]\nbaud = 1\n";
    assert_err(text, "output.max_clients", ErrorKind::Invalid, 2, 15);
}

#[test]
fn validate_after_overrides() {
    let mut c = Config::default();
    c.device.baud = 7;
    let e = c.validate().unwrap_err();
    assert_eq!(
        e.to_string(),
        "device.baud: expected an integer between 1200 and 4000000, found 7"
    );
    assert_eq!(e.location, None);
    c.device.baud = 9600;
    c.device.hid = Some("1209:C0DE".parse().unwrap());
    assert!(c.validate().is_ok());
    c.device.port = Some("/dev/ttyUSB0".into());
    assert_eq!(c.validate().unwrap_err().key.as_deref(), Some("device.hid"));
}

// ---------------------------------------------------------------- dist files

#[test]
fn service_unit_matches_config_defaults() {
    let unit = include_str!("../../dist/compassd.service");
    assert!(unit.contains(&format!(
        "\nExecStart=/usr/local/bin/compassd run --config {}\n",
        compassd_config::DEFAULT_CONFIG_PATH
    )));
    // StateDirectory=compassd is /var/lib/compassd, the default state_dir.
    assert!(unit.contains("\nStateDirectory=compassd\n"));
    assert_eq!(
        Config::default().service.state_dir,
        PathBuf::from("/var/lib/compassd")
    );
    for line in unit.lines() {
        // systemd has no trailing comments: a '#' after a value would become part of it.
        if !line.starts_with('#') {
            assert!(!line.contains(" #"), "trailing comment in unit: {line}");
        }
    }
    for directive in [
        "Type=notify",
        "WatchdogSec=10",
        "ExecReload=/bin/kill -HUP $MAINPID",
        "DynamicUser=no",
        "User=compassd",
        "Group=compassd",
        "SupplementaryGroups=dialout",
        "ProtectSystem=strict",
        "ProtectHome=yes",
        "PrivateTmp=yes",
        "NoNewPrivileges=yes",
        "ProtectKernelTunables=yes",
        "ProtectKernelModules=yes",
        "ProtectControlGroups=yes",
        "RestrictAddressFamilies=AF_UNIX AF_INET AF_INET6 AF_NETLINK",
        "MemoryDenyWriteExecute=yes",
        "LockPersonality=yes",
        "SystemCallFilter=@system-service",
        "Restart=on-failure",
        "DeviceAllow=char-hidraw rw",
    ] {
        assert!(unit.lines().any(|l| l == directive), "missing {directive}");
    }
}

#[test]
fn udev_rules_create_the_default_port() {
    let rules = include_str!("../../dist/99-compassd.rules");
    let default_port = compassd_config::DEFAULT_PORT.trim_start_matches("/dev/");
    assert!(rules.contains(&format!("SYMLINK+=\"{default_port}\"")));
    assert!(rules.contains("SUBSYSTEM==\"hidraw\""));
}

// ---------------------------------------------------------------- fuzzing

fn tomlish_line() -> impl Strategy<Value = String> {
    let key = prop_oneof![
        Just("baud".to_owned()),
        Just("port".to_owned()),
        Just("hid".to_owned()),
        Just("latitude_deg".to_owned()),
        Just("longitude_deg".to_owned()),
        Just("nmea_tcp".to_owned()),
        Just("json_unix".to_owned()),
        Just("talker".to_owned()),
        Just("mode".to_owned()),
        Just("device.baud".to_owned()),
        "[a-z_.]{1,12}",
    ];
    let value = prop_oneof![
        any::<i64>().prop_map(|v| v.to_string()),
        any::<f64>().prop_map(|v| format!("{v:?}")),
        any::<bool>().prop_map(|v| v.to_string()),
        "\\PC{0,12}".prop_map(|s| format!("{s:?}")),
        Just("{ x = 1 }".to_owned()),
        Just("[1, 2]".to_owned()),
        Just("nan".to_owned()),
    ];
    let table = prop_oneof![
        Just("[device]".to_owned()),
        Just("[location]".to_owned()),
        Just("[output]".to_owned()),
        Just("[calibration]".to_owned()),
        Just("[health]".to_owned()),
        Just("[service]".to_owned()),
        Just("[[device]]".to_owned()),
        "\\[[a-z.]{1,10}\\]",
    ];
    prop_oneof![(key, value).prop_map(|(k, v)| format!("{k} = {v}")), table]
}

proptest! {
    #[test]
    fn random_text_never_panics(text in "\\PC*") {
        let _ = parse(&text);
    }

    #[test]
    fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..200)) {
        let text = String::from_utf8_lossy(&bytes);
        let _ = parse(&text);
    }

    #[test]
    fn tomlish_text_never_panics_and_errors_are_located(lines in proptest::collection::vec(tomlish_line(), 0..12)) {
        let text = lines.join("\n");
        if let Err(e) = parse(&text) {
            let rendered = e.to_string();
            prop_assert!(rendered.starts_with("config.toml"));
            if let Some(loc) = e.location {
                prop_assert!(loc.line >= 1 && loc.line <= text.lines().count().max(1) + 1);
                prop_assert!(loc.column >= 1);
            }
        }
    }
}

#[test]
fn telemetry_urls_are_checked() {
    use compassd_config::MqttUrl;
    let u = MqttUrl::parse("mqtt://127.0.0.1:1883").unwrap();
    assert_eq!((u.tls, u.host.as_str(), u.port), (false, "127.0.0.1", 1883));
    let u = MqttUrl::parse("mqtts://broker.example").unwrap();
    assert_eq!((u.tls, u.port), (true, 8883));
    assert_eq!(MqttUrl::parse("mqtt://[::1]:1884").unwrap().host, "::1");
    for bad in [
        "http://x:1",
        "mqtt://",
        "mqtt://h:0",
        "mqtt://h:port",
        "mqtt://u@h:1",
    ] {
        assert!(MqttUrl::parse(bad).is_none(), "{bad}");
    }
    let e = parse("[telemetry]\nmqtt = \"tcp://127.0.0.1:1883\"\n").unwrap_err();
    assert!(e.to_string().contains("telemetry.mqtt"), "{e}");
    assert!(parse("[telemetry]\nmqtt = \"mqtt://127.0.0.1:1883\"\n").is_ok());
}

// ---------------------------------------------------------------- typed problems

/// Each problem is a typed value a caller can match on (not a sentence to parse), and says in words what is
/// wrong and what to give.
#[test]
fn errors_carry_typed_problems() {
    let e = err("[output]\nnmea_tcp = \"0.0.0.0:10110\"\njson_tcp = \"127.0.0.1:10110\"\n");
    assert_eq!(
        *e.problem,
        Problem::SameListener {
            addr: "127.0.0.1:10110".parse().unwrap(),
            other: "output.nmea_tcp",
            other_addr: "0.0.0.0:10110".parse().unwrap(),
        }
    );
    let e = err("[device]\nreconnect_initial_ms = 5000\nreconnect_max_ms = 100\n");
    assert_eq!(
        *e.problem,
        Problem::NotLessThan {
            other: "device.reconnect_initial_ms",
            bound: Number::Int(5000),
            found: Number::Int(100),
        }
    );
    let e = err("[device]\nbaudd = 9600\n");
    match &*e.problem {
        Problem::UnknownKey {
            name,
            top_level,
            expected,
        } => {
            assert_eq!((name.as_str(), *top_level), ("baudd", false));
            assert!(expected.contains(&"baud"), "{expected:?}");
        }
        other => panic!("{other:?}"),
    }
    let e = err("[device]\nbaud = \"fast\"\n");
    assert_eq!(
        *e.problem,
        Problem::Expected {
            expected: Rule::Int {
                min: 1200,
                max: 4_000_000
            },
            found: "\"fast\"".into(),
        }
    );
    let path = std::path::Path::new("/nonexistent-compassd/compassd.toml");
    let e = load(path).unwrap_err();
    assert_eq!(e.origin.as_deref(), Some(path));
    assert!(
        matches!(&*e.problem, Problem::Unreadable(io) if io.0.kind() == std::io::ErrorKind::NotFound),
        "{e}"
    );
    assert!(
        e.to_string()
            .starts_with("/nonexistent-compassd/compassd.toml: cannot read config file: "),
        "{e}"
    );
    // No origin: `validate` of a configuration built in code.
    let mut c = Config::default();
    c.location.latitude_deg = Some(52.0);
    let e = c.validate().unwrap_err();
    assert_eq!(e.origin, None);
    assert_eq!(
        e.to_string(),
        "location.latitude_deg: `location.longitude_deg` must be set together with `location.latitude_deg`"
    );
}

#[test]
fn an_antenna_at_the_module_has_its_own_key_and_old_configs_keep_their_meaning() {
    let declared = |text: &str| {
        let c = parse(text).unwrap();
        let s = compassd_config::Settings::new(&c).unwrap();
        assert_eq!(s.installation.antenna_m, c.installation.antenna(), "{text}");
        s.installation.antenna_m
    };
    // The key absent, and `[0, 0, 0]` as the example config always wrote it: not declared, estimated.
    assert_eq!(declared(""), None);
    assert_eq!(declared(default_toml()), None);
    assert_eq!(
        declared("[installation]\nantenna_m = [0.0, 0.0, 0.0]\n"),
        None
    );
    assert_eq!(
        declared("[installation]\nantenna_m = [0.0, 0.0, 0.0]\nantenna_at_module = false\n"),
        None
    );
    // Declared at the module by its key, the example's zero `antenna_m` beside it or not.
    assert_eq!(
        declared("[installation]\nantenna_at_module = true\n"),
        Some([0.0; 3])
    );
    assert_eq!(
        declared("[installation]\nantenna_m = [0.0, 0.0, 0.0]\nantenna_at_module = true\n"),
        Some([0.0; 3])
    );
    assert_eq!(
        declared("[installation]\nantenna_m = [-1.2, 0.0, -1.0]\n"),
        Some([-1.2, 0.0, -1.0])
    );
    // At the module and elsewhere: refused, naming both keys (the service exits 78 on it).
    let e = assert_err(
        "[installation]\nantenna_m = [-1.2, 0.0, -1.0]\nantenna_at_module = true\n",
        "installation.antenna_at_module",
        ErrorKind::Invalid,
        3,
        21,
    );
    assert_eq!(
        e.problem.to_string(),
        "`installation.antenna_at_module` and `installation.antenna_m` are mutually exclusive; set only one"
    );
    assert!(parse("[installation]\nantenna_at_module = \"yes\"\n").is_err());
    // Written back out and read again, each keeps its meaning.
    let at_module = parse("[installation]\nantenna_at_module = true\n").unwrap();
    for c in [Config::default(), at_module] {
        let text = c.to_toml();
        assert_eq!(
            parse(&text).unwrap().installation.antenna(),
            c.installation.antenna(),
            "{text}"
        );
    }
}
