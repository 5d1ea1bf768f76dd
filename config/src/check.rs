//! Key schema, unknown-key detection, error re-location and validation.

use std::net::SocketAddr;
use std::ops::Range;
use std::path::Path;

use toml::de::{DeTable, DeValue};
use toml::Spanned;

use crate::error::{ConfigError, ErrorKind, Location, Problem};
use crate::rule::{Number, Rule};
use crate::schema::{
    CalibrationConfig, Config, DeviceConfig, HealthConfig, InstallationConfig, LocationConfig,
    OutputConfig, Section, ServiceConfig, TelemetryConfig,
};

/// Every table with its keys, in documentation order: the schema's own declarations.
const SECTIONS: [(&str, &[(&str, Rule)]); 8] = [
    (DeviceConfig::TABLE, DeviceConfig::KEYS),
    (LocationConfig::TABLE, LocationConfig::KEYS),
    (CalibrationConfig::TABLE, CalibrationConfig::KEYS),
    (HealthConfig::TABLE, HealthConfig::KEYS),
    (OutputConfig::TABLE, OutputConfig::KEYS),
    (ServiceConfig::TABLE, ServiceConfig::KEYS),
    (TelemetryConfig::TABLE, TelemetryConfig::KEYS),
    (InstallationConfig::TABLE, InstallationConfig::KEYS),
];

/// Every key (`table` and `table.key`) with what it accepts, in documentation order.
pub(crate) fn specs() -> impl Iterator<Item = (&'static str, Rule)> {
    SECTIONS
        .into_iter()
        .flat_map(|(table, keys)| std::iter::once((table, Rule::Table)).chain(keys.iter().copied()))
}

pub(crate) fn rule(path: &str) -> Option<Rule> {
    specs().find(|(p, _)| *p == path).map(|(_, r)| r)
}

/// The keys directly below `table` (`""` for the top level).
pub(crate) fn children(table: &str) -> impl Iterator<Item = &'static str> + '_ {
    specs().filter_map(move |(path, _)| {
        let rest = if table.is_empty() {
            Some(path)
        } else {
            path.strip_prefix(table).and_then(|r| r.strip_prefix('.'))
        };
        rest.filter(|r| !r.contains('.'))
    })
}

/// A key as it would be written in TOML.
fn render_key(key: &str) -> String {
    if !key.is_empty()
        && key
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
    {
        key.to_owned()
    } else {
        format!("{key:?}")
    }
}

fn join(parent: &str, key: &str) -> String {
    let key = render_key(key);
    if parent.is_empty() {
        key
    } else {
        format!("{parent}.{key}")
    }
}

/// The source text of `span`, shortened for messages.
fn snippet(text: &str, span: Range<usize>) -> String {
    let raw = text.get(span).unwrap_or("").trim();
    let first_line = raw.lines().next().unwrap_or("");
    let mut out: String = first_line.chars().take(40).collect();
    if out.len() < raw.len() {
        out.push('…');
    }
    out
}

/// An error at byte `offset` of `text`.
pub(crate) fn located(
    origin: &str,
    text: &str,
    offset: Option<usize>,
    key: Option<String>,
    kind: ErrorKind,
    problem: Problem,
) -> ConfigError {
    ConfigError {
        origin: (!origin.is_empty()).then(|| origin.into()),
        location: offset.map(|o| Location::from_offset(text, o)),
        key,
        kind,
        problem: Box::new(problem),
    }
}

/// The first (in document order) key that the schema does not know.
pub(crate) fn unknown_key(origin: &str, text: &str, root: &DeTable<'_>) -> Option<ConfigError> {
    let mut found: Option<(usize, String, Problem)> = None;
    let mut note = |span: Range<usize>, path: String, table: &str| {
        if found
            .as_ref()
            .is_none_or(|(start, _, _)| span.start < *start)
        {
            let problem = Problem::UnknownKey {
                name: path.rsplit('.').next().unwrap_or(&path).to_owned(),
                top_level: table.is_empty(),
                expected: children(table).collect(),
            };
            found = Some((span.start, path, problem));
        }
    };
    for (key, value) in root.iter() {
        let path = join("", key.get_ref());
        match rule(&path) {
            None => note(key.span(), path, ""),
            Some(Rule::Table) => {
                if let DeValue::Table(table) = value.get_ref() {
                    for (child, _) in table.iter() {
                        let child_path = join(&path, child.get_ref());
                        if rule(&child_path).is_none() {
                            note(child.span(), child_path, &path);
                        }
                    }
                }
            }
            Some(_) => {}
        }
    }
    found.map(|(start, path, problem)| {
        located(
            origin,
            text,
            Some(start),
            Some(path),
            ErrorKind::UnknownKey,
            problem,
        )
    })
}

/// How a found value is shown in messages: its source text, or its kind for tables.
fn found(text: &str, value: &Spanned<DeValue<'_>>) -> String {
    match value.get_ref() {
        DeValue::Table(_) => "a table".to_owned(),
        DeValue::Array(_) if text.get(value.span()).is_some_and(|s| s.starts_with("[[")) => {
            "an array of tables".to_owned()
        }
        _ => snippet(text, value.span()),
    }
}

/// The deepest key whose key or value span contains `pos`: `(path, value)`.
fn key_at<'a, 'i>(
    table: &'a DeTable<'i>,
    parent: &str,
    pos: usize,
) -> Option<(String, &'a Spanned<DeValue<'i>>)> {
    for (key, value) in table.iter() {
        let path = join(parent, key.get_ref());
        let nested = match value.get_ref() {
            DeValue::Table(child) => key_at(child, &path, pos),
            DeValue::Array(items) => items.iter().find_map(|item| match item.get_ref() {
                DeValue::Table(child) => key_at(child, &path, pos),
                _ => None,
            }),
            _ => None,
        };
        if nested.is_some() {
            return nested;
        }
        if key.span().contains(&pos) || value.span().contains(&pos) {
            return Some((path, value));
        }
    }
    None
}

/// Re-express a serde/toml deserialization error in terms of the schema.
pub(crate) fn map_de_error(
    origin: &str,
    text: &str,
    root: &DeTable<'_>,
    err: &toml::de::Error,
) -> ConfigError {
    let span = err.span();
    if let Some((path, value)) = span.as_ref().and_then(|s| key_at(root, "", s.start)) {
        let value_span = value.span();
        let problem = match rule(&path) {
            Some(expected) => Problem::Expected {
                expected,
                found: found(text, value),
            },
            None => Problem::Mistyped(err.clone()),
        };
        return located(
            origin,
            text,
            Some(value_span.start),
            Some(path),
            ErrorKind::WrongType,
            problem,
        );
    }
    located(
        origin,
        text,
        span.map(|s| s.start),
        None,
        ErrorKind::WrongType,
        Problem::Mistyped(err.clone()),
    )
}

/// The value span of a dotted `path` (plain keys only) in the document.
pub(crate) fn value_span(root: &DeTable<'_>, path: &str) -> Option<Range<usize>> {
    let mut table = root;
    let mut parts = path.split('.').peekable();
    while let Some(part) = parts.next() {
        let (_, value): (&Spanned<_>, &Spanned<DeValue<'_>>) =
            table.iter().find(|(k, _)| k.get_ref() == part)?;
        if parts.peek().is_none() {
            return Some(value.span());
        }
        match value.get_ref() {
            DeValue::Table(child) => table = child,
            _ => return None,
        }
    }
    None
}

/// A validation failure of a well-typed [`Config`].
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Violation {
    /// The offending key.
    pub(crate) key: &'static str,
    /// A related key to point at if `key` is not written in the document.
    pub(crate) alt: Option<&'static str>,
    pub(crate) problem: Problem,
}

#[derive(Default)]
struct Checker {
    out: Vec<Violation>,
}

impl Checker {
    fn push(&mut self, key: &'static str, alt: Option<&'static str>, problem: Problem) {
        self.out.push(Violation { key, alt, problem });
    }

    fn expected(&mut self, key: &'static str, found: String) {
        let expected = rule(key).unwrap_or(Rule::Text("a valid value"));
        self.push(key, None, Problem::Expected { expected, found });
    }

    /// The range rules of every numeric key of a section, from the schema's declarations.
    fn ranges(&mut self, section: &impl Section) {
        for (key, value) in section.numbers() {
            let out_of_range = match (rule(key), value) {
                (Some(Rule::Int { min, max }), Some(Number::Int(v))) => {
                    (v < i128::from(min) || v > i128::from(max)).then(|| v.to_string())
                }
                (Some(Rule::Float { min, max }), Some(Number::Float(v))) => {
                    (!(v >= min && v <= max)).then(|| v.to_string())
                }
                _ => None,
            };
            if let Some(found) = out_of_range {
                self.expected(key, found);
            }
        }
    }

    fn abs_path(&mut self, key: &'static str, path: &Path) {
        if !path.is_absolute() {
            self.expected(key, format!("{:?}", path.display().to_string()));
        }
    }
}

fn same_listener(a: SocketAddr, b: SocketAddr) -> bool {
    a.port() == b.port()
        && a.port() != 0
        && (a.ip() == b.ip() || a.ip().is_unspecified() || b.ip().is_unspecified())
}

/// Maximum Unix socket path length (`sun_path` is 108 bytes including the NUL).
const MAX_UNIX_PATH: usize = 107;

pub(crate) fn validate(config: &Config) -> Vec<Violation> {
    let mut c = Checker::default();
    // In the file's order of tables, so that the violations are too.
    check_device(&mut c, config);
    check_location(&mut c, config);
    check_calibration(&mut c, config);
    c.ranges(&config.health);
    check_output(&mut c, config);
    check_service_and_telemetry(&mut c, config);
    check_installation(&mut c, config);
    c.out
}

/// `[installation]`: the antenna's offset finite and within [`crate::schema::ANTENNA_LIMIT_M`]; declared at the
/// module and elsewhere not both.
fn check_installation(c: &mut Checker, config: &Config) {
    let r = config.installation.antenna_m;
    let limit = crate::schema::ANTENNA_LIMIT_M;
    if !r.iter().all(|x| x.is_finite() && x.abs() <= limit) {
        c.expected(
            "installation.antenna_m",
            format!("[{}, {}, {}]", r[0], r[1], r[2]),
        );
    }
    // `antenna_m = [0, 0, 0]` beside it is the default written out, not a second declaration.
    if config.installation.antenna_at_module && r != [0.0; 3] {
        c.push(
            "installation.antenna_at_module",
            Some("installation.antenna_m"),
            Problem::Exclusive {
                first: "installation.antenna_at_module",
                second: "installation.antenna_m",
            },
        );
    }
}

/// `[device]`: the ranges, an absolute port, port and hid not both, the reconnect back-off's order.
fn check_device(c: &mut Checker, config: &Config) {
    let d = &config.device;
    c.ranges(d);
    if let Some(port) = &d.port {
        c.abs_path("device.port", port);
    }
    if d.port.is_some() && d.hid.is_some() {
        c.push(
            "device.hid",
            Some("device.port"),
            Problem::Exclusive {
                first: "device.port",
                second: "device.hid",
            },
        );
    }
    if d.reconnect_max_ms < d.reconnect_initial_ms {
        c.push(
            "device.reconnect_max_ms",
            Some("device.reconnect_initial_ms"),
            Problem::NotLessThan {
                other: "device.reconnect_initial_ms",
                bound: Number::Int(d.reconnect_initial_ms.into()),
                found: Number::Int(d.reconnect_max_ms.into()),
            },
        );
    }
}

/// `[location]`: the ranges, latitude and longitude together.
fn check_location(c: &mut Checker, config: &Config) {
    let l = &config.location;
    c.ranges(l);
    match (l.latitude_deg, l.longitude_deg) {
        (Some(_), None) => c.push(
            "location.latitude_deg",
            None,
            Problem::Together {
                set: "location.latitude_deg",
                missing: "location.longitude_deg",
            },
        ),
        (None, Some(_)) => c.push(
            "location.longitude_deg",
            None,
            Problem::Together {
                set: "location.longitude_deg",
                missing: "location.latitude_deg",
            },
        ),
        _ => {}
    }
}

/// `[calibration]`: the ranges, the target within the limit, the operating range.
fn check_calibration(c: &mut Checker, config: &Config) {
    let k = &config.calibration;
    c.ranges(k);
    if k.target_heading_error_deg > k.max_heading_error_deg {
        c.push(
            "calibration.target_heading_error_deg",
            Some("calibration.max_heading_error_deg"),
            Problem::NotGreaterThan {
                other: "calibration.max_heading_error_deg",
                bound: Number::Float(k.max_heading_error_deg),
                found: Number::Float(k.target_heading_error_deg),
            },
        );
    }

    let [low, high] = k.operating_range_c;
    let (min, max) = crate::schema::OPERATING_RANGE_LIMITS_C;
    let within = |t: f64| t >= min && t <= max;
    if !(within(low) && within(high) && low < high) {
        c.expected("calibration.operating_range_c", format!("[{low}, {high}]"));
    }
}

/// `[output]`: the ranges, the addresses, two listeners not on one port, the socket path, the talker.
fn check_output(c: &mut Checker, config: &Config) {
    let o = &config.output;
    c.ranges(o);
    if let Some(addr) = o.nmea_udp {
        if addr.port() == 0 || addr.ip().is_unspecified() {
            c.expected("output.nmea_udp", format!("\"{addr}\""));
        }
    }
    if let (Some(a), Some(b)) = (o.nmea_tcp, o.json_tcp) {
        if same_listener(a, b) {
            c.push(
                "output.json_tcp",
                Some("output.nmea_tcp"),
                Problem::SameListener {
                    addr: b,
                    other: "output.nmea_tcp",
                    other_addr: a,
                },
            );
        }
    }
    if let Some(path) = &o.json_unix {
        if !path.is_absolute() || path.as_os_str().len() > MAX_UNIX_PATH {
            c.expected(
                "output.json_unix",
                format!("{:?}", path.display().to_string()),
            );
        }
    }
    if o.talker.len() != 2 || !o.talker.bytes().all(|b| b.is_ascii_uppercase()) {
        c.expected("output.talker", format!("{:?}", o.talker));
    }
}

/// `[service]` and `[telemetry]`: the ranges, the paths, the topic and the broker's URL.
fn check_service_and_telemetry(c: &mut Checker, config: &Config) {
    c.ranges(&config.service);
    c.abs_path("service.state_dir", &config.service.state_dir);
    let t = &config.telemetry.topic_id;
    if t.contains(['/', '+', '#']) || t.chars().any(char::is_control) {
        c.expected("telemetry.topic_id", format!("{t:?}"));
    }
    if let Some(path) = &config.service.control_socket {
        if !path.is_absolute() || path.as_os_str().len() > MAX_UNIX_PATH {
            c.expected(
                "service.control_socket",
                format!("{:?}", path.display().to_string()),
            );
        }
    }

    let t = &config.telemetry;
    c.ranges(t);
    if !t.mqtt.is_empty() && crate::schema::MqttUrl::parse(&t.mqtt).is_none() {
        c.expected("telemetry.mqtt", format!("{:?}", t.mqtt));
    }
    if let Some(path) = &t.ca_file {
        c.abs_path("telemetry.ca_file", path);
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// Every numeric key rejects values just outside its range, at the right line:column.
    #[test]
    fn every_numeric_range_is_enforced_and_located() {
        for (path, rule) in specs() {
            let (bad_low, bad_high, ok) = match rule {
                Rule::Int { min, max } => (
                    (min - 1).to_string(),
                    (max + 1).to_string(),
                    min.to_string(),
                ),
                Rule::Float { min, max } => (
                    format!("{:?}", min - 0.5 * min.abs().max(0.01)),
                    format!("{:?}", max + 1.0),
                    format!("{min:?}"),
                ),
                _ => continue,
            };
            let (table, key) = path.split_once('.').unwrap();
            // Keys that must be accompanied by a compatible partner key.
            let partner = match path {
                "location.latitude_deg" => "longitude_deg = 0\n",
                "location.longitude_deg" => "latitude_deg = 0\n",
                "device.reconnect_initial_ms" => "reconnect_max_ms = 3600000\n",
                "device.reconnect_max_ms" => "reconnect_initial_ms = 10\n",
                "calibration.max_heading_error_deg" => "target_heading_error_deg = 0.01\n",
                "calibration.target_heading_error_deg" => "max_heading_error_deg = 45\n",
                _ => "",
            };
            let ok_doc = format!("[{table}]\n{key} = {ok}\n{partner}");
            assert!(crate::parse(&ok_doc).is_ok(), "{ok_doc}");
            for bad in [bad_low, bad_high] {
                let doc = format!("# comment\n[{table}]\n{key} = {bad}\n{partner}");
                let err = crate::parse(&doc).unwrap_err();
                assert_eq!(err.key.as_deref(), Some(path), "{doc}\n{err}");
                assert_eq!(err.kind, ErrorKind::Invalid, "{doc}\n{err}");
                assert_eq!(
                    err.location,
                    Some(Location {
                        line: 3,
                        column: key.len() + 4
                    }),
                    "{doc}\n{err}"
                );
                assert!(
                    matches!(*err.problem, Problem::Expected { expected, .. } if expected == rule),
                    "{err}"
                );
                assert!(
                    err.problem
                        .to_string()
                        .starts_with(&format!("expected {rule}")),
                    "{err}"
                );
            }
        }
    }

    #[test]
    fn defaults_validate_cleanly() {
        assert_eq!(validate(&Config::default()), vec![]);
    }

    #[test]
    fn children_lists_schema_keys() {
        let top: Vec<_> = children("").collect();
        assert_eq!(
            top,
            [
                "device",
                "location",
                "calibration",
                "health",
                "output",
                "service",
                "telemetry",
                "installation"
            ]
        );
        assert_eq!(
            children("service").collect::<Vec<_>>(),
            ["state_dir", "log_format", "log_repeat_s", "control_socket"]
        );
    }
}
